"""Sweeps end to end: config validation, run directories, results.h5, resume after SIGKILL."""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import h5py
import numpy as np
import pytest

from lmpbundle.analysis.fits import lowest_at_each_gamma
from lmpbundle.analysis.run import analyze_run
from lmpbundle.energy import reference
from lmpbundle.energy.model import Model, metastable_previous
from lmpbundle.errors import InputError
from lmpbundle.geometry.bundle import SEED_AMPLITUDE, closest_approach, extrude, mean_tilt
from lmpbundle.geometry.crosssection import disclination
from lmpbundle.lammps import environment
from lmpbundle.lammps.datafiles import read_bundle
from lmpbundle.minimize.settings import Minimizer
from lmpbundle.workflow.config import load_config, parse_config
from lmpbundle.workflow.protocols import (
    KICK_END,
    OVERLAP,
    minimize_rigid_checked,
    reference_cohesion,
    richardson,
)
from lmpbundle.workflow.storage import read_results
from lmpbundle.workflow.sweep import check_existing, execute, versions

TINY = """
name = "tiny"
[bundle]
defects = "5"
R = 2.0
length_ratio = 2.0
l0 = 0.2
[protocol]
seeds = [0, 1]
amplitude = 0.2
[protocol.gamma]
start = 1000.0
stop = 100.0
steps = 2
spacing = "log"
[minimizer]
etol = 1e-10
[resources]
parallel_runs = 2
"""


def _config(tmp_path, text=TINY, name="cfg.toml"):
    p = tmp_path / name
    p.write_text(text)
    return load_config(p)


INPUTS = {
    "lbfgs": ("job_0000.json", "session_0000.in"),
    "cg": ("deck_0000.in",),
    "bundle/lbfgs": ("deck_0000.in",),
}


@pytest.mark.parametrize("style", ["lbfgs", "cg", "bundle/lbfgs"])
def test_tiny_sweep_end_to_end(tmp_path, style):
    cfg = _config(tmp_path, TINY.replace("[minimizer]", f'[minimizer]\nstyle = "{style}"'))
    out = tmp_path / "run"
    summary = execute(cfg, out, quiet=True)
    assert not summary.failed and summary.computed_steps == 6
    res = read_results(out, positions=True)
    assert set(res["tasks"]) == {"n0", "n1"}
    assert res["attrs"]["versions"]["lammps"] == "2025.7.22.4.0"
    assert "numpy" in res["attrs"]["versions"] and "lmpbundle" in res["attrs"]["versions"]
    for name, t in res["tasks"].items():
        np.testing.assert_allclose(t["gamma"], [1000.0, np.sqrt(1000.0 * 100.0), 100.0], rtol=1e-12)
        np.testing.assert_allclose(t["B"], 2 * 1.0 * 2.0**2 / (t["gamma"] * 0.2), rtol=1e-12)
        assert t["converged"].all(), t["stop_criterion"]
        assert np.all(t["evaluations"] >= t["iterations"]) and np.all(t["iterations"] > 0)
        # every stored minimum scores its stored energies in the independent numpy reference
        for k in range(3):
            m = Model(B=t["B"][k], eps=1.0, l0=0.2)
            e = reference.energy(t["positions"][k], t["pairs"], m)
            assert e.E_bend == pytest.approx(t["E_bend"][k], rel=1e-10)
            assert e.E_coh == pytest.approx(t["E_coh"][k], rel=1e-10)
            assert t["E_total"][k] == pytest.approx(t["E_bend"][k] + t["E_coh"][k], rel=1e-12)
            # the data file of the minimum holds the same positions
            back = read_bundle(out / "tasks" / name / f"step_{k:04d}.data")
            np.testing.assert_allclose(back.xy, t["positions"][k], atol=1e-14)
    for f in ("config.toml", "config.resolved.json", "tasks/n0/step_0002.dump") + tuple(
        f"tasks/n0/{name}" for name in INPUTS[style]
    ):
        assert (out / f).exists(), f
    # re-running a finished run computes nothing
    again = execute(cfg, out, quiet=True)
    assert again.computed_steps == 0
    # a results file left unreadable (killed mid-write) is rebuilt from the step files
    before = _datasets(out / "results.h5")
    (out / "results.h5").write_bytes(b"\x89HDF garbage")
    rebuilt = execute(cfg, out, quiet=True)
    assert rebuilt.computed_steps == 0
    after = _datasets(out / "results.h5")
    assert before.keys() == after.keys() and all(np.array_equal(before[k], after[k]) for k in before)
    # a kill in the middle of a write leaves the write marker (and a file that may still open but
    # not take the next write): rebuilt as well
    (out / "results.h5.writing").touch()
    with pytest.raises(InputError, match="rebuilds results.h5"):
        analyze_run(out, quiet=True)
    assert execute(cfg, out, quiet=True).computed_steps == 0
    assert not (out / "results.h5.writing").exists()
    after = _datasets(out / "results.h5")
    assert before.keys() == after.keys() and all(np.array_equal(before[k], after[k]) for k in before)
    with pytest.raises(InputError, match="different configuration: protocol.gamma"):
        other = TINY.replace("[minimizer]", f'[minimizer]\nstyle = "{style}"').replace(
            "steps = 2", "steps = 3"
        )
        execute(_config(tmp_path, other, "other.toml"), out, quiet=True)
    # a run written before minimizer.memory existed ran with 8 pairs, the default: it resumes,
    # and memory = 16 is refused by name
    resolved = json.loads((out / "config.resolved.json").read_text())
    del resolved["minimizer"]["memory"]
    (out / "config.resolved.json").write_text(json.dumps(resolved))
    assert execute(cfg, out, quiet=True).computed_steps == 0
    more_text = TINY.replace("[minimizer]", f'[minimizer]\nstyle = "{style}"\nmemory = 16')
    with pytest.raises(InputError, match=r"minimizer.memory \(8 in the run, 16 here\)"):
        execute(_config(tmp_path, more_text, "memory16.toml"), out, quiet=True)
    # a run written before minimizer.max_run existed had no limit: resuming it with one is
    # refused by name
    del resolved["minimizer"]["max_run"]
    (out / "config.resolved.json").write_text(json.dumps(resolved))
    with pytest.raises(InputError, match=r"minimizer.max_run \(None in the run, 1.0 here\)"):
        execute(cfg, out, quiet=True)
    # one written before minimizer.coarse existed: bundle/lbfgs ran without the coarse correction
    # (resumed with coarse = "none", refused by name with the default); the other styles have none
    resolved["minimizer"]["max_run"] = 1.0
    del resolved["minimizer"]["coarse"]
    (out / "config.resolved.json").write_text(json.dumps(resolved))
    if style == "bundle/lbfgs":
        with pytest.raises(InputError, match=r"minimizer.coarse \(None in the run, 4 here\)"):
            execute(cfg, out, quiet=True)
        cfg = _config(tmp_path, TINY.replace("[minimizer]", '[minimizer]\ncoarse = "none"'), "plain.toml")
    assert execute(cfg, out, quiet=True).computed_steps == 0


