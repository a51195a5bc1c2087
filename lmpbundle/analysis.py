"""Observables of a bundle configuration (SPEC section 5). Angles in radians.

Pure functions of vertex positions ``xy`` (N_f, N_v, 2) on layers z_n = n l0.
"""

from __future__ import annotations

import numpy as np


def tangents(xy: np.ndarray, l0: float) -> np.ndarray:
    """Unit tangents T_{i,n} (N_f, N_v - 1, 3) of the segments."""
    e = np.diff(xy, axis=1)
    e = np.concatenate([e, np.full(e.shape[:-1] + (1,), l0)], axis=-1)
    return e / np.linalg.norm(e, axis=-1, keepdims=True)


def mean_tilt(xy: np.ndarray, l0: float) -> float:
    """<theta>: mean over all segments of the angle between T_{i,n} and z."""
    d = np.linalg.norm(np.diff(xy, axis=1), axis=-1)
    return float(np.mean(np.arctan2(d, l0)))
