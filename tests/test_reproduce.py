"""`lmpbundle reproduce` end to end at the reduced size: real sweeps, compact data, panels, report.

The assertions are what the physics fixes at this size, not that files appear: the n = 0 seed is
the uniform twist and the lowest branch at every gamma, every seed n starts on a branch with n
reversals, a branch's energy never falls as B grows (downward sweep), the rigid 7-fold bundle
breaks the symmetry (tilts) and its tilt falls with L/R, a 5-fold defect on the axis leaves the
centreline straight (symmetry) while one off the axis bends it, the flexible 7-fold bundle tilts
more about its centreline as gamma grows, and the report regenerated from the compact data alone
repeats every number.
"""

import json
import subprocess
import sys
import tomllib
from importlib.resources import files

import numpy as np
import pytest

from lmpbundle.analysis.observables import layer_twist_splay
from lmpbundle.errors import InputError
from lmpbundle.geometry.crosssection import hexagonal_disk
from lmpbundle.reproduce.quantities import (
    counter_twist_domains,
    fivefold_analysis,
    l0_scan,
    offcentre_scan,
    resolved,
    rigid_scan,
    sharpening_gamma,
    sharpening_step,
    starts_by_rd,
)
from lmpbundle.reproduce.report import _coarser_text, _mixed_text, l0_claims, reproduce
from lmpbundle.reproduce.run import read_compact
from lmpbundle.workflow.storage import read_results


# the reduced 5-fold and rigid campaigns (33 minima, a rigid scan: about a minute) run in the
# default test run; the off-centre and flexible 7-fold ones (minutes) in the slow tests, which
# resume the first two from the same run directories
@pytest.fixture(scope="module")
def reduced_root(tmp_path_factory):
    return tmp_path_factory.mktemp("reproduce")


def _reproduce(root, figures):
    return root, reproduce(figures, "reduced", root / "out", root / "runs", quiet=True)


@pytest.fixture(scope="module")
def reduced_core(reduced_root):
    return _reproduce(reduced_root, ["fivefold", "sevenfold-rigid"])


@pytest.fixture(scope="module")
def reduced(reduced_root):
    return _reproduce(reduced_root, ["fivefold", "sevenfold-rigid", "offcentre", "sevenfold"])


def _data(root, name):
    return read_compact(root / "out" / "reproduction" / "data" / f"{name}-reduced.h5")


def test_fivefold_branches_at_reduced_size(reduced_core):
    root, _ = reduced_core
    data = _data(root, "fivefold")
    seeds = {t["attrs"]["seed"]: t for t in data["tasks"].values()}
    assert sorted(seeds) == [0, 1, 2]
    assert all(len(t["gamma"]) == 11 and t["converged"].all() for t in seeds.values())
    np.testing.assert_array_equal(seeds[0]["reversals"], 0)  # uniform twist at every gamma
    assert all(int(t["reversals"][0]) == n for n, t in seeds.items())  # each seed starts on its branch
    a = fivefold_analysis(data)
    assert a["n0_lowest"].all()  # n = 0 lowest at every gamma
    E0 = seeds[0]["E_total"]
    assert np.all(np.diff(seeds[0]["B"]) > 0)  # gamma falls, B grows
    assert np.all(np.diff(E0) > 0) and seeds[0]["attrs"]["metastable_steps"] == []  # the ground state
    for t in seeds.values():
        falls = np.flatnonzero(np.diff(t["E_total"]) < 0)  # only a metastable branch may fall,
        assert set(falls) <= set(t["attrs"]["metastable_steps"])  # and each fall is flagged
        for k in falls:  # onto the n = 0 branch
            assert t["E_total"][k + 1] == pytest.approx(E0[k + 1], rel=1e-7)
            assert int(t["reversals"][k + 1]) == 0
    assert np.degrees(seeds[0]["mean_tilt"][0]) > 15.0  # strongly twisted at gamma = 25,000


