"""The benchmark machinery (benchmarks/bench.py) computes what it claims (no timing is asserted
here)."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import wrinkled_bundle

from lmpbundle.energy import reference
from lmpbundle.energy.model import Model
from lmpbundle.lammps.datafiles import write_bundle
from lmpbundle.lammps.session import LammpsSession

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench.py"


def _load_bench():
    """benchmarks/bench.py, a script beside the package, imported from its path."""
    spec = importlib.util.spec_from_file_location("bench", BENCH)
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench"] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


bench = _load_bench()


def test_fix_external_path_gives_the_reference_energy_and_forces(tmp_path, monkeypatch):
    b, m = bench.Case(R=3.0, length_ratio=2.0).build()
    write_bundle(b, tmp_path / "b.data")
    monkeypatch.chdir(tmp_path)
    lmp = bench.external_lammps(b, m, "b.data")
    pe = lmp.get_thermo("pe")
    ids = np.ctypeslib.as_array(lmp.extract_atom("id"), shape=(lmp.get_natoms(),))
    f = np.ctypeslib.as_array(lmp.extract_atom("f")[0], shape=(lmp.get_natoms() * 3,)).reshape(-1, 3)
    f = f[np.argsort(ids)].copy()
    lmp.close()
    e = reference.energy(b.xy, b.pairs, m)
    assert pe == pytest.approx(e.E_total, rel=1e-12)  # thermo_modify norm no
    np.testing.assert_allclose(f[:, :2], -e.gradient.reshape(-1, 2), atol=1e-12 * np.abs(e.gradient).max())
    np.testing.assert_array_equal(f[:, 2], 0.0)


def test_time_to_minimum_methods_agree_on_the_minimum(tmp_path):
    r = bench.time_to_minimum(bench.Case(R=2.0, length_ratio=2.0), tmp_path, styles=("cg", "hftn"))
    by = {x["method"]: x for x in r["runs"]}
    e_scipy = by["scipy L-BFGS-B (reference)"]["E"]
    # LAMMPS energies are the reference's (not normalised by atom count): hftn and L-BFGS find
    # the same minimum; cg may stop early on the kinks of E_coh (it is judged, not assumed)
    assert by["lammps hftn"]["E"] == pytest.approx(e_scipy, rel=1e-6)
    # the same L-BFGS on the plugin's energy and forces lands on the same minimum, and so does
    # the preconditioned L-BFGS on either
    assert by["scipy L-BFGS-B (plugin)"]["E"] == pytest.approx(e_scipy, rel=1e-6)
    # the plugin's bundle/minimize (the default minimiser) on 1 and 2 ranks, its cost per evaluation
    for ranks in ("1 rank", "2 ranks"):
        ours = by[f"lmpbundle bundle/lbfgs ({ranks})"]
        assert ours["E"] == pytest.approx(e_scipy, rel=1e-6) and ours["stop_criterion"] == "energy tolerance"
    mz = r["minimizer"]
    assert mz["evaluations"] == by["lmpbundle bundle/lbfgs (1 rank)"]["evaluations"] and mz["ms_per_eval"] > 0
    # best of three rounds, each repeating the same minimisation to the last bit
    assert len(mz["ms_per_eval_runs"]) == 3 and mz["ms_per_eval"] == min(mz["ms_per_eval_runs"])
    assert mz["reproducible"] and mz["ranks_2"]["reproducible"]
    assert mz["ratio_to_plugin"] == pytest.approx(mz["ms_per_eval"] / mz["plugin_ms_per_eval_at_minimum"])
    # round by round: each round's minimisation against the plugin's evaluation right after it
    plugin = mz["plugin_ms_per_eval_at_minimum_runs"]
    assert len(plugin) == 3 and mz["plugin_ms_per_eval_at_minimum"] == min(plugin) > 0
    assert mz["ratio_to_plugin_runs"] == pytest.approx(
        [t / p for t, p in zip(mz["ms_per_eval_runs"], plugin)]
    )
    assert mz["ratio_to_plugin_median"] == pytest.approx(float(np.median(mz["ratio_to_plugin_runs"])))
    assert abs(mz["ranks_2"]["E_difference"]) <= 1e-6 * abs(e_scipy)
    for engine in ("plugin", "reference"):
        ours = by[f"lmpbundle L-BFGS ({engine})"]
        assert ours["E"] == pytest.approx(e_scipy, rel=1e-6) and ours["stop_criterion"] == "energy tolerance"
        assert ours["tilt_difference_deg"] < 0.01
    assert r["E_best"] == min(x["E"] for x in r["runs"])
    for x in r["runs"]:
        assert x["E"] >= r["E_best"]
        if abs(x["E"] - r["E_best"]) <= 1e-6 * r["E_best"]:
            assert x["reached"]
    assert r["fastest"] in by and by[r["fastest"]]["reached"]
    for x in r["runs"]:
        if x["reached"]:
            assert 0 < x["evals_to_target"] <= x["evaluations"] * 1.0001
            assert x["tilt_difference_deg"] < 0.1
    # after as many evaluations as the shortest run made, every run is at or above its final energy
    assert r["common_evals"] == min(x["evaluations"] for x in r["runs"])
    for x in r["runs"]:
        assert x["E_at_common_evals"] >= x["E"] * (1 - 1e-12)


def test_nudged_runs_measure_the_spread_of_the_default_minimiser(tmp_path):
    case = bench.Case(R=2.0, length_ratio=2.0)
    nd = bench.nudged_evaluations(case, tmp_path, bench.ttm_minimizer(), nudges=2)
    assert len(nd["E"]) == len(nd["evaluations"]) == len(nd["evaluations_to_target"]) == 3
    # the first run is the seed itself: the plain benchmark run, to the last bit
    b, m = case.build()
    plain = bench._bundle_minimum(b, m, tmp_path / "plain", bench.ttm_minimizer(), 1)
    assert (nd["E"][0], nd["evaluations"][0]) == (plain["E"], plain["evaluations"])
    # a nudge of 1e-6 Delta0 reaches the same minimum of this small bundle, by another path
    assert nd["E_best"] == min(nd["E"]) and max(nd["E"]) <= nd["E_best"] * (1 + 1e-6)
    assert nd["reached"] == 3 and len(set(nd["E"])) > 1
    for to_target, total in zip(nd["evaluations_to_target"], nd["evaluations"]):
        assert 0 < to_target <= total
    assert nd["median_to_target"] == float(np.median(nd["evaluations_to_target"]))
    assert "nudged copies" in bench.ttm_markdown(
        {"case": case.__dict__, "vertices": 0, "rel_energy": 1e-6, "E_best": 1.0, "runs": [], "fastest": None}
        | {"nudged": nd}
    )


def test_bench_script_json_has_every_engine(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            str(BENCH),
            "--size",
            "small",
            "--json",
            "--markdown",
            str(tmp_path / "t.md"),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    for engine in ("lammps", "external", "reference"):
        assert out["engines"][engine]["ms_per_eval"] > 0
        assert out["engines"][engine]["ns_per_contact"] == pytest.approx(
            1e6 * out["engines"][engine]["ms_per_eval"] / out["contacts"]
        )
        assert out["engines"][engine]["peak_memory_MB"] > 10
    assert set(out["mpi"]) == {"1", "2"} and out["mpi"]["2"] > 0
    runs = out["engines"]["lammps"]["ms_per_eval_runs"]  # the plugin row is the best of its runs
    assert len(runs) == out["repeats"] >= 3 and out["engines"]["lammps"]["ms_per_eval"] == min(runs)
    assert out["vertices"] == out["N_f"] * out["N_v"] == 76 * 201
    seed, bent = out["engines"]["lammps"], out["kinked"]  # the kink: slope 2 at mid-height
    assert 1.8 < bent["largest_slope"] < 2.1 and out["ratios"]["kinked/seed"] == pytest.approx(
        bent["ms_per_eval"] / seed["ms_per_eval"]
    )
    assert bent["searched_fraction"] > seed["searched_fraction"] and bent["segments_per_contact"] >= 2
    assert "| numpy reference alone |" in (tmp_path / "t.md").read_text()


@pytest.mark.parametrize(
    "option, value", [("--maxeval", "0"), ("--maxiter", "-3"), ("--scipy-wall", "0"), ("--rounds", "0")]
)
def test_bench_script_rejects_bad_caps_before_running(tmp_path, option, value):
    proc = subprocess.run(
        [
            sys.executable,
            str(BENCH),
            "--minimize",
            option,
            value,
            "--workdir",
            str(tmp_path / "w"),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert option in proc.stderr and "range" in proc.stderr
    assert not (tmp_path / "w").exists()


def test_session_energy_gradient_is_the_reference(tmp_path):
    # E and gradient through the in-process LAMMPS + plugin, at a tilted, wrinkled configuration
    # and after moving the vertices by less and by more than half the skin (0.15: LAMMPS then
    # re-neighbours and re-sorts inside the one-step run)
    b = wrinkled_bundle("7", R=3, length_ratio=2, seed_n=2, A=0.4, wrinkle=0.1)
    m = Model.from_gamma(300, 3, l0=b.l0)
    with LammpsSession(b, m, tmp_path, skin=0.3) as session:
        wave = np.sin(np.arange(b.xy.size)).reshape(b.xy.shape)
        for xy in (b.xy, b.xy + 0.05 * wave, b.xy + 0.3 * wave, b.xy):
            e, g = session.energy_gradient(xy.ravel())
            ref = reference.energy(xy, b.pairs, m)
            assert e == pytest.approx(ref.E_total, rel=1e-10)
            assert np.abs(g - ref.gradient.ravel()).max() < 1e-8 * np.abs(ref.gradient).max()
        session.set_model(Model(B=2 * m.B, eps=m.eps, l0=m.l0))  # a sweep's next step
        e, _ = session.energy_gradient(b.xy.ravel())
        ref = reference.energy(b.xy, b.pairs, m)
        assert e == pytest.approx(ref.E_coh + 2 * ref.E_bend, rel=1e-10)
