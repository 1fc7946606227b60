#!/usr/bin/env python3
"""Benchmark of the coverage core (issue 12): the grid passes against a measured ceiling, the per-agent
overhead around the QP, and Team.step against its targets. Every figure is a median; every comparison is
measured in the same run, on the same states.

1. Grid passes: the team fields (`_team_fields`, sensing.field on every agent's window) and the team
   gradients (`_team_gradients`: the neighbours' fields merged, eq. (13), the conic-Voronoi adjacency),
   called with the very arguments `team_local_coverage` passes them in a team step; cells per second
   (cells = the cells of the agents' windows) beside a ceiling: kernels in this file that do the same
   arithmetic per cell with no branches (every cell computed, selects instead of ifs) on contiguous
   blocks, compiled by numba. Target: the pass within 2x of its ceiling.
2. The per-agent overhead around the QP: a short flight with the pieces timed (time.perf_counter_ns
   wrappers installed by this benchmark only: `decide`, the compiled decision `_decide_nb` in it, the
   filter's Python call `FilterQP.solve` (the solves `_front` does not settle), OSQP's own solve inside the solver
   objects OSQP.setup creates); overhead = time in decide - time in OSQP's solve, per agent per step.
   Target < 0.05 ms.
3. Team.step (no instrumentation), the paper mission's 4 agents and lattice teams of 64 and 100 at 0.05 m,
   a short flight from the start; beside it the grid passes' and OSQP's share from the instrumented
   flight. Targets 1 / 12 / 20 ms.
4. The cell kernel: f (`sensing.field`) and eq. (13)'s pass (`coverage.gradient_pass`) on one agent's
   window of the paper mission, ns per cell of its disk, beside the kernels they replaced (issue 19:
   `math.exp` per cell, no vectorisation; kept below as `baseline_field`, `baseline_gradient_pass`),
   interleaved, medians; and how far the two disagree. Target: f + gradient < 6 ns a cell. Beside it, the
   grid's own error: H and dH/dp_i of the paper mission's start at the grid's resolution against a 4x
   finer grid (the converged reference).
5. Unless --no-mission, the whole paper mission offline (wall time, with and without the barrier);
   with --full-grid the old comparison against a plain full-grid numpy evaluation of eq. (13).

    python tools/bench_core.py [--agents 4 64 100] [--res 0.05] [--steps 15] [--warm 3] [--repeat 15]
                               [--no-mission] [--full-grid] [--json FILE]

Teams beyond the paper's 4 fly a rectangular domain on a jittered lattice 3.8 m apart (the paper's
spacing, lens and altitude: 3 m fields of view, every window inside Q), 2.2 m of margin around it.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import statistics
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit
from rich.console import Console
from rich.table import Table

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from gcs.core import controller as core_controller
from gcs.core import coverage as core_coverage
from gcs.core import qp as core_qp
from gcs.core import team as core_team
from gcs.core.coverage import cell_terms, lens_terms
from gcs.core.grid import Grid
from gcs.core.holes import exact_holes
from gcs.core.sensing import SensingModel, field, fov_radius
from gcs.core.team import Team
from gcs.mission import MAX_AGENTS, Mission, load_mission
from gcs.simulate import simulate

PAPER = Path(__file__).resolve().parents[1] / "missions" / "paper.toml"
SPACING = 3.8  # m between lattice neighbours (the paper's square is about 3.8 m across)
MARGIN = 2.2  # m from the outer agents' lattice cells to the domain's edge
TARGET_STEP_MS = {4: 1.0, 64: 12.0, 100: 20.0}  # issue 12, at 0.05 m
TARGET_PASS_RATIO = 2.0
TARGET_QP_OVERHEAD_MS = 0.05
TARGET_CELL_NS = 6.0  # issue 19: f + gradient, ns a cell
console = Console(width=160)


# -- team layouts -----------------------------------------------------------------------------------------

def lattice_shape(n: int) -> tuple[int, int]:
    """(cols, rows) with cols * rows = n, as square as n allows (cols >= rows)."""
    rows = max(d for d in range(1, math.isqrt(n) + 1) if n % d == 0)
    return n // rows, rows


def _lattice(n: int) -> tuple[list[dict[str, Any]], float, float]:
    cols, rows = lattice_shape(n)
    hx, hy = cols * SPACING / 2 + MARGIN, rows * SPACING / 2 + MARGIN
    rng = np.random.default_rng(n)
    agents = []
    for k in range(n):
        cx = (k % cols - (cols - 1) / 2) * SPACING + rng.uniform(-0.2, 0.2)
        cy = (k // cols - (rows - 1) / 2) * SPACING + rng.uniform(-0.2, 0.2)
        agents.append({"id": k, "position": [cx, cy, 3.0], "focal_length": 4.0})
    return agents, hx, hy


def team_mission(n: int, paper_for_4: bool = True) -> Mission:
    """The paper mission for n = 4 (unless paper_for_4 is False); otherwise a rectangular domain around a
    cols x rows lattice (`lattice_shape`) of agents SPACING apart, jittered by up to 0.2 m (seeded by n), at
    the paper's altitude and lens, MARGIN beyond the lattice's cells: the domain grows with the team, the
    area per agent stays about SPACING^2 (exactly, plus the margin strip). The start is valid: the loader
    accepts it and the exact detector finds no hole. At most MAX_AGENTS (the loader's limit; see
    `TeamLayout` for more)."""
    paper = load_mission(PAPER)
    if n == 4 and paper_for_4:
        return paper
    agents, hx, hy = _lattice(n)
    d = paper.to_dict()
    d["domain"]["polygon"] = [[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]]
    d["agents"] = agents
    m = load_mission(d)
    s = m.initial_states()
    if exact_holes(s[:, :2], fov_radius(s[:, 2], s[:, 3], m.controller_config().model.r), m.polygon).count:
        raise RuntimeError(f"the {n}-agent layout has a hole at the start")
    return m


class TeamLayout:
    """What the benchmarks take of a Mission (n, ids, dt, controller_config(), grid(), initial_states())
    for a lattice team of any size: the mission file format holds at most MAX_AGENTS agents (MAVLink system
    ids), so a larger team is the mission of the same domain with its first MAX_AGENTS agents (validated by
    the loader) and the rest of the lattice beside them (inside Q by construction; checked for holes)."""

    def __init__(self, n: int, resolution: float):
        agents, hx, hy = _lattice(n)
        self.resolution = resolution
        # Loaded at 0.1 m: the loader's 2 GiB memory budget refuses the biggest teams at 0.02 m (the grid is
        # made at `resolution` below, as Mission.grid(resolution) makes it).
        if n <= MAX_AGENTS:
            self.mission = team_mission(n, paper_for_4=False).with_section("domain", resolution=0.1)
        else:
            d = load_mission(PAPER).to_dict()
            d["domain"]["polygon"] = [[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]]
            d["domain"]["resolution"] = 0.1
            d["agents"] = agents[:MAX_AGENTS]
            self.mission = load_mission(d)
        self.n, self.dt = n, self.mission.dt
        self.ids = np.arange(n)
        self._states = np.array([[*a["position"], a["focal_length"]] for a in agents], dtype=float)
        r = self.mission.controller_config().model.r
        s = self._states
        if exact_holes(s[:, :2], fov_radius(s[:, 2], s[:, 3], r), self.mission.polygon).count:
            raise RuntimeError(f"the {n}-agent layout has a hole at the start")

    def controller_config(self) -> Any:
        return self.mission.controller_config()

    def grid(self) -> Grid:
        return self.mission.grid(self.resolution)

    def initial_states(self) -> np.ndarray:
        return self._states.copy()


# -- the ceiling kernels: the passes' arithmetic per cell, no branches, contiguous blocks ------------------

@njit(cache=True, fastmath=True)
def ceiling_fields(states: np.ndarray, r: float, kappa: float, R: float, sigma: float, px: np.ndarray,
                   py: np.ndarray, cptr: np.ndarray, total: int) -> np.ndarray:
    """sensing.field's arithmetic on the cells where it has any (inside each field-of-view disk), packed:
    agent a's cells are px, py[cptr[a]:cptr[a + 1]] (their centres), no test per cell; plus the zeroed
    output the pass must fill (total cells)."""
    out = np.zeros(total)
    for a in range(states.shape[0]):
        x, y, z, lam = states[a, 0], states[a, 1], states[a, 2], states[a, 3]
        s = math.sqrt(lam * lam + r * r)
        B = lam / s
        Bk = B**kappa
        inv_one_b = 1.0 / (1.0 - B)
        inv_two_s2 = 1.0 / (2.0 * sigma * sigma)
        z2 = z * z
        for c in range(cptr[a], cptr[a + 1]):
            dx = px[c] - x
            dy = py[c] - y
            d = math.sqrt(dx * dx + dy * dy + z2)
            e = d - R
            out[c] = (z / d - B) * inv_one_b * (Bk * math.exp(-(e * e) * inv_two_s2))
    return out


@njit(cache=True, fastmath=True)
def ceiling_gradients(states: np.ndarray, r: float, kappa: float, R: float, sigma: float, win: np.ndarray,
                      off: np.ndarray, flat: np.ndarray, ptr: np.ndarray, idx: np.ndarray, px: np.ndarray,
                      py: np.ndarray, pw: np.ndarray, pf: np.ndarray, pcell: np.ndarray, cptr: np.ndarray,
                      iflat: np.ndarray, full: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """`_team_gradients`' arithmetic with no branches, each part on the cells it needs: the neighbours'
    fields merged into the best other field and its owner on the overlaps (max and select, row by row);
    eq. (13) on agent a's cells with f > 0, packed (centres px, py, weights pw, fields pf and window indices
    pcell at cptr[a]:cptr[a + 1]; the +-weight and the V_i flag selected); the 8-adjacency of V_i to the
    owners' cells on the whole window (V_i dilated by separable ORs, the flag stored at the owner's slot or
    a dummy). Scratch is allocated once. full=False: eq. (13)'s arithmetic alone (no merge, no adjacency:
    the arithmetic floor)."""
    n = states.shape[0]
    grads = np.zeros((n, 4))
    touch = np.zeros(idx.size + 1, dtype=np.bool_)
    biggest = 0
    for a in range(n):
        biggest = max(biggest, (win[a, 1] - win[a, 0]) * (win[a, 3] - win[a, 2]))
    best = np.empty(biggest)
    owner = np.empty(biggest, dtype=np.int64)
    mine = np.empty(biggest, dtype=np.bool_)
    hor = np.empty(biggest, dtype=np.bool_)
    dummy = idx.size
    for a in range(n):
        j0, j1, i0, i1 = win[a, 0], win[a, 1], win[a, 2], win[a, 3]
        h, w = j1 - j0, i1 - i0
        size = h * w
        best[:size] = 0.0
        owner[:size] = -1
        mine[:size] = False
        for e in range(ptr[a], ptr[a + 1] if full else ptr[a]):
            q = idx[e]
            qj0, qj1, qi0, qi1 = win[q, 0], win[q, 1], win[q, 2], win[q, 3]
            oj0, oj1 = max(j0, qj0), min(j1, qj1)
            oi0, oi1 = max(i0, qi0), min(i1, qi1)
            qw = qi1 - qi0
            k = e - ptr[a]
            for jj in range(oj1 - oj0):
                rb = (oj0 - j0 + jj) * w + (oi0 - i0)
                rf = off[q] + (oj0 - qj0 + jj) * qw + (oi0 - qi0)
                for ii in range(oi1 - oi0):
                    v = flat[rf + ii]
                    b = best[rb + ii]
                    gt = v > b
                    best[rb + ii] = v if gt else b
                    owner[rb + ii] = k if gt else owner[rb + ii]
        x, y, z, lam = states[a, 0], states[a, 1], states[a, 2], states[a, 3]
        B, inv_one_b, inv_Bk, inv_s2, dpers_lam, dres_lam = lens_terms(z, lam, r, kappa, sigma)
        gxs = 0.0
        gys = 0.0
        gzs = 0.0
        gls = 0.0
        base = off[a]
        for c in range(cptr[a], cptr[a + 1]):
            cell = pcell[c]
            f = pf[c]
            m = f >= best[cell]
            mine[cell] = m
            wt = pw[c] if m else -pw[c]
            dx = px[c] - x
            dy = py[c] - y
            k_xy, k_z, k_l = cell_terms(dx, dy, z, f, R, B, inv_one_b, inv_Bk, inv_s2, dpers_lam, dres_lam)
            gxs += wt * k_xy * dx
            gys += wt * k_xy * dy
            gzs += wt * k_z
            gls += wt * k_l
        grads[a, 0] = gxs
        grads[a, 1] = gys
        grads[a, 2] = gzs
        grads[a, 3] = gls
        # V_i dilated by one cell (separable 3-wide ORs, row by row: no test per cell), then the owners'
        # cells of Q in the dilation not in V_i, each flag stored at its owner's slot (or the dummy).
        if not full:
            continue
        for j in range(h):
            jc = j * w
            hor[jc] = mine[jc] | mine[jc + min(1, w - 1)]
            for i in range(1, w - 1):
                hor[jc + i] = mine[jc + i - 1] | mine[jc + i] | mine[jc + i + 1]
            hor[jc + w - 1] = mine[jc + w - 1] | mine[jc + max(w - 2, 0)]
        for j in range(h):
            jm, jc, jp = max(j - 1, 0) * w, j * w, min(j + 1, h - 1) * w
            for i in range(w):
                c = jc + i
                k = owner[c]
                hit = (k >= 0) & (not mine[c]) & iflat[base + c] & (hor[jm + i] | hor[c] | hor[jp + i])
                touch[ptr[a] + k if hit else dummy] = True
    return grads, touch[:dummy]


def pack_cells(states: np.ndarray, grid: Grid, model: SensingModel, win: np.ndarray, flat: np.ndarray,
               off: np.ndarray) -> dict[str, np.ndarray]:
    """The ceilings' inputs, packed contiguously: the cells inside each field-of-view disk (the fields'
    work), the cells with f > 0 (the gradients' work: centres, weights, window indices) and the Q-mask of
    every window (the layout of the fields)."""
    disk_x, disk_y, disk_ptr = [], [], [0]
    gx_, gy_, gw_, gf_, gc_, g_ptr = [], [], [], [], [], [0]
    iflat = np.zeros(flat.size, dtype=np.bool_)
    for a, (j0, j1, i0, i1) in enumerate(win):
        h, w = max(j1 - j0, 0), max(i1 - i0, 0)
        if h == 0 or w == 0:
            disk_ptr.append(disk_ptr[-1])
            g_ptr.append(g_ptr[-1])
            continue
        X, Y = np.meshgrid(grid.x[i0:i1], grid.y[j0:j1])
        p = states[a]
        delta = float(fov_radius(p[2], p[3], model.r))
        disk = ((X - p[0]) ** 2 + (Y - p[1]) ** 2 <= delta * delta).ravel()
        disk_x.append(X.ravel()[disk])
        disk_y.append(Y.ravel()[disk])
        disk_ptr.append(disk_ptr[-1] + int(disk.sum()))
        f = flat[off[a]:off[a] + h * w]
        work = np.flatnonzero(f > 0)
        gx_.append(X.ravel()[work])
        gy_.append(Y.ravel()[work])
        gw_.append(grid.weight[j0:j1, i0:i1].ravel()[work])
        gc_.append(work)
        gf_.append(f[work])
        g_ptr.append(g_ptr[-1] + work.size)
        iflat[off[a]:off[a] + h * w] = grid.inside[j0:j1, i0:i1].ravel()

    def cat(xs: list[np.ndarray], dtype: Any = float) -> np.ndarray:
        return np.ascontiguousarray(np.concatenate(xs) if xs else np.zeros(0), dtype=dtype)

    return {"disk_x": cat(disk_x), "disk_y": cat(disk_y), "disk_ptr": np.array(disk_ptr, dtype=np.int64),
            "px": cat(gx_), "py": cat(gy_), "pw": cat(gw_), "pf": cat(gf_), "pcell": cat(gc_, np.int64),
            "cptr": np.array(g_ptr, dtype=np.int64), "iflat": iflat}


# -- instrumentation (this benchmark only: wrappers installed and removed around a measurement) ------------

class Clock:
    """Nanosecond accumulators, read and reset once per step."""

    def __init__(self) -> None:
        self.ns: dict[str, int] = {}
        self.calls: dict[str, int] = {}

    def add(self, key: str, ns: int) -> None:
        self.ns[key] = self.ns.get(key, 0) + ns
        self.calls[key] = self.calls.get(key, 0) + 1

    def take(self) -> tuple[dict[str, int], dict[str, int]]:
        out = (self.ns, self.calls)
        self.ns, self.calls = {}, {}
        return out


class _TimedCore:
    """Stands in for an OSQP object's compiled solver (`OSQP._solver`): times solve(), forwards the rest."""

    __slots__ = ("_core", "_clock")

    def __init__(self, core: Any, clock: Clock):
        object.__setattr__(self, "_core", core)
        object.__setattr__(self, "_clock", clock)

    def solve(self, *a: Any, **k: Any) -> Any:
        t0 = time.perf_counter_ns()
        try:
            return self._core.solve(*a, **k)
        finally:
            self._clock.add("osqp", time.perf_counter_ns() - t0)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._core, name)

    def __setattr__(self, name: str, value: Any) -> None:
        setattr(self._core, name, value)


