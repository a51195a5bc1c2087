"""The paper's panels, drawn from the compact data of :mod:`lmpbundle.reproduce.run` (PNG and PDF).

Each panel function takes the compact data (:func:`lmpbundle.reproduce.run.read_compact`) and a
directory and returns the files it wrote; the paper's own reference lines are drawn dashed in
black. Figures, style and writer are those of :mod:`lmpbundle.plots` (matplotlib's object API; no
global backend is set).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.tri import Triangulation

from ..analysis.fits import tilt_model
from ..analysis.surface import relaxed_faces
from ..plots import FONT as _FONT
from ..plots import LEGEND_FONT, MARKERS, plain_log, save, ticks_at, tidy
from .quantities import (
    PAPER_N0_TILT,
    PAPER_SEVENFOLD_THRESHOLD,
    RIGID_EXPONENTS,
    RIGID_FIT_MIN_LR,
    RIGID_MAPS_AT,
    RIGID_SECTIONS_AT,
    fivefold_analysis,
    l0_scan,
    lowest_start,
    offcentre_scan,
    rigid_scan,
    rigid_task,
    sevenfold_branches,
    starts_by_rd,
    tilt_frame,
    untilted,
)


def _title(data: dict, what: str) -> str:
    t = next(iter(data["tasks"].values()))["attrs"]
    return (
        f"{what}: 5-fold, R = {t['R']:g}, L/R = {t['length_ratio']:g}, $l_0$ = {t['l0']:g} "
        f"({data['attrs']['size']} size), sweep $\\gamma$ down"
    )


def _seeds(data: dict) -> list[tuple[int, dict]]:
    return sorted(((t["attrs"]["seed"], t) for t in data["tasks"].values()), key=lambda p: p[0])


def fivefold_tilt(data: dict, out_dir: Path) -> list[Path]:
    """<theta>(gamma) per seed n, the paper's n = 0 curve (eq. GammaEstFit) dashed."""
    fits = fivefold_analysis(data)["fits"]
    fig = Figure(figsize=(6.4, 4.4))
    ax = fig.subplots()
    gmin = min(t["gamma"].min() for _, t in _seeds(data))
    gmax = max(t["gamma"].max() for _, t in _seeds(data))
    gg = np.geomspace(gmin, gmax, 400)
    for k, (n, t) in enumerate(_seeds(data)):
        (line,) = ax.plot(
            t["gamma"],
            np.degrees(t["mean_tilt"]),
            MARKERS[k % len(MARKERS)] + "-",
            ms=3.5,
            lw=0.8,
            mfc="none" if k % 2 else None,
            label=f"n = {n}",
        )
        bad = ~t["converged"].astype(bool)
        if bad.any():
            ax.plot(t["gamma"][bad], np.degrees(t["mean_tilt"][bad]), "x", color="red", ms=7)
        if n == 0 and fits[0]["ok"]:
            f = fits[0]
            ax.plot(
                gg,
                np.degrees(tilt_model(gg, f["theta0"], f["zeta"], f["gamma_c"])),
                "-",
                color=line.get_color(),
                lw=2,
                alpha=0.35,
                label=f"fit n = 0: $\\theta_0$ = {np.degrees(f['theta0']):.1f}$^\\circ$, "
                f"$\\zeta$ = {tidy(f['zeta'])}",
            )
    p = PAPER_N0_TILT
    ax.plot(
        gg,
        np.degrees(tilt_model(gg, np.radians(p["theta0_deg"]), p["zeta"], p["gamma_c"])),
        "k--",
        lw=1.2,
        label=r"paper, n = 0: $\theta_0$ = 22.1$^\circ$, $\zeta$ = 32/3, $\gamma_c$ = 0",
    )
    ax.set_xscale("log")
    plain_log(ax)
    ax.set_xlabel(r"fil-vK number $\gamma$")
    ax.set_ylabel(r"mean tilt $\langle\theta\rangle$ (degrees)")
    ax.legend(fontsize=LEGEND_FONT, ncol=2, loc="upper left")
    ax.set_title(_title(data, "mean tilt"), fontsize=_FONT)
    return save(fig, out_dir, "tilt_vs_gamma")


