"""Benchmarks: force evaluation, MPI, time to a minimum, scaling.

    python benchmarks/bench.py [--size small|medium|paper] [--minimize [--all-methods]]
        [--scaling] [--json] [--markdown FILE] [--workdir DIR]   (--help: every option)

A script beside the package, not part of it: it measures lmpbundle (installed, or a source tree
on ``PYTHONPATH``) from outside; ``benchmarks/run_all.py`` runs every benchmark through it.
Everything a report compares is measured in one call, so the ratios hold on a noisy machine.

* Force evaluation: LAMMPS ``run N`` with no integrator (positions fixed, every step is one
  evaluation of bending + cohesion, no re-neighbouring), time from LAMMPS's "Loop time", for
  (a) the plugin (``angle_style bundle/bend`` + ``fix bundle/contact``), (b) LAMMPS with
  ``fix external pf/callback`` and a numpy callback computing the same energy and forces
  (:func:`lmpbundle.energy.reference.energy`), (c) the numpy reference alone (best of several calls).
  Each engine runs in its own child process; its peak resident memory comes from ``wait4``.
* MPI: the plugin on 1 and 2 ranks, speed-up and efficiency. The plugin's times are the best
  of several runs taken in turn, 1 and 2 ranks alternating (the others are kept).
* Time to a minimum from the same seed: LAMMPS min styles (one stage each, thermo every
  iteration with the ``cpu`` clock), lmpbundle's preconditioned L-BFGS (:mod:`lmpbundle.minimize.lbfgs`)
  and scipy L-BFGS-B, each on the plugin and on the reference; the target is the
  lowest final energy of all methods, reached when within ``rel_energy`` of it. Evaluations to
  the target for LAMMPS are iterations-to-target x (evaluations / iterations) of that run.
* A bent state: the plugin at the same bundle with every layer above the middle shifted by
  2 Delta0 across a kink a few layers wide (slope ~2 there, the seed's elsewhere), as the
  off-centre minima bend; its cost against the seed's in the same run, and the fraction of
  contacts its certificate leaves to the general search (``f_coh[3]``).
* Scaling: plugin ms per evaluation against vertex count, fitted exponent.
"""

from __future__ import annotations

import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import click
import numpy as np
from threadpoolctl import threadpool_limits

from lmpbundle.analysis.fits import fit_power_law
from lmpbundle.energy import reference
from lmpbundle.energy.model import Model
from lmpbundle.errors import LammpsError
from lmpbundle.geometry.bundle import Bundle, apply_seed, extrude, mean_tilt
from lmpbundle.geometry.crosssection import disclination
from lmpbundle.lammps.datafiles import read_bundle, read_dump_positions, write_bundle
from lmpbundle.lammps.decks import (
    communication_cutoff,
    render_deck,
    render_external_deck,
    render_minimization,
)
from lmpbundle.lammps.environment import lammps_environment
from lmpbundle.lammps.processes import lammps_command
from lmpbundle.lammps.session import LammpsSession, minimize_function
from lmpbundle.minimize.precondition import BundlePreconditioner
from lmpbundle.minimize.record import parse_minimization
from lmpbundle.minimize.settings import Minimizer

SIZES = {"small": 5.0, "medium": 7.0, "paper": 10.0}  # R; 5-fold, L/R = 8, l0 = 0.2
CHILD = "--child"  # first argument of the child processes of child_eval


@dataclass(frozen=True)
class Case:
    """A benchmark bundle: defect, R, L/R, l0, gamma, twist seed n and amplitude."""

    defect: str = "5"
    R: float = 10.0
    length_ratio: float = 8.0
    l0: float = 0.2
    gamma: float = 100.0
    seed: int = 1
    amplitude: float = 0.2

    def build(self) -> tuple[Bundle, Model]:
        b = extrude(disclination(self.R, self.defect), self.R, self.length_ratio, self.l0)
        return apply_seed(b, self.R, self.seed, self.amplitude), Model.from_gamma(
            self.gamma, self.R, l0=self.l0
        )


def kinked(b: Bundle, shift: float = 2.0, width: float = 0.5) -> Bundle:
    """``b`` with every layer above the middle shifted by ``shift`` (Delta0) along x, across a
    tanh kink of ``width`` (Delta0) at mid-height: the largest slope is ``shift / (2 width)``."""
    u = 0.5 * shift * (1 + np.tanh((b.z - 0.5 * b.length) / width))
    return b.with_xy(b.xy + np.stack([u, np.zeros_like(u)], axis=-1)[None])


def contacts(b: Bundle) -> int:
    """Vertex-neighbour contacts: each vertex with each neighbour filament (both directions)."""
    return 2 * len(b.pairs) * b.n_layers


def machine() -> str:
    cpu = platform.processor() or ""
    try:
        cpu = next(ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{cpu} ({len(os.sched_getaffinity(0))} cores), {platform.system()} {platform.machine()}"


def _run_measured(cmd: list[str], cwd: Path, env: dict) -> tuple[str, float]:
    """Run a child to completion; its stdout and peak resident memory in MB (``wait4``)."""
    with open(cwd / "child.out", "w") as out, open(cwd / "child.err", "w") as err:
        p = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=out, stderr=err)
        _, status, usage = os.wait4(p.pid, 0)
        p.returncode = os.waitstatus_to_exitcode(status)
    text = (cwd / "child.out").read_text()
    if p.returncode != 0:
        raise LammpsError(
            f"benchmark child {' '.join(cmd[:3])} failed ({p.returncode}):\n"
            f"{(cwd / 'child.err').read_text()[-2000:]}"
        )
    return text, usage.ru_maxrss / 1024.0


