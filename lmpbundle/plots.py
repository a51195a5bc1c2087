"""Figures of a run directory (PNG and PDF), drawn from ``results.h5``."""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.tri as mtri  # noqa: E402
import numpy as np  # noqa: E402

from .analysis import layer_maps  # noqa: E402
from .errors import InputError, require  # noqa: E402
from .fits import fit_power_law, tilt_model  # noqa: E402
from .storage import read_analysis, read_results  # noqa: E402


def _save(fig, out_dir: Path, stem: str) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / f"{stem}.png", out_dir / f"{stem}.pdf"]
    fig.savefig(paths[0], dpi=150, bbox_inches="tight")
    fig.savefig(paths[1], bbox_inches="tight")
    plt.close(fig)
    return paths


def _label(name: str, attrs: dict) -> str:
    return f"{name} (n = {attrs['seed']})" if not name.startswith("n") else f"n = {attrs['seed']}"


def plot_energy_tilt(results: dict, out_dir: Path) -> list[Path]:
    """E_total, E_coh and <theta> against gamma for every task; non-converged steps as open
    red circles."""
    tasks = _sweep_tasks(results)
    if not tasks:
        return []
    fig, (ax_e, ax_t) = plt.subplots(1, 2, figsize=(10, 4))
    for name, t in tasks.items():
        order = np.argsort(t["gamma"])
        g = t["gamma"][order]
        line, = ax_e.plot(g, t["E_total"][order], "o-", ms=3, label=f"E, {_label(name, t['attrs'])}")
        ax_e.plot(g, t["E_coh"][order], "s--", ms=3, color=line.get_color(), alpha=0.6,
                  label=f"$E_\\mathrm{{coh}}$, {_label(name, t['attrs'])}")
        ax_t.plot(g, np.degrees(t["mean_tilt"][order]), "o-", ms=3, color=line.get_color(),
                  label=_label(name, t["attrs"]))
        bad = ~t["converged"]
        if bad.any():
            ax_t.plot(t["gamma"][bad], np.degrees(t["mean_tilt"][bad]), "o", mfc="none", mec="red", ms=8,
                      label="not converged")
    for ax in (ax_e, ax_t):
        ax.set_xscale("log")
        ax.set_xlabel(r"fil-vK number $\gamma$")
        ax.legend(fontsize=7)
    ax_e.set_ylabel(r"energy at the minimum ($\epsilon\,\Delta_0^2$ units)")
    ax_t.set_ylabel(r"mean tilt $\langle\theta\rangle$ (degrees)")
    fig.suptitle(results["attrs"].get("run_name", ""))
    return _save(fig, out_dir, "energy_tilt_vs_gamma")


def _sweep_tasks(results: dict) -> dict:
    return {n: t for n, t in results["tasks"].items() if len(t["gamma"]) and np.isfinite(t["gamma"]).all()
            and t["attrs"].get("protocol", results["attrs"].get("protocol")) == "sweep"}


def _round_off(value: float, scale: float) -> float:
    """0 for values that are zero to round-off against ``scale`` (a fit parameter at its bound)."""
    return 0.0 if abs(value) < 1e-9 * abs(scale) else value


def tilt_fit_notes(results: dict, analysis: dict) -> list[str]:
    """What the tilt-fit figure says of each sweep task without an ok fit: "n = 1: no reliable
    fit (gamma_c = 949 +- 1.811e+04: ...)" or "no fit (reason)"."""
    notes = []
    for name, t in _sweep_tasks(results).items():
        fit = json.loads(analysis.get(name, {}).get("attrs", {}).get("tilt_fit", '{"ok": false, "reason": "not analysed"}'))
        if not fit["ok"]:
            notes.append(f"{_label(name, t['attrs'])}: no {'reliable ' if 'theta0' in fit else ''}fit ({fit['reason']})")
    return notes


