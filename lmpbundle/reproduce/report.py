"""``lmpbundle reproduce``: the paper's figures recomputed end to end, compared claim by claim.

For each figure: its protocol is run and reduced to compact data (:mod:`lmpbundle.reproduce.run`),
the panels are drawn from that file (:mod:`lmpbundle.reproduce.figures`) and each claim of the
paper becomes one row of the report (the quantities compared: :mod:`lmpbundle.reproduce.quantities`):
the paper's statement | our number | size and protocol | verdict. ``--from-results`` redraws
panels and report from compact data files alone, without running anything.

Output directory ``OUT``::

    OUT/reproduction.md                 the report (generated)
    OUT/reproduction/comparison.json    its rows, machine-readable
    OUT/reproduction/data/<figure>-<size>.h5       compact data
    OUT/reproduction/figures/<figure>-<size>/*.{png,pdf}
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import asdict, dataclass
from datetime import date
from pathlib import Path

import jinja2
import numpy as np

from .. import __version__
from ..analysis.fits import fit_power_law
from ..errors import InputError, require
from ..lammps.environment import templates_directory
from ..minimize.settings import Minimizer
from ..theory.continuum import gamma_c as continuum_gamma_c
from .figures import PANELS
from .quantities import (
    L0_TILT_RTOL,
    PAPER_N0_TILT,
    PAPER_SEVENFOLD_THRESHOLD,
    RIGID_EXPONENTS,
    RIGID_FIT_MIN_LR,
    RIGID_MAPS_AT,
    RIGID_TILTED_DEG,
    RTOL_DISTINCT,
    RTOL_ENERGY,
    by_seed,
    counter_twist_domains,
    fivefold_analysis,
    interior_maximum,
    l0_scan,
    offcentre_scan,
    resolved,
    rigid_scan,
    rigid_task,
    sevenfold_branches,
    untilted,
)
from .run import FIGURES, SIZES, compact_run, read_compact, run_directory, run_figure


@dataclass(frozen=True)
class Claim:
    """One row of the report."""

    figure: str
    paper: str  # the paper's statement or number
    ours: str  # lmpbundle's number, with its uncertainty
    protocol: str  # size and protocol used
    verdict: str  # "agrees", "differs", "reported" (no paper number to compare), "not run"
    why: str = ""  # the cause where it differs, or how the number was read


# ---- claims -----------------------------------------------------------------------------------


def _size_text(data: dict, t: dict) -> str:
    """The size of a run, "<size>: R = .. (N filaments), ", ``t`` a task's attributes."""
    return f"{data['attrs']['size']}: R = {t['R']:g} ({t['n_filaments']} filaments), "


def _done_text(data: dict) -> str:
    """For an unfinished campaign "; N of M minima computed so far", else empty."""
    planned, computed = data["attrs"]["minima_planned"], data["attrs"]["minima_computed"]
    return "" if computed == planned else f"; {computed} of {planned} minima computed so far"


def _tolerance_text(data: dict) -> str:
    """The energy tolerance the run's minimisations stopped on (docs/minimizers.md) and the
    sweep's saddle check (docs/model.md), if it had one: "; etol X[, saddle check kick K]"."""
    cfg = tomllib.loads(data["attrs"]["config_toml"])
    etol = cfg.get("minimizer", {}).get("etol", Minimizer().etol)
    kick = cfg.get("protocol", {}).get("kick", 0.0)
    return f"; etol {etol:g}" + (f", saddle check kick {kick:g}" if kick else "")


def _protocol_text(data: dict) -> str:
    """Size and protocol of a run of one bundle and several seeds (the 5-fold sweeps)."""
    t = next(iter(data["tasks"].values()))["attrs"]
    cfg = tomllib.loads(data["attrs"]["config_toml"])
    seeds = cfg.get("protocol", {}).get("seeds", [0])
    return (
        _size_text(data, t) + f"L/R = {t['length_ratio']:g}, l0 = {t['l0']:g}, "
        f"seeds n = {', '.join(map(str, seeds))}, rim seed tilt A = {t['amplitude']:g}"
        f"{_tolerance_text(data)}{_done_text(data)}"
    )


def _fmt_fit(fit: dict) -> str:
    if not fit["ok"]:
        return f"no fit ({fit['reason']})"
    return (
        f"theta0 = {np.degrees(fit['theta0']):.2f} +- {np.degrees(fit['theta0_err']):.2f} deg, "
        f"zeta = {fit['zeta']:.3g} +- {fit['zeta_err']:.2g}, "
        f"gamma_c = {fit['gamma_c']:.3g} +- {fit['gamma_c_err']:.2g}"
    )


