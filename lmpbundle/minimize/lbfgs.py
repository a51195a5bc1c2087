"""Preconditioned L-BFGS (Nocedal & Wright, algorithm 7.4 with H0 = gamma P^-1).

The minimiser of ``minimizer.style = "lbfgs"``, the reference implementation of the default
``bundle/lbfgs`` (the plugin's ``bundle/minimize``: the same algorithm, plus a coarse correction
of P^-1): energies and forces from LAMMPS with the plugin
(:class:`lmpbundle.lammps.session.LammpsSession`) or from the numpy reference, the
preconditioner of :mod:`lmpbundle.minimize.precondition`. Written here rather than taken from scipy:
``scipy.optimize.minimize(method="L-BFGS-B")`` has no preconditioner, and its own work per
iteration on the paper-size bundle exceeds a force evaluation several times over (docs/benchmarks.md);
this loop costs a few vector operations per stored pair. The line search is scipy's
(``scipy.optimize.line_search``, strong Wolfe conditions).

Stop criteria, as LAMMPS names them: ``energy tolerance`` (|E_k - E_{k-1}| <= etol (|E_k| +
|E_{k-1}| + 1e-8) / 2, LAMMPS's test), ``force tolerance`` (|grad E|_2 <= ftol), ``max
iterations``, ``max force evaluations`` (tested between iterations: the last line search may
go a few evaluations past the cap); ``linesearch failed``: no strong-Wolfe step along the
L-BFGS direction nor, after clearing the memory, along -P^-1 grad E, and no sufficient decrease
on halving the step along the latter 30 times; ``linesearch at energy tolerance``: the same, where
the full step along -P^-1 grad E would change E by g.P^-1 g <= etol |E| (P models the Hessian,
so E is within about that of the minimum: the rounding of E or a kink of E_coh, not the path,
stops the search);
``max run`` (minimize_function's
``run_of``: a segment has run farther in-plane over one layer than ``max_run`` at ``patience``
checks in a row).
The first two and ``linesearch at energy tolerance`` count as converged; the energy
test is not applied after a backtracking step (a short step at a kink of E_coh, not a sign of a
minimum) nor on the iteration that rebuilt P (the next step, with the pairs cleared, is a short
one).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.linalg.blas import daxpy, ddot
from scipy.optimize import line_search

from .record import CONVERGED_CRITERIA

_EPS_ENERGY = 1e-8


def _energy_tolerance(etol: float, E: float, E_old: float) -> float:
    """LAMMPS's energy tolerance between two energies: etol (|E| + |E_old| + 1e-8) / 2."""
    return etol * 0.5 * (abs(E) + abs(E_old) + _EPS_ENERGY)


@dataclass(frozen=True)
class LbfgsResult:
    x: np.ndarray
    E: float
    E_initial: float
    fnorm: float
    fmax: float
    iterations: int
    evaluations: int
    stop_criterion: str

    @property
    def converged(self) -> bool:
        return self.stop_criterion in CONVERGED_CRITERIA


class _Counted:
    """``fun(x) -> (E, grad)`` split into f and f' for the line search, one evaluation per x."""

    def __init__(self, fun: Callable):
        self.fun, self.count = fun, 0
        self.x = self.E = self.grad = None

    def __call__(self, x):
        if self.x is None or not np.array_equal(x, self.x):
            self.E, self.grad = self.fun(x)
            self.x = np.array(x, copy=True)
            self.count += 1
        return self.E, self.grad

    def f(self, x):
        return self(x)[0]

    def fprime(self, x):
        return self(x)[1]