def plot_tilt_fit(results: dict, analysis: dict, out_dir: Path) -> list[Path]:
    """<theta> vs gamma per seed mode n with the fit theta0 / sqrt(1 + zeta / (gamma - gamma_c));
    tasks without a fit, or with one that is not ok, are named in the panel
    (:func:`tilt_fit_notes`)."""
    tasks = _sweep_tasks(results)
    if not tasks:
        return []
    fig, ax = plt.subplots(figsize=(6, 4.2))
    for name, t in tasks.items():
        order = np.argsort(t["gamma"])
        g, th = t["gamma"][order], np.degrees(t["mean_tilt"][order])
        pts, = ax.plot(g, th, "o", ms=4, label=_label(name, t["attrs"]))
        fit = json.loads(analysis.get(name, {}).get("attrs", {}).get("tilt_fit", "{}"))
        if fit.get("ok"):
            gg = np.geomspace(g.min(), g.max(), 300)
            ax.plot(gg, np.degrees(tilt_model(gg, fit["theta0"], fit["zeta"], fit["gamma_c"])), "-",
                    color=pts.get_color(), lw=1,
                    label=(f"fit: $\\theta_0$ = {np.degrees(fit['theta0']):.3g}$\\pm${np.degrees(fit['theta0_err']):.2g}$^\\circ$, "
                           f"$\\zeta$ = {fit['zeta']:.3g}$\\pm${fit['zeta_err']:.2g}, "
                           f"$\\gamma_c$ = {_round_off(fit['gamma_c'], g.max()):.3g}$\\pm${fit['gamma_c_err']:.2g}"))
    notes = tilt_fit_notes(results, analysis)
    if notes:
        ax.text(0.02, 0.98, "\n".join(notes), transform=ax.transAxes, va="top", fontsize=7, color="firebrick",
                wrap=True)
    ax.set_xscale("log")
    ax.set_xlabel(r"fil-vK number $\gamma$")
    ax.set_ylabel(r"mean tilt $\langle\theta\rangle$ (degrees)")
    ax.legend(fontsize=6)
    ax.set_title(results["attrs"].get("run_name", ""))
    return _save(fig, out_dir, "tilt_fit")


def plot_tilt_profile(results: dict, analysis: dict, out_dir: Path) -> list[Path]:
    """theta(r) of every filament, one panel per task, colour = gamma."""
    names = [n for n in results["tasks"] if n in analysis and len(analysis[n]["step"])]
    if not names:
        return []
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 3.6), squeeze=False)
    for ax, name in zip(axes[0], names):
        a = analysis[name]
        g = a["gamma"]
        finite = np.isfinite(g) & (g > 0)
        norm = matplotlib.colors.LogNorm(g[finite].min(), g[finite].max()) if finite.sum() > 1 and np.ptp(g[finite]) > 0 else None
        for k in range(len(g)):
            colour = plt.cm.viridis(norm(g[k])) if norm is not None else "tab:blue"
            ax.plot(a["radius"][k], np.degrees(a["theta_r"][k]), ".", ms=3, color=colour)
        if norm is not None:
            fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap="viridis"), ax=ax, label=r"$\gamma$")
        ax.set_xlabel(r"distance from the centreline $r$ ($\Delta_0$)")
        ax.set_ylabel(r"filament tilt $\theta$ (degrees)")
        ax.set_title(_label(name, results["tasks"][name]["attrs"]), fontsize=9)
    return _save(fig, out_dir, "tilt_profile")


def _triangulation(xy_layer: np.ndarray):
    from .analysis import layer_triangulation

    tri, _ = layer_triangulation(xy_layer)
    return mtri.Triangulation(xy_layer[:, 0], xy_layer[:, 1], tri.simplices)


def _symmetric_norm(values: np.ndarray):
    v = values[np.isfinite(values)]
    m = float(np.max(np.abs(v))) if len(v) else 1.0
    return matplotlib.colors.Normalize(-m or -1.0, m or 1.0)


def layers_at(heights, l0: float, n_layers: int) -> np.ndarray:
    """Layer indices nearest to heights z (Delta0), checked against the bundle's length."""
    z = np.asarray(heights, float)
    top = (n_layers - 1) * l0
    if np.any((z < 0) | (z > top)):
        raise InputError(f"--heights {list(z)} outside the bundle; allowed: 0 <= z <= L = {top:g}")
    return np.unique(np.rint(z / l0).astype(int))


