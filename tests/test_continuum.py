"""Continuum linear stability against closed forms, perturbation theory and resolution."""

import json
import subprocess
import sys

import numpy as np
import pytest
from scipy import optimize, special

from lmpbundle.errors import InputError
from lmpbundle.theory import continuum as cn
from lmpbundle.theory.materials import filvk


def _bessel_root(nu):
    """Smallest q > 0 with q J1'(q) + nu J1(q) = 0."""

    def f(q):
        return q * special.jvp(1, q) + nu * special.jv(1, q)

    qs = np.linspace(0.05, 6, 600)
    k = np.flatnonzero(np.sign(f(qs[:-1])) != np.sign(f(qs[1:])))[0]
    return optimize.brentq(f, qs[k], qs[k + 1], xtol=1e-15)


@pytest.mark.fast
@pytest.mark.parametrize("nu", [-0.5, 0.0, 1 / 3, 0.9])
def test_free_splay_ground_state_is_the_bessel_eigenvalue(nu):
    q = _bessel_root(nu)
    gs = cn.ground_state(0.0, 0.0, cn.boundary_beta("splay", nu))
    assert gs.E == pytest.approx(q**2 / 2, rel=1e-10)
    assert gs.nodes_in_interior == 0
    # the eigenfunction is J1(q r) (normalised to its maximum)
    r = np.exp(gs.t)
    ref = special.jv(1, q * r)
    np.testing.assert_allclose(gs.u, ref / ref[np.argmax(np.abs(ref))], atol=1e-8)


@pytest.mark.fast
def test_free_torsion_ground_state_is_the_rigid_rotation():
    gs = cn.ground_state(0.0, 0.0, cn.boundary_beta("torsion", 0.3))
    assert abs(gs.E) < 1e-10
    np.testing.assert_allclose(gs.u, np.exp(gs.t), atol=1e-9)  # u = r


@pytest.mark.fast
@pytest.mark.parametrize("mode, c", [("splay", 0.7), ("torsion", -2.5)])
def test_constant_potential_shifts_the_eigenvalue(mode, c):
    beta = cn.boundary_beta(mode, 1 / 3)
    assert cn.ground_state(0.0, c, beta).E == pytest.approx(cn.ground_state(0.0, 0.0, beta).E + c, abs=1e-10)


def test_resolution_convergence_of_ground_state_and_minimum():
    p, q = cn.potential_coefficients("splay", -np.pi / 3, 20.0, 1 / 3)
    E = [cn.ground_state(p, q, 1 / 3, cn.Grid(n)).E for n in (16, 32, 48, 64, 80, 200)]
    err = np.abs(np.array(E[:-1]) - E[-1])
    assert np.all(np.diff(err) < 0) and err[-1] < 1e-9 * abs(E[-1])  # spectral convergence
    mins = [cn.stability_curve("splay", "7", 10, 40, 12, grid=cn.Grid(n)).minimum for n in (64, 128)]
    assert mins[0][1] == pytest.approx(mins[1][1], rel=1e-8)
    assert mins[0][0] == pytest.approx(mins[1][0], rel=1e-5)


@pytest.mark.fast
@pytest.mark.parametrize("kR", [0.003, 0.01, 0.03])
def test_small_kR_torsion_matches_first_order_perturbation_theory(kR):
    s = np.pi / 3
    exact = cn.gamma_c("torsion", "5", kR)
    approx = cn.small_kR_torsion_gamma_c(kR, s)  # = 16 (kR)^2 for s = pi/3
    assert approx == pytest.approx(16 * kR**2, rel=1e-12)
    assert exact == pytest.approx(approx, rel=2 * kR**2 + 1e-9)  # second order is O((kR)^2)
    for nu in (-0.3, 0.6):  # independent of nu at first order
        assert cn.gamma_c("torsion", "5", kR, nu=nu) == pytest.approx(approx, rel=2 * kR**2 + 1e-9)


@pytest.mark.fast
def test_charge_signs_decide_which_modes_go_unstable():
    # five-fold: splay potential is repulsive everywhere -> never unstable
    assert all(cn.gamma_c("splay", "5", k) is None for k in (0.1, 1, 10, 50))
    # seven-fold torsion: first-order shift positive -> stable at small kR
    assert cn.gamma_c("torsion", "7", 0.1) is None
    curve = cn.stability_curve("splay", "7", 1, 60, 40)
    assert curve.minimum is not None and curve.stable_ranges[0][0] == 1


@pytest.mark.fast
def test_invalid_arguments_give_clear_errors():
    with pytest.raises(InputError, match="kR"):
        cn.gamma_c("splay", "7", 0.0)
    with pytest.raises(InputError, match="nu.*-1 < nu < 1"):
        cn.gamma_c("splay", "7", 1.0, nu=1.0)
    with pytest.raises(InputError, match="mode.*splay or torsion"):
        cn.gamma_c("bend", "7", 1.0)
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            "from lmpbundle.cli import main; main()",
            "stability",
            "--defect",
            "7",
            "--mode",
            "splay",
            "--kR-min",
            "-1",
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2 and "kR-min" in proc.stderr


def test_stability_cli_json_and_plot(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            "from lmpbundle.cli import main; main()",
            "stability",
            "--defect",
            "7",
            "--mode",
            "splay",
            "--kR-min",
            "5",
            "--kR-max",
            "50",
            "--points",
            "15",
            "--json",
            "--plot",
            str(tmp_path / "map.png"),
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    out = json.loads(proc.stdout)
    assert len(out["curve"]) == 15 and out["curve"][0][1] is None
    direct = cn.stability_curve("splay", "7", 5, 50, 15).minimum
    assert out["min"]["gamma_c"] == pytest.approx(direct[1], rel=1e-12)
    assert (tmp_path / "map.png").stat().st_size > 10000 and (tmp_path / "map.pdf").exists()


@pytest.mark.fast
def test_filvk_units():
    # the same numbers in different units give the same gamma
    a = filvk("1.4 nm", "10 nm", "4e-26 J*m", "0.8 eV/nm", "0.2 nm")
    b = filvk("14 angstrom", "0.01 um", "4e-17 J*nm", "1.2817e-10 J/m", "2 angstrom")
    assert a == pytest.approx(b, rel=1e-4)
    expected = (0.8 * 1.602176634e-19 / 1e-9) / (0.2e-9) ** 2 * (10e-9) ** 2 * (1.4e-9) ** 2 / 4e-26
    assert a == pytest.approx(expected, rel=1e-9)
    with pytest.raises(InputError, match="bending.*dimension"):
        filvk("1 nm", "10 nm", "4e-26 J", "1 eV/nm", "0.2 nm")