def fivefold_energy(data: dict, out_dir: Path) -> list[Path]:
    """E_total(gamma) per n, and each branch's excess over the lowest branch."""
    fig = Figure(figsize=(6.4, 6.0))
    ax, ax_d = fig.subplots(2, 1, sharex=True, height_ratios=[2, 1.3])
    seeds = _seeds(data)
    steps = min(len(t["gamma"]) for _, t in seeds)
    lowest = np.min([t["E_total"][:steps] for _, t in seeds], axis=0)
    for k, (n, t) in enumerate(seeds):
        m = MARKERS[k % len(MARKERS)]
        (line,) = ax.plot(
            t["gamma"], t["E_total"], m + "-", ms=3.5, lw=0.8, mfc="none" if k % 2 else None, label=f"n = {n}"
        )
        ax_d.plot(
            t["gamma"][:steps],
            (t["E_total"][:steps] - lowest) / lowest,
            m + "-",
            ms=3.5,
            lw=0.8,
            mfc="none" if k % 2 else None,
            color=line.get_color(),
        )
        meta = t["attrs"]["metastable_steps"]
        if meta:
            ax.plot(t["gamma"][meta], t["E_total"][meta], "s", mfc="none", mec="red", ms=8)
    ax.plot([], [], "s", mfc="none", mec="red", label="metastable step")
    for a in (ax, ax_d):
        a.set_xscale("log")
    ax.set_yscale("log")
    plain_log(ax)
    ax_d.set_yscale("symlog", linthresh=1e-4)
    ax_d.set_ylim(bottom=-1e-5)
    ax.set_ylabel(r"$E_\mathrm{total}$ at the minimum ($\epsilon\,\Delta_0^2$)")
    ax_d.set_ylabel(r"$(E_n - E_\mathrm{lowest}) / E_\mathrm{lowest}$")
    ax_d.set_xlabel(r"fil-vK number $\gamma$")
    ax.legend(fontsize=LEGEND_FONT, ncol=2)
    ax.set_title(_title(data, "total energy"), fontsize=_FONT)
    return save(fig, out_dir, "energy_vs_gamma")


def fivefold_elastic(data: dict, out_dir: Path) -> list[Path]:
    """The cohesive (elastic) energy E_coh against n at the three largest gamma, with E_bend."""
    seeds = _seeds(data)
    fig = Figure(figsize=(5.6, 4.0))
    ax = fig.subplots()
    ns = np.array([n for n, _ in seeds])
    for k in range(min(3, min(len(t["gamma"]) for _, t in seeds))):
        g = seeds[0][1]["gamma"][k]
        ax.plot(
            ns,
            [t["E_coh"][k] for _, t in seeds],
            MARKERS[k] + "-",
            label=f"$E_\\mathrm{{coh}}$, $\\gamma$ = {tidy(g)}",
        )
        ax.plot(
            ns,
            [t["E_bend"][k] for _, t in seeds],
            MARKERS[k] + ":",
            mfc="none",
            color=ax.lines[-1].get_color(),
            label=f"$E_\\mathrm{{bend}}$, $\\gamma$ = {tidy(g)}",
        )
    ax.set_xlabel("seed mode n (twist reversals)")
    ax.set_ylabel(r"energy at the minimum ($\epsilon\,\Delta_0^2$)")
    ax.set_xticks(ns)
    ax.legend(fontsize=LEGEND_FONT)
    ax.set_title(_title(data, "elastic energy at large $\\gamma$"), fontsize=_FONT)
    return save(fig, out_dir, "elastic_energy_large_gamma")


def fivefold_profile(data: dict, out_dir: Path) -> list[Path]:
    """theta(r) of every filament at the first (largest) gamma, per n."""
    fig = Figure(figsize=(6.0, 4.2))
    ax = fig.subplots()
    for k, (n, t) in enumerate(_seeds(data)):
        ax.plot(
            t["radius_first"],
            np.degrees(t["theta_r_first"]),
            MARKERS[k % len(MARKERS)],
            ms=3,
            mfc="none" if k % 2 else None,
            label=f"n = {n}",
        )
    g = _seeds(data)[0][1]["gamma"][0]
    ax.set_xlabel(r"distance from the centreline $r$ ($\Delta_0$)")
    ax.set_ylabel(r"filament tilt $\theta$ (degrees)")
    ax.legend(fontsize=LEGEND_FONT, ncol=2, markerscale=1.5)
    ax.set_title(_title(data, f"tilt profile at $\\gamma$ = {tidy(g)}"), fontsize=_FONT)
    return save(fig, out_dir, "tilt_profile_first")


