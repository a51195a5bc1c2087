"""Protocols: the starting bundle of a task, the gamma path, and the rigid-filament minimisation.

Rigid filaments (gamma -> 0): every filament is a straight line
x_i(z) = a_i + b_i (z - L/2) (4 degrees of freedom), so E_bend = 0 and only E_coh acts.
The lines are minimised by scipy's L-BFGS-B on the cohesion of any ``energy_gradient(xy)``
(LAMMPS with the plugin in the sweeps, :class:`lmpbundle.lammps.session.LammpsSession` with B = 0;
the numpy reference in tests), with the exact gradient by the chain rule
(dE/da_i = sum_n g_in, dE/db_i = sum_n (z_n - L/2) g_in): 4 N_f parameters are few enough for
scipy. The stop record mirrors the LAMMPS one: ``fnorm``/``fmax`` are the two-norm and max
component of the gradient in (a, b). The untilted bundle is a stationary point by symmetry,
so the rigid protocol starts from symmetry-breaking patterns and kicks its answer to check
that it is a minimum (:func:`minimize_rigid_checked`). The slip zone at the ends makes the
tilt depend on l0 at first order; scan l0 (a list in ``bundle.l0``) and extrapolate with
:func:`richardson`.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

from ..energy.model import bending_from_gamma
from ..energy.reference import cohesion
from ..geometry.bundle import Bundle, apply_seed, closest_approach, extrude
from ..geometry.crosssection import CrossSection, disclination, multi_disclination
from ..minimize.settings import Minimizer
from .config import RunConfig, Task


def cross_section(config: RunConfig, task: Task) -> CrossSection:
    defects = config.bundle.defects
    if isinstance(defects, tuple):
        return multi_disclination(task.R, defects)
    return disclination(task.R, defects, task.r_d)


def initial_bundle(config: RunConfig, task: Task) -> Bundle:
    """The seeded, unrelaxed bundle a task starts from: the twist seed (a rotation of each
    layer), or for the rigid protocol straight lines with the seed's slopes (the twist seed
    projected onto lines, or the counter-twist pattern, :func:`counter_twist_slopes`)."""
    bundle = extrude(cross_section(config, task), task.R, task.length_ratio, task.l0)
    p = config.protocol
    if p.kind == "rigid" and p.pattern == "counter-twist":
        a = bundle.xy[:, 0]
        return bundle.with_xy(
            lines_to_xy(a, counter_twist_slopes(a, task.R, task.amplitude, p.counter_amplitude), bundle)
        )
    bundle = apply_seed(bundle, task.R, task.seed, task.amplitude)
    if p.kind == "rigid":
        a, b = fit_lines(bundle)
        bundle = bundle.with_xy(lines_to_xy(a, b, bundle))
    return bundle


def counter_twist_slopes(
    points: np.ndarray, R: float, theta_m: float, dtheta: float, angle: float = 0.0
) -> np.ndarray:
    """In-plane slopes dx/dz (N_f, 2) of the counter-twist pattern (the 7-fold buckling mode): a
    mean tilt ``theta_m`` along the direction at ``angle`` plus two double-twist domains of
    opposite handedness centred at +-R/2 across it,
    t = theta_m e + dtheta [(1/4 - v^2/R^2) e + (u v / R^2) e_perp], (u, v) the coordinates
    along e and e_perp."""
    e = np.array([np.cos(angle), np.sin(angle)])
    ep = np.array([-e[1], e[0]])
    c = points - points.mean(axis=0)
    u, v = c @ e, c @ ep
    along = theta_m + dtheta * (0.25 - v**2 / R**2)
    across = dtheta * u * v / R**2
    return along[:, None] * e[None] + across[:, None] * ep[None]


def bending_values(config: RunConfig, task: Task) -> np.ndarray:
    """B for each gamma of the path (gamma = 2 eps R^2 / (B l0))."""
    return np.array(
        [bending_from_gamma(g, config.model.eps, task.R, task.l0) for g in config.protocol.gamma.values]
    )


def _heights(bundle: Bundle) -> np.ndarray:
    return bundle.z - 0.5 * bundle.length


def fit_lines(bundle: Bundle) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares straight lines through each filament: a (N_f, 2), b (N_f, 2)."""
    h = _heights(bundle)
    a = bundle.xy.mean(axis=1)
    b = np.einsum("n,fnk->fk", h, bundle.xy - a[:, None]) / np.dot(h, h)
    return a, b


def lines_to_xy(a: np.ndarray, b: np.ndarray, bundle: Bundle) -> np.ndarray:
    return a[:, None, :] + b[:, None, :] * _heights(bundle)[None, :, None]


@dataclass(frozen=True)
class RigidResult:
    xy: np.ndarray
    E_coh: float
    E_initial: float
    converged: bool
    stop_criterion: str
    fnorm: float
    fmax: float
    iterations: int
    evaluations: int


