"""bundle/minimize (the plugin's preconditioned L-BFGS inside LAMMPS) against the Python L-BFGS,
on one and two ranks, in decks, sessions and sweeps; its stop criteria and its errors."""

import re

import numpy as np
import pytest

from lmpbundle.energy import reference
from lmpbundle.energy.model import Model, bending_from_gamma
from lmpbundle.geometry.bundle import apply_seed, extrude, largest_run
from lmpbundle.geometry.crosssection import disclination
from lmpbundle.lammps.datafiles import read_bundle
from lmpbundle.lammps.processes import run_deck
from lmpbundle.lammps.session import LammpsSession
from lmpbundle.minimize.precondition import slope_stiffness
from lmpbundle.minimize.record import StepRecord
from lmpbundle.minimize.settings import Minimizer
from lmpbundle.workflow.backends import minimize as lammps_minimize
from lmpbundle.workflow.config import load_config
from lmpbundle.workflow.storage import read_results
from lmpbundle.workflow.sweep import execute


def _seeded(defect="5", R=3.0, length_ratio=4.0, n=1, gamma=300.0, A=1.0):
    b = apply_seed(extrude(disclination(R, defect), R, length_ratio, 0.2), R, n, A)
    return b, Model(B=bending_from_gamma(gamma, 1.0, R, 0.2), eps=1.0, l0=0.2, bending="paper")


@pytest.mark.parametrize("gamma, A", [(300.0, 0.3)])
def test_same_minimum_as_the_python_lbfgs_on_one_and_two_ranks(tmp_path, gamma, A):
    # 5-fold bundles whose minimum is one point from this seed (elsewhere E_coh's kinks and the
    # twisted branches hold local minima 1e-8 to 1e-4 apart, and which one a path reaches
    # depends on the last bits of its force sums: at R = 3, 5-fold gamma = 1,000 or 7-fold
    # gamma = 30 .. 300 already; the 7-fold default runs on two ranks in the sweep test below)
    b, m = _seeded("5", 3.0, n=1, gamma=gamma, A=A)
    tight = dict(etol=1e-13, ftol=1e-9)
    ref = lammps_minimize(b, m, tmp_path / "py", Minimizer("lbfgs", **tight))
    assert ref.converged
    for ranks, memory in ((1, 16), (2, 5)):  # (the minimum does not depend on the memory)
        mz = Minimizer("bundle/lbfgs", memory=memory, **tight)
        rec = lammps_minimize(b, m, tmp_path / f"np{ranks}", mz, ranks)
        logs = "".join(p.read_text() for p in (tmp_path / f"np{ranks}").glob("*log*"))
        assert f"bundle/minimize, memory {memory}," in logs
        # the tilted preconditioner's slope stiffness at the start, on any number of ranks
        omega = float(re.search(r"precondition tilted, slope stiffness (\S+),", logs).group(1))
        assert omega == pytest.approx(slope_stiffness(b.xy, b.pairs, m.l0, m.eps), rel=1e-7)
        assert rec.converged and rec.stop_criterion in ("energy tolerance", "force tolerance")
        assert rec.E_total == pytest.approx(ref.E_total, rel=1e-9)
        assert rec.E_initial == pytest.approx(ref.E_initial, rel=1e-12)
        # the record is the numpy reference's energy at the written minimum
        xy = read_bundle(tmp_path / f"np{ranks}" / "minimum.data").xy
        e = reference.energy(xy, b.pairs, m)
        assert e.E_total == pytest.approx(rec.E_total, rel=1e-12)
        assert np.linalg.norm(e.gradient) == pytest.approx(rec.fnorm, rel=1e-6, abs=1e-12)


def test_a_processor_grid_across_the_layers_gives_the_same_minimum(tmp_path):
    """With LAMMPS's atoms split across x (``processors 2 1 1``) no rank owns whole layers:
    bundle/minimize then splits the layers evenly, and positions, trial points, forces and slopes
    go through its all-to-all exchange. The minimum is that of the layer decomposition."""
    b, m = _seeded("5", 3.0, n=1, gamma=300.0, A=0.3)
    mz = Minimizer("bundle/lbfgs", etol=1e-13, ftol=1e-9)
    layers = lammps_minimize(b, m, tmp_path, mz, 2)
    deck = (tmp_path / "minimize.in").read_text()
    assert "processors      1 1 *" in deck
    (tmp_path / "split.in").write_text(deck.replace("processors      1 1 *", "processors      2 1 1"))
    log = run_deck(tmp_path / "split.in", tmp_path, 2, log_name="split.log")
    assert "2 by 1 by 1 MPI processor grid" in log
    split = StepRecord.from_log(log)
    assert split.converged and layers.converged
    assert split.E_total == pytest.approx(layers.E_total, rel=1e-9)
    xy = read_bundle(tmp_path / "minimum.data").xy  # the split run's minimum, as the numpy reference sees it
    assert reference.energy(xy, b.pairs, m).E_total == pytest.approx(split.E_total, rel=1e-12)