def fivefold_surfaces(data: dict, out_dir: Path) -> list[Path]:
    """Equivalent surfaces of the middle layer at the first gamma for up to four seeds, coloured
    by their Gaussian curvature on one shared, symmetric scale."""
    seeds = _seeds(data)
    pick = [seeds[i] for i in np.unique(np.linspace(0, len(seeds) - 1, min(4, len(seeds))).astype(int))]
    fig = Figure(figsize=(3.4 * len(pick) + 0.8, 3.8), layout="constrained")
    vmax = max(np.nanpercentile(np.abs(t["surface_K_first"]), 95) for _, t in pick) or 1.0
    from matplotlib.colors import Normalize

    norm = Normalize(-vmax, vmax)
    for k, (n, t) in enumerate(pick):
        ax = fig.add_subplot(1, len(pick), k + 1, projection="3d")
        X = t["surface_vertices_first"].astype(float)
        K = t["surface_K_first"].astype(float)
        faces = relaxed_faces(X)
        face = np.nanmean(np.where(np.isfinite(K), K, np.nan)[faces], axis=1)
        s = ax.plot_trisurf(
            Triangulation(X[:, 0], X[:, 1], faces),
            X[:, 2],
            cmap="RdBu_r",
            norm=norm,
            linewidth=0.1,
            edgecolor="0.4",
        )
        s.set_array(np.nan_to_num(face))
        ext = np.ptp(X, axis=0)
        ax.set_box_aspect((ext[0], ext[1], max(ext[2], 0.3 * ext[:2].max())))
        ax.set_zticks([])
        ax.set_title(
            f"n = {n}" + ("" if t["attrs"]["surface_converged"] else " (not fully relaxed)"), fontsize=_FONT
        )
    fig.colorbar(s, ax=fig.axes, shrink=0.6, label=r"Gaussian curvature $K$ ($\Delta_0^{-2}$)")
    g = seeds[0][1]["gamma"][0]
    fig.suptitle(
        _title(
            data,
            f"equivalent surfaces of the middle layer (z = L/2, a twist node for odd n) "
            f"at $\\gamma$ = {tidy(g)}",
        ),
        fontsize=_FONT,
    )
    return save(fig, out_dir, "surfaces_first")


def fivefold_gamma_star(data: dict, out_dir: Path) -> list[Path]:
    """gamma*(n) and the fitted gamma_c(n) against the continuum gamma_c(k_n = n pi / L)."""
    from ..theory.continuum import gamma_c

    a = fivefold_analysis(data)
    ns = [n for n in a["seeds"] if n > 0]
    fig = Figure(figsize=(5.6, 4.0))
    ax = fig.subplots()
    gs = [a["gamma_star"][n] for n in ns]
    ax.plot(
        [n for n, g in zip(ns, gs) if g is not None],
        [g for g in gs if g is not None],
        "o",
        label=r"$\gamma^*(n)$: lowest $\gamma$ with n reversals",
    )
    fits = [(n, a["fits"][n]) for n in ns if a["fits"][n]["ok"]]
    above = [(n, f) for n, f in fits if f["gamma_c"] > f["gamma_c_err"]]
    zero = [(n, f) for n, f in fits if f["gamma_c"] <= f["gamma_c_err"]]
    what = r"$\gamma_c^\mathrm{fit}(n)$ (eq. GammaEstFit on the branch, $\gamma \geq \gamma^*$)"
    if above:
        ax.errorbar(
            [n for n, _ in above],
            [f["gamma_c"] for _, f in above],
            [f["gamma_c_err"] for _, f in above],
            fmt="s",
            mfc="none",
            capsize=3,
            label=what,
        )
    if zero:  # 0 within the error: no point on a log axis, its 1-sigma upper bound instead
        ax.plot(
            [n for n, _ in zero],
            [f["gamma_c"] + f["gamma_c_err"] for _, f in zero],
            "v",
            mfc="none",
            ms=8,
            label=what + r": 0 within the error, $1\sigma$ upper bound",
        )
    LR = next(iter(data["tasks"].values()))["attrs"]["length_ratio"]
    nn = np.linspace(0.3, max(ns) + 0.5, 120)
    cont = [gamma_c("torsion", "5", x * np.pi / LR) for x in nn]
    ax.plot(
        nn,
        [np.nan if c is None else c for c in cont],
        "k--",
        lw=1.2,
        label=r"continuum $\gamma_c(k_n = n\pi/L)$, torsional mode",
    )
    ax.set_yscale("log")
    ax.set_xlabel("seed mode n")
    ax.set_ylabel(r"critical fil-vK number")
    ax.set_xticks(ns)
    ax.legend(fontsize=LEGEND_FONT, loc="upper center", bbox_to_anchor=(0.5, -0.16))
    ax.set_title(_title(data, "onset of the n-branches"), fontsize=_FONT)
    return save(fig, out_dir, "gamma_star")


