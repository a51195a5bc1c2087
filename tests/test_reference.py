import numpy as np
import pytest
from conftest import wrinkled_bundle

from lmpbundle.energy import reference
from lmpbundle.energy.model import Model
from lmpbundle.geometry.bundle import extrude
from lmpbundle.geometry.crosssection import hexagonal_disk


@pytest.mark.fast
def test_parallel_perfect_bundle_has_zero_energy():
    b = extrude(hexagonal_disk(4), 4, 2, 0.2)
    e = reference.energy(b.xy, b.pairs, Model(B=1.0))
    assert abs(e.E_total) < 1e-20
    assert np.abs(e.gradient).max() < 1e-12


@pytest.mark.fast
def test_dilated_lattice_cohesion_by_hand():
    # spacing a: every contact is at distance a, E_coh = (eps/4) * 2 N_pairs * N_v * (a-1)^2
    a, eps = 1.1, 2.5
    cs = hexagonal_disk(4)
    b = extrude(cs, 4, 2, 0.2)
    b = b.with_xy(a * b.xy)
    e = reference.energy(b.xy, b.pairs, Model(B=1.0, eps=eps))
    expected = 0.5 * eps * len(cs.pairs) * b.n_layers * (a - 1) ** 2
    assert e.E_coh == pytest.approx(expected, rel=1e-12)
    assert abs(e.E_bend) < 1e-20


@pytest.mark.fast
def test_continuum_moduli_of_the_implemented_energy_make_Y_R2_over_K_half_of_gamma():
    """Uniform strains of a straight bundle give the Lame constants of the implemented cohesion
    (eps/4 per ordered contact), lambda = mu = sqrt(3) eps / (4 l0); a uniformly bent filament gives
    the bending rigidity B; so Y R^2 / K = gamma / 2 (docs/model.md, "The factor 2")."""
    eps, l0, B, R, s = 1.3, 0.2, 0.7, 4.0, 1e-5
    b = extrude(hexagonal_disk(R), R, 2, l0)
    site_area = np.sqrt(3) / 2  # Delta0^2 per site of the triangular lattice

    def density(strain):  # cohesive energy per volume of the bulk (three pairs per site)
        e = reference.cohesion(b.xy @ (np.eye(2) + strain).T, b.pairs, l0, eps)[0]
        return 3 * e / (b.n_layers * len(b.pairs)) / (site_area * l0)

    lam_plus_mu = density(s * np.eye(2)) / (2 * s**2)  # (1/2)(lambda u_kk^2 + 2 mu u_ij u_ij)
    mu = density(s * np.array([[0.0, 1.0], [1.0, 0.0]])) / (2 * s**2)
    lam = lam_plus_mu - mu
    assert lam == pytest.approx(np.sqrt(3) * eps / (4 * l0), rel=1e-4)
    assert mu == pytest.approx(np.sqrt(3) * eps / (4 * l0), rel=1e-4)
    # one filament bent to curvature kappa: E_bend = (B / 2) kappa^2 per length
    kappa, z = 1e-3, b.z
    xy = np.stack([0.5 * kappa * z**2, np.zeros_like(z)], axis=-1)[None]
    rigidity = 2 * reference.bending(xy, l0, B)[0] / (kappa**2 * (len(z) - 2) * l0)
    assert rigidity == pytest.approx(B, rel=1e-4)
    Y = 4 * mu * (lam + mu) / (lam + 2 * mu)
    K = rigidity / site_area  # Frank constant: bending rigidity per area
    assert Y * R**2 / K == pytest.approx(0.5 * Model(B=B, eps=eps, l0=l0).gamma(R), rel=1e-4)


