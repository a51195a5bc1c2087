import numpy as np
import pytest

from lmpbundle.geometry.bundle import apply_seed, extrude
from lmpbundle.geometry.crosssection import disclination


def wrinkled_bundle(defect="5", R=3.0, length_ratio=2.0, l0=0.2, seed_n=1, A=0.3, wrinkle=0.05, phase=0.0):
    """A tilted (twist seed) and wrinkled (a smooth transverse wave) configuration."""
    cs = disclination(R, defect)
    b = apply_seed(extrude(cs, R, length_ratio, l0), R, seed_n, A)
    z = b.z
    k = 2 * np.pi / b.length
    wave = wrinkle * np.stack([np.sin(k * z + phase), 0.5 * np.cos(2 * k * z)], axis=-1)
    radial = np.linalg.norm(cs.positions, axis=1)[:, None, None] / R
    return b.with_xy(b.xy + radial * wave[None])


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