def fivefold(data: dict, out_dir: Path) -> list[Path]:
    return (
        fivefold_tilt(data, out_dir)
        + fivefold_energy(data, out_dir)
        + fivefold_elastic(data, out_dir)
        + fivefold_profile(data, out_dir)
        + fivefold_surfaces(data, out_dir)
        + fivefold_gamma_star(data, out_dir)
    )


def fivefold_l0(data: dict, out_dir: Path) -> list[Path]:
    """<theta>(gamma) of the n = 0 sweep at each l0 with its l0 -> 0 extrapolation (dashed), and
    each l0's relative difference from it."""
    scan = l0_scan(data)
    fig = Figure(figsize=(6.4, 6.4))
    top, bottom = fig.subplots(2, 1, sharex=True, height_ratios=(2, 1))
    for k, l0 in enumerate(scan.l0):
        marker = MARKERS[k % len(MARKERS)]
        top.plot(
            scan.gamma, np.degrees(scan.mean_tilt[k]), marker + "-", ms=3.5, lw=0.8, label=f"$l_0$ = {l0:g}"
        )
        bad = ~scan.converged[k]
        if bad.any():
            top.plot(scan.gamma[bad], np.degrees(scan.mean_tilt[k][bad]), "x", color="red", ms=7)
        bottom.plot(
            scan.gamma, 100 * (scan.mean_tilt[k] / scan.extrapolated - 1), marker + "-", ms=3.5, lw=0.8
        )
    if len(scan.l0) >= 2:
        top.plot(scan.gamma, np.degrees(scan.extrapolated), "k--", lw=1.2, label=r"$l_0 \to 0$ (Richardson)")
    bottom.axhline(0.0, color="k", lw=0.6)
    top.set_xscale("log")
    plain_log(bottom)
    bottom.set_xlabel(r"fil-vK number $\gamma$")
    top.set_ylabel(r"mean tilt $\langle\theta\rangle$ (degrees)")
    bottom.set_ylabel(r"vs $l_0 \to 0$ (%)")
    top.legend(fontsize=LEGEND_FONT, loc="upper left")
    t = next(iter(data["tasks"].values()))["attrs"]
    top.set_title(
        f"$l_0$ dependence: 5-fold, R = {t['R']:g}, L/R = {t['length_ratio']:g}, n = 0 "
        f"({data['attrs']['size']} size), sweep $\\gamma$ down",
        fontsize=_FONT,
    )
    return save(fig, out_dir, "tilt_vs_gamma_l0")


def rigid_lengths(data: dict, out_dir: Path) -> list[Path]:
    """<theta> and <delta theta> against L/R per R (extrapolated to l0 -> 0 where l0 was
    scanned), power-law fits from L/R = 1 up and the predicted exponents -1/3 and -7/3 (dashed,
    through the longest bundle)."""
    from ..analysis.fits import fit_power_law

    scan = rigid_scan(data)
    fig = Figure(figsize=(10, 4.0))
    axes = fig.subplots(1, 2)
    for ax, (key, label) in zip(
        axes, (("mean_tilt", r"$\langle\theta\rangle$"), ("mean_dtheta", r"$\langle\delta\theta\rangle$"))
    ):
        for k, (R, (x, ys, _, _)) in enumerate(scan.items()):
            if not len(x):  # every length two states (the report lists them)
                continue
            y = np.degrees(ys[key])
            # the untilted state (another state, as in the report): open markers, not fitted
            tilted = ~untilted(ys["mean_tilt"])
            (pts,) = ax.plot(x[tilted], y[tilted], MARKERS[k], label=f"R = {R:g}")
            if (~tilted & (y > 0)).any():
                ax.plot(
                    x[~tilted],
                    y[~tilted],
                    MARKERS[k],
                    mfc="none",
                    color=pts.get_color(),
                    label=f"R = {R:g}, untilted (not fitted)",
                )
            fit = (x >= RIGID_FIT_MIN_LR) & tilted & (y > 0)
            xx = np.geomspace(x.min(), x.max(), 100)
            if fit.sum() >= 3:
                law = fit_power_law(x[fit], y[fit])
                xf = np.geomspace(x[fit].min(), x[fit].max(), 100)
                ax.plot(
                    xf,
                    law(xf),
                    "-",
                    color=pts.get_color(),
                    lw=0.8,
                    label=f"fit: exponent {law.exponent:.2f} $\\pm$ {law.exponent_err:.2g}",
                )
            if fit.any():  # through the longest fitted bundle
                last = np.flatnonzero(fit)[-1]
                ax.plot(xx, y[last] * (xx / x[last]) ** RIGID_EXPONENTS[key], "k--", lw=1)
        ax.plot([], [], "k--", label=f"predicted exponent {RIGID_EXPONENTS[key]:.3g}")
        ax.set_xscale("log")
        ax.set_yscale("log")
        plain_log(ax)
        ticks_at(ax.xaxis, np.concatenate([s.length_ratio for s in scan.values()]))
        ax.set_xlabel(r"aspect ratio $L/R$")
        ax.set_ylabel(f"{label} (degrees)")
        ax.legend(fontsize=LEGEND_FONT)
    l0s = sorted({t["attrs"]["l0"] for t in data["tasks"].values()})
    where = "extrapolated to $l_0 \\to 0$" if len(l0s) > 1 else f"$l_0$ = {l0s[0]:g}"
    fig.suptitle(f"rigid 7-fold bundles, {where} ({data['attrs']['size']} size)", fontsize=_FONT)
    return save(fig, out_dir, "rigid_tilt_vs_length_ratio")