def test_the_tilted_preconditioner_follows_a_bundle_that_twists_up(tmp_path):
    # from a weakly twisted seed at a large gamma the bundle twists up: its slope stiffness grows
    # past the 25 % at which bundle/minimize rebuilds P; the minimum is still the Python L-BFGS's
    b, m = _seeded("5", 3.0, n=0, gamma=300.0, A=0.05)
    tight = dict(etol=1e-13, ftol=1e-9)
    ref = lammps_minimize(b, m, tmp_path / "py", Minimizer("lbfgs", **tight))
    rec = lammps_minimize(b, m, tmp_path / "plugin", Minimizer("bundle/lbfgs", **tight))
    log = "".join(p.read_text() for p in (tmp_path / "plugin").glob("*log*"))
    start, rebuilt, last = re.search(
        r"slope stiffness (\S+), rebuilt (\d+) times, last (\S+)\)", log
    ).groups()
    assert float(start) == pytest.approx(slope_stiffness(b.xy, b.pairs, m.l0, m.eps), rel=1e-7)
    assert int(rebuilt) >= 1 and float(last) > 2 * float(start)
    assert ref.converged and rec.converged
    assert rec.E_total == pytest.approx(ref.E_total, rel=1e-8)  # the minima of paths here spread 7e-9


def test_max_run_stops_both_l_bfgs_and_flags_a_lammps_style(tmp_path):
    # from a weakly twisted seed the bundle twists up: its largest in-plane run per layer grows
    # from 0.012 past a limit of 0.05 Delta0 (the minimum has 0.08). Both L-BFGS implementations
    # stop on "max run" after 5 iterations beyond it (patience 5); with a patience longer than
    # the minimisation and with a LAMMPS style they reach the minimum, and the step is flagged
    b, m = _seeded("5", 3.0, n=0, gamma=300.0, A=0.05)
    limit = 0.05
    assert largest_run(b.xy) < limit
    with LammpsSession(b, m, tmp_path / "s") as s:  # the fix's run is numpy's
        s.energy_gradient(b.xy.ravel())
        assert s.lmp.extract_fix("coh", 0, 1, 3) == pytest.approx(largest_run(b.xy), rel=1e-12)
    free = lammps_minimize(b, m, tmp_path / "free", Minimizer("bundle/lbfgs", max_run=10.0))
    assert free.converged and free.max_run > 1.5 * limit
    stopped = {}
    for style in ("lbfgs", "bundle/lbfgs"):
        d = tmp_path / style.replace("/", "-")
        # (bundle/lbfgs without its coarse correction, which the Python L-BFGS does not have)
        rec = lammps_minimize(b, m, d, Minimizer(style, max_run=limit, max_run_patience=5, coarse=None))
        xy = read_bundle(d / "minimum.data").xy
        assert rec.stop_criterion == "max run" and not rec.converged
        assert rec.max_run == pytest.approx(largest_run(xy), rel=1e-9) and limit < rec.max_run < free.max_run
        assert rec.E_total > free.E_total
        stopped[style] = rec
        patient = lammps_minimize(
            b, m, d / "patient", Minimizer(style, max_run=limit, max_run_patience=10**6)
        )
        assert patient.stop_criterion in ("energy tolerance", "force tolerance") and not patient.converged
        assert patient.E_total == pytest.approx(free.E_total, rel=1e-8)
    # the same algorithm stops at the same iteration (+-1 for the last bits of the force sums)
    assert abs(stopped["lbfgs"].iterations - stopped["bundle/lbfgs"].iterations) <= 1
    cg = lammps_minimize(b, m, tmp_path / "cg", Minimizer("cg", max_run=limit))
    assert cg.stop_criterion in ("energy tolerance", "force tolerance") and not cg.converged
    assert cg.max_run > limit


