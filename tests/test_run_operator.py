"""Re-admission after a takeover is the operator's explicit act: `admit K` typed into the terminal that runs
`gcs run` (a real pseudo-terminal here). A second ground station takes a vehicle out of OFFBOARD, the
supervisor yields it; nothing brings it back until the operator types the command; then it is streamed
hold setpoints, switched to OFFBOARD, flown by its controller again, and landed with the others."""

from __future__ import annotations

import os
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from gcs.run.operator import OperatorCommand, parse_command
from protocol.mavlink import GcsHeartbeat
from protocol.px4 import Px4Mode
from tests.simtools.gcsrun import GcsRun, tlog_landed


@pytest.mark.fast
@pytest.mark.parametrize("line, want", [
    ("admit 3\n", OperatorCommand("admit", 3)),
    ("  ADMIT   12 ", OperatorCommand("admit", 12)),
    ("status", OperatorCommand("status")),
    ("help", OperatorCommand("help")),
    ("?", OperatorCommand("help")),
    ("", None),
    ("   \n", None),
])
def test_parse_command(line, want):
    assert parse_command(line) == want


@pytest.mark.fast
@pytest.mark.parametrize("line", ["admit", "admit x", "admit 1 2", "admit -1", "admit 123456", "land all",
                                  "status now", "\x1b[A", "admit 3; rm -rf /", "x" * 10_000])
def test_anything_else_is_refused_with_the_help(line):
    cmd = parse_command(line)
    assert cmd is not None and cmd.verb == "invalid" and cmd.agent is None
    assert len(cmd.text) < 200  # a paste of garbage is not echoed back in full


def _wait_event(run: GcsRun, pred, timeout: float, what: str) -> dict:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        for e in run.events():
            if pred(e):
                return e
        assert run.proc.poll() is None, f"gcs run ended before {what} ({run.proc.returncode}):\n{run.text()}"
        time.sleep(0.05)
    raise AssertionError(f"no {what} within {timeout} s:\n{run.text()}")


@pytest.mark.timeout(400)
def test_operator_readmits_a_taken_over_vehicle(tmp_path):
    run = GcsRun(tmp_path / "run", "--sim-unsigned", "--gcs-port", "0", tty=True, duration=40.0)
    try:
        run.wait_steps(20)
        ready = next(e for e in run.events() if e["kind"] == "sim_started")["ready"]
        other = mavutil.mavlink_connection(f"udpout:127.0.0.1:{ready['local_ports'][3]}", source_system=250,
                                           source_component=190, dialect="common")
        try:  # a second ground station switches system 4 to POSCTL
            for _ in range(3):
                other.mav.heartbeat_send(*GcsHeartbeat().as_args())
                other.mav.command_long_send(4, 1, 176, 0, 1, Px4Mode.POSCTL.main, Px4Mode.POSCTL.sub, 0, 0, 0, 0)
                time.sleep(0.05)
        finally:
            other.close()
        lost = _wait_event(run, lambda e: e["kind"] == "vehicle_lost" and e["agent"] == 3, 60, "takeover of agent 3")
        assert lost["reason"] == "taken_over", lost
        # Nothing brings it back by itself: a while later it is still out.
        t_lost = lost["t"]
        end = time.monotonic() + 60
        while time.monotonic() < end:
            steps = [r for r in run.records() if r.get("type") == "step" and r["t"] > t_lost + 1.0]
            if steps:
                break
            time.sleep(0.05)
        assert steps and not steps[0]["agents"][3]["active"]
        run.type("admit 9")
        run.type("admit 0")
        run.type("land everything")
        run.type("admit 3")
        back = _wait_event(run, lambda e: e["kind"] == "readmitted", 60, "readmitted")
        rc = run.wait(timeout=300)
    finally:
        run.kill()
    out = run.text()
    answers = [e["message"] for e in run.events() if e["kind"] == "operator"]
    assert any("admit 9: refused: no such agent" in a for a in answers), answers
    assert any("admit 0: refused: it is active" in a for a in answers), answers
    assert any("is not a command" in a for a in answers), answers
    assert back["agent"] == 3 and back["was"] == "taken_over", back
    # Its controller flies it again: active, commanded, in every step after its return.
    after = [r for r in run.records() if r.get("type") == "step" and r["t"] > back["t"] + 1e-9]
    assert len(after) > 20
    assert all(r["agents"][3]["active"] for r in after)
    assert any(any(abs(x) > 1e-6 for x in r["u"][3]) for r in after)
    # The exit status still says a vehicle was out during the mission; all four are landed.
    assert rc == 1, out
    outcome = next(e for e in run.events() if e["kind"] == "outcome")
    assert outcome["landed"] == [0, 1, 2, 3], outcome
    assert tlog_landed(run.log / "mission.tlog") == {1: 1, 2: 1, 3: 1, 4: 1}
    assert "re-admitted by the operator" in out
    # On the wire, after system 4 reported POSCTL: nothing was sent to it until the operator's command, and
    # then hold setpoints (zero velocity) came first, for 0.3 s, before any OFFBOARD request.
    mlog = mavutil.mavlink_connection(str(run.log / "mission.tlog"), dialect="common")
    taken = False
    to_4 = []
    while (msg := mlog.recv_match(type=["HEARTBEAT", "COMMAND_LONG", "SET_POSITION_TARGET_LOCAL_NED"])) is not None:
        kind = msg.get_type()
        if kind == "HEARTBEAT" and msg.get_srcSystem() == 4 and msg.get_srcComponent() == 1:
            taken = taken or Px4Mode.from_custom_mode(msg.custom_mode) is Px4Mode.POSCTL
        elif kind != "HEARTBEAT" and taken and msg.get_srcSystem() == 255 and msg.target_system == 4:
            if kind == "COMMAND_LONG":
                to_4.append(("mode", msg.param2, msg.param3) if msg.command == 176 else ("command", msg.command))
            else:
                to_4.append(("setpoint", round(msg.vx, 9), round(msg.vy, 9), round(msg.vz, 9)))
    first_mode = next(i for i, x in enumerate(to_4) if x[0] == "mode")
    assert first_mode >= 6 and all(x == ("setpoint", 0.0, 0.0, 0.0) for x in to_4[:first_mode]), to_4[:10]
    assert to_4[first_mode] == ("mode", float(Px4Mode.OFFBOARD.main), float(Px4Mode.OFFBOARD.sub))
    # Nothing in the gap: the run logged the operator's command before the first of those.
    print(f"after the takeover: {first_mode} hold setpoints, then OFFBOARD; re-admitted at t = {back['t']:.2f} s "
          f"(taken over at {t_lost:.2f} s)")
