"""LAMMPS with the lmpbundle plugin against the numpy reference."""

import functools
import json
import re
import subprocess
import sys

import numpy as np
import pytest
from conftest import wrinkled_bundle
from scipy.optimize import minimize

from lmpbundle.energy import reference
from lmpbundle.energy.model import Model
from lmpbundle.lammps.datafiles import read_bundle, write_bundle
from lmpbundle.lammps.decks import communication_cutoff, render_deck
from lmpbundle.lammps.processes import LammpsError, lammps_energy, read_forces, run_deck
from lmpbundle.minimize.record import parse_result
from lmpbundle.minimize.settings import Minimizer
from lmpbundle.workflow.backends import minimize as lammps_minimize


@pytest.mark.parametrize("defect", ["5", "7"])
@pytest.mark.parametrize("bending", ["paper", "cosine"])
def test_energy_and_forces_match_reference(tmp_path, defect, bending):
    b = wrinkled_bundle(defect, R=3, length_ratio=2, seed_n=2, A=0.3, wrinkle=0.08)
    m = Model.from_gamma(200, 3, eps=1.3, l0=b.l0, bending=bending)
    ref = reference.energy(b.xy, b.pairs, m)
    out = lammps_energy(b, m, tmp_path)
    assert out["E_bend"] == pytest.approx(ref.E_bend, rel=1e-10)
    assert out["E_coh"] == pytest.approx(ref.E_coh, rel=1e-10)
    f = out["forces"]
    assert np.abs(f[..., :2] + ref.gradient).max() < 1e-8 * np.abs(ref.gradient).max()
    assert np.all(f[..., 2] == 0.0)  # fixed z-layers


@pytest.mark.parametrize("A, wrinkle", [(1.0, 0.0), (0.6, 0.3), (1.5, 0.2)])
def test_windowed_search_is_exact_at_strong_tilt(tmp_path, A, wrinkle):
    # tilts up to 56 degrees: the plugin's certified window must find the segment that the
    # exhaustive reference (every segment of every neighbour) finds
    b = wrinkled_bundle("5", R=3, length_ratio=2, seed_n=1, A=A, wrinkle=wrinkle)
    m = Model.from_gamma(100, 3, l0=b.l0)
    ref = reference.energy(b.xy, b.pairs, m, exhaustive=True)
    out = lammps_energy(b, m, tmp_path)
    assert out["E_coh"] == pytest.approx(ref.E_coh, rel=1e-10)
    assert np.abs(out["forces"][..., :2] + ref.gradient).max() < 1e-8 * np.abs(ref.gradient).max()


def _exact_after_adapting(b, tmp_path):
    """Run 70 evaluations at fixed positions (every pair's window adapts: half-width K up to 3,
    centre c off the layer, one probe of a smaller K at the 64th), assert that the 71st equals
    the exhaustive reference (every segment of every neighbour), and return the plugin's
    segments tested per contact and fraction of contacts left to the general search."""
    m = Model.from_gamma(100, 3, l0=b.l0)
    ref = reference.energy(b.xy, b.pairs, m, exhaustive=True)
    data, topo = write_bundle(b, tmp_path / "bundle.data")
    deck = render_deck(
        data_file=data.name,
        topology_file=topo.name,
        model=m,
        comm_cutoff=communication_cutoff(b),
        mode="energy",
        forces_file="forces.dump",
        title="adapted windows",
    )
    deck = deck.replace("run             0\n", "run             70\n", 1)  # results after the 71st
    deck += 'print "WINDOWS $(f_coh[1]:%.6f) $(f_coh[3]:%.6f)"\n'
    (tmp_path / "energy.in").write_text(deck)
    log = run_deck(tmp_path / "energy.in", tmp_path)
    tested, searched = map(float, re.search(r"^WINDOWS (\S+) (\S+)", log, re.M).groups())
    ids, f = read_forces(tmp_path / "forces.dump")
    f = f[np.argsort(ids)].reshape(b.n_filaments, b.n_layers, 3)
    assert parse_result(log)["E_coh"] == pytest.approx(ref.E_coh, rel=1e-10)
    assert np.abs(f[..., :2] + ref.gradient).max() < 1e-8 * np.abs(ref.gradient).max()
    print("segments tested per contact", tested, "fraction left to the general search", searched)
    return tested, searched


