"""The neighbour graph G = G_F ∩ G_P of Section IV, and the triangles that carry hole barriers.

G_P: the power diagram of the fields of view (circles (c_k, Delta_k) on the ground, weights Delta_k^2);
its dual is the regular (weighted Delaunay) triangulation. An edge of G is a power-diagram edge between
two agents whose fields of view overlap and whose conic Voronoi cells (4) touch.

Ties: four co-circular centres with equal power (a symmetric square) admit both diagonals. Each weight
gets a tiny perturbation fixed by the agent's id (about 1e-7 m^2), so every agent that looks at the same
agents picks the same diagonal.
"""

from __future__ import annotations

import numpy as np

_TIE = 1e-7  # m^2
_TOL = 1e-12


def tie_break(ids: np.ndarray) -> np.ndarray:
    """The per-id weight perturbation [m^2], in [1e-7, 2e-7), not affine in the id."""
    ids = np.asarray(ids, dtype=float)
    return _TIE * (1.0 + np.mod(ids * 0.6180339887498949 + ids**2 * 0.41421356237, 1.0))


def _all_pairs(m: int) -> np.ndarray:
    a, b = np.triu_indices(m, 1)
    return np.stack([a, b], axis=1)


def _weights(radii: np.ndarray, ids: np.ndarray) -> np.ndarray:
    return np.asarray(radii, float) ** 2 + tie_break(ids)


def power_edges(centres: np.ndarray, radii: np.ndarray, ids: np.ndarray,
                pairs: list[tuple[int, int]] | None = None) -> set[tuple[int, int]]:
    """Pairs (a, b), a < b (indices into centres (m, 2)), whose power cells share a segment of positive
    length. `pairs` limits the test to those pairs (default: all)."""
    c = np.asarray(centres, float).reshape(-1, 2)
    m = len(c)
    w = _weights(radii, ids)
    if m < 2 or (pairs is not None and not pairs):
        return set()
    ab = np.array(pairs, dtype=int) if pairs is not None else _all_pairs(m)
    a, b = ab[:, 0], ab[:, 1]
    n = c[b] - c[a]  # (P, 2)
    nn = np.sum(n * n, axis=1)
    ok = nn > 0
    nn = np.where(ok, nn, 1.0)
    # Radical axis of a and b: 2 n . P = |c_b|^2 - |c_a|^2 - w_b + w_a, walked as P(t) = P0 + t d.
    sq = np.sum(c * c, axis=1)
    rhs = sq[b] - sq[a] - w[b] + w[a]
    p0 = n * (rhs / (2.0 * nn))[:, None]
    d = np.stack([-n[:, 1], n[:, 0]], axis=1) / np.sqrt(nn)[:, None]
    # Every other circle k must have no smaller power than a along the edge:
    # g_k(P(t)) = alpha t + beta >= 0 with g_k(P) = pow_k(P) - pow_a(P) (linear in P).
    ex = c[None, :, 0] - c[a][:, None, 0]  # (P, m): c_k - c_a
    ey = c[None, :, 1] - c[a][:, None, 1]
    alpha = -2.0 * (d[:, 0:1] * ex + d[:, 1:2] * ey)
    beta = -2.0 * (p0[:, 0:1] * ex + p0[:, 1:2] * ey) + (sq[None, :] - sq[a][:, None]) - w[None, :] + w[a][:, None]
    other = np.ones((len(ab), m), dtype=bool)
    rows = np.arange(len(ab))
    other[rows, a] = False
    other[rows, b] = False
    flat = np.abs(alpha) <= 1e-15
    blocked = np.any(other & flat & (beta < -_TOL * (1.0 + np.abs(beta))), axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -beta / alpha
    use = other & ~flat
    lo = np.max(np.where(use & (alpha > 0), t, -np.inf), axis=1)
    hi = np.min(np.where(use & (alpha < 0), t, np.inf), axis=1)
    keep = ok & ~blocked & (hi - lo > _TOL)
    return {(int(x), int(y)) for x, y in ab[keep]}


def regular_triangles(centres: np.ndarray, radii: np.ndarray, ids: np.ndarray,
                      edges: set[tuple[int, int]] | None = None) -> list[tuple[int, int, int]]:
    """Triangles (a, b, c), a < b < c, of the regular triangulation: three power edges meeting at a
    vertex of the power diagram (their radical centre has no smaller power to any other circle)."""
    c = np.asarray(centres, float).reshape(-1, 2)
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
    t = np.array(cand)
    ca, cb, ck = c[t[:, 0]], c[t[:, 1]], c[t[:, 2]]
    sq = np.sum(c * c, axis=1)
    # Radical centre v: 2 (c_b - c_a) . v = rb, 2 (c_k - c_a) . v = rk, by Cramer's rule.
    m1, m2 = 2.0 * (cb - ca), 2.0 * (ck - ca)
    rb = sq[t[:, 1]] - sq[t[:, 0]] - w[t[:, 1]] + w[t[:, 0]]
    rk = sq[t[:, 2]] - sq[t[:, 0]] - w[t[:, 2]] + w[t[:, 0]]
    det = m1[:, 0] * m2[:, 1] - m1[:, 1] * m2[:, 0]
    scale = np.maximum(np.abs(m1).max(axis=1), np.abs(m2).max(axis=1)) ** 2
    ok = np.abs(det) > 1e-12 * scale
    det = np.where(ok, det, 1.0)
    v = np.stack([(rb * m2[:, 1] - m1[:, 1] * rk) / det, (m1[:, 0] * rk - rb * m2[:, 0]) / det], axis=1)
    pw = np.sum((c[None, :, :] - v[:, None, :]) ** 2, axis=2) - w[None, :]  # (T, m)
    pa = pw[np.arange(len(t)), t[:, 0]]
    vertex = np.all(pw >= (pa - 1e-9 * (1.0 + np.abs(pa)))[:, None], axis=1)
    return [tuple(int(x) for x in row) for row in t[ok & vertex]]  # type: ignore[misc]


def fov_overlap(centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """(m, m) bool: fields of view i and j overlap in an area (|c_i - c_j| < Delta_i + Delta_j), i != j."""
    c = np.asarray(centres, float).reshape(-1, 2)
    r = np.asarray(radii, float)
    dist = np.linalg.norm(c[:, None] - c[None], axis=2)
    out = dist < r[:, None] + r[None, :]
    np.fill_diagonal(out, False)
    return out