def _timed(fn: Callable[..., Any], clock: Clock, key: str) -> Callable[..., Any]:
    def wrapper(*a: Any, **k: Any) -> Any:
        t0 = time.perf_counter_ns()
        try:
            return fn(*a, **k)
        finally:
            clock.add(key, time.perf_counter_ns() - t0)
    return wrapper


@contextlib.contextmanager
def instrumented(clock: Clock) -> Iterator[None]:
    """Time the pieces of a team step: team_local_coverage ('passes'), perceive, decide, the compiled
    decision inside decide (`_decide_nb`, 'kernel'), the filter's Python call (FilterQP.solve between
    kernel calls: 'filter') and the OSQP solve of every
    solver set up meanwhile ('osqp'). Restores everything after."""
    import osqp

    cls = osqp.OSQP
    saved: list[tuple[Any, str, Any]] = []

    def patch(owner: Any, name: str, value: Any) -> None:
        saved.append((owner, name, getattr(owner, name)))
        setattr(owner, name, value)

    setup = cls.setup

    def timed_setup(self: Any, *a: Any, **k: Any) -> Any:
        out = setup(self, *a, **k)
        self._solver = _TimedCore(self._solver, clock)
        return out

    patch(cls, "setup", timed_setup)
    for name, key in (("team_local_coverage", "passes"), ("perceive", "perceive"), ("decide", "decide")):
        if hasattr(core_team, name):
            patch(core_team, name, _timed(getattr(core_team, name), clock, key))
    patch(core_qp.FilterQP, "solve", _timed(core_qp.FilterQP.solve, clock, "filter"))
    patch(core_controller, "_decide_nb", _timed(core_controller._decide_nb, clock, "kernel"))
    try:
        yield
    finally:
        for owner, name, value in reversed(saved):
            setattr(owner, name, value)


