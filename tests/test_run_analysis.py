"""Run directories as MDAnalysis Universes, ``analyze RUN_DIR`` into /analysis (resumable) and
``plot RUN_DIR``, on real (tiny) runs."""

import subprocess
import sys
import tomllib

import h5py
import numpy as np
import pytest

from lmpbundle.analysis import observables as an
from lmpbundle.analysis.run import analyze_run
from lmpbundle.analysis.universe import CentrelineCurvature, EffectiveCurvature, Tilt, TwistSplay, load
from lmpbundle.errors import InputError
from lmpbundle.geometry.bundle import mean_tilt
from lmpbundle.workflow.config import parse_config
from lmpbundle.workflow.storage import read_analysis, read_results
from lmpbundle.workflow.sweep import execute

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
    assert Tilt(u).run().results.mean_tilt[0] == pytest.approx(mean_tilt(xy, 0.25), rel=1e-5)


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
    # rows of an earlier analysis version (without centreline_tilt) are analysed again, not
    # extended with a column whose earlier rows would read 0
    with h5py.File(sweep_run / "results.h5", "a") as f:
        del f["analysis/n1/centreline_tilt"]
        f["analysis/n1"].attrs["analysis_version"] = 1
    assert analyze_run(sweep_run, quiet=True).analysed_steps == len(res["tasks"]["n1"]["gamma"])
    redone = read_analysis(sweep_run)["n1"]
    np.testing.assert_array_equal(redone["centreline_tilt"], full["n1"]["centreline_tilt"])
    assert np.all(redone["centreline_tilt"] > 0)


def _cli_plot(run, *args):
    return subprocess.run(
        [sys.executable, "-c", "from lmpbundle.cli import main; main()", "plot", str(run), *args],
        capture_output=True,
        text=True,
    )


def _sha_and_mtime(path):
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest(), path.stat().st_mtime_ns