@pytest.mark.parametrize("A, wrinkle, most_searched", [(0.5, 0.1, 0.1), (1.0, 0.1, 1.0), (1.5, 0.2, 1.0)])
def test_adapted_windows_stay_exact(tmp_path, A, wrinkle, most_searched):
    # after the windows adapted, the stream and the general search must still find the
    # segments of the exhaustive reference
    b = wrinkled_bundle("5", R=3, length_ratio=8, seed_n=1, A=A, wrinkle=wrinkle)
    tested, searched = _exact_after_adapting(b, tmp_path)
    assert tested > 2.5  # wider windows were used
    assert searched < most_searched  # at moderate tilt most contacts stay in the stream


def test_a_kink_widens_the_windows_and_searches_only_near_it_and_stays_exact(tmp_path):
    # every layer above the middle shifted by 2 Delta0 across a kink 2.5 layers wide: a slope of
    # 1.9 there, 0.3 or less elsewhere. Each contact is certified with the largest slope of j
    # within h = 2 Delta0 / l0 layers in height (points farther in height are farther away than
    # the contact), and the stream's windows adapt per chunk of 32 layers: only the contacts
    # within reach of the kink may need the general search, and only the kink's chunks wide
    # windows (with the filament's largest slope and the pair's windows the plugin left 27 % of
    # these contacts to the general search, more than are near the kink, and tested 5.7
    # segments per contact; now 8 % and 3.6)
    b = wrinkled_bundle("5", R=3, length_ratio=16, seed_n=1, A=0.3, wrinkle=0.05)
    shift = 2.0 * 0.5 * (1 + np.tanh((b.z - 0.5 * b.length) / 0.5))
    b = b.with_xy(b.xy + np.stack([shift, 0 * shift], axis=-1)[None])
    slope = np.linalg.norm(np.diff(b.xy, axis=1), axis=-1) / b.l0
    assert slope.max() > 1.8 and np.median(slope) < 0.2
    h = int(np.ceil(2.0 / b.l0))
    steep = np.flatnonzero(slope.max(axis=0) > 0.5)  # the kink's segments
    near = np.zeros(b.n_layers, bool)
    for m in steep:
        near[max(0, m - h - 3) : m + h + 4] = True  # within reach of them (window edges 3 further)
    tested, searched = _exact_after_adapting(b, tmp_path)
    assert searched <= near.mean(), (searched, near.mean())
    assert tested < 4.5, tested


def test_a_uniform_lean_costs_only_at_the_ends(tmp_path):
    # straight filaments all tilted by theta along e, the cross-section stretched by 1 / cos
    # theta along e: every closest contact away from the ends is the untilted one (the distance
    # between parallel lines), so the lean changes E_coh by an end term that does not depend on
    # the length (docs/model.md, "The lean of a rigid bundle")
    from lmpbundle.geometry.bundle import extrude
    from lmpbundle.geometry.crosssection import disclination

    cs = disclination(3.0, "7")
    theta, e = np.radians(20.0), np.array([np.cos(0.3), np.sin(0.3)])
    m = Model.from_gamma(100, 3, l0=0.2)
    cost = {}
    for lr in (2.0, 4.0):
        b = extrude(cs, 3.0, lr, 0.2)
        a = cs.positions + (1 / np.cos(theta) - 1) * (cs.positions @ e)[:, None] * e
        lean = b.with_xy(a[:, None, :] + np.tan(theta) * b.z[None, :, None] * e)
        flat, tilted = (lammps_energy(x, m, tmp_path / f"{lr}-{k}") for k, x in enumerate((b, lean)))
        assert tilted["E_bend"] == pytest.approx(0.0, abs=1e-9)
        cost[lr] = tilted["E_coh"] - flat["E_coh"]
    assert abs(cost[2.0]) > 1e-3  # the ends feel the lean
    assert cost[4.0] == pytest.approx(cost[2.0], rel=1e-9)