# -- measurements ----------------------------------------------------------------------------------------

def flight(mission: Mission | TeamLayout, steps: int, warm: int, clock: Clock | None = None) -> list[dict[str, Any]]:
    """Team.step along the mission's own flight from its start (states += u dt): `warm` untimed steps, then
    `steps` timed ones; per step its wall time [ns] and, with a clock, the instrumented pieces."""
    cfg, grid, states = mission.controller_config(), mission.grid(), mission.initial_states()
    active = np.ones(mission.n, dtype=bool)
    ctx = instrumented(clock) if clock is not None else contextlib.nullcontext()
    out: list[dict[str, Any]] = []
    with ctx:
        team = Team(mission.ids, cfg, grid)
        for k in range(warm + steps):
            if clock is not None:
                clock.take()
            t0 = time.perf_counter_ns()
            ts = team.step(states, active)
            wall = time.perf_counter_ns() - t0
            if k >= warm:
                ns, calls = clock.take() if clock is not None else ({}, {})
                out.append({"wall": wall, "ns": ns, "calls": calls})
            states = states + ts.u * mission.dt
    return out


def med(xs: list[float]) -> float:
    return statistics.median(xs) if xs else math.nan


def capture_passes(mission: Mission) -> dict[str, Any]:
    """One team step with `team_local_coverage` and the two compiled passes it calls recorded: their
    arguments as the product passes them, for replaying the passes alone."""
    rec: dict[str, Any] = {}
    tlc = core_team.team_local_coverage
    names = ("_team_fields", "_team_gradients")
    originals = {nm: getattr(core_coverage, nm, None) for nm in names}

    def rec_tlc(*a: Any, **k: Any) -> Any:
        rec["team_local_coverage"] = (a, k)
        return tlc(*a, **k)

    def recorder(nm: str) -> Callable[..., Any]:
        fn = originals[nm]
        assert fn is not None

        def inner(*a: Any, **k: Any) -> Any:
            rec[nm] = (a, k)
            return fn(*a, **k)
        return inner

    core_team.team_local_coverage = rec_tlc  # type: ignore[assignment]
    for nm in names:
        if originals[nm] is not None:
            setattr(core_coverage, nm, recorder(nm))
    try:
        Team(mission.ids, mission.controller_config(), mission.grid()).step(
            mission.initial_states(), np.ones(mission.n, dtype=bool))
    finally:
        core_team.team_local_coverage = tlc  # type: ignore[assignment]
        for nm in names:
            if originals[nm] is not None:
                setattr(core_coverage, nm, originals[nm])
    rec["originals"] = originals
    return rec


