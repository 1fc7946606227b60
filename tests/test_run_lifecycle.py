"""`gcs run --sim` and its simulator child as processes: Ctrl-C typed in a real terminal (a pseudo-terminal
whose foreground process group gets the SIGINT, as a user's Ctrl-C does), SIGKILL of the supervisor (no
orphan may survive it), SIGKILL of the simulator (the run ends at once, exit 1, closing table), and the
supervisor's GCS heartbeat (agent-sim, as PX4, refuses to arm without one). Real processes, real sockets;
the outcomes are read from the mission log, the tlog and /proc."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from gcs.mission import load_mission
from protocol.mavlink import GCS_HEARTBEAT_PERIOD
from tests.simtools.gcsrun import PAPER, ROOT, GcsRun, _env, alive, tlog_landed, wait_gone

CLOCKS = {"lockstep": [], "realtime": ["--speed-up", "1"]}


@pytest.fixture
def cleanup():
    """Kill whatever a failed test leaves: the runs and every simulator pid they reported."""
    runs: list[GcsRun] = []
    pids: list[int] = []
    yield runs, pids
    for r in runs:
        r.kill()
    for pid in pids:
        if alive(pid):
            os.kill(pid, signal.SIGKILL)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("clock", list(CLOCKS))
def test_ctrl_c_in_a_terminal_lands_the_team(tmp_path, cleanup, clock):
    run = GcsRun(tmp_path / "run", *CLOCKS[clock], tty=True)
    cleanup[0].append(run)
    run.wait_steps(20)
    pid = run.sim_pid()
    cleanup[1].append(pid)
    t0 = time.monotonic()
    run.ctrl_c()
    rc = run.wait(timeout=150)
    took = time.monotonic() - t0
    out = run.text()
    print(f"{clock}: Ctrl-C -> exit {rc} after {took:.1f} s")
    assert rc == 130, out
    assert "Traceback" not in out, out
    assert "interrupted" in out  # the closing table's title
    kinds = [e["kind"] for e in run.events()]
    assert "interrupted" in kinds and "landed" in kinds, kinds
    assert kinds.index("interrupted") < kinds.index("hold") < kinds.index("land") < kinds.index("landed")
    assert "land_error" not in kinds and "land_timeout" not in kinds, kinds
    assert tlog_landed(run.log / "mission.tlog") == {1: 1, 2: 1, 3: 1, 4: 1}  # every vehicle on the ground
    assert "sim_stopped" in kinds
    assert wait_gone(pid, 5.0) is not None, "the simulator child survived the run"
    log = (run.log / "agent-sim.log").read_text()
    assert "Traceback" not in log, log


@pytest.mark.timeout(300)
@pytest.mark.parametrize("clock", list(CLOCKS))
def test_sigkill_of_gcs_leaves_no_orphan(tmp_path, cleanup, clock):
    run = GcsRun(tmp_path / "run", *CLOCKS[clock])
    cleanup[0].append(run)
    run.wait_steps(20)
    pid = run.sim_pid()
    cleanup[1].append(pid)
    assert alive(pid)
    os.kill(run.proc.pid, signal.SIGKILL)  # the supervisor only, not its process group
    run.proc.wait()
    took = wait_gone(pid, 10.0)
    print(f"{clock}: simulator gone {took} s after SIGKILL of gcs run")
    assert took is not None, f"agent-sim {pid} still alive 10 s after gcs run was killed"  # a deadline
    log = (run.log / "agent-sim.log").read_text()
    assert "Traceback" not in log, log


@pytest.mark.timeout(300)
@pytest.mark.parametrize("clock", list(CLOCKS))
def test_sigkill_of_the_simulator_ends_the_run(tmp_path, cleanup, clock):
    run = GcsRun(tmp_path / "run", *CLOCKS[clock])
    cleanup[0].append(run)
    run.wait_steps(20)
    pid = run.sim_pid()
    cleanup[1].append(pid)
    t0 = time.monotonic()
    os.kill(pid, signal.SIGKILL)
    rc = run.wait(timeout=30)  # a deadline, not a speed claim: before, a dead simulator took 60 s to notice
    took = time.monotonic() - t0
    out = run.text()
    print(f"{clock}: gcs run exited {rc} {took:.1f} s after SIGKILL of the simulator")
    assert rc == 1, out
    assert "Traceback" not in out, out
    assert "simulator" in out and "not landed" in out, out  # the closing table
    ev = [e for e in run.events() if e["kind"] == "simulator"]
    assert len(ev) == 1 and f"pid {pid}" in ev[0]["message"] and "SIGKILL" in ev[0]["message"], ev
    kinds = [e["kind"] for e in run.events()]
    assert "hold" not in kinds and "land_timeout" not in kinds, kinds  # nothing left to command


@pytest.mark.timeout(300)
def test_gcs_run_sends_gcs_heartbeats(tmp_path):
    """The supervisor's HEARTBEAT (MAV_TYPE_GCS) at 1 Hz on every link: without it agent-sim, as PX4, refuses
    to arm, so this flight fails if the supervisor stops sending them; the tlog shows the rate."""
    log = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "gcs.cli", "run", PAPER, "--sim", "--duration", "4", "--log",
                           str(log), "--quiet"], capture_output=True, text=True, timeout=240, cwd=ROOT, env=_env())
    assert proc.returncode == 0, proc.stdout + proc.stderr
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(log / "mission.tlog"), dialect="common")
    # In lockstep the tlog's stamps are the simulator's time (its `tlog_clock` event), the clock the
    # vehicles' COM_DL_LOSS_T runs on, taken at the moment each frame was sent or received; the newest
    # time_boot_ms heard before a heartbeat would lag it by up to one telemetry interval.
    clock = [json.loads(line) for line in (log / "mission.jsonl").read_text().splitlines()]
    assert any(r.get("kind") == "tlog_clock" and "lockstep" in r["message"] for r in clock)
    ours: list[float] = []
    armed_at: float | None = None
    while (msg := mlog.recv_match()) is not None:
        kind = msg.get_type()
        if kind == "HEARTBEAT" and msg.get_srcSystem() == 255:
            assert (msg.type, msg.autopilot) == (6, 8)  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID
            ours.append(msg._timestamp)
        elif kind == "COMMAND_ACK" and msg.command == 400 and armed_at is None:
            assert msg.result == 0, msg  # armed at the first attempt: the heartbeats were there before
            armed_at = msg._timestamp
    assert armed_at is not None and ours and ours[0] <= armed_at
    span = ours[-1] - ours[0]
    gaps = [b - a for a, b in zip(ours, ours[1:], strict=False)]
    print(f"{len(ours)} GCS heartbeats over {span:.1f} s of sim time, largest gap {max(gaps):.3f} s")
    assert span > 8.0  # take-off, approach, 4 s of mission, landing
    # 1 Hz on the vehicles' clock, every phase: a heartbeat goes out at the first look at the links once the
    # last is GCS_HEARTBEAT_PERIOD old, and the supervisor looks at least once a control step (dt) in every
    # phase, the landing included; the tlog stamps are whole microseconds.
    assert max(gaps) <= GCS_HEARTBEAT_PERIOD + load_mission(PAPER).dt + 2e-6
    assert len(ours) >= 4 * int(span)  # on each of the 4 links