def test_one_and_two_ranks_agree(tmp_path):
    b = wrinkled_bundle("7", R=3, length_ratio=10, seed_n=3, A=0.3, wrinkle=0.1)
    m = Model.from_gamma(100, 3, l0=b.l0)
    one = lammps_energy(b, m, tmp_path / "np1", 1)
    two = lammps_energy(b, m, tmp_path / "np2", 2)
    log = (tmp_path / "np2" / "log.lammps").read_text()
    assert "1 by 1 by 2 MPI processor grid" in log  # the ranks split the bundle along z
    assert two["E_coh"] == pytest.approx(one["E_coh"], rel=1e-10)
    assert two["E_bend"] == pytest.approx(one["E_bend"], rel=1e-10)
    assert np.abs(two["forces"] - one["forces"]).max() < 1e-10 * np.abs(one["forces"]).max()


def test_missing_ghost_vertex_is_a_clear_error(tmp_path):
    # a ghost cutoff of 1.5 layers on 2 ranks: strongly tilted contacts at the slab boundary need
    # vertices further away; the fix must stop and name the vertex, not compute without it
    b = wrinkled_bundle("5", R=3, length_ratio=10, seed_n=1, A=1.0, wrinkle=0.1)
    m = Model.from_gamma(100, 3, l0=b.l0)
    data, topo = write_bundle(b, tmp_path / "bundle.data")
    deck = render_deck(
        data_file=data.name,
        topology_file=topo.name,
        model=m,
        comm_cutoff=1.5 * b.l0,
        mode="energy",
        title="too small a ghost cutoff",
    )
    (tmp_path / "energy.in").write_text(deck)
    with pytest.raises(LammpsError, match=r"is not on rank \d; increase comm_modify cutoff"):
        run_deck(tmp_path / "energy.in", tmp_path, 2)


def _dump_frames(path):
    """(step, xy (N, 2), forces (N, 2)) of every frame of a ``dump custom id x y z fx fy fz``
    sorted by id, at full precision (MDAnalysis keeps float32)."""
    for block in path.read_text().split("ITEM: TIMESTEP\n")[1:]:
        rows = block.splitlines()
        n = int(rows[2])
        arr = np.array([r.split() for r in rows[8 : 8 + n]], float)
        yield int(rows[0]), arr[:, 1:3], arr[:, 4:6]


def test_two_rank_minimisation_through_reneighbouring(tmp_path):
    # atoms move past half the skin, so LAMMPS rebuilds its lists (ghosts change, the fix
    # rebuilds its vertex map, the angle style its chains); at every dumped step of the 2-rank
    # cg run the energy and forces must be the reference's at the dumped positions, and the
    # minimum written must score its reported energy. (A 1-rank run is not a reference for the
    # path: capped cg runs differ in round-off from the first iteration on and then diverge.)
    b = wrinkled_bundle("5", R=3, length_ratio=10, seed_n=1, A=0.4, wrinkle=0.1)
    m = Model.from_gamma(100, 3, l0=b.l0)
    data, topo = write_bundle(b, tmp_path / "bundle.data")
    mz = Minimizer("cg", etol=1e-12, ftol=1e-9, maxiter=400, maxeval=800, polish=None)
    deck = render_deck(
        data_file=data.name,
        topology_file=topo.name,
        model=m,
        comm_cutoff=communication_cutoff(b),
        mode="minimize",
        minimizer=mz,
        output_data="minimum.data",
        title="2 ranks",
        skin=0.3,  # narrow, so that the run re-neighbours
    )
    deck = re.sub(r"^thermo\s+\d+$", "thermo          5", deck, flags=re.M).replace(
        "min_style",
        "dump d all custom 5 traj.dump id x y z fx fy fz\n"
        "dump_modify d sort id format float %.17g\nmin_style",
        1,
    )
    (tmp_path / "minimize.in").write_text(deck)
    log = run_deck(tmp_path / "minimize.in", tmp_path, 2)
    assert "1 by 1 by 2 MPI processor grid" in log
    builds = [int(v) for v in re.findall(r"^Neighbor list builds = (\d+)", log, re.M)]
    assert max(builds) >= 2
    pe = {
        int(r[0]): float(r[1]) for r in re.findall(r"^\s+(\d+)\s+(\S+)\s+\S+\s+\S+\s+\S+\s+\S+$", log, re.M)
    }
    frames = 0
    for step, xy, f in _dump_frames(tmp_path / "traj.dump"):
        ref = reference.energy(xy.reshape(b.xy.shape), b.pairs, m)
        assert pe[step] == pytest.approx(ref.E_total, rel=1e-11), step
        assert np.abs(f.reshape(b.xy.shape) + ref.gradient).max() < 1e-8 * np.abs(ref.gradient).max(), step
        frames += 1
    assert frames > 20
    back = read_bundle(tmp_path / "minimum.data", topology=topo)
    assert reference.energy(back.xy, back.pairs, m).E_total == pytest.approx(
        parse_result(log)["E_total"], rel=1e-12
    )


