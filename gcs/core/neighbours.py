"""The neighbour graph G = G_F ∩ G_P of Section IV, and the triangles that carry hole barriers.

G_P: the power diagram of the fields of view (circles (c_k, Delta_k) on the ground, weights Delta_k^2);
its dual is the regular (weighted Delaunay) triangulation. An edge of G is a power-diagram edge between
two agents whose fields of view overlap and whose conic Voronoi cells (4) touch.

Ties: four co-circular centres with equal power (a symmetric square) admit both diagonals. Each weight
gets a tiny perturbation fixed by the agent's id (about 1e-7 m^2), so every agent that looks at the same
agents picks the same diagonal.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from numba import njit

from gcs.core.barrier import power_center

_TIE = 1e-7  # m^2
_TOL = 1e-12


@njit(cache=True)
def _power_spans(c: np.ndarray, w: np.ndarray, pairs: np.ndarray, tol: float) -> np.ndarray:
    """(P, 4) rows (ok, lo, hi, foot) for pairs[p] = (a, b): whether the power cells of a and b share a
    segment longer than tol, that segment as the interval [lo, hi] of t along the radical axis
    P(t) = P0 + t d (P0 its point nearest the origin, d = the unit normal of c_b - c_a turned left), and
    the t of the axis' foot on the line of centres (where a's power along the axis is least).

    Along the axis every other circle k needs pow_k - pow_a = alpha_k t + beta_k >= 0; the feasible t form
    the interval [lo, hi].
    """
    m = c.shape[0]
    out = np.zeros((pairs.shape[0], 4))
    for p in range(pairs.shape[0]):
        a, b = pairs[p, 0], pairs[p, 1]
        nx, ny = c[b, 0] - c[a, 0], c[b, 1] - c[a, 1]
        nn = nx * nx + ny * ny
        out[p, 1], out[p, 2], out[p, 3] = np.nan, np.nan, np.nan
        if nn == 0.0:
            continue
        sqa = c[a, 0] ** 2 + c[a, 1] ** 2
        rhs = c[b, 0] ** 2 + c[b, 1] ** 2 - sqa - w[b] + w[a]
        p0x, p0y = nx * rhs / (2.0 * nn), ny * rhs / (2.0 * nn)
        inv = 1.0 / math.sqrt(nn)
        dx, dy = -ny * inv, nx * inv
        lo, hi = -np.inf, np.inf
        ok = True
        for k in range(m):
            if k == a or k == b:
                continue
            ex, ey = c[k, 0] - c[a, 0], c[k, 1] - c[a, 1]
            alpha = -2.0 * (dx * ex + dy * ey)
            beta = -2.0 * (p0x * ex + p0y * ey) + (c[k, 0] ** 2 + c[k, 1] ** 2 - sqa) - w[k] + w[a]
            if abs(alpha) <= 1e-15:
                if beta < -tol * (1.0 + abs(beta)):
                    ok = False
                    break
                continue
            t = -beta / alpha
            if alpha > 0:
                lo = max(lo, t)
            else:
                hi = min(hi, t)
            if hi - lo <= tol:
                ok = False
                break
        ok = ok and hi - lo > tol
        out[p, 0] = 1.0 if ok else 0.0
        out[p, 1], out[p, 2] = lo, hi
        out[p, 3] = dx * c[a, 0] + dy * c[a, 1]  # the foot: P0 + t d = c_a + s n for t = d . c_a
    return out


@njit(cache=True)
def _power_vertices(c: np.ndarray, w: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """(T,) bool: the radical centre of tris[t] = (a, b, k) exists (centres not collinear) and no other
    circle has a smaller power there (it is a vertex of the power diagram)."""
    m = c.shape[0]
    out = np.zeros(tris.shape[0], dtype=np.bool_)
    for t in range(tris.shape[0]):
        a, b, k = tris[t, 0], tris[t, 1], tris[t, 2]
        good, vx, vy, _, _ = power_center(c[a, 0], c[a, 1], w[a], c[b, 0], c[b, 1], w[b], c[k, 0], c[k, 1], w[k])
        if not good:
            continue
        pa = (c[a, 0] - vx) ** 2 + (c[a, 1] - vy) ** 2 - w[a]
        limit = pa - 1e-9 * (1.0 + abs(pa))
        ok = True
        for q in range(m):
            if (c[q, 0] - vx) ** 2 + (c[q, 1] - vy) ** 2 - w[q] < limit:
                ok = False
                break
        out[t] = ok
    return out


def tie_break(ids: np.ndarray) -> np.ndarray:
    """The per-id weight perturbation [m^2], in [1e-7, 2e-7), not affine in the id."""
    ids = np.asarray(ids, dtype=float)
    return _TIE * (1.0 + np.mod(ids * 0.6180339887498949 + ids**2 * 0.41421356237, 1.0))


@lru_cache(maxsize=64)
def _all_pairs(m: int) -> np.ndarray:
    a, b = np.triu_indices(m, 1)
    out = np.stack([a, b], axis=1).astype(np.int64)
    out.flags.writeable = False
    return out


def _weights(radii: np.ndarray, ids: np.ndarray) -> np.ndarray:
    w: np.ndarray = np.asarray(radii, float) ** 2 + tie_break(ids)
    return w


def power_edges(centres: np.ndarray, radii: np.ndarray, ids: np.ndarray,
                pairs: list[tuple[int, int]] | None = None) -> set[tuple[int, int]]:
    """Pairs (a, b), a < b (indices into centres (m, 2)), whose power cells share a segment of positive
    length. `pairs` limits the test to those pairs (default: all)."""
    c = np.ascontiguousarray(np.asarray(centres, float).reshape(-1, 2))
    m = len(c)
    if m < 2 or (pairs is not None and not pairs):
        return set()
    ab = np.array(pairs, dtype=np.int64).reshape(-1, 2) if pairs is not None else _all_pairs(m)
    keep = _power_spans(c, _weights(radii, ids), ab, _TOL)[:, 0] > 0
    return set(map(tuple, ab[keep].tolist()))


def critical_power_edges(centres: np.ndarray, radii: np.ndarray, ids: np.ndarray,
                         pairs: list[tuple[int, int]]) -> set[tuple[int, int]]:
    """Of `pairs` (a, b) (indices into centres), the power edges that cross the segment of centres: the
    power along their shared power-diagram edge is least inside the edge, at the foot of the radical axis.
    Such an edge joins the union's topology on its own when the two fields of view first meet (it can
    close a loop around an uncovered pocket); any other edge joins only together with a triangle next to
    it (no change of topology)."""
    c = np.ascontiguousarray(np.asarray(centres, float).reshape(-1, 2))
    if not pairs:
        return set()
    ab = np.array(pairs, dtype=np.int64).reshape(-1, 2)
    spans = _power_spans(c, _weights(radii, ids), ab, _TOL)
    crit = (spans[:, 0] > 0) & (spans[:, 1] < spans[:, 3]) & (spans[:, 3] < spans[:, 2])
    return set(map(tuple, ab[crit].tolist()))


def regular_triangles(centres: np.ndarray, radii: np.ndarray, ids: np.ndarray,
                      edges: set[tuple[int, int]] | None = None) -> list[tuple[int, int, int]]:
    """Triangles (a, b, c), a < b < c, of the regular triangulation: three power edges meeting at a
    vertex of the power diagram (their radical centre has no smaller power to any other circle)."""
    c = np.ascontiguousarray(np.asarray(centres, float).reshape(-1, 2))
    w = _weights(radii, ids)
    if edges is None:
        edges = power_edges(c, radii, ids)
    adj: dict[int, set[int]] = {}
    for a, b in edges:
        adj.setdefault(a, set()).add(b)
        adj.setdefault(b, set()).add(a)
    cand = [(a, b, k) for a, b in sorted(edges) for k in sorted(adj[a] & adj[b]) if k > b]
    if not cand:
        return []
    t = np.array(cand, dtype=np.int64)
    ok = _power_vertices(c, w, t)
    return [(int(x), int(y), int(z)) for x, y, z in t[ok]]


def fov_overlap(centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """(m, m) bool: fields of view i and j overlap in an area (|c_i - c_j| < Delta_i + Delta_j), i != j."""
    c = np.asarray(centres, float).reshape(-1, 2)
    r = np.asarray(radii, float)
    dist = np.linalg.norm(c[:, None] - c[None], axis=2)
    out: np.ndarray = dist < r[:, None] + r[None, :]
    np.fill_diagonal(out, False)
    return out