def _tilt_arrows(ax, xy: np.ndarray, t: np.ndarray) -> None:
    """In-plane tangent components as arrows (a tilt of 0.5 rad is one Delta0 long)."""
    ax.quiver(xy[:, 0], xy[:, 1], t[:, 0], t[:, 1], angles="xy", scale_units="xy", scale=0.5, width=0.004)


def _rigid_label(t: dict) -> str:
    a = t["attrs"]
    return f"R = {a['R']:g}, L/R = {a['length_ratio']:g}, $l_0$ = {a['l0']:g}"


def rigid_sections(data: dict, out_dir: Path) -> list[Path]:
    """Counter-twist cross-sections (the paper's R = 5, L/R = 1 and 2, or the nearest tasks run):
    middle layer, filaments coloured by K_eff, arrows the in-plane tilt."""
    tasks: list[dict] = []
    R, ratios = RIGID_SECTIONS_AT
    for lr in ratios:
        t = rigid_task(data, R, lr)
        if all(t is not u for u in tasks):
            tasks.append(t)
    fig = Figure(figsize=(4.2 * len(tasks) + 0.8, 4.0), layout="constrained")
    vmax = max(np.nanpercentile(np.abs(t["keff_mid_first"]), 95) for t in tasks) or 1.0
    axes = fig.subplots(1, len(tasks), squeeze=False, sharex=True, sharey=True)[0]
    for ax, t in zip(axes, tasks):
        xy = t["mid_layer_first"]
        ax.scatter(xy[:, 0], xy[:, 1], s=30, facecolors="none", edgecolors="0.7", lw=0.6)  # rim: no K_eff
        sc = ax.scatter(xy[:, 0], xy[:, 1], c=t["keff_mid_first"], cmap="RdBu_r", vmin=-vmax, vmax=vmax, s=30)
        _tilt_arrows(ax, xy, t["tilt_mid_first"])
        ax.set_aspect("equal")
        ax.set_title(_rigid_label(t), fontsize=_FONT)
        ax.set_xlabel(r"$x$ ($\Delta_0$)")
        ax.set_ylabel(r"$y$ ($\Delta_0$)")
        ax.label_outer()
    fig.colorbar(sc, ax=fig.axes, shrink=0.8, label=r"$K_\mathrm{eff}$ ($\Delta_0^{-2}$), middle layer")
    fig.suptitle(
        f"rigid 7-fold bundles, middle layer, arrows: in-plane tilt ({data['attrs']['size']} size)",
        fontsize=_FONT,
    )
    return save(fig, out_dir, "rigid_keff_sections")


def rigid_maps(data: dict, out_dir: Path) -> list[Path]:
    """Double-twist and splay densities of the middle layer (the paper's R = 7, L/R = 1.2, or the
    nearest task run), in the frame whose x axis is the mean tilt (:func:`tilt_frame`)."""
    t = rigid_task(data, *RIGID_MAPS_AT)
    xy, tilt = tilt_frame(t)
    fig = Figure(figsize=(9.6, 4.2), layout="constrained")
    axes = fig.subplots(1, 2, sharex=True, sharey=True)
    for ax, key, label, cmap in (
        (axes[0], "double_twist_mid_first", r"double twist $\partial_x t_y - \partial_y t_x$", "PuOr_r"),
        (axes[1], "splay_mid_first", r"splay $\nabla \cdot t$", "BrBG"),
    ):
        v = np.asarray(t[key], float)
        vmax = np.nanpercentile(np.abs(v), 95) or 1.0
        sc = ax.scatter(xy[:, 0], xy[:, 1], c=v, cmap=cmap, vmin=-vmax, vmax=vmax, s=26)
        _tilt_arrows(ax, xy, tilt - tilt.mean(axis=0))
        ax.set_aspect("equal")
        ax.set_title(label, fontsize=_FONT)
        ax.set_xlabel(r"$x'$ along the mean tilt ($\Delta_0$)")
        ax.set_ylabel(r"$y'$ ($\Delta_0$)")
        ax.label_outer()
        fig.colorbar(sc, ax=ax, shrink=0.8, label=r"$\Delta_0^{-1}$")
    fig.suptitle(
        f"rigid 7-fold, {_rigid_label(t)}, middle layer; arrows: tilt minus its mean "
        f"({data['attrs']['size']} size)",
        fontsize=_FONT,
    )
    return save(fig, out_dir, "rigid_twist_splay_maps")