def bench_passes(mission: Mission, repeat: int) -> dict[str, Any]:
    """The two grid passes of one team step at the mission's start against their ceilings, interleaved
    (real, ceiling, real, ceiling, ...), medians."""
    grid = mission.grid()
    model: SensingModel = mission.controller_config().model
    rec = capture_passes(mission)
    (states, neighbours, *_), _ = rec["team_local_coverage"]
    states = np.ascontiguousarray(states, dtype=float)
    win = core_coverage.team_windows(states, grid, model)
    sizes = (win[:, 1] - win[:, 0]).clip(0) * (win[:, 3] - win[:, 2]).clip(0)
    off = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    total = int(sizes.sum())
    n = len(states)
    ptr = np.zeros(n + 1, dtype=np.int64)
    ptr[1:] = np.cumsum([len(nb) for nb in neighbours])
    idx = (np.concatenate([np.asarray(nb, dtype=np.int64) for nb in neighbours]) if ptr[-1]
           else np.zeros(0, np.int64))
    overlap = 0
    for a in range(n):
        for q in idx[ptr[a]:ptr[a + 1]]:
            oh = min(win[a, 1], win[q, 1]) - max(win[a, 0], win[q, 0])
            ow = min(win[a, 3], win[q, 3]) - max(win[a, 2], win[q, 2])
            overlap += max(oh, 0) * max(ow, 0)
    m = model
    fields_args = rec.get("_team_fields")
    grads_args = rec.get("_team_gradients")
    orig = rec["originals"]
    flat = np.zeros(total)  # the team's fields on their windows, as the pass lays them out
    real_flat = orig["_team_fields"](*fields_args[0], **fields_args[1]) if fields_args else None
    for a, (j0, j1, i0, i1) in enumerate(win):
        if real_flat is not None and np.shape(real_flat) == (total,):
            flat = np.asarray(real_flat, dtype=float)
            break
        if j1 > j0 and i1 > i0:
            p = states[a]
            flat[off[a]:off[a] + sizes[a]] = field(p[0], p[1], p[2], p[3], m.r, m.kappa, m.R, m.sigma,
                                                   grid.x[i0:i1], grid.y[j0:j1]).ravel()
    pk = pack_cells(states, grid, model, win, flat, off)

    def ceil_g() -> Any:
        return ceiling_gradients(states, m.r, m.kappa, m.R, m.sigma, win, off, flat, ptr, idx, pk["px"], pk["py"],
                                 pk["pw"], pk["pf"], pk["pcell"], pk["cptr"], pk["iflat"])

    def ceil_f() -> Any:
        return ceiling_fields(states, m.r, m.kappa, m.R, m.sigma, pk["disk_x"], pk["disk_y"], pk["disk_ptr"],
                              total)

    def floor_g() -> Any:
        return ceiling_gradients(states, m.r, m.kappa, m.R, m.sigma, win, off, flat, ptr, idx, pk["px"], pk["py"],
                                 pk["pw"], pk["pf"], pk["pcell"], pk["cptr"], pk["iflat"], False)

    cg = ceil_g()
    tlc_a, tlc_k = rec["team_local_coverage"]
    # Each pass: (the pass, its branch-free kernel, its arithmetic floor); the fields' branch-free kernel
    # is already only arithmetic on the cells that need it.
    pairs: dict[str, tuple[Callable[[], Any] | None, Callable[[], Any], Callable[[], Any]]] = {
        "fields": ((lambda: orig["_team_fields"](*fields_args[0], **fields_args[1])) if fields_args else None,
                   ceil_f, ceil_f),
        "gradients": ((lambda: orig["_team_gradients"](*grads_args[0], **grads_args[1])) if grads_args else None,
                      ceil_g, floor_g),
        "team_local_coverage": (lambda: core_coverage.team_local_coverage(*tlc_a, **tlc_k),
                                lambda: (ceil_f(), ceil_g()), lambda: (ceil_f(), floor_g())),
    }
    res: dict[str, Any] = {"agents": n, "resolution": grid.res, "window_cells": total, "overlap_cells": overlap,
                           "neighbour_pairs": int(ptr[-1]), "disk_cells": int(pk["disk_ptr"][-1]),
                           "f_positive_cells": int(pk["cptr"][-1])}
    for name, (real, ceil, floor) in pairs.items():
        if real is None:
            res[name] = None
            continue
        real()
        ceil()
        floor()
        rt, ct, ft = [], [], []
        for _ in range(repeat):
            t0 = time.perf_counter_ns()
            real()
            t1 = time.perf_counter_ns()
            ceil()
            t2 = time.perf_counter_ns()
            floor()
            t3 = time.perf_counter_ns()
            rt.append(t1 - t0)
            ct.append(t2 - t1)
            ft.append(t3 - t2)
        r_ms, c_ms, f_ms = med(rt) / 1e6, med(ct) / 1e6, med(ft) / 1e6
        res[name] = {"ms": r_ms, "branch_free_ms": c_ms, "floor_ms": f_ms, "ratio_branch_free": r_ms / c_ms,
                     "ratio": r_ms / f_ms, "mcells_per_s": total / r_ms / 1e3,
                     "branch_free_mcells_per_s": total / c_ms / 1e3, "floor_mcells_per_s": total / f_ms / 1e3}
    # The ceiling does the same work: its gradients match the pass's (to fastmath's rounding).
    if grads_args is not None:
        real_g, real_t = orig["_team_gradients"](*grads_args[0], **grads_args[1])[:2]
        rel = np.linalg.norm(real_g - cg[0], axis=1) / np.maximum(np.linalg.norm(real_g, axis=1), 1e-12)
        res["ceiling_grad_rel_diff"] = float(rel.max(initial=0.0))
        res["ceiling_touch_agrees"] = bool(np.shape(real_t) == cg[1].shape and np.array_equal(real_t, cg[1]))
    return res


