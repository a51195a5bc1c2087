"""Protocols of SPEC section 4: the starting bundle of a task, the gamma path, and the
rigid-filament minimisation.

Rigid filaments (gamma -> 0): every filament is a straight line
x_i(z) = a_i + b_i (z - L/2) (4 degrees of freedom), so E_bend = 0 and only E_coh acts.
The lines are minimised by scipy's L-BFGS-B on the numpy reference energy, with the exact
gradient by the chain rule (dE/da_i = sum_n g_in, dE/db_i = sum_n (z_n - L/2) g_in). LAMMPS
has no rigid-body integrator that takes part in ``minimize``, and 4 N_f parameters are few
enough that the reference (vectorised numpy) is the right engine. The stop record mirrors the
LAMMPS one: ``fnorm``/``fmax`` are the two-norm and max component of the gradient in (a, b).
The slip zone at the ends makes the tilt depend on l0 at first order; scan l0 (a list in
``bundle.l0``) and extrapolate with :func:`richardson`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from .bundle import Bundle, apply_seed, extrude
from .config import RunConfig, Task
from .crosssection import CrossSection, disclination, multi_disclination
from .decks import Minimizer
from .model import bending_from_gamma
from .reference import cohesion


def cross_section(config: RunConfig, task: Task) -> CrossSection:
    defects = config.bundle.defects
    if isinstance(defects, tuple):
        return multi_disclination(task.R, defects)
    return disclination(task.R, defects, task.r_d)


def initial_bundle(config: RunConfig, task: Task) -> Bundle:
    """The seeded, unrelaxed bundle a task starts from (the twist seed is a rotation of each
    layer, SPEC section 4; the rigid protocol projects it onto straight lines)."""
    bundle = extrude(cross_section(config, task), task.R, task.length_ratio, task.l0)
    bundle = apply_seed(bundle, task.R, task.seed, config.protocol.amplitude)
    if config.protocol.kind == "rigid":
        a, b = fit_lines(bundle)
        bundle = bundle.with_xy(lines_to_xy(a, b, bundle))
    return bundle


def bending_values(config: RunConfig, task: Task) -> np.ndarray:
    """B for each gamma of the path (gamma = 2 eps R^2 / (B l0))."""
    return np.array([bending_from_gamma(g, config.model.eps, task.R, task.l0) for g in config.protocol.gamma.values])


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


def minimize_rigid(bundle: Bundle, eps: float, minimizer: Minimizer) -> RigidResult:
    """Minimise E_coh over straight filaments (see module docstring). ``minimizer.etol`` is
    L-BFGS-B's relative energy tolerance, ``ftol`` its gradient tolerance, ``maxiter`` and
    ``maxeval`` its iteration and evaluation limits."""
    a0, b0 = fit_lines(bundle)
    h = _heights(bundle)
    scale = max(0.5 * bundle.length, bundle.l0)         # b in units of the end displacement
    nf = bundle.n_filaments

    def fun(p):
        a, c = p[: 2 * nf].reshape(nf, 2), p[2 * nf:].reshape(nf, 2)
        xy = lines_to_xy(a, c / scale, bundle)
        e, g = cohesion(xy, bundle.pairs, bundle.l0, eps)
        ga = g.sum(axis=1)
        gc = np.einsum("n,fnk->fk", h, g) / scale
        return e, np.concatenate([ga.ravel(), gc.ravel()])

    p0 = np.concatenate([a0.ravel(), (b0 * scale).ravel()])
    e0 = fun(p0)[0]
    res = minimize(fun, p0, jac=True, method="L-BFGS-B",
                   options=dict(ftol=max(minimizer.etol, 1e-15), gtol=minimizer.ftol,
                                maxiter=int(minimizer.maxiter), maxfun=int(minimizer.maxeval), maxcor=20))
    a, c = res.x[: 2 * nf].reshape(nf, 2), res.x[2 * nf:].reshape(nf, 2)
    grad = np.concatenate([res.jac[: 2 * nf], res.jac[2 * nf:] / scale])
    return RigidResult(lines_to_xy(a, c / scale, bundle), float(res.fun), float(e0), bool(res.success),
                       str(res.message), float(np.linalg.norm(grad)), float(np.abs(grad).max()),
                       int(res.nit), int(res.nfev))


def richardson(h: np.ndarray, values: np.ndarray) -> float:
    """Extrapolate ``values`` measured at spacings ``h`` to h -> 0, assuming an error linear
    in h, from the two smallest spacings h1, h2: v0 = (h2 v1 - h1 v2) / (h2 - h1)."""
    order = np.argsort(h)
    (h1, h2), (v1, v2) = np.asarray(h, float)[order[:2]], np.asarray(values, float)[order[:2]]
    return float((h2 * v1 - h1 * v2) / (h2 - h1))