def _keff_sections(
    tasks: list[dict], labels: list[str], title: str, out_dir: Path, stem: str, minimum: str = "last"
) -> list[Path]:
    """Middle-layer cross-sections of the ``minimum`` ("first" or "last") of ``tasks``: filaments
    coloured by K_eff on one symmetric colour scale."""
    keff, mid = f"keff_mid_{minimum}", f"mid_layer_{minimum}"
    fig = Figure(figsize=(3.6 * len(tasks) + 0.8, 3.6), layout="constrained")
    vmax = max(np.nanpercentile(np.abs(t[keff]), 95) for t in tasks) or 1.0
    axes = fig.subplots(1, len(tasks), squeeze=False, sharex=True, sharey=True)[0]
    for ax, t, label in zip(axes, tasks, labels):
        xy = t[mid]
        sc = ax.scatter(xy[:, 0], xy[:, 1], c=t[keff], cmap="RdBu_r", vmin=-vmax, vmax=vmax, s=14)
        ax.set_aspect("equal")
        ax.set_title(label, fontsize=_FONT)
        ax.set_xlabel(r"$x$ ($\Delta_0$)")
        ax.set_ylabel(r"$y$ ($\Delta_0$)")
        ax.label_outer()
    fig.colorbar(sc, ax=fig.axes, shrink=0.8, label=r"$K_\mathrm{eff}$ ($\Delta_0^{-2}$), middle layer")
    fig.suptitle(title, fontsize=_FONT)
    return save(fig, out_dir, stem)


def _offcentre_title(data: dict, what: str, gamma: float | None = None) -> str:
    t = next(iter(data["tasks"].values()))
    at = f", $\\gamma$ = {tidy(gamma)}" if gamma is not None else ""
    return (
        f"{what}: off-centre 5-fold, R = {t['attrs']['R']:g}, L/R = {t['attrs']['length_ratio']:g}{at} "
        f"({data['attrs']['size']} size)"
    )


def offcentre_curvature(data: dict, out_dir: Path) -> list[Path]:
    """kappa_c R and <theta> against r_d / R, one curve per gamma (the paper: kappa_c
    non-monotone in r_d, growing with gamma)."""
    scan = offcentre_scan(data)
    R = next(iter(data["tasks"].values()))["attrs"]["R"]
    x = scan["r_d"] / R
    fig = Figure(figsize=(6.4, 4.0))
    ax = fig.subplots()
    ax2 = ax.twinx()
    # minima beyond max_run are not resolved by the layers (docs/model.md): off the curves
    kappa = np.where(scan["resolved"], scan["kappa_c"], np.nan)
    for k, g in enumerate(scan["gamma"]):
        ax.plot(x, kappa[k] * R, "o-", color=f"C{k}", ms=5, label=rf"$\kappa_c R$, $\gamma$ = {tidy(g)}")
        tilt = np.where(scan["resolved"][k], scan["mean_tilt"][k], np.nan)
        ax2.plot(x, np.degrees(tilt), "s--", color=f"C{k}", alpha=0.5, ms=4, mfc="none")
    beyond = np.isfinite(scan["kappa_c"]) & ~scan["resolved"]
    if beyond.any():
        ax.plot(
            np.broadcast_to(x, beyond.shape)[beyond],
            scan["kappa_c"][beyond] * R,
            "D",
            color="grey",
            mfc="none",
            ms=7,
            label="stopped beyond max_run (not resolved)",
        )
    bad = np.isfinite(scan["kappa_c"]) & ~scan["converged"] & scan["resolved"]
    if bad.any():
        ax.plot(
            np.broadcast_to(x, bad.shape)[bad],
            scan["kappa_c"][bad] * R,
            "x",
            color="red",
            ms=8,
            label="not converged",
        )
    ax.set_xlabel(r"defect distance from the axis $r_d / R$")
    ax.set_ylabel(r"centreline curvature $\kappa_c R$ (mean over the layers)")
    ax2.set_ylabel(r"mean tilt $\langle\theta\rangle$ (degrees, dashed)")
    ax.legend(fontsize=LEGEND_FONT, loc="upper left")
    ax.set_title(_offcentre_title(data, "centreline curvature"), fontsize=_FONT)
    return save(fig, out_dir, "kappa_c_vs_rd")