@njit(cache=True)
def baseline_field(x: float, y: float, z: float, lam: float, r: float, kappa: float, R: float, sigma: float,
                   qx: np.ndarray, qy: np.ndarray) -> np.ndarray:
    """`sensing.field` before issue 19 (the baseline of the cell-kernel benchmark): math.exp per cell, no
    fastmath, a branch per cell."""
    ny, nx = qy.size, qx.size
    out = np.zeros((ny, nx))
    s = math.sqrt(lam * lam + r * r)
    B = lam / s
    Bk = B**kappa
    inv_one_b = 1.0 / (1.0 - B)
    delta2 = (r * z / lam) ** 2
    inv_two_s2 = 1.0 / (2.0 * sigma * sigma)
    z2 = z * z
    for j in range(ny):
        dy = qy[j] - y
        dy2 = dy * dy
        if dy2 > delta2:
            continue
        for i in range(nx):
            dx = qx[i] - x
            rho2 = dx * dx + dy2
            if rho2 > delta2:
                continue
            d = math.sqrt(rho2 + z2)
            e = d - R
            out[j, i] = (z / d - B) * inv_one_b * (Bk * math.exp(-(e * e) * inv_two_s2))
    return out


@njit(cache=True, fastmath=True)
def baseline_gradient_pass(x: float, y: float, z: float, lam: float, r: float, kappa: float, R: float,
                           sigma: float, qx: np.ndarray, qy: np.ndarray, weight: np.ndarray, f_own: np.ndarray,
                           best_other: np.ndarray, mine: np.ndarray) -> np.ndarray:
    """`coverage.gradient_pass` before issue 19 (fastmath, but a branch per cell and the window's strided
    weights: not vectorised)."""
    ny, nx = qy.size, qx.size
    B, inv_one_b, inv_Bk, inv_s2, dpers_lam, dres_lam = lens_terms(z, lam, r, kappa, sigma)
    gx = gy = gz = gl = 0.0
    for j in range(ny):
        dy = qy[j] - y
        for i in range(nx):
            f = f_own[j, i]
            if f <= 0.0:
                mine[j, i] = False
                continue
            w = weight[j, i]
            if f >= best_other[j, i]:
                mine[j, i] = True
            else:
                mine[j, i] = False
                w = -w
            dx = qx[i] - x
            k_xy, k_z, k_l = cell_terms(dx, dy, z, f, R, B, inv_one_b, inv_Bk, inv_s2, dpers_lam, dres_lam)
            gx += w * k_xy * dx
            gy += w * k_xy * dy
            gz += w * k_z
            gl += w * k_l
    return np.array([gx, gy, gz, gl])