@pytest.mark.parametrize("np_ranks", [1, 2])
def test_angle_virial_and_per_atom_energies(tmp_path, np_ranks):
    # asked for the virial or per-atom energies, the angle style tallies every angle. The paper
    # bending energy is homogeneous of degree -1 in the positions (E ~ (1 + cos)/r1), so the
    # trace of its virial, sum_i x_i . f_i, is E_bend; each angle's energy goes 1/3 to each atom
    b = wrinkled_bundle("7", R=2, length_ratio=10, seed_n=1, A=0.4, wrinkle=0.1)
    m = Model.from_gamma(100, 2, l0=b.l0)
    data, topo = write_bundle(b, tmp_path / "bundle.data")
    deck = render_deck(
        data_file=data.name,
        topology_file=topo.name,
        model=m,
        comm_cutoff=communication_cutoff(b),
        mode="energy",
        title="angle tallies",
    )
    deck = deck.replace(
        "run             0\n",
        "compute pang all pressure NULL angle\ncompute pa all pe/atom angle\n"
        'run             0\nprint "TALLY $(3*vol*c_pang:%.17g)"\n'
        "write_dump all custom peratom.dump id c_pa modify sort id format float %.17g\n",
        1,
    )
    (tmp_path / "energy.in").write_text(deck)
    log = run_deck(tmp_path / "energy.in", tmp_path, np_ranks)
    virial = float(re.search(r"^TALLY (\S+)", log, re.M).group(1))
    E_bend = parse_result(log)["E_bend"]
    assert E_bend == pytest.approx(reference.bending(b.xy, b.l0, m.B)[0], rel=1e-12)
    assert virial == pytest.approx(E_bend, rel=1e-10)
    lines = (tmp_path / "peratom.dump").read_text().splitlines()
    per_atom = np.loadtxt(lines[9:])[:, 1].reshape(b.n_filaments, b.n_layers)
    e = np.concatenate([np.diff(b.xy, axis=1), np.full((b.n_filaments, b.n_layers - 1, 1), b.l0)], axis=-1)
    length = np.linalg.norm(e, axis=-1)
    T = e / length[..., None]
    angle = m.B * (1 - np.sum(T[:, :-1] * T[:, 1:], axis=-1)) / length[:, :-1]  # at vertices 1 .. N_v - 2
    expected = np.zeros_like(per_atom)
    for shift in (0, 1, 2):
        expected[:, shift : shift + b.n_layers - 2] += angle / 3
    assert np.abs(per_atom - expected).max() < 1e-10 * np.abs(expected).max()  # (1 - cos) cancels digits