def fivefold_claims(data: dict) -> list[Claim]:
    seeds = by_seed(data)
    a = fivefold_analysis(data)
    proto = _protocol_text(data)
    rows = []
    if 0 in seeds:
        rev = np.asarray(seeds[0]["reversals"])
        bad = np.flatnonzero(rev != 0)
        rows.append(
            Claim(
                "fivefold",
                "n = 0 produces a homogeneously twisted bundle (no reversal of twist handedness)",
                f"{len(rev) - len(bad)} of {len(rev)} minima of the n = 0 branch have 0 reversals"
                + (
                    f"; reversals at gamma = {', '.join(f'{g:.3g}' for g in seeds[0]['gamma'][bad][:6])}"
                    if len(bad)
                    else ""
                ),
                proto,
                "agrees" if not len(bad) else "differs",
                "" if not len(bad) else "the seed relaxes into a wrinkled state at those gamma",
            )
        )
        low = a["n0_lowest"]
        others = [n for n in a["seeds"] if n != 0]
        rows.append(
            Claim(
                "fivefold",
                "n = 0 is the lowest energy state for all tested values of gamma",
                f"n = 0 lowest (relative tolerance {RTOL_ENERGY:g}) at {int(low.sum())} of {len(low)} "
                f"gamma values against n = {', '.join(map(str, others))}",
                proto,
                "agrees" if low.all() else "differs",
                "" if low.all() else "at " + ", ".join(f"{g:.3g}" for g in a["gamma"][~low][:6]),
            )
        )
        fit = a["fits"][0]
        p = PAPER_N0_TILT
        if fit["ok"]:
            pulls = [
                (np.degrees(fit["theta0"]) - p["theta0_deg"]) / max(np.degrees(fit["theta0_err"]), 1e-12),
                (fit["zeta"] - p["zeta"]) / max(fit["zeta_err"], 1e-12),
            ]
            rel = [abs(np.degrees(fit["theta0"]) / p["theta0_deg"] - 1), abs(fit["zeta"] / p["zeta"] - 1)]
            agree = all(r < 0.1 for r in rel)
            why = (
                f"theta0 differs from the paper's by {rel[0]:.1%} ({pulls[0]:+.1f} sigma), "
                f"zeta by {rel[1]:.1%} ({pulls[1]:+.1f} sigma); verdict: both within 10 %. "
                "zeta is in units of gamma, and the cohesion as implemented has Y R^2 / K = gamma / 2 "
                "(docs/model.md, 'The factor 2'): "
                f"zeta / 2 = {fit['zeta'] / 2:.3g} in the continuum's units"
            )
        else:
            agree, why = False, "the fit failed"
        rows.append(
            Claim(
                "fivefold",
                "n = 0: <theta>(gamma) = theta0 / sqrt(1 + zeta / (gamma - gamma_c)) with "
                "theta0 = 22.1 deg, zeta = 32/3, gamma_c = 0 (eq. GammaEstFit, from the continuum theory)",
                _fmt_fit(fit),
                proto,
                "agrees" if agree else "differs",
                why,
            )
        )
    keeps = {n: (len(t["reversals"]) and int(t["reversals"][0]) == n) for n, t in seeds.items()}
    rows.append(
        Claim(
            "fivefold",
            "a seed with n reversals relaxes at large gamma into a branch with n reversals",
            ", ".join(
                f"n = {n}: {int(t['reversals'][0]) if len(t['reversals']) else '-'}"
                for n, t in sorted(seeds.items())
            )
            + " reversals at the first gamma",
            proto,
            "agrees" if all(keeps.values()) else "differs",
        )
    )
    gs = {n: g for n, g in a["gamma_star"].items() if n > 0 and g is not None}
    if len(gs) >= 2:
        ns = sorted(gs)
        mono = all(gs[b] >= gs[a_] for a_, b in zip(ns, ns[1:]))
        rows.append(
            Claim(
                "fivefold",
                "gamma*(n), the lowest gamma at which the n-branch keeps its n reversals, grows with n",
                "; ".join(
                    f"n = {n}: gamma* = {gs[n]:.3g}"
                    + (
                        f", gamma_c^fit = {a['fits'][n]['gamma_c']:.3g} +- {a['fits'][n]['gamma_c_err']:.2g}"
                        if a["fits"][n]["ok"]
                        else ", no gamma_c^fit"
                    )
                    for n in ns
                ),
                proto,
                "agrees" if mono else "differs",
                "gamma* is read on the sweep's gamma grid (resolution one step); gamma_c^fit: eq. "
                "GammaEstFit on the branch's own steps (gamma >= gamma*)",
            )
        )
        ratio = [gs[n] / a["continuum_gamma_c"][n] for n in ns if a["continuum_gamma_c"][n]]
        close = all(0.5 <= r <= 2 for r in ratio)
        rows.append(
            Claim(
                "fivefold",
                "gamma*(n) is close to the continuum gamma_c(k_n = n pi / L) of the torsional mode",
                "; ".join(
                    f"n = {n}: gamma* / gamma_c = {gs[n]:.3g} / {a['continuum_gamma_c'][n]:.3g}" for n in ns
                ),
                proto,
                "agrees" if close else "differs",
                "verdict: within a factor 2; the continuum is an infinite bundle in Y R^2 / K "
                "(= gamma / 2 for the implemented cohesion), the n-branch loses its reversals where it "
                "jumps to a lower branch",
            )
        )
    meta = {n: t["attrs"]["metastable_steps"] for n, t in seeds.items() if t["attrs"]["metastable_steps"]}
    rows.append(
        Claim(
            "fivefold",
            "(check, not a claim of the paper) which steps are metastable: the next step's "
            "configuration is lower at their B (E_total of a branch of minima cannot fall as B grows)",
            "no metastable steps"
            if not meta
            else "; ".join(f"n = {n}: steps {', '.join(map(str, v))}" for n, v in sorted(meta.items())),
            proto,
            "agrees" if not meta else "differs",
            ""
            if not meta
            else "the flagged steps were metastable: the next step found a lower state at "
            "their B (a branch that leaves its n reversals for a lower branch)",
        )
    )
    nonconv = {f"n = {n}": t for n, t in sorted(seeds.items())}
    return rows + _convergence_row("fivefold", data, proto, nonconv)


