"""Cross-sections of filament bundles: 2D positions and the fixed neighbour topology.

Lengths are in units of the preferred spacing Delta0 = 1. A cross-section is a set of 2D
filament positions plus the unordered neighbour pairs ``(i, j)``, ``i < j`` (0-based here;
files use 1-based IDs). Topological charge is counted in units of pi/3: a 5-fold site has
charge +1, a 7-fold site -1 (docs/model.md section 2).

Disclinations are built by the Volterra construction on the covering space of the lattice:
the sites of a hexagonal lattice around the defect with extended polar angle in
``[0, Theta)``, ``Theta = 2 pi - q pi / 3`` (a 60 degree wedge removed for q = +1, inserted
for q = -1), mapped by ``phi -> phi * 2 pi / Theta`` with the radius unchanged. Neighbours are
lattice neighbours, glued across the seam by the lattice rotation by Theta. The removed or
inserted wedge is the sector ``[Theta, 2 pi)`` or ``[2 pi, Theta)`` about the defect, seen from
the +x axis; for an off-centre defect at ``(r_d, 0)`` the seam therefore runs along +x, away
from the axis.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field, replace

import numpy as np
from scipy import sparse
from scipy.spatial import Delaunay, cKDTree

from ..errors import InputError, require

SQRT3 = np.sqrt(3.0)
_TOL = 1e-9
DEFECTS = ("none", "5", "7")


@dataclass(frozen=True)
class CrossSection:
    """2D positions ``(N_f, 2)`` and neighbour pairs ``(N_pairs, 2)`` with ``i < j`` (0-based);
    ``defects`` and ``r_d`` (Delta0) say what it was built from: a name of :data:`DEFECTS`, a
    tuple of ``(x, y, q)`` disclinations, or ``"points"`` (:func:`from_points`)."""

    positions: np.ndarray
    pairs: np.ndarray
    description: str = ""
    requested_charge: int | None = field(default=None)
    defects: str | tuple = "points"
    r_d: float = 0.0

    @property
    def n_filaments(self) -> int:
        return len(self.positions)

    def coordination(self) -> np.ndarray:
        return np.bincount(self.pairs.ravel(), minlength=self.n_filaments)

    def boundary_mask(self) -> np.ndarray:
        """True for sites on the boundary: on an edge that borders fewer than two triangles."""
        return boundary_mask(self.pairs, self.n_filaments)

    def defect_content(self) -> dict:
        """Coordination read back from the topology: interior sites with z != 6 and net charge."""
        z = self.coordination()
        interior = ~self.boundary_mask()
        defects = np.flatnonzero(interior & (z != 6))
        return {
            "n_filaments": int(self.n_filaments),
            "n_interior": int(interior.sum()),
            "net_charge": int(np.sum(6 - z[interior])),
            "defects": [
                {
                    "site": int(k),
                    "coordination": int(z[k]),
                    "charge": int(6 - z[k]),
                    "x": float(self.positions[k, 0]),
                    "y": float(self.positions[k, 1]),
                }
                for k in defects
            ],
        }


def boundary_mask(pairs: np.ndarray, n: int) -> np.ndarray:
    """Sites on an edge with fewer than two triangles (triangles = 3-cliques of the graph)."""
    i, j = pairs[:, 0], pairs[:, 1]
    adj = sparse.coo_matrix((np.ones(len(pairs)), (i, j)), shape=(n, n)).tocsr()
    adj = adj + adj.T
    common = np.asarray((adj @ adj)[i, j]).ravel()  # triangles sharing edge (i, j)
    mask = np.zeros(n, dtype=bool)
    open_edges = common < 2
    mask[i[open_edges]] = True
    mask[j[open_edges]] = True
    return mask


def _lattice(extent: float) -> np.ndarray:
    """Integer lattice coordinates (a, b) of all hexagonal sites within ``extent`` of 0."""
    m = int(np.ceil(extent * 2 / SQRT3)) + 2
    a, b = np.meshgrid(np.arange(-m, m + 1), np.arange(-m, m + 1), indexing="ij")
    ab = np.stack([a.ravel(), b.ravel()], axis=1)
    xy = _to_xy(ab)
    return ab[np.einsum("ij,ij->i", xy, xy) <= (extent + _TOL) ** 2]


def _to_xy(ab: np.ndarray) -> np.ndarray:
    return np.stack([ab[:, 0] + 0.5 * ab[:, 1], 0.5 * SQRT3 * ab[:, 1]], axis=-1).astype(float)


def _rotate_ab(ab: np.ndarray, sixths: int) -> np.ndarray:
    """Rotate integer lattice coordinates by ``sixths`` * 60 degrees (exact)."""
    a, b = ab[..., 0].copy(), ab[..., 1].copy()
    for _ in range(sixths % 6):  # (a, b) -> (-b, a + b) is a +60 degree rotation
        a, b = -b, a + b
    return np.stack([a, b], axis=-1)


_NEIGHBOURS = np.array([[1, 0], [0, 1], [-1, 1], [-1, 0], [0, -1], [1, -1]])


def validate_geometry(R: float, rd: float = 0.0) -> None:
    require(np.isfinite(R) and R >= 1, "R", R, "R >= 1 (units of Delta0)")
    require(np.isfinite(rd) and 0 <= rd < R, "r_d", rd, f"0 <= r_d < R = {R}")


def hexagonal_disk(R: float) -> CrossSection:
    """Perfect hexagonal disk ``|r| <= R`` about a lattice site (sites on the circle kept)."""
    return disclination(R, "none")


def disclination(R: float, defect: str | int = "5", rd: float = 0.0) -> CrossSection:
    """Disk of radius R about the axis with one disclination at ``(rd, 0)``.

    ``defect``: "none", "5" (+pi/3, wedge removed) or "7" (-pi/3, wedge inserted).
    """
    defect = str(defect)
    if defect not in DEFECTS:
        raise InputError(f"defect = {defect!r} is invalid: allowed one of {', '.join(DEFECTS)}")
    validate_geometry(R, rd)
    q = {"none": 0, "5": 1, "7": -1}[defect]
    desc = "hexagonal disk" if q == 0 else f"{defect}-fold disclination at r_d={rd:g}"
    cs = _volterra(R, [] if q == 0 else [(rd, 0.0, q)], f"{desc}, R={R:g}", origin=(rd, 0.0))
    return replace(cs, defects=defect, r_d=float(rd))


def multi_disclination(R: float, defects) -> CrossSection:
    """Disk of radius R with several disclinations ``[(x, y, charge), ...]`` (charge +1 for
    5-fold, -1 for 7-fold, in units of pi/3). Built once per (R, defects) in a process (a
    configuration's validation builds what its run uses).

    The lattice has a site at the first defect; the others sit at the lattice site nearest to
    the requested position. Each wedge points away from the bundle axis; wedges must not
    overlap. The maps are applied one after the other (strained positions; the first minimisation
    relaxes them); the topology is exact, from the covering space.
    """
    validate_geometry(R)
    return _multi_disclination(float(R), tuple((float(x), float(y), int(c)) for x, y, c in defects))


@functools.lru_cache(maxsize=16)
def _multi_disclination(R: float, defects_key: tuple) -> CrossSection:
    defects = list(defects_key)
    require(len(defects) >= 1, "defects", defects, "at least one (x, y, charge)")
    for x, y, c in defects:
        require(c in (-1, 1), "defect charge", c, "+1 (5-fold) or -1 (7-fold)")
        require(np.hypot(x, y) < R - 1, "defect position", (x, y), f"|r| < R - 1 = {R - 1:g}")
    cs = _volterra(R, defects, f"{len(defects)} disclinations, R={R:g}", origin=defects[0][:2])
    content = cs.defect_content()
    if content["net_charge"] != cs.requested_charge:
        raise InputError(
            f"defects = {defects}: the construction gave topological charge {content['net_charge']} "
            f"instead of {cs.requested_charge}; allowed: defects farther apart and from the edge"
        )
    return replace(cs, defects=tuple(defects))


def _volterra(R, defects, description, origin=(0.0, 0.0)) -> CrossSection:
    """Covering-space Volterra construction for disclinations ``(x, y, q)``."""
    origin = np.asarray(origin, float)
    reach = R + max([np.hypot(x, y) for x, y, _ in defects], default=0.0) + 3.0
    ab0 = _lattice(reach + np.hypot(*origin))
    centres, spans, turns = [], [], []
    for x, y, q in defects:
        rel = np.array([x, y]) - origin
        c = ab0[np.argmin(np.linalg.norm(_to_xy(ab0) - rel, axis=1))]
        outward = np.arctan2(y, x) if np.hypot(x, y) > 1e-6 else -np.pi / 6
        # the wedge [Theta, 2 pi) (or [2 pi, Theta)) is centred at 330 deg before the turn
        turn = int(np.round((outward + np.pi / 6) / (np.pi / 3))) % 6
        centres.append(c)
        spans.append(6 - q)
        turns.append(turn)
    K = len(defects)

    def ext_angle(pab, k):
        """Polar angle of lattice point ``pab`` about defect k in the turned frame, in [0, 2pi)."""
        rel = _to_xy(_rotate_ab(pab - centres[k], -turns[k])[None])[0]
        ang = np.arctan2(rel[1], rel[0]) % (2 * np.pi)
        return 0.0 if abs(ang - 2 * np.pi) < _TOL else ang

    # enumerate covering-space sites: (a, b, sheet_0, ..., sheet_{K-1})
    keys = []
    for a, b in ab0:
        pab = np.array([a, b])
        sheet_options = [[0]]
        removed = False
        for k in range(K):
            if not (pab - centres[k]).any():
                sheet_options.append([0])
                continue
            ang = ext_angle(pab, k)
            theta = spans[k] * np.pi / 3
            if ang >= theta - _TOL:
                removed = True
            sheet_options.append([0, 1] if ang < theta - 2 * np.pi - _TOL else [0])
        if removed:
            continue
        sheets = np.array(np.meshgrid(*sheet_options[1:], indexing="ij")).reshape(K, -1).T if K else [()]
        for sh in sheets:
            if sum(sh) > 1:
                raise InputError(
                    f"defects = {defects}: wedges overlap; allowed: defects "
                    "whose wedges (pointing away from the axis) do not overlap"
                )
            keys.append((int(a), int(b), *map(int, sh)))
    index = {key: n for n, key in enumerate(keys)}
    karr = np.array(keys)
    ref = _to_xy(karr[:, :2])

    def extended(n_ab, sheets, k):
        if not (n_ab - centres[k]).any():
            return 0.0
        return ext_angle(n_ab, k) + 2 * np.pi * sheets[k]

    # mapped positions: the Volterra maps applied one after the other; each rescales the
    # polar angle about its (already displaced) centre so that the wedge's two bounding rays,
    # as displaced by the earlier maps, close up
    pos = ref.copy()
    for k in range(K):
        theta = spans[k] * np.pi / 3
        centre = pos[index[(int(centres[k][0]), int(centres[k][1]), *([0] * K))]]
        first = centres[k] + _rotate_ab(np.array([1, 0]), turns[k])
        start_key = (int(first[0]), int(first[1]), *([0] * K))
        alpha0 = (
            np.arctan2(*(pos[index[start_key]] - centre)[::-1])
            if start_key in index
            else turns[k] * np.pi / 3
        )
        rel = pos - centre
        r = np.hypot(rel[:, 0], rel[:, 1])
        Psi_ref = np.array([extended(np.array(key[:2]), key[2:], k) for key in keys])
        psi = np.arctan2(rel[:, 1], rel[:, 0]) - alpha0
        Psi = psi + 2 * np.pi * np.round((Psi_ref - psi) / (2 * np.pi))
        phi = alpha0 + Psi * 2 * np.pi / theta
        pos = centre + np.stack([r * np.cos(phi), r * np.sin(phi)], axis=1)
    all_pairs = _covering_pairs(keys, index, centres, spans, turns, ext_angle, extended, K)
    if K > 1:
        # superposed rotations of several maps strain the lattice far from each defect:
        # relax the 2D spring network (rest length Delta0) of the exact topology, then put
        # the first defect back where it was asked for
        pos = relax_network(pos, all_pairs)
        pos += _to_xy(centres[0][None])[0] - pos[index[(int(centres[0][0]), int(centres[0][1]), *([0] * K))]]
    pos += origin
    keep = np.einsum("ij,ij->i", pos, pos) <= (R + _TOL) ** 2
    both = keep[all_pairs[:, 0]] & keep[all_pairs[:, 1]]
    old_to_new = -np.ones(len(keys), dtype=int)
    old_to_new[keep] = np.arange(keep.sum())
    positions = pos[keep]
    close = cKDTree(positions).query_pairs(0.3)
    if close:
        raise InputError(
            f"defects = {defects}: the Volterra maps put sites closer than 0.3 "
            "Delta0; allowed: defects farther apart"
        )
    return CrossSection(positions, old_to_new[all_pairs[both]], description, sum(q for *_, q in defects))


def relax_network(pos: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """Minimise sum over pairs of (|p_i - p_j| - 1)^2 in 2D from ``pos`` (L-BFGS)."""
    from scipy.optimize import minimize

    i, j = pairs[:, 0], pairs[:, 1]
    n = len(pos)

    def fun(flat):
        p = flat.reshape(n, 2)
        d = p[i] - p[j]
        length = np.hypot(d[:, 0], d[:, 1])
        g = (2 * (length - 1) / length)[:, None] * d
        grad = np.stack([np.bincount(i, g[:, c], n) - np.bincount(j, g[:, c], n) for c in (0, 1)], 1)
        return np.sum((length - 1) ** 2), grad.ravel()

    res = minimize(fun, pos.ravel(), jac=True, method="L-BFGS-B", options={"maxiter": 20000, "gtol": 1e-10})
    return res.x.reshape(n, 2)


def _covering_pairs(keys, index, centres, spans, turns, ext_angle, extended, K):
    """Neighbour pairs of the covering-space sites, glued across each seam."""
    src, dst = [], []
    for n, key in enumerate(keys):
        pab = np.array(key[:2])
        sheets = list(key[2:])
        for e in _NEIGHBOURS:
            qab = pab + e
            qsheets = [0] * K
            glued = None
            for k in range(K):
                theta = spans[k] * np.pi / 3
                if not (qab - centres[k]).any():
                    continue
                ang = ext_angle(qab, k)
                if (pab - centres[k]).any():
                    Phi_s = extended(pab, sheets, k)
                    Phi = ang + 2 * np.pi * np.round((Phi_s - ang) / (2 * np.pi))
                else:  # site is this defect's centre: every angle in [0, Theta) counts
                    Phi = ang
                if Phi >= theta - _TOL:
                    Phi -= theta
                    qab = centres[k] + _rotate_ab(qab - centres[k], -spans[k])
                    glued = k
                elif Phi < -_TOL:
                    Phi += theta
                    qab = centres[k] + _rotate_ab(qab - centres[k], spans[k])
                    glued = k
                qsheets[k] = int(Phi >= 2 * np.pi - _TOL)
            m = index.get((int(qab[0]), int(qab[1]), *qsheets))
            if m is not None and m != n:
                src.append(n)
                dst.append(m)
            if glued is None:
                # the centre of an inserted wedge also sees the copies on sheet 1
                for k in range(K):
                    if not (pab - centres[k]).any() and spans[k] > 6:
                        if (qab - centres[k]).any() and ext_angle(qab, k) < spans[
                            k
                        ] * np.pi / 3 - 2 * np.pi - _TOL:
                            alt = list(qsheets)
                            alt[k] = 1
                            m2 = index.get((int(qab[0]), int(qab[1]), *alt))
                            if m2 is not None:
                                src.append(n)
                                dst.append(m2)
    return np.unique(np.sort(np.array([src, dst]).T, axis=1), axis=0)


def from_points(
    points, max_edge: float = 1.45, min_distance: float = 0.5, description: str = "user points"
) -> CrossSection:
    """Cross-section from arbitrary 2D points: Delaunay topology, edges longer than
    ``max_edge`` (units of Delta0) removed. Points closer than ``min_distance`` are rejected."""
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 3:
        raise InputError(f"points has shape {pts.shape}: allowed (N, 2) with N >= 3")
    if not np.all(np.isfinite(pts)):
        raise InputError("points contain NaN or inf: allowed finite coordinates")
    close = cKDTree(pts).query_pairs(min_distance)
    if close:
        a, b = sorted(close)[0]
        raise InputError(
            f"points {a} and {b} are {np.linalg.norm(pts[a] - pts[b]):.3g} apart (duplicate or "
            f"overlapping): allowed separations >= {min_distance} Delta0"
        )
    tri = Delaunay(pts)
    s = tri.simplices
    edges = np.unique(np.sort(np.concatenate([s[:, [0, 1]], s[:, [1, 2]], s[:, [0, 2]]]), axis=1), axis=0)
    length = np.linalg.norm(pts[edges[:, 0]] - pts[edges[:, 1]], axis=1)
    return CrossSection(pts, edges[length <= max_edge], description)
