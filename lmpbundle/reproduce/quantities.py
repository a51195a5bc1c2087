"""What the report compares, read off the compact data (:func:`lmpbundle.reproduce.run.read_compact`),
and the paper's own numbers: the branches of a 5-fold sweep (ranking, reversals, tilt fits,
gamma*(n), the continuum gamma_c(k_n)), the l0 -> 0 scans of a rigid run and of a flexible one.
The panels (:mod:`lmpbundle.reproduce.figures`) and the claims (:mod:`lmpbundle.reproduce.report`) share them.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..analysis.fits import tilt_fit_record
from ..analysis.observables import centreline_tilt
from ..errors import require
from ..theory.continuum import gamma_c as continuum_gamma_c

PAPER_N0_TILT = {"theta0_deg": 22.1, "zeta": 32.0 / 3.0, "gamma_c": 0.0}  # eq. GammaEstFit, n = 0
RIGID_EXPONENTS = {"mean_tilt": -1.0 / 3.0, "mean_dtheta": -7.0 / 3.0}  # predicted L/R power laws
RTOL_ENERGY = 1e-7  # equal energies (relative) when ranking branches: minima found with etol <= 1e-10
# two starts found distinct minima when their E_total differ by more than this (relative): ten
# times the scatter of converged minimisations of one state
RTOL_DISTINCT = 1e-6


def resolved(data: dict, task: dict) -> np.ndarray:
    """Per step of ``task``: its minimum within the run's ``max_run`` limit (docs/model.md,
    "Resolution"); all True in compact data made before the limit was recorded."""
    if "max_run" not in task:
        return np.ones(len(task["gamma"]), bool)
    return np.asarray(task["max_run"]) <= data["attrs"]["max_run_limit"]


def resolved_steps(data: dict, task: dict) -> int:
    """Steps from the first of a continuation path before its first unresolved minimum (the
    steps after one continue from a state the layers do not resolve)."""
    ok = resolved(data, task)
    return len(ok) if ok.all() else int(np.argmin(ok))


def by_seed(data: dict) -> dict[int, dict]:
    return {v["attrs"]["seed"]: v for v in data["tasks"].values()}


def branch_steps(task: dict) -> int:
    """Steps from the first on which a branch keeps its seed's n reversals without interruption."""
    ok = np.asarray(task["reversals"]) == task["attrs"]["seed"]
    return len(ok) if ok.all() else int(np.argmin(ok))


def gamma_star(task: dict) -> float | None:
    """Lowest gamma down to which a branch keeps its seed's n reversals without interruption
    from the first step (None if the first minimum has not got them)."""
    k = branch_steps(task)
    return float(np.min(task["gamma"][:k])) if k else None


def fivefold_analysis(data: dict) -> dict:
    """Branch ranking, reversals, fits, gamma*(n) and the continuum gamma_c(k_n) of a 5-fold run."""
    seeds = by_seed(data)
    out: dict = {"seeds": sorted(seeds)}
    # energies of every branch on the gamma values they share (by step index)
    steps = min(len(t["gamma"]) for t in seeds.values())
    E = np.array([seeds[n]["E_total"][:steps] for n in out["seeds"]])
    lowest = E.min(axis=0)
    out["gamma"] = seeds[out["seeds"][0]]["gamma"][:steps]
    out["n0_lowest"] = (np.abs(E[0] - lowest) <= RTOL_ENERGY * np.abs(lowest)) if 0 in seeds else None
    # each branch's tilt is fitted where it still is that branch (its n reversals)
    out["fits"] = {
        n: tilt_fit_record(t["gamma"][: branch_steps(t)], t["mean_tilt"][: branch_steps(t)])
        for n, t in seeds.items()
    }
    out["gamma_star"] = {n: gamma_star(t) for n, t in seeds.items()}
    LR = seeds[out["seeds"][0]]["attrs"]["length_ratio"]
    out["continuum_gamma_c"] = {
        n: (0.0 if n == 0 else continuum_gamma_c("torsion", "5", n * np.pi / LR)) for n in seeds
    }
    return out


# the paper's l0 resolves a flexible bundle when <theta> is this close to its l0 -> 0 value
L0_TILT_RTOL = 0.05


class L0Scan(NamedTuple):
    """The n = 0 sweep of a flexible run at several l0 (:func:`l0_scan`). Angles in radians."""

    gamma: np.ndarray  # (n_gamma,) the gamma values every l0 has reached, as swept
    l0: np.ndarray  # (n_l0,) ascending
    mean_tilt: np.ndarray  # (n_l0, n_gamma)
    converged: np.ndarray  # (n_l0, n_gamma) bool
    extrapolated: np.ndarray  # (n_gamma,) <theta> at l0 -> 0 from the two smallest l0