def _window_trend(x: np.ndarray, y: np.ndarray) -> str:
    """The power-law exponent fitted from L/R = 2, 3, ... on (at least four points each): whether
    it moves towards the predicted one as the window moves to longer bundles."""
    fits = []
    for lo in x[x >= 2][:-3]:
        law = fit_power_law(x[x >= lo], y[x >= lo])
        fits.append(f">= {lo:g}: {law.exponent:.3f} +- {law.exponent_err:.2g}")
    return "; the exponent fitted from L/R " + ", ".join(fits) if fits else ""


def _mixed_text(mixed: dict) -> str:
    """The (R, L/R) left out of a rigid scan because its lowest states differ in kind between
    l0 values (rigid_scan's ``mixed``), with the mean tilt at each l0."""
    if not mixed:
        return ""
    return (
        "; left out, tilted at one of the two smallest l0 and untilted at the other (two states, "
        "not extrapolated to l0 -> 0): "
        + ", ".join(
            f"L/R = {lr:g} ("
            + ", ".join(f"{np.degrees(v):.1f} deg at l0 = {l0:g}" for l0, v in by_l0.items())
            + ")"
            for lr, by_l0 in sorted(mixed.items())
        )
    )


def _coarser_text(coarser: dict) -> str:
    """The (R, L/R) of an unfinished l0 scan extrapolated from other l0 than the run's two
    smallest (rigid_scan's ``coarser``)."""
    if not coarser:
        return ""
    return "; not done yet at every l0, extrapolated at " + ", ".join(
        f"L/R = {lr:g} from l0 = {a:g} and {b:g}" for lr, (a, b) in sorted(coarser.items())
    )


def _l0_text(l0s: list) -> str:
    """How a run's l0 values (ascending) enter its numbers: extrapolated to l0 -> 0 from the two
    smallest (:func:`lmpbundle.workflow.protocols.richardson`), or the one l0."""
    if len(l0s) == 1:
        return f"l0 = {l0s[0]:g}, not extrapolated to l0 -> 0"
    return f"l0 = {', '.join(f'{v:g}' for v in l0s)} extrapolated to l0 -> 0 (Richardson" + (
        f", from l0 = {l0s[0]:g} and {l0s[1]:g})" if len(l0s) > 2 else ")"
    )


