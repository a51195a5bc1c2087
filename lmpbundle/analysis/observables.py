"""Observables of a bundle configuration (docs/model.md section 5). Angles in radians.

Pure functions of vertex positions ``xy`` (N_f, N_v, 2) on layers z_n = n l0. The mean tilt
<theta>, which the driver also records for every minimum, is
:func:`lmpbundle.geometry.bundle.mean_tilt`.
"""

from __future__ import annotations

import numpy as np

from ..geometry.bundle import mean_tilt


def tangents(xy: np.ndarray, l0: float) -> np.ndarray:
    """Unit tangents T_{i,n} (N_f, N_v - 1, 3) of the segments."""
    e = np.diff(xy, axis=1)
    e = np.concatenate([e, np.full(e.shape[:-1] + (1,), l0)], axis=-1)
    return e / np.linalg.norm(e, axis=-1, keepdims=True)


def vertex_tangents(xy: np.ndarray, l0: float) -> np.ndarray:
    """Unit 3D tangents at the vertices (N_f, N_v, 3): central differences inside, one-sided
    at the ends."""
    d = np.gradient(xy, l0, axis=1)
    t = np.concatenate([d, np.ones(d.shape[:-1] + (1,))], axis=-1)
    return t / np.linalg.norm(t, axis=-1, keepdims=True)


def centreline(xy: np.ndarray) -> np.ndarray:
    """Mean x, y of all filaments at each layer (N_v, 2)."""
    return xy.mean(axis=0)


def centreline_tilt(centre: np.ndarray, l0: float) -> float:
    """The bundle's lean: mean angle between the centreline's segments and z (radians), for a
    centreline ``centre`` (N_v, 2) (:func:`centreline`). A straight bundle whose filaments all
    share one tilt leans by that tilt, with <delta theta> = 0."""
    return mean_tilt(np.asarray(centre, float)[None], l0)


def mean_dtheta(xy: np.ndarray, l0: float) -> float:
    """<delta theta>: mean angle between each segment and the centreline's segment there."""
    T = tangents(xy, l0)
    Tc = tangents(centreline(xy)[None], l0)[0]
    return float(np.mean(np.arccos(np.clip(np.einsum("fnk,nk->fn", T, Tc), -1.0, 1.0))))


def tilt_profile(xy: np.ndarray, l0: float) -> tuple[np.ndarray, np.ndarray]:
    """theta(r): each filament's mean distance from the centreline and its mean tilt angle."""
    r = np.linalg.norm(xy - centreline(xy)[None], axis=-1).mean(axis=1)
    theta = np.arctan2(np.linalg.norm(np.diff(xy, axis=1), axis=-1), l0).mean(axis=1)
    return r, theta


def twist_rate(xy: np.ndarray, l0: float) -> np.ndarray:
    """Twist rate about the centreline per segment, (N_v - 1,), in radians per Delta0:
    sum_i r_i t_phi,i / sum_i r_i^2 (t_phi the azimuthal tilt slope; for a rigid twist, the
    rotation rate dphi/dz). Positive: right-handed about +z."""
    rel = xy - centreline(xy)[None]
    mid = 0.5 * (rel[:, 1:] + rel[:, :-1])
    d = np.diff(rel, axis=1) / l0
    cross = mid[..., 0] * d[..., 1] - mid[..., 1] * d[..., 0]  # r t_phi
    return cross.sum(axis=0) / np.maximum((mid**2).sum(axis=(0, 2)), 1e-300)


REVERSAL_MIN_TILT = 1e-5  # radians: below this azimuthal tilt a layer counts as untwisted


def twist_reversals(
    xy: np.ndarray, l0: float, threshold: float = 0.05, min_tilt: float = REVERSAL_MIN_TILT
) -> int:
    """Number of sign changes of the twist rate w along z, ignoring segment layers where |w| is
    below ``threshold`` times its maximum (nodes of the pattern) or where the azimuthal tilt it
    gives at the rms radius about the centreline, |w| r_rms, is below ``min_tilt`` radians
    (round-off: the minimum of a straight bundle tilts by ~1e-7 rad and would otherwise count
    the sign changes of its noise)."""
    w = twist_rate(xy, l0)
    rel = xy - centreline(xy)[None]
    r_rms = float(np.sqrt(np.mean(np.sum(rel**2, axis=-1))))
    cut = max(threshold * np.abs(w).max(), min_tilt / r_rms if r_rms > 0 else np.inf)
    s = np.sign(w[np.abs(w) > cut])
    return int(np.sum(s[1:] != s[:-1]))