def l0_scan(data: dict) -> L0Scan:
    """<theta>(gamma) of a flexible run's tasks, one per l0 (one seed), on the steps every l0 has
    done, and its Richardson extrapolation to l0 -> 0 from the two smallest l0
    (:func:`lmpbundle.workflow.protocols.richardson`)."""
    from ..workflow.protocols import richardson

    ts = sorted(data["tasks"].values(), key=lambda t: t["attrs"]["l0"])
    l0s = [t["attrs"]["l0"] for t in ts]
    require(len(set(l0s)) == len(l0s), "tasks", ", ".join(data["tasks"]), "one task (one seed) per l0")
    steps = min(len(t["gamma"]) for t in ts)
    tilt = np.array([np.asarray(t["mean_tilt"][:steps], float) for t in ts])
    l0 = np.array(l0s, float)
    extrapolated = np.array([richardson(l0, tilt[:, k]) for k in range(steps)]) if len(ts) >= 2 else tilt[0]
    return L0Scan(
        np.asarray(ts[0]["gamma"][:steps], float),
        l0,
        tilt,
        np.array([np.asarray(t["converged"][:steps], bool) for t in ts]),
        extrapolated,
    )


RIGID_TILTED_DEG = 1.0  # the power laws describe the tilted state: minima below this mean tilt are left out


def untilted(mean_tilt):
    """Whether a rigid minimum's mean tilt (radians; scalar or array) is the untilted state:
    below RIGID_TILTED_DEG."""
    return np.degrees(mean_tilt) < RIGID_TILTED_DEG


class RigidScan(NamedTuple):
    """One radius of a rigid run (:func:`rigid_scan`). Angles in radians."""

    length_ratio: np.ndarray  # the L/R with a value, ascending
    values: dict  # {"mean_tilt", "mean_dtheta", "centreline_tilt": array} at those L/R, at l0 -> 0
    mixed: dict  # {L/R: {l0: mean tilt}}: two states at the two smallest l0, no value
    coarser: dict  # {L/R: (l0, l0)}: extrapolated from other than the run's two smallest l0


RIGID_VALUES = ("mean_tilt", "mean_dtheta", "centreline_tilt")


def rigid_value(task: dict, key: str) -> float:
    """One of RIGID_VALUES of a rigid task's last minimum (radians); the lean
    (``centreline_tilt``, :func:`lmpbundle.analysis.observables.centreline_tilt`) from its
    centreline."""
    if key == "centreline_tilt":
        return centreline_tilt(task["centreline_last"], task["attrs"]["l0"])
    return float(task[key][-1])


def rigid_scan(data: dict) -> dict[float, RigidScan]:
    """``{R: RigidScan}`` of a rigid run: the last minimum of each task, extrapolated to l0 -> 0
    from the two smallest l0 done (:func:`lmpbundle.workflow.protocols.richardson`) where the
    run scanned l0, else at its one l0. In an unfinished scan of l0 an (R, L/R) with one l0 done
    so far is left out (its value is not comparable), and one whose finest l0 is not done yet is
    extrapolated from the two it has (listed in ``coarser``). An (R, L/R) whose lowest states at
    those two l0 are tilted at one and untilted (below RIGID_TILTED_DEG) at the other is two
    states: no value, listed in ``mixed``."""
    from ..workflow.protocols import richardson

    groups: dict = {}
    for t in data["tasks"].values():
        a = t["attrs"]
        groups.setdefault((a["R"], a["length_ratio"]), []).append(t)
    l0_run = sorted({t["attrs"]["l0"] for t in data["tasks"].values()})
    out: dict = {}
    for (R, lr), ts in sorted(groups.items()):
        xs, ys, mixed, coarser = out.setdefault(R, ([], {k: [] for k in RIGID_VALUES}, {}, {}))
        if len(ts) < min(2, len(l0_run)):
            continue
        ts = sorted(ts, key=lambda t: t["attrs"]["l0"])
        tilt = {t["attrs"]["l0"]: float(t["mean_tilt"][-1]) for t in ts}
        two = [t["attrs"]["l0"] for t in ts[:2]]
        if len({bool(untilted(tilt[v])) for v in two}) > 1:
            mixed[lr] = tilt
            continue
        if len(ts) >= 2 and two != l0_run[:2]:
            coarser[lr] = tuple(two)
        l0 = np.array([t["attrs"]["l0"] for t in ts])
        xs.append(lr)
        for key in ys:
            v = np.array([rigid_value(t, key) for t in ts])
            ys[key].append(richardson(l0, v) if len(ts) >= 2 else float(v[0]))
    return {
        R: RigidScan(np.array(x), {k: np.array(v) for k, v in y.items()}, mixed, coarser)
        for R, (x, y, mixed, coarser) in out.items()
        if x or mixed
    }