def bench_cell_kernel(mission: Mission, repeat: int) -> dict[str, Any]:
    """f and the gradient pass on agent 0's window at the mission's start (its neighbours' best field
    merged, as a team step has it), beside the baseline kernels, interleaved; ns per cell of the disk."""
    grid = mission.grid()
    model: SensingModel = mission.controller_config().model
    states = mission.initial_states()
    p = states[0]
    sy, sx = core_coverage.agent_window(grid, p, model.r)
    qx, qy, weight = grid.x[sx], grid.y[sy], grid.weight[sy, sx]
    args = (float(p[0]), float(p[1]), float(p[2]), float(p[3]), model.r, model.kappa, model.R, model.sigma, qx, qy)
    best = np.zeros((qy.size, qx.size))
    for q in states[1:]:
        fq = field(*(float(v) for v in q), model.r, model.kappa, model.R, model.sigma, qx, qy)
        np.maximum(best, fq, out=best)
    f_new, f_old = field(*args), baseline_field(*args)
    mine = np.empty(f_new.shape, dtype=np.bool_)
    cells = int((f_old > 0).sum())
    runs: dict[str, Callable[[], Any]] = {
        "field": lambda: field(*args), "baseline_field": lambda: baseline_field(*args),
        "gradient": lambda: core_coverage.gradient_pass(*args, weight, f_new, best, mine),
        "baseline_gradient": lambda: baseline_gradient_pass(*args, weight, f_old, best, mine)}
    times: dict[str, list[int]] = {k: [] for k in runs}
    for fn in runs.values():
        fn()
    for _ in range(repeat):
        for k, fn in runs.items():
            t0 = time.perf_counter_ns()
            fn()
            times[k].append(time.perf_counter_ns() - t0)
    ns = {k: med([float(x) for x in v]) / cells for k, v in times.items()}
    g_new = core_coverage.gradient_pass(*args, weight, f_new, best, mine)
    g_old = baseline_gradient_pass(*args, weight, f_old, best, mine)
    return {"agents": mission.n, "resolution": grid.res, "disk_cells": cells, "window_cells": int(f_old.size),
            "ns_per_cell": ns, "total_ns": ns["field"] + ns["gradient"],
            "baseline_total_ns": ns["baseline_field"] + ns["baseline_gradient"],
            "f_max_diff_of_max": float(np.abs(f_new - f_old).max() / f_old.max()),
            "grad_rel_diff": float(np.abs(g_new - g_old).max() / np.abs(g_old).max())}


def grid_error(mission: Mission, fine: float) -> dict[str, Any]:
    """What the mission's grid costs in accuracy: H and every agent's dH/dp_i at the start on the mission's
    grid against a converged reference, the same on a grid of `fine` m (the discretisation error, which the
    accuracy contract's 1e-8 against exact arithmetic on the same grid does not include)."""
    s = mission.initial_states()
    model = mission.controller_config().model
    res = mission.grid().res
    H, G = {}, {}
    for r in (res, fine):
        g = mission.grid(r)
        H[r] = core_coverage.coverage_cost(s, g, model).H
        G[r] = core_coverage.coverage_gradients(s, g, model)
    scale = np.abs(G[fine]).max(axis=0)  # per component (x, y, z, lambda): its largest over the team
    return {"agents": mission.n, "resolution": res, "reference_resolution": fine, "H": H[res], "H_ref": H[fine],
            "H_rel_err": abs(H[res] - H[fine]) / abs(H[fine]),
            "grad_err_of_max": (np.abs(G[res] - G[fine]).max(axis=0) / scale).tolist()}


def qp_overhead(mission: Mission, steps: int, warm: int) -> dict[str, Any]:
    """The instrumented flight: per agent per step, the time in decide, in FilterQP.solve and in OSQP's
    solve; overhead = decide - OSQP (or, if the team no longer calls decide per agent, step - passes -
    perceive - OSQP)."""
    clock = Clock()
    rows = flight(mission, steps, warm, clock)
    n = mission.n

    def per_agent(key: str) -> float:
        return med([r["ns"].get(key, 0) / n / 1e6 for r in rows])

    calls = med([r["calls"].get("osqp", 0) / n for r in rows])
    has_decide = any(r["calls"].get("decide", 0) for r in rows)
    if has_decide:
        over = med([(r["ns"].get("decide", 0) - r["ns"].get("osqp", 0)) / n / 1e6 for r in rows])
    else:
        over = med([(r["wall"] - r["ns"].get("passes", 0) - r["ns"].get("perceive", 0) - r["ns"].get("osqp", 0))
                    / n / 1e6 for r in rows])
    return {"agents": n, "resolution": mission.grid().res, "steps": len(rows),
            "step_ms": med([r["wall"] / 1e6 for r in rows]),
            "passes_ms": med([r["ns"].get("passes", 0) / 1e6 for r in rows]),
            "perceive_ms_per_agent": per_agent("perceive"), "decide_ms_per_agent": per_agent("decide"),
            "kernel_ms_per_agent": per_agent("kernel"),
            "kernel_calls_per_agent": med([r["calls"].get("kernel", 0) / n for r in rows]),
            "filter_ms_per_agent": per_agent("filter"), "osqp_ms_per_agent": per_agent("osqp"),
            "osqp_solves_per_agent": calls,
            "filter_minus_osqp_ms_per_agent": med([(r["ns"].get("filter", 0) - r["ns"].get("osqp", 0)) / n / 1e6
                                                   for r in rows]),
            "overhead_ms_per_agent": over, "overhead_basis": "decide - osqp" if has_decide else
            "step - passes - perceive - osqp"}


def team_steps(mission: Mission, steps: int, warm: int) -> dict[str, Any]:
    rows = flight(mission, steps, warm)
    walls = sorted(r["wall"] / 1e6 for r in rows)
    grid = mission.grid()
    s = mission.initial_states()
    win = core_coverage.team_windows(s, grid, mission.controller_config().model)
    cells = int(((win[:, 1] - win[:, 0]).clip(0) * (win[:, 3] - win[:, 2]).clip(0)).sum())
    return {"agents": mission.n, "resolution": grid.res, "steps": len(rows), "ms": med(walls),
            "p90_ms": walls[int(0.9 * (len(walls) - 1))], "cells_touched": cells}


