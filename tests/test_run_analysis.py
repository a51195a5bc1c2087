"""Run directories as MDAnalysis Universes, ``analyze RUN_DIR`` into /analysis (resumable) and
``plot RUN_DIR``, on real (tiny) runs."""

import subprocess
import sys
import tomllib

import h5py
import numpy as np
import pytest

from lmpbundle import analysis as an
from lmpbundle.config import parse_config
from lmpbundle.errors import InputError
from lmpbundle.run_analysis import analyze_run
from lmpbundle.storage import read_analysis, read_results
from lmpbundle.sweep import execute
from lmpbundle.universe import CentrelineCurvature, EffectiveCurvature, Tilt, TwistSplay, load

SWEEP = """
name = "tiny-sweep"
[bundle]
defects = "5"
R = 2.5
length_ratio = 2.0
l0 = 0.25
[protocol]
seeds = [0, 1]
amplitude = 0.2
[protocol.gamma]
start = 2000.0
stop = 50.0
steps = 4
spacing = "log"
[minimizer]
etol = 1e-10
[resources]
parallel_runs = 2
"""

RIGID = """
name = "tiny-rigid"
[bundle]
defects = "5"
R = 2.5
length_ratio = [1.0, 2.0, 3.0]
l0 = 0.25
[protocol]
kind = "rigid"
seeds = [0]
amplitude = 0.1
[resources]
parallel_runs = 2
"""


def _run(tmp_path_factory, text):
    cfg = parse_config(tomllib.loads(text), source_text=text)
    out = tmp_path_factory.mktemp("runs") / cfg.name
    assert not execute(cfg, out, quiet=True).failed
    return out


@pytest.fixture(scope="module")
def sweep_run(tmp_path_factory):
    return _run(tmp_path_factory, SWEEP)


@pytest.fixture(scope="module")
def rigid_run(tmp_path_factory):
    return _run(tmp_path_factory, RIGID)


def test_load_run_gives_one_frame_per_minimum_with_metadata(sweep_run):
    import lmpbundle

    res = read_results(sweep_run, positions=True)
    u = lmpbundle.load(sweep_run)
    assert len(u.trajectory) == sum(len(t["gamma"]) for t in res["tasks"].values()) == 10
    assert u.lmpbundle.n_filaments == len(u.residues)
    assert len(u.bonds) == u.lmpbundle.n_filaments * (u.lmpbundle.n_layers - 1)
    frame = 0
    for name, t in res["tasks"].items():
        for k in range(len(t["gamma"])):
            ts = u.trajectory[frame]
            assert (ts.data["task"], ts.data["step"], ts.data["seed"]) == (name, k, t["attrs"]["seed"])
            assert ts.data["gamma"] == t["gamma"][k] and ts.data["converged"] == t["converged"][k]
            # the dump's own coordinates (MDAnalysis's origin shift undone), float32
            xy = u.atoms.positions[:, :2].reshape(t["positions"][k].shape)
            np.testing.assert_allclose(xy, t["positions"][k], atol=2e-6)
            frame += 1


def test_analysis_classes_agree_with_the_plain_functions(sweep_run):
    res = read_results(sweep_run, positions=True)
    u = load(sweep_run, task="n1")
    t = res["tasks"]["n1"]
    l0 = t["attrs"]["l0"]
    tilt = Tilt(u).run()
    np.testing.assert_allclose(tilt.results.mean_tilt, t["mean_tilt"], rtol=1e-5)
    assert list(tilt.results.reversals) == [an.twist_reversals(xy, l0) for xy in t["positions"]]
    keff = EffectiveCurvature(u).run(start=len(t["gamma"]) - 1)
    K, totals = an.keff(t["positions"][-1], l0)
    np.testing.assert_allclose(keff.results.layer_total[0], totals, atol=1e-4 * np.abs(totals).max())
    ts = TwistSplay(u, layers=[5]).run(stop=1)
    dtw, spl = an.twist_splay(t["positions"][0], l0, [5])
    np.testing.assert_allclose(ts.results.double_twist[0], dtw, atol=1e-4 * np.abs(dtw).max())
    kc = CentrelineCurvature(u).run()
    assert kc.results.kappa_c.shape == (len(t["gamma"]), t["attrs"]["n_layers"])


