"""Observables with answers fixed by geometry: tilt, K_eff, reversals, centreline curvature."""

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import wrinkled_bundle

from lmpbundle.analysis import observables as an
from lmpbundle.geometry.bundle import apply_seed, extrude, mean_tilt
from lmpbundle.geometry.crosssection import disclination, hexagonal_disk
from lmpbundle.lammps.datafiles import write_bundle


def _rotated(cs, R, omega, length_ratio=1.0, l0=0.2):
    b = extrude(cs, R, length_ratio, l0)
    phi = omega * b.z
    c, s = np.cos(phi)[None], np.sin(phi)[None]
    x, y = b.xy[..., 0], b.xy[..., 1]
    return b.with_xy(np.stack([c * x - s * y, s * x + c * y], axis=-1))


@pytest.mark.fast
def test_rigid_uniform_tilt_gives_its_angle_and_zero_keff():
    cs = disclination(4, "5")
    b = extrude(cs, 4, 2.0, 0.2)
    slope = np.array([0.3, -0.1])
    xy = b.xy + b.z[None, :, None] * slope[None, None, :]
    assert mean_tilt(xy, 0.2) == pytest.approx(np.arctan(np.hypot(*slope)), rel=1e-13)
    assert an.mean_dtheta(xy, 0.2) == pytest.approx(0.0, abs=1e-7)
    # the whole bundle leans by that angle: its centreline tilts with every filament
    assert an.centreline_tilt(an.centreline(xy), 0.2) == pytest.approx(np.arctan(np.hypot(*slope)), rel=1e-13)
    K, totals = an.keff(xy, 0.2)
    # the projection along a common tangent is an affine map of the (flat) layer: K_eff = 0
    np.testing.assert_allclose(K[~np.isnan(K)], 0.0, atol=1e-9)
    np.testing.assert_allclose(totals, 0.0, atol=1e-9)


@pytest.mark.fast
def test_parallel_bundle_has_zero_keff_at_every_interior_vertex():
    cs = hexagonal_disk(5)
    K, totals = an.keff(extrude(cs, 5, 1.0, 0.2).xy, 0.2)
    interior = ~np.isnan(K)
    assert interior.sum() > 0.5 * K.size
    np.testing.assert_allclose(K[interior], 0.0, atol=1e-10)
    np.testing.assert_allclose(totals, 0.0, atol=1e-10)