def test_lbfgs_minima_are_at_or_below_the_decks_cg(tmp_path):
    # the deck's cg + hftn polish and lmpbundle's L-BFGS, from the same seeds along the same path,
    # both to etol = 1e-12. Measured: equal to 1e-7 at 3 of 6 steps; at the others cg + hftn stopped
    # on its energy tolerance 1e-4 .. 1 (relative) above, at points from which L-BFGS descends further
    runs = {}
    for style in ("lbfgs", "cg"):
        out = tmp_path / style
        text = TINY.replace("etol = 1e-10", f'etol = 1e-12\nstyle = "{style}"')
        execute(_config(tmp_path, text, f"{style}.toml"), out, quiet=True)
        runs[style] = read_results(out, positions=True)["tasks"]
    agree = 0
    for name in ("n0", "n1"):
        a, b = runs["lbfgs"][name], runs["cg"][name]
        assert np.all(a["E_total"] <= b["E_total"] * (1 + 1e-7))  # 1e-7: the kinks of E_coh
        same = np.abs(a["E_total"] - b["E_total"]) <= 1e-6 * b["E_total"]
        np.testing.assert_allclose(a["mean_tilt"][same], b["mean_tilt"][same], atol=1e-3)
        agree += same.sum()
        assert np.all(a["evaluations"] * 5 < b["evaluations"])  # measured: 30-100x fewer
    assert agree >= 3


RESUME = """
name = "resume"
[bundle]
defects = "5"
R = 3.0
length_ratio = 4.0
[protocol]
seeds = [1]
[protocol.gamma]
start = 20000.0
stop = 20.0
steps = 5
[minimizer]
etol = 1e-10
"""


def _lmpbundle(*args):
    return [sys.executable, "-c", "from lmpbundle.cli import main; main()", *args]


def _datasets(path):
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda k, v: out.__setitem__(k, v[()]) if isinstance(v, h5py.Dataset) else None)
    return out


@pytest.mark.parametrize(
    "style, inputs",
    [
        ("lbfgs", "job_*.json"),
        # the same deck path as bundle/lbfgs, with a LAMMPS min_style and its hftn polish (slow)
        pytest.param("cg", "deck_*.in", marks=pytest.mark.slow),
        ("bundle/lbfgs", "deck_*.in"),
    ],
)
def test_sigkill_then_resume_is_bitwise_identical(tmp_path, style, inputs):
    cfg_path = tmp_path / "resume.toml"
    cfg_path.write_text(RESUME + f'style = "{style}"\n')
    ref, cut = tmp_path / "uninterrupted", tmp_path / "killed"
    subprocess.run(_lmpbundle("run", str(cfg_path), "--out", str(ref), "--quiet"), check=True)

    proc = subprocess.Popen(_lmpbundle("run", str(cfg_path), "--out", str(cut), "--quiet"))
    marker = cut / "tasks" / "n1" / "step_0002.done"
    t0 = time.time()
    while not marker.exists() and proc.poll() is None and time.time() - t0 < 300:
        time.sleep(0.01)
    assert proc.poll() is None, "the sweep finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    time.sleep(0.5)  # LAMMPS dies with its parent (PDEATHSIG)
    assert not (cut / "tasks" / "n1" / "step_0005.done").exists()
    done_before = sorted(p.name for p in (cut / "tasks" / "n1").glob("*.done"))
    assert 3 <= len(done_before) < 6

    subprocess.run(_lmpbundle("run", str(cfg_path), "--out", str(cut), "--quiet"), check=True)
    # nothing finished was recomputed: the resumed deck (job) starts after the last complete step
    decks = sorted(p.name for p in (cut / "tasks" / "n1").glob(inputs))
    assert decks[0] == inputs.replace("*", "0000") and len(decks) == 2
    assert int(re.search(r"_(\d{4})\.", decks[1]).group(1)) >= len(done_before)
    a, b = _datasets(ref / "results.h5"), _datasets(cut / "results.h5")
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k], b[k]), k


