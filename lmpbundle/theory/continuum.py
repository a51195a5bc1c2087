"""Continuum linear stability of a parallel bundle with a disclination (docs/model.md section 6).

Lengths in units of R, r in [0, 1], modes ~ cos(kz); K = kR. The ground state of

    H u = [-(1/2) L + V(r)] u = E u,   L f = d/dr[(1/r) d/dr(r f)],   u(0) = 0,

with, for a disclination of charge s (+pi/3 five-fold, -pi/3 seven-fold) and Poisson ratio nu,

    splay (radial):       V = -s K^2 (1 - nu^2) / (8 pi) ln r,      u'(1) + nu u(1) = 0,
                          epsilon = (1 - nu^2) K^4 / (2 gamma)
    torsion (azimuthal):  V = -s K^2 (1 + nu) / (4 pi) (ln r + 1),  u'(1) - u(1) = 0,
                          epsilon = (1 + nu) K^4 / gamma

decides stability: the mode grows when E0 < -epsilon, so gamma_c(K) = c K^4 / (-E0) with
c = (1 - nu^2)/2 or 1 + nu, and no instability at K where E0 >= 0. Derivation from the force
balance in ``docs/continuum.md`` (the splay mode feels sigma0_rr, the torsional one
sigma0_phiphi).

Numerics: with t = ln r the operator becomes analytic, r^2 L = d^2/dt^2 - 1 and V is linear in
t, and the eigenproblem is the generalised symmetric one

    -(1/2)(u_tt - u) + e^{2t} V u = E e^{2t} u   on t in (-inf, 0],

with u_t(0) = -beta u(0) (beta = nu for splay, -1 for torsion) and u -> 0 as t -> -inf
(u ~ r = e^t). We truncate at t = -T with u(-T) = 0 (error ~ e^{-2T}) and solve by Chebyshev
collocation (numpy's Chebyshev basis for the differentiation matrix, scipy.linalg.eig for the
pencil). The ground state is the lowest finite eigenvalue; it is checked to have no node.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from numpy.polynomial import chebyshev as C
from scipy import linalg, optimize

from ..errors import InputError, require

MODES = ("splay", "torsion")
CHARGES = {"5": np.pi / 3, "7": -np.pi / 3}
NU_MODEL = 1.0 / 3.0  # the discrete model's Poisson ratio (docs/model.md section 1)


def validate(mode: str, nu: float) -> None:
    require(mode in MODES, "mode", mode, " or ".join(MODES))
    require(np.isfinite(nu) and -1 < nu < 1, "nu", nu, "-1 < nu < 1 (2D Poisson ratio)")


def charge(defect: str | float) -> float:
    """s in radians from "5" / "7" or a number."""
    if isinstance(defect, str):
        require(defect in CHARGES, "defect", defect, "5 or 7")
        return CHARGES[defect]
    require(np.isfinite(defect), "defect charge", defect, "a finite number (radians)")
    return float(defect)


def potential_coefficients(mode: str, s: float, kR: float, nu: float) -> tuple[float, float]:
    """V(r) = p ln r + q: returns (p, q)."""
    validate(mode, nu)
    if mode == "splay":
        return -s * kR**2 * (1 - nu**2) / (8 * np.pi), 0.0
    a = -s * kR**2 * (1 + nu) / (4 * np.pi)
    return a, a


def boundary_beta(mode: str, nu: float) -> float:
    """u'(1) = -beta u(1)."""
    return nu if mode == "splay" else -1.0


def growth_prefactor(mode: str, nu: float) -> float:
    """c in epsilon = c K^4 / gamma."""
    return (1 - nu**2) / 2 if mode == "splay" else 1 + nu


@dataclass(frozen=True)
class Grid:
    """Chebyshev collocation on t = ln r in [-T, 0] with ``n`` intervals."""

    n: int = 64
    T: float = 24.0

    def __post_init__(self):
        require(int(self.n) == self.n and 8 <= self.n <= 2000, "resolution n", self.n, "integer 8..2000")
        require(np.isfinite(self.T) and self.T >= 4, "truncation T", self.T, "T >= 4")

    def nodes(self) -> np.ndarray:
        x = np.cos(np.pi * np.arange(self.n + 1) / self.n)  # x_0 = 1 (t = 0) ... x_n = -1
        return 0.5 * self.T * (x - 1.0)

    def derivative(self) -> np.ndarray:
        """d/dt on the nodes: values -> Chebyshev coefficients -> derivative -> values."""
        return _derivative(self.n, self.T)


@functools.cache
def _derivative(n: int, T: float) -> np.ndarray:
    x = np.cos(np.pi * np.arange(n + 1) / n)
    V = C.chebvander(x, n)
    dV = np.stack([C.chebval(x, C.chebder(np.eye(n + 1)[k])) for k in range(n + 1)], axis=1)
    return (2.0 / T) * dV @ np.linalg.inv(V)


@dataclass(frozen=True)
class GroundState:
    E: float
    t: np.ndarray  # nodes (t = ln r)
    u: np.ndarray  # eigenfunction on the nodes, u(1) > 0, max |u| = 1
    nodes_in_interior: int


