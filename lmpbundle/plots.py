"""Figures of a run directory (PNG and PDF), drawn from ``results.h5``."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .storage import read_results  # noqa: E402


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
    fig, (ax_e, ax_t) = plt.subplots(1, 2, figsize=(10, 4))
    for name, t in results["tasks"].items():
        if len(t["gamma"]) == 0:
            continue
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


def plot_run(run_dir: str | Path, out_dir: str | Path | None = None) -> list[Path]:
    """Every figure of a run directory; returns the files written."""
    run_dir = Path(run_dir)
    out_dir = Path(out_dir) if out_dir is not None else run_dir / "figures"
    results = read_results(run_dir)
    return plot_energy_tilt(results, out_dir)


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