@pytest.mark.parametrize(
    "edit, field",
    [
        (
            "R = 2.0",
            "bundle.R",
        ),
        ('defects = "5"', "bundle.defects"),
        ("length_ratio = 2.0", "bundle.length_ratio"),
        ("l0 = 0.2", "bundle.l0"),
        ("seeds = [0, 1]", "protocol.seeds"),
        ("amplitude = 0.2", "protocol.amplitude"),
        ("start = 1000.0", "protocol.gamma.start"),
        ("steps = 2", "protocol.gamma.steps"),
        ('spacing = "log"', "protocol.gamma.spacing"),
        ("etol = 1e-10", "minimizer.etol"),
        ("parallel_runs = 2", "resources.parallel_runs"),
    ],
)
def test_invalid_values_name_the_field_and_write_nothing(tmp_path, edit, field):
    bad = {
        "R = 2.0": "R = -1.0",
        'defects = "5"': 'defects = "6"',
        "length_ratio = 2.0": "length_ratio = 0",
        "l0 = 0.2": "l0 = 2.0",
        "seeds = [0, 1]": "seeds = [-1]",
        "amplitude = 0.2": 'amplitude = "big"',
        "start = 1000.0": "start = -5.0",
        "steps = 2": "steps = 2.5",
        'spacing = "log"': 'spacing = "cubic"',
        "etol = 1e-10": "etol = 2.0",
        "parallel_runs = 2": "parallel_runs = 0",
    }[edit]
    p = tmp_path / "bad.toml"
    p.write_text(TINY.replace(edit, bad))
    out = tmp_path / "never"
    proc = subprocess.run(_lmpbundle("run", str(p), "--out", str(out)), capture_output=True, text=True)
    assert proc.returncode == 2
    assert field in proc.stderr and "allowed" in proc.stderr
    assert not out.exists()


def test_lbfgs_runs_on_one_rank_without_polish():
    with pytest.raises(InputError, match="resources.ranks_per_run.*1 with minimizer.style = lbfgs"):
        parse_config({"minimizer": {"style": "lbfgs"}, "resources": {"ranks_per_run": 2}})
    with pytest.raises(InputError, match="minimizer.polish.*none with minimizer.style = lbfgs"):
        parse_config({"minimizer": {"style": "lbfgs", "polish": "hftn"}})
    cg = parse_config({"minimizer": {"style": "cg"}, "resources": {"ranks_per_run": 2}}).minimizer
    assert cg.polish == "hftn" and not cg.in_process
    # the default: the same L-BFGS inside LAMMPS, on any number of ranks, no polish
    default = parse_config({"resources": {"ranks_per_run": 2}})
    assert default.minimizer.style == "bundle/lbfgs" and default.minimizer.polish is None
    assert not default.minimizer.in_process and default.resources.ranks_per_run == 2


@pytest.mark.parametrize(
    "settings, field",
    [
        ({"etol": 2.0}, "minimizer.etol"),
        ({"ftol": "small"}, "minimizer.ftol"),
        ({"maxiter": 2.5}, "minimizer.maxiter"),
        ({"memory": 0}, "minimizer.memory"),
        ({"memory": 101}, "minimizer.memory"),
        ({"max_run": 0.0}, "minimizer.max_run"),
        ({"max_run": "far"}, "minimizer.max_run"),
        ({"max_run_patience": 0}, "minimizer.max_run_patience"),
        ({"coarse": 17}, "minimizer.coarse"),
        ({"coarse": "all"}, "minimizer.coarse"),
        ({"dmax": 0.0}, "minimizer.dmax"),
        ({"dmax": "short"}, "minimizer.dmax"),
        ({"style": "lbfgs", "dmax": 0.1}, "minimizer.dmax"),
        ({"style": "bfgs"}, "minimizer.style"),
        ({"style": "cg", "polish": "cg2"}, "minimizer.polish"),
    ],
)
def test_minimizer_settings_are_checked_once_under_one_name(settings, field):
    # the same message from a configuration and from the settings type itself (lmpbundle minimize, benchmarks)
    with pytest.raises(InputError) as from_config:
        parse_config({"minimizer": settings})
    with pytest.raises(InputError) as direct:
        Minimizer(**settings)
    assert str(from_config.value) == str(direct.value) and str(direct.value).startswith(f"{field} = ")
    assert Minimizer("cg").polish == "hftn" and Minimizer("cg", polish="none").polish is None
    assert Minimizer("fire", maxiter=7).maxiter == 7 and isinstance(Minimizer(etol=0).etol, float)
    assert Minimizer(dmax="none").dmax is None and Minimizer(dmax=1).dmax == 1.0