def test_rigid_sevenfold_tilts_and_the_tilt_falls_with_length(reduced_core):
    root, _ = reduced_core
    tasks = sorted(_data(root, "sevenfold-rigid")["tasks"].values(), key=lambda t: t["attrs"]["length_ratio"])
    lr = np.array([t["attrs"]["length_ratio"] for t in tasks])
    tilt = np.degrees([t["mean_tilt"][0] for t in tasks])
    assert (tilt > 10.0).all()  # not the untilted stationary state
    assert np.all(np.diff(tilt[lr >= 1.0]) < 0)
    for t in tasks:  # the counter-twist state: double twist odd across the mean tilt
        d = counter_twist_domains(t)
        assert d["double_twist_upper"] * d["double_twist_lower"] < 0
        assert abs(d["double_twist_upper"] + d["double_twist_lower"]) < 0.2 * abs(
            d["double_twist_upper"] - d["double_twist_lower"]
        )


def test_l0_check_extrapolates_the_n0_tilt_of_each_gamma(reduced_root):
    # the reduced fivefold-l0 protocol (n = 0 at l0 = 0.2 and 0.1, 6 gamma values): at every l0 the
    # n = 0 branch is the uniform twist and its energy never falls as B grows; the l0 -> 0 tilt
    # is 2 <theta>(0.1) - <theta>(0.2), read back from the run's own results.h5
    root, report = _reproduce(reduced_root, ["fivefold-l0"])
    res = read_results(root / "runs" / "fivefold-l0-reduced")
    by_l0 = {t["attrs"]["l0"]: t for t in res["tasks"].values()}
    assert sorted(by_l0) == [0.1, 0.2]
    for t in by_l0.values():
        assert len(t["gamma"]) == 6 and t["converged"].all()
        assert np.all(np.diff(t["B"]) > 0) and np.all(np.diff(t["E_total"]) > 0)
    scan = l0_scan(_data(root, "fivefold-l0"))
    np.testing.assert_allclose(
        scan.extrapolated, 2 * by_l0[0.1]["mean_tilt"] - by_l0[0.2]["mean_tilt"], rtol=1e-12
    )
    for t in _data(root, "fivefold-l0")["tasks"].values():
        np.testing.assert_array_equal(t["reversals"], 0)  # the uniform twist at every l0
    # the l0 = 0.2 tilt is that of l0 -> 0 to a few per cent at this size (2.4 % at gamma = 0.25)
    row = next(r for r in report["rows"] if r["figure"] == "fivefold-l0" and "resolves" in r["paper"])
    assert row["verdict"] == "agrees"


def test_l0_check_of_an_unfinished_or_mixed_run():
    # one l0 done so far (an unfinished campaign reduced with --from-runs): no comparison row yet,
    # the convergence row only; two tasks at one l0 (two seeds): refused by name
    def task(l0, seed=0):
        return {
            "attrs": {
                "R": 4.0,
                "length_ratio": 4.0,
                "l0": l0,
                "n_filaments": 51,
                "amplitude": 1.0,
                "seed": seed,
            },
            "gamma": np.array([100.0, 10.0]),
            "mean_tilt": np.array([0.4, 0.3]),
            "converged": np.array([True, True]),
        }

    data = {
        "attrs": {"size": "reduced", "config_toml": "", "minima_planned": 4, "minima_computed": 2},
        "tasks": {"l00.2-n0": task(0.2)},
    }
    rows = l0_claims(data)
    assert [r.paper for r in rows] == ["(check) every minimisation converged"]
    assert "l0 = 0.2, not extrapolated" in rows[0].protocol and "2 of 4 minima" in rows[0].protocol
    data["tasks"]["l00.2-n1"] = task(0.2, seed=1)
    with pytest.raises(InputError, match="one task \\(one seed\\) per l0"):
        l0_scan(data)


