"""Reference energy and gradient in numpy, independent of LAMMPS (docs/model.md section 3).

E = E_bend + E_coh with
  E_bend = B sum_i sum_{n=0}^{N_v-3} (1 - T_{i,n}.T_{i,n+1}) / l_{i,n}   (``paper``; ``cosine``: / l0)
  E_coh  = (eps / 4) sum over ordered neighbour pairs (i, j) sum_n (Delta_{n,ij} - Delta0)^2
where Delta_{n,ij} is the 3D distance from vertex (i, n) to the whole polyline of filament j.
Gradients are with respect to the x and y of every vertex (z is fixed).

The closest segment is found by a windowed search around layer n certified exact (docs/model.md
section 3): with tau_j the largest tilt slope of j and rho the in-plane distance from x_{i,n}
to x_{j,n}, any point of j at height offset u is at distance >= f(u) = sqrt(max(0, rho -
tau_j u)^2 + u^2). A window of half-width k layers is accepted when zeta = k l0 >= u* = rho
tau_j / (1 + tau_j^2) and f(zeta) >= the best distance in the window (or when the window holds
every segment); contacts that fail are searched again with a doubled window.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse

from .model import DELTA0, Model


@dataclass(frozen=True)
class Contacts:
    """Closest contacts for every ordered pair p and layer n, arrays of shape (P, N_v).

    ``seg``: index m of the closest segment of j (joins vertices m and m+1); ``t`` in [0, 1]:
    position along it; ``d``: (P, N_v, 3) vector from the closest point to vertex (i, n);
    ``dist``: |d| = Delta.
    """

    i: np.ndarray
    j: np.ndarray
    seg: np.ndarray
    t: np.ndarray
    d: np.ndarray
    dist: np.ndarray


@dataclass(frozen=True)
class Energy:
    E_bend: float
    E_coh: float
    gradient: np.ndarray  # (N_f, N_v, 2)

    @property
    def E_total(self) -> float:
        return self.E_bend + self.E_coh


def ordered_pairs(pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(pairs)
    return np.concatenate([p[:, 0], p[:, 1]]), np.concatenate([p[:, 1], p[:, 0]])


def _segment_search(xy, l0, i, j, n, offsets):
    """Best segment among m = n + offsets for contacts (i[c], j[c], n[c]); returns seg, t, d, d2."""
    nv = xy.shape[1]
    m = n[:, None] + offsets[None, :]
    valid = (m >= 0) & (m <= nv - 2)
    mc = np.clip(m, 0, nv - 2)
    a = xy[j[:, None], mc]  # segment start, (C, W, 2)
    e = xy[j[:, None], mc + 1] - a  # edge vector (in-plane part)
    rel = xy[i, n][:, None, :] - a
    relz = (n[:, None] - mc) * l0
    inv = 1.0 / (np.einsum("cwk,cwk->cw", e, e) + l0 * l0)
    t = np.clip((np.einsum("cwk,cwk->cw", rel, e) + relz * l0) * inv, 0.0, 1.0)
    dxy = rel - t[..., None] * e
    dz = relz - t * l0
    d2 = np.einsum("cwk,cwk->cw", dxy, dxy) + dz * dz
    d2 = np.where(valid, d2, np.inf)
    best = np.argmin(d2, axis=1)
    c = np.arange(len(n))
    return (mc[c, best], t[c, best], np.concatenate([dxy[c, best], dz[c, best, None]], axis=1), d2[c, best])


def _dense_window(xy, l0, pi, pj, k):
    """Best segment among m = n - k .. n + k - 1 for every ordered pair and layer, with
    contiguous slices (no gathers): returns seg, t, dx, dy, dz, d2 of shape (P, N_v)."""
    nv = xy.shape[1]
    xi, yi = xy[pi, :, 0], xy[pi, :, 1]
    xj, yj = xy[pj, :, 0], xy[pj, :, 1]
    ex, ey = np.diff(xj, axis=1), np.diff(yj, axis=1)
    inv = 1.0 / (ex * ex + ey * ey + l0 * l0)
    shape = xi.shape
    best = np.full(shape, np.inf)
    seg = np.zeros(shape, dtype=np.int64)
    tb, dxb, dyb, dzb = (np.zeros(shape) for _ in range(4))
    n = np.arange(nv)
    for o in range(-k, k):
        lo, hi = max(0, -o), min(nv, nv - 1 - o)  # layers n whose segment n + o exists
        if hi <= lo:
            continue
        sl, ms = slice(lo, hi), slice(lo + o, hi + o)
        rx = xi[:, sl] - xj[:, ms]
        ry = yi[:, sl] - yj[:, ms]
        rz = -o * l0
        t = rx * ex[:, ms]
        t += ry * ey[:, ms]
        t += rz * l0
        t *= inv[:, ms]
        np.clip(t, 0.0, 1.0, out=t)
        dx = rx - t * ex[:, ms]
        dy = ry - t * ey[:, ms]
        dz = rz - t * l0
        d2 = dx * dx
        d2 += dy * dy
        d2 += dz * dz
        better = d2 < best[:, sl]
        for arr, val in ((best, d2), (tb, t), (dxb, dx), (dyb, dy), (dzb, dz)):
            np.copyto(arr[:, sl], val, where=better)
        np.copyto(seg[:, sl], (n[sl] + o)[None, :], where=better)
    return seg, tb, dxb, dyb, dzb, best


def closest_contacts(
    xy: np.ndarray, pairs: np.ndarray, l0: float, window: int = 2, exhaustive: bool = False
) -> Contacts:
    """Closest point of filament j's polyline to every vertex of i, for every ordered pair."""
    xy = np.asarray(xy, float)
    nf, nv, _ = xy.shape
    pi, pj = ordered_pairs(pairs)
    k = nv if exhaustive else max(1, int(window))
    seg, t, dx, dy, dz, d2 = _dense_window(xy, l0, pi, pj, min(k, nv))
    d = np.stack([dx, dy, dz], axis=-1)
    if k < nv:
        steps = np.hypot(*np.moveaxis(np.diff(xy, axis=1), -1, 0))
        tau = steps.max(axis=1) / l0  # largest tilt slope of each filament
        n = np.arange(nv)[None, :]
        rho = np.hypot(*np.moveaxis(xy[pi] - xy[pj], -1, 0))
        tj = tau[pj][:, None]
        zeta = k * l0
        ustar = rho * tj / (1.0 + tj * tj)
        f2 = np.maximum(0.0, rho - tj * zeta) ** 2 + zeta**2
        covers_all = (n - k <= 0) & (n + k - 1 >= nv - 2)
        pf, nfail = np.nonzero(~(covers_all | ((zeta >= ustar) & (f2 >= d2))))
        while len(pf):  # widen the window where uncertified
            k *= 2
            s_, t_, d_, d2_ = _segment_search(xy, l0, pi[pf], pj[pf], nfail, np.arange(-k, k))
            seg[pf, nfail], t[pf, nfail], d[pf, nfail], d2[pf, nfail] = s_, t_, d_, d2_
            if k >= nv:
                break
            r, tt = rho[pf, nfail], tau[pj[pf]]
            zeta = k * l0
            ok = ((nfail - k <= 0) & (nfail + k - 1 >= nv - 2)) | (
                (zeta >= r * tt / (1 + tt * tt)) & (np.maximum(0.0, r - tt * zeta) ** 2 + zeta**2 >= d2_)
            )
            pf, nfail = pf[~ok], nfail[~ok]
    return Contacts(pi, pj, seg, t, d, np.sqrt(d2))


