"""Preconditioner for minimising a bundle's energy: the Hessian of the straight bundle, with
the slope stiffness of a tilted one.

Around a straight bundle the energy's Hessian in the in-plane displacements is, for x and y alike,

    P = (B / l0^3) I_f (x) D^T D  +  (eps / 2) G (x) I_v  +  omega I_f (x) D1^T D1  +  shift I

* bending (both variants): B (1 - T_n.T_{n+1}) / l_n ~ B theta^2 / (2 l0) with theta ~
  |Delta^2 x| / l0, so B / l0^3 times D^T D, D the (N_v - 2) x N_v second difference along a
  filament;
* cohesion: per neighbour pair and layer the two ordered contacts give eps (delta . n)^2 / 2 for
  a relative displacement delta and pair direction n; averaged over in-plane directions
  (n n^T -> I / 2) that is eps / 2 times G, the graph Laplacian of the pairs;
* slope (zero for a straight bundle): the distance of closest contact |Delta - t (Delta . t)|
  of a filament tilted by the slope t changes at first order with its slope, by -(Delta . t)
  (Delta-hat . delta t), so a tilted state stiffens every filament's slope changes delta t =
  D1 delta x / l0 (D1 the (N_v - 1) x N_v first difference). Averaged over directions and
  filaments: ``omega`` = :func:`slope_stiffness`, (eps / 4) <sum_j (Delta_j . t)^2> / l0^2,
  from the state the minimisation starts at. At long wavelengths it outweighs the bending term
  by orders of magnitude in the twisted states (for a 5-fold bundle at gamma = 25,000, omega
  ~ 5 eps against B / l0^3 ~ 1.6 eps, times (k l0)^2 against (k l0)^4);
* ``shift`` (default eps / 100) lifts the rigid translation and the uniform tilt, which neither
  term holds.

The straight bundle's Hessian has a condition number ~ (L / l0)^4 (long bending modes against
the springs): LAMMPS cg needs 10^4 - 10^5 evaluations at paper size; with P^-1 the L-BFGS of
:mod:`lmpbundle.minimize.lbfgs` needs hundreds. P is diagonal in U (x) V (the eigenvectors of G and
of the along-filament operator (B / l0^3) D^T D + omega D1^T D1, dense ``eigh``), so P^-1 g is
four matrix products (float32: a preconditioner need not be exact, only symmetric positive
definite).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import laplacian

from ..energy.model import Model
from ..errors import require
from ..geometry.bundle import Bundle

# a minimisation checks its P every REBUILD_EVERY iterations and rebuilds it when the slope
# stiffness has moved by more than REBUILD_CHANGE (both minimisers: plugin/bundle_minimize.cpp)
REBUILD_EVERY = 25
REBUILD_CHANGE = 0.25


def first_difference(n: int) -> sparse.csr_matrix:
    """The (n - 1) x n matrix of x_{k+1} - x_k."""
    return sparse.diags([-1.0, 1.0], [0, 1], shape=(n - 1, n), format="csr")


def second_difference(n: int) -> sparse.csr_matrix:
    """The (n - 2) x n matrix of x_{k} - 2 x_{k+1} + x_{k+2}."""
    return sparse.diags([1.0, -2.0, 1.0], [0, 1, 2], shape=(n - 2, n), format="csr")


def pair_laplacian(pairs: np.ndarray, n_filaments: int) -> np.ndarray:
    """Graph Laplacian (N_f, N_f) of the neighbour pairs (each pair once)."""
    p = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    a = sparse.coo_matrix((np.ones(len(p)), (p[:, 0], p[:, 1])), shape=(n_filaments, n_filaments))
    return laplacian((a + a.T).toarray())


def slope_stiffness(xy: np.ndarray, pairs: np.ndarray, l0: float, eps: float) -> float:
    """omega of the module docstring: the mean over filaments f of (eps / 4) sum over f's
    neighbours j of <(Delta . t_f)^2> / l0^2, <> the mean over f's segments n, Delta = x_{f,n} -
    x_{j,n}, t_f = (x_{f,n+1} - x_{f,n}) / l0 (energy / distance^2; 0 for a straight bundle)."""
    xy = np.asarray(xy, float)
    p = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    if xy.shape[1] < 2 or len(p) == 0:
        return 0.0
    t = np.diff(xy, axis=1) / l0  # (N_f, N_v - 1, 2)
    d = xy[p[:, 0], :-1] - xy[p[:, 1], :-1]
    W = np.zeros(len(xy))
    for k in (0, 1):  # each pair in the sums of both its filaments, each with its own slope
        W += np.bincount(
            p[:, k], (np.einsum("psk,psk->ps", d, t[p[:, k]]) ** 2).mean(axis=1), minlength=len(xy)
        )
    return float(0.25 * eps * W.mean() / l0**2)


@dataclass(frozen=True)
class BundlePreconditioner:
    """P^-1 of the module docstring for gradients of shape (N_f, N_v, 2) (or flat)."""

    U: np.ndarray  # (N_f, N_f) eigenvectors of G, float32
    lam: np.ndarray  # (N_f,) eigenvalues of G
    pairs: np.ndarray  # (n_pairs, 2) the neighbour pairs (for the slope term)
    bend: np.ndarray  # (N_v, N_v) D^T D
    slope: np.ndarray  # (N_v, N_v) D1^T D1
    V: np.ndarray  # (N_v, N_v) eigenvectors of (B / l0^3) D^T D + omega D1^T D1, float32
    inverse: np.ndarray  # (N_f, N_v) 1 / (eps/2 lam_i + nu_j + shift), nu_j V's eigenvalues, float32
    omega: float = 0.0
    model: Model | None = None  # the stiffnesses P was built for
    shift: float = 0.0

    @classmethod
    def for_bundle(
        cls, bundle: Bundle, model: Model, shift: float | None = None, xy: np.ndarray | None = None
    ) -> BundlePreconditioner:
        """P of ``bundle`` under ``model``, its slope term at ``xy`` (default: the bundle's own)."""
        lam, U = np.linalg.eigh(pair_laplacian(bundle.pairs, bundle.n_filaments))
        D, D1 = second_difference(bundle.n_layers), first_difference(bundle.n_layers)
        nv = bundle.n_layers
        empty = np.zeros((len(lam), nv), np.float32)
        return cls(
            U.astype(np.float32),
            np.clip(lam, 0, None),
            np.asarray(bundle.pairs, dtype=np.int64).reshape(-1, 2),
            (D.T @ D).toarray(),
            (D1.T @ D1).toarray(),
            np.eye(nv, dtype=np.float32),
            empty,
        ).for_model(model, shift, bundle.xy if xy is None else xy)

    def for_model(
        self, model: Model, shift: float | None = None, xy: np.ndarray | None = None
    ) -> BundlePreconditioner:
        """The same bundle with the stiffnesses of ``model`` (a new B along a sweep) and, given a
        state ``xy`` (N_f, N_v, 2), its slope term (else the slope term kept)."""
        shift = (0.01 * model.eps or 0.01 * model.B / model.l0**3) if shift is None else shift
        require(np.isfinite(shift) and shift > 0, "preconditioner shift", shift, "> 0 (or eps > 0 or B > 0)")
        omega = self.omega if xy is None else slope_stiffness(xy, self.pairs, model.l0, model.eps)
        nu, V = np.linalg.eigh(model.B / model.l0**3 * self.bend + omega * self.slope)
        diag = 0.5 * model.eps * self.lam[:, None] + np.clip(nu, 0, None)[None, :] + shift
        return replace(
            self,
            V=V.astype(np.float32),
            inverse=(1.0 / diag).astype(np.float32),
            omega=omega,
            model=model,
            shift=shift,
        )

    def rebuilt(self, xy: np.ndarray) -> BundlePreconditioner | None:
        """P with the slope stiffness of the state ``xy`` if it differs from this P's by more
        than REBUILD_CHANGE (relative to the larger of omega and the shift), else None."""
        assert self.model is not None
        omega = slope_stiffness(xy, self.pairs, self.model.l0, self.model.eps)
        if abs(omega - self.omega) <= REBUILD_CHANGE * max(self.omega, self.shift):
            return None
        return self.for_model(self.model, self.shift, xy)

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.U.shape[0], self.V.shape[0], 2)

    def apply(self, g: np.ndarray) -> np.ndarray:
        """P^-1 g, same shape as g (float64)."""
        gc = np.asarray(g, dtype=np.float32).reshape(self.shape).transpose(2, 0, 1)  # (2, N_f, N_v)
        modes = self.U.T @ gc @ self.V
        modes *= self.inverse
        return (self.U @ modes @ self.V.T).transpose(1, 2, 0).astype(np.float64).reshape(np.shape(g))