def plot_maps(results: dict, analysis: dict, name: str, step: int, out_dir: Path, heights=None) -> list[Path]:
    """Cross-section maps of one minimum: K_eff, double twist, splay at the analysis heights, or
    at ``heights`` (z in Delta0, nearest layers; computed here from the stored positions)."""
    t, a = results["tasks"][name], analysis[name]
    xy = t["positions"][step]
    l0 = float(t["attrs"]["l0"])
    if heights is None:
        layers = a["attrs"]["map_layers"]
        maps = {k: a[k][step] for k in ("keff_maps", "double_twist_maps", "splay_maps")}
    else:
        layers = layers_at(heights, l0, xy.shape[1])
        maps = layer_maps(xy, l0, layers)
    rows = [("keff_maps", r"$K_\mathrm{eff}$ ($\Delta_0^{-2}$)", "RdBu_r"),
            ("double_twist_maps", r"double twist $\partial_x t_y - \partial_y t_x$ ($\Delta_0^{-1}$)", "PuOr_r"),
            ("splay_maps", r"splay $\nabla\cdot t$ ($\Delta_0^{-1}$)", "BrBG")]
    fig, axes = plt.subplots(len(rows), len(layers), figsize=(3.6 * len(layers) + 1, 3.2 * len(rows)), squeeze=False,
                             layout="constrained")
    for r, (key, label, cmap) in enumerate(rows):
        values = maps[key]
        norm = _symmetric_norm(values)
        for c, n in enumerate(layers):
            ax = axes[r, c]
            tr = _triangulation(xy[:, n])
            v = values[:, c]
            pc = ax.tripcolor(tr, np.nan_to_num(v), shading="gouraud", cmap=cmap, norm=norm)
            bad = ~np.isfinite(v)
            ax.plot(xy[bad, n, 0], xy[bad, n, 1], ".", color="0.6", ms=2)
            ax.set_aspect("equal")
            ax.set_title(f"z = {n * l0:.3g} $\\Delta_0$ (layer {n})", fontsize=8)
            ax.set_xlabel(r"$x$ ($\Delta_0$)")
            ax.set_ylabel(r"$y$ ($\Delta_0$)")
        fig.colorbar(pc, ax=axes[r].tolist(), label=label, shrink=0.9)
    fig.suptitle(f"{_label(name, t['attrs'])}, $\\gamma$ = {t['gamma'][step]:.4g} (grey: boundary, K undefined)")
    return _save(fig, out_dir, f"maps_{name}")