def ground_state(p: float, q: float, beta: float, grid: Grid = Grid()) -> GroundState:
    """Lowest eigenvalue of [-(1/2) L + p ln r + q] with u(0) = 0, u'(1) = -beta u(1)."""
    t = grid.nodes()
    D = grid.derivative()
    w = np.exp(2 * t)
    A = -0.5 * (D @ D - np.eye(len(t))) + np.diag(w * (p * t + q))
    B = np.diag(w)
    A[0], B[0] = D[0] + beta * np.eye(len(t))[0], 0.0  # Robin at t = 0 (r = 1)
    keep = np.arange(len(t) - 1)  # u(-T) = 0: drop the last node
    A, B = A[np.ix_(keep, keep)], B[np.ix_(keep, keep)]
    vals, vecs = linalg.eig(A, B)
    finite = np.isfinite(vals) & (np.abs(vals.imag) < 1e-8 * (1 + np.abs(vals.real)))
    k = np.flatnonzero(finite)[np.argmin(vals.real[finite])]
    u = np.append(vecs[:, k].real, 0.0)
    u = u / u[np.argmax(np.abs(u))]
    if u[0] < 0:
        u = -u
    inner = u[1:-1][np.abs(u[1:-1]) > 1e-6]  # ignore round-off where the state has decayed
    nodes = int(np.sum(np.diff(np.sign(inner)) != 0))
    return GroundState(float(vals[k].real), t, u, nodes)


def eigenvalue(mode: str, defect, kR: float, nu: float = NU_MODEL, grid: Grid = Grid()) -> float:
    """Ground-state eigenvalue E0 of the mode at wavenumber kR. If the lowest state has a node
    (under-resolved: at large kR the state localises near the axis), the resolution is doubled,
    up to 8 times the given one."""
    require(np.isfinite(kR) and kR > 0, "kR", kR, "kR > 0")
    p, q = potential_coefficients(mode, charge(defect), kR, nu)
    n = grid.n
    while True:
        gs = ground_state(p, q, boundary_beta(mode, nu), Grid(n, grid.T))
        if gs.nodes_in_interior == 0:
            return gs.E
        if n >= 8 * grid.n:
            raise RuntimeError(
                f"{mode} ground state at kR = {kR:g} keeps {gs.nodes_in_interior} node(s) "
                f"up to n = {n}: raise the resolution"
            )
        n *= 2


def gamma_c(mode: str, defect, kR: float, nu: float = NU_MODEL, grid: Grid = Grid()) -> float | None:
    """Critical fil-vK number at kR, or None where the mode is never unstable (E0 >= 0)."""
    E0 = eigenvalue(mode, defect, kR, nu, grid)
    return growth_prefactor(mode, nu) * kR**4 / (-E0) if E0 < 0 else None


@dataclass(frozen=True)
class StabilityCurve:
    mode: str
    defect: str
    nu: float
    kR: np.ndarray
    gamma_c: np.ndarray  # nan where never unstable
    minimum: tuple[float, float] | None  # (kR, gamma_c) of the minimum over the range
    stable_ranges: list  # [(kR_lo, kR_hi), ...] with no instability (grid resolution)

    def as_dict(self) -> dict:
        return {
            "defect": self.defect,
            "mode": self.mode,
            "nu": self.nu,
            "curve": [[float(k), None if np.isnan(g) else float(g)] for k, g in zip(self.kR, self.gamma_c)],
            "min": None if self.minimum is None else {"kR": self.minimum[0], "gamma_c": self.minimum[1]},
            "stable_ranges": [[float(a), float(b)] for a, b in self.stable_ranges],
        }


def stability_curve(
    mode: str,
    defect: str,
    kR_min: float = 0.05,
    kR_max: float = 30.0,
    points: int = 200,
    nu: float = NU_MODEL,
    grid: Grid = Grid(),
    log: bool = True,
) -> StabilityCurve:
    """gamma_c on a kR grid (log-spaced by default), its minimum (refined by a bounded scalar
    minimisation around the best grid point) and the kR ranges with no instability."""
    validate(mode, nu)
    charge(defect)
    require(np.isfinite(kR_min) and kR_min > 0, "kR-min", kR_min, "kR-min > 0")
    require(np.isfinite(kR_max) and kR_max > kR_min, "kR-max", kR_max, f"kR-max > kR-min = {kR_min:g}")
    require(int(points) == points and 2 <= points <= 100000, "points", points, "integer 2..100000")
    ks = np.geomspace(kR_min, kR_max, int(points)) if log else np.linspace(kR_min, kR_max, int(points))
    g = np.array([np.nan if (v := gamma_c(mode, defect, k, nu, grid)) is None else v for k in ks])
    minimum = None
    if np.isfinite(g).any():
        i = int(np.nanargmin(g))
        lo, hi = ks[max(i - 1, 0)], ks[min(i + 1, len(ks) - 1)]
        if 0 < i < len(ks) - 1 and np.isfinite(g[i - 1]) and np.isfinite(g[i + 1]):

            def f(k):
                return gamma_c(mode, defect, k, nu, grid) or np.inf

            res = optimize.minimize_scalar(
                f, bounds=(lo, hi), method="bounded", options={"xatol": 1e-10 * hi}
            )
            minimum = (float(res.x), float(res.fun))
        else:
            minimum = (float(ks[i]), float(g[i]))  # at the edge of the range
    edges = np.diff(np.concatenate([[0], np.isnan(g).astype(int), [0]]))  # runs of "never unstable"
    ranges = [(ks[a], ks[b - 1]) for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1))]
    return StabilityCurve(mode, str(defect), float(nu), ks, g, minimum, ranges)


def small_kR_torsion_gamma_c(kR: float, s: float) -> float:
    """First-order perturbation theory about the rigid rotation u = r (the E = 0 torsional
    ground state without potential): E0 ~ <r|V|r> / <r|r> = -(3/4) a with
    a = s K^2 (1 + nu) / (4 pi), so gamma_c -> (1 + nu) K^4 / (3 a / 4) = 16 pi K^2 / (3 s),
    independent of nu (s > 0 only; for s < 0 the first-order shift is positive: stable)."""
    if s <= 0:
        raise InputError(f"s = {s!r}: the small-kR torsional instability needs s > 0 (five-fold)")
    return 16 * np.pi * kR**2 / (3 * s)