def test_rigid_scan_extrapolates_one_state_and_leaves_out_a_length_with_two():
    # tilts linear in l0 (the end-slip error): Richardson from l0 = 0.1, 0.2 gives the l0 -> 0
    # value exactly; at L/R = 24 the l0 = 0.2 minimum is the untilted state, another state than
    # l0 = 0.1's, so that length has no extrapolated value and the report says so
    def task(lr, l0, tilt):
        return {
            "attrs": {"R": 7.0, "length_ratio": lr, "l0": l0, "n_filaments": 218},
            "mean_tilt": np.array([tilt]),
            "mean_dtheta": np.array([tilt / 10]),
            "centreline_last": np.stack([np.tan(0.9 * tilt) * l0 * np.arange(11), np.zeros(11)], 1),
        }

    at0 = {2.0: 0.40, 4.0: 0.33, 8.0: 0.27, 16.0: 0.22, 24.0: 0.20}
    tasks = {}
    for lr, t0 in at0.items():
        for l0 in (0.1, 0.2):
            untilted = lr == 24.0 and l0 == 0.2
            tasks[f"L{lr}-{l0}"] = task(lr, l0, 0.003 if untilted else t0 - 0.3 * l0)
    x, ys, mixed, coarser = rigid_scan({"tasks": tasks})[7.0]
    np.testing.assert_allclose(x, [2.0, 4.0, 8.0, 16.0])
    np.testing.assert_allclose(ys["mean_tilt"], [at0[v] for v in x], rtol=1e-12)
    np.testing.assert_allclose(ys["centreline_tilt"], [0.9 * at0[v] for v in x], rtol=1e-12)  # the lean
    assert set(mixed) == {24.0} and mixed[24.0] == pytest.approx({0.1: 0.17, 0.2: 0.003})
    assert "L/R = 24 (9.7 deg at l0 = 0.1, 0.2 deg at l0 = 0.2)" in _mixed_text(mixed)
    # a third, finer l0: the two smallest decide. L/R = 24 is one state there (extrapolated from
    # l0 = 0.05 and 0.1 exactly, the untilted l0 = 0.2 minimum aside); L/R = 16 is untilted at
    # l0 = 0.05 and tilted at 0.1: two states; L/R = 8 without its l0 = 0.05 minimum yet (an
    # unfinished scan): from l0 = 0.1 and 0.2, listed as such; L/R = 4 with only l0 = 0.05 and
    # 0.2 done: from those two
    for lr, t0 in at0.items():
        if lr != 8.0:
            tasks[f"L{lr}-0.05"] = task(lr, 0.05, 0.002 if lr == 16.0 else t0 - 0.3 * 0.05)
    del tasks["L4.0-0.1"]
    x, ys, mixed, coarser = rigid_scan({"tasks": tasks})[7.0]
    np.testing.assert_allclose(x, [2.0, 4.0, 8.0, 24.0])
    np.testing.assert_allclose(ys["mean_tilt"], [at0[v] for v in x], rtol=1e-12)
    assert set(mixed) == {16.0} and list(mixed[16.0]) == [0.05, 0.1, 0.2]
    assert coarser == {4.0: (0.05, 0.2), 8.0: (0.1, 0.2)}
    assert "L/R = 4 from l0 = 0.05 and 0.2, L/R = 8 from l0 = 0.1 and 0.2" in _coarser_text(coarser)
    del tasks["L8.0-0.2"]  # one l0 done: not comparable, left out
    assert 8.0 not in rigid_scan({"tasks": tasks})[7.0].length_ratio
    # a radius whose every length has two states stays in the scan, with no values, for the
    # report to list
    for l0, tilt in ((0.05, 0.3), (0.1, 0.001), (0.2, 0.3)):
        tasks[f"R5-{l0}"] = dict(task(2.0, l0, tilt), attrs={"R": 5.0, "length_ratio": 2.0, "l0": l0})
    x5, _, mixed5, _ = rigid_scan({"tasks": tasks})[5.0]
    assert len(x5) == 0 and list(mixed5) == [2.0]