RIGID_FIT_MIN_LR = 1.0  # the power laws are predicted for long bundles: fitted from L/R = 1 up
RIGID_MAPS_AT = (7.0, 1.2)  # (R, L/R) of the paper's double-twist and splay maps
RIGID_SECTIONS_AT = (5.0, (1.0, 2.0))  # (R, L/R values) of its counter-twist cross-sections


def rigid_task(data: dict, R: float, length_ratio: float) -> dict:
    """The task of a rigid run nearest to (R, L/R) (R first, then L/R on a log scale), at its
    smallest l0."""
    tasks = list(data["tasks"].values())
    Rs = np.array([t["attrs"]["R"] for t in tasks])
    R_near = Rs[np.argmin(np.abs(Rs - R))]
    at_R = [t for t in tasks if t["attrs"]["R"] == R_near]
    return min(
        at_R,
        key=lambda t: (abs(np.log(t["attrs"]["length_ratio"] / length_ratio)), t["attrs"]["l0"]),
    )


def tilt_frame(task: dict) -> tuple[np.ndarray, np.ndarray]:
    """The middle layer of ``task``'s first minimum in the frame whose x axis is the mean tilt
    direction, about the layer's centroid: positions (N_f, 2) and in-plane tangents (N_f, 2)."""
    xy = np.asarray(task["mid_layer_first"], float)
    t = np.asarray(task["tilt_mid_first"], float)
    mean = t.mean(axis=0)
    c, s = (mean / np.linalg.norm(mean)) if np.linalg.norm(mean) > 0 else (1.0, 0.0)
    rot = np.array([[c, s], [-s, c]])  # rotates the mean tilt onto +x
    return (xy - xy.mean(axis=0)) @ rot.T, t @ rot.T


def counter_twist_domains(task: dict) -> dict:
    """Mean double-twist density (1 / Delta0) over the filaments on either side of the mean
    tilt (y' > 0 and y' < 0 in :func:`tilt_frame`) and mean splay density ahead of and behind
    the centroid (x' > 0, x' < 0), middle layer of the first minimum. The counter-twist pattern
    (two double-twist domains of opposite handedness at y' = +-R/2) has double twist odd in y'
    and splay odd in x'."""
    xy, _ = tilt_frame(task)
    dt = np.asarray(task["double_twist_mid_first"], float)
    sp = np.asarray(task["splay_mid_first"], float)
    ok = np.isfinite(dt) & np.isfinite(sp)
    up, ahead = xy[:, 1] > 0, xy[:, 0] > 0
    return {
        "double_twist_upper": float(dt[ok & up].mean()),
        "double_twist_lower": float(dt[ok & ~up].mean()),
        "splay_ahead": float(sp[ok & ahead].mean()),
        "splay_behind": float(sp[ok & ~ahead].mean()),
    }


# ---- off-centre 5-fold and flexible 7-fold ------------------------------------------------------

PAPER_SEVENFOLD_THRESHOLD = {"finite": 2000.0, "infinite": 1500.0}  # gamma where <delta theta> sharpens


def starts_by_rd(data: dict) -> dict[float, list[dict]]:
    """The tasks of an off-centre run grouped by r_d (sorted): the starts (seed amplitudes) of
    each defect position."""
    groups: dict[float, list[dict]] = {}
    for t in data["tasks"].values():
        groups.setdefault(float(t["attrs"]["r_d"]), []).append(t)
    return dict(sorted(groups.items()))


def lowest_start(starts: list[dict], step: int | None = None) -> dict | None:
    """The start with the lowest E_total at ``step`` (default: the last step any start reached)
    among the starts that reached it; None if none did."""
    if step is None:
        step = max(len(t["E_total"]) for t in starts) - 1
    reached = [t for t in starts if len(t["E_total"]) > step]
    return min(reached, key=lambda t: t["E_total"][step], default=None)


