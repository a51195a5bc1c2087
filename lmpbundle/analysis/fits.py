"""Fits of observables against control parameters (scipy ``curve_fit``), with 1-sigma errors.

* Tilt onset (docs/model.md section 5): <theta>(gamma) = theta0 / sqrt(1 + zeta / (gamma - gamma_c)) for
  gamma > gamma_c and 0 below (the untwisted branch), i.e. theta0 sqrt((gamma - gamma_c) /
  (gamma - gamma_c + zeta)). Angles in radians.
* Power laws y = a x^p (rigid L/R scans), fitted as a straight line in log-log.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.optimize import curve_fit

from ..errors import InputError


def tilt_model(gamma, theta0: float, zeta: float, gamma_c: float):
    """theta0 / sqrt(1 + zeta / (gamma - gamma_c)) above gamma_c, 0 at and below it."""
    x = np.asarray(gamma, float) - gamma_c
    return np.where(x > 0, theta0 * np.sqrt(np.clip(x, 0, None) / (np.clip(x, 0, None) + zeta)), 0.0)


@dataclass(frozen=True)
class TiltFit:
    """Best-fit theta0 (rad), zeta, gamma_c and their standard errors (from the covariance,
    scaled by the residual variance when no ``sigma`` was given); ``chi2_per_dof`` of the fit.
    ``ok`` is the verdict of :func:`tilt_fit_verdict`, ``reason`` why not (empty if ok)."""

    theta0: float
    zeta: float
    gamma_c: float
    theta0_err: float
    zeta_err: float
    gamma_c_err: float
    chi2_per_dof: float
    n_points: int
    ok: bool = True
    reason: str = ""

    def as_dict(self) -> dict:
        return asdict(self)


def fit_tilt(gamma, theta, sigma=None) -> TiltFit:
    """Fit <theta>(gamma) (radians) with :func:`tilt_model`; ``sigma``: per-point errors.

    gamma_c is bounded to [0, max gamma) (to [min gamma - span, max gamma) if some gamma <= 0)
    and the fit is started from several gamma_c (0 and between each pair of neighbouring gamma),
    keeping the lowest chi^2: the model is piecewise, so a single start can stall on a kink.
    Needs at least four points."""
    g = np.asarray(gamma, float)
    t = np.asarray(theta, float)
    ok = np.isfinite(g) & np.isfinite(t)
    s = None if sigma is None else np.asarray(sigma, float)[ok]
    g, t = g[ok], t[ok]
    if len(g) < 4 or not np.any(t > 0):
        raise InputError(f"tilt fit needs >= 4 points with some tilt, got {len(g)} points")
    gs = np.unique(g)
    lower = 0.0 if gs[0] > 0 else gs[0] - (gs[-1] - gs[0])
    theta0 = float(t.max())
    bounds = ([0.0, 0.0, lower], [np.pi / 2, np.inf, gs[-1]])
    best = None
    for gc0 in np.concatenate([[lower + 1e-9 * (gs[-1] - lower)], 0.5 * (gs[1:] + gs[:-1])]):
        above = gs[gs > gc0]
        zeta0 = float(np.median(above - gc0)) if len(above) else 1.0
        try:
            p, cov = curve_fit(
                tilt_model,
                g,
                t,
                p0=[theta0, zeta0, gc0],
                sigma=s,
                absolute_sigma=s is not None,
                bounds=bounds,
                x_scale=[theta0, zeta0, max(abs(gs[-1] - gs[0]), 1.0)],
                maxfev=5000,
            )
        except RuntimeError:
            continue
        resid = (t - tilt_model(g, *p)) / (1.0 if s is None else s)
        chi2 = float(resid @ resid)
        if best is None or chi2 < best[0]:
            best = (chi2, p, cov)
    if best is None:
        raise InputError("tilt fit did not converge from any start")
    chi2, p, cov = best
    err = np.sqrt(np.diag(cov))
    ok, reason = tilt_fit_verdict(p, err, gs[-1] - gs[0])
    (theta0, zeta, gamma_c), (theta0_err, zeta_err, gamma_c_err) = map(float, p), map(float, err)
    return TiltFit(
        theta0,
        zeta,
        gamma_c,
        theta0_err,
        zeta_err,
        gamma_c_err,
        chi2 / max(len(g) - 3, 1),
        int(len(g)),
        ok,
        reason,
    )


def lowest_at_each_gamma(gamma: np.ndarray, E_total: np.ndarray, converged: np.ndarray) -> np.ndarray:
    """Step indices of a task, one per distinct gamma in the order first visited: the step with
    the lowest E_total among the converged ones there (the first of equals), or among all when
    none converged (a minimum beyond ``max_run`` can lie lower without being resolved). A path
    with a return leg (``protocol.gamma.return_to``) minimises those values twice, once on each
    branch."""
    gamma, E_total, ok = np.asarray(gamma), np.asarray(E_total), np.asarray(converged, dtype=bool)
    values, first = np.unique(gamma, return_index=True)
    best = []
    for g in values:
        at = np.flatnonzero(gamma == g)
        pool = at[ok[at]] if ok[at].any() else at
        best.append(int(pool[np.argmin(E_total[pool])]))
    return np.array(best, dtype=np.int64)[np.argsort(first)]


def tilt_fit_record(gamma, theta) -> dict:
    """The tilt fit as a record (:meth:`TiltFit.as_dict`: parameters, errors, ``ok``, ``reason``),
    or ``{"ok": False, "reason"}`` when there is no fit (too few points, no convergence)."""
    try:
        return fit_tilt(gamma, theta).as_dict()
    except InputError as exc:
        return {"ok": False, "reason": str(exc)}


def tilt_fit_verdict(params, errors, gamma_span: float) -> tuple[bool, str]:
    """A tilt fit is ok when every parameter (theta0, zeta, gamma_c) is determined: its
    standard error is finite and at most its value. zeta and gamma_c may sit at their lower
    bound 0 (the fit then says "0 within the error"): there the error only has to stay within
    the span of the fitted gamma values. Returns (ok, reason)."""
    for name, value, err in zip(("theta0", "zeta", "gamma_c"), params, errors):
        at_bound = name != "theta0" and abs(value) <= 1e-9 * gamma_span
        bound = gamma_span if at_bound else abs(value)
        if not (np.isfinite(err) and err <= bound):
            what = f"the span of the fitted gamma, {gamma_span:.4g}" if at_bound else "the value"
            return False, f"{name} = {value:.4g} +- {err:.4g}: the uncertainty exceeds {what}"
    return True, ""


@dataclass(frozen=True)
class PowerLaw:
    """y = prefactor * x^exponent, with standard errors."""

    prefactor: float
    exponent: float
    prefactor_err: float
    exponent_err: float

    def __call__(self, x):
        return self.prefactor * np.asarray(x, float) ** self.exponent

    def as_dict(self) -> dict:
        return asdict(self)


def fit_power_law(x, y) -> PowerLaw:
    """Least-squares line through (log x, log y) of positive points; needs >= 2 of them (errors
    need >= 3)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = (x > 0) & (y > 0) & np.isfinite(x) & np.isfinite(y)
    if ok.sum() < 2:
        raise InputError(f"power-law fit needs >= 2 positive points, got {ok.sum()}")
    lx, ly = np.log(x[ok]), np.log(y[ok])
    if ok.sum() == 2:
        p = (ly[1] - ly[0]) / (lx[1] - lx[0])
        return PowerLaw(float(np.exp(ly[0] - p * lx[0])), float(p), float("nan"), float("nan"))
    coef, cov = np.polyfit(lx, ly, 1, cov=True)
    a = float(np.exp(coef[1]))
    return PowerLaw(a, float(coef[0]), float(a * np.sqrt(cov[1, 1])), float(np.sqrt(cov[0, 0])))
