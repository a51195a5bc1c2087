"""Model parameters of the discrete filament model (docs/model.md sections 1 and 3).

Units: Delta0 = 1. ``gamma = 2 eps R^2 Delta0^2 / (B l0)`` is the fil-vK number.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import require
from ..geometry.bundle import validate_l0

BENDING_VARIANTS = ("paper", "cosine")
DELTA0 = 1.0


def bending_from_gamma(gamma: float, eps: float, R: float, l0: float) -> float:
    """Bending stiffness B (eps Delta0^3 units) that gives the fil-vK number ``gamma`` for
    cohesive stiffness ``eps`` and radius ``R`` (Delta0)."""
    require(np.isfinite(gamma) and gamma > 0, "gamma", gamma, "gamma > 0")
    require(np.isfinite(eps) and eps > 0, "eps", eps, "eps > 0 (gamma = 2 eps R^2 / (B l0))")
    return 2.0 * eps * R**2 * DELTA0**2 / (gamma * l0)


def gamma_from_bending(B: float, eps: float, R: float, l0: float) -> float:
    return 2.0 * eps * R**2 * DELTA0**2 / (B * l0)


@dataclass(frozen=True)
class Model:
    """Stiffnesses: cohesion ``eps``, bending ``B``, layer spacing ``l0`` and bending variant.

    ``paper``: E_b = B sum (1 - T_n.T_{n+1}) / l_n (first segment's length);
    ``cosine``: the same with l_n replaced by l0 (LAMMPS ``angle_style cosine``, K = B / l0).
    """

    B: float
    eps: float = 1.0
    l0: float = 0.2
    bending: str = "paper"

    def __post_init__(self):
        require(np.isfinite(self.eps) and self.eps >= 0, "eps", self.eps, "eps >= 0")
        require(np.isfinite(self.B) and self.B >= 0, "B", self.B, "B >= 0")
        validate_l0(self.l0)
        require(self.bending in BENDING_VARIANTS, "bending", self.bending, " or ".join(BENDING_VARIANTS))

    @classmethod
    def from_gamma(cls, gamma: float, R: float, eps: float = 1.0, l0: float = 0.2, bending: str = "paper"):
        return cls(bending_from_gamma(gamma, eps, R, l0), eps, l0, bending)

    def gamma(self, R: float) -> float:
        return gamma_from_bending(self.B, self.eps, R, self.l0)

    @property
    def angle_coefficient(self) -> float:
        """LAMMPS's ``angle_coeff`` K of this bending: :func:`angle_coefficient`."""
        return angle_coefficient(self.B, self.l0, self.bending)


def angle_coefficient(B: float, l0: float, bending: str) -> float:
    """The ``angle_coeff 1 K`` of bending stiffness ``B`` (the one definition; the decks call
    it, :mod:`lmpbundle.lammps.decks`): K = B for ``paper`` (``angle_style bundle/bend`` divides by
    the segment length itself), K = B / l0 for ``cosine``."""
    return B if bending == "paper" else B / l0


def energy_at_bending(E_bend: float, E_coh: float, B: float, B_other: float) -> float:
    """E_total of a fixed configuration (bending ``E_bend`` at stiffness ``B``, cohesion
    ``E_coh``) re-evaluated at stiffness ``B_other``: E_bend is linear in B."""
    return E_coh + (B_other / B) * E_bend if B > 0 else E_coh


def metastable_previous(prev: dict, cur: dict, rtol: float = 1e-9) -> bool:
    """True if step ``cur``'s configuration, evaluated at the previous step's B, is lower than
    the previous minimum: then the previous step was not the lowest state reachable at its B
    (a metastable branch), because a true minimum's energy is non-decreasing in B
    (dE_total/dB = E_bend / B >= 0). Records need ``B``, ``E_total``, ``E_bend``, ``E_coh``;
    ``rtol`` is relative to |E_total| of the previous step."""
    e = energy_at_bending(cur["E_bend"], cur["E_coh"], cur["B"], prev["B"])
    return bool(e < prev["E_total"] - rtol * max(abs(prev["E_total"]), 1e-300))