def cohesion(
    xy: np.ndarray, pairs: np.ndarray, l0: float, eps: float, exhaustive: bool = False
) -> tuple[float, np.ndarray]:
    """E_coh and its gradient (N_f, N_v, 2)."""
    nf, nv, _ = xy.shape
    c = closest_contacts(xy, pairs, l0, exhaustive=exhaustive)
    energy = 0.25 * eps * np.sum((c.dist - DELTA0) ** 2)
    coef = 0.5 * eps * (c.dist - DELTA0) / c.dist  # dE/dDelta / Delta
    g = coef[..., None] * c.d[..., :2]  # gradient on vertex (i, n)
    P = len(c.i)
    owner = sparse.csr_matrix((np.ones(P), (c.i, np.arange(P))), shape=(nf, P))
    grad = np.asarray(owner @ g.reshape(P, nv * 2)).reshape(nf * nv, 2)
    va = (c.j[:, None] * nv + c.seg).ravel()
    w = c.t.ravel()
    for k in range(2):
        gk = g[..., k].ravel()
        grad[:, k] -= np.bincount(va, gk - w * gk, nf * nv)
        grad[:, k] -= np.bincount(va + 1, w * gk, nf * nv)
    return float(energy), grad.reshape(nf, nv, 2)


def bending(xy: np.ndarray, l0: float, B: float, variant: str = "paper") -> tuple[float, np.ndarray]:
    """E_bend and its gradient (N_f, N_v, 2) for the ``paper`` or ``cosine`` variant."""
    nf, nv, _ = xy.shape
    e = np.concatenate([np.diff(xy, axis=1), np.full((nf, nv - 1, 1), l0)], axis=-1)
    length = np.linalg.norm(e, axis=-1)
    T = e / length[..., None]
    Ta, Tb = T[:, :-1], T[:, 1:]
    la, lb = length[:, :-1, None], length[:, 1:, None]
    c = np.einsum("fnk,fnk->fn", Ta, Tb)[..., None]
    if variant == "paper":
        energy = B * np.sum((1 - c) / la)
        ga = (-Tb + (2 * c - 1) * Ta) / la**2
        gb = -(Ta - c * Tb) / (la * lb)
    elif variant == "cosine":
        energy = B * np.sum(1 - c) / l0
        ga = -(Tb - c * Ta) / (la * l0)
        gb = -(Ta - c * Tb) / (lb * l0)
    else:
        raise ValueError(f"bending = {variant!r}: allowed paper or cosine")
    ge = np.zeros_like(e)
    ge[:, :-1] += B * ga
    ge[:, 1:] += B * gb
    grad = np.zeros((nf, nv, 3))
    grad[:, :-1] -= ge
    grad[:, 1:] += ge
    return float(energy), grad[..., :2]


def energy(xy: np.ndarray, pairs: np.ndarray, model: Model, exhaustive: bool = False) -> Energy:
    """Total reference energy of vertices ``xy`` (N_f, N_v, 2) with the given model."""
    xy = np.asarray(xy, float)
    eb, gb = bending(xy, model.l0, model.B, model.bending)
    ec, gc = cohesion(xy, pairs, model.l0, model.eps, exhaustive=exhaustive)
    return Energy(eb, ec, gb + gc)