@pytest.mark.parametrize("style", ["bundle/lbfgs", "lbfgs"])
def test_a_line_search_that_fails_within_the_energy_tolerance_is_a_converged_stop(tmp_path, style):
    # minimised without tolerances (etol = ftol = 0), both L-BFGS go on until no step along
    # -P^-1 grad E lowers E, with |grad E| ~1e-4 (far above the default ftol) but the full step's
    # predicted change g.P^-1 g ~1e-12 |E| (at R = 3 it is 1e-12 to 5e-12 |E|: the rounding of E
    # and E_coh's kinks): a failure without an energy tolerance, a converged stop within one
    b, m = _seeded("5", 3.0, n=0, gamma=0.25, A=1.0)
    floor = lammps_minimize(b, m, tmp_path / "floor", Minimizer(style, etol=0.0, ftol=0.0))
    assert floor.stop_criterion == "linesearch failed" and not floor.converged
    assert floor.fnorm > 1e-8  # the default force tolerance is out of reach here
    if style == "bundle/lbfgs":
        log = "".join(p.read_text() for p in (tmp_path / "floor").glob("*log*"))
        steepest = float(re.search(r"g\.P\^-1 g = (\S+), energy tolerance 0,", log).group(1))
        assert steepest <= 1e-11 * abs(floor.E_total)
    at_floor = read_bundle(tmp_path / "floor" / "minimum.data")
    again = lammps_minimize(at_floor, m, tmp_path / "again", Minimizer(style, etol=1e-11, ftol=0.0))
    assert again.stop_criterion == "linesearch at energy tolerance" and again.converged
    assert again.iterations == 0 and again.E_total == pytest.approx(floor.E_total, rel=1e-14)
    # the usual stop, on the energy tolerance, lies at or above that floor
    usual = lammps_minimize(b, m, tmp_path / "usual", Minimizer(style))
    assert usual.converged and floor.E_total <= usual.E_total


def _minimize_in_session(session, tmp_path, args):
    log = tmp_path / "bm.log"
    session.command(f"log {log}")
    session.command(f"bundle/minimize {args}")
    session.command("log none")
    text = log.read_text()
    it, ev = map(int, re.search(r"Iterations, force evaluations = (\d+) (\d+)", text).groups())
    return re.search(r"Stopping criterion = (.+)", text).group(1).strip(), it, ev


def test_stop_criteria_caps_and_the_preconditioner(tmp_path):
    b, m = _seeded(length_ratio=4.0)
    with LammpsSession(b, m, tmp_path) as s:
        assert _minimize_in_session(s, tmp_path, "1e-12 1e-8 3 1000")[:2] == ("max iterations", 3)
    with LammpsSession(b, m, tmp_path) as s:
        stop, it, ev = _minimize_in_session(s, tmp_path, "1e-12 1e-8 1000 5")
        assert stop == "max force evaluations" and ev >= 5
    # the straight bundle's Hessian as preconditioner: the condition number ~ (L / l0)^4 is gone
    # (without the coarse correction, which takes this bundle to a lower state: the next test)
    with LammpsSession(b, m, tmp_path) as s:
        stop, _, with_p = _minimize_in_session(s, tmp_path, "1e-10 1e-8 20000 20000 coarse none")
        E_p = s.lmp.get_thermo("pe")
    with LammpsSession(b, m, tmp_path) as s:
        stop_none, _, without = _minimize_in_session(
            s, tmp_path, "1e-10 1e-8 20000 20000 precondition none memory 8"
        )
        E_none = s.lmp.get_thermo("pe")
    assert stop == "energy tolerance" and with_p < 500
    assert without > 5 * with_p, (with_p, without)
    assert E_none == pytest.approx(E_p, rel=1e-6) or stop_none != "energy tolerance"


def _coarse_curvatures(xy, bundle, model, order=4, step=1e-3, floor=1e-6):
    """numpy's Z^T H Z of the coarse correction (docs/bundle-minimize.md) at ``xy``, from the
    reference gradient: the eigenvalues of H in an orthonormal basis of span Z, and how many
    have a magnitude above ``floor``."""
    nf, nv, _ = xy.shape
    r = xy - xy.mean(axis=0, keepdims=True)
    one, zero = np.ones((nf, nv)), np.zeros((nf, nv))
    rx, ry = r[..., 0], r[..., 1]
    fields = [(one, zero), (zero, one), (rx, zero), (ry, zero), (zero, rx), (zero, ry)]
    legendre = np.polynomial.legendre.legvander(np.linspace(-1.0, 1.0, nv), order).T
    Z = np.array([(np.stack(f, -1) * p[None, :, None]).ravel() for p in legendre for f in fields]).T

    def gradient(flat):
        return reference.energy(flat.reshape(xy.shape), bundle.pairs, model).gradient.ravel()

    g0 = gradient(xy.ravel())
    HZ = np.empty_like(Z)
    for j in range(Z.shape[1]):
        h = step / np.abs(Z[:, j]).max()
        HZ[:, j] = (gradient(xy.ravel() + h * Z[:, j]) - g0) / h
    Q, _ = np.linalg.qr(Z)
    C = np.linalg.lstsq(Z, Q, rcond=None)[0]  # Q = Z C
    E = C.T @ (Z.T @ HZ) @ C
    mu = np.linalg.eigvalsh(0.5 * (E + E.T))
    return mu, int(np.sum(np.abs(mu) > floor))