def test_unknown_keys_and_core_budget(tmp_path):
    with pytest.raises(InputError, match="unknown key 'Radius'.*allowed"):
        parse_config({"bundle": {"Radius": 3}})
    with pytest.raises(InputError, match="protocol.gamma.direction"):
        parse_config({"protocol": {"gamma": {"start": 1.0, "stop": 10.0, "steps": 2, "direction": "down"}}})
    cfg = _config(tmp_path, TINY.replace("parallel_runs = 2", "parallel_runs = 64"))
    with pytest.raises(InputError, match="ranks_per_run \\* resources.parallel_runs"):
        execute(cfg, tmp_path / "no", quiet=True)
    assert not (tmp_path / "no").exists()


def test_a_return_leg_comes_back_through_the_same_values_onto_the_same_minima(tmp_path):
    # the tiny bundle's uniform twist is its only minimum at these gamma: down to 100 and back up
    # to 1000 from the last minimum, each value's two minima agree within what the energy test
    # leaves (a few 1e-8 at etol 1e-10; another branch would differ by 1e-3 and more)
    text = TINY.replace("seeds = [0, 1]", "seeds = [0]").replace(
        'spacing = "log"', 'spacing = "log"\nreturn_to = 1000.0'
    )
    out = tmp_path / "run"
    summary = execute(_config(tmp_path, text), out, quiet=True)
    assert not summary.failed and summary.computed_steps == 5
    t = read_results(out)["tasks"]["n0"]
    np.testing.assert_allclose(t["gamma"], [1000.0, np.sqrt(1e5), 100.0, np.sqrt(1e5), 1000.0], rtol=1e-12)
    assert t["converged"].all()
    np.testing.assert_allclose(t["E_total"][3:], t["E_total"][1::-1], rtol=1e-6)
    np.testing.assert_allclose(t["mean_tilt"][3:], t["mean_tilt"][1::-1], rtol=1e-3)
    # the analyses take the lower minimum of each value once: three points, too few for a fit;
    # a converged minimum before a lower one that is not
    assert "got 3 points" in analyze_run(out, quiet=True).fits["n0"]["reason"]
    low = int(np.argmin(t["E_total"][[1, 3]])) * 2 + 1
    assert lowest_at_each_gamma(t["gamma"], t["E_total"], t["converged"]).tolist() == [
        0 if t["E_total"][0] <= t["E_total"][4] else 4,
        low,
        2,
    ]
    unresolved = t["converged"].copy()
    unresolved[low] = False
    assert lowest_at_each_gamma(t["gamma"], t["E_total"], unresolved)[1] == 4 - low
    for bad, allowed in ((100.0, "before its last"), (500.0, "one of the path's values")):
        with pytest.raises(InputError, match=f"protocol.gamma.return_to = {bad}.*{allowed}"):
            parse_config(
                {"protocol": {"gamma": {"start": 1000.0, "stop": 100.0, "steps": 2, "return_to": bad}}}
            )


def test_a_longer_path_extends_a_finished_run_bit_for_bit(tmp_path):
    # a return leg added to a finished sweep goes on from its last minimum, as one run would have
    text = TINY.replace("seeds = [0, 1]", "seeds = [0]")
    longer = text.replace('spacing = "log"', 'spacing = "log"\nreturn_to = 1000.0')
    out = tmp_path / "run"
    assert execute(_config(tmp_path, text), out, quiet=True).computed_steps == 3
    assert execute(_config(tmp_path, longer, "longer.toml"), out, quiet=True).computed_steps == 2
    assert "lengthens the gamma path: 3 -> 5 steps" in (out / "run.log").read_text()
    fresh = tmp_path / "fresh"
    assert execute(_config(tmp_path, longer, "fresh.toml"), fresh, quiet=True).computed_steps == 5
    a, b = (
        read_results(out, positions=True)["tasks"]["n0"],
        read_results(fresh, positions=True)["tasks"]["n0"],
    )
    assert a["attrs"]["n_steps_planned"] == 5
    for k in ("gamma", "E_total", "E_coh", "evaluations", "positions"):
        assert np.array_equal(a[k], b[k]), k
    # a path whose first values differ is another configuration
    with pytest.raises(InputError, match="different configuration: protocol.gamma"):
        execute(
            _config(tmp_path, longer.replace("stop = 100.0", "stop = 90.0"), "other.toml"),
            out,
            quiet=True,
        )


def test_non_converged_step_is_flagged_and_the_sweep_goes_on(tmp_path):
    text = TINY.replace("etol = 1e-10", 'etol = 0.0\nftol = 0.0\nmaxeval = 5\npolish = "none"')
    text = text.replace("seeds = [0, 1]", "seeds = [1]")
    summary = execute(_config(tmp_path, text), tmp_path / "run", quiet=True)
    assert not summary.failed
    t = read_results(tmp_path / "run")["tasks"]["n1"]
    assert len(t["gamma"]) == 3 and not t["converged"].any()
    assert set(t["stop_criterion"]) <= {"max force evaluations", "max iterations"}
    assert summary.non_converged == {"n1": [0, 1, 2]}


