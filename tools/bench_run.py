"""Benchmark of `gcs run`: latency from a vehicle's LOCAL_POSITION_NED to the setpoint it causes, and the
control loop's rate, for 4 to 100 simulated vehicles in real time (agent-sim child, in-process
controllers on the zenoh router, 20 Hz control), with the growth fitted. Targets (issue 12): every team
at 20 Hz; up to 32 vehicles with p99 latency under 10 ms.

    python tools/bench_run.py [--vehicles 4,16,32,64,100] [--duration 10] [--json FILE]

Latency = wall time from the arrival of the newest LOCAL_POSITION_NED used in a step to the sending of
that step's setpoint (per vehicle per step). Loop = wall time of one control step (telemetry in, states
on zenoh, every controller, setpoints out, log line). Rate = steps / wall time of the mission phase.
The fit: loop median = a + b n over the vehicles measured (least squares), b the cost per vehicle.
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

TARGET_P99_MS = 10.0  # issue 12: telemetry-to-setpoint p99 up to TARGET_P99_UP_TO vehicles
TARGET_P99_UP_TO = 32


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
    ap.add_argument("--vehicles", default="4,16,32,64,100")
    ap.add_argument("--duration", type=float, default=10.0, help="mission time per run [s]")
    ap.add_argument("--json", help="write the results there")
    args = ap.parse_args()
    rows = []
    print(f"{'vehicles':>8} {'rate Hz':>8} {'lat med ms':>10} {'lat p99 ms':>10} {'loop med ms':>11} "
          f"{'loop p99 ms':>11} {'missing':>7}  {'target':<22} result", flush=True)
    for n in (int(x) for x in args.vehicles.split(",")):
        r = bench(n, args.duration)
        p99_target = TARGET_P99_MS if n <= TARGET_P99_UP_TO else None
        r["target_p99_ms"] = p99_target
        ok = r["rate_hz"] >= 0.98 * r["target_hz"] and (p99_target is None or (r["latency_p99_ms"] or 1e9) < p99_target)
        r["met"] = ok
        rows.append(r)
        target = f"{r['target_hz']:.0f} Hz" + (f", p99 < {p99_target:g} ms" if p99_target else "")
        print(f"{n:>8} {r['rate_hz']:>8.1f} {r['latency_med_ms'] or math.nan:>10.2f} "
              f"{r['latency_p99_ms'] or math.nan:>10.2f} {r['loop_med_ms'] or math.nan:>11.2f} "
              f"{r['loop_p99_ms'] or math.nan:>11.2f} {r['missing_commands']:>7}  {target:<22} "
              f"{'met' if ok else 'not met'} ({r['reason']})", flush=True)
    fit = None
    pts = [(r["vehicles"], r["loop_med_ms"]) for r in rows if r["loop_med_ms"] is not None]
    if len(pts) >= 2:
        n_, y_ = np.array(pts, dtype=float).T
        b, a = np.polyfit(n_, y_, 1)
        fit = {"loop_ms_fixed": float(a), "loop_ms_per_vehicle": float(b),
               "vehicles_at_20_hz": float((50.0 - a) / b) if b > 0 else math.inf}
        print(f"fit: loop median = {a:.2f} ms + {b:.3f} ms per vehicle; 50 ms (20 Hz) at about "
              f"{fit['vehicles_at_20_hz']:.0f} vehicles", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"runs": rows, "fit": fit}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
