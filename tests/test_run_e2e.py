"""gcs run end to end: the paper mission on a real agent-sim child (lockstep), 4 vehicles, in-process
controllers on a real zenoh router; checked against the offline run and the tlog read by mavlogdump.py."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from gcs import load_mission, read_log, simulate
from gcs.core.holes import count_holes

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "missions" / "paper.toml"
DURATION = 12.0


def gcs(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONUNBUFFERED="1", COLUMNS="200")
    return subprocess.run([sys.executable, "-m", "gcs.cli", *args], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT, env=env)


def mavlogdump(tlog: Path, *types: str) -> list[str]:
    out = subprocess.run([sys.executable, "-m", "pymavlink.tools.mavlogdump", "--types", ",".join(types), str(tlog)],
                         capture_output=True, text=True, timeout=120, env=dict(os.environ, MAVLINK20="1"))
    assert out.returncode == 0, out.stderr
    return out.stdout.splitlines()


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    log = tmp_path_factory.mktemp("run") / "paper"
    proc = gcs("run", str(PAPER), "--sim", "--duration", str(DURATION), "--log", str(log), "--quiet")
    return proc, log


def test_run_completes_and_lands(flown):
    proc, log = flown
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "mission complete" in proc.stdout
    kinds = Counter(e["kind"] for e in read_log(log).events)
    for k in ("sim_started", "zenoh_up", "connected", "arm", "offboard", "at_start", "mission_start", "mission_end",
              "hold", "land", "landed", "sim_stopped"):
        assert kinds[k] >= 1, (k, kinds)
    assert kinds["connected"] == 4
    assert kinds["vehicle_lost"] == 0 and kinds["no_command"] == 0 and kinds["error"] == 0


def test_coverage_matches_the_offline_run(flown):
    _, log = flown
    run = read_log(log)
    m = load_mission(PAPER)
    offline = simulate(m, duration=DURATION)
    steps = int(round(DURATION / m.dt)) + 1
    assert run.t.size == steps and np.allclose(run.t, np.arange(steps) * m.dt)
    assert run.active.all()
    # No hole at any step: the logged count, and recounted from the logged states on a coarser grid.
    assert not run.holes.any()
    grid = m.grid(0.1)
    for k in range(0, steps, 40):
        assert count_holes(run.states[k], grid, m.sensing.r) == 0
    # H rises to within 10 % of the offline run's final value (both start at the same configuration).
    assert run.H[-1] > run.H[0] * 1.3
    assert abs(run.H[-1] - offline.H[-1]) <= 0.10 * offline.H[-1], (run.H[-1], offline.H[-1])
    # The flown start is the mission's start within the start tolerance.
    assert np.abs(run.states[0, :, :3] - m.initial_states()[:, :3]).max() < 0.16
    # The inputs respect the limits the QP enforces.
    assert np.hypot(run.u[..., 0], run.u[..., 1]).max() <= m.limits.speed + 1e-6
    assert np.abs(run.u[..., 3]).max() <= m.limits.zoom_rate + 1e-6


def _step_lines(log: Path) -> list[dict]:
    with (log / "mission.jsonl").open() as f:
        return [d for d in map(json.loads, f) if d.get("type") == "step"]


def test_a_lockstep_flight_is_reproduced_bit_for_bit(flown, tmp_path):
    """The same mission flown again in lockstep logs the same steps to the last bit (states from the
    telemetry, commands, H, holes): nothing in a lockstep run depends on how fast either process runs.
    (The simulator answers a command when it reads it; the supervisor reads the answers after the next
    step, never before, or the mission would start a step earlier or later from run to run.)"""
    proc, log = flown
    assert proc.returncode == 0, proc.stdout + proc.stderr
    again = tmp_path / "again"
    proc2 = gcs("run", str(PAPER), "--sim", "--duration", str(DURATION), "--log", str(again), "--quiet")
    assert proc2.returncode == 0, proc2.stdout + proc2.stderr
    first, second = _step_lines(log), _step_lines(again)
    assert len(first) == int(round(DURATION / 0.05)) + 1
    differ = [k for k, (a, b) in enumerate(zip(first, second, strict=True)) if a != b]
    assert not differ, (len(differ), first[differ[0]], second[differ[0]])


def test_tlog_has_setpoints_positions_and_landing(flown):
    _, log = flown
    tlog = log / "mission.tlog"
    lines = mavlogdump(tlog, "SET_POSITION_TARGET_LOCAL_NED", "LOCAL_POSITION_NED")
    sp = [ln for ln in lines if "SET_POSITION_TARGET_LOCAL_NED" in ln]
    lp = [ln for ln in lines if "LOCAL_POSITION_NED" in ln and "SET_POSITION" not in ln]
    steps = int(round(DURATION / 0.05)) + 1
    assert len(sp) >= 4 * steps, len(sp)
    masks = Counter(re.search(r"type_mask : (\d+)", ln).group(1) for ln in sp)
    assert set(masks) == {"3527"}
    frames = Counter(re.search(r"coordinate_frame : (\d+)", ln).group(1) for ln in sp)
    assert set(frames) == {"1"}
    assert len(lp) >= 4 * steps * 0.5  # 30 Hz per vehicle, 20 Hz control
    # Every vehicle's last landed state in the tlog is ON_GROUND (1), read independently with pymavlink.
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(tlog), dialect="common")
    last: dict[int, int] = {}
    zoom = Counter()
    while (msg := mlog.recv_match(type=["EXTENDED_SYS_STATE", "COMMAND_LONG"])) is not None:
        if msg.get_type() == "EXTENDED_SYS_STATE":
            last[msg.get_srcSystem()] = msg.landed_state
        elif msg.command == 531:
            zoom[msg.target_system] += 1
    assert last == {1: 1, 2: 1, 3: 1, 4: 1}
    assert all(zoom[s] >= steps for s in (1, 2, 3, 4)), zoom


def test_speed_up_flies_the_whole_mission(tmp_path):
    """--speed-up K: the simulator child runs free at K times real time (not in lockstep) and the supervisor
    keeps pace on its scaled clock; the whole mission is flown, step by step, and the team lands."""
    log = tmp_path / "fast"
    proc = gcs("run", str(PAPER), "--sim", "--speed-up", "4", "--duration", "4", "--log", str(log), "--quiet")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    run = read_log(log)
    assert run.header["sim"] is True and run.header["lockstep"] is False
    ready = next(e for e in run.events if e["kind"] == "sim_started")["ready"]
    assert ready["speed_up"] == 4.0 and ready["lockstep"] is False
    # 4 s of mission time at dt 0.05 s: 81 steps, every one on the mission's time grid.
    assert run.t.size == 81 and np.allclose(run.t, np.arange(81) * 0.05) and run.t[-1] == pytest.approx(4.0)
    assert run.active.all()
    assert run.holes.max() == 0 and run.H[-1] > run.H[0]
    kinds = Counter(e["kind"] for e in run.events)
    assert kinds["landed"] >= 1 and kinds["no_command"] == 0 and kinds["error"] == 0
    # The closing table states the same duration and step count as the log.
    assert re.search(r"4\.00 s of mission time, 81 steps", proc.stdout), proc.stdout