def minimize(
    fun: Callable,
    x0: np.ndarray,
    precondition: Callable,
    *,
    etol: float,
    ftol: float,
    maxiter: int,
    maxeval: int,
    memory: int = 8,
    callback: Callable | None = None,
    rebuild: Callable | None = None,
    rebuild_every: int = 25,
    run_of: Callable | None = None,
    max_run: float = np.inf,
    patience: int = 1,
) -> LbfgsResult:
    """Minimise ``fun(x) -> (E, grad)`` from ``x0`` (flat); ``precondition(g)`` applies P^-1
    (symmetric positive definite). ``callback(iteration, E, evaluations)`` after every iteration;
    ``rebuild(x)`` every ``rebuild_every`` iterations: a new ``precondition`` (the stored pairs
    are then cleared) or None (keep). ``run_of(x)``: the state's largest in-plane run of a
    segment, checked against ``max_run`` at the start and after every iteration (before the
    tolerances); ``patience`` checks beyond it in a row stop the minimisation (``max run``)."""
    f = _Counted(fun)
    x = np.array(x0, dtype=float).ravel()
    E, g = f(x)
    E0 = E
    n = x.size
    S, Y, rho = np.zeros((memory, n)), np.zeros((memory, n)), np.zeros(memory)
    stored, newest, it = 0, -1, 0
    beyond = 0

    def too_far(x) -> bool:
        nonlocal beyond
        beyond = beyond + 1 if run_of is not None and run_of(x) > max_run else 0
        return beyond >= patience and beyond > 0

    stop = "max run" if too_far(x) else None
    if stop is None and np.linalg.norm(g) <= ftol:
        stop = "force tolerance"
    while stop is None:
        if it >= maxiter:
            stop = "max iterations"
            break
        if f.count >= maxeval:
            stop = "max force evaluations"
            break
        alpha = None
        steepest = 0.0  # g.P^-1 g: minus the slope of E along -P^-1 grad E
        for attempt in ("memory", "cleared", "backtracking"):
            if attempt != "memory":
                stored = 0  # start afresh along -P^-1 grad E
            d = -_two_loop(g, S, Y, rho, stored, newest, precondition)
            slope = float(np.dot(d, g))
            if attempt != "memory":
                steepest = max(0.0, -slope)
            if not slope < 0:  # lost descent in the last bits
                continue
            alpha = _backtrack(f, x, d, E, g) if attempt == "backtracking" else _wolfe(f, x, d, E, g)
            if alpha is not None:
                break
        if alpha is None:
            # the full step along -P^-1 grad E would change E by about g.P^-1 g: within the
            # energy tolerance the minimum is reached to etol (converged), else a failure
            at_tolerance = steepest <= _energy_tolerance(etol, E, E)
            stop = "linesearch at energy tolerance" if at_tolerance else "linesearch failed"
            break
        x_new = x + alpha * d
        E_new, g_new = f(x_new)
        s, y = x_new - x, g_new - g
        sy = float(np.dot(s, y))
        if sy > 1e-12 * np.linalg.norm(s) * np.linalg.norm(y):  # curvature pair (kinks can break it)
            newest = (newest + 1) % memory
            S[newest], Y[newest], rho[newest] = s, y, 1.0 / sy
            stored = min(stored + 1, memory)
        it += 1
        E_old, x, E, g = E, x_new, E_new, g_new
        rebuilt = None
        if rebuild is not None and it % rebuild_every == 0:
            rebuilt = rebuild(x)
        if rebuilt is not None:  # a new P: the pairs, made with the old one, go
            precondition, stored = rebuilt, 0
        if callback is not None:
            callback(it, E, f.count)
        if too_far(x):
            stop = "max run"
            break
        if np.linalg.norm(g) <= ftol:
            stop = "force tolerance"
        elif (
            attempt != "backtracking"
            and rebuilt is None
            and abs(E - E_old) <= _energy_tolerance(etol, E, E_old)
        ):
            stop = "energy tolerance"
    return LbfgsResult(
        x=x,
        E=float(E),
        E_initial=float(E0),
        fnorm=float(np.linalg.norm(g)),
        fmax=float(np.abs(g).max()) if n else 0.0,
        iterations=it,
        evaluations=f.count,
        stop_criterion=stop,
    )


def _wolfe(f: _Counted, x, d, E, g) -> float | None:
    """A step satisfying the strong Wolfe conditions (scipy), or None."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "The line search algorithm did not converge")  # None says it
        return line_search(f.f, f.fprime, x, d, gfk=g, old_fval=E, c2=0.9, maxiter=20)[0]


def _backtrack(f: _Counted, x, d, E, g, c1: float = 1e-4, halvings: int = 30) -> float | None:
    """The first of 1, 1/2, 1/4, ... with sufficient decrease (Armijo), or None: at a kink of
    E_coh the curvature condition can fail for every step while the energy still decreases."""
    slope = float(np.dot(g, d))
    alpha = 1.0
    for _ in range(halvings):
        if f.f(x + alpha * d) <= E + c1 * alpha * slope:
            return alpha
        alpha *= 0.5
    return None


def _two_loop(g, S, Y, rho, stored, newest, precondition):
    """H g for the L-BFGS inverse Hessian of the ``stored`` newest pairs, H0 = gamma P^-1
    (in-place BLAS updates: no temporaries of the vector size)."""
    q = g.copy()
    memory = len(rho)
    order = [(newest - k) % memory for k in range(stored)]  # newest first
    alpha = np.empty(stored)
    for k, i in enumerate(order):
        alpha[k] = rho[i] * ddot(S[i], q)
        q = daxpy(Y[i], q, a=-alpha[k])
    r = precondition(q)
    if stored:
        i = order[0]
        r *= 1.0 / (rho[i] * ddot(Y[i], precondition(Y[i])))  # gamma = s.y / (y.P^-1 y)
    for k in reversed(range(stored)):
        i = order[k]
        r = daxpy(S[i], r, a=alpha[k] - rho[i] * ddot(Y[i], r))
    return r