def centreline_curvature(xy: np.ndarray, l0: float) -> np.ndarray:
    """Curvature kappa_c(z_n) of the 3D centreline (c_x(z), c_y(z), z) at each layer, by
    second-order finite differences: |c' x c''| / |c'|^3."""
    c = centreline(xy)
    d1 = np.gradient(c, l0, axis=0)
    d2 = np.gradient(d1, l0, axis=0)
    v1 = np.concatenate([d1, np.ones((len(c), 1))], axis=1)
    v2 = np.concatenate([d2, np.zeros((len(c), 1))], axis=1)
    return np.linalg.norm(np.cross(v1, v2), axis=1) / np.linalg.norm(v1, axis=1) ** 3


def layer_triangulation(points: np.ndarray):
    """Delaunay triangulation of a layer's points (scipy) and the mask of its hull vertices."""
    from scipy.spatial import Delaunay

    tri = Delaunay(points)
    boundary = np.zeros(len(points), bool)
    boundary[np.unique(tri.convex_hull)] = True
    return tri, boundary


def contact_lengths(points: np.ndarray, tangents3d: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Closest-contact length of the edges (a, b) of a layer: |Delta_perp| = |Delta - t (Delta . t)|
    with Delta the in-plane separation as a 3D vector and t a unit tangent, made symmetric as the
    mean of the values with t_a and with t_b."""
    delta = np.concatenate([points[b] - points[a], np.zeros((len(a), 1))], axis=1)

    def perp(t):
        return np.linalg.norm(delta - t * np.einsum("ek,ek->e", delta, t)[:, None], axis=1)

    return 0.5 * (perp(tangents3d[a]) + perp(tangents3d[b]))


def angle_deficit_curvature(
    simplices: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray, n: int, boundary: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """K = 3 (2 pi - sum psi) / A per vertex of a triangle mesh given only its side lengths
    (a, b, c opposite the vertices of each simplex; law of cosines, Heron's areas), NaN on the
    boundary; also the angle deficits (2 pi - sum psi)."""
    ang_i = np.arccos(np.clip((b**2 + c**2 - a**2) / (2 * b * c), -1, 1))
    ang_j = np.arccos(np.clip((c**2 + a**2 - b**2) / (2 * c * a), -1, 1))
    ang_k = np.pi - ang_i - ang_j
    s = 0.5 * (a + b + c)
    area = np.sqrt(np.maximum(s * (s - a) * (s - b) * (s - c), 0.0))
    angle_sum = np.bincount(simplices.ravel(), np.stack([ang_i, ang_j, ang_k], axis=1).ravel(), n)
    area_sum = np.bincount(simplices.ravel(), np.repeat(area, 3), n)
    deficit = 2 * np.pi - angle_sum
    K = np.where(boundary, np.nan, 3 * deficit / np.where(area_sum > 0, area_sum, np.nan))
    return K, deficit


def layer_keff(points: np.ndarray, tangents3d: np.ndarray) -> tuple[np.ndarray, float]:
    """K_eff of one layer (docs/model.md section 5) and the layer total.

    Delaunay triangulation of the layer's points; each edge gets its closest-contact length
    (:func:`contact_lengths`: the mean of |Delta_perp| with the tangents of both ends). Triangle
    angles psi from the corrected lengths, K = 3 (2 pi - sum psi) / A at interior vertices, A
    the summed area of the vertex's faces. Boundary vertices (on the convex hull) get NaN. The
    total is the summed angle deficit of the interior vertices (the integral of K_eff over the
    layer, each vertex owning a third of its faces' area: the integrated Gaussian curvature).
    """
    tri, boundary = layer_triangulation(points)
    simp = tri.simplices
    i, j, k = simp.T
    a, b, c = (contact_lengths(points, tangents3d, *e) for e in ((j, k), (k, i), (i, j)))
    K, deficit = angle_deficit_curvature(simp, a, b, c, len(points), boundary)
    return K, float(deficit[~boundary].sum())


def layer_twist_splay(points: np.ndarray, t_perp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Double-twist density d_x t_y - d_y t_x and splay density d_x t_x + d_y t_y at the points
    of one layer, from the in-plane tangent components ``t_perp`` (N, 2): a C1 cubic interpolant
    on the layer's Delaunay triangulation (matplotlib.tri, ``kind="geom"`` vertex gradients,
    exact for linear fields). Uniform double twist t = Omega r phi_hat gives 2 Omega."""
    import matplotlib.tri as mtri

    tri, _ = layer_triangulation(points)
    triang = mtri.Triangulation(points[:, 0], points[:, 1], tri.simplices)
    gx = mtri.CubicTriInterpolator(triang, t_perp[:, 0], kind="geom").gradient(points[:, 0], points[:, 1])
    gy = mtri.CubicTriInterpolator(triang, t_perp[:, 1], kind="geom").gradient(points[:, 0], points[:, 1])
    dxtx, dytx = (np.asarray(v, float) for v in gx)
    dxty, dyty = (np.asarray(v, float) for v in gy)
    return dxty - dytx, dxtx + dyty


def keff(xy: np.ndarray, l0: float) -> tuple[np.ndarray, np.ndarray]:
    """K_eff per filament per layer (N_f, N_v; NaN at boundary vertices) and the layer totals
    (N_v,). Loops over layers (one Delaunay each); the work per layer is vectorised."""
    T = vertex_tangents(xy, l0)
    out = np.empty(xy.shape[:2])
    totals = np.empty(xy.shape[1])
    for n in range(xy.shape[1]):
        out[:, n], totals[n] = layer_keff(xy[:, n], T[:, n])
    return out, totals


def twist_splay(xy: np.ndarray, l0: float, layers) -> tuple[np.ndarray, np.ndarray]:
    """Double-twist and splay densities (N_f, len(layers)) at the given layers."""
    T = vertex_tangents(xy, l0)
    out = [layer_twist_splay(xy[:, n], T[:, n, :2]) for n in layers]
    return np.stack([o[0] for o in out], axis=1), np.stack([o[1] for o in out], axis=1)


def layer_maps(xy: np.ndarray, l0: float, layers) -> dict:
    """K_eff, double-twist and splay maps (N_f, len(layers)) at ``layers`` only (the keys of
    :func:`observables`), for maps at heights other than the analysis's."""
    T = vertex_tangents(xy, l0)
    dtw, spl = twist_splay(xy, l0, layers)
    keff_maps = np.stack([layer_keff(xy[:, n], T[:, n])[0] for n in layers], axis=1)
    return {"keff_maps": keff_maps, "double_twist_maps": dtw, "splay_maps": spl}


def map_layers(n_layers: int, count: int = 3) -> np.ndarray:
    """Layer indices of the cross-section maps: ``count`` evenly spaced interior heights
    (quarter, middle, three quarters for 3); the middle layer N_v // 2 is always one."""
    q = np.rint(np.arange(1, count + 1) * (n_layers - 1) / (count + 1)).astype(int)
    q[count // 2] = n_layers // 2
    return np.unique(q)


def observables(xy: np.ndarray, l0: float, layers=None) -> dict:
    """Every per-configuration observable as arrays (radians, units of Delta0): the record one
    minimum gets under ``/analysis`` in results.h5. ``layers``: map heights (default
    :func:`map_layers`)."""
    layers = map_layers(xy.shape[1]) if layers is None else np.asarray(layers, int)
    K, totals = keff(xy, l0)
    r, theta = tilt_profile(xy, l0)
    dtw, spl = twist_splay(xy, l0, layers)
    kappa = centreline_curvature(xy, l0)
    return {
        "mean_tilt": mean_tilt(xy, l0),
        "mean_dtheta": mean_dtheta(xy, l0),
        "centreline_tilt": centreline_tilt(centreline(xy), l0),
        "reversals": twist_reversals(xy, l0),
        "twist_rate": twist_rate(xy, l0),
        "radius": r,
        "theta_r": theta,
        "kappa_c": kappa,
        "kappa_c_mean": float(kappa.mean()),
        "kappa_c_max": float(kappa.max()),
        "keff_layer_total": totals,
        "keff_mid": K[:, xy.shape[1] // 2],
        "keff_maps": K[:, layers],
        "double_twist_maps": dtw,
        "splay_maps": spl,
        "map_layers": layers,
    }


def summary(xy: np.ndarray, l0: float) -> dict:
    """The observables of one configuration (angles in degrees), as ``lmpbundle analyze``
    prints them."""
    K, totals = keff(xy, l0)
    mid = K[:, xy.shape[1] // 2]
    kappa = centreline_curvature(xy, l0)
    return {
        "mean_tilt_deg": float(np.degrees(mean_tilt(xy, l0))),
        "mean_dtheta_deg": float(np.degrees(mean_dtheta(xy, l0))),
        "centreline_tilt_deg": float(np.degrees(centreline_tilt(centreline(xy), l0))),
        "reversals": twist_reversals(xy, l0),
        "centreline_curvature": float(kappa.mean()),
        "centreline_curvature_max": float(kappa.max()),
        "keff_layer_total": [float(v) for v in totals],
        "keff_mid": [None if np.isnan(v) else float(v) for v in mid],
    }
