"""The preconditioner is the straight bundle's Hessian with the slope stiffness of a tilted one; the
preconditioned L-BFGS finds minima."""

import numpy as np
import pytest
from scipy import sparse

from lmpbundle.energy import reference
from lmpbundle.energy.model import Model
from lmpbundle.geometry.bundle import apply_seed, extrude
from lmpbundle.geometry.crosssection import disclination, hexagonal_disk
from lmpbundle.minimize import lbfgs
from lmpbundle.minimize.precondition import (
    BundlePreconditioner,
    first_difference,
    pair_laplacian,
    second_difference,
)


def seeded(defect="5", R=3.0, length_ratio=2.0, gamma=300.0, l0=0.2):
    """A bundle with the n = 1 twist seed of amplitude 0.2 and its model at ``gamma``."""
    b = apply_seed(extrude(disclination(R, defect), R, length_ratio, l0), R, 1, 0.2)
    return b, Model.from_gamma(gamma, R, l0=l0)


def assembled(b, m, shift, omega=0.0):
    """P of lmpbundle.minimize.precondition as one sparse matrix on the flat (N_f, N_v, 2) layout."""
    D, D1 = second_difference(b.n_layers), first_difference(b.n_layers)
    along = (m.B / m.l0**3) * (D.T @ D) + omega * (D1.T @ D1)
    P = sparse.kron(sparse.identity(b.n_filaments), along) + 0.5 * m.eps * sparse.kron(
        sparse.csr_matrix(pair_laplacian(b.pairs, b.n_filaments)), sparse.identity(b.n_layers)
    )
    return sparse.kron(P, sparse.identity(2)) + shift * sparse.identity(2 * b.n_filaments * b.n_layers)


@pytest.mark.fast
def test_preconditioner_inverts_the_assembled_matrix():
    b, m = seeded(defect="7", R=3.0, length_ratio=2.0, gamma=300.0)
    pre = BundlePreconditioner.for_bundle(b, m, shift=0.05)
    assert pre.omega > 0  # the seed is twisted
    v = np.random.default_rng(1).standard_normal(b.xy.size)
    Pv = assembled(b, m, 0.05, pre.omega) @ v
    np.testing.assert_allclose(pre.apply(Pv), v, atol=2e-4 * np.abs(v).max())  # float32 transforms
    # a new B along a sweep, the slope term of the same state
    m2 = Model(B=3 * m.B, eps=m.eps, l0=m.l0)
    np.testing.assert_allclose(
        pre.for_model(m2, shift=0.05).apply(assembled(b, m2, 0.05, pre.omega) @ v),
        v,
        atol=2e-4 * np.abs(v).max(),
    )
    # and of another state: the straight bundle has none
    straight = pre.for_model(m2, shift=0.05, xy=extrude(disclination(3.0, "7"), 3.0, 2.0, 0.2).xy)
    assert straight.omega == 0.0
    np.testing.assert_allclose(straight.apply(assembled(b, m2, 0.05) @ v), v, atol=2e-4 * np.abs(v).max())


@pytest.mark.fast
@pytest.mark.parametrize("tilt", [0.0, 0.2, 0.4])
def test_slope_term_is_the_hessian_of_a_tilted_bundle_along_its_length(tilt):
    # a hexagonal bundle sheared to the uniform slope (tilt, 0); long-wavelength displacements of
    # every filament alike, sin(k z) e: the cohesion's curvature along them (central differences
    # of the numpy reference gradient, averaged over the directions e = x, y) against P's (bending
    # plus omega D1^T D1); the straight bundle's P misses it by orders of magnitude
    b = extrude(hexagonal_disk(3.0), 3.0, 2.0, 0.2)
    z = np.arange(b.n_layers) * b.l0
    xy = b.xy.copy()
    xy[..., 0] += tilt * z
    m = Model(B=1e-4, eps=1.0, l0=b.l0)
    pre = BundlePreconditioner.for_bundle(b.with_xy(xy), m)
    D, D1 = second_difference(b.n_layers).toarray(), first_difference(b.n_layers).toarray()
    for k in (1, 3):
        true = bend = slope = 0.0
        for e in ((1.0, 0.0), (0.0, 1.0)):
            v = np.sin(np.pi * k * z / z[-1])[None, :, None] * np.array(e) * np.ones_like(xy)
            h = 1e-5
            Hv = (
                reference.energy(xy + h * v, b.pairs, m).gradient
                - reference.energy(xy - h * v, b.pairs, m).gradient
            ) / (2 * h)
            true += np.sum(v * Hv)
            u = v.transpose(0, 2, 1)
            bend += m.B / m.l0**3 * np.sum((u @ D.T) ** 2)
            slope += pre.omega * np.sum((u @ D1.T) ** 2)
        if tilt == 0.0:
            assert pre.omega == 0.0 and true == pytest.approx(bend, rel=1e-5)  # bending alone
        else:
            assert 0.7 < true / (bend + slope) < 1.5
            assert true / bend > 100  # the straight bundle's P: orders of magnitude too soft


