"""``lmpbundle analyze RUN_DIR``: every observable of every stored minimum into results.h5.

For each task and each stored step (float64 positions from results.h5) it appends one row of
:func:`lmpbundle.analysis.observables.observables` to ``/analysis/<task>`` plus the equivalent
surface of the middle layer (:mod:`lmpbundle.analysis.surface`, also written as
``analysis/<task>/surface_KKKK.ply`` in the run directory), flushing after each row: an
interrupted analysis keeps its rows and the next call continues after them. Then the
<theta>(gamma) fit of each sweep task (its seed mode n) goes into the task's ``tilt_fit``
attribute (JSON), over the lowest minimum at each gamma (a path with a return leg visits some
twice: :func:`lmpbundle.analysis.fits.lowest_at_each_gamma`). Holds the run directory's lock
(:class:`lmpbundle.workflow.storage.RunLock`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from ..errors import InputError
from ..workflow import storage
from . import observables as an
from .fits import lowest_at_each_gamma, tilt_fit_record
from .surface import Surface, equivalent_surface, write_mesh

ANALYSIS_VERSION = 2  # 2: centreline_tilt added; a run analysed by another version is analysed again


@dataclass(frozen=True)
class AnalysisSummary:
    directory: Path
    analysed_steps: int
    fits: dict


def _positions(results: Path, task: str, k: int) -> tuple[np.ndarray, dict]:
    with h5py.File(results, "r") as f:
        g = f["tasks"][task]
        return g["positions"][k], {"gamma": float(g["gamma"][k]), "converged": bool(g["converged"][k])}


def step_record(xy: np.ndarray, l0: float, layers: np.ndarray, pairs: np.ndarray) -> tuple[dict, Surface]:
    """The /analysis row of one minimum (neighbour ``pairs`` (P, 2), 0-based) and its middle-layer
    equivalent surface."""
    obs = an.observables(xy, l0, layers)
    mid = xy.shape[1] // 2
    T = an.vertex_tangents(xy[:, mid - 1 : mid + 2], l0)[:, 1]
    surf = equivalent_surface(xy[:, mid], T, pairs)
    rec = {k: v for k, v in obs.items() if k != "map_layers"}
    rec.update(
        surface_vertices=surf.vertices,
        surface_K=surf.K,
        surface_strain=surf.strain,
        surface_converged=surf.converged,
    )
    return rec, surf


def results_file(root: str | Path) -> Path:
    """``root/results.h5``, refused unless it is a readable results file."""
    results = Path(root) / "results.h5"
    if not storage.is_readable(results):
        raise InputError(
            f"{root}: no readable results.h5; allowed: a run directory of `lmpbundle run` "
            "(after an interrupted run, `lmpbundle run` on it again rebuilds results.h5)"
        )
    return results


def analyze_run(root: str | Path, quiet: bool = False) -> AnalysisSummary:
    """Analyse every stored, not yet analysed minimum of a run directory (module docstring); the
    progress bar shows only when there is something to analyse."""
    root = Path(root)
    results = results_file(root)
    with storage.RunLock(root):
        res = storage.read_results(results)
        todo = {}
        for name, t in res["tasks"].items():
            todo[name] = (storage.analysed_steps(results, name, ANALYSIS_VERSION), len(t["gamma"]))
        total = sum(n - done for done, n in todo.values())
        console = Console(stderr=True, quiet=quiet)
        progress = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TextColumn("left"),
            TimeRemainingColumn(),
            console=console,
            disable=total == 0,
        )
        count = 0
        with progress:
            bar = progress.add_task("analysing minima", total=total)
            for name, (done, n) in todo.items():
                attrs = res["tasks"][name]["attrs"]
                l0, nv = float(attrs["l0"]), int(attrs["n_layers"])
                layers = an.map_layers(nv)
                out_dir = root / "analysis" / name
                out_dir.mkdir(parents=True, exist_ok=True)
                storage.set_analysis_attrs(
                    results,
                    name,
                    {
                        "analysis_version": ANALYSIS_VERSION,
                        "map_layers": layers,
                        "surface_layer": nv // 2,
                        "l0": l0,
                    },
                )
                for k in range(done, n):
                    xy, meta = _positions(results, name, k)
                    rec, surf = step_record(xy, l0, layers, res["tasks"][name]["pairs"])
                    write_mesh(surf, out_dir / f"surface_{k:04d}.ply")
                    rec = {"step": k, "gamma": meta["gamma"], "converged": meta["converged"], **rec}
                    storage.append_analysis(results, name, k, rec)
                    count += 1
                    progress.update(bar, advance=1, description=f"analysing {name} step {k}")
        fits = {}
        for name, t in res["tasks"].items():
            if t["attrs"].get("protocol", res["attrs"].get("protocol")) != "sweep" or len(t["gamma"]) == 0:
                continue
            keep = lowest_at_each_gamma(t["gamma"], t["E_total"], t["converged"])
            fits[name] = tilt_fit_record(t["gamma"][keep], t["mean_tilt"][keep])
            storage.set_analysis_attrs(results, name, {"tilt_fit": json.dumps(fits[name])})
    return AnalysisSummary(root, count, fits)
