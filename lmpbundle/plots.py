"""Figures of a run directory (PNG and PDF), and the style and writer of every lmpbundle figure.

Figures are :class:`matplotlib.figure.Figure` objects, which print through matplotlib's own
canvases (Agg for PNG): importing this module selects no backend and never imports pyplot, so
it is safe in notebooks and GUI sessions. :func:`plot_run` reads ``results.h5`` (under the run
directory's lock) and writes only into the figure directory; what the figures need beyond the
stored minima is computed in memory. Equivalent surfaces, the slow part, are drawn only with
``surfaces=True``, taken from the /analysis rows of ``lmpbundle analyze RUN_DIR`` where stored.
Angles are drawn in degrees, lengths in Delta0.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.colors import LogNorm, Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import LogFormatter, MaxNLocator
from matplotlib.tri import Triangulation

from .analysis import observables as an
from .analysis.fits import fit_power_law, lowest_at_each_gamma, tilt_fit_record, tilt_model
from .errors import InputError, require

FONT = 9  # pt: panel titles and axis labels
LEGEND_FONT = 8  # pt: legends and notes in the panels (the smallest text of a figure)
MARKERS = "osD^v<>ph*"
PROFILE_GAMMAS = 5  # gamma values the tilt profile shows at most


# ---- the writer and the common style -----------------------------------------------------------


def write(fig: Figure, paths: list[Path]) -> list[Path]:
    """Write ``fig`` to each path (format from the suffix; 150 dpi for raster output). A PDF
    carries no creation date, so that a figure drawn again from the same data is the same file."""
    for p in paths:
        p.parent.mkdir(parents=True, exist_ok=True)
        meta = {"CreationDate": None} if p.suffix.lower() == ".pdf" else None
        fig.savefig(p, dpi=150, bbox_inches="tight", metadata=meta)
    return paths


def save(fig: Figure, out_dir: Path, stem: str) -> list[Path]:
    """Write ``fig`` as ``out_dir/stem.png`` and ``out_dir/stem.pdf``."""
    return write(fig, [Path(out_dir) / f"{stem}.png", Path(out_dir) / f"{stem}.pdf"])


def tidy(x: float, digits: int = 3) -> str:
    """``x`` to ``digits`` significant digits in plain notation, thousands separated by commas
    ("25,000", "0.2", "9.98"), or in exponent notation outside 1e-3 <= |x| < 1e6."""
    x = float(x)
    if x == 0 or not np.isfinite(x):
        return f"{x:g}"
    if not 1e-3 <= abs(x) < 1e6:
        return f"{x:.{digits - 1}e}"
    v = float(f"{x:.{digits}g}")
    s = f"{v:,.{max(digits - 1 - int(np.floor(np.log10(abs(v)))), 0)}f}"
    return s.rstrip("0").rstrip(".") if "." in s else s


class _TidyLogFormatter(LogFormatter):
    """Log-axis labels as :func:`tidy` numbers; minor ticks labelled when a decade or less shows."""

    def _num_to_string(self, x, vmin, vmax):
        return tidy(x)


def plain_log(ax) -> None:
    """Plain numbers on the log axes of ``ax`` ("0.5", "1", "2", "25,000"), also on axes that
    span less than a decade, where the default labels only the (absent) powers of ten."""
    for axis in (ax.xaxis, ax.yaxis):
        if axis.get_scale() == "log":
            axis.set_major_formatter(_TidyLogFormatter(labelOnlyBase=False))
            axis.set_minor_formatter(_TidyLogFormatter(labelOnlyBase=False))


TICK_LABEL_GAP = 0.1  # log10: on a log axis a tick closer than this to the last labelled one is unlabelled


def ticks_at(axis, values) -> None:
    """Major ticks of ``axis`` (ax.xaxis, ax.yaxis) at ``values`` (the scanned L/R, say),
    labelled with :func:`tidy` (on a log axis only those at least TICK_LABEL_GAP decades from the
    last labelled, so that labels do not run together), and no minor labels."""
    from matplotlib.ticker import FixedFormatter, FixedLocator, NullFormatter

    v = np.unique(np.asarray(values, float))
    labels, last = [], None
    for x in v:
        crowded = axis.get_scale() == "log" and last is not None and np.log10(x / last) < TICK_LABEL_GAP
        labels.append("" if crowded else tidy(x))
        last = last if crowded else x
    axis.set_major_locator(FixedLocator(v.tolist()))
    axis.set_major_formatter(FixedFormatter(labels))
    axis.set_minor_formatter(NullFormatter())


def series_style(k: int) -> dict:
    """Marker style of the k-th curve of a panel: a different marker for each, odd ones open and
    larger, so that curves on top of each other (seeds with equal energies) stay visible."""
    return {
        "marker": MARKERS[k % len(MARKERS)],
        "ms": 7.5 if k % 2 else 4.5,
        "mfc": "none" if k % 2 else None,
        "mew": 1.2,
    }


def legend(ax, **kw):
    return ax.legend(fontsize=LEGEND_FONT, **kw)


# ---- what a run's title says -------------------------------------------------------------------

_PARAMS = (("R", "R"), ("length_ratio", "L/R"), ("l0", "$l_0$"), ("r_d", "$r_d$"))


def defect_text(defects) -> str:
    """ "5-fold", "7-fold", "no defect" or "2 disclinations (q = +1, -1)" from the task attribute."""
    d = json.loads(defects) if isinstance(defects, str) else defects
    if d in ("5", "7"):
        return f"{d}-fold"
    if d == "none":
        return "no defect"
    return f"{len(d)} disclinations (q = {', '.join(f'{int(q):+d}' for _, _, q in d)})"


def _stored(results: dict) -> dict:
    return {n: t for n, t in results["tasks"].items() if len(t["gamma"])}


def _protocol_text(results: dict) -> str:
    """ "sweep gamma down", "sweep gamma up", "... and back" (a return leg), "gamma = 1,600" or
    "rigid filaments"."""
    tasks = list(_stored(results).values())
    if tasks and tasks[0]["attrs"].get("protocol", results["attrs"].get("protocol")) == "rigid":
        return "rigid filaments"
    g = next((t["gamma"] for t in tasks if len(np.unique(t["gamma"])) > 1), None)
    if g is None:
        return f"$\\gamma$ = {tidy(tasks[0]['gamma'][0])}" if tasks else ""
    back = " and back" if len(_legs(g)) > 1 else ""
    return f"sweep $\\gamma$ {'down' if g[1] < g[0] else 'up'}{back}"


def bundle_labels(results: dict) -> tuple[str, dict[str, str]]:
    """The bundle of a run as a title ("demo-5fold: 5-fold, R = 4, L/R = 2, l0 = 0.2, sweep gamma
    down") and each task's label: the parameters that differ between the tasks, and the seed
    mode n ("L/R = 2", "n = 1")."""
    tasks = _stored(results)
    attrs = [t["attrs"] for t in tasks.values()]
    common, varying = [defect_text(attrs[0]["defects"])] if attrs else [], []
    for key, label in _PARAMS:
        values = {float(a[key]) for a in attrs}
        if len(values) > 1:
            varying.append((key, label))
        elif values and not (key == "r_d" and values == {0.0}):
            common.append(f"{label} = {tidy(values.pop())}")
    seeds = {int(a["seed"]) for a in attrs}
    labels = {}
    for name, t in tasks.items():
        parts = [f"{label} = {tidy(t['attrs'][key])}" for key, label in varying]
        if len(seeds) > 1 or not parts:
            parts.append(f"n = {int(t['attrs']['seed'])}")
        labels[name] = ", ".join(parts)
    title = ", ".join(common + [_protocol_text(results)])
    run = results["attrs"].get("run_name", "")
    return (f"{run}: {title}" if run else title), labels


def _gamma_text(t: dict, step: int) -> str:
    """ ", gamma = 1,600" for a step of a sweep; nothing for rigid filaments (gamma = 0, B = inf)."""
    return "" if t["attrs"].get("protocol") == "rigid" else f", $\\gamma$ = {tidy(t['gamma'][step])}"


def _sweep_tasks(results: dict) -> dict:
    """The sweep tasks, if any of them visits more than one gamma (else nothing is drawn
    against gamma: a scan at one gamma has its own figures)."""
    tasks = {
        n: t
        for n, t in _stored(results).items()
        if np.isfinite(t["gamma"]).all()
        and t["attrs"].get("protocol", results["attrs"].get("protocol")) == "sweep"
    }
    return tasks if any(len(np.unique(t["gamma"])) > 1 for t in tasks.values()) else {}


# ---- figures -----------------------------------------------------------------------------------


def energy_tilt_figure(results: dict) -> Figure | None:
    """E_total, E_coh and E_bend (left) and <theta> (right) against gamma for every sweep task;
    non-converged steps ringed in red."""
    tasks = _sweep_tasks(results)
    if not tasks:
        return None
    title, labels = bundle_labels(results)
    fig = Figure(figsize=(10.5, 4.3), layout="constrained")
    ax_e, ax_t = fig.subplots(1, 2)
    handles = []
    for k, (name, t) in enumerate(tasks.items()):
        style = series_style(k)
        colour = None
        for leg in _legs(t["gamma"]):  # a return leg drawn as its own line, same style
            leg = leg[np.argsort(t["gamma"][leg])]
            g = t["gamma"][leg]
            (line,) = ax_e.plot(g, t["E_total"][leg], "-", lw=1, color=colour, **style)
            colour = line.get_color()
            ax_e.plot(g, t["E_coh"][leg], "--", lw=1, color=colour, **style)
            ax_e.plot(g, t["E_bend"][leg], ":", lw=1.2, color=colour, **style)
            ax_t.plot(g, np.degrees(t["mean_tilt"][leg]), "-", lw=1, color=colour, **style)
        handles.append(Line2D([], [], ls="-", color=colour, label=labels[name], **style))
        bad = ~t["converged"].astype(bool)
        for ax, y in ((ax_e, t["E_total"]), (ax_t, np.degrees(t["mean_tilt"]))):
            if bad.any():
                ax.plot(t["gamma"][bad], y[bad], "o", mfc="none", mec="red", ms=11, mew=1.2)
    if any((~t["converged"].astype(bool)).any() for t in tasks.values()):
        handles.append(Line2D([], [], ls="", marker="o", mfc="none", mec="red", ms=9, label="not converged"))
    kinds = [
        Line2D([], [], ls=ls, color="k", lw=1.2, label=lab)
        for ls, lab in (
            ("-", "$E_\\mathrm{total}$"),
            ("--", "$E_\\mathrm{coh}$"),
            (":", "$E_\\mathrm{bend}$"),
        )
    ]
    legend(ax_e, handles=handles + kinds, ncol=2)
    legend(ax_t, handles=handles)
    for ax in (ax_e, ax_t):
        ax.set_xscale("log")
        plain_log(ax)
        ax.set_xlabel(r"fil-vK number $\gamma$", fontsize=FONT)
    ax_e.set_ylabel(r"energy at the minimum ($\epsilon\,\Delta_0^2$)", fontsize=FONT)
    ax_t.set_ylabel(r"mean tilt $\langle\theta\rangle$ (degrees)", fontsize=FONT)
    fig.suptitle(title, fontsize=FONT + 1)
    return fig


def _legs(gamma: np.ndarray) -> list[np.ndarray]:
    """A path's step indices split where it turns (``protocol.gamma.return_to``), each leg from
    the turning step on; one leg without a turn."""
    turns = np.flatnonzero(np.diff(np.sign(np.diff(gamma))) != 0) + 1
    ends = [0, *turns.tolist(), len(gamma) - 1]
    return (
        [np.arange(a, b + 1) for a, b in zip(ends[:-1], ends[1:])]
        if len(gamma) > 1
        else [np.arange(len(gamma))]
    )


def tilt_fits(results: dict) -> dict[str, dict]:
    """The <theta>(gamma) fit record of each sweep task (:class:`lmpbundle.analysis.fits.TiltFit` as a dict,
    or ``{"ok": False, "reason"}`` when there is no fit), over the lowest minimum at each gamma."""
    fits = {}
    for name, t in _sweep_tasks(results).items():
        keep = lowest_at_each_gamma(t["gamma"], t["E_total"], t["converged"])
        fits[name] = tilt_fit_record(t["gamma"][keep], t["mean_tilt"][keep])
    return fits


def tilt_fit_notes(results: dict, fits: dict) -> list[str]:
    """What the tilt-fit figure says of each sweep task without an ok fit: "n = 1: no reliable
    fit (gamma_c = 949 +- 1.811e+04: ...)" or "n = 1: no fit (reason)"."""
    _, labels = bundle_labels(results)
    notes = []
    for name in _sweep_tasks(results):
        fit = fits.get(name, {"ok": False, "reason": "not fitted"})
        if not fit["ok"]:
            notes.append(f"{labels[name]}: no {'reliable ' if 'theta0' in fit else ''}fit ({fit['reason']})")
    return notes


def tilt_fit_figure(results: dict, fits: dict) -> Figure | None:
    """<theta> vs gamma per sweep task with the fit theta0 / sqrt(1 + zeta / (gamma - gamma_c));
    a task without an ok fit says so in the legend and in a note in the panel
    (:func:`tilt_fit_notes`)."""
    tasks = _sweep_tasks(results)
    if not tasks:
        return None
    title, labels = bundle_labels(results)
    fig = Figure(figsize=(6.8, 4.8), layout="constrained")
    ax = fig.subplots()
    for k, (name, t) in enumerate(tasks.items()):
        keep = lowest_at_each_gamma(t["gamma"], t["E_total"], t["converged"])  # the fitted points
        order = keep[np.argsort(t["gamma"][keep])]
        g, th = t["gamma"][order], np.degrees(t["mean_tilt"][order])
        fit = fits.get(name, {"ok": False})
        (pts,) = ax.plot(
            g,
            th,
            ls="",
            **series_style(k),
            label=labels[name]
            + ("" if fit["ok"] else (" (no reliable fit)" if "theta0" in fit else " (no fit)")),
        )
        if fit["ok"]:
            gg = np.geomspace(g.min(), g.max(), 300)
            gc = 0.0 if abs(fit["gamma_c"]) < 1e-9 * g.max() else fit["gamma_c"]  # at its bound, to round-off
            ax.plot(
                gg,
                np.degrees(tilt_model(gg, fit["theta0"], fit["zeta"], fit["gamma_c"])),
                "-",
                color=pts.get_color(),
                lw=1,
                label=(
                    f"fit: $\\theta_0$ = {tidy(np.degrees(fit['theta0']))} $\\pm$ "
                    f"{tidy(np.degrees(fit['theta0_err']), 2)}$^\\circ$, "
                    f"$\\zeta$ = {tidy(fit['zeta'])} $\\pm$ {tidy(fit['zeta_err'], 2)}, "
                    f"$\\gamma_c$ = {tidy(gc)} $\\pm$ {tidy(fit['gamma_c_err'], 2)}"
                ),
            )
    notes = tilt_fit_notes(results, fits)
    if notes:
        ax.text(
            0.02,
            0.98,
            "\n".join(notes),
            transform=ax.transAxes,
            va="top",
            fontsize=LEGEND_FONT,
            color="firebrick",
            wrap=True,
        )
    ax.set_xscale("log")
    plain_log(ax)
    ax.set_xlabel(r"fil-vK number $\gamma$", fontsize=FONT)
    ax.set_ylabel(r"mean tilt $\langle\theta\rangle$ (degrees)", fontsize=FONT)
    legend(ax, loc="lower right")
    ax.set_title(title, fontsize=FONT)
    return fig


def profile_steps(gamma: np.ndarray, count: int = PROFILE_GAMMAS) -> np.ndarray:
    """Up to ``count`` steps whose gamma values spread evenly (in log gamma) over the task's,
    both ends kept, in the order of the path."""
    g = np.asarray(gamma, float)
    if len(g) <= count:
        return np.arange(len(g))
    lg = np.log(np.where(g > 0, g, np.nan))
    targets = np.linspace(np.nanmin(lg), np.nanmax(lg), count)
    picks = {int(np.nanargmin(np.abs(lg - v))) for v in targets}
    return np.array(sorted(picks))


def tilt_profile_figure(results: dict, profiles: dict) -> Figure | None:
    """theta(r) of every filament, one panel per task (same axes), at up to
    :data:`PROFILE_GAMMAS` gamma values (:func:`profile_steps`), each with its own marker and
    legend entry. ``profiles``: ``{task: (radius (S, N_f), theta (S, N_f) in rad)}``."""
    names = [n for n in _stored(results) if n in profiles]
    if not names:
        return None
    title, labels = bundle_labels(results)
    cols = min(len(names), 4)
    rows = -(-len(names) // cols)
    fig = Figure(figsize=(4.2 * cols, 3.7 * rows + 0.4), layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows, cols, sharex=True, sharey=True, squeeze=False)).ravel()
    cmap = colormaps["viridis"]
    for ax, name in zip(axes, names):
        g = results["tasks"][name]["gamma"]
        r, theta = profiles[name]
        picks = profile_steps(g)
        finite = g[np.isfinite(g) & (g > 0)]
        norm = LogNorm(finite.min(), finite.max()) if len(finite) and np.ptp(finite) > 0 else None
        for k, s in enumerate(picks):
            colour = cmap(0.9 * norm(g[s])) if norm is not None and g[s] > 0 else cmap(0.3)
            label = f"$\\gamma$ = {tidy(g[s])}" if np.isfinite(g[s]) else f"step {s}"
            ax.plot(r[s], np.degrees(theta[s]), ls="", color=colour, label=label, **series_style(k))
        ax.set_title(labels[name], fontsize=FONT)
        legend(ax, loc="upper left")
        ax.set_xlabel(r"distance from the centreline $r$ ($\Delta_0$)", fontsize=FONT)
        ax.set_ylabel(r"filament tilt $\theta$ (degrees)", fontsize=FONT)
        ax.label_outer()
    for ax in axes[len(names) :]:
        ax.set_visible(False)
    fig.suptitle(f"tilt profile, {title}", fontsize=FONT + 1)
    return fig


def layers_at(heights, l0: float, n_layers: int) -> np.ndarray:
    """Layer indices nearest to heights z (Delta0), checked against the bundle's length."""
    z = np.asarray(heights, float)
    top = (n_layers - 1) * l0
    if np.any((z < 0) | (z > top)):
        raise InputError(f"--heights {list(z)} outside the bundle; allowed: 0 <= z <= L = {top:g}")
    return np.unique(np.rint(z / l0).astype(int))


def map_scale(values: np.ndarray, diverging: str, sequential: str = "viridis") -> tuple[Normalize, str]:
    """Colour scale of a map: where the values (NaN ignored) change sign, ``diverging`` centred
    on 0 out to the 98th percentile of |v|; where they keep one sign, ``sequential`` from the
    2nd to the 98th percentile, so that a uniform-sign field shows its structure instead of one
    saturated colour."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if not len(v):
        return Normalize(-1.0, 1.0), diverging
    lo, hi = np.percentile(v, [2, 98])
    if lo < 0 < hi:
        m = float(np.percentile(np.abs(v), 98)) or 1.0
        return Normalize(-m, m), diverging
    if hi - lo <= 1e-12 * max(abs(lo), abs(hi), 1e-300):
        lo, hi = lo - 0.5 * abs(lo or 1.0), hi + 0.5 * abs(hi or 1.0)
    return Normalize(lo, hi), sequential


MAP_ROWS = (
    ("keff_maps", r"$K_\mathrm{eff}$ ($\Delta_0^{-2}$)", "RdBu_r"),
    ("double_twist_maps", r"double twist $\partial_x t_y - \partial_y t_x$ ($\Delta_0^{-1}$)", "PuOr_r"),
    ("splay_maps", r"splay $\nabla\cdot t$ ($\Delta_0^{-1}$)", "BrBG"),
)


def maps_figure(results: dict, name: str, step: int, layers, maps: dict) -> Figure:
    """Cross-section maps of one minimum: K_eff, double twist and splay (rows; one colour scale
    per row, :func:`map_scale`) at ``layers`` (columns; the same axis limits everywhere).
    ``maps``: :func:`lmpbundle.analysis.observables.layer_maps` of that minimum."""
    t = results["tasks"][name]
    xy, l0 = t["positions"][step], float(t["attrs"]["l0"])
    title, labels = bundle_labels(results)
    fig = Figure(figsize=(3.5 * len(layers) + 1.6, 3.1 * len(MAP_ROWS) + 0.6), layout="constrained")
    axes = fig.subplots(len(MAP_ROWS), len(layers), squeeze=False, sharex=True, sharey=True)
    for r, (key, label, cmap) in enumerate(MAP_ROWS):
        values = maps[key]
        norm, cmap = map_scale(values, cmap)
        for c, n in enumerate(layers):
            ax = axes[r, c]
            tri, _ = an.layer_triangulation(xy[:, n])
            v = values[:, c]
            bad = ~np.isfinite(v)
            tr = Triangulation(xy[:, n, 0], xy[:, n, 1], tri.simplices, mask=bad[tri.simplices].any(axis=1))
            pc = ax.tripcolor(tr, np.where(bad, 0.0, v), shading="gouraud", cmap=cmap, norm=norm)
            ax.plot(xy[bad, n, 0], xy[bad, n, 1], ".", color="0.5", ms=3)
            ax.set_aspect("equal")
            ax.set_title(f"z = {tidy(n * l0)} $\\Delta_0$ (layer {n})", fontsize=FONT)
            ax.set_xlabel(r"$x$ ($\Delta_0$)", fontsize=FONT)
            ax.set_ylabel(r"$y$ ($\Delta_0$)", fontsize=FONT)
            ax.label_outer()
        fig.colorbar(pc, ax=axes[r].tolist(), label=label, shrink=0.9, extend="both")
    nc = "" if t["converged"][step] else ", not converged"
    fig.suptitle(
        f"{title}\n{labels[name]}, step {step}{_gamma_text(t, step)}{nc} (grey: boundary, K undefined)",
        fontsize=FONT + 1,
    )
    return fig


def bundle_3d_figure(
    results: dict, name: str, step: int, trim: float = 0.0, highlight: int = 6, colour: str = "tilt"
) -> Figure:
    """3D rendering of one minimum: filaments as lines coloured by segment tilt or by K_eff
    (``colour``; the mean of the segment's two vertices, grey where undefined), ``highlight``
    outer filaments drawn thick in black, ``trim`` (fraction of L) cut off each end."""
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    t = results["tasks"][name]
    xy, l0 = t["positions"][step], float(t["attrs"]["l0"])
    nv = xy.shape[1]
    cut = int(round(trim * (nv - 1)))
    keep = slice(cut, nv - cut) if nv - 2 * cut >= 2 else slice(None)
    z = np.arange(nv)[keep] * l0
    pts = np.concatenate(
        [xy[:, keep], np.broadcast_to(z[None, :, None], xy[:, keep].shape[:2] + (1,))], axis=-1
    )
    segs = np.stack([pts[:, :-1], pts[:, 1:]], axis=2).reshape(-1, 2, 3)
    if colour == "keff":
        K = an.keff(xy, l0)[0][:, keep]
        values = (0.5 * (K[:, 1:] + K[:, :-1])).ravel()
        norm, cmap = map_scale(values, "RdBu_r")
        lc = Line3DCollection(segs, cmap=colormaps[cmap].with_extremes(bad="0.7"), norm=norm, linewidths=0.6)
        lc.set_array(np.ma.masked_invalid(values))
        label = r"$K_\mathrm{eff}$ ($\Delta_0^{-2}$)"
    else:
        values = np.degrees(np.arctan2(np.linalg.norm(np.diff(xy[:, keep], axis=1), axis=-1), l0)).ravel()
        lc = Line3DCollection(segs, cmap="viridis", linewidths=0.6)
        lc.set_array(values)
        label = r"segment tilt $\theta$ (degrees)"
    fig = Figure(figsize=(6.2, 7))
    ax = fig.add_subplot(projection="3d")
    ax.add_collection(lc)
    _, boundary = an.layer_triangulation(xy[:, nv // 2])
    outer = np.flatnonzero(boundary)
    for i in (
        outer[np.linspace(0, len(outer) - 1, min(highlight, len(outer))).astype(int)] if highlight else []
    ):
        ax.plot(*pts[i].T, color="k", lw=1.8)
    lo, hi = pts.reshape(-1, 3).min(axis=0), pts.reshape(-1, 3).max(axis=0)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(hi - lo)
    ax.set_xlabel(r"$x$ ($\Delta_0$)", fontsize=FONT)
    ax.set_ylabel(r"$y$ ($\Delta_0$)", fontsize=FONT)
    ax.set_zlabel(r"$z$ ($\Delta_0$)", fontsize=FONT)
    fig.colorbar(lc, ax=ax, shrink=0.6, pad=0.12, label=label)
    title, labels = bundle_labels(results)
    ax.set_title(
        f"{title}\n{labels[name]}, step {step}{_gamma_text(t, step)}"
        + (f", ends trimmed {trim:.0%}" if cut else ""),
        fontsize=FONT,
    )
    return fig


def surface_figure(results: dict, name: str, step: int, surface: dict) -> Figure:
    """The equivalent surface of the middle layer of one minimum, coloured by its Gaussian
    curvature. ``surface``: ``vertices`` (N, 3), ``faces`` (F, 3), ``K`` (N,), ``strain``,
    ``converged``, ``layer``."""
    t = results["tasks"][name]
    X, K, faces = surface["vertices"], surface["K"], surface["faces"]
    face_K = np.nanmean(np.where(np.isfinite(K), K, np.nan)[faces], axis=1)
    norm, cmap = map_scale(face_K, "RdBu_r")
    fig = Figure(figsize=(6.8, 5.2))
    ax = fig.add_subplot(projection="3d")
    surf = ax.plot_trisurf(
        X[:, 0], X[:, 1], X[:, 2], triangles=faces, cmap=cmap, norm=norm, linewidth=0.2, edgecolor="0.3"
    )
    surf.set_array(np.nan_to_num(face_K))
    extent = np.ptp(X, axis=0)
    ax.set_box_aspect((extent[0], extent[1], max(extent[2], 0.3 * extent[:2].max())))
    ax.zaxis.set_major_locator(MaxNLocator(3))
    for lab, f in zip("xyz", (ax.set_xlabel, ax.set_ylabel, ax.set_zlabel)):
        f(f"${lab}$ ($\\Delta_0$)", fontsize=FONT)
    fig.colorbar(surf, ax=ax, shrink=0.6, pad=0.16, label=r"Gaussian curvature $K$ ($\Delta_0^{-2}$)")
    title, labels = bundle_labels(results)
    ok = "" if surface["converged"] else " (not fully relaxed)"
    ax.set_title(
        f"{title}\nequivalent surface of layer {surface['layer']}, {labels[name]}, step {step}"
        f"{_gamma_text(t, step)}\nrms strain {surface['strain']:.1e}{ok}",
        fontsize=FONT,
    )
    return fig


def _scan(results: dict, key: str) -> tuple[np.ndarray, list[str]] | None:
    names = list(_stored(results))
    values = np.array([float(results["tasks"][n]["attrs"][key]) for n in names])
    return (values, names) if len(np.unique(values)) >= 2 else None


def length_scan_figure(results: dict, last: dict) -> Figure | None:
    """<theta> and <delta theta> of the last minimum of each task against L/R, with power-law
    fits (the rigid-filament scan). ``last``: ``{task: {"mean_dtheta": rad, ...}}``."""
    scan = _scan(results, "length_ratio")
    if scan is None:
        return None
    x, names = scan
    fig = Figure(figsize=(5.8, 4.3), layout="constrained")
    ax = fig.subplots()
    for k, (values, label) in enumerate(
        (
            ([results["tasks"][n]["mean_tilt"][-1] for n in names], r"$\langle\theta\rangle$"),
            ([last[n]["mean_dtheta"] for n in names], r"$\langle\delta\theta\rangle$"),
        )
    ):
        y = np.degrees(values)
        (pts,) = ax.plot(x, y, ls="", label=label, **series_style(k))
        try:
            law = fit_power_law(x, y)
        except InputError:
            continue
        xx = np.geomspace(x.min(), x.max(), 100)
        ax.plot(
            xx,
            law(xx),
            "-",
            color=pts.get_color(),
            label=f"{label} $\\propto (L/R)^{{{law.exponent:.3f} \\pm {law.exponent_err:.2g}}}$",
        )
    ax.set_xscale("log")
    ax.set_yscale("log")
    plain_log(ax)
    ticks_at(ax.xaxis, x)
    ax.set_xlabel(r"aspect ratio $L/R$", fontsize=FONT)
    ax.set_ylabel("angle (degrees)", fontsize=FONT)
    legend(ax)
    ax.set_title(bundle_labels(results)[0], fontsize=FONT)
    return fig


def offcentre_scan_figure(results: dict, last: dict) -> Figure | None:
    """Mean and largest centreline curvature kappa_c of the last minimum of each task against
    r_d. ``last``: ``{task: {"kappa_c_mean", "kappa_c_max"}}`` (Delta0^-1)."""
    scan = _scan(results, "r_d")
    if scan is None:
        return None
    x, names = scan
    fig = Figure(figsize=(5.8, 4.3), layout="constrained")
    ax = fig.subplots()
    ax.plot(x, [last[n]["kappa_c_mean"] for n in names], "-", label=r"mean $\kappa_c$", **series_style(0))
    ax.plot(x, [last[n]["kappa_c_max"] for n in names], "--", label=r"max $\kappa_c$", **series_style(1))
    ax.set_xlabel(r"defect distance from the axis $r_d$ ($\Delta_0$)", fontsize=FONT)
    ax.set_ylabel(r"centreline curvature $\kappa_c$ ($\Delta_0^{-1}$)", fontsize=FONT)
    legend(ax)
    ax.set_title(bundle_labels(results)[0], fontsize=FONT)
    return fig


# ---- a run directory ---------------------------------------------------------------------------


def _surface(t: dict, step: int, stored: dict | None) -> dict:
    """The middle layer's equivalent surface of step ``step``: the /analysis row if
    ``lmpbundle analyze`` stored it, else relaxed here
    (:func:`lmpbundle.analysis.surface.equivalent_surface`)."""
    from .analysis.surface import closed_triangles, equivalent_surface

    xy, l0 = t["positions"][step], float(t["attrs"]["l0"])
    mid = xy.shape[1] // 2
    if (
        stored is not None
        and "surface_vertices" in stored
        and step < len(stored["step"])
        and int(stored["step"][step]) == step
    ):
        return {
            "vertices": stored["surface_vertices"][step],
            "K": stored["surface_K"][step],
            "faces": closed_triangles(t["pairs"], len(xy)),
            "strain": float(stored["surface_strain"][step]),
            "converged": bool(stored["surface_converged"][step]),
            "layer": mid,
        }
    T = an.vertex_tangents(xy[:, mid - 1 : mid + 2], l0)[:, 1]
    s = equivalent_surface(xy[:, mid], T, t["pairs"])
    return {
        "vertices": s.vertices,
        "K": s.K,
        "faces": s.faces,
        "strain": s.strain,
        "converged": s.converged,
        "layer": mid,
    }


def run_figures(
    results: dict,
    step: int = -1,
    trim: float = 0.0,
    highlight: int = 6,
    colour: str = "tilt",
    heights=None,
    surfaces: bool = False,
    stored: dict | None = None,
) -> dict[str, Figure]:
    """Every figure of a run's results (``read_results(..., positions=True)``) by file stem, all
    computed in memory: tilt profiles, maps, scans and fits from the positions; the equivalent
    surfaces only if ``surfaces``, from ``stored`` /analysis rows where there (``read_analysis``).
    ``step``, ``heights``, ``trim``, ``highlight``, ``colour``: as :func:`plot_run`."""
    tasks = _stored(results)
    figures = {
        "energy_tilt_vs_gamma": energy_tilt_figure(results),
        "tilt_fit": tilt_fit_figure(results, tilt_fits(results)),
    }
    profiles, last = {}, {}
    for name, t in tasks.items():
        l0 = float(t["attrs"]["l0"])
        profiles[name] = tuple(np.array(v) for v in zip(*(an.tilt_profile(xy, l0) for xy in t["positions"])))
        kappa = an.centreline_curvature(t["positions"][-1], l0)
        last[name] = {
            "mean_dtheta": an.mean_dtheta(t["positions"][-1], l0),
            "kappa_c_mean": float(kappa.mean()),
            "kappa_c_max": float(kappa.max()),
        }
    figures["tilt_profile"] = tilt_profile_figure(results, profiles)
    figures["tilt_vs_length_ratio"] = length_scan_figure(results, last)
    figures["curvature_vs_rd"] = offcentre_scan_figure(results, last)
    for name, t in tasks.items():
        k = step % len(t["gamma"])
        xy, l0 = t["positions"][k], float(t["attrs"]["l0"])
        layers = an.map_layers(xy.shape[1]) if heights is None else layers_at(heights, l0, xy.shape[1])
        figures[f"maps_{name}"] = maps_figure(results, name, k, layers, an.layer_maps(xy, l0, layers))
        figures[f"bundle3d_{name}"] = bundle_3d_figure(
            results, name, k, trim=trim, highlight=highlight, colour=colour
        )
        if surfaces:
            surface = _surface(t, k, (stored or {}).get(name))
            figures[f"surface_{name}"] = surface_figure(results, name, k, surface)
    return {stem: fig for stem, fig in figures.items() if fig is not None}


def plot_run(
    run_dir: str | Path,
    out_dir: str | Path | None = None,
    step: int = -1,
    trim: float = 0.0,
    highlight: int = 6,
    colour: str = "tilt",
    heights=None,
    surfaces: bool = False,
) -> list[Path]:
    """Every figure of a run directory into ``out_dir`` (default RUN_DIR/figures); returns the
    files. Reads results.h5 under the run directory's lock and writes nothing else.
    ``step``: which stored minimum of each task the maps, renderings and surfaces show (default
    the last); ``heights``: map heights z (Delta0) instead of the quarter, middle and three
    quarters; ``colour`` of the renderings: "tilt" or "keff"; ``surfaces``: also the equivalent
    surfaces (the /analysis rows of ``lmpbundle analyze`` where stored, else relaxed here)."""
    from .analysis.run import results_file
    from .workflow.storage import RunLock, read_analysis, read_results

    run_dir = Path(run_dir)
    out_dir = Path(out_dir) if out_dir is not None else run_dir / "figures"
    results_path = results_file(run_dir)
    with RunLock(run_dir):
        results = read_results(results_path, positions=True)
        stored = read_analysis(results_path) if surfaces else {}
    for name, t in results["tasks"].items():
        n = len(t["gamma"])
        require(
            n == 0 or -n <= step < n,
            "--step",
            step,
            f"-{n} <= step < {n} (task {name} has {n} stored minima; -1: the last)",
        )
    figures = run_figures(
        results,
        step=step,
        trim=trim,
        highlight=highlight,
        colour=colour,
        heights=heights,
        surfaces=surfaces,
        stored=stored,
    )
    return [p for stem, fig in figures.items() for p in save(fig, out_dir, stem)]


def stability_figure(curves: list) -> Figure:
    """gamma_c(kR) of both defects for each mode (same axes), the unstable region (gamma >
    gamma_c) shaded; a defect with no instability in a mode is named in the panel, not in its
    legend. ``curves``: :class:`lmpbundle.theory.continuum.StabilityCurve` objects."""
    modes = sorted({c.mode for c in curves}, key=["splay", "torsion"].index)
    fig = Figure(figsize=(5.2 * len(modes), 4.2), layout="constrained")
    axes = fig.subplots(1, len(modes), squeeze=False, sharex=True, sharey=True)[0]
    colours = {"5": "tab:blue", "7": "tab:red"}
    finite = [c.gamma_c[np.isfinite(c.gamma_c)] for c in curves if np.isfinite(c.gamma_c).any()]
    top = max((g.max() for g in finite), default=1.0) * 3
    bottom = min((g.min() for g in finite), default=top / 30) / 3
    for ax, mode in zip(axes, modes):
        stable = []
        for c in (c for c in curves if c.mode == mode):
            g = c.gamma_c
            name = f"{c.defect}-fold (s = {'+' if c.defect == '5' else '-'}$\\pi/3$)"
            if not np.isfinite(g).any():
                stable.append(name)
                continue
            colour = colours.get(c.defect, "k")
            ax.plot(c.kR, g, color=colour, label=name)
            ax.fill_between(
                c.kR, np.where(np.isfinite(g), g, top), top, where=np.isfinite(g), color=colour, alpha=0.15
            )
            if c.minimum is not None:
                ax.plot(*c.minimum, "o", color=colour)
        if stable:
            ax.text(
                0.03,
                0.03,
                "\n".join(f"{s}: stable at every kR" for s in stable),
                transform=ax.transAxes,
                fontsize=LEGEND_FONT,
                va="bottom",
            )
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlim(min(c.kR[0] for c in curves), max(c.kR[-1] for c in curves))
        ax.set_ylim(bottom, top)
        ax.set_xlabel(r"wavenumber $kR$", fontsize=FONT)
        ax.set_ylabel(r"critical fil-vK number $\gamma_c$", fontsize=FONT)
        ax.label_outer()
        ax.set_title(f"{mode} mode, $\\nu$ = {tidy(curves[0].nu)} (shaded: unstable)", fontsize=FONT)
        if ax.get_lines():
            legend(ax, loc="upper left")
    return fig


def plot_stability_map(curves: list, path: str | Path) -> list[Path]:
    """:func:`stability_figure` written to PATH and its PDF or PNG twin."""
    path = Path(path)
    return write(
        stability_figure(curves), [path] + [path.with_suffix(s) for s in (".png", ".pdf") if s != path.suffix]
    )