def rigid_claims(data: dict) -> list[Claim]:
    tasks = list(data["tasks"].values())
    l0s = sorted({t["attrs"]["l0"] for t in tasks})
    how = _l0_text(l0s)
    rows = []
    for R, (x, ys, mixed, coarser) in rigid_scan(data).items():
        n_f = next(t["attrs"]["n_filaments"] for t in tasks if t["attrs"]["R"] == R)
        scanned = ", ".join(
            f"{v:g}" for v in sorted({t["attrs"]["length_ratio"] for t in tasks if t["attrs"]["R"] == R})
        )
        proto = (
            f"{data['attrs']['size']}: R = {R:g} ({n_f} filaments), L/R = {scanned}, "
            f"{how}{_coarser_text(coarser)}; counter-twist, uniform-tilt and random starts, kicked, "
            "no overlapping lines"
            f"{_tolerance_text(data)}{_done_text(data)}"
        )
        tilt_claim = (
            "the rigid 7-fold bundle tilts (mean tilt near 20 deg at L/R ~ 1) and the tilt falls with L/R"
        )
        claims = [
            (key, f"{label} ~ (L/R)^({RIGID_EXPONENTS[key]:.3g}) for long bundles")
            for key, label in (("mean_tilt", "<theta>"), ("mean_dtheta", "<delta theta>"))
        ]
        if not len(x):  # no length with one state at the two smallest l0
            none = "no L/R extrapolated" + _mixed_text(mixed)
            for paper in [c for _, c in claims] + [tilt_claim]:
                rows.append(Claim("sevenfold-rigid", paper, none, proto, "differs", "two states at each L/R"))
            continue
        flat = untilted(ys["mean_tilt"])
        flat_lr = ", ".join(f"{v:g}" for v in x[flat])
        fit = (x >= RIGID_FIT_MIN_LR) & ~flat
        left_out = (
            f"; left out, untilted (< {RIGID_TILTED_DEG:g} deg: another state): L/R = {flat_lr}"
            if flat.any()
            else ""
        ) + _mixed_text(mixed)
        for key, paper in claims:
            try:
                law = fit_power_law(x[fit], np.degrees(ys[key][fit]))
                ours = (
                    f"exponent {law.exponent:.3f} +- {law.exponent_err:.2g} (L/R >= {RIGID_FIT_MIN_LR:g}"
                    f"{left_out})"
                )
                agree = abs(law.exponent - RIGID_EXPONENTS[key]) <= max(3 * law.exponent_err, 0.1)
            except InputError as exc:
                ours, agree = f"no fit ({exc})", False
            # the prediction is asymptotic in L/R: the local exponent of the longest bundles says
            # whether the scan reaches that regime
            xs, vs = x[fit], ys[key][fit]
            local = (
                f"; local exponent between the two longest L/R ({xs[-2]:g}, {xs[-1]:g}): "
                f"{np.log(vs[-1] / vs[-2]) / np.log(xs[-1] / xs[-2]):.2f}"
                if len(xs) >= 2 and np.all(vs[-2:] > 0)
                else ""
            )
            local += _window_trend(x[fit], np.degrees(ys[key][fit]))
            rows.append(
                Claim(
                    "sevenfold-rigid",
                    paper,
                    ours,
                    proto,
                    "agrees" if agree else "differs",
                    ("" if agree else "within 3 sigma or 0.1 of the predicted exponent: no") + local,
                )
            )
        y = ys["mean_tilt"]
        # the tilted state's tilt falls (a drop into the untilted state is another state)
        tilts, falls = y[0] > np.radians(5), np.all(np.diff(y[fit]) <= 0)
        peak = int(np.argmax(y))
        why = [] if tilts else [f"untilted at L/R = {x[0]:g}"]
        near_one = int(np.argmin(np.abs(np.log(x))))
        at_l0 = "; ".join(
            f"at l0 = {t['attrs']['l0']:g}: {np.degrees(t['mean_tilt'][-1]):.1f} deg"
            for t in sorted(
                (t for t in tasks if t["attrs"]["R"] == R and t["attrs"]["length_ratio"] == x[near_one]),
                key=lambda t: -t["attrs"]["l0"],
            )
        )
        why.append(
            f"at L/R = {x[near_one]:g}: {np.degrees(y[near_one]):.1f} deg (the paper: near 20"
            + (f"; {at_l0})" if len(l0s) > 1 else ")")
        )
        if flat.any():
            why.append(f"untilted (another state, left out of the fits) at L/R = {flat_lr}")
        if mixed:
            why.append(_mixed_text(mixed).removeprefix("; "))
        if not falls:
            beyond = fit & (x >= x[peak])
            xb, yb = x[beyond], y[beyond]
            rise = np.flatnonzero(np.diff(yb) > 0)
            after = (
                "falls beyond"
                if not len(rise)
                else f"falls beyond to {np.degrees(yb[rise[0]]):.2f} deg at L/R = {xb[rise[0]]:g}, then "
                f"{np.degrees(yb[rise[0] + 1]):.2f} deg at L/R = {xb[rise[0] + 1]:g}"
            )
            why.append(
                f"the tilt rises from L/R = {RIGID_FIT_MIN_LR:g} to {np.degrees(y[peak]):.2f} deg "
                f"at L/R = {x[peak]:g}, and {after}"
            )
        if fit.any():
            longest = np.flatnonzero(fit)[-1]
            why.append(
                f"at L/R = {x[longest]:g} the bundle's lean (its centreline's tilt) is "
                f"{np.degrees(ys['centreline_tilt'][longest]):.2f} deg of the "
                f"{np.degrees(y[longest]):.2f} deg, "
                f"<delta theta> {np.degrees(ys['mean_dtheta'][longest]):.2f} deg: a uniform lean is free in "
                "the bulk, and the ends and the counter-twist set it (docs/model.md, 'The lean of a "
                "rigid bundle')"
            )
        rows.append(
            Claim(
                "sevenfold-rigid",
                tilt_claim,
                ", ".join(f"L/R = {v:g}: {np.degrees(w):.2f} deg" for v, w in zip(x, y)),
                proto,
                "agrees" if tilts and falls else "differs",
                "; ".join(why),
            )
        )
    rows.append(_domains_claim(data))
    return rows