def test_load_a_data_file(sweep_run):
    path = sweep_run / "tasks" / "n0" / "step_0002.data"
    u = load(path)
    assert u.lmpbundle.l0 == 0.25
    xy = read_results(sweep_run, positions=True)["tasks"]["n0"]["positions"][2]
    assert Tilt(u).run().results.mean_tilt[0] == pytest.approx(an.mean_tilt(xy, 0.25), rel=1e-5)


def test_load_refuses_tasks_with_different_bundles(rigid_run):
    with pytest.raises(InputError, match="different bundles"):
        load(rigid_run)
    with pytest.raises(InputError, match="not in"):
        load(rigid_run, task="nope")
    assert len(load(rigid_run, task="LR2-n0").trajectory) == 1


def test_analyze_run_is_complete_and_resumes_where_it_stopped(sweep_run, tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            "from lmpbundle.cli import main; main()",
            "analyze",
            str(sweep_run),
            "--quiet",
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    res = read_results(sweep_run, positions=True)
    full = read_analysis(sweep_run)
    for name, t in res["tasks"].items():
        a = full[name]
        assert list(a["step"]) == list(range(len(t["gamma"])))
        np.testing.assert_array_equal(a["mean_tilt"], t["mean_tilt"])
        obs = an.observables(t["positions"][-1], t["attrs"]["l0"], a["attrs"]["map_layers"])
        np.testing.assert_array_equal(a["keff_maps"][-1], obs["keff_maps"])
        assert (sweep_run / "analysis" / name / f"surface_{len(t['gamma']) - 1:04d}.ply").exists()
        assert a["attrs"]["tilt_fit"]
    # an interruption after the first row of n1: the next analyze computes only the rest
    with h5py.File(sweep_run / "results.h5", "a") as f:
        for d in f["analysis/n1"].values():
            d.resize((1,) + d.shape[1:])
    assert analyze_run(sweep_run, quiet=True).analysed_steps == len(res["tasks"]["n1"]["gamma"]) - 1
    again = read_analysis(sweep_run)
    for k in ("mean_dtheta", "keff_layer_total", "double_twist_maps", "theta_r"):
        np.testing.assert_array_equal(again["n1"][k], full["n1"][k])
    assert analyze_run(sweep_run, quiet=True).analysed_steps == 0


def test_plot_run_draws_every_figure(sweep_run, rigid_run, tmp_path):
    for run, expected in (
        (
            sweep_run,
            ["energy_tilt_vs_gamma", "tilt_fit", "tilt_profile", "maps_n0", "bundle3d_n1", "surface_n1"],
        ),
        (rigid_run, ["tilt_vs_length_ratio", "tilt_profile", "maps_LR1-n0", "surface_LR3-n0"]),
    ):
        proc = subprocess.run(
            [
                sys.executable,
                "-c",
                "from lmpbundle.cli import main; main()",
                "plot",
                str(run),
                "--quiet",
                "--trim",
                "0.1",
            ],
            capture_output=True,
            text=True,
        )
        assert proc.returncode == 0, proc.stderr
        for stem in expected:
            for suffix in (".png", ".pdf"):
                assert (run / "figures" / f"{stem}{suffix}").stat().st_size > 1000
    chosen = subprocess.run(
        [
            sys.executable,
            "-c",
            "from lmpbundle.cli import main; main()",
            "plot",
            str(sweep_run),
            "--quiet",
            "--heights",
            "0.5,2.5",
            "--colour",
            "keff",
            "--out",
            str(tmp_path / "f"),
        ],
        capture_output=True,
        text=True,
    )
    assert chosen.returncode == 0, chosen.stderr
    assert (tmp_path / "f" / "maps_n0.png").stat().st_size > 1000
    for args, words in (
        (["--trim", "0.7"], ["--trim", "0.5"]),
        (["--heights", "1,99"], ["--heights", "L = 5"]),
    ):
        bad = subprocess.run(
            [sys.executable, "-c", "from lmpbundle.cli import main; main()", "plot", str(sweep_run), *args],
            capture_output=True,
            text=True,
        )
        assert bad.returncode == 2 and all(w in bad.stderr for w in words), bad.stderr
