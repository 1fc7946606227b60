"""Benchmark of agent_sim: how many vehicles one process holds in real time, and how fast lockstep runs.

1. Real time: N vehicles, LOCAL_POSITION_NED set to 50 Hz each (MAV_CMD_SET_MESSAGE_INTERVAL), while
   this client sends 20 Hz velocity setpoints to every vehicle. The simulator is pinned to one core and
   the client to the other. Reported: sim/wall clock ratio, median received LOCAL_POSITION_NED rate per
   vehicle, the simulator's tick lateness (median, p99: its step jitter) and tick cost, and the gaps
   between one vehicle's LOCAL_POSITION_NED as the client sees them. 'holds' = ratio within 1 %,
   median rate >= 49 Hz, no resynchronisation.
2. Lockstep: 4 vehicles, 50 Hz LOCAL_POSITION_NED, stepped by 0.02, 0.05 or 0.1 s with a setpoint to
   each vehicle per step, physics at 100 or 50 Hz; reported: simulated seconds per wall second (target >= 50;
   issue 12: >= 100 at 0.05 s steps on 100 Hz physics) and the datagrams one vehicle's client receives per
   step (agent-sim coalesces a step's frames in lockstep; the LPOS count reads every frame of a datagram).
3. A `gcs simulate --log` step (gcs.simulate.simulate, in this process) for the paper mission and
   lattice teams of 64 and 100 (bench_core.team_mission) at 0.05 m, and in each step the time of its
   exact hole count, its H (`coverage_cost`) and its log line (wrappers installed here): 'full' = the
   time between the simulator's progress calls, 'bare' = full minus those three (the team step and the
   integration), '+holes' and '+H' = bare plus the pieces in turn; 'added' = the median over the steps
   of (holes + H + log line) / bare, each step's pieces against its own bare time (this machine's speed
   drifts within seconds, so variants run one after another compare badly). Target (issue 12): under
   10 %.

    python tools/bench_sim.py [--sizes 25,50,100,150] [--seconds 8] [--only realtime lockstep simulate]
                              [--lockstep-same-core] [--sim-agents 4 64 100] [--sim-seconds 3.0] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import selectors
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))

from pymavlink.dialects.v20 import common as m  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from protocol.ports import free_port, free_udp_block  # noqa: E402
from protocol.simctl import TOKEN_ENV, SimControlClient  # noqa: E402

LPOS = m.MAVLINK_MSG_ID_LOCAL_POSITION_NED
TOKEN = secrets.token_hex(16)  # the simulator's control token (given in its environment)


def _start(n: int, lockstep: bool, tick_hz: float = 100.0, same_core: bool = False) -> tuple[subprocess.Popen, int,
                                                                                                dict]:
    base, ctl = free_udp_block(n), free_port()
    args = [sys.executable, "-m", "agent_sim", "-n", str(n), "--base-port", str(base), "--gcs-port", "0",
            "--control-port", str(ctl), "--log-level", "WARNING", "--tick-hz", str(tick_hz)]
    args += ["--lockstep"] if lockstep else []
    cpus = sorted(os.sched_getaffinity(0))
    # Real time: the simulator gets one core, this client the other. Lockstep alternates between the two
    # processes: by default neither is pinned (as `gcs run --sim` runs); `same_core` puts both on one core,
    # which spares every request and reply a wake-up of the other core (on a 2-vCPU VM, idle, a control round
    # trip took 150 us unpinned and 55 us on one core).
    pin = len(cpus) > 1 and (not lockstep or same_core)
    pre = (lambda: os.sched_setaffinity(0, {cpus[0]})) if pin else None
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=ROOT,
                            preexec_fn=pre, env=dict(os.environ, **{TOKEN_ENV: TOKEN}))
    line = proc.stdout.readline()
    if not line.startswith("agent-sim ready "):
        proc.kill()
        raise RuntimeError(f"simulator did not start: {line!r}")
    if pin:
        os.sched_setaffinity(0, {cpus[0]} if lockstep else set(cpus[1:]))
    return proc, ctl, json.loads(line[len("agent-sim ready "):])


def _sockets(ready: dict) -> list[socket.socket]:
    socks = []
    for port in ready["client_ports"]:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        s.bind(("127.0.0.1", port))
        s.setblocking(False)
        socks.append(s)
    return socks


def _frames(ready: dict):
    mav = m.MAVLink(None, srcSystem=255, srcComponent=190)
    rate = [mav.command_long_encode(i + 1, 1, 511, 0, LPOS, 20000, 0, 0, 0, 0, 0).pack(mav) for i in
            range(ready["vehicles"])]
    sp = [mav.set_position_target_local_ned_encode(0, i + 1, 1, 1, 3527, 0, 0, 0, 0.5, 0.2, 0, 0, 0, 0, 0, 0)
          .pack(mav) for i in range(ready["vehicles"])]
    return rate, sp


def _msgids(d: bytes) -> list[int]:
    """The message ids of the frames in datagram d, read from their headers (a datagram may hold several:
    agent-sim coalesces a step's frames in lockstep). Not a parser: no CRC or signature check."""
    ids, k, n = [], 0, len(d)
    while k < n:
        if d[k] == 0xFD and k + 12 <= n:  # MAVLink 2: 10-byte header, payload, CRC, signature if flagged
            ids.append(d[k + 7] | d[k + 8] << 8 | d[k + 9] << 16)
            k += 12 + d[k + 1] + (13 if d[k + 2] & 1 else 0)
        elif d[k] == 0xFE and k + 8 <= n:  # MAVLink 1
            ids.append(d[k + 5])
            k += 8 + d[k + 1]
        else:
            break
    return ids


def real_time(n: int, seconds: float) -> dict:
    proc, ctl_port, ready = _start(n, lockstep=False)
    try:
        socks = _sockets(ready)
        dests = [("127.0.0.1", p) for p in ready["local_ports"]]
        rate, sp = _frames(ready)
        sel = selectors.DefaultSelector()
        for k, s in enumerate(socks):
            sel.register(s, selectors.EVENT_READ, k)
        for k, s in enumerate(socks):
            s.sendto(rate[k], dests[k])
        counts = [0] * n
        gaps: list[float] = []
        last0 = None
        ctl = SimControlClient(ctl_port, timeout=5.0, token=TOKEN)
        warm = time.monotonic() + 1.0
        t_end = warm + seconds
        next_sp = time.monotonic()
        started = False
        t0 = w0 = 0.0
        while True:
            now = time.monotonic()
            if now >= t_end:
                break
            if not started and now >= warm:
                started, counts = True, [0] * n
                t0, w0 = ctl.ping()["t"], time.monotonic()
            if now >= next_sp:
                for k, s in enumerate(socks):
                    s.sendto(sp[k], dests[k])
                next_sp += 0.05
            for key, _ in sel.select(max(0.0, min(next_sp, t_end) - time.monotonic())):
                s = key.fileobj
                while True:
                    try:
                        d = s.recv(65535)
                    except BlockingIOError:
                        break
                    lpos = _msgids(d).count(LPOS)
                    if lpos:
                        counts[key.data] += lpos
                        if key.data == 0 and started:
                            t = time.monotonic()
                            if last0 is not None:
                                gaps.append(t - last0)
                            last0 = t
        t1, w1 = ctl.ping()["t"], time.monotonic()
        st = ctl.status()["stats"]
        ctl.close()
        wall = w1 - w0
        rates = sorted(c / wall for c in counts)
        gaps.sort()
        ratio = (t1 - t0) / wall
        med_rate = statistics.median(rates)
        return {"vehicles": n, "sim_per_wall": ratio, "lpos_hz_median": med_rate, "lpos_hz_min": rates[0],
                "tick_late_ms_median": st["lateness_ms"]["median"],
                "tick_late_ms_p99": st["lateness_ms"]["p99"],
                "tick_cost_ms_median": st["tick_ms"]["median"], "tick_cost_ms_p99": st["tick_ms"]["p99"],
                "lpos_gap_ms_median": 1e3 * statistics.median(gaps) if gaps else None,
                "lpos_gap_ms_p99": 1e3 * gaps[int(0.99 * (len(gaps) - 1))] if gaps else None,
                "resyncs": st["resyncs"],
                "holds": abs(ratio - 1) < 0.01 and med_rate >= 49.0 and st["resyncs"] == 0}
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        os.sched_setaffinity(0, set(range(os.cpu_count() or 1)))


def lockstep(n: int, sim_seconds: float, dt: float = 0.02, tick_hz: float = 100.0, same_core: bool = False) -> dict:
    proc, ctl_port, ready = _start(n, lockstep=True, tick_hz=tick_hz, same_core=same_core)
    try:
        socks = _sockets(ready)
        dests = [("127.0.0.1", p) for p in ready["local_ports"]]
        rate, sp = _frames(ready)
        for k, s in enumerate(socks):
            s.sendto(rate[k], dests[k])
        ctl = SimControlClient(ctl_port, timeout=5.0, token=TOKEN)
        received = datagrams = 0
        steps = round(sim_seconds / dt)
        w0 = time.perf_counter()
        t = 0.0
        for _ in range(steps):
            for k, s in enumerate(socks):
                s.sendto(sp[k], dests[k])
            t = ctl.step(dt)
            for s in socks:
                while True:
                    try:
                        d = s.recv(65535)
                    except BlockingIOError:
                        break
                    received += _msgids(d).count(LPOS)
                    datagrams += 1
        wall = time.perf_counter() - w0
        ctl.close()
        return {"vehicles": n, "sim_seconds": t, "wall_seconds": wall, "speed_up": t / wall, "step_dt": dt,
                "same_core": same_core,
                "tick_hz": tick_hz, "lpos_per_vehicle_hz": received / n / t,
                "datagrams_per_vehicle_step": datagrams / n / steps}
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        os.sched_setaffinity(0, set(range(os.cpu_count() or 1)))


TARGET_LOCKSTEP = 50.0  # x real time (the earlier target), every step size
TARGET_LOCKSTEP_12 = 100.0  # issue 12: 0.05 s steps on 100 Hz physics
TARGET_RT_VEHICLES = 100
TARGET_SIM_OVERHEAD = 0.10  # hole counting and logging add under 10 % to a `gcs simulate` step


def simulate_steps(n: int, sim_seconds: float) -> dict[str, Any]:
    """Per-step wall time of gcs.simulate.simulate with its log written, and in each step the time of its
    hole count, its H and its log line (timed by wrappers installed here): see the module docstring."""
    import importlib

    from bench_core import team_mission

    from gcs.log import MissionLogWriter

    # the modules (gcs.simulate and gcs.evaluate are also the names of functions)
    gsim, evaluate = importlib.import_module("gcs.simulate"), importlib.import_module("gcs.evaluate")
    mission = team_mission(n).with_section("mission", duration=sim_seconds).with_section("domain", resolution=0.05)
    spent = {"holes": 0, "H": 0, "log": 0}

    def timed(fn: Any, key: str) -> Any:
        def inner(*a: Any, **k: Any) -> Any:
            t0 = time.perf_counter_ns()
            try:
                return fn(*a, **k)
            finally:
                spent[key] += time.perf_counter_ns() - t0
        return inner

    saved = (evaluate.exact_holes, evaluate.coverage_cost, MissionLogWriter.step)
    gsim.simulate(mission, duration=min(sim_seconds, 0.2))  # warm every kernel
    steps: list[dict[str, float]] = []
    last = [time.perf_counter_ns()]

    def progress(k: int, total: int) -> None:
        now = time.perf_counter_ns()
        steps.append({"step": now - last[0], **spent})
        for key in spent:
            spent[key] = 0
        last[0] = time.perf_counter_ns()

    evaluate.exact_holes = timed(saved[0], "holes")  # type: ignore[assignment]
    evaluate.coverage_cost = timed(saved[1], "H")  # type: ignore[assignment]
    MissionLogWriter.step = timed(saved[2], "log")  # type: ignore[method-assign]
    try:
        with tempfile.TemporaryDirectory(prefix="bench-sim-") as d:
            gsim.simulate(mission, log_dir=Path(d) / "log", progress=progress)
    finally:
        evaluate.exact_holes, evaluate.coverage_cost, MissionLogWriter.step = saved  # type: ignore[method-assign]
    rows = steps[1:]  # the first step also paid the log's header and the team's set-up
    bare = [r["step"] - r["holes"] - r["H"] - r["log"] for r in rows]
    ms = {"bare": statistics.median(bare) / 1e6,
          "+holes": statistics.median(b + r["holes"] for b, r in zip(bare, rows, strict=True)) / 1e6,
          "+H": statistics.median(b + r["holes"] + r["H"] for b, r in zip(bare, rows, strict=True)) / 1e6,
          "full": statistics.median(r["step"] for r in rows) / 1e6}
    parts = {k: statistics.median(r[k] for r in rows) / 1e6 for k in ("holes", "H", "log")}
    added = statistics.median((r["holes"] + r["H"] + r["log"]) / b for b, r in zip(bare, rows, strict=True))
    return {"agents": n, "sim_seconds": sim_seconds, "steps": len(rows), "ms": ms, "parts_ms": parts,
            "overhead": added}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="25,50,100,150,200")
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--only", nargs="+", choices=("realtime", "lockstep", "simulate"),
                    default=["realtime", "lockstep", "simulate"])
    ap.add_argument("--sim-agents", type=int, nargs="+", default=[4, 64, 100])
    ap.add_argument("--sim-seconds", type=float, default=3.0, help="simulated seconds per gcs simulate run")
    ap.add_argument("--lockstep-same-core", action="store_true",
                    help="lockstep: run the simulator and this client on one core (default: unpinned)")
    ap.add_argument("--json", help="write the results to this file")
    a = ap.parse_args()
    console = Console(width=160)
    load0 = os.getloadavg()
    out: dict[str, Any] = {"date": time.strftime("%Y-%m-%d %H:%M %Z"), "loadavg_start": load0}
    if "realtime" in a.only:
        rt = [real_time(int(n), a.seconds) for n in a.sizes.split(",")]
        out["real_time"] = rt
        t = Table(title="Real time, 50 Hz LOCAL_POSITION_NED per vehicle, 20 Hz setpoints to all, simulator on one "
                  f"core (target: {TARGET_RT_VEHICLES} vehicles hold real time)")
        for col in ("vehicles", "sim/wall", "LPOS Hz med", "min", "late med ms", "late p99 ms", "tick med ms",
                    "tick p99 ms", "gap p99 ms", "holds"):
            t.add_column(col, justify="right")
        for r in rt:
            t.add_row(str(r["vehicles"]), f"{r['sim_per_wall']:.3f}", f"{r['lpos_hz_median']:.1f}",
                      f"{r['lpos_hz_min']:.1f}", f"{r['tick_late_ms_median']:.2f}", f"{r['tick_late_ms_p99']:.2f}",
                      f"{r['tick_cost_ms_median']:.2f}", f"{r['tick_cost_ms_p99']:.2f}",
                      f"{r['lpos_gap_ms_p99']:.1f}", "yes" if r["holds"] else "no")
        console.print(t)
    if "lockstep" in a.only:
        # Step sizes: 0.02 s (50 Hz control), 0.05 s (the paper mission's 20 Hz, what `gcs run --sim` steps),
        # 0.1 s; physics ticks at the default 100 Hz and at 50 Hz.
        # Each: the median of three runs of 30 s of sim time (one run is under a second of wall time).
        one = a.lockstep_same_core
        ls = [sorted((lockstep(4, 30.0, dt, hz, one) for _ in range(3)), key=lambda r: r["speed_up"])[1]
              for hz in (100.0, 50.0) for dt in (0.02, 0.05, 0.1)]
        out["lockstep"] = ls
        t = Table(title="Lockstep, 4 vehicles, 50 Hz LOCAL_POSITION_NED, one setpoint per vehicle per step"
                  + (", simulator and client on one core" if one else ""))
        for col in ("tick Hz", "step dt s", "sim s", "wall s", "x real time", "LPOS Hz", "dgrams/step", "target",
                    "status"):
            t.add_column(col, justify="right")
        for r in ls:
            target = TARGET_LOCKSTEP_12 if (r["tick_hz"], r["step_dt"]) == (100.0, 0.05) else TARGET_LOCKSTEP
            t.add_row(f"{r['tick_hz']:.0f}", f"{r['step_dt']:.2f}", f"{r['sim_seconds']:.1f}",
                      f"{r['wall_seconds']:.2f}", f"{r['speed_up']:.1f}", f"{r['lpos_per_vehicle_hz']:.1f}",
                      f"{r['datagrams_per_vehicle_step']:.2f}",
                      f">= {target:g}", "met" if r["speed_up"] >= target else "not met")
        console.print(t)
    if "simulate" in a.only:
        sims = [simulate_steps(n, a.sim_seconds) for n in a.sim_agents]
        out["simulate"] = sims
        t = Table(title="A `gcs simulate --log` step at 0.05 m, ms (medians over its steps): bare = team step + "
                  "integration; +holes; +H; full = + the mission log line; added = median of each step's "
                  "(holes + H + log) / bare")
        for col in ("agents", "steps", "bare", "+holes", "+H", "full", "holes", "H", "log", "added", "target",
                    "status"):
            t.add_column(col, justify="right")
        for s in sims:
            ms, pt = s["ms"], s["parts_ms"]
            t.add_row(str(s["agents"]), str(s["steps"]), f"{ms['bare']:.2f}", f"{ms['+holes']:.2f}",
                      f"{ms['+H']:.2f}", f"{ms['full']:.2f}", f"{pt['holes']:.3f}", f"{pt['H']:.3f}",
                      f"{pt['log']:.3f}", f"{100 * s['overhead']:+.1f} %",
                      f"< {100 * TARGET_SIM_OVERHEAD:.0f} %",
                      "met" if s["overhead"] < TARGET_SIM_OVERHEAD else "not met")
        console.print(t)
    out["loadavg_end"] = os.getloadavg()
    console.print(f"load average (1, 5, 15 min) at the start {', '.join(f'{x:.2f}' for x in load0)}, at the end "
                  f"{', '.join(f'{x:.2f}' for x in out['loadavg_end'])}; {os.cpu_count()} cores", highlight=False)
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
