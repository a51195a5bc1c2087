"""The fil-vK number of real materials (docs/model.md section 7), with units through pint.

gamma ~ (eps / sigma^2) R^2 d^2 / B: cohesion per length eps over the squared cohesive range
sigma is the inter-filament spring constant per length, d the filament diameter (the spacing
Delta0), R the bundle radius and B the bending stiffness. The material classes below are
order-of-magnitude ranges from the literature values quoted in their notes; the gamma range is
the smallest and largest value over the corners of the input ranges.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import pint

from ..errors import InputError

ureg: pint.UnitRegistry = pint.UnitRegistry()
_DIMENSIONS = {
    "diameter": "[length]",
    "radius": "[length]",
    "bending": "[energy] * [length]",
    "cohesion": "[energy] / [length]",
    "range": "[length]",
}


def quantity(field: str, value) -> pint.Quantity:
    """Parse ``value`` ("1.4 nm", "4e-26 J*m", a pint Quantity) and check its dimension."""
    try:
        q = ureg.Quantity(value) if isinstance(value, str) else value
    except (
        pint.errors.UndefinedUnitError,
        pint.errors.DefinitionSyntaxError,
        ValueError,
        AttributeError,
    ) as exc:
        raise InputError(f"{field} = {value!r} is invalid: {exc}; allowed a number with units") from None
    if not isinstance(q, pint.Quantity) or not q.check(_DIMENSIONS[field]):
        raise InputError(
            f"{field} = {value!r} is invalid: allowed a quantity of dimension {_DIMENSIONS[field]}"
        )
    if not q.magnitude > 0:
        raise InputError(f"{field} = {value!r} is invalid: allowed > 0")
    return q


def filvk(diameter, radius, bending, cohesion, range_) -> float:
    """gamma = (eps / sigma^2) R^2 d^2 / B (dimensionless)."""
    d, R = quantity("diameter", diameter), quantity("radius", radius)
    B, eps, sigma = quantity("bending", bending), quantity("cohesion", cohesion), quantity("range", range_)
    return float(((eps / sigma**2) * R**2 * d**2 / B).to("dimensionless").magnitude)


@dataclass(frozen=True)
class MaterialClass:
    name: str
    diameter: tuple[str, str]
    radius: tuple[str, str]
    bending: tuple[str, str]
    cohesion: tuple[str, str]
    range_: tuple[str, str]
    note: str

    def gamma_range(self) -> tuple[float, float]:
        vals = [
            filvk(*c)
            for c in itertools.product(self.diameter, self.radius, self.bending, self.cohesion, self.range_)
        ]
        return min(vals), max(vals)


MATERIALS = (
    MaterialClass(
        "carbon nanotubes (SWNT ropes)",
        ("1.2 nm", "1.5 nm"),
        ("5 nm", "20 nm"),
        ("4e-26 J*m", "4e-25 J*m"),
        ("0.5 eV/nm", "1 eV/nm"),
        ("0.1 nm", "0.3 nm"),
        "B = k_B T l_p with l_p ~ 10-100 um; van der Waals cohesion ~ 0.5-1 eV/nm",
    ),
    MaterialClass(
        "DNA (condensed bundles, toroids)",
        ("2 nm", "2.5 nm"),
        ("15 nm", "50 nm"),
        ("2e-28 J*m", "2.1e-28 J*m"),
        ("0.4e-12 J/m", "4e-12 J/m"),
        ("0.2 nm", "0.5 nm"),
        "l_p = 50 nm; condensation ~ 0.03-0.3 k_B T per base pair; hydration range",
    ),
    MaterialClass(
        "microtubules (depletion or crosslinked bundles)",
        ("25 nm", "25 nm"),
        ("50 nm", "500 nm"),
        ("4e-24 J*m", "2e-23 J*m"),
        ("4e-15 J/m", "4e-14 J/m"),
        ("5 nm", "20 nm"),
        "l_p ~ 1-5 mm; depletion attraction ~ 1-10 k_B T per um",
    ),
    MaterialClass(
        "polymer microfibres (electrospun, in contact)",
        ("1 um", "10 um"),
        ("10 um", "100 um"),
        ("5e-17 J*m", "5e-13 J*m"),
        ("5e-9 J/m", "5e-8 J/m"),
        ("1 nm", "10 nm"),
        "B = E pi d^4 / 64 with E ~ 1-3 GPa; adhesion ~ 0.05 J/m^2 over a contact width ~ 0.1 d",
    ),
)
MACROSCOPIC_NOTE = "macroscopic filaments in contact (ropes, hair, cables): gamma ~ N_f (number of filaments)"
