"""Bad inputs and faults through the real command line (``python -m lmpbundle``): exit status 2,
a message naming the field or file and what is allowed, no traceback, nothing left behind; and
the physics guards (the bundle's own R, topologies of other bundles, round-off twist, fit
verdicts), the files' records, units and messages."""

import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import h5py
import numpy as np
import pytest

from lmpbundle.analysis import observables as an
from lmpbundle.analysis.fits import fit_tilt, tilt_fit_verdict, tilt_model
from lmpbundle.analysis.run import analyze_run
from lmpbundle.errors import InputError
from lmpbundle.geometry.bundle import extrude, mean_tilt
from lmpbundle.geometry.crosssection import disclination, hexagonal_disk
from lmpbundle.lammps.datafiles import read_bundle
from lmpbundle.lammps.environment import available_cores
from lmpbundle.plots import tilt_fit_notes
from lmpbundle.workflow import storage
from lmpbundle.workflow.config import parse_config
from lmpbundle.workflow.resources import footprint
from lmpbundle.workflow.sweep import execute


def _cli(*args, cwd):
    return subprocess.run(
        [sys.executable, "-m", "lmpbundle", *map(str, args)], cwd=cwd, capture_output=True, text=True
    )


def _listing(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


def _refused(proc, *words):
    """Exit status 2, every word in the message, no traceback."""
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr, proc.stderr
    for w in words:
        assert w in proc.stderr, (w, proc.stderr)


@pytest.fixture
def built(tmp_path):
    """A tiny seeded 5-fold bundle b.data/b.topology (R = 3) in tmp_path."""
    proc = _cli(
        "build",
        "--defect",
        "5",
        "--R",
        "3",
        "--length-ratio",
        "2",
        "--seed-n",
        "1",
        "-o",
        "b.data",
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    return tmp_path


def _strip_records(src: Path, dst: Path) -> None:
    """A copy without lmpbundle's record lines (a hand-written or foreign file)."""
    dst.write_text("".join(ln for ln in src.read_text().splitlines(True) if not ln.startswith("# lmpbundle")))


# ---- the bundle's own R -----------------------------------------------------------------


def test_energy_and_minimize_take_R_from_the_data_file_and_refuse_another(built):
    own = json.loads(_cli("energy", "b.data", "--gamma", "100", "--json", cwd=built).stdout)
    same = json.loads(_cli("energy", "b.data", "--gamma", "100", "--R", "3", "--json", cwd=built).stdout)
    assert own["R"] == 3.0 and own["B"] == pytest.approx(2 * 3.0**2 / (100 * 0.2), rel=1e-14)
    assert own == same and own["bundle"]["seed_n"] == 1
    before = _listing(built)
    _refused(_cli("energy", "b.data", "--gamma", "100", "--R", "7", cwd=built), "R = 7.0", "R = 3", "b.data")
    _refused(_cli("minimize", "b.data", "--gamma", "100", "--R", "7", "-o", "m.data", cwd=built), "R = 7.0")
    assert _listing(built) == before
    # a file without records (hand-written, or LAMMPS write_data with a bare topology) needs --R
    _strip_records(built / "b.data", built / "bare.data")
    _strip_records(built / "b.topology", built / "bare.topology")
    _refused(_cli("energy", "bare.data", "--gamma", "100", cwd=built), "bare.data", "does not record", "--R")
    bare = json.loads(_cli("energy", "bare.data", "--gamma", "100", "--R", "3", "--json", cwd=built).stdout)
    assert bare["E_total"] == own["E_total"] and bare["bundle"] is None


def test_minimize_reports_a_minimum_beyond_max_run_and_refuses_a_bad_limit(tmp_path):
    # a twisted start (rim slope 0.5: runs of 0.1 Delta0 per layer) against a limit of 1e-4
    build = ["build", "--R", "2", "--length-ratio", "2", "--seed-n", "0", "--seed-A", "0.5", "-o", "b.data"]
    assert _cli(*build, cwd=tmp_path).returncode == 0
    args = ["minimize", "b.data", "--gamma", "300", "--json", "-o", "m.data"]
    r = _cli(*args, "--max-run", "1e-4", "--max-run-patience", "1", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["stop_criterion"] == "max run" and out["converged"] is False and out["max_run"] > 1e-4
    _refused(_cli(*args, "--max-run", "0", cwd=tmp_path), "minimizer.max_run", "> 0")
    # the L-BFGS settings: the deck has them, bad ones are named before anything runs
    r = _cli(
        *args,
        "--memory",
        "5",
        "--coarse",
        "none",
        "--dmax",
        "1e-3",
        "--maxiter",
        "3",
        "--ftol",
        "0",
        "--etol",
        "0",
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["stop_criterion"] == "max iterations" and out["iterations"] == 3
    moved = np.abs(read_bundle(tmp_path / "m.data").xy - read_bundle(tmp_path / "b.data").xy).max()
    assert moved <= 3e-3 * (1 + 1e-9)
    _refused(_cli(*args, "--coarse", "two", cwd=tmp_path), "minimizer.coarse = 'two'", "0 .. 16")
    _refused(_cli(*args, "--memory", "0", cwd=tmp_path), "minimizer.memory = 0", "1 .. 100")
    _refused(_cli(*args, "--dmax", "-1", cwd=tmp_path), "minimizer.dmax = -1", "> 0")


def test_a_lammps_written_minimum_knows_its_bundle_from_its_topology(tmp_path):
    # the sweep's step_KKKK.data come from LAMMPS write_data (no records); their topology has them
    proc = _cli("build", "--R", "2", "--length-ratio", "2", "-o", "b.data", cwd=tmp_path)
    assert proc.returncode == 0
    r = _cli(
        "minimize",
        "b.data",
        "--gamma",
        "300",
        "--min-style",
        "cg",
        "--maxiter",
        "20",
        "-o",
        "m.data",
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    _strip_records(tmp_path / "m.data", tmp_path / "step.data")
    (tmp_path / "step.topology").write_text((tmp_path / "m.topology").read_text())
    out = json.loads(_cli("energy", "step.data", "--gamma", "300", "--json", cwd=tmp_path).stdout)
    assert out["R"] == 2.0
    _refused(_cli("energy", "step.data", "--gamma", "300", "--R", "3", cwd=tmp_path), "R = 3.0", "R = 2")


# ---- topologies of other bundles --------------------------------------------------------


@pytest.mark.parametrize("case", ["fingerprint", "records", "distances", "random pairs", "edited"])
def test_topology_of_another_bundle_is_refused_everywhere(tmp_path, case):
    for rd in ("1", "0.5"):
        assert _cli("build", "--R", "3", "--rd", rd, "-o", f"rd{rd}.data", cwd=tmp_path).returncode == 0
    data, topo = tmp_path / "rd1.data", tmp_path / "other.topology"
    words = ["other.topology", "does not belong", "rd1.data"]
    if case == "fingerprint":  # same N_f and N_v, r_d = 0.5 instead of 1
        topo.write_text((tmp_path / "rd0.5.topology").read_text())
        words.append("fingerprint")
    elif case == "records":  # the data file's fingerprint line removed
        topo.write_text((tmp_path / "rd0.5.topology").read_text())
        data.write_text("".join(ln for ln in data.read_text().splitlines(True) if "fingerprint" not in ln))
        words.append("r_d")
    elif case == "distances":  # neither file records anything
        _strip_records(tmp_path / "rd0.5.topology", topo)
        _strip_records(tmp_path / "rd1.data", data)
        words.append("2 Delta0")
    elif case == "random pairs":
        b = read_bundle(data)
        rng = np.random.default_rng(3)
        p = np.unique(np.sort(rng.choice(b.n_filaments, (len(b.pairs), 2)), axis=1), axis=0)
        p = p[p[:, 0] < p[:, 1]] + 1
        topo.write_text(f"{b.n_filaments} {b.n_layers}\n" + "".join(f"{i} {j}\n" for i, j in p))
    else:  # the data file's own topology with one pair changed
        text = (tmp_path / "rd1.topology").read_text().splitlines(True)
        last = text[-1].split()
        text[-1] = f"{last[0]} {int(last[1]) - 1}\n" if int(last[1]) - 1 > int(last[0]) else "1 27\n"
        topo.write_text("".join(text))
        words = ["other.topology", "edited"]
    before = _listing(tmp_path)
    for args in (
        ["energy", data.name, "--gamma", "100"],
        ["energy", data.name, "--gamma", "100", "--engine", "lammps"],
        ["minimize", data.name, "--gamma", "100", "-o", "never.data"],
        ["analyze", data.name, "--json"],
    ):
        _refused(_cli(*args, "--topology", topo.name, cwd=tmp_path), *words)
    assert _listing(tmp_path) == before


# ---- broken data files ------------------------------------------------------------------


@pytest.mark.parametrize("engine", ["reference", "lammps"])
def test_nan_coordinate_is_refused(built, engine):
    lines = (built / "b.data").read_text().splitlines(True)
    k = next(i for i, ln in enumerate(lines) if ln.startswith("Atoms")) + 2 + 40  # atom 41
    f = lines[k].split()
    lines[k] = " ".join(f[:3] + ["nan"] + f[4:]) + "\n"
    (built / "n.data").write_text("".join(lines))
    (built / "n.topology").write_text((built / "b.topology").read_text())
    before = _listing(built)
    _refused(
        _cli("energy", "n.data", "--gamma", "100", "--engine", engine, cwd=built),
        "n.data",
        "atom 41",
        "nan",
        "allowed: finite",
    )
    _refused(_cli("minimize", "n.data", "--gamma", "100", "-o", "m.data", cwd=built), "n.data", "atom 41")
    assert _listing(built) == before


def test_truncated_data_file_is_refused(built):
    text = (built / "b.data").read_text()
    (built / "t.topology").write_text((built / "b.topology").read_text())
    for cut in (200, 2000, 2005, 40000, 60000, len(text) - 40):
        (built / "t.data").write_text(text[:cut])
        proc = _cli("energy", "t.data", "--gamma", "100", cwd=built)
        _refused(proc, "data file t.data")
        assert re.search(r"truncated|no atom count", proc.stderr), proc.stderr


def test_missing_data_file_is_named(built):
    _refused(
        _cli("energy", "missing.data", "--gamma", "100", cwd=built), "data file missing.data does not exist"
    )


# ---- output paths -----------------------------------------------------------------------


@pytest.mark.parametrize(
    "output, words",
    [
        ("b.data/x.data", ["-o", "b.data is a file"]),
        ("/proc/lmpbundle-x.data", ["-o", "no file can be written in /proc"]),
        (".", ["-o", "not a directory"]),
    ],
)
def test_unwritable_outputs_are_refused_before_any_work(built, output, words):
    before = _listing(built)
    _refused(_cli("build", "--R", "3", "-o", output, cwd=built), *words)
    proc = _cli("minimize", "b.data", "--gamma", "100", "--json", "-o", output, cwd=built)
    _refused(proc, *words)
    assert proc.stdout == ""  # refused before minimising
    assert _listing(built) == before


# ---- sizes: estimated before building -----------------------------------------------------


def test_footprint_estimate_counts_filaments_and_refuses_what_cannot_fit(tmp_path):
    for defect, R in (("5", 3), ("7", 4), ("none", 4), ("5", 10)):
        fp = footprint(defect, R, 2.0, 0.2)
        assert fp.n_filaments == pytest.approx(disclination(R, defect).n_filaments, rel=0.12)
        assert fp.n_layers == extrude(disclination(R, defect), R, 2.0, 0.2).n_layers
    proc = _cli("build", "--R", "1000", "-o", "huge.data", cwd=tmp_path)
    _refused(proc, "--R = 1000", "TB of memory", "available", "of disk", "would take", "allowed")
    assert _listing(tmp_path) == []
    with pytest.raises(InputError, match=r"bundle.R = 100.0 is invalid.*TB of memory per task.*available"):
        parse_config({"bundle": {"R": 100.0, "length_ratio": 1000.0, "l0": 0.2}})


# ---- command-line ranges ------------------------------------------------------------------


@pytest.mark.parametrize(
    "args, words",
    [
        (["--seed-n", "1", "--seed-A", "-5"], ["seed A = -5.0", "0 <= A <= 2"]),
        (["--seed-n", "1", "--seed-A", "1e6"], ["seed A = 1000000.0", "0 <= A <= 2"]),
        (["--seed-n", "-1"], ["seed n = -1", "0 <= n <= 100"]),
        (["--seed-n", "101"], ["seed n = 101", "0 <= n <= 100"]),
    ],
)
def test_build_seed_ranges_are_the_configs(tmp_path, args, words):
    _refused(_cli("build", "--R", "3", *args, "-o", "s.data", cwd=tmp_path), *words)
    assert _listing(tmp_path) == []


def test_eps_is_named_not_the_derived_B(built):
    proc = _cli("energy", "b.data", "--gamma", "100", "--eps", "-1", cwd=built)
    _refused(proc, "eps = -1.0", "eps > 0")
    assert "B =" not in proc.stderr


def test_more_ranks_than_cores_are_refused(built):
    n = available_cores() + 1
    before = _listing(built)
    for args in (
        ["minimize", "b.data", "--gamma", "100", "--min-style", "cg", "-o", "m.data"],
        ["energy", "b.data", "--gamma", "100", "--engine", "lammps"],
    ):
        _refused(_cli(*args, "--np", n, cwd=built), f"np = {n}", f"1 <= np <= {n - 1}", "cores")
    assert _listing(built) == before


# ---- configurations: refused before anything is written ------------------------------------

TINY = """
name = "tiny"
[bundle]
defects = "5"
R = 2.0
length_ratio = 2.0
l0 = 0.25
[protocol]
seeds = [1]
amplitude = 0.3
[protocol.gamma]
start = 1000.0
stop = 100.0
steps = 2
[minimizer]
style = "lbfgs"   # test_session_deck_says_python_drives_the_minimisation reads its session deck
etol = 1e-10
"""


@pytest.mark.parametrize(
    "edit, words",
    [
        (("R = 2.0", "R = [3.0, 3.0]"), ["bundle.R", "distinct"]),
        (("l0 = 0.25", "l0 = [0.25, 0.2, 0.25]"), ["bundle.l0", "distinct"]),
        (
            ('defects = "5"', "defects = [[0.0, 0.0, 1], [0.0, 0.0, 1]]"),
            ["bundle.defects", "R = 2", "allowed"],
        ),
    ],
)
def test_bad_scans_and_defects_leave_nothing(tmp_path, edit, words):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(TINY.replace(*edit))
    _refused(_cli("run", "bad.toml", "--out", "rd", "--quiet", cwd=tmp_path), *words)
    assert _listing(tmp_path) == ["bad.toml"]


# ---- a tiny real run: analysis, figures, files ----------------------------------------------


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    cfg = parse_config(tomllib.loads(TINY), source_text=TINY)
    out = tmp_path_factory.mktemp("runs") / cfg.name
    assert not execute(cfg, out, quiet=True).failed
    return out


def test_plot_step_beyond_the_last_is_refused_before_anything(tiny_run):
    before = _listing(tiny_run)
    _refused(_cli("plot", tiny_run, "--step", "99", cwd=tiny_run), "--step = 99", "-3 <= step < 3", "n1")
    assert _listing(tiny_run) == before


def test_nothing_to_analyse_prints_no_empty_progress(tiny_run):
    analyze_run(tiny_run, quiet=True)
    for args in (["analyze", tiny_run], ["plot", tiny_run, "--out", tiny_run / "figs"]):
        proc = _cli(*args, cwd=tiny_run)
        assert proc.returncode == 0, proc.stderr
        assert "0/0" not in proc.stderr + proc.stdout


def test_results_datasets_have_units_and_text_is_str(tiny_run):
    analyze_run(tiny_run, quiet=True)
    missing = []
    with h5py.File(tiny_run / "results.h5", "r") as f:
        f.visititems(
            lambda k, v: missing.append(k) if isinstance(v, h5py.Dataset) and "units" not in v.attrs else None
        )
        assert (
            f["tasks/n1/E_total"].attrs["units"] == "energy"
            and f["analysis/n1/keff_mid"].attrs["units"] == "1 / Delta0^2"
        )
    assert missing == []
    t = storage.read_results(tiny_run)["tasks"]["n1"]
    assert all(type(s) is str for s in t["stop_criterion"]) and all(
        type(s) is str for s in t["stage_criteria"]
    )
    _, last, _ = storage.task_progress(tiny_run / "results.h5", "n1")
    assert type(last["stop_criterion"]) is str


def test_session_deck_says_python_drives_the_minimisation(tiny_run):
    head = (tiny_run / "tasks" / "n1" / "session_0000.in").read_text().splitlines()[:8]
    assert any("Python drives the minimisation" in ln for ln in head) and all(
        ln.startswith("#") for ln in head[:7]
    )


def test_an_unreliable_tilt_fit_is_not_ok_and_the_figure_says_so(tiny_run):
    # the 7-fold fit: gamma_c = 949 +- 18,112 over gamma 300 .. 3000
    ok, reason = tilt_fit_verdict([0.2, 100.0, 949.0], [0.01, 10.0, 18112.0], 2700.0)
    assert not ok and "gamma_c = 949" in reason and "exceeds" in reason
    assert tilt_fit_verdict([0.42, 20.6, 8e-24], [0.004, 6.8, 8.6], 24975.0) == (
        True,
        "",
    )  # gamma_c at its bound 0
    # a saturated tilt (no onset in the range): zeta and gamma_c are not determined
    gamma = np.geomspace(300, 3000, 6)
    fit = fit_tilt(gamma, np.array([0.1, 0.12, 0.11, 0.13, 0.12, 0.125]))
    assert not fit.ok and "exceeds" in fit.reason
    # a clean onset is ok
    assert fit_tilt(np.geomspace(50, 5e4, 30), tilt_model(np.geomspace(50, 5e4, 30), 0.35, 800.0, 300.0)).ok
    notes = tilt_fit_notes(storage.read_results(tiny_run), {"n1": fit.as_dict()})
    assert len(notes) == 1 and notes[0].startswith("n = 1: no reliable fit") and "exceeds" in notes[0]


# ---- round-off is not twist ------------------------------------------------------------------


def test_round_off_tilt_counts_no_reversals(tmp_path, rng):
    b = extrude(hexagonal_disk(4), 4, 2.0, 0.2)
    assert an.twist_reversals(b.xy, b.l0) == 0
    noisy = b.xy + rng.normal(0, 1e-9, b.xy.shape)
    assert np.degrees(mean_tilt(noisy, b.l0)) < 1e-6
    assert an.twist_reversals(noisy, b.l0) == 0
    # the real case: LAMMPS + the Python L-BFGS minimum of the straight 5-fold bundle (tilt ~4e-6
    # degrees of round-off)
    assert _cli("build", "--R", "3", "--length-ratio", "2", "-o", "s.data", cwd=tmp_path).returncode == 0
    minimum = _cli(
        "minimize", "s.data", "--gamma", "1000", "--min-style", "lbfgs", "-o", "m.data", cwd=tmp_path
    )
    assert minimum.returncode == 0
    out = json.loads(_cli("analyze", "m.data", "--json", cwd=tmp_path).stdout)
    assert 0 < out["mean_tilt_deg"] < 1e-4 and out["reversals"] == 0


# ---- messages and files ------------------------------------------------------------------------


def test_python_dash_m_lmpbundle_and_the_demo_help(tmp_path):
    proc = _cli("--help", cwd=tmp_path)
    assert proc.returncode == 0 and "Usage: lmpbundle" in proc.stdout
    n_demo = len(list((Path(__file__).parent.parent / "lmpbundle" / "configs").glob("demo-*.toml")))
    demo = _cli("demo", "--help", cwd=tmp_path).stdout
    assert f"the {n_demo} demo runs" in " ".join(demo.split())


def test_build_says_topological_charge(tmp_path):
    proc = _cli("build", "--defect", "7", "--R", "3", "-o", "b.data", cwd=tmp_path)
    assert "topological charge -1" in proc.stdout and "net charge" not in proc.stdout


@pytest.mark.parametrize("style", ["lbfgs", "cg"])
def test_minimize_writes_the_title_records_and_box_margin(built, style):
    r = _cli("minimize", "b.data", "--gamma", "100", "--min-style", style, "-o", "out/m.data", cwd=built)
    assert r.returncode == 0, r.stderr
    lines = (built / "out" / "m.data").read_text().splitlines()
    assert lines[0].startswith(f"lmpbundle minimum ({style}") and "b.data" in lines[0]
    assert lines[1].startswith("# lmpbundle bundle:") and lines[2].startswith(
        "# lmpbundle topology fingerprint:"
    )
    m = read_bundle(built / "out" / "m.data")
    assert m.info == read_bundle(built / "b.data").info
    box = {
        ln.split()[-1]: [float(v) for v in ln.split()[:2]]
        for ln in lines
        if ln.endswith(("xhi", "yhi", "zhi"))
    }
    np.testing.assert_allclose(box["xhi"], [m.xy[..., 0].min() - 5, m.xy[..., 0].max() + 5], rtol=1e-14)
    np.testing.assert_allclose(box["yhi"], [m.xy[..., 1].min() - 5, m.xy[..., 1].max() + 5], rtol=1e-14)
    np.testing.assert_allclose(box["zhi"], [-0.1, m.length + 0.1], rtol=1e-14)


def test_data_and_dump_files_open_in_ovito(tiny_run):
    ovito_io = pytest.importorskip(
        "ovito.io", reason="OVITO's Python module (pip install ovito) is not installed"
    )
    d = tiny_run / "tasks" / "n1"
    b = read_bundle(d / "initial.data")
    nf, nv = b.n_filaments, b.n_layers
    data = ovito_io.import_file(str(d / "initial.data"), atom_style="molecular").compute()
    assert data.particles.count == nf * nv
    assert data.particles.bonds.count == nf * (nv - 1) and data.particles.angles.count == nf * (nv - 2)
    assert len(np.unique(data.particles["Molecule Identifier"])) == nf
    np.testing.assert_allclose(
        np.asarray(data.particles.positions), b.positions3d().reshape(-1, 3), atol=1e-12
    )
    dump = ovito_io.import_file(str(d / "step_0002.dump")).compute()
    assert dump.particles.count == nf * nv
    assert len(np.unique(dump.particles["Molecule Identifier"])) == nf
    order = np.argsort(np.asarray(dump.particles["Particle Identifier"]))
    xy = storage.read_results(tiny_run, positions=True)["tasks"]["n1"]["positions"][2]
    np.testing.assert_allclose(np.asarray(dump.particles.positions)[order, :2], xy.reshape(-1, 2), atol=1e-12)