def reference_cohesion(bundle: Bundle, eps: float):
    """``energy_gradient(xy) -> (E_coh, dE/dxy)`` of the numpy reference."""
    return lambda xy: cohesion(xy, bundle.pairs, bundle.l0, eps)


def minimize_rigid(bundle: Bundle, energy_gradient, minimizer: Minimizer) -> RigidResult:
    """Minimise E_coh over straight filaments (see module docstring); ``energy_gradient(xy)``
    returns E_coh and its gradient (N_f, N_v, 2). ``minimizer.etol`` is L-BFGS-B's relative
    energy tolerance, ``ftol`` its gradient tolerance, ``maxiter`` and ``maxeval`` its
    iteration and evaluation limits."""
    a0, b0 = fit_lines(bundle)
    h = _heights(bundle)
    scale = max(0.5 * bundle.length, bundle.l0)  # b in units of the end displacement
    nf = bundle.n_filaments

    def fun(p):
        a, c = p[: 2 * nf].reshape(nf, 2), p[2 * nf :].reshape(nf, 2)
        xy = lines_to_xy(a, c / scale, bundle)
        e, g = energy_gradient(xy)
        g = np.asarray(g).reshape(xy.shape)
        ga = g.sum(axis=1)
        gc = np.einsum("n,fnk->fk", h, g) / scale
        return e, np.concatenate([ga.ravel(), gc.ravel()])

    p0 = np.concatenate([a0.ravel(), (b0 * scale).ravel()])
    e0 = fun(p0)[0]
    res = minimize(
        fun,
        p0,
        jac=True,
        method="L-BFGS-B",
        options=dict(
            ftol=max(minimizer.etol, 1e-15),
            gtol=minimizer.ftol,
            maxiter=int(minimizer.maxiter),
            maxfun=int(minimizer.maxeval),
            maxcor=20,
        ),
    )
    a, c = res.x[: 2 * nf].reshape(nf, 2), res.x[2 * nf :].reshape(nf, 2)
    grad = np.concatenate([res.jac[: 2 * nf], res.jac[2 * nf :] / scale])
    return RigidResult(
        lines_to_xy(a, c / scale, bundle),
        float(res.fun),
        float(e0),
        bool(res.success),
        str(res.message),
        float(np.linalg.norm(grad)),
        float(np.abs(grad).max()),
        int(res.nit),
        int(res.nfev),
    )


def _checkpointed(checkpoint: Path | None, label: str, compute) -> RigidResult:
    """``compute()``, or the result stored as ``checkpoint/rigid_<label>.npz`` by an earlier,
    interrupted run of the same step (float64, so the resumed step repeats the uninterrupted one
    bit for bit); a new result is stored there before it is returned (None: nothing stored)."""
    if checkpoint is None:
        return compute()
    path = Path(checkpoint) / f"rigid_{label}.npz"
    if path.is_file():
        with np.load(path) as f:  # xy an array, every other field a 0-d one
            return RigidResult(**{k: f[k] if k == "xy" else f[k].item() for k in f.files})
    res = compute()
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, **asdict(res))
    os.replace(tmp, path)
    return res


def clear_checkpoints(checkpoint: Path) -> None:
    """Remove the stored minimisations of :func:`minimize_rigid_checked` (once its step is done)."""
    for p in Path(checkpoint).glob("rigid_*.npz"):
        p.unlink()


OVERLAP = 0.5  # Delta0: two filaments closer than this in one layer pass through each other
# the rigid kicks move a bundle's ends by at most this (Delta0, rms): slopes of rms ``kick`` would
# move the ends of a long bundle by kick L / 2 (1.2 Delta0 at R = 5, L/R = 24), so far that
# neighbours cross and the kicked minimisation crawls through thousands of evaluations in a state
# that cannot be kept (lines that crossed stay crossed)
KICK_END = 0.2
# a kicked minimisation found a distinct, lower state when its energy is lower by more than this
# (relative): above the scatter of converged minimisations of one state
SADDLE_RTOL = 1e-6


