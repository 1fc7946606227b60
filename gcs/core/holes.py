"""Holes after Definition 1, counted from the fields of view alone (never from the barrier values).

A hole is a bounded component of Q minus U, U the union of the closed field-of-view disks, whose closure
lies in the interior of Q: it touches neither Q's boundary nor the outside of Q. Two detectors:

`exact_holes` (what the product reports) works on the disks themselves, no grid:

1. Disks inside another disk (coincident ones included: the first is kept) add nothing to U and are
   dropped. Every other pair of circles that cross or touch covers an angular interval of each circle;
   the rest of each circle, the *exposed arcs*, is the boundary of U. Traversed counter-clockwise around
   its own disk, an exposed arc has U on its left.
2. Arcs are chained into closed cycles combinatorially: an arc of circle i that ends where i enters disk
   j continues on the arc of circle j that starts where j leaves disk i (the same point). At a tangency
   (the pair's covered interval has length 0) the same rule switches circles, so two closed disks that
   touch at a point join U there and split the complement: three pairwise tangent disks seal the
   curvilinear triangle between them (a hole of positive area), two tangent disks seal nothing.
3. By Green's theorem on the arcs, a cycle that bounds a bounded component C of the complement from
   outside runs clockwise around it: its signed area is negative, -(area enclosed) + (area of islands
   that touch it). Every other cycle (the outer boundary of a component of U) is counter-clockwise.
   So the holes of U are the clockwise cycles, one each.
4. Q is convex, the intersection of its edges' half-planes: C's closure lies in Q's interior exactly
   when every arc of C's clockwise cycle lies strictly inside every half-plane. The least signed
   distance of an arc to an edge's line is exact (its endpoints, or the arc's extreme point in the
   edge's outward normal direction when the arc contains it).
5. A hole's area is -(its cycle's signed area) minus the enclosed area of each counter-clockwise cycle
   (island: a component of U inside the hole, its own holes included) whose innermost enclosing
   clockwise cycle it is (winding numbers of the arcs about a point of the island).

Tolerances, relative to the scene's size L = the largest |coordinate| or radius among the disks and Q's
vertices, taken about the centres' mean: two circles meet when d <= r_i + r_j + 1e-12 L (so a pair
within 1e-12 L of tangency touches and seals; a pair farther apart is apart), a disk is inside another when
d + r_i <= r_j + 1e-12 L; covered intervals of a circle closer than 1e-9 rad merge (an exposed sliver
shorter than 1e-9 r_i is ignored); a hole touches Q's boundary when its cycle comes within 1e-12 L of
it; a cycle with |signed area| <= 1e-18 L^2, or a hole with a smaller area, is degenerate (the
zero-area 'hole' of three circles through one point) and not counted: holes smaller than about 1e-9 L
across, below what the angular tolerance resolves. Areas are computed about a point of each cycle, with
differences of sines as products, so a small hole's area is accurate to about 1e-16 L times its size.
In degenerate configurations (three circles through one point, within the tolerances) the combinatorial
chaining can miss a partner; the loose ends are then joined to the nearest free starts (they are within
the tolerances of each other).

`find_holes` is the grid cross-check (and what the plots shade). Cell centres are covered or free. The
digital topology must be a consistent pair (Rosenfeld): free cells 8-connected, covered cells
4-connected, so that a seal is a 4-connected chain of covered centres, and a diagonal step through two
covered cells that only touch at corners leaks. The opposite pair (free 4-connected) cries wolf at every
place where two circles cross: the free region there is a wedge of angle pi - phi (phi the angle between
the two radii at the crossing point) narrowing to the point, and a free centre near its tip can have its
four edge-neighbours covered, one pair by each disk, while the wedge is open. With 8-connected free cells
there is always a step d among the 8 within 22.5 deg of the wedge's bisector; it points away from both
centres (angle to each outward normal <= phi/2 + 22.5 deg < 90 deg) whenever the wedge is wider than 45
deg, so g(p + d) = g(p) + 2 d.(p - c) + |d|^2 > 0 for g = |. - c|^2 - r^2 of both disks (p - c is
nearly the crossing point's radius while p is a few cells from it, small against the radii): a free
centre in the wedge has a free neighbour farther out, and no free cell near a crossing is sealed
(4-connected free cells need a wedge wider than 90 deg for the same argument, which the paper mission's
crossings often are not). What the 8-connected choice cannot see are features narrower than a cell:
two disks overlapping by less than about a cell's diagonal may leave only corner-touching covered
centres (a missed seal), a wedge narrower than 45 deg may still trap a cell, a hole may hold no cell
centre. Where the grid resolves the geometry the two detectors agree (the unit tests check it on random
configurations). A free component is a hole when it is 8-connected to neither a cell outside Q nor the
edge of the grid.

Cost of `exact_holes`: compiled with numba (tests/test_core_holes.py holds it to the numpy reference in
tests/reference.py); the pairs are found by a sweep along x, the rest is
O(arcs). Two kernel calls with numpy's arctan2 between them, and a second pass when islands need winding
tests. Medians of many calls on one core: about 0.013 ms for the paper's four agents (0.019 ms with a
hole), 0.016 / 0.04 / 0.055 ms for the benchmarks' lattice teams of 16 / 64 / 100 (about the same with a
few holes; 0.08 / 0.14 ms for 64 / 100 disks with 30 / 56 holes), where the numpy implementation took
0.2-0.35 ms for four and 0.27 / 0.56 / 0.9 ms for the lattices (1.0 / 1.8 ms with 30 / 56 holes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy import ndimage

from gcs.core.grid import Grid
from gcs.core.sensing import fov_radius

TWO_PI = 2.0 * math.pi
LEN_TOL = 1e-12  # tangency, containment, touching Q: relative to the scene size L
ANG_TOL = 1e-9  # [rad] covered intervals of one circle closer than this merge
AREA_TOL = 1e-18  # relative to L^2: cycles and holes of smaller area are degenerate


@dataclass(frozen=True, eq=False)
class Holes:
    """count: number of holes; area: their total area [m^2]; labels: (ny, nx) hole id per cell, 0 elsewhere."""

    count: int
    area: float
    labels: np.ndarray


@dataclass(frozen=True, eq=False)
class ExactHoles:
    """count: number of holes; area: their total area [m^2]; areas: each hole's area [m^2] (largest
    first); points: (count, 2) a point inside each hole [m], in the same order."""

    count: int
    area: float
    areas: tuple[float, ...]
    points: np.ndarray


def _no_holes() -> ExactHoles:
    return ExactHoles(0, 0.0, (), np.zeros((0, 2)))


def covered(centres: np.ndarray, radii: np.ndarray, grid: Grid) -> np.ndarray:
    """(ny, nx) bool: the cell centre lies in at least one field of view (disk (c_k, Delta_k))."""
    cov = np.zeros(grid.shape, dtype=bool)
    for (cx, cy), rad in zip(np.asarray(centres, float).reshape(-1, 2), np.asarray(radii, float), strict=True):
        sy, sx = grid.window(cx, cy, rad)
        if sy.start == sy.stop or sx.start == sx.stop:
            continue
        d2 = (grid.y[sy, None] - cy) ** 2 + (grid.x[None, sx] - cx) ** 2
        cov[sy, sx] |= d2 <= rad * rad
    return cov


_EIGHT = np.ones((3, 3), dtype=bool)


def find_holes(centres: np.ndarray, radii: np.ndarray, grid: Grid) -> Holes:
    """Holes of the team's coverage of Q on the grid (8-connected free cells). centres: (n, 2) [m];
    radii: (n,) [m]."""
    gap = grid.inside & ~covered(centres, radii, grid)
    # Pad with a ring of "outside" so that components reaching the grid edge join the outside; cells
    # outside Q are free too, so a component touching one (even at a corner) joins the outside.
    free = np.pad(gap | ~grid.inside, 1, constant_values=True)
    labels, _ = ndimage.label(free, structure=_EIGHT)
    outside = np.unique(labels[np.pad(~grid.inside, 1, constant_values=True)])
    hole_labels = labels[1:-1, 1:-1].copy()
    hole_labels[~gap | np.isin(hole_labels, outside)] = 0
    ids = np.unique(hole_labels[hole_labels > 0])
    relabelled = np.zeros_like(hole_labels)
    for new, old in enumerate(ids, start=1):
        relabelled[hole_labels == old] = new
    area = float(np.count_nonzero(relabelled)) * grid.res**2
    return Holes(int(ids.size), area, relabelled)


def count_holes(states: np.ndarray, grid: Grid, r: float) -> int:
    """Grid count of holes for states (n, 4) rows (x, y, z, lambda); Delta = r z / lambda."""
    s = np.asarray(states, float).reshape(-1, 4)
    return find_holes(s[:, :2], fov_radius(s[:, 2], s[:, 3], r), grid).count


# ---- exact ---------------------------------------------------------------------------------------------
# Compiled with numba: `_prepare` (input to the pairs that meet), then `_holes` (`_cycles`: arcs, cycles,
# areas, holes; `_islands`: islands, the holes' areas and points), with numpy's arctan2 between them.
# numpy's float64 arctan2 need not be the C library's atan2, which numba calls (on a CPU with AVX-512 it is
# SVML's, and the two differ in the last bit for about 7 % of arguments), while sin, cos, hypot, sqrt and
# the float modulo are the C library's or IEEE's in both. So every arctan2 is numpy's: the pairs' and the
# edges' between the two kernels, the winding tests' between a first and a second pass of `_holes`. With
# the same formulas and numpy's stable sort orders, the kernels follow the numpy implementation they
# replaced (tests/reference.py keeps it, tests/test_core_holes.py holds them to it).


@njit(cache=True)
def _sum(x: np.ndarray, lo: int, n: int) -> float:
    """The sum of x[lo:lo + n]."""
    s = 0.0
    for k in range(lo, lo + n):
        s += x[k]
    return s


@njit(cache=True)
def _np_max(a: float, b: float) -> float:
    """np.maximum(a, b): NaN if a is NaN, else the larger (b on a tie, so max(-0.0, 0.0) = 0.0)."""
    return a if a > b or a != a else b


@njit(cache=True)
def _np_min(a: float, b: float) -> float:
    """np.minimum(a, b), likewise."""
    return a if a < b or a != a else b


@njit(cache=True)
def _x_neighbours(c: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray]:
    """For each disk i (centres c (n, 2) [m]) the others with |x_j - x_i| <= width [m] (the difference as
    floating point gives it): nb[first[i]:first[i + 1]], in no particular order. A sweep along x, sorted."""
    n = c.shape[0]
    by_x = np.argsort(c[:, 0])
    at = np.empty(n, dtype=np.int64)
    for p in range(n):
        at[by_x[p]] = p
    nb = np.empty(n * (n - 1), dtype=np.int64)
    first = np.zeros(n + 1, dtype=np.int64)
    count = 0
    for i in range(n):
        first[i] = count
        # Sorted by x, the difference only grows away from i (rounding is monotonic): stop at the first too far.
        for step in (-1, 1):
            p = at[i] + step
            while 0 <= p < n and abs(c[by_x[p], 0] - c[i, 0]) <= width:
                nb[count] = by_x[p]
                count += 1
                p += step
    first[n] = count
    return first, nb


@njit(cache=True)
def _prepare(c: np.ndarray, r: np.ndarray, poly: np.ndarray) -> tuple[int, np.ndarray, np.ndarray, np.ndarray,
                                                                      float, float, np.ndarray, np.ndarray,
                                                                      np.ndarray, np.ndarray]:
    """Everything before the arcs (exact_holes's input: c (n, 2) [m], r (n,) [m], poly (V, 2) [m]): check
    the input, drop the disks of radius <= 0, centre on the disks' mean, the tolerances, drop the disks
    inside others (of coincident ones keep the first), the pairs of circles that meet, Q's edges.

    Returns (status, c (m, 2) [m] and r (m,) [m] the disks kept, centred; origin (2,) [m]; tol [m];
    area_tol [m^2]; pairs (P, 2) the (i, j) that meet, i then j ascending; edges (V, 3): Q counter-clockwise
    and centred, each edge's inward unit normal and its offset [m]; y, x (2 P + V,): the arctan2 arguments
    numpy takes next: (h, a) of each pair (its half-angle alpha [rad]), (dy, dx) (the direction theta [rad]
    from c_i to c_j), and each edge normal (its angle)). status 0; 1: non-finite input; 2: Q has fewer than
    3 vertices; 3: fewer than 3 disks are left (no hole, the rest is empty)."""
    n, nv = r.size, poly.shape[0]
    none2, none1 = np.empty((0, 2)), np.empty(0)
    none_pairs, none_edges = np.empty((0, 2), dtype=np.int64), np.empty((0, 3))
    for k in range(n):
        if not (math.isfinite(c[k, 0]) and math.isfinite(c[k, 1]) and math.isfinite(r[k])):
            return 1, none2, none1, np.zeros(2), 0.0, 0.0, none_pairs, none_edges, none1, none1
    for k in range(nv):
        if not (math.isfinite(poly[k, 0]) and math.isfinite(poly[k, 1])):
            return 1, none2, none1, np.zeros(2), 0.0, 0.0, none_pairs, none_edges, none1, none1
    if nv < 3:
        return 2, none2, none1, np.zeros(2), 0.0, 0.0, none_pairs, none_edges, none1, none1
    m = 0
    for k in range(n):
        if r[k] > 0:
            m += 1
    if m < 3:  # a hole needs a cycle of at least three disks
        return 3, none2, none1, np.zeros(2), 0.0, 0.0, none_pairs, none_edges, none1, none1
    ck, rk = np.empty((m, 2)), np.empty(m)
    q = 0
    for k in range(n):
        if r[k] > 0:
            ck[q, 0], ck[q, 1], rk[q] = c[k, 0], c[k, 1], r[k]
            q += 1
    # The mean as numpy takes it over axis 0: the sum in order, then divided.
    sx, sy = ck[0, 0], ck[0, 1]
    for k in range(1, m):
        sx += ck[k, 0]
        sy += ck[k, 1]
    origin = np.empty(2)
    origin[0], origin[1] = sx / m, sy / m
    scale = 0.0
    for k in range(m):
        ck[k, 0] -= origin[0]
        ck[k, 1] -= origin[1]
        scale = max(scale, abs(ck[k, 0]), abs(ck[k, 1]), rk[k])
    pc = np.empty((nv, 2))
    for k in range(nv):
        pc[k, 0], pc[k, 1] = poly[k, 0] - origin[0], poly[k, 1] - origin[1]
        scale = max(scale, abs(pc[k, 0]), abs(pc[k, 1]))
    tol = LEN_TOL * scale
    area_tol = AREA_TOL * scale * scale

    # Every pair of disks that can meet or nest is within `width` in x: C's hypot is within an ulp, so
    # d >= |dx|, and floating-point addition is monotonic, so these bounds skip only pairs the tests below
    # would reject. The same bounds skip the hypot where they decide.
    rmax = 0.0
    for k in range(m):
        rmax = max(rmax, rk[k])
    first_nb, nb = _x_neighbours(ck, (rmax + rmax) + tol)

    # Drop the disks inside another one: i inside j when d + r_i <= r_j + tol.
    drop = np.zeros(m, dtype=np.bool_)
    kept = m
    for i in range(m):
        for q in range(first_nb[i], first_nb[i + 1]):
            j = nb[q]
            if rk[i] > rk[j] + tol:
                continue
            dx, dy = ck[i, 0] - ck[j, 0], ck[i, 1] - ck[j, 1]
            if abs(dx) + rk[i] > rk[j] + tol or abs(dy) + rk[i] > rk[j] + tol:
                continue
            d = math.hypot(dx, dy)
            if d + rk[i] <= rk[j] + tol and (j < i or not d + rk[j] <= rk[i] + tol):
                drop[i] = True
                kept -= 1
                break
    if kept < 3:
        return 3, none2, none1, np.zeros(2), 0.0, 0.0, none_pairs, none_edges, none1, none1
    cc, rr = np.empty((kept, 2)), np.empty(kept)
    new = np.full(m, -1, dtype=np.int64)
    q = 0
    for k in range(m):
        if not drop[k]:
            cc[q, 0], cc[q, 1], rr[q] = ck[k, 0], ck[k, 1], rk[k]
            new[k] = q
            q += 1

    # The pairs that meet: d <= r_i + r_j + tol, i then j ascending (as np.nonzero lists them).
    found = np.empty((nb.size, 2), dtype=np.int64)
    found_d = np.empty(nb.size)
    npairs = 0
    for k in range(m):
        i = new[k]
        if i < 0:
            continue
        for q in range(first_nb[k], first_nb[k + 1]):
            j = new[nb[q]]
            if j < 0:
                continue
            reach = (rr[i] + rr[j]) + tol
            dx, dy = cc[j, 0] - cc[i, 0], cc[j, 1] - cc[i, 1]
            if abs(dx) > reach or abs(dy) > reach:
                continue
            d = math.hypot(dx, dy)
            if d <= reach:
                found[npairs, 0] = i
                p = npairs  # insertion: j ascending among i's pairs
                while p > 0 and found[p - 1, 0] == i and found[p - 1, 1] > j:
                    found[p, 1], found_d[p] = found[p - 1, 1], found_d[p - 1]
                    p -= 1
                found[p, 1], found_d[p] = j, d
                npairs += 1
    pairs = found[:npairs].copy()
    y, x = np.empty(2 * npairs + nv), np.empty(2 * npairs + nv)
    for p in range(npairs):
        i, j = pairs[p, 0], pairs[p, 1]
        dx, dy = cc[j, 0] - cc[i, 0], cc[j, 1] - cc[i, 1]
        dd = found_d[p]
        ri, rj = rr[i], rr[j]
        # Half-chord by Heron's formula with the differences formed directly (stable near tangency); a pair
        # apart by at most the tolerance gets a covered interval of length 0 (h = 0, a = r_i > 0): a tangency.
        gap = _np_max((ri + rj) - dd, 0.0)
        prod = (dd + ri + rj) * gap * (dd - ri + rj) * (dd + ri - rj)
        y[p] = math.sqrt(_np_max(prod, 0.0)) / (2.0 * dd)
        x[p] = (dd * dd + ri * ri - rj * rj) / (2.0 * dd)
        y[npairs + p], x[npairs + p] = dy, dx

    # Q counter-clockwise (by the sign of its area, numpy's sum), its edges' inward normals.
    terms = np.empty(nv)
    for k in range(nv):
        b = (k + 1) % nv
        terms[k] = pc[k, 0] * pc[b, 1] - pc[b, 0] * pc[k, 1]
    flip = not 0.5 * (0.0 + _sum(terms, 0, nv)) > 0
    edges = np.empty((nv, 3))
    for k in range(nv):
        a, b = (nv - 1 - k, nv - 1 - (k + 1) % nv) if flip else (k, (k + 1) % nv)
        ex, ey = pc[b, 0] - pc[a, 0], pc[b, 1] - pc[a, 1]
        length = math.hypot(ex, ey)
        # A repeated vertex (an edge of length 0) bounds nothing: a normal 0 and an offset -inf, clear of every arc.
        nx, ny = (-ey / length, ex / length) if length > 0 else (0.0, 0.0)
        edges[k, 0], edges[k, 1] = nx, ny
        edges[k, 2] = 0.0 + nx * pc[a, 0] + ny * pc[a, 1] if length > 0 else -math.inf  # numpy's einsum sums from 0
        y[2 * npairs + k], x[2 * npairs + k] = ny, nx
    return 0, cc, rr, origin, tol, area_tol, pairs, edges, y, x


@njit(cache=True)
def _exposed_arcs(n: int, pairs: np.ndarray, ang: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                        np.ndarray, np.ndarray, np.ndarray]:
    """The boundary of the union of n disks as arcs: (circ, theta0, theta1 > theta0 [rad], exits, enters)
    per arc, and first (n + 1,): circle i's arcs are first[i]:first[i + 1]. The arc starts where its circle
    leaves disk `exits` and ends where it enters disk `enters` (-1 for a whole circle). pairs (P, 2): the
    (i, j) that meet, i then j ascending; ang (>= 2 P,): alpha of each pair, then theta [rad]. Disks inside
    others must have been removed."""
    npairs = pairs.shape[0]
    start, end = np.empty(npairs), np.empty(npairs)
    for p in range(npairs):
        start[p] = (ang[npairs + p] - ang[p]) % TWO_PI  # Python's float modulo is numpy's
        end[p] = start[p] + 2.0 * ang[p]
    circ = np.empty(npairs + n, dtype=np.int64)
    th0, th1 = np.empty(npairs + n), np.empty(npairs + n)
    exits, enters = np.empty(npairs + n, dtype=np.int64), np.empty(npairs + n, dtype=np.int64)
    first = np.zeros(n + 1, dtype=np.int64)
    by_start = np.empty(npairs, dtype=np.int64)
    lo_a, hi_a = np.empty(npairs), np.empty(npairs)
    into, out = np.empty(npairs, dtype=np.int64), np.empty(npairs, dtype=np.int64)
    na, lo = 0, 0
    for i in range(n):
        first[i] = na
        hi = lo
        while hi < npairs and pairs[hi, 0] == i:
            hi += 1
        if lo == hi:
            circ[na], th0[na], th1[na], exits[na], enters[na] = i, 0.0, TWO_PI, -1, -1
            na += 1
            continue
        # Circle i's pairs by start, ties in pair order (np.lexsort's stable order): insertion sort.
        for k in range(lo, hi):
            q = k
            while q > lo and start[by_start[q - 1]] > start[k]:
                by_start[q] = by_start[q - 1]
                q -= 1
            by_start[q] = k
        # Covered intervals merged: [from, to], the disk entered at `from`, the disk left at `to`.
        m = 0
        for k in range(lo, hi):
            p = by_start[k]
            s, e, j = start[p], end[p], pairs[p, 1]
            if m > 0 and s <= hi_a[m - 1] + ANG_TOL:
                if e > hi_a[m - 1]:
                    hi_a[m - 1], out[m - 1] = e, j
            else:
                lo_a[m], hi_a[m], into[m], out[m] = s, e, j, j
                m += 1
        # Close the circle: the last interval may run past 2 pi over the first ones (dropped from the front).
        f = 0
        while m - f > 1 and hi_a[m - 1] >= lo_a[f] + TWO_PI - ANG_TOL:
            e, j = hi_a[f] + TWO_PI, out[f]
            f += 1
            if e > hi_a[m - 1]:
                hi_a[m - 1], out[m - 1] = e, j
        lo = hi
        if hi_a[m - 1] - lo_a[m - 1] >= TWO_PI - ANG_TOL:
            continue  # the whole circle is covered by the other disks
        cnt = m - f
        for k in range(cnt):
            nk = f + (k + 1) % cnt
            circ[na], th0[na], exits[na], enters[na] = i, hi_a[f + k], out[f + k], into[nk]
            th1[na] = lo_a[nk] + (TWO_PI if k == cnt - 1 else 0.0)
            na += 1
    first[n] = na
    return circ[:na].copy(), th0[:na].copy(), th1[:na].copy(), exits[:na].copy(), enters[:na].copy(), first


@njit(cache=True)
def _chain(circ: np.ndarray, exits: np.ndarray, enters: np.ndarray, first: np.ndarray, p_start: np.ndarray,
           p_end: np.ndarray) -> np.ndarray:
    """next[a]: the arc that follows arc a on the boundary of the union (arcs as `_exposed_arcs` gives them;
    p_start, p_end (arcs, 2) [m] their end points)."""
    count = circ.size
    nxt = np.full(count, -1, dtype=np.int64)
    used = np.zeros(count, dtype=np.bool_)
    for a in range(count):
        if enters[a] < 0:
            nxt[a] = a
            used[a] = True
            continue
        # The arc of circle `enters[a]` that starts where it leaves disk circ[a] (the last such, as a dict
        # keyed on (circle, exits) built in arc order would hold).
        b = -1
        for q in range(first[enters[a]], first[enters[a] + 1]):
            if exits[q] == circ[a]:
                b = q
        if b >= 0 and not used[b]:
            nxt[a] = b
            used[b] = True
    nl = 0
    for a in range(count):
        if nxt[a] < 0:
            nl += 1
    if nl:  # degenerate vertices (within the tolerances): join the nearest free starts
        loose, free = np.empty(nl, dtype=np.int64), np.empty(count, dtype=np.int64)
        ql = qf = 0
        for a in range(count):
            if nxt[a] < 0:
                loose[ql] = a
                ql += 1
            if not used[a]:
                free[qf] = a
                qf += 1
        dist = np.empty((nl, qf))
        for u in range(nl):
            for v in range(qf):
                dx, dy = p_end[loose[u], 0] - p_start[free[v], 0], p_end[loose[u], 1] - p_start[free[v], 1]
                dist[u, v] = math.sqrt(dx * dx + dy * dy)  # np.linalg.norm of the difference
        for _ in range(nl):
            best = 0  # np.argmin: the first least entry in row-major order
            flat = dist.ravel()
            for t in range(1, flat.size):
                if flat[t] < flat[best]:
                    best = t
            ka, kb = best // qf, best % qf
            nxt[loose[ka]] = free[kb]
            dist[ka, :] = np.inf
            dist[:, kb] = np.inf
    return nxt


@njit(cache=True)
def _arc_clear(cx: float, cy: float, rr: float, t0: float, t1: float, edges: np.ndarray, tn: np.ndarray,
               tol: float) -> bool:
    """The arc (circle (cx, cy) [m] of radius rr [m], angles t0 < t1 [rad]) lies more than tol [m] inside
    every edge's half-plane (edges (V, 3) as `_prepare` gives them, tn (V,) their normals' angles [rad]):
    its least signed distance to an edge's line is at its end points, or at its extreme point in the edge's
    outward normal direction when it contains it. An edge of length 0 (offset -inf) clears every arc."""
    for k in range(edges.shape[0]):
        centre_dist = cx * edges[k, 0] + cy * edges[k, 1] - edges[k, 2]
        if centre_dist - rr > tol:
            continue  # the whole circle is clear of this edge (least_cos >= -1, rounding is monotonic)
        reach = (tn[k] + math.pi - t0) % TWO_PI <= t1 - t0
        least_cos = -1.0 if reach else _np_min(math.cos(t0 - tn[k]), math.cos(t1 - tn[k]))
        if not centre_dist + rr * least_cos > tol:
            return False
    return True


@njit(cache=True)
def _cycles(c: np.ndarray, r: np.ndarray, pairs: np.ndarray, ang: np.ndarray, edges: np.ndarray, tol: float,
            area_tol: float) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                                   np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                                   np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                                   np.ndarray, np.ndarray]]:
    """From the pairs that meet to the holes' cycles (the arguments as `_prepare` returns them, ang (2 P + V,)
    numpy's arctan2 of its y, x): the arcs, chained into cycles, their signed areas (Green's theorem), the
    clockwise ones clear of Q's boundary (the holes), and for the islands (counter-clockwise cycles) the
    winding tests the next step may need.

    Returns (y, x, state): y, x (w,) the arctan2 arguments of those winding tests (per test, the direction
    from the probe to each arc's start, then to each arc's end); state: what `_islands` takes: (circ, theta0,
    theta1) per arc; order (arcs,): the arcs cycle by cycle, ascending within one; first (cycles + 1,): cycle
    g is order[first[g]:first[g + 1]]; areas (cycles,) [m^2] signed; holes (h,): the holes' cycles,
    ascending; longest (cycles,): each cycle's longest arc (the last of the longest); probe (cycles, 2) [m]:
    the middle of that arc; in_box (cycles, h): the probe inside the hole's box of circles; tests (cycles,
    h): the winding test's number or -1; test_at (tests + 1,): where its arguments start in y, x; c, r.
    No hole: holes is empty (and the rest after it too)."""
    n = r.size
    npairs = pairs.shape[0]
    circ, t0, t1, exits, enters, first_arc = _exposed_arcs(n, pairs, ang)
    na = circ.size
    p_start, p_end = np.empty((na, 2)), np.empty((na, 2))
    for a in range(na):
        i = circ[a]
        p_start[a, 0], p_start[a, 1] = c[i, 0] + r[i] * math.cos(t0[a]), c[i, 1] + r[i] * math.sin(t0[a])
        p_end[a, 0], p_end[a, 1] = c[i, 0] + r[i] * math.cos(t1[a]), c[i, 1] + r[i] * math.sin(t1[a])
    nxt = _chain(circ, exits, enters, first_arc, p_start, p_end)

    # The cycles: cycle_of[a] for every arc; `order` lists the arcs cycle by cycle from `first` (np.argsort
    # of cycle_of, stable: ascending within a cycle, so its first arc is the one the cycle was found from).
    cycle_of = np.full(na, -1, dtype=np.int64)
    n_cyc = 0
    for a0 in range(na):
        if cycle_of[a0] >= 0:
            continue
        a = a0
        while cycle_of[a] < 0:
            cycle_of[a] = n_cyc
            a = nxt[a]
        n_cyc += 1
    first = np.zeros(n_cyc + 1, dtype=np.int64)
    for a in range(na):
        first[cycle_of[a] + 1] += 1
    for g in range(n_cyc):
        first[g + 1] += first[g]
    order = np.empty(na, dtype=np.int64)
    fill = first[:n_cyc].copy()
    for a in range(na):
        order[fill[cycle_of[a]]] = a
        fill[cycle_of[a]] += 1

    # Green's theorem: 1/2 closed integral of (x - o) x dx, per arc plus the chord (normally of length 0)
    # from its end to the next arc's start, about an origin o on each cycle (its first arc's start),
    # so that a small cycle's area is as accurate as its size allows.
    # sin t1 - sin t0 and cos t1 - cos t0 as products, exact relative to a short arc's angle.
    arc_area = np.empty(na)
    for q in range(na):
        a = order[q]
        i, o = circ[a], order[first[cycle_of[a]]]
        ox, oy = c[i, 0] - p_start[o, 0], c[i, 1] - p_start[o, 1]
        half = math.sin(0.5 * (t1[a] - t0[a]))
        mid = 0.5 * (t0[a] + t1[a])
        rr = r[i]
        v = 0.5 * (2.0 * rr * half * (ox * math.cos(mid) + oy * math.sin(mid)) + rr * rr * (t1[a] - t0[a]))
        ex, ey = p_end[a, 0] - p_start[o, 0], p_end[a, 1] - p_start[o, 1]
        qx, qy = p_start[nxt[a], 0] - p_start[o, 0], p_start[nxt[a], 1] - p_start[o, 1]
        arc_area[q] = v + 0.5 * (ex * qy - ey * qx)  # in `order`, as np.add.reduceat sums them
    areas = np.empty(n_cyc)
    for g in range(n_cyc):
        lo, hi = first[g], first[g + 1]
        areas[g] = _sum(arc_area, lo, hi - lo)

    # The holes: clockwise cycles whose every arc is clear of Q's boundary (tested only for those).
    nv = edges.shape[0]
    tn = ang[2 * npairs:2 * npairs + nv]
    is_hole = np.zeros(n_cyc, dtype=np.bool_)
    nh = 0
    for g in range(n_cyc):
        if not areas[g] < -area_tol:
            continue
        clear = True
        for q in range(first[g], first[g + 1]):
            a = order[q]
            i = circ[a]
            if not _arc_clear(c[i, 0], c[i, 1], r[i], t0[a], t1[a], edges, tn, tol):
                clear = False
                break
        if clear:
            is_hole[g] = True
            nh += 1
    holes = np.empty(nh, dtype=np.int64)
    h = 0
    for g in range(n_cyc):
        if is_hole[g]:
            holes[h] = g
            h += 1

    # Islands: the counter-clockwise cycles inside a hole, each subtracted from its innermost hole.
    # A cycle's probe is the middle of its longest arc; a box around its circles filters the winding tests.
    n_probe = n_cyc if nh else 0
    longest = np.full(n_probe, -1, dtype=np.int64)
    for a in range(na if nh else 0):
        g, i = cycle_of[a], circ[a]
        if longest[g] < 0 or (t1[a] - t0[a]) * r[i] >= (t1[longest[g]] - t0[longest[g]]) * r[circ[longest[g]]]:
            longest[g] = a  # np.lexsort((span, cycle_of)): the last of the longest
    probe = np.empty((n_probe, 2))
    for g in range(n_probe):
        a = longest[g]
        i = circ[a]
        tm = 0.5 * (t0[a] + t1[a])
        probe[g, 0], probe[g, 1] = c[i, 0] + r[i] * math.cos(tm), c[i, 1] + r[i] * math.sin(tm)
    in_box = np.zeros((n_probe, nh), dtype=np.bool_)
    for h in range(nh):
        g = holes[h]
        a = order[first[g]]
        x0, x1 = c[circ[a], 0] - r[circ[a]], c[circ[a], 0] + r[circ[a]]
        y0, y1 = c[circ[a], 1] - r[circ[a]], c[circ[a], 1] + r[circ[a]]
        for q in range(first[g] + 1, first[g + 1]):
            i = circ[order[q]]
            x0, x1 = min(x0, c[i, 0] - r[i]), max(x1, c[i, 0] + r[i])
            y0, y1 = min(y0, c[i, 1] - r[i]), max(y1, c[i, 1] + r[i])
        for k in range(n_probe):
            in_box[k, h] = x0 < probe[k, 0] < x1 and y0 < probe[k, 1] < y1
    # The winding tests an island may need: about every hole whose box holds its probe, and, where two or
    # more do, of each of those holes' probes about the others (which hole is innermost).
    tests = np.full((n_probe, nh), -1, dtype=np.int64)
    n_tests = 0
    for k in range(n_probe):
        if not areas[k] > area_tol:
            continue
        around = 0
        for h in range(nh):
            if in_box[k, h]:
                around += 1
                if tests[k, h] < 0:
                    tests[k, h] = n_tests
                    n_tests += 1
        if around < 2:
            continue
        for h in range(nh):
            for g in range(nh):
                if g != h and in_box[k, h] and in_box[k, g] and in_box[holes[h], g] and tests[holes[h], g] < 0:
                    tests[holes[h], g] = n_tests
                    n_tests += 1
    test_at = np.zeros(n_tests + 1, dtype=np.int64)
    for k in range(n_probe):
        for h in range(nh):
            if tests[k, h] >= 0:
                test_at[tests[k, h] + 1] = 2 * (first[holes[h] + 1] - first[holes[h]])
    for t in range(n_tests):
        test_at[t + 1] += test_at[t]
    y, x = np.empty(test_at[n_tests]), np.empty(test_at[n_tests])
    for k in range(n_probe):
        for h in range(nh):
            if tests[k, h] < 0:
                continue
            at, g = test_at[tests[k, h]], holes[h]
            m = first[g + 1] - first[g]
            for q in range(m):
                a = order[first[g] + q]
                y[at + q], x[at + q] = p_start[a, 1] - probe[k, 1], p_start[a, 0] - probe[k, 0]
                y[at + m + q], x[at + m + q] = p_end[a, 1] - probe[k, 1], p_end[a, 0] - probe[k, 0]
    return y, x, (circ, t0, t1, order, first, areas, holes, longest, probe, in_box, tests, test_at, c, r)


@njit(cache=True)
def _winding(px: float, py: float, ang: np.ndarray, at: int, circ: np.ndarray, t0: np.ndarray, t1: np.ndarray,
             arcs: np.ndarray, c: np.ndarray, r: np.ndarray) -> bool:
    """The closed chain of the arcs `arcs` (in this order) winds about (px, py) [m] (winding number not 0).
    ang[at:at + 2 m]: numpy's arctan2 of the directions from the point to the m arcs' starts, then ends."""
    m = arcs.size
    turn = np.empty(m)
    for q in range(m):
        a = arcs[q]
        i = circ[a]
        a0, a1 = ang[at + q], ang[at + m + q]
        inside = math.hypot(px - c[i, 0], py - c[i, 1]) < r[i]
        # Seen from inside its disk, the direction to a point running ccw on the circle turns ccw,
        # monotonically, by 2 pi per turn; from outside it swings by less than pi.
        if t1[a] - t0[a] >= TWO_PI - ANG_TOL:
            turn[q] = TWO_PI if inside else 0.0
        elif inside:
            turn[q] = (a1 - a0) % TWO_PI
        else:
            turn[q] = (a1 - a0 + math.pi) % TWO_PI - math.pi
    # The winding number is round(sum / 2 pi) (Python's round: half to even), not 0 when |sum / 2 pi| > 1/2.
    return abs(_sum(turn, 0, m) / TWO_PI) > 0.5


@njit(cache=True)
def _islands(state: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                          np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray],
             ang: np.ndarray, origin: np.ndarray, area_tol: float) -> tuple[np.ndarray, np.ndarray]:
    """The holes' areas: -(signed area of its cycle) minus the area of each island whose innermost enclosing
    hole it is (state as `_cycles` returns it; ang: numpy's arctan2 of its y, x). Returns (areas (count,)
    [m^2] of the holes larger than area_tol, largest first, and points (count, 2) [m], one in each, in
    the frame of the input (origin (2,) [m]: the centres' mean))."""
    circ, t0, t1, order, first, areas, holes, longest, probe, in_box, tests, test_at, c, r = state
    nh = holes.size
    wind = np.zeros(test_at.size - 1, dtype=np.bool_)
    for k in range(tests.shape[0]):
        for h in range(nh):
            t = tests[k, h]
            if t >= 0:
                g = holes[h]
                wind[t] = _winding(probe[k, 0], probe[k, 1], ang, test_at[t], circ, t0, t1,
                                   order[first[g]:first[g + 1]], c, r)
    hole_area = np.empty(nh)
    for h in range(nh):
        hole_area[h] = -areas[holes[h]]
    around = np.empty(nh, dtype=np.int64)
    for k in range(areas.size):
        if not areas[k] > area_tol:
            continue
        m = 0
        for h in range(nh):
            if in_box[k, h] and wind[tests[k, h]]:
                around[m] = h
                m += 1
        if m > 1:  # nested holes: the innermost is enclosed by all the others (max: the first of the most)
            best, most = -1, -1
            for u in range(m):
                h = around[u]
                inside_of = 0
                for v in range(m):
                    g = around[v]
                    if g != h and in_box[holes[h], g] and wind[tests[holes[h], g]]:
                        inside_of += 1
                if inside_of > most:
                    best, most = h, inside_of
            around[0] = best
        if m:
            hole_area[around[0]] -= areas[k]

    # The holes left, largest first (np.argsort(-area, kind="stable"): ties in hole order).
    rank = np.empty(nh, dtype=np.int64)
    count = 0
    for h in range(nh):
        if hole_area[h] > area_tol:
            q = count
            while q > 0 and -hole_area[rank[q - 1]] > -hole_area[h]:
                rank[q] = rank[q - 1]
                q -= 1
            rank[q] = h
            count += 1
    sizes = np.empty(count)
    points = np.empty((count, 2))
    for q in range(count):
        sizes[q] = hole_area[rank[q]]
        px, py = _point_in_hole(longest[holes[rank[q]]], circ, t0, t1, c, r)
        points[q, 0], points[q, 1] = px + origin[0], py + origin[1]
    return sizes, points


@njit(cache=True)
def _point_in_hole(a: int, circ: np.ndarray, t0: np.ndarray, t1: np.ndarray, c: np.ndarray,
                   r: np.ndarray) -> tuple[float, float]:
    """A point [m] of the hole that arc a bounds: just outside the arc's middle on a radial segment that no
    other disk reaches (the step, 1 % of the radius, halves until none does; 60 times at most, then the
    arc's middle itself)."""
    i = circ[a]
    tm = 0.5 * (t0[a] + t1[a])
    ux, uy = math.cos(tm), math.sin(tm)
    fx, fy = c[i, 0] + r[i] * ux, c[i, 1] + r[i] * uy
    step = 0.01 * r[i]
    for _ in range(60):
        ok = True
        for k in range(r.size):
            if k == i:
                continue
            # The point of the segment [foot, foot + step u] nearest to c_k (np.clip of its parameter).
            relx, rely = c[k, 0] - fx, c[k, 1] - fy
            s = _np_min(_np_max(relx * ux + rely * uy, 0.0), step)
            ex, ey = relx - s * ux, rely - s * uy
            if abs(ex) > r[k] or abs(ey) > r[k]:
                continue  # hypot(ex, ey) >= max(|ex|, |ey|) (C's hypot is within an ulp): far enough
            if not math.hypot(ex, ey) > r[k]:
                ok = False
                break
        if ok:
            return fx + step * ux, fy + step * uy
        step *= 0.5
    return fx, fy


@njit(cache=True)
def _holes(c: np.ndarray, r: np.ndarray, pairs: np.ndarray, ang: np.ndarray, edges: np.ndarray, tol: float,
           area_tol: float, origin: np.ndarray, wang: np.ndarray
           ) -> tuple[bool, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """`_cycles` then `_islands` (the arguments as `_prepare` returns them, ang numpy's arctan2 of its y, x).
    Returns (more, y, x, areas, points): when the islands need winding tests and wang is empty, more is True
    and y, x are their arctan2 arguments (call again with wang = numpy's arctan2 of them; the steps before
    are repeated, deterministically); otherwise the holes' areas (count,) [m^2], largest first, and points
    (count, 2) [m]."""
    y, x, state = _cycles(c, r, pairs, ang, edges, tol, area_tol)
    if not state[6].size:  # no hole
        return False, y, x, np.empty(0), np.empty((0, 2))
    if y.size and not wang.size:
        return True, y, x, np.empty(0), np.empty((0, 2))
    sizes, points = _islands(state, wang, origin, area_tol)
    return False, y, x, sizes, points


_NO_ANGLES = np.empty(0)


def exact_holes(centres: np.ndarray, radii: np.ndarray, polygon: np.ndarray) -> ExactHoles:
    """Holes of the union of the closed disks (centres (n, 2) [m], radii (n,) [m]) in the convex
    polygon Q (V, 2) [m] (either orientation), after Definition 1, exactly up to the tolerances of the
    module docstring. Disks with a radius <= 0 are ignored; non-finite input raises ValueError."""
    c = np.ascontiguousarray(centres, dtype=float).reshape(-1, 2)
    r = np.ascontiguousarray(radii, dtype=float).reshape(-1)
    poly = np.ascontiguousarray(polygon, dtype=float).reshape(-1, 2)
    if c.shape[0] != r.size:
        raise ValueError(f"{c.shape[0]} centres but {r.size} radii")
    status, c, r, origin, tol, area_tol, pairs, edges, y, x = _prepare(c, r, poly)
    if status == 1:
        raise ValueError("centres, radii and polygon must be finite")
    if status == 2:
        raise ValueError("the polygon needs at least 3 vertices")
    if status:
        return _no_holes()
    # numpy's arctan2 between the kernels (see above): the pairs' angles, then the winding tests' if needed.
    ang = np.arctan2(y, x)
    more, y, x, sizes, points = _holes(c, r, pairs, ang, edges, tol, area_tol, origin, _NO_ANGLES)
    if more:
        _, _, _, sizes, points = _holes(c, r, pairs, ang, edges, tol, area_tol, origin, np.arctan2(y, x))
    if not sizes.size:
        return _no_holes()
    return ExactHoles(int(sizes.size), float(sizes.sum()), tuple(sizes.tolist()), points)
