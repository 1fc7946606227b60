#!/usr/bin/env python3
"""Scaling of the team step (issue 12): Team.step time against agents and grid resolution, the fitted
growth and the knee.

For every (agents, resolution): a lattice team (bench_core.team_mission: 3.8 m apart, jittered, 3 m
fields of view, 2.2 m of margin; the domain grows with the team so that the area per agent stays the
same, and every window lies inside Q, so the cells touched per agent depend on the resolution alone;
4 agents are a 2 x 2 lattice here, not the paper's square; beyond the mission format's 254 agents the
team is given to Team directly, bench_core.TeamLayout) flies a short flight from its start; the
median step time over the timed steps (fewer at the big sizes: as many as fit in --seconds, at least
--min-steps), and the share of the grid passes (`team_local_coverage`, timed by a wrapper installed by
this benchmark) beside it.

Fits, least squares over every point: step = a * agents + b * cells + c (cells = the cells of the agents'
windows, what the grid passes touch), and per resolution step = a_res * agents + c_res. The knee, per
resolution: the first team size whose marginal cost per agent (the slope from the size before) exceeds
KNEE_FACTOR times the per-agent slope fitted on the small teams (8-32 agents); "none" when per-agent
time stays flat up to the largest team.

    python tools/bench_scaling.py [--agents 4 8 16 32 64 100 200 400] [--res 0.1 0.05 0.02]
                                  [--seconds 2.5] [--min-steps 3] [--max-steps 15] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench_core import TeamLayout

from gcs.core import coverage as core_coverage
from gcs.core import team as core_team
from gcs.core.team import Team

KNEE_FACTOR = 1.3
console = Console(width=160)


def measure(n: int, res: float, seconds: float, min_steps: int, max_steps: int) -> dict[str, Any]:
    t_setup = time.perf_counter()
    m = TeamLayout(n, res)
    cfg, grid, states = m.controller_config(), m.grid(), m.initial_states()
    win = core_coverage.team_windows(states, grid, cfg.model)
    cells = int(((win[:, 1] - win[:, 0]).clip(0) * (win[:, 3] - win[:, 2]).clip(0)).sum())
    active = np.ones(n, dtype=bool)
    team = Team(m.ids, cfg, grid)
    setup = time.perf_counter() - t_setup
    tlc = core_team.team_local_coverage
    passes: list[int] = []

    def timed(*a: Any, **k: Any) -> Any:
        t0 = time.perf_counter_ns()
        try:
            return tlc(*a, **k)
        finally:
            passes.append(time.perf_counter_ns() - t0)

    core_team.team_local_coverage = timed  # type: ignore[assignment]
    walls: list[int] = []
    try:
        t0 = time.perf_counter_ns()
        ts = team.step(states, active)  # warm: the first step sets the solvers up
        first = time.perf_counter_ns() - t0
        states = states + ts.u * m.dt
        steps = int(min(max_steps, max(min_steps, seconds / max(first * 1e-9, 1e-6))))
        passes.clear()
        for _ in range(steps):
            t0 = time.perf_counter_ns()
            ts = team.step(states, active)
            walls.append(time.perf_counter_ns() - t0)
            states = states + ts.u * m.dt
    finally:
        core_team.team_local_coverage = tlc  # type: ignore[assignment]
    ms = statistics.median(walls) / 1e6
    p_ms = statistics.median(passes) / 1e6 if passes else float("nan")
    return {"agents": n, "resolution": res, "grid_cells": int(grid.weight.size), "cells_touched": cells,
            "steps": len(walls), "ms": ms, "ms_per_agent": ms / n, "passes_ms": p_ms, "rest_ms": ms - p_ms,
            "passes_ns_per_cell": p_ms * 1e6 / cells, "setup_s": setup}


def fit(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Least squares step = a agents + b cells + c (ms, ms/agent, ns/cell), and the same for the passes
    (b_p per cell) and the rest (a_r per agent)."""
    n = np.array([r["agents"] for r in rows], float)
    cells = np.array([r["cells_touched"] for r in rows], float)
    t = np.array([r["ms"] for r in rows], float)
    X = np.column_stack([n, cells, np.ones_like(n)])
    coef, *_ = np.linalg.lstsq(X, t, rcond=None)
    pred = X @ coef
    rest = np.array([r["rest_ms"] for r in rows], float)
    pas = np.array([r["passes_ms"] for r in rows], float)
    cr, *_ = np.linalg.lstsq(np.column_stack([n, np.ones_like(n)]), rest, rcond=None)
    cp, *_ = np.linalg.lstsq(np.column_stack([cells, np.ones_like(n)]), pas, rcond=None)
    return {"ms_per_agent": float(coef[0]), "ns_per_cell": float(coef[1] * 1e6), "const_ms": float(coef[2]),
            "r2": float(1 - np.sum((t - pred) ** 2) / np.sum((t - t.mean()) ** 2)),
            "max_rel_residual": float(np.max(np.abs(t - pred) / t)),
            "rest_ms_per_agent": float(cr[0]), "rest_const_ms": float(cr[1]),
            "passes_ns_per_cell": float(cp[0] * 1e6), "passes_const_ms": float(cp[1])}


