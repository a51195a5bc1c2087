"""The figures' protocols and their runs, and the compact data a run is reduced to.

For each simulated figure its protocol is a run configuration (``lmpbundle/configs/reproduce/
<figure>-<size>.toml``, ``size`` ``reduced`` or ``paper``) run by
:func:`lmpbundle.workflow.sweep.execute` (resumable); the minima are reduced to a small *compact
data* file (observables per step, fit inputs, the few configurations the panels draw, float32)
from which the panels (:mod:`lmpbundle.reproduce.figures`) and the report
(:mod:`lmpbundle.reproduce.report`) are made.
"""

from __future__ import annotations

import json
import tomllib
from importlib import resources
from pathlib import Path

import h5py
import numpy as np

from .. import __version__
from ..analysis import observables as an
from ..analysis.surface import equivalent_surface
from ..energy.model import metastable_previous
from ..errors import InputError, require
from ..geometry.bundle import largest_run
from ..minimize.settings import Minimizer
from ..workflow.config import RunConfig, parse_config
from ..workflow.storage import read_results

FIGURES = ("fivefold", "fivefold-l0", "sevenfold-rigid", "sevenfold", "offcentre", "continuum", "materials")
SIZES = ("reduced", "paper")
SIMULATED = ("fivefold", "fivefold-l0", "sevenfold-rigid", "sevenfold", "offcentre")
#: figures whose panels render the last minimum in 3D: its positions are kept, every
#: RENDER_LAYER_STRIDE-th layer (float32)
RENDERED = ("sevenfold",)
RENDER_LAYER_STRIDE = 4


# ---- configurations and runs ------------------------------------------------------------------


def config_text(figure: str, size: str) -> str:
    require(figure in SIMULATED, "figure", figure, ", ".join(SIMULATED))
    require(size in SIZES, "--size", size, " or ".join(SIZES))
    path = resources.files("lmpbundle").joinpath("configs", "reproduce", f"{figure}-{size}.toml")
    if not path.is_file():
        raise InputError(
            f"figure {figure} has no {size} protocol yet; allowed sizes: "
            + ", ".join(
                s
                for s in SIZES
                if resources.files("lmpbundle")
                .joinpath("configs", "reproduce", f"{figure}-{s}.toml")
                .is_file()
            )
        )
    return path.read_text()


def figure_config(figure: str, size: str) -> RunConfig:
    text = config_text(figure, size)
    return parse_config(tomllib.loads(text), source_text=text)


def run_directory(figure: str, size: str, runs_dir: Path) -> Path:
    """The run directory of ``figure``'s protocol at ``size`` under ``runs_dir``."""
    return Path(runs_dir) / f"{figure}-{size}"


def run_figure(figure: str, size: str, runs_dir: Path, quiet: bool = False) -> Path:
    """Run (or resume) the protocol of ``figure`` at ``size``; returns its run directory."""
    from ..workflow.sweep import execute

    cfg = figure_config(figure, size)
    root = run_directory(figure, size, runs_dir)
    summary = execute(cfg, root, quiet=quiet)
    if summary.failed:
        raise InputError(f"{figure} ({size}): task(s) {', '.join(summary.failed)} failed; see {root}")
    return root


# ---- compact data -----------------------------------------------------------------------------


def _write_compact(path: Path, attrs: dict, groups: dict) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".h5.tmp")
    with h5py.File(tmp, "w") as f:
        for k, v in attrs.items():
            f.attrs[k] = v
        for name, fields in groups.items():
            g = f.create_group(name)
            for k, v in fields.items():
                if isinstance(v, dict):
                    g.attrs.update(
                        {a: json.dumps(b) if isinstance(b, (list, dict)) else b for a, b in v.items()}
                    )
                    continue
                v = np.asarray(v)
                if v.dtype == object:
                    g.create_dataset(k, data=v.astype(str).astype(h5py.string_dtype()))
                else:
                    g.create_dataset(
                        k,
                        data=v.astype(np.float32) if v.dtype == np.float32 else v,
                        compression="gzip" if v.size > 256 else None,
                    )
    tmp.replace(path)
    return path


def read_compact(path: Path) -> dict:
    """``{"attrs": {...}, "tasks": {name: {field: array, "attrs": {...}}}}`` of a compact file."""
    with h5py.File(path, "r") as f:
        tasks = {}
        for name, g in f.items():
            d = {k: (g[k].asstr()[()] if h5py.check_string_dtype(g[k].dtype) else g[k][()]) for k in g}
            d["attrs"] = {k: _attr(v) for k, v in g.attrs.items()}
            tasks[name] = d
        return {"attrs": {k: _attr(v) for k, v in f.attrs.items()}, "tasks": tasks}


