#!/usr/bin/env python3
"""Benchmark of the coverage core: per-step time against agent count and grid resolution.

For each (agents, resolution) it times one control step of the whole team (every agent's perceive and
decide: gradient, neighbour graph, barriers, QP) and, measured in the same run, a straightforward
full-grid numpy evaluation of eq. (13) (every agent's f and df/dp on every cell of Q). It also flies the
whole paper mission offline and reports the wall time. Beside each step: the exact hole detector's and the
grid counter's cost on the same states (what the log's `holes` costs per step). Prints a table; --json FILE
writes the numbers.

    python tools/bench_core.py [--agents 4 16 64] [--res 0.1 0.05 0.02] [--repeat 15] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from gcs.core.grid import Grid
from gcs.core.holes import exact_holes, find_holes
from gcs.core.sensing import SensingModel, fov_radius
from gcs.core.team import Team
from gcs.mission import Mission, load_mission
from gcs.simulate import simulate
from tests.reference import sensing, sensing_gradient

PAPER = Path(__file__).resolve().parents[1] / "missions" / "paper.toml"


def team_mission(n: int) -> Mission:
    """The paper mission for n = 4; for more agents a square domain with the same area per agent and
    the agents on a jittered lattice with the paper's spacing, lens and altitude."""
    paper = load_mission(PAPER)
    if n == 4:
        return paper
    side = int(round(math.sqrt(n)))
    if side * side != n:
        raise SystemExit(f"--agents {n}: use a square number")
    spacing = 3.8
    half = side * spacing / 2 + 2.2
    rng = np.random.default_rng(n)
    agents = []
    for k in range(n):
        cx = (k % side - (side - 1) / 2) * spacing + rng.uniform(-0.2, 0.2)
        cy = (k // side - (side - 1) / 2) * spacing + rng.uniform(-0.2, 0.2)
        agents.append({"id": k, "position": [cx, cy, 3.0], "focal_length": 4.0})
    d = paper.to_dict()
    d["domain"]["polygon"] = [[-half, -half], [half, -half], [half, half], [-half, half]]
    d["agents"] = agents
    return load_mission(d)


def baseline(states: np.ndarray, grid: Grid, model: SensingModel) -> np.ndarray:
    """Eq. (13) the plain way: f and df/dp of every agent on every cell, then the V_i / V_bar_i sums."""
    f = np.stack([sensing(p, grid.x, grid.y, model) for p in states])  # (n, ny, nx)
    best = f.max(axis=0)
    out = np.zeros((len(states), 4))
    for i, p in enumerate(states):
        df = sensing_gradient(p, grid.x, grid.y, model)  # (4, ny, nx)
        others = np.delete(f, i, axis=0).max(axis=0) if len(states) > 1 else np.zeros_like(best)
        sign = np.where(f[i] > 0, np.where(f[i] >= others, 1.0, -1.0), 0.0)
        out[i] = np.tensordot(df, sign * grid.weight, axes=([1, 2], [0, 1]))
    return out


def time_it(fn, repeat: int) -> float:
    samples = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return statistics.median(samples)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--agents", type=int, nargs="+", default=[4, 16, 64])
    ap.add_argument("--res", type=float, nargs="+", default=[0.1, 0.05, 0.02])
    ap.add_argument("--repeat", type=int, default=15, help="timed steps per configuration (median)")
    ap.add_argument("--baseline-repeat", type=int, default=3)
    ap.add_argument("--no-mission", action="store_true", help="skip the whole-mission run")
    ap.add_argument("--json", type=Path, help="write the results here")
    args = ap.parse_args(argv)

    rows = []
    print(f"{'agents':>6} {'res m':>6} {'cells':>9} {'core ms/step':>13} {'full-grid ms':>13} {'speed-up':>9}"
          f" {'max |dgrad|/|grad|':>19} {'exact holes ms':>15} {'grid holes ms':>14}")
    for n in args.agents:
        mission = team_mission(n)
        for res in args.res:
            m = mission.with_section("domain", resolution=res)
            cfg = m.controller_config()
            grid = m.grid()
            states = m.initial_states()
            active = np.ones(n, dtype=bool)
            team = Team(m.ids, cfg, grid)
            team.step(states, active)  # warm the solvers
            core = time_it(lambda team=team, states=states, active=active: team.step(states, active),
                           args.repeat)
            ref_t = time_it(lambda states=states, grid=grid, cfg=cfg: baseline(states, grid, cfg.model),
                            args.baseline_repeat)
            ours = team.step(states, active).grad
            ref = baseline(states, grid, cfg.model)
            rel = np.linalg.norm(ours - ref, axis=1) / np.maximum(np.linalg.norm(ref, axis=1), 1e-9)
            err = float(np.max(rel))
            centres, radii = states[:, :2], fov_radius(states[:, 2], states[:, 3], cfg.model.r)
            exact_t = time_it(lambda c=centres, r=radii, q=m.polygon: exact_holes(c, r, q), args.repeat * 10)
            grid_t = time_it(lambda c=centres, r=radii, g=grid: find_holes(c, r, g), args.repeat)
            rows.append({"agents": n, "resolution": res, "cells": int(grid.weight.size),
                         "core_ms": core * 1e3, "full_grid_ms": ref_t * 1e3, "speedup": ref_t / core,
                         "grad_rel_diff": err, "exact_holes_ms": exact_t * 1e3, "grid_holes_ms": grid_t * 1e3})
            r = rows[-1]
            print(f"{n:>6} {res:>6.2f} {r['cells']:>9} {r['core_ms']:>13.2f} {r['full_grid_ms']:>13.1f}"
                  f" {r['speedup']:>8.1f}x {err:>19.1e} {exact_t * 1e3:>15.3f} {grid_t * 1e3:>14.2f}", flush=True)
    result = {"steps": rows}
    if not args.no_mission:
        paper = load_mission(PAPER)
        for cbf in (True, False):
            t0 = time.perf_counter()
            sim = simulate(paper, cbf=cbf)
            wall = time.perf_counter() - t0
            key = "paper_mission_cbf" if cbf else "paper_mission_no_cbf"
            result[key] = {"sim_seconds": paper.duration, "steps": int(sim.t.size), "wall_seconds": wall,
                           "ms_per_step": wall / sim.t.size * 1e3}
            print(f"paper mission ({'cbf' if cbf else 'no cbf'}): {paper.duration:.0f} s simulated,"
                  f" {sim.t.size} steps, {wall:.2f} s wall ({wall / sim.t.size * 1e3:.2f} ms/step,"
                  " H and holes included)")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
