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

Cost of `exact_holes`: the pair tests are O(n^2) in numpy, the rest O(arcs) with small Python loops;
about 0.2-0.3 ms for the paper's four agents and 1-2 ms for 100 (median of many calls, one core).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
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


def _exposed_arcs(c: np.ndarray, r: np.ndarray, tol: float) -> tuple[list[int], list[float], list[float],
                                                                      list[int], list[int]]:
    """The boundary of the union of the disks (c, r) as arcs (circle, theta0, theta1 > theta0, exits,
    enters): the arc starts where its circle leaves disk `exits` and ends where it enters disk `enters`
    (-1 for a whole circle). Disks inside others must have been removed."""
    n = r.size
    dx = c[None, :, 0] - c[:, None, 0]
    dy = c[None, :, 1] - c[:, None, 1]
    d = np.hypot(dx, dy)
    rsum = r[:, None] + r[None, :]
    meet = d <= rsum + tol
    np.fill_diagonal(meet, False)
    ii, jj = np.nonzero(meet)
    dd = d[ii, jj]
    ri, rj = r[ii], r[jj]
    # Half-chord by Heron's formula with the differences formed directly (stable near tangency); a pair
    # apart by at most the tolerance gets a covered interval of length 0 (h = 0, a = r_i > 0): a tangency.
    gap = np.maximum(rsum[ii, jj] - dd, 0.0)
    prod = (dd + ri + rj) * gap * (dd - ri + rj) * (dd + ri - rj)
    h = np.sqrt(np.maximum(prod, 0.0)) / (2.0 * dd)
    a = (dd * dd + ri * ri - rj * rj) / (2.0 * dd)
    alpha = np.arctan2(h, a)
    theta = np.arctan2(dy[ii, jj], dx[ii, jj])
    start = np.mod(theta - alpha, TWO_PI)
    end = start + 2.0 * alpha

    circ: list[int] = []
    th0: list[float] = []
    th1: list[float] = []
    exits: list[int] = []
    enters: list[int] = []
    order = np.lexsort((start, ii))
    bounds = np.searchsorted(ii[order], np.arange(n + 1))
    s_all, e_all, j_all = start[order].tolist(), end[order].tolist(), jj[order].tolist()
    for i in range(n):
        lo, hi = int(bounds[i]), int(bounds[i + 1])
        if lo == hi:
            circ.append(i)
            th0.append(0.0)
            th1.append(TWO_PI)
            exits.append(-1)
            enters.append(-1)
            continue
        # Covered intervals merged: [from, to], the disk entered at `from`, the disk left at `to`.
        lo_a: list[float] = []
        hi_a: list[float] = []
        into: list[int] = []
        out: list[int] = []
        for k in range(lo, hi):
            s, e, j = s_all[k], e_all[k], j_all[k]
            if lo_a and s <= hi_a[-1] + ANG_TOL:
                if e > hi_a[-1]:
                    hi_a[-1], out[-1] = e, j
            else:
                lo_a.append(s)
                hi_a.append(e)
                into.append(j)
                out.append(j)
        # Close the circle: the last interval may run past 2 pi over the first ones.
        while len(lo_a) > 1 and hi_a[-1] >= lo_a[0] + TWO_PI - ANG_TOL:
            e, j = hi_a.pop(0) + TWO_PI, out.pop(0)
            lo_a.pop(0)
            into.pop(0)
            if e > hi_a[-1]:
                hi_a[-1], out[-1] = e, j
        if hi_a[-1] - lo_a[-1] >= TWO_PI - ANG_TOL:
            continue  # the whole circle is covered by the other disks
        m = len(lo_a)
        for k in range(m):
            circ.append(i)
            th0.append(hi_a[k])
            th1.append(lo_a[(k + 1) % m] + (TWO_PI if k == m - 1 else 0.0))
            exits.append(out[k])
            enters.append(into[(k + 1) % m])
    return circ, th0, th1, exits, enters


def _chain(circ: list[int], exits: list[int], enters: list[int], p_start: np.ndarray,
           p_end: np.ndarray) -> np.ndarray:
    """next[a]: the arc that follows arc a on the boundary of the union."""
    count = len(circ)
    nxt = np.full(count, -1, dtype=np.int64)
    starts = {(circ[a], exits[a]): a for a in range(count) if exits[a] >= 0}
    used = np.zeros(count, dtype=bool)
    for a in range(count):
        if enters[a] < 0:
            nxt[a] = a
            used[a] = True
            continue
        b = starts.get((enters[a], circ[a]))
        if b is not None and not used[b]:
            nxt[a] = b
            used[b] = True
    loose = np.flatnonzero(nxt < 0)
    if loose.size:  # degenerate vertices (within the tolerances): join the nearest free starts
        free = np.flatnonzero(~used)
        dist = np.linalg.norm(p_end[loose][:, None, :] - p_start[free][None, :, :], axis=2)
        for _ in range(loose.size):
            ka, kb = np.unravel_index(int(np.argmin(dist)), dist.shape)
            nxt[loose[ka]] = free[kb]
            dist[ka, :] = np.inf
            dist[:, kb] = np.inf
    return nxt