def _loop_ms(log: str, steps: int) -> float:
    return 1e3 * float(re.findall(r"Loop time of ([0-9.eE+-]+) on", log)[-1]) / steps


def plugin_eval(b: Bundle, m: Model, workdir: Path, np_ranks: int = 1, steps: int = 200) -> dict:
    """ms per evaluation of the plugin path (and peak memory for one rank)."""
    workdir.mkdir(parents=True, exist_ok=True)
    data, topo = write_bundle(b, workdir / "bench.data")
    deck = render_deck(
        data_file=data.name,
        topology_file=topo.name,
        model=m,
        comm_cutoff=communication_cutoff(b),
        mode="energy",
        title="benchmark: force evaluation",
    )
    windows = 'print "WINDOWS $(f_coh[1]:%.6f) $(f_coh[3]:%.6f)"\n'  # after the last evaluation
    (workdir / "bench.in").write_text(deck + f"thermo {steps}\nrun {steps}\n" + windows)
    cmd = lammps_command(np_ranks) + ["-in", "bench.in", "-log", "bench.log", "-screen", "none", "-nocite"]
    _, rss = _run_measured(cmd, workdir, lammps_environment())
    log = (workdir / "bench.log").read_text()
    tested, searched = map(float, re.search(r"^WINDOWS (\S+) (\S+)", log, re.M).groups())
    out = {"ms_per_eval": _loop_ms(log, steps), "segments_per_contact": tested, "searched_fraction": searched}
    if np_ranks == 1:
        out["peak_memory_MB"] = rss
    return out


def _child(engine: str, data: str, B: float, eps: float, l0: float, bending: str, steps: int) -> dict:
    """Inside a child process: time the reference alone or LAMMPS + fix external + reference."""
    b = read_bundle(data)
    m = Model(B=B, eps=eps, l0=l0, bending=bending)
    if engine == "reference":
        reference.energy(b.xy, b.pairs, m)
        times = []
        for _ in range(steps):
            t = time.perf_counter()
            reference.energy(b.xy, b.pairs, m)
            times.append(time.perf_counter() - t)
        return {"ms_per_eval": 1e3 * min(times)}
    lmp = external_lammps(b, m, Path(data).name, thermo_every=steps)
    lmp.command(f"run {steps}")
    lmp.close()
    return {"ms_per_eval": _loop_ms(Path("external.log").read_text(), steps)}


def external_lammps(b: Bundle, m: Model, data_file: str, thermo_every: int = 1000, log: str = "external.log"):
    """An in-process LAMMPS (the wheel's Python module) on ``data_file`` whose forces and energy
    come from :func:`lmpbundle.energy.reference.energy` through ``fix external``; after ``run 0``."""
    from lmpbundle.lammps.environment import preload_mpi

    preload_mpi()
    from lammps import lammps

    lmp = lammps(cmdargs=["-screen", "none", "-log", log, "-nocite"])
    for line in render_external_deck(
        data_file=data_file, comm_cutoff=communication_cutoff(b), thermo_every=thermo_every
    ).splitlines():
        lmp.command(line)
    shape = b.xy.shape

    def forces(_, ntimestep, nlocal, tag, x, f):
        order = np.argsort(tag)
        e = reference.energy(x[order, :2].reshape(shape), b.pairs, m)
        f[order, :2] = -e.gradient.reshape(-1, 2)
        f[:, 2] = 0.0
        lmp.fix_external_set_energy_global("ext", e.E_total)

    lmp.set_fix_external_callback("ext", forces, None)
    lmp.command("run 0")
    return lmp


def child_eval(engine: str, b: Bundle, m: Model, workdir: Path, steps: int) -> dict:
    """ms per evaluation and peak memory of the ``reference`` or ``external`` engine."""
    workdir.mkdir(parents=True, exist_ok=True)
    data, _ = write_bundle(b, workdir / "bench.data")
    cmd = [
        sys.executable,
        str(Path(__file__).resolve()),
        CHILD,
        engine,
        data.name,
        repr(m.B),
        repr(m.eps),
        repr(m.l0),
        m.bending,
        str(steps),
    ]
    text, rss = _run_measured(cmd, workdir, lammps_environment())
    return {**json.loads(text.strip().splitlines()[-1]), "peak_memory_MB": rss}


def best_plugin_evals(
    arms: dict[str, tuple[Bundle, int]], m: Model, workdir: Path, steps: int, repeats: int
) -> dict:
    """The plugin's ms per evaluation of each arm (name: bundle and rank count), best of
    ``repeats`` runs taken in turn (arm 1, arm 2, ..., arm 1, ...): on a machine whose speed
    drifts the minimum is the code's cost, the slower runs also measure the neighbours. Every
    run's time is kept (``ms_per_eval_runs``), the peak memory of 1-rank arms is the largest of
    the runs; the window statistics are those after the last run's last evaluation."""
    runs: dict[str, list] = {k: [] for k in arms}
    for _ in range(repeats):
        for name, (b, ranks) in arms.items():
            runs[name].append(plugin_eval(b, m, workdir / f"plugin_{name}", ranks, steps))
    out = {}
    for name, rs in runs.items():
        out[name] = {
            "ms_per_eval": min(r["ms_per_eval"] for r in rs),
            "ms_per_eval_runs": [r["ms_per_eval"] for r in rs],
            "segments_per_contact": rs[-1]["segments_per_contact"],
            "searched_fraction": rs[-1]["searched_fraction"],
        }
        if arms[name][1] == 1:
            out[name]["peak_memory_MB"] = max(r["peak_memory_MB"] for r in rs)
    return out