def _attr(v):
    if isinstance(v, bytes):
        v = v.decode()
    if isinstance(v, str) and v[:1] in "[{":
        return json.loads(v)
    return v.item() if isinstance(v, np.generic) else v


def _metastable(t: dict) -> list[int]:
    """Steps whose minimum the next step undercuts at their own B
    (:func:`lmpbundle.energy.model.metastable_previous`)."""
    keys = ("B", "E_total", "E_bend", "E_coh")
    rec = [{k: float(t[k][i]) for k in keys} for i in range(len(t["gamma"]))]
    return [
        i for i in range(len(rec) - 1) if np.isfinite(rec[i]["B"]) and metastable_previous(rec[i], rec[i + 1])
    ]


def compact_run(figure: str, size: str, run_dir: Path, out_file: Path) -> Path:
    """Reduce a finished run to the compact data of its figure (fields: docs/cli.md, "Compact data")."""
    res = read_results(run_dir, positions=True)
    # the run's own limit; a run made before minimizer.max_run existed is judged by the default
    limit = json.loads(res["attrs"]["config_resolved"])["minimizer"].get("max_run") or Minimizer().max_run
    groups = {}
    for name, t in res["tasks"].items():
        if len(t["gamma"]) == 0:  # a task of an unfinished campaign with no minimum yet
            continue
        a = t["attrs"]
        l0 = float(a["l0"])
        pos = t["positions"]
        nv = pos.shape[2]
        g = {
            k: t[k]
            for k in (
                "gamma",
                "B",
                "E_total",
                "E_bend",
                "E_coh",
                "mean_tilt",
                "converged",
                "evaluations",
                "stop_criterion",
            )
        }
        g["max_run"] = np.array([largest_run(xy) for xy in pos])
        g["converged"] = g["converged"].astype(bool) & (g["max_run"] <= limit)
        g["mean_dtheta"] = np.array([an.mean_dtheta(xy, l0) for xy in pos])
        g["reversals"] = np.array([an.twist_reversals(xy, l0) for xy in pos], np.int64)
        g["kappa_c_mean"] = np.array([an.centreline_curvature(xy, l0).mean() for xy in pos])
        first = pos[0]
        r, theta = an.tilt_profile(first, l0)
        mid = nv // 2
        T = an.vertex_tangents(first[:, mid - 1 : mid + 2], l0)[:, 1]
        surf = equivalent_surface(first[:, mid], T, t["pairs"])
        K_mid, _ = an.layer_keff(first[:, mid], T)  # the middle layer only, same tangents
        twist_mid, splay_mid = an.layer_twist_splay(first[:, mid], T[:, :2])
        last = pos[-1]
        T_last = an.vertex_tangents(last[:, mid - 1 : mid + 2], l0)[:, 1]
        K_mid_last, _ = an.layer_keff(last[:, mid], T_last)
        g.update(
            radius_first=r.astype(np.float32),
            theta_r_first=theta.astype(np.float32),
            mid_layer_first=first[:, mid].astype(np.float32),
            keff_mid_first=K_mid.astype(np.float32),
            tilt_mid_first=T[:, :2].astype(np.float32),
            double_twist_mid_first=twist_mid.astype(np.float32),
            splay_mid_first=splay_mid.astype(np.float32),
            surface_vertices_first=surf.vertices.astype(np.float32),
            surface_K_first=surf.K.astype(np.float32),
            mid_layer_last=last[:, mid].astype(np.float32),
            keff_mid_last=K_mid_last.astype(np.float32),
            centreline_last=an.centreline(last).astype(np.float32),
        )
        if figure in RENDERED:
            g["positions_last"] = last[:, ::RENDER_LAYER_STRIDE].astype(np.float32)
        g["attrs"] = {
            "R": float(a["R"]),
            "length_ratio": float(a["length_ratio"]),
            "l0": l0,
            "r_d": float(a["r_d"]),
            "seed": int(a["seed"]),
            "amplitude": float(a["amplitude"]),
            "n_filaments": int(a["n_filaments"]),
            "n_layers": int(a["n_layers"]),
            "n_steps_planned": int(a["n_steps_planned"]),
            "surface_converged": bool(surf.converged),
            "surface_strain": float(surf.strain),
            "metastable_steps": _metastable(t),
        }
        groups[name] = g
    attrs = {
        "figure": figure,
        "size": size,
        "config_toml": res["attrs"]["config_toml"],
        "minima_planned": int(sum(int(t["attrs"]["n_steps_planned"]) for t in res["tasks"].values())),
        "minima_computed": int(sum(len(t["gamma"]) for t in res["tasks"].values())),
        "max_run_limit": float(limit),
        "versions": json.dumps(res["attrs"]["versions"]),
        "lmpbundle": __version__,
    }
    return _write_compact(out_file, attrs, groups)