def test_the_coarse_correction_measures_the_hessian_in_its_directions(tmp_path):
    # from a minimum without the correction P is not rebuilt, so the correction is measured at
    # iteration 25, and 25 iterations without tolerances end there: the saved state is where it
    # was measured, and numpy's forward differences of the reference gradient give the same
    # largest curvature and the same count above the floor (1e-6 eps), on 1 and 2 ranks
    b, m = _seeded(length_ratio=4.0)
    lammps_minimize(b, m, tmp_path / "plain", Minimizer(coarse="none"))
    plain = read_bundle(tmp_path / "plain" / "minimum.data")
    for ranks in (1, 2):
        d = tmp_path / f"np{ranks}"
        lammps_minimize(plain, m, d, Minimizer(etol=0.0, ftol=0.0, maxiter=25), np_ranks=ranks)
        log = "".join(p.read_text() for p in d.glob("*log*"))
        it, total, kept, hi = re.search(
            r"coarse correction at iteration (\d+): (\d+) directions, (\d+) kept, curvatures \S+ \.\. (\S+)",
            log,
        ).groups()
        assert (int(it), int(total)) == (25, 30)
        mu, above = _coarse_curvatures(read_bundle(d / "minimum.data").xy, b, m)
        assert int(kept) == above and 3 <= above < 30  # the symmetries left out
        assert float(hi) == pytest.approx(mu[-1], rel=1e-6)


def test_the_coarse_correction_takes_a_stalled_minimisation_to_a_lower_minimum(tmp_path):
    # From this seed the L-BFGS on P alone stops on the energy test on a plateau 2e-5 (relative)
    # above a lower state, and stays there also without tolerances; with the coarse correction
    # (built once, at the first check that kept P) it goes on to the lower state, on 1 and 2
    # ranks alike, and the Python reference L-BFGS started there finds nothing lower: a minimum
    b, m = _seeded(length_ratio=4.0)
    plain = lammps_minimize(b, m, tmp_path / "plain", Minimizer(coarse="none"))
    runs = {r: lammps_minimize(b, m, tmp_path / f"np{r}", Minimizer(), np_ranks=r) for r in (1, 2)}
    assert plain.converged and all(r.converged for r in runs.values())
    assert runs[1].E_total < plain.E_total * (1 - 1e-5)
    assert runs[2].E_total == pytest.approx(runs[1].E_total, rel=1e-9)
    log = "".join(p.read_text() for p in (tmp_path / "np1").glob("*log*"))
    assert re.search(r"Coarse correction = order 4, built 1 times, 30 evaluations", log)
    low = read_bundle(tmp_path / "np1" / "minimum.data")
    assert reference.energy(low.xy, low.pairs, m).E_total == pytest.approx(runs[1].E_total, rel=1e-10)
    ref = lammps_minimize(low, m, tmp_path / "ref", Minimizer("lbfgs", etol=1e-12))
    assert ref.E_total >= runs[1].E_total * (1 - 1e-9)


@pytest.mark.parametrize("style", ["bundle/lbfgs", "cg"])
def test_dmax_caps_every_coordinate_change_of_a_step_and_keeps_the_minimum(tmp_path, style):
    # a cap far below the steps this seed takes: every step is capped, so after k iterations
    # no coordinate has moved farther than k dmax (bundle/lbfgs's dmax keyword, LAMMPS's
    # min_modify dmax for its styles); with a cap the minimisation reaches the uncapped minimum
    b, m = _seeded("5", 3.0, n=1, gamma=300.0, A=0.3)
    dmax, k = 1e-3, 4
    d = tmp_path / "short"
    rec = lammps_minimize(b, m, d, Minimizer(style, etol=0.0, ftol=0.0, maxiter=k, dmax=dmax, polish="none"))
    assert rec.stop_criterion == "max iterations" and rec.iterations == k
    moved = np.abs(read_bundle(d / "minimum.data").xy - b.xy).max()
    assert 0.5 * dmax < moved <= k * dmax * (1 + 1e-9)
    log = "".join(p.read_text() for p in d.glob("*log*"))
    if style == "bundle/lbfgs":
        assert re.search(rf"Step cap dmax = 0.001, {k} steps capped", log)
        # (from a seed with one minimum: from the one above, E_coh's kinks hold minima 1e-5
        # apart, and which one a path reaches depends on its steps)
        b, m = _seeded("5", 3.0, n=0, gamma=300.0, A=0.1)
        free = lammps_minimize(b, m, tmp_path / "free", Minimizer(style, etol=1e-13, ftol=1e-9))
        capped = lammps_minimize(b, m, tmp_path / "cap", Minimizer(style, etol=1e-13, ftol=1e-9, dmax=0.02))
        assert free.converged and capped.converged
        assert capped.E_total == pytest.approx(free.E_total, rel=1e-8)  # (paths' minima spread 7e-9)
        assert "steps capped" in "".join(p.read_text() for p in (tmp_path / "cap").glob("*log*"))
    else:
        assert "min_modify      dmax 0.001" in log