def full_grid(agents: list[int], resolutions: list[float], repeat: int, baseline_repeat: int) -> list[dict]:
    """The old comparison: Team.step beside a plain numpy evaluation of eq. (13) on every cell of Q."""
    from tests.reference import sensing, sensing_gradient

    def baseline(states: np.ndarray, grid: Grid, model: SensingModel) -> np.ndarray:
        f = np.stack([sensing(p, grid.x, grid.y, model) for p in states])
        out = np.zeros((len(states), 4))
        for i, p in enumerate(states):
            df = sensing_gradient(p, grid.x, grid.y, model)
            others = np.delete(f, i, axis=0).max(axis=0) if len(states) > 1 else np.zeros_like(f[0])
            sign = np.where(f[i] > 0, np.where(f[i] >= others, 1.0, -1.0), 0.0)
            out[i] = np.tensordot(df, sign * grid.weight, axes=([1, 2], [0, 1]))
        return out

    rows = []
    for n in agents:
        for res in resolutions:
            m = team_mission(n).with_section("domain", resolution=res)
            cfg, grid, states = m.controller_config(), m.grid(), m.initial_states()
            active = np.ones(n, dtype=bool)
            team = Team(m.ids, cfg, grid)
            ours = team.step(states, active).grad
            core = []
            for _ in range(repeat):
                t0 = time.perf_counter()
                team.step(states, active)
                core.append(time.perf_counter() - t0)
            base = []
            for _ in range(baseline_repeat):
                t0 = time.perf_counter()
                ref = baseline(states, grid, cfg.model)
                base.append(time.perf_counter() - t0)
            rel = np.linalg.norm(ours - ref, axis=1) / np.maximum(np.linalg.norm(ref, axis=1), 1e-9)
            rows.append({"agents": n, "resolution": res, "cells": int(grid.weight.size),
                         "core_ms": med(core) * 1e3, "full_grid_ms": med(base) * 1e3,
                         "speedup": med(base) / med(core), "grad_rel_diff": float(rel.max())})
    return rows


# -- report ----------------------------------------------------------------------------------------------

def _plain(o: Any) -> Any:
    """numpy scalars and tuples for json."""
    return o.item() if hasattr(o, "item") else str(o)