@pytest.mark.fast
@pytest.mark.parametrize("bending", ["paper", "cosine"])
def test_bending_part_is_the_reference_hessian_of_a_straight_filament(bending):
    # eps = 0: P - shift is the bending Hessian at the straight bundle; check P^-1 (H v + shift v) = v
    # with H v from central differences of the numpy reference gradient
    b = extrude(disclination(2.0, "5"), 2.0, 3.0, 0.2)
    m = Model(B=0.7, eps=0.0, l0=b.l0, bending=bending)
    pre = BundlePreconditioner.for_bundle(b, m)
    shift = 0.01 * m.B / m.l0**3
    v = np.random.default_rng(2).standard_normal(b.xy.shape)
    h = 1e-6
    Hv = (
        reference.energy(b.xy + h * v, b.pairs, m).gradient
        - reference.energy(b.xy - h * v, b.pairs, m).gradient
    ) / (2 * h)
    np.testing.assert_allclose(pre.apply(Hv + shift * v), v, atol=1e-4 * np.abs(v).max())


@pytest.mark.fast
def test_lbfgs_with_the_exact_preconditioner_solves_a_quadratic_in_one_step():
    rng = np.random.default_rng(3)
    Q = rng.standard_normal((30, 30))
    A = Q @ Q.T + 30 * np.eye(30)
    b = rng.standard_normal(30)
    x_star = np.linalg.solve(A, b)
    E_star = -0.5 * b @ x_star

    def fun(x):
        return 0.5 * x @ A @ x - b @ x, A @ x - b

    exact = lbfgs.minimize(
        fun, np.zeros(30), lambda g: np.linalg.solve(A, g), etol=0.0, ftol=1e-10, maxiter=50, maxeval=100
    )
    assert exact.converged and exact.stop_criterion == "force tolerance" and exact.iterations == 1
    np.testing.assert_allclose(exact.x, x_star, rtol=1e-10)
    plain = lbfgs.minimize(fun, np.zeros(30), lambda g: g, etol=0.0, ftol=1e-10, maxiter=500, maxeval=1000)
    assert plain.converged and plain.iterations > 5
    assert plain.E == pytest.approx(E_star, rel=1e-12)


@pytest.mark.fast
def test_lbfgs_rosenbrock_and_its_caps():
    def fun(x):
        a, b = x
        return (1 - a) ** 2 + 100 * (b - a * a) ** 2, np.array(
            [-2 * (1 - a) - 400 * a * (b - a * a), 200 * (b - a * a)]
        )

    res = lbfgs.minimize(
        fun, np.array([-1.2, 1.0]), lambda g: g, etol=0.0, ftol=1e-9, maxiter=1000, maxeval=5000
    )
    assert res.converged and res.E_initial == pytest.approx(24.2)
    np.testing.assert_allclose(res.x, [1.0, 1.0], atol=1e-7)
    capped = lbfgs.minimize(
        fun, np.array([-1.2, 1.0]), lambda g: g, etol=0.0, ftol=1e-9, maxiter=3, maxeval=5000
    )
    assert capped.stop_criterion == "max iterations" and not capped.converged and capped.iterations == 3
    capped = lbfgs.minimize(
        fun, np.array([-1.2, 1.0]), lambda g: g, etol=0.0, ftol=1e-9, maxiter=1000, maxeval=4
    )
    assert capped.stop_criterion == "max force evaluations" and not capped.converged


def test_session_lbfgs_minimum_is_a_minimum_of_the_reference(tmp_path):
    # on the plugin's forces: the record's energies and force norm are the numpy reference's at
    # the returned positions, and L-BFGS started again there finds nothing lower
    from lmpbundle.lammps.session import LammpsSession, minimize_lbfgs
    from lmpbundle.minimize.settings import Minimizer

    b, m = seeded(R=2.0, length_ratio=2.0, gamma=300.0)
    pre = BundlePreconditioner.for_bundle(b, m)
    with LammpsSession(b, m, tmp_path) as session:
        first = minimize_lbfgs(session, b.xy, Minimizer(etol=1e-12), pre)
        again = minimize_lbfgs(session, first.x, Minimizer(etol=1e-12), pre)
    assert first.converged and first.E < first.E_initial
    e = reference.energy(first.x.reshape(b.xy.shape), b.pairs, m)
    assert first.E == pytest.approx(e.E_total, rel=1e-12)
    assert first.fnorm == pytest.approx(np.linalg.norm(e.gradient), rel=1e-8)
    assert again.E >= first.E * (1 - 1e-9)
