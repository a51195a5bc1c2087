"""Bundles: a cross-section extruded on fixed z-layers, with optional twist seeds.

Vertex (i, n) of filament i (0-based here) sits at height z_n = n l0, n = 0..N_v-1, with
N_v = round(L / l0) + 1. Positions are stored as ``xy`` of shape ``(N_f, N_v, 2)``.

Twist seed, our convention: layer n is rotated about the bundle axis by phi(z_n) with
r dphi/dz = t_phi(r, z) = A (r / R) cos(n_seed pi z / L), i.e.
phi(z) = (A / R) z for n_seed = 0 and phi(z) = (A / R) (L / (n_seed pi)) sin(n_seed pi z / L)
otherwise; phi(0) = 0. ``A`` is the azimuthal tilt slope dx_phi/dz at the rim, and n_seed
counts the reversals of twist handedness along the length (the default A of run
configurations, :data:`SEED_AMPLITUDE`, and the evidence for it: docs/model.md, "Twist seeds").

A bundle built here carries a :class:`BundleInfo` (what it was built from: defects, R, L/R,
l0, r_d, the seed), which the data and topology files record (:mod:`lmpbundle.lammps.datafiles`), so
that a file read back knows its bundle.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from ..errors import InputError, require
from .crosssection import DEFECTS, CrossSection, validate_geometry

SEED_MODES = (0, 100)  # allowed twist-seed modes n (handedness reversals), inclusive
SEED_AMPLITUDES = (0.0, 2.0)  # allowed seed amplitudes A (azimuthal tilt slope at the rim), inclusive
SEED_AMPLITUDE = 1.0  # the default A (docs/model.md, "Twist seeds")


@dataclass(frozen=True)
class BundleInfo:
    """What a bundle was built from: ``defects`` (a name of
    :data:`lmpbundle.geometry.crosssection.DEFECTS`, a tuple of ``(x, y, q)`` disclinations or
    ``"points"``), radius ``R``, ``length_ratio`` L/R, layer spacing ``l0``, defect distance from
    the axis ``r_d`` (lengths in Delta0), and the twist seed's mode ``seed_n`` and amplitude
    ``seed_A`` (None: no seed)."""

    defects: str | tuple
    R: float
    length_ratio: float
    l0: float
    r_d: float = 0.0
    seed_n: int | None = None
    seed_A: float | None = None

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict, source: str) -> BundleInfo:
        """The info recorded in a file (``source`` names it in errors)."""
        try:
            defects = d["defects"]
            defects = (
                defects
                if isinstance(defects, str)
                else tuple((float(x), float(y), int(q)) for x, y, q in defects)
            )
            info = cls(
                defects,
                float(d["R"]),
                float(d["length_ratio"]),
                float(d["l0"]),
                float(d["r_d"]),
                None if d["seed_n"] is None else int(d["seed_n"]),
                None if d["seed_A"] is None else float(d["seed_A"]),
            )
        except (KeyError, TypeError, ValueError):
            raise InputError(
                f"{source}: the lmpbundle bundle record {d} is garbled; allowed the keys "
                "defects, R, length_ratio, l0, r_d, seed_n, seed_A"
            ) from None
        require(
            isinstance(info.defects, tuple) or info.defects in DEFECTS + ("points",),
            f"{source}: bundle defects",
            info.defects,
            ", ".join(DEFECTS) + ", points or [[x, y, q], ...]",
        )
        return info


@dataclass(frozen=True)
class Bundle:
    """Filament vertices ``xy`` (N_f, N_v, 2) on layers z_n = n l0, neighbour ``pairs`` and,
    for bundles built by :func:`extrude` (or read from files that record it), ``info``."""

    xy: np.ndarray
    pairs: np.ndarray
    l0: float
    info: BundleInfo | None = None

    @property
    def n_filaments(self) -> int:
        return self.xy.shape[0]

    @property
    def n_layers(self) -> int:
        return self.xy.shape[1]

    @property
    def z(self) -> np.ndarray:
        return np.arange(self.n_layers) * self.l0

    @property
    def length(self) -> float:
        return (self.n_layers - 1) * self.l0

    def positions3d(self) -> np.ndarray:
        """Vertices ``(N_f, N_v, 3)``."""
        z = np.broadcast_to(self.z[None, :, None], self.xy.shape[:2] + (1,))
        return np.concatenate([self.xy, z], axis=-1)

    def with_xy(self, xy: np.ndarray) -> Bundle:
        return Bundle(np.asarray(xy, float).reshape(self.xy.shape), self.pairs, self.l0, self.info)

    def radius(self, R: float | None = None, source: str = "the bundle") -> float:
        """The bundle's radius R (Delta0): the recorded one (``info``), which a given ``R`` must
        equal, or the given one when nothing is recorded. ``source`` names the file in errors."""
        if self.info is None:
            if R is None:
                raise InputError(f"{source} does not record the bundle's R: give R (--R)")
            validate_geometry(R)
            return float(R)
        require(
            R is None or np.isclose(R, self.info.R, rtol=1e-12, atol=0),
            "R",
            R,
            f"the bundle's R = {self.info.R:g} recorded in {source} (or leave R out)",
        )
        return self.info.R


def n_layers_for(length: float, l0: float) -> int:
    n = int(round(length / l0))
    require(n >= 2, "L / l0", length / l0, ">= 2 (at least three layers)")
    return n + 1


def validate_l0(l0: float) -> None:
    require(np.isfinite(l0) and 0 < l0 <= 1, "l0", l0, "0 < l0 <= 1 (units of Delta0)")


def validate_length_ratio(length_ratio: float) -> None:
    require(np.isfinite(length_ratio) and length_ratio > 0, "L/R", length_ratio, "L/R > 0")


def extrude(cs: CrossSection, R: float, length_ratio: float, l0: float = 0.2) -> Bundle:
    """Parallel bundle of length L = length_ratio * R on layers of spacing l0 (Delta0)."""
    validate_length_ratio(length_ratio)
    validate_l0(l0)
    nv = n_layers_for(length_ratio * R, l0)
    xy = np.broadcast_to(cs.positions[:, None, :], (cs.n_filaments, nv, 2)).copy()
    info = BundleInfo(cs.defects, float(R), float(length_ratio), float(l0), cs.r_d)
    return Bundle(xy, cs.pairs.copy(), float(l0), info)


def validate_seed(n: int, A: float) -> None:
    """Seed mode ``n``: an integer in :data:`SEED_MODES`; amplitude ``A`` (radians of tilt at
    the rim, as a slope): in :data:`SEED_AMPLITUDES`."""
    lo, hi = SEED_MODES
    require(
        isinstance(n, (int, np.integer)) and not isinstance(n, bool) and lo <= n <= hi,
        "seed n",
        n,
        f"integer {lo} <= n <= {hi}",
    )
    a_lo, a_hi = SEED_AMPLITUDES
    require(
        np.isfinite(A) and a_lo <= A <= a_hi,
        "seed A",
        A,
        f"{a_lo:g} <= A <= {a_hi:g} (azimuthal tilt slope at the rim)",
    )


def seed_angle(z: np.ndarray, length: float, R: float, n: int, A: float) -> np.ndarray:
    """Rotation phi(z) of each layer for the twist seed (see module docstring); radians."""
    validate_seed(n, A)
    if n == 0:
        return (A / R) * z
    k = n * np.pi / length
    return (A / R) * np.sin(k * z) / k


def apply_seed(bundle: Bundle, R: float, n: int, A: float = SEED_AMPLITUDE) -> Bundle:
    """Rotate each layer about the bundle axis (x = y = 0) by the seed angle."""
    phi = seed_angle(bundle.z, bundle.length, R, n, A)
    c, s = np.cos(phi)[None, :], np.sin(phi)[None, :]
    x, y = bundle.xy[..., 0], bundle.xy[..., 1]
    seeded = bundle.with_xy(np.stack([c * x - s * y, s * x + c * y], axis=-1))
    info = None if bundle.info is None else replace(bundle.info, seed_n=int(n), seed_A=float(A))
    return replace(seeded, info=info)


def largest_run(xy: np.ndarray) -> float:
    """The largest in-plane length |x_{i,n+1} - x_{i,n}| of any segment of ``xy`` (N_f, N_v, 2):
    how far a filament runs sideways over one layer, in Delta0 (0 for fewer than two layers).
    Where it exceeds about one spacing, the layers no longer resolve the filament against its
    neighbours (the minimisers' ``max_run``, docs/model.md)."""
    xy = np.asarray(xy, float)
    if xy.shape[1] < 2:
        return 0.0
    return float(np.sqrt((np.diff(xy, axis=1) ** 2).sum(-1).max()))


def closest_approach(xy: np.ndarray) -> float:
    """The smallest in-plane distance between two filaments in the same layer, over every layer
    of ``xy`` (N_f, N_v, 2), in Delta0. About the lattice spacing in a bundle; far less where two
    filaments pass through each other, which the cohesion (between neighbours only) allows."""
    from scipy.spatial import cKDTree

    return float(min(cKDTree(layer).query(layer, k=2)[0][:, 1].min() for layer in np.moveaxis(xy, 1, 0)))


def mean_tilt(xy: np.ndarray, l0: float) -> float:
    """<theta>: mean over all segments of the angle between the segment's unit tangent and z
    (positions ``xy`` (N_f, N_v, 2) on layers of spacing ``l0``); radians."""
    d = np.linalg.norm(np.diff(xy, axis=1), axis=-1)
    return float(np.mean(np.arctan2(d, l0)))