@pytest.mark.parametrize("np_ranks", [1, 2])
def test_contact_virial_is_the_strain_derivative_of_the_cohesion(tmp_path, np_ranks):
    # fix bundle/contact tallies the global virial W_ab = sum_k x_ka f_kb of its forces (here a
    # compute pressure of the fixes alone: W = vol * P). E_coh depends on the x, y of the vertices
    # only, so under the in-plane strain x_a -> x_a + e x_b it changes by dE/de = -W_ba: central
    # differences of the numpy reference. The z components are 0; fix_modify virial no drops it.
    b = wrinkled_bundle("5", R=3, length_ratio=4, seed_n=1, A=0.3, wrinkle=0.08)
    m = Model.from_gamma(200, 3, eps=1.3, l0=b.l0)
    data, topo = write_bundle(b, tmp_path / "bundle.data")
    deck = render_deck(
        data_file=data.name,
        topology_file=topo.name,
        model=m,
        comm_cutoff=communication_cutoff(b),
        mode="energy",
        title="contact virial",
    )
    components = " ".join(f"$(vol*c_pcoh[{k}]:%.17g)" for k in range(1, 7))
    deck = deck.replace(
        "run             0\n",
        "compute pcoh all pressure NULL fix\n"
        f'run             0\nprint "VIRIAL {components}"\n'
        f'fix_modify coh virial no\nrun 0\nprint "VIRIAL_OFF {components}"\n',
        1,
    )
    (tmp_path / "virial.in").write_text(deck)
    log = run_deck(tmp_path / "virial.in", tmp_path, np_ranks)
    W = np.array(re.search(r"^VIRIAL (.+)$", log, re.M).group(1).split(), float)  # xx yy zz xy xz yz
    off = np.array(re.search(r"^VIRIAL_OFF (.+)$", log, re.M).group(1).split(), float)

    def e_coh(xy):
        return reference.cohesion(xy, b.pairs, b.l0, m.eps)[0]

    def strained(a, c, e):
        xy = b.xy.copy()
        xy[..., a] += e * b.xy[..., c]
        return xy

    h = 1e-6
    expected = {}
    for a, c, k in ((0, 0, 0), (1, 1, 1), (0, 1, 3)):  # xx, yy and xy (= yx: the forces are central)
        expected[k] = -(e_coh(strained(a, c, h)) - e_coh(strained(a, c, -h))) / (2 * h)
    scale = np.abs(W).max()
    assert scale > 1.0
    for k, value in expected.items():
        assert W[k] == pytest.approx(value, abs=1e-6 * scale)
    assert W[2] == W[4] == W[5] == 0.0
    assert np.all(off == 0.0)


def _scipy_bundle():
    b = wrinkled_bundle("5", R=2, length_ratio=2, seed_n=0, A=0.2, wrinkle=0.0)
    return b, Model.from_gamma(300, 2, l0=b.l0)


@functools.cache
def _scipy_minimum() -> float:
    """scipy's L-BFGS-B on the numpy reference from the start of _scipy_bundle (once per session)."""
    b, m = _scipy_bundle()

    def fun(flat):
        e = reference.energy(flat.reshape(b.xy.shape), b.pairs, m)
        return e.E_total, e.gradient.ravel()

    res = minimize(
        fun,
        b.xy.ravel(),
        jac=True,
        method="L-BFGS-B",
        options={"maxiter": 50000, "maxcor": 30, "ftol": 1e-16, "gtol": 1e-10},
    )
    return float(res.fun)


@pytest.mark.parametrize("style", ["cg", "lbfgs"])
def test_minimum_matches_scipy_lbfgs_on_reference(tmp_path, style):
    b, m = _scipy_bundle()
    rec = lammps_minimize(b, m, tmp_path, Minimizer(style, etol=1e-14, ftol=1e-10))
    assert rec.E_total < rec.E_initial
    assert rec.E_total == pytest.approx(_scipy_minimum(), rel=1e-6)
    # the written minimum scores the same energy in the reference
    back = read_bundle(tmp_path / "minimum.data")
    e = reference.energy(back.xy, back.pairs, m)
    assert e.E_total == pytest.approx(rec.E_total, rel=1e-12)
    assert rec.stop_criterion and rec.iterations > 0 and rec.evaluations >= rec.iterations


@pytest.mark.parametrize("style", ["cg", "lbfgs"])
def test_non_converged_minimisation_is_flagged(tmp_path, style):
    b = wrinkled_bundle("5", R=2, length_ratio=2, seed_n=1, A=0.3)
    rec = lammps_minimize(
        b,
        Model.from_gamma(300, 2, l0=b.l0),
        tmp_path,
        Minimizer(style, etol=0.0, ftol=0.0, maxiter=5, maxeval=50),
    )
    assert not rec.converged
    assert rec.stop_criterion in ("max iterations", "max force evaluations")
    assert "max" in rec.stage_criteria.split(";")[0]