def minimize_rigid_checked(
    bundle: Bundle,
    R: float,
    energy_gradient,
    minimizer: Minimizer,
    restarts: int,
    theta_m: float,
    dtheta: float,
    seed: int,
    checks: int = 2,
    kick: float = 0.02,
    rtol: float = SADDLE_RTOL,
    overlap: float = OVERLAP,
    checkpoint: Path | None = None,
) -> tuple[RigidResult, dict]:
    """The lowest of several rigid minimisations, checked to be a minimum, not a saddle.

    Starts: ``bundle``, a uniform tilt theta_m (every line parallel: the counter-twist pattern
    with dtheta = 0), ``restarts`` counter-twist patterns (:func:`counter_twist_slopes`) with a
    random direction, mean tilt uniform in [0, 2 theta_m] and counter-twist in [0, 2 dtheta]
    (numpy generator seeded with ``seed``: reproducible), and the straight bundle kicked (random
    slopes of rms ``kick``, at most KICK_END / (L / 2): the ends move at most KICK_END). In a
    long bundle a counter-twist start makes neighbours cross (rigid lines that crossed stay
    crossed, at several times the straight bundle's energy); the
    parallel lines of the uniform tilt cannot cross, and reach the tilted state where the
    untilted one is a local minimum too (R = 5, L/R = 12: 12.5 degrees; the kicked straight
    bundle stays untilted, 2.7e-4 higher in energy). The lowest minimum is
    then kicked (random slopes of that rms) and minimised again, up to ``checks`` times: if
    that lands lower (by more than ``rtol`` relative: a distinct state, not the scatter of
    imperfectly converged minimisations), the kicks start again; the lowest state found is kept.
    A state in which two filaments come closer than ``overlap`` (Delta0, in one layer:
    :func:`closest_approach`) has lines passing through each other, which the neighbour-only
    cohesion does not forbid (R = 7, L/R = 8: 9 % below every other state, two lines 0.03 apart);
    it is never kept while another start gives a state without overlap, and if none does, the
    result is flagged not converged. Returns the result and a record of the starts and checks
    (JSON-serialisable). ``checkpoint``: a directory where every start's and kick's minimum is
    stored as it is found, so that an interrupted call resumes after the last one
    (:func:`_checkpointed`)."""
    rng = np.random.default_rng(seed)
    kick = min(kick, KICK_END / max(0.5 * bundle.length, bundle.l0))
    sites, _ = fit_lines(bundle)  # the lines' mid-height points: the cross-section of the start
    starts = [
        bundle,
        bundle.with_xy(lines_to_xy(sites, counter_twist_slopes(sites, R, theta_m, 0.0), bundle)),
    ]
    for _ in range(restarts):
        slopes = counter_twist_slopes(
            sites, R, rng.uniform(0, 2 * theta_m), rng.uniform(0, 2 * dtheta), rng.uniform(0, 2 * np.pi)
        )
        starts.append(bundle.with_xy(lines_to_xy(sites, slopes, bundle)))
    starts.append(bundle.with_xy(lines_to_xy(sites, kick * rng.standard_normal(sites.shape), bundle)))
    # the labels carry the kick, which the kicked start and the kicks were made with
    results = [
        _checkpointed(
            checkpoint, f"start{k}-kick{kick:.6g}", lambda b=b: minimize_rigid(b, energy_gradient, minimizer)
        )
        for k, b in enumerate(starts)
    ]
    closest = [closest_approach(r.xy) for r in results]
    apart = [r for r, c in zip(results, closest) if c >= overlap]
    best = min(apart or results, key=lambda r: r.E_coh)
    energies = [r.E_coh for r in results]
    kicks: list[float] = []
    record: dict = {"start_energies": energies, "start_closest": closest, "kicks": kicks, "rng_seed": seed}
    tries = 0
    while tries < checks:
        a, b = fit_lines(bundle.with_xy(best.xy))
        kicked = bundle.with_xy(lines_to_xy(a, b + kick * rng.standard_normal(b.shape), bundle))
        again = _checkpointed(
            checkpoint,
            f"kick{len(kicks)}-kick{kick:.6g}",
            lambda k=kicked: minimize_rigid(k, energy_gradient, minimizer),
        )
        kicks.append(again.E_coh)
        lower = again.E_coh < best.E_coh and (closest_approach(again.xy) >= overlap or not apart)
        significant = lower and again.E_coh < best.E_coh - rtol * abs(best.E_coh)
        if lower:
            best = again
        tries = 0 if significant else tries + 1
    record["saddle_escapes"] = sum(1 for e in kicks if e < min(energies) - rtol * abs(e))
    record["closest_approach"] = gap = closest_approach(best.xy)
    if gap < overlap:
        best = replace(
            best,
            converged=False,
            stop_criterion=f"filaments overlap in every start: {gap:.3g} Delta0 apart (< {overlap:g})",
        )
    return best, record


def richardson(h: np.ndarray, values: np.ndarray) -> float:
    """Extrapolate ``values`` measured at spacings ``h`` to h -> 0, assuming an error linear
    in h, from the two smallest spacings h1, h2: v0 = (h2 v1 - h1 v2) / (h2 - h1)."""
    order = np.argsort(h)
    (h1, h2), (v1, v2) = np.asarray(h, float)[order[:2]], np.asarray(values, float)[order[:2]]
    return float((h2 * v1 - h1 * v2) / (h2 - h1))