def test_plot_draws_every_figure_read_only_with_surfaces_on_request(sweep_run, rigid_run, tmp_path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(sweep_run, run, ignore=shutil.ignore_patterns("analysis", "figures"))
    with h5py.File(run / "results.h5", "a") as f:  # a run nobody analysed
        f.pop("analysis", None)
    h5 = run / "results.h5"
    before = _sha_and_mtime(h5)
    proc = _cli_plot(run, "--heights", "0.5,2.5", "--colour", "keff")
    assert proc.returncode == 0, proc.stderr
    figures = {p.name for p in (run / "figures").iterdir()}
    assert {
        "energy_tilt_vs_gamma.png",
        "tilt_fit.png",
        "tilt_profile.png",
        "maps_n1.png",
        "bundle3d_n0.pdf",
    } <= figures
    assert not any(n.startswith("surface_") for n in figures) and not (run / "analysis").exists()
    assert _sha_and_mtime(h5) == before
    for plotted, expected in (
        (
            run,
            [
                "energy_tilt_vs_gamma",
                "tilt_fit",
                "tilt_profile",
                "maps_n0",
                "bundle3d_n1",
                "surface_n0",
                "surface_n1",
            ],
        ),
        (rigid_run, ["tilt_vs_length_ratio", "tilt_profile", "maps_LR1-n0", "surface_LR3-n0"]),
    ):
        proc = _cli_plot(plotted, "--surfaces", "--trim", "0.1", "--out", str(tmp_path / plotted.name))
        assert proc.returncode == 0, proc.stderr
        for stem in expected:
            for suffix in (".png", ".pdf"):
                assert (tmp_path / plotted.name / f"{stem}{suffix}").stat().st_size > 1000
    for name in ("n0", "n1"):
        assert (tmp_path / run.name / f"surface_{name}.png").stat().st_size > 10_000
    assert _sha_and_mtime(h5) == before and not (run / "analysis").exists()
    for args, words in (
        (["--trim", "0.7"], ["--trim", "0.5"]),
        (["--heights", "1,99"], ["--heights", "L = 5"]),
    ):
        bad = _cli_plot(run, *args)
        assert bad.returncode == 2 and all(w in bad.stderr for w in words), bad.stderr


def test_importing_the_figure_modules_selects_no_backend():
    code = (
        "import sys, matplotlib; matplotlib.use('svg'); import lmpbundle.plots, lmpbundle.reproduce.figures; "
        "print(matplotlib.get_backend(), 'matplotlib.pyplot' in sys.modules)"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["svg", "False"]


def _texts(fig):
    from matplotlib.text import Text

    return [t for t in fig.findobj(Text) if t.get_text() and t.get_visible()]


def test_every_figure_names_its_bundle_with_legible_text(sweep_run, rigid_run):
    from lmpbundle.plots import run_figures

    for run, words in (
        (sweep_run, ["tiny-sweep", "5-fold", "R = 2.5", "L/R = 2", "$l_0$ = 0.25", "sweep $\\gamma$ down"]),
        (rigid_run, ["tiny-rigid", "5-fold", "R = 2.5", "$l_0$ = 0.25", "rigid filaments"]),
    ):
        figures = run_figures(read_results(run, positions=True), surfaces=True)
        for stem, fig in figures.items():
            texts = _texts(fig)
            small = [(t.get_text(), t.get_fontsize()) for t in texts if t.get_fontsize() < 8]
            assert small == [], (stem, small)
            titles = " ".join(t.get_text() for t in texts)
            assert all(w in titles for w in words), (stem, words)
    energy = run_figures(read_results(sweep_run, positions=True))["energy_tilt_vs_gamma"]
    assert {"$E_\\mathrm{total}$", "$E_\\mathrm{coh}$", "$E_\\mathrm{bend}$"} <= {
        t.get_text() for t in _texts(energy)
    }


def test_equal_seed_curves_keep_distinguishable_markers(sweep_run):
    from lmpbundle.plots import energy_tilt_figure

    res = read_results(sweep_run, positions=False)
    t0 = res["tasks"]["n0"]
    res["tasks"]["n1"] = {**t0, "attrs": {**t0["attrs"], "seed": 1}}  # a second seed on the same branch
    fig = energy_tilt_figure(res)
    expected = t0["E_total"][np.argsort(t0["gamma"])]
    total = [ln for ln in fig.axes[0].get_lines() if np.array_equal(ln.get_ydata(), expected)]
    assert len(total) == 2
    a, b = total
    assert a.get_marker() != b.get_marker()
    assert (a.get_markerfacecolor() == "none") != (b.get_markerfacecolor() == "none")
    assert abs(a.get_markersize() - b.get_markersize()) >= 2  # the open one rings the filled one


def test_tilt_fit_figure_says_when_there_is_no_fit(sweep_run):
    from lmpbundle.plots import tilt_fit_figure, tilt_fits

    res = read_results(sweep_run)
    for t in res["tasks"].values():  # three points: too few to fit
        for k in ("gamma", "mean_tilt", "converged", "E_total", "E_coh", "E_bend"):
            t[k] = t[k][:3]
    fits = tilt_fits(res)
    assert not any(f["ok"] for f in fits.values())
    texts = " ".join(t.get_text() for t in _texts(tilt_fit_figure(res, fits)))
    assert "n = 0: no fit (tilt fit needs >= 4 points" in texts and "n = 1 (no fit)" in texts


def test_maps_show_one_signed_fields_on_their_own_range_with_shared_axes(sweep_run):
    from lmpbundle.plots import MAP_ROWS, maps_figure

    res = read_results(sweep_run, positions=True)
    t = res["tasks"]["n0"]
    xy, l0 = t["positions"][-1], t["attrs"]["l0"]
    layers = an.map_layers(xy.shape[1])
    maps = an.layer_maps(xy, l0, layers)
    fig = maps_figure(res, "n0", len(t["gamma"]) - 1, layers, maps)
    panels = [ax for ax in fig.axes if ax.collections and ax.get_label() != "<colorbar>"]
    assert len(panels) == len(MAP_ROWS) * len(layers)
    assert len({ax.get_xlim() for ax in panels}) == 1 and len({ax.get_ylim() for ax in panels}) == 1
    dtw = maps["double_twist_maps"]
    assert (dtw > 0).all()  # the twist seed's uniform handedness
    norm = panels[len(layers)].collections[0].norm  # the double-twist row
    assert norm.vmin > 0 and norm.vmax <= dtw.max()  # its range, not -max .. max
    assert (dtw.max() - dtw.min()) / (norm.vmax - norm.vmin) > 0.9


def test_tilt_profile_has_a_few_gamma_values_with_markers_and_shared_axes(sweep_run):
    from lmpbundle.plots import PROFILE_GAMMAS, tilt_profile_figure

    res = read_results(sweep_run, positions=True)
    profiles = {
        n: tuple(np.array(v) for v in zip(*(an.tilt_profile(xy, t["attrs"]["l0"]) for xy in t["positions"])))
        for n, t in res["tasks"].items()
    }
    fig = tilt_profile_figure(res, profiles)
    panels = [ax for ax in fig.axes if ax.get_visible() and ax.get_lines()]
    assert len(panels) == 2 and panels[0].get_ylim() == panels[1].get_ylim()
    for ax in panels:
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        assert 2 <= len(labels) <= PROFILE_GAMMAS and all(s.startswith("$\\gamma$ = ") for s in labels)
        assert len({ln.get_marker() for ln in ax.get_lines()}) == len(labels)
        assert min(ln.get_markersize() for ln in ax.get_lines()) >= 4


def test_surface_z_labels_clear_the_colour_bar(sweep_run):
    from lmpbundle.plots import run_figures

    fig = run_figures(read_results(sweep_run, positions=True), surfaces=True)["surface_n1"]
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    renderer = canvas.get_renderer()
    ax3d, cbar = fig.axes
    z = ax3d.zaxis.get_tightbbox(renderer)
    assert z.x1 < cbar.get_tightbbox(renderer).x0


def test_stability_map_lists_only_curves_it_draws_on_shared_axes():
    from lmpbundle.plots import stability_figure
    from lmpbundle.theory.continuum import stability_curve

    fig = stability_figure(
        [stability_curve(m, d, points=8) for m in ("splay", "torsion") for d in ("5", "7")]
    )
    splay, torsion = fig.axes
    assert [t.get_text() for t in splay.get_legend().get_texts()] == ["7-fold (s = -$\\pi/3$)"]
    assert any("5-fold" in t.get_text() and "stable at every kR" in t.get_text() for t in splay.texts)
    assert len(torsion.get_legend().get_texts()) == 2
    assert splay.get_ylim() == torsion.get_ylim()


def test_a_figure_drawn_twice_is_the_same_file(tmp_path):
    from matplotlib.figure import Figure

    from lmpbundle.plots import save

    files = []
    for k in range(2):
        fig = Figure()
        fig.subplots().plot([0, 1, 2], [1, 0, 3])
        files.append(save(fig, tmp_path / str(k), "line"))
    for a, b in zip(*files):
        assert a.read_bytes() == b.read_bytes(), a.suffix
    assert b"/CreationDate" not in files[0][1].read_bytes()  # (two draws in one second would agree anyway)


def test_log_axis_ticks_at_scanned_values_do_not_run_together():
    from matplotlib.figure import Figure

    from lmpbundle.plots import ticks_at

    ax = Figure().subplots()
    ax.set_xscale("log")
    ticks_at(ax.xaxis, [0.4, 0.7, 1.0, 1.2, 1.5, 2.0, 12.0, 16.0])
    labels = [ax.xaxis.get_major_formatter()(v, k) for k, v in enumerate(ax.xaxis.get_majorticklocs())]
    assert labels == ["0.4", "0.7", "1", "", "1.5", "2", "12", "16"]  # 1.2 is 0.08 decades from 1