def offcentre_centrelines(data: dict, out_dir: Path) -> list[Path]:
    """The centreline (x_c, y_c) against z for each r_d at the last gamma (the lowest start):
    a bent or helical centreline."""
    tasks = [t for t in map(lowest_start, starts_by_rd(data).values()) if t is not None]
    fig = Figure(figsize=(6.4, 5.0), layout="constrained")
    ax_x, ax_y = fig.subplots(2, 1, sharex=True)
    for k, t in enumerate(tasks):
        c = t["centreline_last"]
        z = np.arange(len(c)) * t["attrs"]["l0"]
        kw = dict(lw=1.0, color=f"C{k % 10}", label=f"$r_d$ = {t['attrs']['r_d']:g}")
        ax_x.plot(z, c[:, 0] - c[:, 0].mean(), **kw)
        ax_y.plot(z, c[:, 1] - c[:, 1].mean(), **kw)
    ax_x.set_ylabel(r"$x_c - \bar x_c$ ($\Delta_0$)")
    ax_y.set_ylabel(r"$y_c - \bar y_c$ ($\Delta_0$)")
    ax_y.set_xlabel(r"height $z$ ($\Delta_0$)")
    ax_y.legend(fontsize=LEGEND_FONT, ncol=5, loc="upper center", bbox_to_anchor=(0.5, -0.3))
    last = max((t["gamma"] for t in tasks), key=len)[-1]
    fig.suptitle(_offcentre_title(data, "centreline", last), fontsize=_FONT)
    return save(fig, out_dir, "centrelines")