def _deck_with_topology(tmp_path, topo_text):
    b = wrinkled_bundle("5", R=2)
    write_bundle(b, tmp_path / "in.data")
    (tmp_path / "t.topology").write_text(topo_text)
    from lmpbundle.lammps.decks import render_deck

    deck = render_deck(
        data_file="in.data", topology_file="t.topology", model=Model(B=1.0), comm_cutoff=2.0, mode="energy"
    )
    (tmp_path / "e.in").write_text(deck)
    return b


@pytest.mark.parametrize(
    "text,message",
    [
        (None, "cannot open topology file"),
        ("this is not\na topology\n", "garbled"),
        ("5 11\n1 2\n", "the system has"),
        ("{nf} {nv}\n1 999\n", "invalid"),
    ],
)
def test_bad_topology_gives_clear_lammps_error(tmp_path, text, message):
    b = wrinkled_bundle("5", R=2)
    if text is not None:
        text = text.format(nf=b.n_filaments, nv=b.n_layers)
    _deck_with_topology(tmp_path, "" if text is None else text)
    if text is None:
        (tmp_path / "t.topology").unlink()
    with pytest.raises(LammpsError, match=message):
        run_deck(tmp_path / "e.in", tmp_path)


def _cli(*args, cwd):
    return subprocess.run(
        [sys.executable, "-m", "lmpbundle.cli", *args], cwd=cwd, capture_output=True, text=True
    )


def test_cli_lammps_energy_and_minimize(tmp_path):
    # a 5-fold bundle whose minimum is one point from this seed (test_bundle_minimize.py: on
    # twisted 7-fold bundles E_coh's kinks hold minima 1e-7 to 1e-6 apart, and which one a path
    # reaches depends on the last bits of its force sums, so that 1 and 2 ranks part there)
    assert (
        _cli(
            "build",
            "--defect",
            "5",
            "--R",
            "3",
            "--length-ratio",
            "4",
            "--seed-n",
            "1",
            "--seed-A",
            "0.3",
            "-o",
            "b.data",
            cwd=tmp_path,
        ).returncode
        == 0
    )
    ref = json.loads(_cli("energy", "b.data", "--gamma", "300", "--R", "3", "--json", cwd=tmp_path).stdout)
    lmp = json.loads(
        _cli(
            "energy",
            "b.data",
            "--gamma",
            "300",
            "--R",
            "3",
            "--json",
            "--engine",
            "lammps",
            "--np",
            "2",
            cwd=tmp_path,
        ).stdout
    )
    assert lmp["engine"] == "lammps"
    for k in ("E_bend", "E_coh", "E_total"):
        assert lmp[k] == pytest.approx(ref[k], rel=1e-10)
    r = _cli("minimize", "b.data", "--gamma", "300", "--R", "3", "--json", "-o", "out/m.data", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    for k in (
        "E_total",
        "E_bend",
        "E_coh",
        "stop_criterion",
        "converged",
        "fnorm",
        "fmax",
        "iterations",
        "evaluations",
    ):
        assert k in out
    again = json.loads(
        _cli("energy", "out/m.data", "--gamma", "300", "--R", "3", "--json", cwd=tmp_path).stdout
    )
    assert again["E_total"] == pytest.approx(out["E_total"], rel=1e-12)
    assert out["E_total"] < ref["E_total"] and out["converged"]
    # the default bundle/lbfgs on 2 ranks: the same minimum
    two = json.loads(
        _cli(
            "minimize",
            "b.data",
            "--gamma",
            "300",
            "--R",
            "3",
            "--np",
            "2",
            "--json",
            "-o",
            "two/m.data",
            cwd=tmp_path,
        ).stdout
    )
    assert two["converged"] and two["E_total"] == pytest.approx(out["E_total"], rel=1e-9)
    # the Python lbfgs runs LAMMPS in process: one rank, said before anything is written
    bad = _cli(
        "minimize",
        "b.data",
        "--gamma",
        "300",
        "--R",
        "3",
        "--np",
        "2",
        "--min-style",
        "lbfgs",
        "-o",
        "never/m.data",
        cwd=tmp_path,
    )
    assert bad.returncode == 2 and "np" in bad.stderr and "1 with min style lbfgs" in bad.stderr
    assert not (tmp_path / "never").exists()
