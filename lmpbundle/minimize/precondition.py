"""Preconditioner for minimising a bundle's energy: the Hessian of the straight bundle.

Around a straight bundle the energy's Hessian in the in-plane displacements is, for x and y alike,

    P = (B / l0^3) I_f (x) D^T D  +  (eps / 2) G (x) I_v  +  shift I

* bending (both variants): B (1 - T_n.T_{n+1}) / l_n ~ B theta^2 / (2 l0) with theta ~
  |Delta^2 x| / l0, so B / l0^3 times D^T D, D the (N_v - 2) x N_v second difference along a
  filament;
* cohesion: per neighbour pair and layer the two ordered contacts give eps (delta . n)^2 / 2 for
  a relative displacement delta and pair direction n; averaged over in-plane directions
  (n n^T -> I / 2) that is eps / 2 times G, the graph Laplacian of the pairs;
* ``shift`` (default eps / 100) lifts the rigid translation and the uniform tilt, which neither
  term holds.

The straight bundle's Hessian has a condition number ~ (L / l0)^4 (long bending modes against
the springs): LAMMPS cg needs 10^4 - 10^5 evaluations at paper size; with P^-1 the L-BFGS of
:mod:`lmpbundle.minimize.lbfgs` needs hundreds. P is diagonal in U (x) V (the eigenvectors of G and of
D^T D, dense ``eigh`` once), so P^-1 g is four matrix products (float32: a preconditioner
need not be exact, only symmetric positive definite).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import laplacian

from ..energy.model import Model
from ..errors import require
from ..geometry.bundle import Bundle


def second_difference(n: int) -> sparse.csr_matrix:
    """The (n - 2) x n matrix of x_{k} - 2 x_{k+1} + x_{k+2}."""
    return sparse.diags([1.0, -2.0, 1.0], [0, 1, 2], shape=(n - 2, n), format="csr")


def pair_laplacian(pairs: np.ndarray, n_filaments: int) -> np.ndarray:
    """Graph Laplacian (N_f, N_f) of the neighbour pairs (each pair once)."""
    p = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    a = sparse.coo_matrix((np.ones(len(p)), (p[:, 0], p[:, 1])), shape=(n_filaments, n_filaments))
    return laplacian((a + a.T).toarray())


@dataclass(frozen=True)
class BundlePreconditioner:
    """P^-1 of the module docstring for gradients of shape (N_f, N_v, 2) (or flat)."""

    U: np.ndarray  # (N_f, N_f) eigenvectors of G, float32
    V: np.ndarray  # (N_v, N_v) eigenvectors of D^T D, float32
    lam: np.ndarray  # (N_f,) eigenvalues of G
    mu: np.ndarray  # (N_v,) eigenvalues of D^T D
    inverse: np.ndarray  # (N_f, N_v) 1 / (eps/2 lam_i + B/l0^3 mu_j + shift), float32

    @classmethod
    def for_bundle(cls, bundle: Bundle, model: Model, shift: float | None = None) -> BundlePreconditioner:
        lam, U = np.linalg.eigh(pair_laplacian(bundle.pairs, bundle.n_filaments))
        D = second_difference(bundle.n_layers)
        mu, V = np.linalg.eigh((D.T @ D).toarray())
        empty = np.zeros((len(lam), len(mu)), np.float32)
        return cls(
            U.astype(np.float32), V.astype(np.float32), np.clip(lam, 0, None), np.clip(mu, 0, None), empty
        ).for_model(model, shift)

    def for_model(self, model: Model, shift: float | None = None) -> BundlePreconditioner:
        """The same bundle with the stiffnesses of ``model`` (a new B along a sweep)."""
        shift = (0.01 * model.eps or 0.01 * model.B / model.l0**3) if shift is None else shift
        require(np.isfinite(shift) and shift > 0, "preconditioner shift", shift, "> 0 (or eps > 0 or B > 0)")
        diag = 0.5 * model.eps * self.lam[:, None] + model.B / model.l0**3 * self.mu[None, :] + shift
        return replace(self, inverse=(1.0 / diag).astype(np.float32))

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.U.shape[0], self.V.shape[0], 2)

    def apply(self, g: np.ndarray) -> np.ndarray:
        """P^-1 g, same shape as g (float64)."""
        gc = np.asarray(g, dtype=np.float32).reshape(self.shape).transpose(2, 0, 1)  # (2, N_f, N_v)
        modes = self.U.T @ gc @ self.V
        modes *= self.inverse
        return (self.U @ modes @ self.V.T).transpose(1, 2, 0).astype(np.float64).reshape(np.shape(g))
