"""``lmpbundle view``: one self-contained HTML page (plotly, with plotly.js inlined: it opens
with no network) showing a bundle in 3D, to turn in the browser.

The filaments are one line trace (NaN gaps between filaments) coloured per vertex by the local
tilt theta (angle between the vertex tangent and z, degrees) or by K_eff (Delta0^-2, dark grey
where undefined: vertices on a layer's convex hull); a second trace draws the boundary filaments
(on the convex hull of the first frame's middle layer, the same filaments in every frame) thick
and black, shown by a button. Buttons trim the ends (the z range shown); a slider runs over the
sweep's steps (frames), each labelled with gamma and E_total. Lengths in Delta0.

Caps, so that a page stays under about 9 MB (plotly.js alone is about 4.8 MB): at most
``MAX_FRAMES`` steps (evenly spaced, first and last kept) and ``MAX_VERTICES`` vertices over
all frames (layers evenly subsampled, both end layers kept; colours are computed on the full
bundle first). Coordinates and colours are stored as float32 (plotly's base64 arrays).
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import plotly.graph_objects as go

from .analysis import observables as an
from .errors import InputError, require
from .lammps.datafiles import read_bundle
from .workflow import storage

MAX_FRAMES = 30
MAX_VERTICES = 150_000
TRIMS = (0.0, 0.1, 0.2, 0.3)  # fractions of L hidden at each end, one button each
COLOURS = {
    "tilt": ("local tilt θ (degrees)", "Viridis"),  # colour bar title, colour scale
    "keff": ("K<sub>eff</sub> (Δ<sub>0</sub><sup>-2</sup>; grey: undefined, on the hull)", "RdBu_r"),
}


def subsample(n: int, cap: int) -> np.ndarray:
    """At most ``cap`` (>= 2) evenly spaced indices of range(n), first and last kept."""
    return np.unique(np.rint(np.linspace(0, n - 1, min(n, cap))).astype(int))


def vertex_values(xy: np.ndarray, l0: float, layers: np.ndarray, colour: str) -> np.ndarray:
    """Colour values (N_f, len(layers)) at ``layers``: local tilt in degrees, or K_eff
    (Delta0^-2, NaN on each layer's convex hull), from the full-resolution bundle."""
    T = an.vertex_tangents(xy, l0)
    if colour == "tilt":
        return np.degrees(np.arctan2(np.linalg.norm(T[:, layers, :2], axis=-1), T[:, layers, 2]))
    return np.stack([an.layer_keff(xy[:, n], T[:, n])[0] for n in layers], axis=1)


def _lines(xy: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, y, z (float32) of polylines (N, M, 2) at heights z (M,), a NaN after each."""
    gap = np.full((len(xy), 1), np.nan)
    x, y = (np.concatenate([xy[..., k], gap], axis=1).ravel().astype(np.float32) for k in (0, 1))
    zz = np.concatenate([np.broadcast_to(z, xy.shape[:2]), gap], axis=1).ravel().astype(np.float32)
    return x, y, zz


def _z_view(trim: float, length: float, l0: float, extent: np.ndarray) -> dict:
    """Scene z range hiding ``trim`` L at each end, and the aspect ratio of true proportions."""
    lo, hi = trim * length - 0.5 * l0, (1 - trim) * length + 0.5 * l0
    box = np.array([extent[0], extent[1], hi - lo])
    ratio = box / box.max()
    return {"scene.zaxis.range": [lo, hi], "scene.aspectratio": dict(zip("xyz", ratio.tolist()))}


def build_figure(
    xy: np.ndarray,
    l0: float,
    labels: list[str],
    title: str,
    colour: str = "tilt",
    trim: float = 0.0,
    max_vertices: int = MAX_VERTICES,
) -> go.Figure:
    """The page's figure from the frames ``xy`` (F, N_f, N_v, 2) on layers z_n = n l0
    (Delta0), one ``labels`` entry per frame; ``trim``: fraction of L hidden at each end at
    first (one of the buttons)."""
    xy = np.asarray(xy, float)
    F, nf, nv, _ = xy.shape
    layers = subsample(nv, max(2, max_vertices // (F * nf)))
    z = layers * l0
    values = np.stack([vertex_values(frame, l0, layers, colour) for frame in xy])
    finite = values[np.isfinite(values)]
    if colour == "tilt":
        cmin, cmax = float(finite.min()), float(finite.max())
    else:
        m = float(np.abs(finite).max(initial=0.0)) or 1.0
        cmin, cmax = -m, m
    label, scale = COLOURS[colour]
    outer = an.layer_triangulation(xy[0][:, nv // 2])[1]

    def traces(k: int) -> list[go.Scatter3d]:
        """Frame k: x, y of the filaments (with their colours) and of the boundary filaments."""
        x, y, _ = _lines(xy[k][:, layers], z)
        bx, by, _ = _lines(xy[k][outer][:, layers], z)
        colours = np.concatenate([values[k], np.full((nf, 1), np.nan)], axis=1).ravel().astype(np.float32)
        return [go.Scatter3d(x=x, y=y, line=dict(color=colours)), go.Scatter3d(x=bx, y=by)]

    fig = go.Figure(
        data=traces(0), frames=[go.Frame(name=str(k), data=traces(k), traces=[0, 1]) for k in range(F)]
    )
    fig.update_traces(mode="lines")
    fig.update_traces(
        selector=0,
        z=_lines(xy[0][:, layers], z)[2],
        name="filaments",
        line=dict(
            colorscale=scale,
            cmin=cmin,
            cmax=cmax,
            width=4,
            colorbar=dict(title=dict(text=label, side="right")),
        ),
    )
    fig.update_traces(
        selector=1,
        z=_lines(xy[0][outer][:, layers], z)[2],
        name="boundary filaments",
        visible=False,
        hoverinfo="skip",
        line=dict(color="black", width=9),
    )
    lo, hi = xy.min(axis=(0, 1, 2)), xy.max(axis=(0, 1, 2))
    pad = 0.05 * (hi - lo).max() + 0.5  # room around the bundle in x and y (Delta0)
    length = (nv - 1) * l0
    extent = hi - lo + 2 * pad
    trims = sorted(set(TRIMS) | {trim})
    fig.update_layout(
        title=dict(text=title, x=0.5, font=dict(size=15)),
        showlegend=False,
        margin=dict(l=0, r=0, t=60, b=70),
        scene=dict(
            xaxis=dict(title="x (Δ<sub>0</sub>)", range=[lo[0] - pad, hi[0] + pad]),
            yaxis=dict(title="y (Δ<sub>0</sub>)", range=[lo[1] - pad, hi[1] + pad]),
            zaxis=dict(title="z (Δ<sub>0</sub>)"),
            aspectmode="manual",
        ),
        updatemenus=[
            dict(
                type="buttons",
                direction="right",
                x=0.0,
                y=1.0,
                xanchor="left",
                yanchor="top",
                active=trims.index(trim),
                buttons=[
                    dict(
                        label="ends: all" if f == 0 else f"trim {f:.0%}",
                        method="relayout",
                        args=[_z_view(f, length, l0, extent)],
                    )
                    for f in trims
                ],
            ),
            dict(
                type="buttons",
                x=0.0,
                y=0.92,
                xanchor="left",
                yanchor="top",
                active=-1,
                buttons=[
                    dict(
                        label="outer filaments",
                        method="restyle",
                        args=[{"visible": True}, [1]],
                        args2=[{"visible": False}, [1]],
                    )
                ],
            ),
        ],
    )
    view = _z_view(trim, length, l0, extent)
    ratio = view["scene.aspectratio"]
    elevation = min(1.0, max(ratio["x"], ratio["y"]) / ratio["z"])  # tall bundles: seen more from the side
    fig.update_layout(view, scene_camera_eye=dict(x=1.25, y=1.25, z=1.25 * elevation))
    if F > 1:
        fig.update_layout(
            sliders=[
                dict(
                    active=0,
                    x=0.05,
                    len=0.8,
                    y=0,
                    yanchor="top",
                    pad=dict(t=0, b=10),
                    currentvalue=dict(font=dict(size=13, color="#2a3f5f")),
                    font=dict(color="rgba(0,0,0,0)"),
                    steps=[
                        dict(
                            label=labels[k],
                            method="animate",
                            args=[
                                [str(k)],
                                dict(
                                    mode="immediate",
                                    frame=dict(duration=0, redraw=True),
                                    transition=dict(duration=0),
                                ),
                            ],
                        )
                        for k in range(F)
                    ],
                )
            ]
        )
    return fig


def _defect_text(defects: str) -> str:
    d = json.loads(defects)
    if isinstance(d, str):
        return "no defect" if d == "none" else f"{d}-fold defect"
    return f"{len(d)} disclinations"


def run_figure(
    run_dir: str | Path,
    task: str | None = None,
    step: int | None = None,
    colour: str = "tilt",
    trim: float = 0.0,
) -> go.Figure:
    """The figure of one task of a run directory: its stored steps (at most ``MAX_FRAMES``), or
    stored step ``step`` only (negative: from the end). ``task``: default the first task."""
    run_dir = Path(run_dir)
    path = run_dir / "results.h5"
    if not storage.is_readable(path):
        raise InputError(
            f"{run_dir}: no readable results.h5; allowed: a run directory of `lmpbundle run` or a "
            "PATH.data file"
        )
    res = storage.read_results(path)
    names = [n for n, t in res["tasks"].items() if len(t["gamma"])]
    require(bool(names), "RUN_DIR", str(run_dir), "a run directory with stored minima")
    task = names[0] if task is None else task
    require(task in names, "--task", task, ", ".join(names))
    t = res["tasks"][task]
    n = len(t["gamma"])
    if step is None:
        steps = subsample(n, MAX_FRAMES)
    else:
        require(-n <= step < n, "--step", step, f"-{n} .. {n - 1} (task {task} has {n} stored steps)")
        steps = np.array([step % n])
    with h5py.File(path, "r") as f:
        xy = f["tasks"][task]["positions"][steps.tolist()]
    a = t["attrs"]
    labels = [
        f"step {k}: γ = {t['gamma'][k]:.5g}, E_total = {t['E_total'][k]:.8g}"
        + ("" if t["converged"][k] else " (not converged)")
        for k in steps
    ]
    title = (
        f"{res['attrs'].get('run_name', run_dir.name)}, task {task} (seed n = {a['seed']}): "
        f"{_defect_text(a['defects'])}, R = {a['R']:g}, L/R = {a['length_ratio']:g}, l0 = {a['l0']:g}"
        + (f", r_d = {a['r_d']:g}" if a["r_d"] else "")
    )
    return build_figure(xy, float(a["l0"]), labels, title, colour, trim)


def data_figure(path: str | Path, colour: str = "tilt", trim: float = 0.0) -> go.Figure:
    """The figure of one data file (and its ``.topology``); the title has the file's header."""
    path = Path(path)
    b = read_bundle(path)
    with path.open() as fh:
        header = fh.readline().strip()
    title = (
        f"{path.name}: {header}<br>N_f = {b.n_filaments}, N_v = {b.n_layers}, L = {b.length:g}, l0 = {b.l0:g}"
    )
    return build_figure(b.xy[None], b.l0, [path.name], title, colour, trim)


def write_page(fig: go.Figure, output: str | Path) -> Path:
    """Write the figure as one self-contained HTML file (plotly.js inlined, no auto-play)."""
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    fig.write_html(output, include_plotlyjs=True, full_html=True, auto_play=False)
    return output