def test_rigid_protocol_straight_filaments_and_l0_scan(tmp_path):
    text = """
name = "rigid"
[bundle]
defects = "7"
R = 2.0
length_ratio = 1.0
l0 = [0.2, 0.1]
[protocol]
kind = "rigid"
seeds = [0]
amplitude = 0.1
[minimizer]
ftol = 1e-9
"""
    summary = execute(_config(tmp_path, text), tmp_path / "run", quiet=True)
    assert not summary.failed
    res = read_results(tmp_path / "run", positions=True)
    assert set(res["tasks"]) == {"l00.2-n0", "l00.1-n0"}
    for t in res["tasks"].values():
        xy = t["positions"][0]
        np.testing.assert_allclose(np.diff(xy, 2, axis=1), 0.0, atol=1e-12)  # straight lines
        assert t["E_bend"][0] == 0.0 and t["converged"][0]
        l0 = t["attrs"]["l0"]
        e = reference.energy(xy, t["pairs"], Model(B=0.0, l0=l0))
        assert e.E_coh == pytest.approx(t["E_coh"][0], rel=1e-12)
        assert t["E_coh"][0] < t["E_initial"][0]


def test_richardson_removes_a_linear_error():
    h = np.array([0.4, 0.2, 0.1])
    assert richardson(h, 3.0 + 2.5 * h) == pytest.approx(3.0, rel=1e-14)


def test_an_interrupted_rigid_step_resumes_after_its_last_start(tmp_path):
    # every start's and kick's minimum is stored as found: a rerun after losing the later ones
    # recomputes only those and repeats the uninterrupted step bit for bit (and so does a run
    # with no checkpoint at all)
    b = extrude(disclination(3.0, "7"), 3.0, 1.0, 0.2)
    calls = {"n": 0}
    ref = reference_cohesion(b, 1.0)

    def counted(xy):
        calls["n"] += 1
        return ref(xy)

    args = (b, 3.0, counted, Minimizer(etol=1e-10), 1, 0.3, 0.5)
    full, record = minimize_rigid_checked(*args, seed=0, checkpoint=tmp_path)
    n_full = calls["n"]
    stored = sorted(p.name for p in tmp_path.glob("rigid_*.npz"))
    assert stored[:2] == ["rigid_kick0-kick0.02.npz", "rigid_kick1-kick0.02.npz"]  # L / 2 = 1.5: uncapped
    for p in tmp_path.glob("rigid_*.npz"):
        if not p.name.startswith(("rigid_start0-", "rigid_start1-")):
            p.unlink()  # the interruption: lost during the third start
    calls["n"] = 0
    resumed, record2 = minimize_rigid_checked(*args, seed=0, checkpoint=tmp_path)
    assert 0 < calls["n"] < n_full
    assert np.array_equal(resumed.xy, full.xy) and _scalars(resumed) == _scalars(full)
    assert record2 == record
    plain, record3 = minimize_rigid_checked(*args, seed=0)
    assert np.array_equal(plain.xy, full.xy) and record3 == record


def test_rigid_kicks_move_a_long_bundles_ends_by_at_most_kick_end(tmp_path):
    # slopes of rms 0.02 would move the ends of this L = 24 bundle by 0.24 rms; the kick is
    # capped so that they move by KICK_END: 0.2 / 12 in slope, and no kicked state crosses
    b = extrude(disclination(3.0, "7"), 3.0, 8.0, 0.4)
    _, record = minimize_rigid_checked(
        b, 3.0, reference_cohesion(b, 1.0), Minimizer(etol=1e-10), 0, 0.3, 0.5, seed=0, checkpoint=tmp_path
    )
    kicks = sorted(tmp_path.glob("rigid_kick*.npz"))
    assert kicks and all(p.name.endswith(f"-kick{KICK_END / 12:.6g}.npz") for p in kicks)
    for p in kicks:
        with np.load(p) as f:
            assert closest_approach(f["xy"]) >= OVERLAP


def _scalars(result) -> dict:
    """A rigid result's fields but its positions."""
    return {k: v for k, v in vars(result).items() if k != "xy"}


def test_every_example_config_is_valid():
    examples = sorted((Path(__file__).parent.parent / "examples").glob("*.toml"))
    assert len(examples) == 9
    tasks = {p.stem: len(load_config(p).tasks()) for p in examples}
    assert tasks["fivefold-sweeps-paper"] == 7 and tasks["sevenfold-sweeps-paper"] == 5
    assert tasks["sevenfold-rigid-paper"] == 2 * 7 * 6 and tasks["fivefold-offcentre-paper"] == 10
    assert tasks["sevenfold-rigid-lean"] == 1
    five = load_config(Path(__file__).parent.parent / "examples" / "fivefold-sweeps-paper.toml")
    g = five.protocol.gamma.values
    assert len(g) == 51 and g[0] == 25000.0 and g[-1] == pytest.approx(0.25, rel=1e-12)
    np.testing.assert_allclose(np.diff(np.log(g)), np.log(1e-5) / 50, rtol=1e-10)