def test_report_states_the_energy_tolerance_each_run_stopped_on(reduced_core):
    _, report = reduced_core
    for figure in ("fivefold", "sevenfold-rigid"):
        config = files("lmpbundle").joinpath("configs", "reproduce", f"{figure}-reduced.toml")
        etol = tomllib.loads(config.read_text())["minimizer"]["etol"]
        rows = [r for r in report["rows"] if r["figure"] == figure and r["protocol"].startswith("reduced")]
        assert rows and all(f"; etol {etol:g}" in r["protocol"] for r in rows)


def test_from_runs_reduces_the_run_directories_and_runs_nothing(reduced_core, tmp_path):
    root, report = reduced_core
    again = reproduce(
        ["fivefold", "sevenfold-rigid"], "reduced", tmp_path / "out", root / "runs", from_runs=True
    )
    ran = [r for r in report["rows"] if r["figure"] in ("fivefold", "sevenfold-rigid")]
    assert ran and [r for r in again["rows"] if r["figure"] in ("fivefold", "sevenfold-rigid")] == ran
    with pytest.raises(InputError, match=r"--from-runs: no run of offcentre \(reduced\)"):
        reproduce(["offcentre"], "reduced", tmp_path / "out", root / "runs", from_runs=True)
    with pytest.raises(InputError, match="exclude each other"):
        reproduce(["fivefold"], "reduced", tmp_path / "out", root / "runs", from_results=True, from_runs=True)


@pytest.mark.parametrize("angle", [0.0, 0.7, -2.0])
def test_counter_twist_domains_of_the_analytic_pattern(angle):
    # t = theta_m e + dtheta [(1/4 - v^2/R^2) e + (u v / R^2) e_perp]: double twist 3 dtheta v / R^2
    # and splay dtheta u / R^2 in the frame (u, v) of the mean tilt e, whatever its direction
    from lmpbundle.workflow.protocols import counter_twist_slopes

    R, theta_m, dtheta = 6.0, 0.3, 0.5
    xy = hexagonal_disk(R).positions + np.array([0.4, -0.3])
    slopes = counter_twist_slopes(xy, R, theta_m, dtheta, angle)
    t = slopes / np.sqrt(1 + (slopes**2).sum(axis=1))[:, None]  # in-plane components of unit tangents
    twist, splay = layer_twist_splay(xy, t)
    layer = {"mid_layer_first": xy, "tilt_mid_first": t}
    d = counter_twist_domains({**layer, "double_twist_mid_first": twist, "splay_mid_first": splay})
    e = np.array([np.cos(angle), np.sin(angle)])
    c = xy - xy.mean(axis=0)
    u, v = c @ e, c @ np.array([-e[1], e[0]])
    # the unit-tangent normalisation changes the densities at second order in the slopes
    assert d["double_twist_upper"] == pytest.approx(3 * dtheta * v[v > 0].mean() / R**2, rel=0.25)
    assert d["double_twist_lower"] == pytest.approx(3 * dtheta * v[v < 0].mean() / R**2, rel=0.25)
    assert d["splay_ahead"] == pytest.approx(dtheta * u[u > 0].mean() / R**2, rel=0.25)
    assert d["splay_behind"] == pytest.approx(dtheta * u[u < 0].mean() / R**2, rel=0.25)


@pytest.mark.slow
def test_offcentre_defect_bends_the_centreline_and_a_central_one_does_not(reduced):
    root, _ = reduced
    data = _data(root, "offcentre")
    groups = starts_by_rd(data)
    assert list(groups) == [0.0, 1.0, 2.0, 3.0]
    assert all(sorted(t["attrs"]["amplitude"] for t in starts) == [0.5, 1.0] for starts in groups.values())
    tasks = list(data["tasks"].values())
    assert all(t["converged"].all() and list(t["gamma"]) == [200.0, 400.0] for t in tasks)
    scan = offcentre_scan(data)
    for j, starts in enumerate(groups.values()):  # the scan holds the lower start at each gamma
        np.testing.assert_array_equal(scan["E_total"][:, j], np.min([t["E_total"] for t in starts], axis=0))
    R = tasks[0]["attrs"]["R"]
    for step in (0, 1):
        kappa = dict(zip(scan["r_d"], scan["kappa_c"][step] * R))
        assert kappa[0.0] < 1e-2  # the 5-fold symmetric cross-section twists about a straight axis
        assert kappa[1.0] > 10 * kappa[0.0] and kappa[1.0] > 0.05  # an off-axis defect bends it
    for t in groups[0.0]:
        c = t["centreline_last"]
        assert np.abs(c - c.mean(axis=0)).max() < 0.05  # (in Delta0)