@pytest.mark.fast
def test_uniform_double_twist_keff_approaches_three_omega_squared():
    R = 10
    cs = hexagonal_disk(R)
    r = np.linalg.norm(cs.positions, axis=1)
    errors = []
    for omega in (0.02, 0.01, 0.005):
        b = _rotated(cs, R, omega)
        K, _ = an.keff(b.xy, b.l0)
        inner = K[r < R / 2, b.n_layers // 2]
        errors.append(np.max(np.abs(inner / (3 * omega**2) - 1)))
    assert errors[-1] < 3e-3
    assert errors[0] > errors[1] > errors[2]  # converges as Omega R -> 0


@pytest.mark.fast
def test_counter_twist_pattern_has_negative_keff_between_the_domains():
    R = 10
    cs = hexagonal_disk(R)
    b = extrude(cs, R, 1.0, 0.2)
    x, y = cs.positions.T
    tm, dt = 0.1, 0.2
    tx = tm + dt * (0.25 - y**2 / R**2)
    ty = dt * x * y / R**2
    xy = b.xy + b.z[None, :, None] * np.stack([tx, ty], axis=-1)[:, None, :]
    K, _ = an.keff(xy, 0.2)
    mid = K[:, b.n_layers // 2]
    between = (np.abs(y) < 1.5) & (np.abs(x) < 3)
    assert np.all(mid[between] < 0)
    # continuum formula: K = (1/2)[d_xx(ty^2) + d_yy(tx^2) - 2 d_xy(tx ty)] at the centre
    # tx ty = dt x y (tm + dt (1/4 - y^2/R^2)) / R^2 -> d_xy at 0 = dt (tm + dt/4) / R^2
    # tx^2 -> d_yy at 0 = 2 (-2 dt / R^2)(tm + dt/4);  ty^2 -> d_xx = 0 at y = 0
    k0 = 0.5 * (-4 * dt / R**2 * (tm + dt / 4) - 2 * dt * (tm + dt / 4) / R**2)
    centre = np.argmin(np.hypot(x, y))
    assert mid[centre] == pytest.approx(k0, rel=0.05)


@pytest.mark.fast
@pytest.mark.parametrize("n", [0, 1, 2, 3, 5])
def test_seeds_with_n_reversals_are_counted_as_n(n):
    b = apply_seed(extrude(disclination(5, "5"), 5, 8.0, 0.2), 5, n, 0.2)
    assert an.twist_reversals(b.xy, b.l0) == n


@pytest.mark.fast
def test_centreline_curvature_of_a_bent_bundle():
    cs = hexagonal_disk(3)
    b = extrude(cs, 3, 4.0, 0.1)
    kappa = 0.02
    z = b.z - b.length / 2
    bend = np.sqrt(1 / kappa**2 - z**2) - 1 / kappa  # an arc of radius 1/kappa in x-z
    xy = b.xy + np.stack([bend, 0 * bend], axis=-1)[None]
    k = an.centreline_curvature(xy, b.l0)
    np.testing.assert_allclose(k[2:-2], kappa, rtol=1e-4)


def test_analyze_cli_json(tmp_path):
    b = apply_seed(extrude(disclination(3, "5"), 3, 2.0, 0.2), 3, 1, 0.2)
    write_bundle(b, tmp_path / "b.data")
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            "from lmpbundle.cli import main; main()",
            "analyze",
            str(tmp_path / "b.data"),
            "--json",
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    out = json.loads(proc.stdout)
    assert out["reversals"] == 1
    assert out["mean_tilt_deg"] == pytest.approx(np.degrees(mean_tilt(b.xy, 0.2)), rel=1e-12)
    assert len(out["keff_layer_total"]) == b.n_layers and len(out["keff_mid"]) == b.n_filaments
    boundary = disclination(3, "5").boundary_mask()
    assert all(out["keff_mid"][i] is None for i in np.flatnonzero(boundary))


@pytest.mark.fast
def test_twist_and_splay_of_linear_fields_are_exact():
    p = disclination(6, "5").positions
    omega, a = 0.03, 0.1
    t = np.stack([-omega * p[:, 1] + a * p[:, 0], omega * p[:, 0] + a * p[:, 1]], axis=1)
    dtw, spl = an.layer_twist_splay(p, t)
    np.testing.assert_allclose(dtw, 2 * omega, atol=1e-12)
    np.testing.assert_allclose(spl, 2 * a, atol=1e-12)


@pytest.mark.fast
def test_double_twist_bundle_has_twist_density_two_omega_and_no_splay():
    R, omega = 8, 0.01
    cs = hexagonal_disk(R)
    b = _rotated(cs, R, omega)
    mid = b.n_layers // 2
    dtw, spl = an.twist_splay(b.xy, b.l0, [mid])
    inner = np.linalg.norm(cs.positions, axis=1) < R / 2
    # t_perp = Omega r phi_hat / sqrt(1 + Omega^2 r^2): 2 Omega up to O((Omega R)^2)
    np.testing.assert_allclose(dtw[inner, 0], 2 * omega, rtol=2e-3)
    np.testing.assert_allclose(spl[inner, 0], 0.0, atol=1e-9)


@pytest.mark.fast
def test_equivalent_surface_of_double_twist_is_a_dome_with_the_layer_keff(tmp_path):
    import meshio

    from lmpbundle.analysis.surface import equivalent_surface, write_mesh

    R, omega = 10, 0.04
    b = _rotated(hexagonal_disk(R), R, omega, length_ratio=0.2)
    mid = b.n_layers // 2
    T = an.vertex_tangents(b.xy, b.l0)[:, mid]
    s = equivalent_surface(b.xy[:, mid], T, b.pairs)
    assert s.converged and s.strain < 1e-8
    K, _ = an.layer_keff(b.xy[:, mid], T)
    # the mesh is the lattice's: NaN exactly on the rim sites (the hull and the notches of the cut)
    cs = hexagonal_disk(R)
    inner = ~cs.boundary_mask()
    np.testing.assert_array_equal(np.isfinite(s.K), inner)
    # angles from the 3D mesh equal the angles from the rest lengths
    np.testing.assert_allclose(s.K[inner], K[inner], rtol=1e-6, atol=1e-9)
    X = s.vertices  # least-squares sphere through the mesh
    A = np.column_stack([2 * X, np.ones(len(X))])
    c = np.linalg.lstsq(A, (X**2).sum(axis=1), rcond=None)[0]
    curvature = 1 / (c[3] + c[:3] @ c[:3])
    assert curvature == pytest.approx(np.nanmedian(K), rel=0.1)
    assert np.ptp(X[:, 2]) > 0.2 * R  # it domes rather than staying flat
    mesh = meshio.read(write_mesh(s, tmp_path / "surface.ply"))
    np.testing.assert_allclose(mesh.points, X, atol=1e-12)
    assert mesh.cells_dict["triangle"].shape == s.faces.shape
    np.testing.assert_allclose(mesh.point_data["K_eff"], np.nan_to_num(s.K))
    assert len(meshio.read(write_mesh(s, tmp_path / "surface.obj")).points) == len(X)


def test_equivalent_surface_of_a_twisted_sevenfold_layer_relaxes():
    """The 7-fold cut edge has notches that the layer's Delaunay triangulation spans with pairs
    not in contact; on the contact mesh (the neighbour pairs' triangles) the lengths are met."""
    from lmpbundle.analysis.surface import equivalent_surface
    from lmpbundle.geometry.crosssection import boundary_mask

    b = wrinkled_bundle(defect="7", R=3.0, seed_n=0, A=1.0, wrinkle=0.0)
    mid = b.n_layers // 2
    T = an.vertex_tangents(b.xy, b.l0)[:, mid]
    tri, _ = an.layer_triangulation(b.xy[:, mid])
    e = np.concatenate([tri.simplices[:, [0, 1]], tri.simplices[:, [1, 2]]])
    assert an.contact_lengths(b.xy[:, mid], T, e[:, 0], e[:, 1]).max() > 1.7  # Delaunay: non-contacts
    s = equivalent_surface(b.xy[:, mid], T, b.pairs)
    assert s.converged and s.strain < 1e-9
    assert len(s.faces) == len(b.pairs) - b.n_filaments + 1  # a disk: Euler
    np.testing.assert_array_equal(np.isnan(s.K), boundary_mask(b.pairs, b.n_filaments))


def test_tilt_fit_recovers_known_parameters_with_honest_errors():
    from lmpbundle.analysis.fits import fit_tilt, tilt_model

    rng = np.random.default_rng(7)
    gamma = np.geomspace(50, 5e4, 30)
    true = np.array([0.35, 800.0, 300.0])
    sigma = 2e-3
    pulls = []
    for _ in range(25):
        theta = tilt_model(gamma, *true) + rng.normal(0, sigma, len(gamma))
        f = fit_tilt(gamma, theta, sigma=np.full(len(gamma), sigma))
        est = np.array([f.theta0, f.zeta, f.gamma_c])
        err = np.array([f.theta0_err, f.zeta_err, f.gamma_c_err])
        assert np.all(np.abs(est - true) < 5 * err)
        pulls.append((est - true) / err)
    pulls = np.array(pulls)
    assert np.all(np.abs(pulls.mean(axis=0)) < 0.6)  # unbiased
    assert np.all((pulls.std(axis=0) > 0.6) & (pulls.std(axis=0) < 1.5))  # errors are 1-sigma


@pytest.mark.fast
def test_power_law_fit_recovers_the_exponent():
    from lmpbundle.analysis.fits import fit_power_law

    x = np.array([1.0, 2.0, 4.0, 8.0])
    law = fit_power_law(x, 3.0 * x**-1.5)
    assert law.exponent == pytest.approx(-1.5, rel=1e-12)
    assert law.prefactor == pytest.approx(3.0, rel=1e-12)
    assert law.exponent_err < 1e-10


@pytest.mark.fast
def test_map_layers_include_the_middle_layer():
    assert list(an.map_layers(41)) == [10, 20, 30]
    assert an.map_layers(4).tolist() == [1, 2]