def _ok(flag: bool) -> str:
    return "[green]met[/green]" if flag else "[red]not met[/red]"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agents", type=int, nargs="+", default=[4, 64, 100])
    ap.add_argument("--res", type=float, default=0.05, help="grid cell [m] (the targets are at 0.05)")
    ap.add_argument("--steps", type=int, default=15, help="timed team steps per flight (median)")
    ap.add_argument("--warm", type=int, default=3, help="untimed steps first")
    ap.add_argument("--repeat", type=int, default=15, help="timed calls of each grid pass and its ceiling")
    ap.add_argument("--no-mission", action="store_true", help="skip the whole paper mission")
    ap.add_argument("--full-grid", action="store_true", help="also the old full-grid numpy comparison")
    ap.add_argument("--full-grid-agents", type=int, nargs="+", default=[4, 16, 64])
    ap.add_argument("--full-grid-res", type=float, nargs="+", default=[0.1, 0.05])
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args(argv)

    load0 = os.getloadavg()
    started = time.time()
    missions = {n: team_mission(n).with_section("domain", resolution=args.res) for n in args.agents}
    result: dict[str, Any] = {"date": time.strftime("%Y-%m-%d %H:%M %Z"), "cpus": os.cpu_count(),
                              "loadavg_start": load0}

    passes = [bench_passes(missions[n], args.repeat) for n in args.agents]
    result["passes"] = passes
    t = Table(title=f"Grid passes of one team step at the start, {args.res} m: cells per second (cells of the "
              "agents' windows) beside the same work branch-free and the arithmetic floor; both = team_local_coverage "
              f"(target: the pass within {TARGET_PASS_RATIO:g}x of the floor)")
    for col in ("agents", "window cells", "pass", "ms", "Mcells/s", "branch-free ms", "pass/branch-free",
                "floor ms", "floor Mcells/s", "pass/floor", "target", "status"):
        t.add_column(col, justify="right")
    for p in passes:
        for name in ("fields", "gradients", "team_local_coverage"):
            r = p[name]
            label = "both" if name == "team_local_coverage" else name
            if r is None:
                t.add_row(str(p["agents"]), f"{p['window_cells']:,}", label, "n/a", *[""] * 8)
                continue
            t.add_row(str(p["agents"]), f"{p['window_cells']:,}", label, f"{r['ms']:.2f}", f"{r['mcells_per_s']:.0f}",
                      f"{r['branch_free_ms']:.2f}", f"{r['ratio_branch_free']:.2f}x", f"{r['floor_ms']:.2f}",
                      f"{r['floor_mcells_per_s']:.0f}", f"{r['ratio']:.2f}x", f"< {TARGET_PASS_RATIO:g}x",
                      _ok(r["ratio"] < TARGET_PASS_RATIO))
    console.print(t)

    ck = bench_cell_kernel(team_mission(4).with_section("domain", resolution=args.res), max(args.repeat, 51))
    result["cell_kernel"] = ck
    t = Table(title=f"The cell kernel on one agent's window of the paper mission at {args.res} m "
              f"({ck['disk_cells']:,} cells of its disk, {ck['window_cells']:,} of the window): ns per disk cell, "
              "medians, beside the kernels issue 19 replaced, same run")
    for col in ("kernel", "ns/cell", "baseline ns/cell", "speed-up", "target", "status"):
        t.add_column(col, justify="right")
    nsc = ck["ns_per_cell"]
    t.add_row("f (field)", f"{nsc['field']:.2f}", f"{nsc['baseline_field']:.2f}",
              f"{nsc['baseline_field'] / nsc['field']:.2f}x", "", "")
    t.add_row("gradient pass", f"{nsc['gradient']:.2f}", f"{nsc['baseline_gradient']:.2f}",
              f"{nsc['baseline_gradient'] / nsc['gradient']:.2f}x", "", "")
    t.add_row("f + gradient", f"{ck['total_ns']:.2f}", f"{ck['baseline_total_ns']:.2f}",
              f"{ck['baseline_total_ns'] / ck['total_ns']:.2f}x", f"< {TARGET_CELL_NS:g}",
              _ok(ck["total_ns"] < TARGET_CELL_NS))
    console.print(t)
    console.print(f"  new vs baseline: max |f diff| {ck['f_max_diff_of_max']:.1e} of max f; gradient "
                  f"{ck['grad_rel_diff']:.1e} relative (the accuracy contract: tests/test_core_accuracy.py)")

    ge = grid_error(team_mission(4).with_section("domain", resolution=args.res), args.res / 4)
    result["grid_error"] = ge
    console.print(f"The grid's own error (paper mission, start): at {ge['resolution']:g} m against "
                  f"{ge['reference_resolution']:g} m, H {ge['H']:.1f} vs {ge['H_ref']:.1f} ({ge['H_rel_err']:.1e} "
                  "relative); dH/dp (x, y, z, lambda), largest difference of the largest over the team: "
                  + ", ".join(f"{e:.1e}" for e in ge["grad_err_of_max"]))

    qps = [qp_overhead(missions[n], args.steps, args.warm) for n in args.agents]
    result["qp_overhead"] = qps
    t = Table(title="Per agent per step, instrumented flight (decide; in it the compiled decision `_decide_nb`, "
              "the filter's Python call with OSQP (FilterQP.solve) and OSQP's solve): overhead = "
              f"decide - OSQP solve (target < {TARGET_QP_OVERHEAD_MS} ms)")
    for col in ("agents", "perceive ms", "decide ms", "compiled ms", "calls", "filter ms", "OSQP solve ms",
                "solves", "filter - OSQP ms", "overhead ms", "target", "status"):
        t.add_column(col, justify="right")
    for q in qps:
        t.add_row(str(q["agents"]), f"{q['perceive_ms_per_agent']:.3f}", f"{q['decide_ms_per_agent']:.3f}",
                  f"{q['kernel_ms_per_agent']:.3f}", f"{q['kernel_calls_per_agent']:.2f}",
                  f"{q['filter_ms_per_agent']:.3f}", f"{q['osqp_ms_per_agent']:.3f}",
                  f"{q['osqp_solves_per_agent']:.2f}", f"{q['filter_minus_osqp_ms_per_agent']:.3f}",
                  f"{q['overhead_ms_per_agent']:.3f}", f"< {TARGET_QP_OVERHEAD_MS}",
                  _ok(q["overhead_ms_per_agent"] < TARGET_QP_OVERHEAD_MS))
    console.print(t)

    steps = [team_steps(missions[n], args.steps, args.warm) for n in args.agents]
    result["team_step"] = steps
    t = Table(title=f"Team.step at {args.res} m, {args.steps} steps of a flight from the start (median; "
              "passes and OSQP: the instrumented flight's medians)")
    for col in ("agents", "layout", "cells touched", "step ms", "p90 ms", "passes ms", "OSQP ms",
                "rest ms", "target ms", "status"):
        t.add_column(col, justify="right")
    for s, q in zip(steps, qps, strict=True):
        n = s["agents"]
        target = TARGET_STEP_MS.get(n) if abs(args.res - 0.05) < 1e-12 else None
        osqp_ms = q["osqp_ms_per_agent"] * n
        s["target_ms"] = target
        t.add_row(str(n), "paper" if n == 4 else "lattice", f"{s['cells_touched']:,}", f"{s['ms']:.2f}",
                  f"{s['p90_ms']:.2f}", f"{q['passes_ms']:.2f}", f"{osqp_ms:.2f}",
                  f"{s['ms'] - q['passes_ms'] - osqp_ms:.2f}",
                  "" if target is None else f"< {target:g}", "" if target is None else _ok(s["ms"] < target))
    console.print(t)

    if not args.no_mission:
        paper = load_mission(PAPER)
        for cbf in (True, False):
            t0 = time.perf_counter()
            sim = simulate(paper, cbf=cbf)
            wall = time.perf_counter() - t0
            key = "paper_mission_cbf" if cbf else "paper_mission_no_cbf"
            result[key] = {"sim_seconds": paper.duration, "steps": int(sim.t.size), "wall_seconds": wall,
                           "ms_per_step": wall / sim.t.size * 1e3}
            console.print(f"paper mission ({'barrier' if cbf else 'no barrier'}): {paper.duration:.0f} s simulated,"
                          f" {sim.t.size} steps, {wall:.2f} s wall ({wall / sim.t.size * 1e3:.2f} ms/step, H and"
                          " holes included)")
    if args.full_grid:
        rows = full_grid(args.full_grid_agents, args.full_grid_res, args.steps, 3)
        result["full_grid"] = rows
        t = Table(title="Team.step beside a plain full-grid numpy evaluation of eq. (13), same states")
        for col in ("agents", "cell m", "cells in Q", "core ms", "full-grid ms", "speed-up", "grad diff"):
            t.add_column(col, justify="right")
        for r in rows:
            t.add_row(str(r["agents"]), f"{r['resolution']:g}", f"{r['cells']:,}", f"{r['core_ms']:.2f}",
                      f"{r['full_grid_ms']:.1f}", f"{r['speedup']:.0f}x", f"{r['grad_rel_diff']:.0e}")
        console.print(t)
    result["loadavg_end"] = os.getloadavg()
    result["wall_seconds"] = time.time() - started
    console.print(f"load average (1, 5, 15 min) at the start {', '.join(f'{x:.2f}' for x in load0)}, at the end "
                  f"{', '.join(f'{x:.2f}' for x in result['loadavg_end'])}; {os.cpu_count()} cores; "
                  f"{result['wall_seconds']:.0f} s")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2, default=_plain))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