@pytest.mark.fast
def test_rigid_motion_invariance():
    b = wrinkled_bundle("7", R=3)
    m = Model(B=0.8, eps=1.2)
    e0 = reference.energy(b.xy, b.pairs, m)
    th = 0.7
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    moved = b.xy @ rot.T + np.array([3.2, -1.1])
    e1 = reference.energy(moved, b.pairs, m)
    assert e1.E_bend == pytest.approx(e0.E_bend, rel=1e-12)
    assert e1.E_coh == pytest.approx(e0.E_coh, rel=1e-12)


def _fd_gradient(xy, f, h=1e-6):
    g = np.zeros_like(xy)
    for idx in np.ndindex(xy.shape):
        xp, xm = xy.copy(), xy.copy()
        xp[idx] += h
        xm[idx] -= h
        g[idx] = (f(xp) - f(xm)) / (2 * h)
    return g


@pytest.mark.parametrize("defect", ["5", "7"])
@pytest.mark.parametrize("bending", ["paper", "cosine"])
def test_gradient_matches_finite_differences(defect, bending):
    b = wrinkled_bundle(defect, R=2.0, length_ratio=1.5, seed_n=2)
    m = Model(B=0.9, eps=1.3, l0=b.l0, bending=bending)
    e = reference.energy(b.xy, b.pairs, m)
    fd = _fd_gradient(b.xy, lambda x: reference.energy(x, b.pairs, m).E_total)
    assert np.abs(e.gradient).max() > 1e-3
    assert np.abs(fd - e.gradient).max() / np.abs(e.gradient).max() < 1e-6


@pytest.mark.fast
def test_cosine_variant_is_paper_with_l0():
    # for straight segments of equal length l = l0 the two variants agree exactly
    b = wrinkled_bundle("5", R=3, wrinkle=0.0, A=0.0)
    t = b.with_xy(b.xy + 0.0)
    ep, _ = reference.bending(t.xy, t.l0, 1.0, "paper")
    ec, _ = reference.bending(t.xy, t.l0, 1.0, "cosine")
    assert ep == ec == 0.0
    b = wrinkled_bundle("5", R=3)
    ep, _ = reference.bending(b.xy, b.l0, 1.0, "paper")
    ec, _ = reference.bending(b.xy, b.l0, 1.0, "cosine")
    assert ep != ec and ep == pytest.approx(ec, rel=0.2)


@pytest.mark.fast
def test_windowed_search_equals_exhaustive():
    b = wrinkled_bundle("7", R=3, length_ratio=3, seed_n=3, A=0.4, wrinkle=0.1)
    w = reference.closest_contacts(b.xy, b.pairs, b.l0)
    x = reference.closest_contacts(b.xy, b.pairs, b.l0, exhaustive=True)
    np.testing.assert_array_equal(w.dist, x.dist)
    np.testing.assert_array_equal(w.seg, x.seg)


@pytest.mark.fast
def test_window_certificate_defeats_naive_window():
    # filament 1 runs far from filament 0 except for a sharp excursion two layers away: the
    # closest point of j lies outside a naive +-1 layer window
    l0 = 0.2
    nv = 21
    xy = np.zeros((2, nv, 2))
    xy[1, :, 0] = 1.0
    xy[1, 10, 0] = 3.0  # j bulges away at layer 10
    xy[1, 13, 0] = 0.35  # and comes very close at layer 13
    pairs = np.array([[0, 1]])
    naive = reference.closest_contacts(xy, pairs, l0, window=1, exhaustive=False)
    exact = reference.closest_contacts(xy, pairs, l0, exhaustive=True)
    np.testing.assert_array_equal(naive.dist, exact.dist)
    # the contact of vertex 10 of filament 0 is found on segments around layer 13, 3 layers away
    k = 10
    assert abs(exact.seg[0, k] - 12.5) <= 1.5 and exact.seg[0, k] != k and exact.seg[0, k] != k - 1
    # a plain window of +-1 layers would have missed it
    d_naive = min(np.linalg.norm(np.r_[xy[0, k] - xy[1, m], (k - m) * l0]) for m in (k - 1, k, k + 1))
    assert exact.dist[0, k] < d_naive - 0.1