def _start(r_d, A, E, run):
    n = len(E)
    return {
        "gamma": np.array([1580.0, 5000.0][:n]),
        "E_total": np.array(E),
        "kappa_c_mean": np.full(n, 0.01 * (1 + r_d)),
        "mean_tilt": np.full(n, 0.3),
        "converged": np.array([r <= 1.0 for r in run]),
        "max_run": np.array(run),
        "attrs": {"r_d": r_d, "amplitude": A},
    }


def test_offcentre_scan_keeps_the_lowest_resolved_start():
    # at r_d = 1 the lower start (A = 1) ran beyond max_run at gamma = 5,000: the scan keeps the
    # other one there, and says that a minimum is unresolved where no start has one within it
    data = {
        "attrs": {"max_run_limit": 1.0},
        "tasks": {
            "a": _start(1.0, 1.0, [10.0, 8.0], [0.5, 3.0]),
            "b": _start(1.0, 0.5, [10.5, 9.0], [0.5, 0.7]),
            "c": _start(2.0, 1.0, [7.0, 6.0], [0.4, 2.0]),
        },
    }
    assert list(resolved(data, data["tasks"]["a"])) == [True, False]
    scan = offcentre_scan(data)
    np.testing.assert_array_equal(scan["amplitude"], [[1.0, 1.0], [0.5, 1.0]])
    np.testing.assert_array_equal(scan["E_total"], [[10.0, 7.0], [9.0, 6.0]])
    np.testing.assert_array_equal(scan["resolved"], [[True, True], [True, False]])
    old = {
        "attrs": {},
        "tasks": {"a": {k: v for k, v in _start(1.0, 1.0, [1.0], [5.0]).items() if k != "max_run"}},
    }
    assert resolved(old, old["tasks"]["a"]).all()  # compact data made before max_run: no verdict


def test_sharpening_threshold_on_a_grid_finer_near_the_rise():
    # <delta theta> = tanh(ln(gamma / 2,400) / 0.1): steepest at gamma = 2,400; a 1.41x grid
    # with 1.12x steps between 1,581 and 4,452 finds the 1.12x step around 2,400
    coarse = np.geomspace(100, 25000, 17)
    gamma = np.concatenate([coarse[:8], np.geomspace(coarse[8], coarse[11], 10), coarse[12:]])
    dtheta = np.tanh(np.log(gamma / 2400) / 0.1)
    k = int(np.searchsorted(gamma, 2400))
    threshold = sharpening_gamma(gamma, dtheta)
    assert threshold == pytest.approx(np.sqrt(gamma[k - 1] * gamma[k]))
    step = sharpening_step(gamma, dtheta)
    assert gamma[step + 1] / gamma[step] == pytest.approx((coarse[11] / coarse[8]) ** (1 / 9))
    assert sharpening_gamma(coarse, np.tanh(np.log(coarse / 2400) / 0.1)) == pytest.approx(
        np.sqrt(coarse[9] * coarse[10])
    )


@pytest.mark.slow
def test_sevenfold_tilts_about_its_centreline_more_as_gamma_grows(reduced):
    root, _ = reduced
    for t in _data(root, "sevenfold")["tasks"].values():
        assert t["converged"].all()
        assert np.all(np.diff(t["gamma"]) > 0)  # the sweep goes up
        assert np.all(np.diff(t["mean_dtheta"]) > 0)  # more tilt about the centreline at every step