def offcentre(data: dict, out_dir: Path) -> list[Path]:
    tasks = [t for t in (lowest_start(s, 0) for s in starts_by_rd(data).values()) if t is not None]
    pick = [tasks[0], tasks[len(tasks) // 2], tasks[-1]] if len(tasks) >= 3 else tasks
    return (
        offcentre_curvature(data, out_dir)
        + offcentre_centrelines(data, out_dir)
        + _keff_sections(
            pick,
            [f"$r_d$ = {t['attrs']['r_d']:g}" for t in pick],
            _offcentre_title(data, "K_eff", tasks[0]["gamma"][0]),
            out_dir,
            "keff_sections",
            minimum="first",
        )
    )


def _sevenfold_title(data: dict, what: str) -> str:
    t = next(iter(data["tasks"].values()))["attrs"]
    return (
        f"{what}: 7-fold, R = {t['R']:g}, $l_0$ = {t['l0']:g} ({data['attrs']['size']} size), "
        "sweep $\\gamma$ up"
    )


def sevenfold_dtheta(data: dict, out_dir: Path) -> list[Path]:
    """<delta theta>(gamma) per L/R, each length's threshold (steepest rise, on the resolved
    steps) marked, the steps from the first beyond max_run grey, the paper's 2,000 (finite
    bundles) and 1,500 (L -> infinity) dashed."""
    br = sevenfold_branches(data)
    fig = Figure(figsize=(6.4, 4.4))
    ax = fig.subplots()
    beyond_label: str | None = "beyond max_run (not resolved)"
    for k, (lr, b) in enumerate(br["branches"].items()):
        n = b["resolved"]
        (line,) = ax.plot(
            b["gamma"][:n],
            np.degrees(b["mean_dtheta"][:n]),
            MARKERS[k % len(MARKERS)] + "-",
            ms=3.5,
            lw=0.8,
            label=f"L/R = {lr:g}",
        )
        if n < len(b["gamma"]):
            tail = slice(max(n - 1, 0), None)  # from the last resolved step on
            ax.plot(
                b["gamma"][tail],
                np.degrees(b["mean_dtheta"][tail]),
                MARKERS[k % len(MARKERS)] + ":",
                color="grey",
                ms=3.5,
                lw=0.8,
                mfc="none",
                label=beyond_label,
            )
            beyond_label = None  # one legend entry
        if b["threshold"] is not None:
            ax.axvline(b["threshold"], color=line.get_color(), lw=0.8, ls=":")
    for key, style in (("finite", "k--"), ("infinite", "k-.")):
        g = PAPER_SEVENFOLD_THRESHOLD[key]
        ax.axvline(
            g,
            color="k",
            ls=style[1:],
            lw=1.0,
            label=f"paper: {tidy(g)} ({'L/R <= 17.6' if key == 'finite' else 'L -> inf'})",
        )
    inf = br["threshold_infinite"]
    if inf is not None and inf > 0:  # (a linear extrapolation in R/L can come out negative)
        ax.axvline(inf, color="0.4", ls="-", lw=2, alpha=0.5, label=f"ours, L -> inf: {tidy(inf)}")
    ax.set_xscale("log")
    plain_log(ax)
    ax.set_xlabel(r"fil-vK number $\gamma$")
    ax.set_ylabel(r"$\langle\delta\theta\rangle$ (degrees)")
    ax.legend(fontsize=LEGEND_FONT, loc="upper left")
    ax.set_title(_sevenfold_title(data, "tilt about the centreline"), fontsize=_FONT)
    return save(fig, out_dir, "dtheta_vs_gamma")


def sevenfold_render(data: dict, out_dir: Path, trim: float = 0.1) -> list[Path]:
    """3D rendering of the longest bundle's last minimum, the ends (a fraction ``trim`` of the
    length at each end) trimmed, filaments coloured by their distance from the axis."""
    t = max(data["tasks"].values(), key=lambda t: t["attrs"]["length_ratio"])
    pos = t["positions_last"]  # (N_f, layers / stride, 2)
    stride = (t["attrs"]["n_layers"] - 1) / max(pos.shape[1] - 1, 1)
    z = np.arange(pos.shape[1]) * stride * t["attrs"]["l0"]
    keep = (z >= trim * z[-1]) & (z <= (1 - trim) * z[-1])
    r0 = np.hypot(*(pos[:, pos.shape[1] // 2] - pos[:, pos.shape[1] // 2].mean(axis=0)).T)
    fig = Figure(figsize=(4.2, 6.4), layout="constrained")
    ax = fig.add_subplot(projection="3d")
    from matplotlib import colormaps

    cmap = colormaps["viridis"]
    for i in range(pos.shape[0]):
        ax.plot(pos[i, keep, 0], pos[i, keep, 1], z[keep], lw=0.5, color=cmap(r0[i] / r0.max()))
    ax.set_box_aspect((1, 1, min(4.0, (z[keep][-1] - z[keep][0]) / (2 * t["attrs"]["R"]))))
    ax.set_xlabel(r"$x$ ($\Delta_0$)")
    ax.set_ylabel(r"$y$ ($\Delta_0$)")
    ax.set_zlabel(r"$z$ ($\Delta_0$)")
    ax.set_title(
        _sevenfold_title(data, "longest bundle") + f"\nL/R = {t['attrs']['length_ratio']:g}, "
        f"$\\gamma$ = {tidy(t['gamma'][-1])}, ends trimmed by {trim:.0%}; colour: distance from the axis",
        fontsize=_FONT,
    )
    return save(fig, out_dir, "render_longest")


def sevenfold(data: dict, out_dir: Path) -> list[Path]:
    tasks = sorted(data["tasks"].values(), key=lambda t: t["attrs"]["length_ratio"])
    return (
        sevenfold_dtheta(data, out_dir)
        + _keff_sections(
            tasks,
            [f"L/R = {t['attrs']['length_ratio']:g}, $\\gamma$ = {tidy(t['gamma'][-1])}" for t in tasks],
            _sevenfold_title(data, "K_eff at the last step"),
            out_dir,
            "keff_sections",
        )
        + sevenfold_render(data, out_dir)
    )


def continuum(_data, out_dir: Path) -> list[Path]:
    from ..plots import plot_stability_map
    from ..theory.continuum import stability_curve

    curves = [stability_curve(m, d, points=60) for m in ("splay", "torsion") for d in ("5", "7")]
    return plot_stability_map(curves, out_dir / "stability_map.png")


#: the panels of each figure: (compact data, or None for the theory figures; directory) -> files
PANELS: dict[str, Callable[..., list[Path]]] = {
    "fivefold": fivefold,
    "fivefold-l0": fivefold_l0,
    "sevenfold-rigid": lambda d, o: rigid_lengths(d, o) + rigid_sections(d, o) + rigid_maps(d, o),
    "sevenfold": sevenfold,
    "offcentre": offcentre,
    "continuum": continuum,
}