@pytest.mark.parametrize(
    "R, length_ratio, below, tilt_deg",
    [
        (3.0, 1.0, 0.95, 10.0),
        pytest.param(3.0, 12.0, 0.98, 5.0, marks=pytest.mark.slow),
        pytest.param(5.0, 12.0, 0.9999, 10.0, marks=pytest.mark.slow),
    ],
)
def test_rigid_sevenfold_breaks_the_symmetry_and_is_a_minimum(tmp_path, R, length_ratio, below, tilt_deg):
    """The untilted 7-fold bundle is a stationary point by symmetry; the starts and the kicks
    must find the tilted state below it (R = 3, L/R = 1; and L/R = 12, where the counter-twist
    start makes neighbours cross; at R = 5 the untilted state is a local minimum there, the
    tilted one 2.7e-4 lower), and no kick goes lower."""
    text = f"""
name = "rigid7"
[bundle]
defects = "7"
R = {R}
length_ratio = {length_ratio}
[protocol]
kind = "rigid"
pattern = "counter-twist"
amplitude = 0.3
counter_amplitude = 0.5
restarts = 1
[minimizer]
etol = 1e-10
"""
    summary = execute(_config(tmp_path, text), tmp_path / "run", quiet=True)
    assert not summary.failed
    assert not list((tmp_path / "run" / "tasks" / "n0").glob("rigid_*.npz"))  # checkpoints cleared
    t = read_results(tmp_path / "run", positions=True)["tasks"]["n0"]
    xy = t["positions"][0]
    straight = reference.energy(
        np.broadcast_to(xy.mean(axis=1, keepdims=True), xy.shape).copy(), t["pairs"], Model(B=0.0, l0=0.2)
    )
    relaxed_straight = reference.energy(t["initial_xy"], t["pairs"], Model(B=0.0, l0=0.2))
    assert t["E_coh"][0] < below * min(straight.E_coh, relaxed_straight.E_coh)
    assert np.degrees(mean_tilt(xy, 0.2)) > tilt_deg, np.degrees(mean_tilt(xy, 0.2))
    rec = json.loads((tmp_path / "run" / "tasks" / "n0" / "step_0000.json").read_text())
    assert len(rec["checks"]["start_energies"]) == len(rec["checks"]["start_closest"]) == 4
    assert len(rec["checks"]["kicks"]) >= 2
    assert rec["checks"]["closest_approach"] == pytest.approx(closest_approach(xy), rel=1e-6)
    assert closest_approach(xy) >= OVERLAP  # no filaments through each other
    assert min(rec["checks"]["kicks"]) >= t["E_coh"][0] - 1e-6 * t["E_coh"][0]


def test_closest_approach_is_the_lattice_spacing_until_two_filaments_meet():
    b = extrude(disclination(3.0, "7"), 3.0, 2.0, 0.2)
    layer = b.xy[:, 0]
    spacing = np.linalg.norm(layer[:, None] - layer[None], axis=-1)[np.triu_indices(len(layer), 1)].min()
    assert closest_approach(b.xy) == pytest.approx(spacing) and 0.8 < spacing < 1.2
    xy = b.xy.copy()
    xy[0, 7] = xy[1, 7] + [0.03, 0.0]  # filament 0 passes through filament 1 at layer 7
    assert closest_approach(xy) == pytest.approx(0.03)


def test_seed_amplitude_default_and_rigid_only_keys():
    base = "[bundle]\nR = 4.0\nlength_ratio = 1.0\n[protocol]\n"
    assert parse_config(tomllib.loads(base)).protocol.amplitudes == (SEED_AMPLITUDE,) == (1.0,)
    with pytest.raises(InputError, match="protocol.pattern"):
        parse_config(tomllib.loads(base + 'pattern = "counter-twist"\n'))
    with pytest.raises(InputError, match="protocol.restarts"):
        parse_config(tomllib.loads(base + "restarts = 2\n"))
    with pytest.raises(
        InputError, match=r"protocol.counter_amplitude = 3.0 is invalid: allowed 0 <= dtheta <= 2"
    ):
        parse_config(tomllib.loads(base + 'kind = "rigid"\ncounter_amplitude = 3.0\n'))


def test_several_seed_amplitudes_are_several_starts_of_each_branch(tmp_path):
    base = "[bundle]\nR = 4.0\nlength_ratio = 1.0\nr_d = [0.0, 1.0]\n[protocol]\n"
    cfg = parse_config(tomllib.loads(base + "amplitude = [1.0, 0.5]\n"))
    assert [(t.name, t.r_d, t.amplitude) for t in cfg.tasks()] == [
        ("rd0-A1-n0", 0.0, 1.0),
        ("rd0-A0.5-n0", 0.0, 0.5),
        ("rd1-A1-n0", 1.0, 1.0),
        ("rd1-A0.5-n0", 1.0, 0.5),
    ]
    with pytest.raises(InputError, match=r"protocol.amplitude .*allowed a list of distinct values"):
        parse_config(tomllib.loads(base + "amplitude = [1.0, 1.0]\n"))
    with pytest.raises(InputError, match=r"protocol.amplitude = 3.0 is invalid: allowed 0 <= A <= 2"):
        parse_config(tomllib.loads(base + "amplitude = [1.0, 3.0]\n"))
    # a run directory written when the amplitude was one number resumes with the same configuration
    one = parse_config(tomllib.loads(base + "amplitude = 0.5\n"))
    old = one.resolved()
    old["protocol"]["amplitude"] = 0.5
    for t in old["tasks"]:
        del t["amplitude"]
    (tmp_path / "config.resolved.json").write_text(json.dumps(old))
    assert check_existing(tmp_path, one)
    with pytest.raises(InputError, match=r"protocol.amplitude \(\[0.5\] in the run, \[1.0, 0.5\] here\)"):
        check_existing(tmp_path, cfg)