def _winding(px: float, py: float, arcs: np.ndarray, c: np.ndarray, r: np.ndarray) -> int:
    """Winding number about (px, py) of the closed chain of arcs (rows circle, theta0, theta1)."""
    i = arcs[:, 0].astype(np.int64)
    t0, t1 = arcs[:, 1], arcs[:, 2]
    cx, cy, rr = c[i, 0], c[i, 1], r[i]
    a0 = np.arctan2(cy + rr * np.sin(t0) - py, cx + rr * np.cos(t0) - px)
    a1 = np.arctan2(cy + rr * np.sin(t1) - py, cx + rr * np.cos(t1) - px)
    inside = np.hypot(px - cx, py - cy) < rr
    # Seen from inside its disk, the direction to a point running ccw on the circle turns ccw,
    # monotonically, by 2 pi per turn; from outside it swings by less than pi.
    turn = np.where(inside, np.mod(a1 - a0, TWO_PI), np.mod(a1 - a0 + math.pi, TWO_PI) - math.pi)
    turn = np.where(t1 - t0 >= TWO_PI - ANG_TOL, np.where(inside, TWO_PI, 0.0), turn)
    return round(float(turn.sum()) / TWO_PI)


def exact_holes(centres: np.ndarray, radii: np.ndarray, polygon: np.ndarray) -> ExactHoles:
    """Holes of the union of the closed disks (centres (n, 2) [m], radii (n,) [m]) in the convex
    polygon Q (V, 2) [m] (either orientation), after Definition 1, exactly up to the tolerances of the
    module docstring. Disks with a radius <= 0 are ignored; non-finite input raises ValueError."""
    c = np.asarray(centres, float).reshape(-1, 2)
    r = np.asarray(radii, float).reshape(-1)
    poly = np.asarray(polygon, float).reshape(-1, 2)
    if c.shape[0] != r.size:
        raise ValueError(f"{c.shape[0]} centres but {r.size} radii")
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(r)) and np.all(np.isfinite(poly))):
        raise ValueError("centres, radii and polygon must be finite")
    if poly.shape[0] < 3:
        raise ValueError("the polygon needs at least 3 vertices")
    keep = r > 0
    c, r = c[keep], r[keep]
    if r.size < 3:
        return _no_holes()  # a hole needs a cycle of at least three disks
    origin = c.mean(axis=0)
    c = c - origin
    poly = poly - origin
    scale = max(float(np.abs(c).max()), float(r.max()), float(np.abs(poly).max()))
    tol = LEN_TOL * scale
    area_tol = AREA_TOL * scale * scale

    # Drop the disks inside another one (of coincident disks, keep the first).
    d = np.hypot(c[:, None, 0] - c[None, :, 0], c[:, None, 1] - c[None, :, 1])
    inside = d + r[:, None] <= r[None, :] + tol
    np.fill_diagonal(inside, False)
    idx = np.arange(r.size)
    drop = np.any(inside & (~inside.T | (idx[None, :] < idx[:, None])), axis=1)
    c, r = c[~drop], r[~drop]
    if r.size < 3:
        return _no_holes()

    circ, th0, th1, exits, enters = _exposed_arcs(c, r, tol)
    if not circ:
        return _no_holes()
    ci = np.asarray(circ, dtype=np.int64)
    t0, t1 = np.asarray(th0), np.asarray(th1)
    cx, cy, rr = c[ci, 0], c[ci, 1], r[ci]
    s0, k0, s1, k1 = np.sin(t0), np.cos(t0), np.sin(t1), np.cos(t1)
    p_start = np.column_stack([cx + rr * k0, cy + rr * s0])
    p_end = np.column_stack([cx + rr * k1, cy + rr * s1])
    nxt = _chain(circ, exits, enters, p_start, p_end)

    # Least signed distance of each arc to Q's edge lines (positive inside Q).
    ccw = poly if _signed_area(poly) > 0 else poly[::-1]
    edge = np.roll(ccw, -1, axis=0) - ccw
    normal = np.column_stack([-edge[:, 1], edge[:, 0]]) / np.hypot(edge[:, 0], edge[:, 1])[:, None]
    offset = np.einsum("ij,ij->i", normal, ccw)
    tn = np.arctan2(normal[:, 1], normal[:, 0])
    centre_dist = cx[:, None] * normal[None, :, 0] + cy[:, None] * normal[None, :, 1] - offset[None, :]
    reach = np.mod(tn[None, :] + math.pi - t0[:, None], TWO_PI) <= (t1 - t0)[:, None]
    least_cos = np.where(reach, -1.0, np.minimum(np.cos(t0[:, None] - tn[None, :]), np.cos(t1[:, None] - tn[None, :])))
    arc_clear = np.min(centre_dist + rr[:, None] * least_cos, axis=1) > tol

    # The cycles: cycle_of[a] for every arc; `order` lists the arcs cycle by cycle from `first`.
    cycle_of = np.full(ci.size, -1, dtype=np.int64)
    n_cyc = 0
    for a0 in range(ci.size):
        if cycle_of[a0] >= 0:
            continue
        a = a0
        while cycle_of[a] < 0:
            cycle_of[a] = n_cyc
            a = int(nxt[a])
        n_cyc += 1
    order = np.argsort(cycle_of, kind="stable")
    first = np.searchsorted(cycle_of[order], np.arange(n_cyc))
    stop = np.append(first[1:], ci.size)
    # Green's theorem: 1/2 closed integral of (x - o) x dx, per arc plus the chord (normally of length 0)
    # from its end to the next arc's start, about an origin o on each cycle (its first arc's start),
    # so that a small cycle's area is as accurate as its size allows.
    # sin t1 - sin t0 and cos t1 - cos t0 as products, exact relative to a short arc's angle.
    o = p_start[order[first]][cycle_of]
    ox, oy = cx - o[:, 0], cy - o[:, 1]
    half = np.sin(0.5 * (t1 - t0))
    mid = 0.5 * (t0 + t1)
    arc_area = 0.5 * (2.0 * rr * half * (ox * np.cos(mid) + oy * np.sin(mid)) + rr * rr * (t1 - t0))
    e, q = p_end - o, p_start[nxt] - o
    arc_area += 0.5 * (e[:, 0] * q[:, 1] - e[:, 1] * q[:, 0])
    areas = np.add.reduceat(arc_area[order], first)
    clear = np.logical_and.reduceat(arc_clear[order], first)
    holes = np.flatnonzero((areas < -area_tol) & clear)
    if not holes.size:
        return _no_holes()

    # Islands: the counter-clockwise cycles inside a hole, each subtracted from its innermost hole.
    # A cycle's probe is the middle of its longest arc; a box around its circles filters the winding tests.
    span = (t1 - t0) * rr
    by_span = np.lexsort((span, cycle_of))
    longest = by_span[stop - 1]  # the last, longest, arc of each cycle
    tm = 0.5 * (t0[longest] + t1[longest])
    probe = np.column_stack([cx[longest] + rr[longest] * np.cos(tm), cy[longest] + rr[longest] * np.sin(tm)])
    box = np.column_stack([np.minimum.reduceat((cx - rr)[order], first), np.maximum.reduceat((cx + rr)[order], first),
                           np.minimum.reduceat((cy - rr)[order], first), np.maximum.reduceat((cy + rr)[order], first)])
    box = box[holes]
    in_box = ((probe[:, None, 0] > box[None, :, 0]) & (probe[:, None, 0] < box[None, :, 1])
              & (probe[:, None, 1] > box[None, :, 2]) & (probe[:, None, 1] < box[None, :, 3]))
    table = np.column_stack([ci, t0, t1]).astype(float)[order]

    def encloses(h: int, k: int) -> bool:
        """Hole number h (in `holes`) encloses cycle k."""
        g = holes[h]
        return bool(in_box[k, h]) and _winding(probe[k, 0], probe[k, 1], table[first[g]:stop[g]], c, r) != 0

    hole_area = -areas[holes]
    for k in np.flatnonzero(areas > area_tol).tolist():
        around = [h for h in np.flatnonzero(in_box[k]).tolist() if encloses(h, k)]
        if len(around) > 1:  # nested holes: the innermost is enclosed by all the others
            around = [max(around, key=lambda h: sum(encloses(g, int(holes[h])) for g in around if g != h))]
        if around:
            hole_area[around[0]] -= areas[k]

    keep = hole_area > area_tol
    if not np.any(keep):
        return _no_holes()
    rank = np.argsort(-hole_area[keep], kind="stable")
    sizes = hole_area[keep][rank]
    points = _points_in_holes(longest[holes[keep][rank]], ci, t0, t1, c, r) + origin
    return ExactHoles(int(sizes.size), float(sizes.sum()), tuple(float(v) for v in sizes), points)