@pytest.mark.slow
def test_report_rows_figures_and_regeneration_from_compact_data(reduced):
    root, report = reduced
    out = root / "out"
    five = [r for r in report["rows"] if r["figure"] == "fivefold"]
    assert any("homogeneously twisted" in r["paper"] and r["verdict"] == "agrees" for r in five)
    assert any("lowest energy" in r["paper"] and r["verdict"] == "agrees" for r in five)
    assert {r["verdict"] for r in report["rows"]} <= {"agrees", "differs", "reported", "not run"}
    off = [r for r in report["rows"] if r["figure"] == "offcentre"]
    assert any("non-monotone" in r["paper"] and r["verdict"] in ("agrees", "differs") for r in off)
    assert any("grows with gamma" in r["paper"] and r["verdict"] in ("agrees", "differs") for r in off)
    seven = [r for r in report["rows"] if r["figure"] == "sevenfold"]
    assert any("sharpens" in r["paper"] and "L/R = 2: gamma = " in r["ours"] for r in seven)
    for figure in ("fivefold", "sevenfold-rigid", "offcentre", "sevenfold"):
        pngs = [p for p in report["figures"][figure] if p.endswith(".png")]
        assert len(pngs) >= 2
        for p in pngs:
            assert (out / p).stat().st_size > 10_000
            assert f"]({p})" in (out / "reproduction.md").read_text()
    before = json.loads((out / "reproduction" / "comparison.json").read_text())
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "lmpbundle",
            "reproduce",
            "fivefold",
            "sevenfold-rigid",
            "offcentre",
            "sevenfold",
            "--from-results",
            "--out",
            str(out),
            "--runs",
            str(root / "nothing"),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    after = json.loads((out / "reproduction" / "comparison.json").read_text())
    assert after["rows"] == before["rows"]
    assert not (root / "nothing").exists()  # nothing ran


def test_unknown_figure_is_refused_before_anything(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "lmpbundle",
            "reproduce",
            "sixfold",
            "--out",
            str(tmp_path / "o"),
            "--runs",
            str(tmp_path / "r"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert "FIGURE = 'sixfold' is invalid: allowed fivefold, fivefold-l0, sevenfold-rigid" in proc.stderr
    assert not (tmp_path / "o").exists() and not (tmp_path / "r").exists()


def test_an_interrupted_campaign_stops_cleanly_and_from_runs_reports_what_it_has(tmp_path):
    import signal
    import time

    runs, out = tmp_path / "runs", tmp_path / "out"
    cmd = [
        sys.executable,
        "-m",
        "lmpbundle",
        "reproduce",
        "sevenfold-rigid",
        "--runs",
        str(runs),
        "--out",
        str(out),
    ]
    proc = subprocess.Popen(cmd + ["--quiet"], stderr=subprocess.PIPE, text=True)
    tasks = runs / "sevenfold-rigid-reduced" / "tasks"
    t0 = time.time()
    while not list(tasks.glob("*/step_0000.done")):
        assert proc.poll() is None and time.time() - t0 < 300, "no minimum before the campaign ended"
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    # stopped, or (its last minima done within the moment) finished: never a traceback
    assert proc.returncode in (0, 130) and "Traceback" not in err
    assert proc.returncode == 0 or "the same command resumes" in err
    # the minima the run stored (a step that completed on disk as the driver stopped is ingested
    # by the resumed run)
    res = read_results(runs / "sevenfold-rigid-reduced")
    done = sum(len(t["gamma"]) for t in res["tasks"].values())
    assert done >= 1
    report = subprocess.run(cmd + ["--from-runs"], capture_output=True, text=True, timeout=300)
    assert report.returncode == 0, report.stderr
    rows = json.loads((out / "reproduction" / "comparison.json").read_text())["rows"]
    rigid = [r for r in rows if r["figure"] == "sevenfold-rigid"]
    so_far = f"; {done} of 4 minima computed so far"
    assert rigid and all((so_far in r["protocol"]) == (done < 4) for r in rigid[:-1])
