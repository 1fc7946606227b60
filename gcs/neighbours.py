"""The neighbour graph G = G_F ∩ G_P of Section IV, and the triangles that carry hole barriers.

G_P: the power diagram of the fields of view (circles (c_k, Delta_k) on the ground, weights Delta_k^2);
its dual is the regular (weighted Delaunay) triangulation. An edge of G is a power-diagram edge between
two agents whose fields of view overlap and whose conic Voronoi cells (4) touch.

Ties: four co-circular centres with equal power (a symmetric square) admit both diagonals. Each weight
gets a tiny perturbation fixed by the agent's id (about 1e-7 m^2), so every agent that looks at the same
agents picks the same diagonal.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from gcs import kernels

_TIE = 1e-7  # m^2
_TOL = 1e-12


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
    return np.asarray(radii, float) ** 2 + tie_break(ids)


def power_edges(centres: np.ndarray, radii: np.ndarray, ids: np.ndarray,
                pairs: list[tuple[int, int]] | None = None) -> set[tuple[int, int]]:
    """Pairs (a, b), a < b (indices into centres (m, 2)), whose power cells share a segment of positive
    length. `pairs` limits the test to those pairs (default: all)."""
    c = np.ascontiguousarray(np.asarray(centres, float).reshape(-1, 2))
    m = len(c)
    if m < 2 or (pairs is not None and not pairs):
        return set()
    ab = np.array(pairs, dtype=np.int64).reshape(-1, 2) if pairs is not None else _all_pairs(m)
    keep = kernels.power_edges(c, _weights(radii, ids), ab, _TOL)
    return set(map(tuple, ab[keep].tolist()))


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
    ok = kernels.power_vertices(c, w, t)
    return [(int(x), int(y), int(z)) for x, y, z in t[ok]]


def fov_overlap(centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """(m, m) bool: fields of view i and j overlap in an area (|c_i - c_j| < Delta_i + Delta_j), i != j."""
    c = np.asarray(centres, float).reshape(-1, 2)
    r = np.asarray(radii, float)
    dist = np.linalg.norm(c[:, None] - c[None], axis=2)
    out = dist < r[:, None] + r[None, :]
    np.fill_diagonal(out, False)
    return out