def _domains_claim(data: dict) -> Claim:
    """The counter-twist state: double twist of opposite signs on either side of the mean tilt."""
    t = rigid_task(data, *RIGID_MAPS_AT)
    d = counter_twist_domains(t)
    a = t["attrs"]
    opposite = d["double_twist_upper"] * d["double_twist_lower"] < 0
    return Claim(
        "sevenfold-rigid",
        "beside the mean tilt, two double-twist domains of opposite handedness (counter-twist; "
        "maps at R = 7, L/R = 1.2)",
        f"mean double twist {d['double_twist_upper']:+.3g} (y' > 0) and {d['double_twist_lower']:+.3g} "
        f"(y' < 0) 1/Delta0; mean splay {d['splay_ahead']:+.3g} ahead, {d['splay_behind']:+.3g} behind "
        "(x' along the mean tilt, middle layer)",
        f"{data['attrs']['size']}: R = {a['R']:g}, L/R = {a['length_ratio']:g}, l0 = {a['l0']:g} "
        f"(the task nearest the paper's){_tolerance_text(data)}",
        "agrees" if opposite else "differs",
        "" if opposite else "the double twist has the same sign on both sides of the mean tilt",
    )


def _scan_text(data: dict, key: str, label: str) -> str:
    """Size and protocol of a run that scans ``key`` (a task attribute) across its tasks."""
    tasks = list(data["tasks"].values())
    t = tasks[0]["attrs"]
    cfg = tomllib.loads(data["attrs"]["config_toml"])
    gam = cfg["protocol"]["gamma"]
    if "values" in gam and len(gam["values"]) > 6:
        v = np.asarray(gam["values"], dtype=float)
        ratio = np.exp(np.abs(np.diff(np.log(v))))
        path = (
            f"gamma {v[0]:g} -> {v[-1]:g} in {len(v) - 1} steps of a factor {ratio.min():.3g} to "
            f"{ratio.max():.3g} (listed values)"
        )
    elif "values" in gam:
        path = "gamma = " + ", ".join(f"{v:g}" for v in gam["values"])
    else:
        path = (
            f"gamma {gam['start']:g} -> {gam['stop']:g} in {gam['steps']} {gam.get('spacing', 'log')} steps"
        )
    fixed = {"length_ratio": f"L/R = {t['length_ratio']:g}, ", "r_d": ""}
    starts = sorted({x["attrs"]["amplitude"] for x in tasks}, reverse=True)
    amplitudes = ", ".join(f"{a:g}" for a in starts)
    amplitudes += " (one start each, the lowest kept)" if len(starts) > 1 else ""
    return (
        _size_text(data, t)
        + "".join(v for k, v in fixed.items() if k != key)
        + f"l0 = {t['l0']:g}, {label} = "
        + ", ".join(f"{v:g}" for v in sorted({x["attrs"][key] for x in tasks}))
        + f"; {path}, seed n = 0, rim seed tilt A = {amplitudes}"
        f"{_tolerance_text(data)}{_done_text(data)}"
    )


def _convergence_row(figure: str, data: dict, proto: str, tasks: dict | None = None) -> list[Claim]:
    """The minima that did not converge, per task (``tasks``: label -> task, default every task
    by name), and how many of them lie beyond the run's ``max_run``; "agrees" when every one
    converged."""
    tasks = tasks if tasks is not None else dict(sorted(data["tasks"].items()))
    bad, any_far, total = {}, False, 0
    for label, t in tasks.items():
        n = int((~t["converged"].astype(bool)).sum())
        far = int((~resolved(data, t)).sum())
        total += len(t["converged"])
        if n:
            bad[label] = f"{n} not converged" + (f" ({far} beyond max_run)" if far else "")
            any_far = any_far or far > 0
    if not bad:
        return [
            Claim(
                figure,
                "(check) every minimisation converged",
                f"{total} of {total} minima converged",
                proto,
                "agrees",
                "stop criteria in the compact data",
            )
        ]
    limit = data["attrs"].get("max_run_limit")
    return [
        Claim(
            figure,
            "(check) every minimisation converged",
            ", ".join(f"{label}: {text}" for label, text in bad.items()),
            proto,
            "differs",
            "see the stop criteria in the compact data"
            + (
                f"; beyond max_run: a segment runs more than {limit:g} Delta0 in-plane over one layer, "
                'which the layers do not resolve (docs/model.md, "Resolution")'
                if limit is not None and any_far
                else ""
            ),
        )
    ]


