"""Benchmark of `gcs run`: latency from a vehicle's LOCAL_POSITION_NED to the setpoint it causes, and the
control loop's rate, for 4, 16 and 32 simulated vehicles in real time (agent-sim child, in-process
controllers on the zenoh router, 20 Hz control). Target: 32 vehicles at 20 Hz with p99 latency < 20 ms.

    python tools/bench_run.py [--vehicles 4,16,32] [--duration 10] [--json FILE]

Latency = wall time from the arrival of the newest LOCAL_POSITION_NED used in a step to the sending of
that step's setpoint (per vehicle per step). Loop = wall time of one control step (telemetry in, states
on zenoh, every controller, setpoints out, log line). Rate = steps / wall time of the mission phase.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gcs import load_mission
from gcs.run import MissionRunner, RunOptions


def team_mission(n: int, duration: float) -> dict:
    """n agents on a square grid 3.4 m apart at 3 m with 3 m fields of view, over a density bump."""
    side = math.ceil(math.sqrt(n))
    spacing = 3.4
    xy = [((k % side) - (side - 1) / 2, (k // side) - (side - 1) / 2) for k in range(n)]
    half = spacing * (side - 1) / 2 + 4.0
    m = load_mission("missions/paper.toml").to_dict()
    m["mission"].update(name=f"bench{n}", duration=duration)
    m["domain"] = {"polygon": [[-half, -half], [half, -half], [half, half], [-half, half]], "resolution": 0.1}
    m["density"] = {"base": 10.0, "gaussian": [{"weight": 3000.0, "mean": [0.5, 0.5],
                                               "cov": [[4 * half, 0.0], [0.0, 4 * half]]}]}
    m["agents"] = [{"id": k, "position": [spacing * x, spacing * y, 3.0], "focal_length": 4.0}
                   for k, (x, y) in enumerate(xy)]
    m["vehicles"] = {"takeoff_timeout": 120.0}
    return m


def bench(n: int, duration: float) -> dict:
    mission = load_mission(team_mission(n, duration))
    with tempfile.TemporaryDirectory(prefix="bench-run-") as d:
        opts = RunOptions(sim=True, lockstep=False, log_dir=Path(d) / "log")
        s = MissionRunner(mission, opts, say=lambda text: None).run()
    lat, loop = np.array(s.latency_ms), np.array(s.loop_ms)
    return {"vehicles": n, "exit": s.exit_code, "reason": s.reason, "steps": s.steps,
            "rate_hz": s.steps / s.wall if s.wall else 0.0, "target_hz": 1.0 / mission.dt,
            "latency_med_ms": float(np.median(lat)) if lat.size else None,
            "latency_p99_ms": float(np.percentile(lat, 99)) if lat.size else None,
            "loop_med_ms": float(np.median(loop)) if loop.size else None,
            "loop_p99_ms": float(np.percentile(loop, 99)) if loop.size else None,
            "missing_commands": s.missing_commands, "lost": s.lost}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", default="4,16,32")
    ap.add_argument("--duration", type=float, default=10.0, help="mission time per run [s]")
    ap.add_argument("--json", help="write the results there")
    args = ap.parse_args()
    rows = []
    print(f"{'vehicles':>8} {'rate Hz':>8} {'lat med ms':>10} {'lat p99 ms':>10} {'loop med ms':>11} "
          f"{'loop p99 ms':>11} {'missing':>7}  result", flush=True)
    for n in (int(x) for x in args.vehicles.split(",")):
        r = bench(n, args.duration)
        rows.append(r)
        ok = r["rate_hz"] >= 0.98 * r["target_hz"] and (r["latency_p99_ms"] or 1e9) < 20.0
        print(f"{n:>8} {r['rate_hz']:>8.1f} {r['latency_med_ms'] or math.nan:>10.2f} "
              f"{r['latency_p99_ms'] or math.nan:>10.2f} {r['loop_med_ms'] or math.nan:>11.2f} "
              f"{r['loop_p99_ms'] or math.nan:>11.2f} {r['missing_commands']:>7}  "
              f"{'meets 20 Hz / p99 < 20 ms' if ok else 'misses the target'} ({r['reason']})", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