def force_benchmark(size: str, workdir: Path, steps: int = 100, repeats: int = 5) -> dict:
    """Engines, ratios, MPI and memory for one size (module docstring)."""
    case = Case(R=SIZES[size])
    b, m = case.build()
    nc = contacts(b)
    bent = kinked(b)
    best = best_plugin_evals({"np1": (b, 1), "np2": (b, 2), "kinked": (bent, 1)}, m, workdir, steps, repeats)
    lam, lam2, kink = best["np1"], best["np2"], best["kinked"]
    kink["largest_slope"] = float((np.linalg.norm(np.diff(bent.xy, axis=1), axis=-1) / b.l0).max())
    ext = child_eval("external", b, m, workdir / "external", max(steps // 10, 5))
    ref = child_eval("reference", b, m, workdir / "reference", 5)
    engines = {"lammps": lam, "external": ext, "reference": ref}
    for v in engines.values():
        v["ns_per_contact"] = 1e6 * v["ms_per_eval"] / nc
    return {
        "size": size,
        "case": case.__dict__,
        "N_f": b.n_filaments,
        "N_v": b.n_layers,
        "vertices": b.n_filaments * b.n_layers,
        "contacts": nc,
        "machine": machine(),
        "repeats": repeats,
        "engines": engines,
        "mpi": {"1": lam["ms_per_eval"], "2": lam2["ms_per_eval"]},
        "kinked": kink,
        "ratios": {
            "kinked/seed": kink["ms_per_eval"] / lam["ms_per_eval"],
            "reference/lammps": ref["ms_per_eval"] / lam["ms_per_eval"],
            "external/lammps": ext["ms_per_eval"] / lam["ms_per_eval"],
            "mpi_speedup_2": lam["ms_per_eval"] / lam2["ms_per_eval"],
            "mpi_efficiency_2": lam["ms_per_eval"] / lam2["ms_per_eval"] / 2,
        },
    }


def scaling(workdir: Path, radii=(3.0, 4.0, 5.0, 7.0, 10.0), steps: int = 100, repeats: int = 3) -> dict:
    """Plugin ms per evaluation (best of ``repeats``) against vertex count (5-fold, L/R = 8) and
    the fitted exponent."""
    points = []
    for R in radii:
        b, m = Case(R=R).build()
        ms = best_plugin_evals({"np1": (b, 1)}, m, workdir / f"scaling_R{R:g}", steps, repeats)["np1"][
            "ms_per_eval"
        ]
        points.append(
            {"R": R, "vertices": b.n_filaments * b.n_layers, "contacts": contacts(b), "ms_per_eval": ms}
        )
    law = fit_power_law([p["vertices"] for p in points], [p["ms_per_eval"] for p in points])
    return {"points": points, "exponent": law.exponent, "exponent_err": law.exponent_err}


_THERMO = re.compile(r"^\s*(\d+)\s+([-+0-9.eE]+)\s+([-+0-9.eE]+)\s+([-+0-9.eE]+)\s*$")


def _write_minimum_deck(b: Bundle, m: Model, workdir: Path, title: str, minimisation: str) -> None:
    """``workdir/min.in``: ``b`` from ``start.data``, the lines ``minimisation``, then the minimum
    as ``minimum.dump`` (17 digits)."""
    workdir.mkdir(parents=True, exist_ok=True)
    data, topo = write_bundle(b, workdir / "start.data")
    deck = render_deck(
        data_file=data.name,
        topology_file=topo.name,
        model=m,
        comm_cutoff=communication_cutoff(b),
        mode="energy",
        title=title,
    )
    deck += (
        minimisation
        + "write_dump all custom minimum.dump id mol type x y z modify sort id format float %.17g\n"
    )
    (workdir / "min.in").write_text(deck)


def _lammps_minimum(
    b: Bundle, m: Model, style: str, workdir: Path, minimizer: Minimizer, timestep: float = 0.005
) -> dict:
    _write_minimum_deck(
        b,
        m,
        workdir,
        f"benchmark: time to minimum, {style}",
        "thermo_style custom step pe fnorm cpu\nthermo_modify norm no format float %.17g\nthermo 1\n"
        f"reset_timestep 0\ntimestep {timestep!r}\nmin_style {style}\n"
        f"minimize {minimizer.etol!r} {minimizer.ftol!r} {minimizer.maxiter} {minimizer.maxeval}\n",
    )
    cmd = lammps_command(1) + ["-in", "min.in", "-log", "min.log", "-screen", "none", "-nocite"]
    t = time.perf_counter()
    _run_measured(cmd, workdir, lammps_environment())
    return {**read_lammps_minimum(workdir, b, style), "wall_s": time.perf_counter() - t}


def read_lammps_minimum(workdir: Path, b: Bundle, style: str) -> dict:
    """The record of a finished time-to-minimum run in ``workdir`` (its ``min.log`` and
    ``minimum.dump``); ``wall_s`` is LAMMPS's own loop time here."""
    log = (workdir / "min.log").read_text()
    body = log[log.rindex("Step") if "Step" in log else 0 :]
    rows = np.array([[float(v) for v in mt.groups()] for mt in map(_THERMO.match, body.splitlines()) if mt])
    stats = parse_minimization(log)
    _, pos = read_dump_positions(workdir / "minimum.dump")
    xy = pos[:, :2].reshape(b.xy.shape)
    return {
        "method": f"lammps {style}",
        "E": float(rows[-1, 1]),
        "iterations": stats["iterations"],
        "evaluations": stats["evaluations"],
        "wall_s": float(rows[-1, 3]),
        "loop_s": float(rows[-1, 3]),
        "stop_criterion": stats["stop_criterion"],
        "mean_tilt": mean_tilt(xy, b.l0),
        "trace": {
            "iteration": rows[:, 0],
            "E": rows[:, 1],
            "time": rows[:, 3],
            "evals": rows[:, 0] * stats["evaluations"] / max(stats["iterations"], 1),
        },
    }


_BUNDLE_PROGRESS = re.compile(
    r"\s+bundle/minimize: iteration (\d+) E (\S+) fnorm \S+ evaluations (\d+) time (\S+)"
)


def _bundle_minimum(b: Bundle, m: Model, workdir: Path, minimizer: Minimizer, ranks: int = 1) -> dict:
    """The plugin's ``bundle/minimize`` (minimizer style ``bundle/lbfgs``) on ``ranks`` ranks, a
    progress line per iteration (``thermo 1``); ``loop_s`` is the command's own wall time."""
    _write_minimum_deck(
        b,
        m,
        workdir,
        f"benchmark: time to minimum, bundle/lbfgs on {ranks} ranks",
        "thermo 1\nreset_timestep 0\n" + render_minimization(replace(minimizer, style="bundle/lbfgs")),
    )
    cmd = lammps_command(ranks) + ["-in", "min.in", "-log", "min.log", "-screen", "none", "-nocite"]
    t = time.perf_counter()
    _run_measured(cmd, workdir, lammps_environment())
    wall = time.perf_counter() - t
    log = (workdir / "min.log").read_text()
    stats = parse_minimization(log)
    rows = np.array(
        [[float(v) for v in mt.groups()] for mt in map(_BUNDLE_PROGRESS.match, log.splitlines()) if mt]
    )
    timing = re.search(r"Loop time of (\S+) on", log[log.rindex("Minimization stats:") :])
    if timing is None:
        raise LammpsError(f"{workdir / 'min.log'}: bundle/minimize printed no loop time")
    loop = float(timing.group(1))
    _, pos = read_dump_positions(workdir / "minimum.dump")
    xy = pos[:, :2].reshape(b.xy.shape)
    E = float(reference.energy(xy, b.pairs, m).E_total)
    return {
        "method": f"lmpbundle bundle/lbfgs ({ranks} rank{'s' if ranks > 1 else ''})",
        "E": E,
        "iterations": stats["iterations"],
        "evaluations": stats["evaluations"],
        "wall_s": wall,
        "loop_s": loop,
        "ranks": ranks,
        "ms_per_eval": 1e3 * loop / stats["evaluations"],
        "stop_criterion": stats["stop_criterion"],
        "mean_tilt": mean_tilt(xy, b.l0),
        "xy": xy,
        "trace": {"iteration": rows[:, 0], "E": rows[:, 1], "time": rows[:, 3], "evals": rows[:, 2]},
    }


def _best_bundle_minima(
    b: Bundle, m: Model, workdir: Path, minimizer: Minimizer, ranks: tuple[int, ...], repeats: int
) -> list[dict]:
    """:func:`_bundle_minimum` on each rank count, ``repeats`` rounds taken in turn, each round
    closed by the plugin's own evaluation (1 rank, ``run 50``) at that round's 1-rank minimum; per
    rank count the first run's record with ``ms_per_eval`` the best of the rounds (every round's in
    ``ms_per_eval_runs``) and ``reproducible``: every round ended on the same energy after the
    same evaluations (a minimisation is deterministic on a given rank count). The first record
    also holds the plugin's time of each round, ``plugin_ms_per_eval_runs``: paired in time with
    that round's minimisations, so that their ratio is free of the machine's drift between rounds."""
    rounds, plugin = [], []
    for _ in range(max(repeats, 1)):
        rnd = [_bundle_minimum(b, m, workdir / f"min_bundle_np{r}", minimizer, r) for r in ranks]
        at_min = b.with_xy(rnd[0]["xy"])
        plugin.append(plugin_eval(at_min, m, workdir / "plugin_at_minimum", 1, 50)["ms_per_eval"])
        rounds.append(rnd)
    out = []
    for k in range(len(ranks)):
        runs = [rnd[k] for rnd in rounds]
        first = runs[0]
        first["ms_per_eval_runs"] = [r["ms_per_eval"] for r in runs]
        first["ms_per_eval"] = min(first["ms_per_eval_runs"])
        first["reproducible"] = all(
            r["E"] == first["E"] and r["evaluations"] == first["evaluations"] for r in runs
        )
        out.append(first)
    out[0]["plugin_ms_per_eval_runs"] = plugin
    return out


def _reference_function(b: Bundle, m: Model):
    def fun(x):
        e = reference.energy(x.reshape(b.xy.shape), b.pairs, m)
        return e.E_total, e.gradient.ravel()

    return fun


def _scipy_minimum(
    b: Bundle,
    m: Model,
    minimizer: Minimizer,
    max_wall_s: float | None = None,
    fun=None,
    method: str = "scipy L-BFGS-B (reference)",
) -> dict:
    """scipy L-BFGS-B from ``b.xy`` on ``fun`` (E, gradient of flat xy; the numpy reference by default)."""
    from scipy.optimize import minimize

    count = [0]
    trace: dict[str, list] = {"iteration": [], "E": [], "time": [], "evals": []}
    energy = fun or _reference_function(b, m)

    def counted(x):
        count[0] += 1
        return energy(x)

    def callback(intermediate_result):
        trace["iteration"].append(len(trace["E"]) + 1)
        trace["E"].append(float(intermediate_result.fun))
        trace["time"].append(time.perf_counter() - t0)
        trace["evals"].append(count[0])
        if max_wall_s is not None and trace["time"][-1] > max_wall_s:
            raise StopIteration  # scipy >= 1.11 ends the minimisation with the current iterate

    t0 = time.perf_counter()
    with threadpool_limits(1, user_api="blas"):  # as for lmpbundle's L-BFGS (see lmpbundle.lammps.session)
        res = minimize(
            counted,
            b.xy.ravel(),
            jac=True,
            method="L-BFGS-B",
            callback=callback,
            options=dict(
                ftol=max(minimizer.etol, 1e-15),
                gtol=minimizer.ftol,
                maxiter=minimizer.maxiter,
                maxfun=minimizer.maxeval,
                maxcor=20,
            ),
        )
    wall = time.perf_counter() - t0
    stop = str(res.message)
    if max_wall_s is not None and trace["time"] and trace["time"][-1] > max_wall_s:
        stop = f"wall-time cap of {max_wall_s:g} s ({stop})"
    return {
        "method": method,
        "E": float(res.fun),
        "iterations": int(res.nit),
        "evaluations": int(res.nfev),
        "wall_s": wall,
        "loop_s": wall,
        "stop_criterion": stop,
        "mean_tilt": mean_tilt(res.x.reshape(b.xy.shape), b.l0),
        "trace": {k: np.array(v) for k, v in trace.items()},
    }


def _lbfgs_minimum(b: Bundle, m: Model, minimizer: Minimizer, fun, method: str) -> dict:
    """lmpbundle's preconditioned L-BFGS (:mod:`lmpbundle.minimize.lbfgs`) from ``b.xy`` on ``fun``."""
    trace: dict[str, list] = {"iteration": [], "E": [], "time": [], "evals": []}

    def callback(it, E, evals):
        for k, v in zip(trace, (it, E, time.perf_counter() - t0, evals)):
            trace[k].append(v)

    t0 = time.perf_counter()
    res = minimize_function(fun, b.xy, minimizer, BundlePreconditioner.for_bundle(b, m), callback)
    wall = time.perf_counter() - t0
    return {
        "method": method,
        "E": res.E,
        "iterations": res.iterations,
        "evaluations": res.evaluations,
        "wall_s": wall,
        "loop_s": wall,
        "stop_criterion": res.stop_criterion,
        "mean_tilt": mean_tilt(res.x.reshape(b.xy.shape), b.l0),
        "trace": {k: np.array(v) for k, v in trace.items()},
    }


def time_to_minimum(
    case: Case,
    workdir: Path,
    styles=("cg", "fire", "hftn"),
    scipy: bool = True,
    minimizer: Minimizer | None = None,
    rel_energy: float = 1e-6,
    scipy_wall_s: float | None = None,
    scipy_plugin: bool = True,
    lbfgs_arms: bool = True,
    bundle_ranks: tuple[int, ...] = (1, 2),
    reference_arms: bool = True,
    bundle_repeats: int = 3,
) -> dict:
    """Each method from the same seed; evaluations and time to within ``rel_energy`` of the
    lowest energy any of them found (module docstring): the plugin's bundle/minimize on
    ``bundle_ranks`` (the default minimiser; its ms per evaluation against the plugin's own
    evaluation under ``minimizer``); LAMMPS ``styles``; lmpbundle's preconditioned L-BFGS in
    Python on the plugin (``lbfgs_arms``) and on the reference (``lbfgs_arms`` and
    ``reference_arms``); scipy L-BFGS-B on the plugin (``scipy_plugin``) and on the reference
    (``scipy`` and ``reference_arms``). ``scipy_wall_s`` caps the wall time of each scipy arm.
    bundle/minimize runs ``bundle_repeats`` times per rank count, in turn (as
    :func:`best_plugin_evals`): its ms per evaluation is the best of them."""
    minimizer = minimizer or ttm_minimizer()
    b, m = case.build()
    bundle_runs = _best_bundle_minima(b, m, workdir, minimizer, bundle_ranks, bundle_repeats)
    runs = list(bundle_runs) + [_lammps_minimum(b, m, s, workdir / f"min_{s}", minimizer) for s in styles]
    if lbfgs_arms or scipy_plugin:
        with LammpsSession(b, m, workdir / "session") as session:
            if lbfgs_arms:
                session.reset()
                runs.append(
                    _lbfgs_minimum(b, m, minimizer, session.energy_gradient, "lmpbundle L-BFGS (plugin)")
                )
            if scipy_plugin:
                session.reset()
                runs.append(
                    _scipy_minimum(
                        b,
                        m,
                        minimizer,
                        max_wall_s=scipy_wall_s,
                        fun=session.energy_gradient,
                        method="scipy L-BFGS-B (plugin)",
                    )
                )
    if lbfgs_arms and reference_arms:
        runs.append(
            _lbfgs_minimum(b, m, minimizer, _reference_function(b, m), "lmpbundle L-BFGS (reference)")
        )
    if scipy and reference_arms:
        runs.append(_scipy_minimum(b, m, minimizer, max_wall_s=scipy_wall_s))
    out = {"case": case.__dict__, "vertices": b.n_filaments * b.n_layers, "settings": minimizer.__dict__}
    if bundle_runs:
        # the default minimiser per evaluation against the plugin's own evaluation at the same
        # minimum (the cost of a contact search depends on the tilt), measured in this run: the
        # best of each, and round by round (each round's minimisation against the plugin right after)
        one = bundle_runs[0]
        one.pop("xy")
        plugin_runs = one.pop("plugin_ms_per_eval_runs")
        at_min = min(plugin_runs)
        per_round = [t / p for t, p in zip(one["ms_per_eval_runs"], plugin_runs)]
        summary: dict = {
            "style": "bundle/lbfgs",
            "ms_per_eval": one["ms_per_eval"],
            "ms_per_eval_runs": one["ms_per_eval_runs"],
            "reproducible": one["reproducible"],
            "evaluations": one["evaluations"],
            "plugin_ms_per_eval_at_minimum": at_min,
            "plugin_ms_per_eval_at_minimum_runs": plugin_runs,
            "ratio_to_plugin": one["ms_per_eval"] / at_min,
            "ratio_to_plugin_runs": per_round,
            "ratio_to_plugin_median": float(np.median(per_round)),
        }
        for r in bundle_runs[1:]:
            r.pop("xy")
            summary[f"ranks_{r['ranks']}"] = {
                "ms_per_eval": r["ms_per_eval"],
                "ms_per_eval_runs": r["ms_per_eval_runs"],
                "reproducible": r["reproducible"],
                "evaluations": r["evaluations"],
                "speedup_per_eval": one["ms_per_eval"] / r["ms_per_eval"],
                "E_difference": r["E"] - one["E"],
            }
        out["minimizer"] = summary
    return {**out, **compare_runs(runs, rel_energy)}


def nudged_evaluations(
    case: Case,
    workdir: Path,
    minimizer: Minimizer,
    nudges: int,
    amplitude: float = 1e-6,
    rel_energy: float = 1e-6,
) -> dict:
    """The default minimiser (bundle/lbfgs, 1 rank) from the case's seed and from ``nudges``
    copies of it with every coordinate moved by ``amplitude`` (Delta0) times a standard normal
    draw (numpy's generator seeded 1 .. ``nudges``). Where a symmetric seed breaks its symmetry on
    the way (the 7-fold bundle leans), round-off picks the way, so one run's evaluation count is
    one draw from a spread; these runs measure the spread. Per run: evaluations to within
    ``rel_energy`` of the lowest energy of all of them (None: not reached), and in all."""
    b, m = case.build()
    traces, finals, totals = [], [], []
    for k in range(nudges + 1):
        start = (
            b
            if k == 0
            else b.with_xy(b.xy + amplitude * np.random.default_rng(k).standard_normal(b.xy.shape))
        )
        r = _bundle_minimum(start, m, workdir / f"nudge_{k}", minimizer, 1)
        traces.append(r["trace"])
        finals.append(r["E"])
        totals.append(r["evaluations"])
    best = min(finals)
    to_target: list[float | None] = []
    for tr in traces:
        hit = np.flatnonzero(np.abs(tr["E"] - best) <= rel_energy * abs(best))
        to_target.append(float(tr["evals"][hit[0]]) if len(hit) else None)
    reached = [c for c in to_target if c is not None]
    return {
        "amplitude": amplitude,
        "rel_energy": rel_energy,
        "E_best": best,
        "E": finals,
        "evaluations": totals,
        "evaluations_to_target": to_target,
        "reached": len(reached),
        "median_to_target": float(np.median(reached)) if reached else None,
    }


def ttm_minimizer(maxiter: int = 30000, maxeval: int = 60000) -> Minimizer:
    """Tolerances and caps of every time-to-minimum method: one stage, etol 1e-12, ftol 1e-10."""
    return Minimizer(etol=1e-12, ftol=1e-10, maxiter=maxiter, maxeval=maxeval, polish=None)


def compare_runs(runs: list[dict], rel_energy: float = 1e-6) -> dict:
    """Target = lowest final energy of ``runs``; per run: reached, evaluations and time to the
    target, tilt difference to the best run; the fastest method that reached it."""
    best = min(r["E"] for r in runs)
    best_tilt = min(runs, key=lambda r: r["E"])["mean_tilt"]
    common = min(r["evaluations"] for r in runs)  # every run's energy after as many evaluations
    for r in runs:
        tr = r.pop("trace")
        upto = np.flatnonzero(np.asarray(tr["evals"]) <= common)
        r["E_at_common_evals"] = float(tr["E"][upto[-1]]) if len(upto) else None
        hit: np.ndarray | list = []
        if len(tr["E"]):
            hit = np.flatnonzero(np.abs(tr["E"] - best) <= rel_energy * abs(best))
        r["reached"] = bool(len(hit))
        r["evals_to_target"] = float(tr["evals"][hit[0]]) if len(hit) else None
        r["time_to_target_s"] = float(tr["time"][hit[0]]) if len(hit) else None
        r["tilt_difference_deg"] = float(np.degrees(abs(r["mean_tilt"] - best_tilt)))
    reached = [r for r in runs if r["reached"]]
    fastest = min(reached, key=lambda r: r["time_to_target_s"])["method"] if reached else None
    return {
        "E_best": best,
        "rel_energy": rel_energy,
        "common_evals": common,
        "runs": runs,
        "fastest": fastest,
    }


def analysis_benchmark(size: str) -> dict:
    """Seconds for the analysis of one configuration of this size (the twist seed): every
    observable (:func:`lmpbundle.analysis.observables.observables`) and the whole /analysis row with the
    middle layer's equivalent surface (:func:`lmpbundle.analysis.run.step_record`)."""
    from lmpbundle.analysis.observables import map_layers, observables
    from lmpbundle.analysis.run import step_record

    b, _ = Case(R=SIZES[size]).build()
    layers = map_layers(b.n_layers)
    t = time.perf_counter()
    observables(b.xy, b.l0, layers)
    t_obs = time.perf_counter() - t
    t = time.perf_counter()
    step_record(b.xy, b.l0, layers, b.pairs)
    return {"observables_s": t_obs, "row_with_surface_s": time.perf_counter() - t}


def run(
    size: str,
    workdir: Path | None = None,
    minimize: bool = False,
    scale: bool = False,
    minimizer: Minimizer | None = None,
    scipy_wall_s: float | None = None,
    all_methods: bool = False,
    rounds: int = 3,
    nudges: int = 0,
) -> dict:
    """The benchmarks of one call of this script: force evaluation at ``size``, optionally the
    time-to-minimum cases (5-fold at gamma = 100 of that size, a 7-fold R = size, L/R = 2 at
    gamma = 3000: the default minimiser on 1 and 2 ranks, ``rounds`` rounds each, and the Python
    L-BFGS; with ``all_methods`` also LAMMPS cg, fire, hftn, scipy and the numpy reference arms;
    with ``nudges`` the spread of the default minimiser's evaluations from nudged seeds,
    :func:`nudged_evaluations`) and the scaling series."""
    with tempfile.TemporaryDirectory(prefix="lmpbundle-bench-") as tmp:
        w = Path(workdir) if workdir is not None else Path(tmp)
        out = force_benchmark(size, w / f"force_{size}")
        out["analysis"] = analysis_benchmark(size)
        if scale:
            out["scaling"] = scaling(w / "scaling")
        if minimize:
            # the default minimiser and the Python L-BFGS only, unless all methods are asked for
            arms = (
                {}
                if all_methods
                else {"styles": (), "scipy": False, "scipy_plugin": False, "reference_arms": False}
            )
            out["time_to_minimum"] = []
            for name, c in ttm_cases(size).items():
                t = time_to_minimum(
                    c,
                    w / f"ttm_{name}_{size}",
                    minimizer=minimizer,
                    scipy_wall_s=scipy_wall_s,
                    bundle_repeats=rounds,
                    **arms,
                )
                if nudges:
                    t["nudged"] = nudged_evaluations(
                        c, w / f"nudged_{name}_{size}", minimizer or ttm_minimizer(), nudges
                    )
                out["time_to_minimum"].append(t)
    return out


def ttm_cases(size: str) -> dict[str, Case]:
    """The time-to-minimum cases at ``size``: 5-fold (L/R = 8) at gamma = 100 from the n = 1 twist
    seed, 7-fold (L/R = 2) at gamma = 3000 from the n = 0 seed."""
    R = SIZES[size]
    return {
        "5-fold": Case(R=R, gamma=100.0),
        "7-fold": Case(defect="7", R=R, length_ratio=2.0, gamma=3000.0, seed=0),
    }


def markdown(result: dict) -> str:
    """The markdown table of one :func:`run` result (RESULTS.md, docs/benchmarks.md)."""
    e = result["engines"]
    case = result["case"]
    lines = [
        f"Machine: {result['machine']}. Bundle: {case['defect']}-fold R = {case['R']:g}, "
        f"L/R = {case['length_ratio']:g}, l0 = {case['l0']:g}: {result['N_f']} filaments x "
        f"{result['N_v']} layers = {result['vertices']:,} vertices, {result['contacts']:,} contacts.",
        "",
        "| engine | ms per evaluation | ns per contact | peak memory (MB) |",
        "|---|---|---|---|",
    ]
    names = {
        "lammps": "LAMMPS + plugin, 1 rank",
        "external": "LAMMPS + fix external (numpy callback)",
        "reference": "numpy reference alone",
    }
    for k in ("lammps", "external", "reference"):
        lines.append(
            f"| {names[k]} | {e[k]['ms_per_eval']:.2f} | {e[k]['ns_per_contact']:.1f} | "
            f"{e[k].get('peak_memory_MB', float('nan')):.0f} |"
        )
    r = result["ratios"]
    lines.append(
        f"| LAMMPS + plugin, 2 ranks | {result['mpi']['2']:.2f} | "
        f"{1e6 * result['mpi']['2'] / result['contacts']:.1f} | |"
    )
    lines += [
        "",
        f"Plugin vs reference {r['reference/lammps']:.1f}x, vs fix external {r['external/lammps']:.1f}x; "
        f"2 ranks vs 1: {r['mpi_speedup_2']:.2f}x (efficiency {r['mpi_efficiency_2']:.0%}). Plugin rows: "
        f"best of {result.get('repeats', 1)} runs taken in turn (1 rank: "
        + ", ".join(f"{v:.2f}" for v in e["lammps"].get("ms_per_eval_runs", []))
        + " ms).",
    ]
    if "kinked" in result:
        k, seed = result["kinked"], e["lammps"]
        lines += [
            "",
            f"Bent state (every layer above the middle shifted by 2 Delta0 across a kink, largest slope "
            f"{k['largest_slope']:.2f}): {k['ms_per_eval']:.2f} ms per evaluation, 1 rank, "
            f"{r['kinked/seed']:.2f}x the seed's; contacts left to the general search "
            f"{k['searched_fraction']:.1%} (seed: {seed['searched_fraction']:.1%}), segments tested "
            f"per contact {k['segments_per_contact']:.2f} (seed: {seed['segments_per_contact']:.2f}).",
        ]
    if "analysis" in result:
        a = result["analysis"]
        lines += [
            "",
            f"Analysis of one configuration: every observable {a['observables_s']:.2f} s; the whole "
            f"/analysis row with the equivalent surface {a['row_with_surface_s']:.2f} s.",
        ]
    if "scaling" in result:
        s = result["scaling"]
        lines += ["", "| R | vertices | ms per evaluation |", "|---|---|---|"]
        lines += [f"| {p['R']:g} | {p['vertices']:,} | {p['ms_per_eval']:.2f} |" for p in s["points"]]
        lines += ["", f"Cost ~ vertices^{s['exponent']:.3f} +- {s['exponent_err']:.3f}."]
    for t in result.get("time_to_minimum", []):
        lines += ["", ttm_markdown(t)]
    return "\n".join(lines) + "\n"


def ttm_markdown(t: dict) -> str:
    """The table of one :func:`time_to_minimum` result."""
    c = t["case"]
    lines = [
        f"Time to a minimum, {c['defect']}-fold R = {c['R']:g}, L/R = {c['length_ratio']:g}, "
        f"gamma = {c['gamma']:g}, seed n = {c['seed']} ({t['vertices']:,} vertices); target: within "
        f"{t['rel_energy']:g} of E = {t['E_best']:.10g}:",
        "",
        "| method | final E | evaluations | wall (s) | E after {:,} evals | evals to target | "
        "time to target (s) | tilt vs best (deg) | stop |".format(t.get("common_evals", 0)),
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in t["runs"]:
        tt = "not reached" if not r["reached"] else f"{r['evals_to_target']:.0f}"
        ts = "-" if not r["reached"] else f"{r['time_to_target_s']:.1f}"
        ec = r.get("E_at_common_evals")
        ec = "-" if ec is None else f"{ec:.8g}"
        lines.append(
            f"| {r['method']} | {r['E']:.10g} | {r['evaluations']} | {r['wall_s']:.1f} | {ec} | {tt} | "
            f"{ts} | "
            f"{r['tilt_difference_deg']:.2g} | {r['stop_criterion']} |"
        )
    lines += ["", f"Fastest to the target: {t['fastest']}."]
    if "minimizer" in t:
        mz = t["minimizer"]
        line = (
            f"Default minimiser (bundle/lbfgs): {mz['ms_per_eval']:.2f} ms per evaluation (best of "
            f"{len(mz['ms_per_eval_runs'])}) over "
            f"{mz['evaluations']} evaluations, {mz['ratio_to_plugin']:.2f}x the plugin's own evaluation "
            "at the minimum "
            f"({mz['plugin_ms_per_eval_at_minimum']:.2f} ms; round by round "
            + ", ".join(f"{x:.2f}" for x in mz["ratio_to_plugin_runs"])
            + f"x, median {mz['ratio_to_plugin_median']:.2f}x)"
        )
        if "ranks_2" in mz:
            two = mz["ranks_2"]
            line += f"; on 2 ranks {two['ms_per_eval']:.2f} ms ({two['speedup_per_eval']:.2f}x)"
        lines += ["", line + "."]
    if "nudged" in t:
        nd = t["nudged"]
        counts = ", ".join("not reached" if c is None else f"{c:.0f}" for c in nd["evaluations_to_target"])
        median = "-" if nd["median_to_target"] is None else f"{nd['median_to_target']:.0f}"
        lines += [
            "",
            f"Default minimiser from the seed and {len(nd['E']) - 1} nudged copies (every coordinate "
            f"moved by {nd['amplitude']:g} Delta0 x N(0, 1)): evaluations to within {nd['rel_energy']:g} of "
            f"E = {nd['E_best']:.10g}: {counts} (the seed first); median {median}, "
            f"{nd['reached']} of {len(nd['E'])} reached.",
        ]
    return "\n".join(lines)


@click.command()
@click.option(
    "--size",
    type=click.Choice(["small", "medium", "paper"]),
    default="small",
    show_default=True,
    help="5-fold bundle, L/R = 8, l0 = 0.2, R = 5 / 7 / 10.",
)
@click.option(
    "--minimize",
    "with_minimize",
    is_flag=True,
    help="Also time the default minimiser (bundle/lbfgs, 1 and 2 ranks) and the Python L-BFGS to a minimum "
    "(5-fold gamma = 100, 7-fold gamma = 3000).",
)
@click.option(
    "--all-methods",
    is_flag=True,
    help="With --minimize: also LAMMPS cg, fire, hftn, scipy L-BFGS-B and the numpy-reference arms "
    "(hours at paper size).",
)
@click.option(
    "--maxiter",
    type=click.IntRange(min=1),
    default=30000,
    show_default=True,
    help="With --minimize: iteration cap of every method.",
)
@click.option(
    "--maxeval",
    type=click.IntRange(min=1),
    default=60000,
    show_default=True,
    help="With --minimize: force-evaluation cap of every method.",
)
@click.option(
    "--scipy-wall",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="With --minimize: wall-time cap of the scipy arm in seconds.",
)
@click.option(
    "--rounds",
    type=click.IntRange(min=1),
    default=3,
    show_default=True,
    help="With --minimize: rounds of bundle/lbfgs per rank count, taken in turn; the fastest counts.",
)
@click.option(
    "--nudges",
    type=click.IntRange(min=0),
    default=0,
    show_default=True,
    help="With --minimize: also run the default minimiser from this many nudged copies of each seed "
    "(the spread of its evaluation count).",
)
@click.option("--scaling", is_flag=True, help="Also measure cost against vertex count (R = 3 ... 10).")
@click.option(
    "--workdir", type=click.Path(path_type=Path), default=None, help="Keep the benchmark's files here."
)
@click.option(
    "--markdown", "md_path", type=click.Path(path_type=Path), default=None, help="Also write the table here."
)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def main(
    size,
    with_minimize,
    all_methods,
    maxiter,
    maxeval,
    scipy_wall,
    rounds,
    nudges,
    scaling,
    workdir,
    md_path,
    as_json,
):
    """Force evaluation (plugin, fix external + numpy, numpy reference), MPI 1 vs 2 ranks, peak
    memory; optionally time to a minimum and scaling. All measured in this one call."""
    result = run(
        size,
        workdir,
        minimize=with_minimize,
        scale=scaling,
        minimizer=ttm_minimizer(maxiter, maxeval),
        scipy_wall_s=scipy_wall,
        all_methods=all_methods,
        rounds=rounds,
        nudges=nudges,
    )
    if md_path is not None:
        md_path.write_text(markdown(result))
    click.echo(json.dumps(result, indent=None if as_json else 2) if as_json else markdown(result))


if __name__ == "__main__":
    if sys.argv[1:2] == [CHILD]:  # the child process of child_eval
        engine, data, B, eps, l0, bending, steps = sys.argv[2:9]
        print(json.dumps(_child(engine, data, float(B), float(eps), float(l0), bending, int(steps))))
    else:
        main()