def plot_bundle_3d(results: dict, name: str, step: int, out_dir: Path, trim: float = 0.0,
                   highlight: int = 6, colour: str = "tilt") -> list[Path]:
    """3D rendering of one minimum: filaments as lines coloured by segment tilt or by K_eff
    (``colour``; the mean of the segment's two vertices, grey where undefined), ``highlight``
    outer filaments drawn thick in black, ``trim`` (fraction of L) cut off each end."""
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    from .analysis import layer_triangulation

    t = results["tasks"][name]
    xy, l0 = t["positions"][step], float(t["attrs"]["l0"])
    nv = xy.shape[1]
    cut = int(round(trim * (nv - 1)))
    keep = slice(cut, nv - cut) if nv - 2 * cut >= 2 else slice(None)
    z = np.arange(nv)[keep] * l0
    pts = np.concatenate([xy[:, keep], np.broadcast_to(z[None, :, None], xy[:, keep].shape[:2] + (1,))], axis=-1)
    segs = np.stack([pts[:, :-1], pts[:, 1:]], axis=2).reshape(-1, 2, 3)
    if colour == "keff":
        from .analysis import keff

        K = keff(xy, l0)[0][:, keep]
        values = (0.5 * (K[:, 1:] + K[:, :-1])).ravel()
        lc = Line3DCollection(segs, cmap="RdBu_r", norm=_symmetric_norm(values), linewidths=0.6)
        lc.cmap.set_bad("0.7")
        lc.set_array(np.ma.masked_invalid(values))
        label = r"$K_\mathrm{eff}$ ($\Delta_0^{-2}$)"
    else:
        values = np.degrees(np.arctan2(np.linalg.norm(np.diff(xy[:, keep], axis=1), axis=-1), l0)).ravel()
        lc = Line3DCollection(segs, cmap="viridis", linewidths=0.6)
        lc.set_array(values)
        label = r"segment tilt $\theta$ (degrees)"
    fig = plt.figure(figsize=(6, 7))
    ax = fig.add_subplot(projection="3d")
    ax.add_collection(lc)
    _, boundary = layer_triangulation(xy[:, nv // 2])
    outer = np.flatnonzero(boundary)
    for i in outer[np.linspace(0, len(outer) - 1, min(highlight, len(outer))).astype(int)] if highlight else []:
        ax.plot(*pts[i].T, color="k", lw=1.8)
    lo, hi = pts.reshape(-1, 3).min(axis=0), pts.reshape(-1, 3).max(axis=0)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(hi - lo)
    ax.set_xlabel(r"$x$ ($\Delta_0$)")
    ax.set_ylabel(r"$y$ ($\Delta_0$)")
    ax.set_zlabel(r"$z$ ($\Delta_0$)")
    fig.colorbar(lc, ax=ax, shrink=0.6, label=label)
    ax.set_title(f"{_label(name, t['attrs'])}, $\\gamma$ = {t['gamma'][step]:.4g}" + (f", ends trimmed {trim:.0%}" if cut else ""),
                 fontsize=9)
    return _save(fig, out_dir, f"bundle3d_{name}")


def plot_surface(results: dict, analysis: dict, name: str, step: int, out_dir: Path) -> list[Path]:
    """The equivalent surface of the middle layer, coloured by its Gaussian curvature."""
    from .analysis import layer_triangulation

    t, a = results["tasks"][name], analysis[name]
    layer = int(a["attrs"]["surface_layer"])
    tri, _ = layer_triangulation(t["positions"][step][:, layer])
    X = a["surface_vertices"][step]
    K = a["surface_K"][step]
    face_K = np.nanmean(np.where(np.isfinite(K), K, np.nan)[tri.simplices], axis=1)
    fig = plt.figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    surf = ax.plot_trisurf(X[:, 0], X[:, 1], X[:, 2], triangles=tri.simplices, cmap="RdBu_r",
                           norm=_symmetric_norm(face_K), linewidth=0.2, edgecolor="0.3")
    surf.set_array(np.nan_to_num(face_K))
    extent = np.ptp(X, axis=0)
    ax.set_box_aspect((extent[0], extent[1], max(extent[2], 0.3 * extent[:2].max())))
    for lab, f in zip("xyz", (ax.set_xlabel, ax.set_ylabel, ax.set_zlabel)):
        f(f"${lab}$ ($\\Delta_0$)")
    fig.colorbar(surf, ax=ax, shrink=0.6, label=r"Gaussian curvature $K$ ($\Delta_0^{-2}$)")
    ok = "" if a["surface_converged"][step] else " (not fully relaxed)"
    ax.set_title(f"equivalent surface, layer {layer}, {_label(name, t['attrs'])}, $\\gamma$ = {t['gamma'][step]:.4g}\n"
                 f"rms strain {a['surface_strain'][step]:.1e}{ok}", fontsize=9)
    return _save(fig, out_dir, f"surface_{name}")


def _scan(results: dict, analysis: dict, key: str) -> tuple[np.ndarray, list[str]] | None:
    names = [n for n in results["tasks"] if n in analysis and len(analysis[n]["step"])]
    values = np.array([float(results["tasks"][n]["attrs"][key]) for n in names])
    return (values, names) if len(np.unique(values)) >= 2 else None


def plot_length_scan(results: dict, analysis: dict, out_dir: Path) -> list[Path]:
    """<theta> and <delta theta> of the last minimum of each task against L/R, with power-law
    fits (the rigid-filament scan)."""
    scan = _scan(results, analysis, "length_ratio")
    if scan is None:
        return []
    x, names = scan
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for key, label, marker in (("mean_tilt", r"$\langle\theta\rangle$", "o"),
                               ("mean_dtheta", r"$\langle\delta\theta\rangle$", "s")):
        y = np.degrees([analysis[n][key][-1] for n in names])
        pts, = ax.plot(x, y, marker, label=label)
        try:
            law = fit_power_law(x, y)
        except InputError:
            continue
        xx = np.geomspace(x.min(), x.max(), 100)
        ax.plot(xx, law(xx), "-", color=pts.get_color(),
                label=f"{label} $\\propto (L/R)^{{{law.exponent:.3f} \\pm {law.exponent_err:.2g}}}$")
    ax.set_xscale("log")
    ax.set_yscale("log")
    for axis in (ax.xaxis, ax.yaxis):
        axis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
        axis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.set_xlabel(r"aspect ratio $L/R$")
    ax.set_ylabel("angle (degrees)")
    ax.legend(fontsize=8)
    ax.set_title(results["attrs"].get("run_name", ""))
    return _save(fig, out_dir, "tilt_vs_length_ratio")


def plot_offcentre_scan(results: dict, analysis: dict, out_dir: Path) -> list[Path]:
    """Mean centreline curvature kappa_c of the last minimum of each task against r_d."""
    scan = _scan(results, analysis, "r_d")
    if scan is None:
        return []
    x, names = scan
    fig, ax = plt.subplots(figsize=(5.5, 4))
    ax.plot(x, [analysis[n]["kappa_c_mean"][-1] for n in names], "o-", label=r"mean $\kappa_c$")
    ax.plot(x, [analysis[n]["kappa_c_max"][-1] for n in names], "s--", label=r"max $\kappa_c$")
    ax.set_xlabel(r"defect distance from the axis $r_d$ ($\Delta_0$)")
    ax.set_ylabel(r"centreline curvature $\kappa_c$ ($\Delta_0^{-1}$)")
    ax.legend(fontsize=8)
    ax.set_title(results["attrs"].get("run_name", ""))
    return _save(fig, out_dir, "curvature_vs_rd")


def plot_run(run_dir: str | Path, out_dir: str | Path | None = None, step: int = -1, trim: float = 0.0,
             highlight: int = 6, colour: str = "tilt", heights=None, quiet: bool = True) -> list[Path]:
    """Every figure of a run directory (analysing what is not analysed yet); returns the files.
    ``step``: which stored minimum of each task the maps, renderings and surfaces show (default
    the last); ``heights``: map heights z (Delta0) instead of the analysis's; ``colour`` of
    the renderings: "tilt" or "keff"."""
    from .run_analysis import analyze_run, results_file

    run_dir = Path(run_dir)
    out_dir = Path(out_dir) if out_dir is not None else run_dir / "figures"
    stored = {name: len(t["gamma"]) for name, t in read_results(results_file(run_dir))["tasks"].items()}
    for name, n in stored.items():
        require(n == 0 or -n <= step < n, "--step", step,
                f"-{n} <= step < {n} (task {name} has {n} stored minima; -1: the last)")
    analyze_run(run_dir, quiet=quiet)
    results = read_results(run_dir, positions=True)
    analysis = read_analysis(run_dir)
    paths = plot_energy_tilt(results, out_dir) + plot_tilt_fit(results, analysis, out_dir)
    paths += plot_tilt_profile(results, analysis, out_dir)
    paths += plot_length_scan(results, analysis, out_dir) + plot_offcentre_scan(results, analysis, out_dir)
    for name, t in results["tasks"].items():
        n = len(t["gamma"])
        if n == 0:
            continue
        k = step % n
        paths += plot_maps(results, analysis, name, k, out_dir, heights=heights)
        paths += plot_bundle_3d(results, name, k, out_dir, trim=trim, highlight=highlight, colour=colour)
        paths += plot_surface(results, analysis, name, k, out_dir)
    return paths


def plot_stability_map(curves: list, path: str | Path) -> list[Path]:
    """gamma_c(kR) of both defects for each mode, the unstable region (gamma > gamma_c) shaded.
    ``curves``: :class:`lmpbundle.continuum.StabilityCurve` objects; writes PATH (and its PDF
    or PNG twin)."""
    path = Path(path)
    modes = sorted({c.mode for c in curves}, key=["splay", "torsion"].index)
    fig, axes = plt.subplots(1, len(modes), figsize=(5 * len(modes), 4), squeeze=False)
    colours = {"5": "tab:blue", "7": "tab:red"}
    for ax, mode in zip(axes[0], modes):
        top = max([np.nanmax(c.gamma_c) for c in curves if c.mode == mode and np.isfinite(c.gamma_c).any()],
                  default=1.0) * 3
        for c in (c for c in curves if c.mode == mode):
            g = c.gamma_c
            label = f"{c.defect}-fold (s = {'+' if c.defect == '5' else '-'}$\\pi/3$)"
            ax.plot(c.kR, g, color=colours.get(c.defect, "k"), label=label)
            ax.fill_between(c.kR, np.where(np.isfinite(g), g, top), top, where=np.isfinite(g),
                            color=colours.get(c.defect, "k"), alpha=0.15)
            if c.minimum is not None:
                ax.plot(*c.minimum, "o", color=colours.get(c.defect, "k"))
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlim(min(c.kR[0] for c in curves), max(c.kR[-1] for c in curves))
        ax.set_ylim(top=top)
        ax.set_xlabel(r"wavenumber $kR$")
        ax.set_ylabel(r"critical fil-vK number $\gamma_c$")
        ax.set_title(f"{mode} mode, $\\nu$ = {curves[0].nu:.3g} (shaded: unstable)")
        ax.legend(fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    paths = [path] + [path.with_suffix(s) for s in (".png", ".pdf") if s != path.suffix]
    for p in paths:
        fig.savefig(p, dpi=150, bbox_inches="tight")
    plt.close(fig)
    return paths