def test_metastable_steps_are_flagged_from_the_records():
    """dE_min/dB = E_bend / B >= 0: step k-1 is metastable if step k's configuration, evaluated
    at B_{k-1} (E_coh + (B_{k-1} / B_k) E_bend), is below E_{k-1}."""
    prev = {"B": 1.0, "E_total": 10.0, "E_bend": 2.0, "E_coh": 8.0}
    assert metastable_previous(
        prev, {"B": 2.0, "E_total": 9.9, "E_bend": 1.0, "E_coh": 8.9}
    )  # fell as B grew
    assert metastable_previous(
        prev, {"B": 2.0, "E_total": 10.5, "E_bend": 2.0, "E_coh": 8.5}
    )  # rose, but 9.5 < 10
    assert not metastable_previous(
        prev, {"B": 2.0, "E_total": 10.8, "E_bend": 1.0, "E_coh": 9.8}
    )  # 10.3 > 10


STRAIGHT_SEVENFOLD = """
name = "straight-7"
[bundle]
defects = "7"
R = 7.0
length_ratio = 2.0
l0 = 0.2
[protocol]
seeds = [0]
amplitude = 0.2
[protocol.gamma]
values = [100.0, 200.0]
[minimizer]
etol = 1e-10
"""


def test_saddle_check_takes_the_sevenfold_bundle_off_its_straight_saddle(tmp_path):
    # the uniform-twist seed of a 7-fold bundle relaxes onto the straight state, a stationary
    # point by symmetry; at gamma = 100 it is a saddle (the rigid limit tilts), which the energy
    # test accepts; the kicked minimisation leaves it for the tilted, lower state
    runs = {}
    for kick in (0.0, 0.05):
        text = STRAIGHT_SEVENFOLD.replace("amplitude = 0.2", f"amplitude = 0.2\nkick = {kick!r}")
        summary = execute(_config(tmp_path, text, f"k{kick}.toml"), tmp_path / f"k{kick}", quiet=True)
        assert not summary.failed
        runs[kick] = read_results(tmp_path / f"k{kick}" / "results.h5")["tasks"]["n0"]
    straight, kicked = runs[0.0], runs[0.05]
    assert np.all(np.degrees(straight["mean_tilt"]) < 1e-3)
    E_straight = straight["E_total"][0]
    np.testing.assert_allclose(straight["E_total"], E_straight, rtol=1e-9)  # straight: no E_bend, flat in B
    assert np.all(kicked["E_total"] < E_straight * (1 - 1e-3))
    assert np.all(np.degrees(kicked["mean_tilt"]) > 5.0)
    log = (tmp_path / "k0.05" / "tasks" / "n0" / "step_0000.log").read_text()
    assert "\nLMPBUNDLE_KICK lower=1" in log and log.count("Minimization stats:") == 2
    # from the tilted minimum at gamma = 200 the kick is not lower: the first minimum is put
    # back, and the record's force norm is the first minimisation's, not the kicked one's
    log = (tmp_path / "k0.05" / "tasks" / "n0" / "step_0001.log").read_text()
    assert "\nLMPBUNDLE_KICK lower=0" in log
    norms = [float(v) for v in re.findall(r"Force two-norm initial, final = \S+ (\S+)", log)]
    assert len(norms) == 2 and kicked["fnorm"][1] == norms[0] != norms[1]
    with pytest.raises(InputError, match=r"protocol.kick = 0.6 is invalid: allowed 0 <= kick <= 0.5"):
        parse_config(tomllib.loads(STRAIGHT_SEVENFOLD.replace("amplitude = 0.2", "kick = 0.6")))
    python_style = STRAIGHT_SEVENFOLD.replace("[minimizer]", '[minimizer]\nstyle = "lbfgs"')
    with pytest.raises(InputError, match=r"protocol.kick = 0.01 is invalid: allowed 0 with minimizer.style"):
        parse_config(tomllib.loads(python_style.replace("amplitude = 0.2", "kick = 0.01")))


def test_the_largest_task_starts_first(tmp_path):
    # one run slot, three bundles listed short to long: the longest (most work left) starts
    # first, so that it is not the one left running alone at the end of a campaign
    text = TINY.replace("length_ratio = 2.0", "length_ratio = [1.0, 2.0, 4.0]")
    text = text.replace("seeds = [0, 1]", "seeds = [0]").replace("parallel_runs = 2", "parallel_runs = 1")
    summary = execute(_config(tmp_path, text), tmp_path / "run", quiet=True)
    assert not summary.failed
    started = re.findall(r"task (\S+) running on", (tmp_path / "run" / "run.log").read_text())
    assert started == ["LR4-n0", "LR2-n0", "LR1-n0"]


