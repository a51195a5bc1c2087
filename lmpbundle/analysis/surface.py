"""Equivalent-surface reconstruction of a layer (docs/model.md section 5).

A 3D bead-spring copy of the layer's contact mesh (:func:`contact_mesh`: the triangles of the
bundle's neighbour pairs) whose rest lengths are the closest-contact distances |Delta_perp|
(:func:`lmpbundle.analysis.observables.contact_lengths`) is relaxed from a cone,
z = h (1 - r / r_max) about the layer's centroid: scipy ``least_squares`` (trust region, sparse
analytic Jacobian) on the stretches |X_a - X_b| - d_ab, i.e. the minimum of the spring energy
(1/2) sum_edges (|X_a - X_b| - d_ab)^2. Where the rest
lengths ask for positive Gaussian curvature the mesh domes, where negative it saddles: the
surface shows where K_eff sits. Lengths in Delta0.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import csr_matrix
from scipy.spatial import cKDTree

from ..geometry.crosssection import boundary_mask
from .observables import angle_deficit_curvature, contact_lengths

CONTACT_MAX = 1.45  # Delta0: relaxed neighbours touch at ~1, next-nearest filaments sit at ~sqrt(3)


@dataclass(frozen=True)
class Surface:
    """A relaxed mesh: ``vertices`` (N, 3), ``faces`` (F, 3), ``edges`` (E, 2) with their
    ``rest_lengths``; ``strain`` the rms of |X_a - X_b| / d_ab - 1 after relaxation; ``K`` the
    angle-deficit Gaussian curvature of the 3D mesh per vertex (NaN on the boundary)."""

    vertices: np.ndarray
    faces: np.ndarray
    edges: np.ndarray
    rest_lengths: np.ndarray
    strain: float
    K: np.ndarray
    converged: bool


def closed_triangles(edges: np.ndarray, n: int) -> np.ndarray:
    """The triangles (F, 3) whose three sides are all in ``edges`` (E, 2) of a graph on ``n``
    vertices: the faces of a lattice's neighbour network (a triangular lattice, with or
    without disclinations, has no other 3-cycles)."""
    adj: list[set[int]] = [set() for _ in range(n)]
    for a, b in edges:
        adj[a].add(b)
        adj[b].add(a)
    faces = [(a, b, c) for a, b in np.sort(edges, axis=1) for c in adj[a] & adj[b] if c > b]
    return np.array(faces, int).reshape(-1, 3)


def contact_mesh(
    points: np.ndarray, tangents3d: np.ndarray, pairs: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The contact mesh of a layer (``points`` (N, 2), unit ``tangents3d`` (N, 3)): the triangles
    (F, 3) the neighbour ``pairs`` (P, 2) close, the pairs as ``edges`` (P, 2) with their
    closest-contact lengths (Delta0) and the ``boundary`` mask (sites on an edge of fewer than two
    triangles, :func:`lmpbundle.geometry.crosssection.boundary_mask`). Not the layer's Delaunay
    triangulation: that also spans the notches of a lattice-cut edge (and, in strongly tilted
    layers, pairs of next-nearest filaments) with pairs not in contact, |Delta_perp| of 1.7 to 3.4
    Delta0 in a 7-fold layer, whose lengths can break the triangle inequality: no surface meets them."""
    edges = np.sort(np.asarray(pairs), axis=1)
    lengths = contact_lengths(points, tangents3d, edges[:, 0], edges[:, 1])
    return closed_triangles(edges, len(points)), edges, lengths, boundary_mask(edges, len(points))


def relaxed_faces(vertices: np.ndarray, max_length: float = CONTACT_MAX) -> np.ndarray:
    """The faces of a relaxed surface from its vertices (N, 3) alone, where the neighbour pairs
    are not at hand: the triangles closed by the pairs at most ``max_length`` (Delta0) apart (a
    relaxed surface's edges have their contact lengths, ~1)."""
    pairs = cKDTree(vertices).query_pairs(max_length, output_type="ndarray")
    return closed_triangles(pairs, len(vertices))


def _stretch(x: np.ndarray, edges: np.ndarray, d: np.ndarray) -> np.ndarray:
    X = x.reshape(-1, 3)
    return np.linalg.norm(X[edges[:, 1]] - X[edges[:, 0]], axis=1) - d


def _stretch_jacobian(x: np.ndarray, edges: np.ndarray, d: np.ndarray) -> csr_matrix:
    X = x.reshape(-1, 3)
    v = X[edges[:, 1]] - X[edges[:, 0]]
    u = v / np.linalg.norm(v, axis=1, keepdims=True)
    rows = np.repeat(np.arange(len(edges)), 6)
    cols = (3 * edges[:, [0, 0, 0, 1, 1, 1]] + np.array([0, 1, 2, 0, 1, 2])).ravel()
    vals = np.concatenate([-u, u], axis=1).ravel()
    return csr_matrix((vals, (rows, cols)), shape=(len(edges), X.size))


def mesh_curvature(vertices: np.ndarray, faces: np.ndarray, boundary: np.ndarray) -> np.ndarray:
    """Angle-deficit Gaussian curvature K = 3 (2 pi - sum psi) / A of a 3D triangle mesh."""
    i, j, k = faces.T

    def side(p, q):
        return np.linalg.norm(vertices[p] - vertices[q], axis=1)

    K, _ = angle_deficit_curvature(faces, side(j, k), side(k, i), side(i, j), len(vertices), boundary)
    return K


def equivalent_surface(
    points: np.ndarray,
    tangents3d: np.ndarray,
    pairs: np.ndarray,
    cone_height: float = 0.25,
    xtol: float = 1e-12,
    max_nfev: int = 500,
) -> Surface:
    """Relax the layer's contact mesh (``points`` (N, 2), unit ``tangents3d`` (N, 3), neighbour
    ``pairs`` (P, 2), 0-based) from a cone of height ``cone_height`` times the layer's radius."""
    faces, edges, d, boundary = contact_mesh(points, tangents3d, pairs)
    rel = points - points.mean(axis=0)
    r = np.linalg.norm(rel, axis=1)
    x0 = np.column_stack([rel, cone_height * (r.max() - r)])
    n = len(points)
    res = least_squares(
        _stretch,
        x0.ravel(),
        jac=_stretch_jacobian,
        args=(edges, d),
        method="trf",
        tr_solver="lsmr",
        xtol=xtol,
        ftol=xtol,
        gtol=xtol,
        max_nfev=max_nfev,
    )
    X = res.x.reshape(n, 3)
    X -= X.mean(axis=0)
    length = np.linalg.norm(X[edges[:, 1]] - X[edges[:, 0]], axis=1)
    strain = float(np.sqrt(np.mean((length / d - 1) ** 2)))
    return Surface(X, faces, edges, d, strain, mesh_curvature(X, faces, boundary), bool(res.status > 0))


def write_mesh(surface: Surface, path: str | Path) -> Path:
    """Write the surface as PLY or OBJ (by suffix, via meshio) with K_eff as vertex data (PLY;
    NaN on the boundary)."""
    import meshio

    path = Path(path)
    point_data = {"K_eff": np.nan_to_num(surface.K, nan=0.0)} if path.suffix == ".ply" else {}
    meshio.write(
        path,
        meshio.Mesh(surface.vertices, [("triangle", surface.faces.astype(np.int32))], point_data=point_data),
    )
    return path