def offcentre_scan(data: dict) -> dict:
    """The minima of an off-centre run against r_d (sorted) and gamma (in the protocol's order),
    at each (gamma, r_d) the lowest of the starts (:func:`lowest_start`) whose minimum there is
    resolved (of all starts where none is): ``r_d`` (n_r,),
    ``gamma`` (n_g,), and (n_g, n_r) arrays ``kappa_c`` (mean centreline curvature, 1 / Delta0),
    ``mean_tilt`` (rad), ``E_total``, ``converged``, ``resolved`` (:func:`resolved`),
    ``amplitude`` (the seed amplitude A of the lowest start) and ``spread`` (highest minus
    lowest E_total of the starts, 0 with one); NaN
    (False) where no start of an unfinished run has a minimum at that gamma yet."""
    groups = starts_by_rd(data)
    gamma = max((t["gamma"] for starts in groups.values() for t in starts), key=len)
    shape = (len(gamma), len(groups))
    fields = {"kappa_c": "kappa_c_mean", "mean_tilt": "mean_tilt", "E_total": "E_total"}
    out: dict = {"r_d": np.array(list(groups)), "gamma": np.asarray(gamma, float)}
    out |= {k: np.full(shape, np.nan) for k in [*fields, "amplitude", "spread"]}
    out["converged"] = np.full(shape, False)
    out["resolved"] = np.full(shape, False)
    for j, starts in enumerate(groups.values()):
        ok = {id(t): resolved(data, t) for t in starts}
        for k in range(len(gamma)):
            within = [t for t in starts if len(t["gamma"]) > k and ok[id(t)][k]]
            best = lowest_start(within or starts, k)
            if best is None:
                continue
            for key, name in {**fields, "converged": "converged"}.items():
                out[key][k, j] = best[name][k]
            out["resolved"][k, j] = ok[id(best)][k]
            out["amplitude"][k, j] = best["attrs"]["amplitude"]
            highest = max(t["E_total"][k] for t in within or starts if len(t["E_total"]) > k)
            out["spread"][k, j] = highest - best["E_total"][k]
    return out


def interior_maximum(x: np.ndarray, y: np.ndarray) -> float | None:
    """x of the largest y if it lies strictly inside the scan (y then non-monotone in x), else None."""
    k = int(np.argmax(y))
    return float(x[k]) if 0 < k < len(y) - 1 else None


def sharpening_step(gamma: np.ndarray, dtheta: np.ndarray) -> int:
    """Index k of the grid step gamma_k -> gamma_{k+1} with the largest d<delta theta> / d ln gamma."""
    return int(np.argmax(np.diff(dtheta) / np.diff(np.log(gamma))))


def sharpening_gamma(gamma: np.ndarray, dtheta: np.ndarray) -> float:
    """The gamma at which <delta theta> rises fastest per logarithmic step of gamma: the geometric
    midpoint of the :func:`sharpening_step`."""
    k = sharpening_step(gamma, dtheta)
    return float(np.sqrt(gamma[k] * gamma[k + 1]))


def sevenfold_branches(data: dict) -> dict:
    """Per L/R (sorted) of a flexible 7-fold run: ``gamma``, ``mean_dtheta``, ``mean_tilt``
    (rad), ``resolved`` (:func:`resolved_steps`), ``threshold`` (:func:`sharpening_gamma` on
    the resolved steps) and ``threshold_ratio`` (gamma_{k+1} / gamma_k of that grid step, its
    resolution), and ``threshold_infinite``: the thresholds extrapolated linearly in R/L
    to L -> infinity (None with fewer than two lengths)."""
    tasks = sorted(data["tasks"].values(), key=lambda t: t["attrs"]["length_ratio"])
    out: dict = {"branches": {}}
    for t in tasks:
        lr = float(t["attrs"]["length_ratio"])
        k = resolved_steps(data, t)
        gamma, dtheta = np.asarray(t["gamma"]), np.asarray(t["mean_dtheta"])
        step = sharpening_step(gamma[:k], dtheta[:k]) if k >= 2 else None
        out["branches"][lr] = {
            "gamma": gamma,
            "mean_dtheta": dtheta,
            "mean_tilt": np.asarray(t["mean_tilt"]),
            "resolved": k,
            "threshold": None if step is None else float(np.sqrt(gamma[step] * gamma[step + 1])),
            "threshold_ratio": None if step is None else float(gamma[step + 1] / gamma[step]),
        }
    pts = [(1.0 / lr, b["threshold"]) for lr, b in out["branches"].items() if b["threshold"] is not None]
    if len(pts) >= 2:
        x, y = np.array(pts).T
        out["threshold_infinite"] = float(np.polyfit(x, y, 1)[1])
    else:
        out["threshold_infinite"] = None
    return out