def knee(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per-agent slope on the small teams (8-32 agents, least squares), the marginal cost per agent of
    each larger size (from the size before), and the first size where it exceeds KNEE_FACTOR x the small
    teams' slope."""
    rows = sorted(rows, key=lambda r: r["agents"])
    small = [r for r in rows if 8 <= r["agents"] <= 32]
    if len(small) < 2:
        small = rows[:3]
    a, _ = np.polyfit([r["agents"] for r in small], [r["ms"] for r in small], 1)
    marginal = []
    at = None
    for prev, cur in zip(rows, rows[1:], strict=False):
        slope = (cur["ms"] - prev["ms"]) / (cur["agents"] - prev["agents"])
        marginal.append({"from": prev["agents"], "to": cur["agents"], "ms_per_agent": slope})
        if at is None and cur["agents"] > 32 and slope > KNEE_FACTOR * a:
            at = cur["agents"]
    return {"small_slope_ms_per_agent": float(a), "marginal": marginal, "knee_agents": at}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agents", type=int, nargs="+", default=[4, 8, 16, 32, 64, 100, 200, 400])
    ap.add_argument("--res", type=float, nargs="+", default=[0.1, 0.05, 0.02])
    ap.add_argument("--seconds", type=float, default=2.5, help="stepping time per configuration (about)")
    ap.add_argument("--min-steps", type=int, default=3)
    ap.add_argument("--max-steps", type=int, default=15)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    load0 = os.getloadavg()
    started = time.time()
    rows = []
    for res in args.res:
        for n in args.agents:
            r = measure(n, res, args.seconds, args.min_steps, args.max_steps)
            rows.append(r)
            console.print(f"  {n:>4} agents at {res:g} m: {r['ms']:9.2f} ms/step ({r['steps']} steps, "
                          f"{r['cells_touched']:,} cells touched, setup {r['setup_s']:.1f} s)", highlight=False)
    fits = fit(rows)
    knees = {res: knee([r for r in rows if r["resolution"] == res]) for res in args.res}
    per_res = {}
    for res in args.res:
        sub = [r for r in rows if r["resolution"] == res]
        a, c = np.polyfit([r["agents"] for r in sub], [r["ms"] for r in sub], 1)
        per_res[res] = {"ms_per_agent": float(a), "const_ms": float(c)}

    for res in args.res:
        t = Table(title=f"Team.step at {res:g} m (median ms per step); ms/agent = step / agents; passes = "
                  "team_local_coverage; marginal = the slope from the size before")
        for col in ("agents", "cells touched", "steps", "step ms", "ms/agent", "passes ms", "rest ms",
                    "passes ns/cell", "marginal ms/agent"):
            t.add_column(col, justify="right")
        for n in args.agents:
            r = next(x for x in rows if x["agents"] == n and x["resolution"] == res)
            mg = next((x["ms_per_agent"] for x in knees[res]["marginal"] if x["to"] == n), None)
            t.add_row(str(n), f"{r['cells_touched']:,}", str(r["steps"]), f"{r['ms']:.2f}", f"{r['ms_per_agent']:.3f}",
                      f"{r['passes_ms']:.2f}", f"{r['rest_ms']:.2f}", f"{r['passes_ns_per_cell']:.1f}",
                      "" if mg is None else f"{mg:.3f}")
        console.print(t)

    t = Table(title="Fitted growth (least squares over every point above)")
    t.add_column("model")
    t.add_column("per agent ms", justify="right")
    t.add_column("per cell touched ns", justify="right")
    t.add_column("constant ms", justify="right")
    t.add_column("R^2 / worst residual", justify="right")
    t.add_row("step = a agents + b cells + c", f"{fits['ms_per_agent']:.3f}", f"{fits['ns_per_cell']:.2f}",
              f"{fits['const_ms']:.2f}", f"{fits['r2']:.4f} / {fits['max_rel_residual'] * 100:.0f} %")
    t.add_row("passes = b cells + c", "", f"{fits['passes_ns_per_cell']:.2f}", f"{fits['passes_const_ms']:.2f}", "")
    t.add_row("step - passes = a agents + c", f"{fits['rest_ms_per_agent']:.3f}", "", f"{fits['rest_const_ms']:.2f}",
              "")
    for res in args.res:
        t.add_row(f"step at {res:g} m = a agents + c", f"{per_res[res]['ms_per_agent']:.3f}", "",
                  f"{per_res[res]['const_ms']:.2f}", "")
    console.print(t)

    t = Table(title=f"The knee: the first size whose marginal ms/agent exceeds {KNEE_FACTOR:g}x the 8-32 agents' "
              "slope")
    for col in ("grid cell m", "8-32 agents ms/agent", "knee at"):
        t.add_column(col, justify="right")
    for res in args.res:
        k = knees[res]
        t.add_row(f"{res:g}", f"{k['small_slope_ms_per_agent']:.3f}",
                  f"none up to {max(args.agents)}" if k["knee_agents"] is None else f"{k['knee_agents']} agents")
    console.print(t)
    load1 = os.getloadavg()
    wall = time.time() - started
    console.print(f"load average (1, 5, 15 min) at the start {', '.join(f'{x:.2f}' for x in load0)}, at the end "
                  f"{', '.join(f'{x:.2f}' for x in load1)}; {os.cpu_count()} cores; sweep {wall:.0f} s; "
                  f"{time.strftime('%Y-%m-%d %H:%M %Z')}", highlight=False)
    if args.json:
        args.json.write_text(json.dumps({"date": time.strftime("%Y-%m-%d %H:%M %Z"), "loadavg_start": load0,
                                         "loadavg_end": load1, "wall_seconds": wall, "rows": rows, "fit": fits,
                                         "per_resolution": {str(k): v for k, v in per_res.items()},
                                         "knee": {str(k): v for k, v in knees.items()}}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