def _signed_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _points_in_holes(arcs: np.ndarray, ci: np.ndarray, t0: np.ndarray, t1: np.ndarray, c: np.ndarray,
                     r: np.ndarray) -> np.ndarray:
    """(len(arcs), 2): for each arc of a hole's boundary a point of that hole, just outside the arc's
    middle on a radial segment that no other disk reaches (the step halves until none does)."""
    i = ci[arcs]
    tm = 0.5 * (t0[arcs] + t1[arcs])
    u = np.column_stack([np.cos(tm), np.sin(tm)])
    foot = c[i] + r[i, None] * u
    step = 0.01 * r[i]
    points: np.ndarray = foot.copy()
    todo = np.arange(arcs.size)
    for _ in range(60):
        if not todo.size:
            break
        rel = c[None, :, :] - foot[todo, None, :]
        s = np.clip(np.einsum("hkd,hd->hk", rel, u[todo]), 0.0, step[todo, None])
        near = np.hypot(rel[..., 0] - s * u[todo, None, 0], rel[..., 1] - s * u[todo, None, 1])
        near[np.arange(todo.size), i[todo]] = np.inf
        ok = np.all(near > r[None, :], axis=1)
        points[todo[ok]] = foot[todo[ok]] + step[todo[ok], None] * u[todo[ok]]
        todo = todo[~ok]
        step[todo] *= 0.5
    return points