def l0_claims(data: dict) -> list[Claim]:
    """How far the paper's l0 = 0.2 is from l0 -> 0 for the flexible 5-fold n = 0 sweep."""
    scan = l0_scan(data)
    t = next(iter(data["tasks"].values()))["attrs"]
    proto = (
        _size_text(data, t) + f"L/R = {t['length_ratio']:g}, {_l0_text(list(scan.l0))}, seed n = 0, "
        f"rim seed tilt A = {t['amplitude']:g}, sweep gamma down{_tolerance_text(data)}{_done_text(data)}"
    )
    paper_l0 = 0.2
    rows = []
    if paper_l0 in scan.l0 and len(scan.l0) >= 2:
        at = scan.mean_tilt[list(scan.l0).index(paper_l0)]
        rel = np.abs(at - scan.extrapolated) / np.abs(scan.extrapolated)
        ok_steps = scan.converged.all(axis=0)  # a step enters where every l0 converged
        rel = np.where(ok_steps, rel, 0.0)
        worst = int(np.argmax(rel))
        shown = sorted({0, len(scan.gamma) // 2, len(scan.gamma) - 1, worst})
        ours = (
            f"largest |<theta>(l0 = 0.2) / <theta>(l0 -> 0) - 1| = {rel[worst]:.2%} "
            f"at gamma = {scan.gamma[worst]:.3g}"
            + (
                f" ({int((~ok_steps).sum())} gamma left out: not converged at every l0)"
                if not ok_steps.all()
                else ""
            )
            + "; "
            + "; ".join(
                f"gamma = {scan.gamma[k]:.3g}: "
                + ", ".join(f"{np.degrees(scan.mean_tilt[i, k]):.2f}" for i in range(len(scan.l0)))
                + f" deg at l0 = {', '.join(f'{v:g}' for v in scan.l0)} "
                f"-> {np.degrees(scan.extrapolated[k]):.2f} deg"
                for k in shown
            )
        )
        ok = bool(ok_steps.any() and rel.max() <= L0_TILT_RTOL)
        rows.append(
            Claim(
                "fivefold-l0",
                "(check, not a claim of the paper) the paper's l0 = 0.2 resolves the flexible 5-fold "
                f"bundle: its n = 0 <theta> within {L0_TILT_RTOL:.0%} of the l0 -> 0 value at every gamma "
                "(the rigid limit's tilt depends on l0 at first order: docs/model.md, 'Rigid filaments')",
                ours,
                proto,
                "agrees" if ok else "differs",
                "the l0 -> 0 value assumes an error linear in l0; the n = 0 tilt fit (fivefold rows) "
                + ("stands at l0 = 0.2" if ok else "carries this l0 error"),
            )
        )
    rows += _convergence_row("fivefold-l0", data, proto)
    return rows


def offcentre_claims(data: dict) -> list[Claim]:
    scan = offcentre_scan(data)
    proto = _scan_text(data, "r_d", "r_d")
    R = next(iter(data["tasks"].values()))["attrs"]["R"]
    r_d, gamma = scan["r_d"], scan["gamma"]
    # minima beyond max_run are left out: the layers do not resolve them (docs/model.md)
    kappa = np.where(scan["resolved"], scan["kappa_c"] * R, np.nan)
    beyond = np.isfinite(scan["kappa_c"]) & ~scan["resolved"]
    far = [
        f"gamma = {g:g}: r_d = {', '.join(f'{r:g}' for r in r_d[beyond[k]])}"
        for k, g in enumerate(gamma)
        if beyond[k].any()
    ]
    left_out = (
        "; left out, beyond max_run (a segment runs more than "
        f"{data['attrs']['max_run_limit']:g} Delta0 over one layer): " + "; ".join(far)
        if far
        else ""
    )
    ok0 = np.isfinite(kappa[0])
    peak = interior_maximum(r_d[ok0], kappa[0][ok0]) if ok0.sum() >= 3 else None
    values = ", ".join(f"r_d = {r:g}: {k:.3g}" for r, k in zip(r_d[ok0], kappa[0][ok0]))
    rows = [
        Claim(
            "offcentre",
            "the centreline curvature kappa_c of an off-centre 5-fold bundle is non-monotone in the "
            "defect's distance r_d from the axis (R = 10, gamma = 1,580)",
            f"kappa_c R at gamma = {gamma[0]:g}: {values}; "
            + (f"largest at r_d = {peak:g}" if peak is not None else "largest at an end of the scan"),
            proto,
            "agrees" if peak is not None else "differs",
            "non-monotone = the largest kappa_c strictly inside the r_d scan" + left_out,
        )
    ]
    # growth with gamma: off the axis (on it the centreline stays straight by symmetry), where
    # both gammas have a minimum
    both = (r_d > 0) & np.isfinite(kappa[0]) & np.isfinite(kappa[-1])
    if len(gamma) < 2 or not both.any():
        rows.append(
            Claim(
                "offcentre", "kappa_c grows with gamma", "-", proto, "not run", "no second gamma computed yet"
            )
        )
    else:
        grows = kappa[-1][both] > kappa[0][both]
        pairs = ", ".join(
            f"r_d = {r:g}: {a:.3g} -> {b:.3g}" for r, a, b in zip(r_d[both], kappa[0][both], kappa[-1][both])
        )
        rows.append(
            Claim(
                "offcentre",
                "kappa_c grows with gamma",
                f"kappa_c R from gamma = {gamma[0]:g} to {gamma[-1]:g}: {pairs}; larger at "
                f"{int(grows.sum())} of {int(both.sum())} off-axis r_d",
                proto,
                "agrees" if grows.all() else "differs",
                "grows = larger at the higher gamma at every off-axis r_d"
                + ("" if grows.all() else f" (not at r_d = {', '.join(f'{r:g}' for r in r_d[both][~grows])})")
                + left_out,
            )
        )
    if np.nanmax(scan["spread"], initial=0.0) > 0:
        rows.append(_starts_row(scan, proto))
    return rows + _convergence_row("offcentre", data, proto)


def _starts_row(scan: dict, proto: str) -> Claim:
    """Which seed amplitude gave the lowest minimum at each (gamma, r_d), and where the starts
    found distinct minima (E_total further apart than RTOL_DISTINCT relative)."""
    parts = []
    for g, amp, spread, energy, ok in zip(
        scan["gamma"], scan["amplitude"], scan["spread"], scan["E_total"], scan["resolved"]
    ):
        # (where no start is resolved there is no minimum to compare: the convergence row says so)
        won = ", ".join(f"{r:g}: A = {a:g}" for r, a, k in zip(scan["r_d"], amp, ok) if np.isfinite(a) and k)
        distinct = ok & (spread > RTOL_DISTINCT * np.abs(energy))
        apart = ", ".join(f"{r:g} ({d:.3g})" for r, d in zip(scan["r_d"][distinct], spread[distinct]))
        parts.append(f"gamma = {g:g}: the lowest at r_d = {won}; distinct minima at r_d = {apart or 'none'}")
    return Claim(
        "offcentre",
        "(check) several starts per r_d, the lowest kept",
        "; ".join(parts),
        proto,
        "reported",
        f"distinct minima: the starts' E_total differ by more than {RTOL_DISTINCT:g} relative (the "
        "difference in brackets); one start per r_d would make kappa_c(r_d) depend on the minimiser's path",
    )


def sevenfold_claims(data: dict) -> list[Claim]:
    br = sevenfold_branches(data)
    proto = _scan_text(data, "length_ratio", "L/R")
    ths = {lr: b["threshold"] for lr, b in br["branches"].items() if b["threshold"] is not None}
    partial = "; ".join(
        f"L/R = {t['attrs']['length_ratio']:g} computed up to gamma = {t['gamma'][-1]:.4g} only (a steeper "
        "rise may lie beyond)"
        for t in data["tasks"].values()
        if len(t["gamma"]) < t["attrs"]["n_steps_planned"]
    )
    cut = [
        f"L/R = {lr:g}: gamma <= {b['gamma'][b['resolved'] - 1]:.4g}"
        for lr, b in br["branches"].items()
        if 0 < b["resolved"] < len(b["gamma"])
    ]
    if cut:
        note = "read on the resolved steps (max_run), " + ", ".join(cut)
        partial = f"{partial}; {note}" if partial else note
    steps = [b["threshold_ratio"] for b in br["branches"].values() if b["threshold"] is not None]
    grid = f"a factor up to {max(steps):.3g} where they lie" if steps else "-"
    rows = []
    if ths:
        longest = max(ths)
        paper = PAPER_SEVENFOLD_THRESHOLD["finite"]
        ok = paper / 2 <= ths[longest] <= 2 * paper
        rows.append(
            Claim(
                "sevenfold",
                "<delta theta>(gamma) of a flexible 7-fold bundle sharpens near gamma ~ 2,000 "
                "(R = 10, L/R up to 17.6)",
                "steepest rise of <delta theta> per ln gamma at "
                + ", ".join(f"L/R = {lr:g}: gamma = {g:.3g}" for lr, g in sorted(ths.items())),
                proto,
                "agrees" if ok else "differs",
                f"read at the longest bundle (L/R = {longest:g}), on the sweep's gamma grid "
                f"(one step: {grid}); "
                "agrees = within a factor 2 of the paper's" + (f"; {partial}" if partial else ""),
            )
        )
    inf = br["threshold_infinite"]
    paper_inf = PAPER_SEVENFOLD_THRESHOLD["infinite"]
    rows.append(
        Claim(
            "sevenfold",
            "the threshold extrapolates to gamma ~ 1,500 for L -> infinity",
            "-" if inf is None else f"gamma = {inf:.3g} (linear in R/L through the thresholds above)",
            proto,
            "not run" if inf is None else ("agrees" if paper_inf / 2 <= inf <= 2 * paper_inf else "differs"),
            "needs two lengths or more"
            if inf is None
            else "agrees = within a factor 2 of the paper's; each threshold is read to one grid step "
            f"({grid}); how the grid moves them: docs/model.md, the 7-fold protocol"
            + (f"; {partial}" if partial else ""),
        )
    )
    return rows + _convergence_row("sevenfold", data, proto)


def theory_claims(figure: str) -> list[Claim]:
    if figure == "continuum":
        g1 = continuum_gamma_c("torsion", "5", 0.1)
        g7 = continuum_gamma_c("torsion", "7", 0.1)
        return [
            Claim(
                "continuum",
                "5-fold: the torsional mode is unstable at every kR above gamma_c(kR) -> 0 as kR -> 0; "
                "7-fold: stable at small kR (no long-wavelength torsional instability)",
                f"gamma_c(kR = 0.1) = {g1:.3g} (5-fold), {'none' if g7 is None else f'{g7:.3g}'} (7-fold)",
                "lmpbundle.theory.continuum, Chebyshev collocation",
                "agrees" if g1 is not None and g7 is None else "differs",
            )
        ]
    if figure == "materials":
        from ..theory.materials import MATERIALS

        rows = []
        for m in MATERIALS:
            lo, hi = m.gamma_range()
            rows.append(
                Claim(
                    "materials",
                    f"{m.name}: gamma estimate",
                    f"{lo:.3g} to {hi:.3g}",
                    "lmpbundle.theory.materials (ranges of d, R, B, eps, sigma)",
                    "reported",
                    m.note,
                )
            )
        return rows
    return []


CLAIMS = {
    "fivefold": fivefold_claims,
    "fivefold-l0": l0_claims,
    "sevenfold-rigid": rigid_claims,
    "sevenfold": sevenfold_claims,
    "offcentre": offcentre_claims,
}
NOT_RUN = {  # the claim a figure's row states while it has no compact data
    "fivefold-l0": "(check, not a claim of the paper) the paper's l0 = 0.2 resolves the flexible "
    "5-fold bundle",
    "sevenfold": "<delta theta>(gamma) sharpens near gamma ~ 2,000 (R = 10, L/R up to 17.6), "
    "~1,500 for L -> infinity",
    "offcentre": "kappa_c is non-monotone in r_d and grows with gamma (R = 10, gamma = 1,580); "
    "helical centreline",
}


# ---- the command ------------------------------------------------------------------------------


def _data_files(data_dir: Path, figure: str) -> list[Path]:
    """The compact data files of a figure present in ``data_dir``, reduced size first."""
    return [p for size in SIZES if (p := data_dir / f"{figure}-{size}.h5").is_file()]


def reproduce(
    figures: list[str],
    size: str,
    out: Path,
    runs_dir: Path,
    from_results: bool = False,
    quiet: bool = False,
    from_runs: bool = False,
) -> dict:
    """Run (unless ``from_results`` or ``from_runs``), reduce, draw and report ``figures``;
    returns the report's rows and the figure files (module docstring for the layout).
    ``from_runs``: reduce what the figures' run directories hold, finished or not (an unfinished
    campaign's report says how many minima it has), and run nothing."""
    figures = list(FIGURES) if "all" in figures else list(dict.fromkeys(figures))
    for f in figures:
        require(f in FIGURES, "FIGURE", f, ", ".join(FIGURES + ("all",)))
    require(size in SIZES, "--size", size, " or ".join(SIZES))
    if from_results and from_runs:
        raise InputError("--from-results and --from-runs exclude each other; allowed: one of them")
    out = Path(out)
    data_dir = out / "reproduction" / "data"
    fig_dir = out / "reproduction" / "figures"
    if from_runs:
        simulated = [f for f in figures if f in CLAIMS]
        for f in simulated:
            if not (run_directory(f, size, runs_dir) / "results.h5").is_file():
                raise InputError(
                    f"--from-runs: no run of {f} ({size}) in {run_directory(f, size, runs_dir)}; allowed: "
                    f"a figure whose protocol has run there (`lmpbundle reproduce {f} --size {size} "
                    f"--runs {runs_dir}`)"
                )
        for f in simulated:
            compact_run(f, size, run_directory(f, size, runs_dir), data_dir / f"{f}-{size}.h5")
    elif not from_results:
        for f in figures:
            if f in CLAIMS:
                run_dir = run_figure(f, size, runs_dir, quiet=quiet)
                compact_run(f, size, run_dir, data_dir / f"{f}-{size}.h5")
    rows: list[Claim] = []
    files: dict = {}
    for f in FIGURES:
        if f in CLAIMS:
            paths = _data_files(data_dir, f)
            if not paths:
                rows.append(
                    Claim(
                        f,
                        NOT_RUN.get(f, f"the {f} figure"),
                        "-",
                        "-",
                        "not run",
                        f"no compact data in {data_dir}; run `lmpbundle reproduce {f}`",
                    )
                )
            for path in paths:
                data = read_compact(path)
                rows += CLAIMS[f](data)
                files.setdefault(f, []).extend(
                    str(p.relative_to(out)) for p in PANELS[f](data, fig_dir / path.stem)
                )
        else:
            rows += theory_claims(f)
            if f in PANELS:
                files[f] = [str(p.relative_to(out)) for p in PANELS[f](None, fig_dir / f)]
    report = {
        "lmpbundle": __version__,
        "date": date.today().isoformat(),
        "rows": [asdict(r) for r in rows],
        "figures": files,
    }
    (out / "reproduction").mkdir(parents=True, exist_ok=True)
    (out / "reproduction" / "comparison.json").write_text(json.dumps(report, indent=1) + "\n")
    template = jinja2.Environment(
        loader=jinja2.FileSystemLoader(templates_directory()),
        keep_trailing_newline=True,
        undefined=jinja2.StrictUndefined,
    ).get_template("reproduction.md.j2")
    (out / "reproduction.md").write_text(template.render(report=report, figures_order=FIGURES))
    return report