@pytest.mark.parametrize(
    "args, message",
    [
        ("1e-10 1e-8 100 100 memry 5", "unknown keyword memry"),
        ("1e-10 1e-8 100 100 memory -3", "memory = -3"),
        ("1e-10 1e-8 100 100 precondition diagonal", "precondition = diagonal"),
        ("1e-10 1e-8 100 100 shift 0", "shift = 0"),
        ("1e-10 1e-8 100 100 coarse -1", "coarse = -1"),
        ("1e-10 1e-8 100 100 coarse two", "coarse = two"),
        ("1e-10 1e-8 100 100 coarse 17", "coarse = 17"),
        ("1e-10 1e-8 100 100 maxrun -1", "maxrun = -1"),
        ("1e-10 1e-8 100 100 maxrun 1 patience 0", "patience = 0"),
        ("1e-10 1e-8 100 100 dmax 0", "dmax = 0"),
        ("1.5 1e-8 100 100", "etol = 1.5"),
        ("1e-10 1e-8 100", "Illegal bundle/minimize command"),
    ],
)
def test_bad_settings_are_lammps_errors_naming_the_keyword(tmp_path, args, message):
    b, m = _seeded(R=2.0, length_ratio=2.0)
    with LammpsSession(b, m, tmp_path) as s:
        with pytest.raises(Exception, match=re.escape(message)):
            s.command(f"bundle/minimize {args}")


def test_a_preconditioner_on_a_system_it_does_not_fit(tmp_path):
    b, m = _seeded(R=2.0, length_ratio=2.0)
    with LammpsSession(b, m, tmp_path) as s:
        s.command("angle_style harmonic")
        s.command("angle_coeff 1 1.0 180.0")
        with pytest.raises(
            Exception, match="angle style harmonic is not one of lmpbundle's bending variants"
        ):
            s.command("bundle/minimize 1e-10 1e-8 100 100")
    with LammpsSession(b, m, tmp_path) as s:
        s.command("unfix coh")
        with pytest.raises(Exception, match="needs exactly one fix bundle/contact"):
            s.command("bundle/minimize 1e-10 1e-8 100 100 precondition none")


SWEEP = """
name = "ranks"
[bundle]
defects = "5"
R = 2.0
length_ratio = 4.0
l0 = 0.2
[protocol]
seeds = [1]
[protocol.gamma]
start = 1000.0
stop = 100.0
steps = 2
spacing = "log"
[minimizer]
etol = 1e-13
[resources]
ranks_per_run = {ranks}
"""


def test_sweep_with_the_default_style_on_two_ranks(tmp_path):
    out = {}
    for ranks in (1, 2):
        p = tmp_path / f"r{ranks}.toml"
        p.write_text(SWEEP.format(ranks=ranks))
        cfg = load_config(p)
        assert cfg.minimizer.style == "bundle/lbfgs"
        summary = execute(cfg, tmp_path / f"run{ranks}", quiet=True)
        assert not summary.failed
        out[ranks] = read_results(tmp_path / f"run{ranks}")["tasks"]["n1"]
        assert "bundle/minimize" in (tmp_path / f"run{ranks}" / "tasks" / "n1" / "deck_0000.in").read_text()
    assert out[1]["converged"].all() and out[2]["converged"].all()
    # two ranks sum the forces in another order, so the paths part in the last bits; E_coh has
    # kinks (a contact switching segment) where these minima sit, and a stop on the energy
    # tolerance fixes E to ~1e-8 there, and neighbouring kink minima lie ~1e-7 apart (a tighter
    # ftol ends in "linesearch failed" on both)
    np.testing.assert_allclose(out[2]["E_total"], out[1]["E_total"], rtol=1e-6)