def test_tasks_start_largest_first_over_two_run_slots(tmp_path):
    # two run slots, six bundles: every task starts in the order of its work, also those that
    # start as slots free up (Dask gives a task to a worker when it is submitted: submitted all
    # at once, L/R = 2 started before L/R = 3, on the worker whose short task had ended)
    text = TINY.replace("length_ratio = 2.0", "length_ratio = [1.0, 1.5, 2.0, 3.0, 4.0, 8.0]")
    text = text.replace("seeds = [0, 1]", "seeds = [0]")
    summary = execute(_config(tmp_path, text), tmp_path / "run", quiet=True)
    assert not summary.failed
    log = (tmp_path / "run" / "run.log").read_text()
    started = re.findall(r"task (\S+) running on", log)
    assert started == ["LR8-n0", "LR4-n0", "LR3-n0", "LR2-n0", "LR1.5-n0", "LR1-n0"]
    # a task starts only once one before it is done: at most two in flight
    events = re.findall(r"task (\S+) (running on|done)", log)
    running = 0
    for _, what in events:
        running += 1 if what == "running on" else -1
        assert running <= 2


def test_a_configuration_with_more_tasks_extends_the_run(tmp_path):
    """More seeds (or more values of a scanned list) resume a run and compute only the new tasks,
    which then hold the numbers a run of the whole configuration from scratch gives; any other
    change is still refused by name."""
    one = _config(tmp_path, TINY.replace("seeds = [0, 1]", "seeds = [0]"), "one.toml")
    both = _config(tmp_path, TINY, "both.toml")
    out = tmp_path / "run"
    assert execute(one, out, quiet=True).computed_steps == 3
    before = _datasets(out / "results.h5")
    extended = execute(both, out, quiet=True)
    assert extended.computed_steps == 3 and not extended.failed
    after = _datasets(out / "results.h5")
    assert all(np.array_equal(before[k], after[k]) for k in before)  # the first task untouched
    scratch = execute(both, tmp_path / "scratch", quiet=True)
    assert scratch.computed_steps == 6
    fresh = _datasets(tmp_path / "scratch" / "results.h5")
    for k in ("tasks/n1/E_total", "tasks/n1/positions", "tasks/n1/evaluations"):
        assert np.array_equal(after[k], fresh[k]), k
    assert "seeds = [0, 1]" in (out / "config.toml").read_text()
    resolved = json.loads((out / "config.resolved.json").read_text())
    assert [t["name"] for t in resolved["tasks"]] == ["n0", "n1"]
    assert read_results(out)["attrs"]["config_toml"] == TINY
    assert "adds tasks to the run: n1" in (out / "run.log").read_text()
    # fewer tasks, or more tasks with another setting, are another configuration
    fewer = r"different configuration: protocol.seeds \(\[0, 1\] in the run, \[0\] here\)"
    with pytest.raises(InputError, match=fewer):
        execute(one, out, quiet=True)
    more = TINY.replace("seeds = [0, 1]", "seeds = [0, 1, 2]").replace("etol = 1e-10", "etol = 1e-9")
    with pytest.raises(InputError, match=r"different configuration: minimizer.etol"):
        execute(_config(tmp_path, more, "more.toml"), out, quiet=True)


def test_a_resume_with_other_software_is_logged_and_the_digest_follows_the_code(tmp_path, monkeypatch):
    """results.h5 records the versions a run started with, lmpbundle's own code by a digest of its
    files; a resume with other software (a rebuilt plugin, say) says so in the run's log, since
    its steps are then not bit for bit an uninterrupted run's."""
    cfg = _config(tmp_path, TINY.replace("seeds = [0, 1]", "seeds = [0]"))
    out = tmp_path / "run"
    execute(cfg, out, quiet=True)
    recorded = read_results(out)["attrs"]["versions"]
    assert recorded == versions() and re.fullmatch(r"[0-9a-f]{16}", recorded["lmpbundle_build"])
    execute(cfg, out, quiet=True)  # the same software: nothing to say
    assert "other software" not in (out / "run.log").read_text()
    with h5py.File(out / "results.h5", "a") as f:
        f.attrs["versions"] = json.dumps({**recorded, "lmpbundle_build": "0123456789abcdef"})
    execute(cfg, out, quiet=True)
    assert (
        f"other software (lmpbundle_build 0123456789abcdef -> {recorded['lmpbundle_build']})"
        in (out / "run.log").read_text()
    )
    # the digest: a copy of the same code in another place gives the same, a one-byte change of a
    # module or of the plugin another
    copy = tmp_path / "copy" / "lmpbundle"
    shutil.copytree(environment.PACKAGE_DIR, copy, ignore=shutil.ignore_patterns("__pycache__"))
    for folder in ("templates", "_plugin"):
        if not (copy / folder).is_dir():
            source = (
                environment.templates_directory() if folder == "templates" else environment.plugin_directory()
            )
            shutil.copytree(source, copy / folder)
    monkeypatch.setattr(environment, "PACKAGE_DIR", copy)
    assert environment.plugin_directory() == str(copy / "_plugin")
    assert environment.build_digest() == recorded["lmpbundle_build"]
    module = copy / "workflow" / "sweep.py"
    module.write_text(module.read_text() + "\n")
    changed = environment.build_digest()
    assert changed != recorded["lmpbundle_build"]
    plugin = copy / "_plugin" / environment.PLUGIN_FILE
    plugin.write_bytes(plugin.read_bytes() + b"\0")
    assert environment.build_digest() not in (changed, recorded["lmpbundle_build"])
