"""Every Ctrl-C and SIGTERM is honoured, whatever runs when it arrives, and logged in every phase.

- OSQP's C solve installs its own SIGINT handler for the length of a solve (its ctrlc.c: the handler
  only sets a flag, the solve stops at its next iteration with status OSQP_SIGINT, "Solver interrupted"
  on stdout, or not at all when the signal lands after its last check): a Ctrl-C there never reached
  Python. A process that runs the product's QP filter in a loop under the run's handler must see every
  SIGINT sent to it.
- `gcs run --sim` interrupted in each phase (connect, take-off, the mission), by a Ctrl-C typed in a
  real pseudo-terminal or by SIGTERM: one `interrupted` event naming the phase, exactly the vehicles
  that armed are landed, the others listed as not armed, exit 130 when every armed one landed.
- A vehicle silenced during take-off is found lost within the link timeout (the reason says "link
  lost"), not after the take-off timeout.
"""

from __future__ import annotations

import math
import os
import random
import select
import signal
import subprocess
import sys
import textwrap
import time
from collections import Counter
from pathlib import Path

import pytest

from tests.simtools.gcsrun import PAPER, ROOT, GcsRun, _env, tlog_scan

# A process that runs the product's QP filter in a loop on problems that reach OSQP (the nominal input
# is outside the constraints, so the compiled front end hands them over), under the run's own SIGINT
# handler (`StopRequest`, as `gcs run`), and says on stdout each time it sees the signal.
QP_LOOP = textwrap.dedent("""
    import numpy as np
    from gcs.core.qp import FilterQP
    from gcs.run.events import StopRequest

    rng = np.random.default_rng(1)
    qp = FilterQP(12, 1e5)
    problems = []
    for _ in range(64):
        A = rng.normal(size=(12, 4))
        u_nom = rng.normal(size=4) * 3.0
        hi = A @ u_nom - rng.uniform(0.1, 1.0, 12)  # every row violated by u_nom
        problems.append((u_nom, A, np.full(12, -np.inf), hi))
    safe = np.zeros(4)
    for u_nom, A, lo, hi in problems:  # compile and warm up before the first signal
        qp.solve(u_nom, A, lo, hi, safe)
    caught, stop = 0, StopRequest()
    with stop.installed():  # the run's own handler: it records the signal, the loop looks after each solve
        print("ready", flush=True)
        while True:
            for u_nom, A, lo, hi in problems:
                qp.solve(u_nom, A, lo, hi, safe)
                if stop.reason is not None:
                    caught, stop.reason = caught + 1, None
                    print(f"caught {caught}", flush=True)
""")


class _Lines:
    """The child's stdout, line by line, with a bound on each wait (a swallowed signal never shows)."""

    def __init__(self, proc: subprocess.Popen):
        self.proc, self.buf, self.all = proc, b"", []

    def wait_for(self, text: str, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while True:
            while b"\n" in self.buf:
                line, self.buf = self.buf.split(b"\n", 1)
                self.all.append(line.decode(errors="replace"))
                if self.all[-1].strip() == text:
                    return True
            left = end - time.monotonic()
            if left <= 0 or self.proc.poll() is not None:
                return False
            ready, _, _ = select.select([self.proc.stdout], [], [], left)
            if ready:
                data = os.read(self.proc.stdout.fileno(), 65536)
                if not data:
                    return False
                self.buf += data


@pytest.mark.timeout(600)
def test_every_sigint_during_qp_solves_is_a_keyboard_interrupt():
    """60 SIGINTs at random moments into a process that spends its time in OSQP: the run's handler sees
    each one (on main, some were taken by OSQP's own handler: "Solver interrupted", the loop went on)."""
    proc = subprocess.Popen([sys.executable, "-c", QP_LOOP], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            cwd=ROOT, env=_env())
    lines = _Lines(proc)
    rnd = random.Random(18)
    tries, honoured = 60, 0
    try:
        assert lines.wait_for("ready", 300), proc.stderr.read().decode() if proc.poll() is not None else "no ready"
        for _ in range(tries):
            time.sleep(rnd.uniform(0.002, 0.03))
            os.kill(proc.pid, signal.SIGINT)
            # A handled SIGINT shows within milliseconds; a swallowed one never does (the bound only
            # separates the two, it is no speed requirement).
            if lines.wait_for(f"caught {honoured + 1}", 10.0):
                honoured += 1
            assert proc.poll() is None, proc.stderr.read().decode()
    finally:
        proc.kill()
        proc.wait()
    swallowed = sum("Solver interrupted" in ln for ln in lines.all)
    print(f"{honoured} of {tries} SIGINTs honoured; OSQP said 'Solver interrupted' {swallowed} time(s)")
    assert honoured == tries, f"{tries - honoured} of {tries} SIGINTs swallowed ({swallowed} 'Solver interrupted')"


# --- `gcs run --sim` interrupted in each phase --------------------------------------------------------

def _wait(run: GcsRun, pred, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return
        assert run.proc.poll() is None, f"gcs run ended before {what} ({run.proc.returncode}):\n{run.text()}"
        time.sleep(0.05)
    raise AssertionError(f"no {what} within {timeout} s:\n{run.text()}")


def _has_event(run: GcsRun, kind: str):
    return lambda: any(e["kind"] == kind for e in run.events())


def _signal(run: GcsRun, how: str) -> None:
    if how == "ctrl_c":
        run.ctrl_c()  # the terminal driver's SIGINT to the foreground group
    else:
        run.proc.send_signal(signal.SIGTERM)


def _interrupted(run: GcsRun, rc: int, signame: str) -> tuple[dict, dict]:
    """The checks every interrupted run passes; returns (the interrupted event, the outcome event)."""
    out = run.text()
    assert "Traceback" not in out, out
    events = run.events()
    stops = [e for e in events if e["kind"] == "interrupted"]
    assert len(stops) == 1, (rc, [e["kind"] for e in events], out)  # logged, once
    assert stops[0]["signal"] == signame and signame in stops[0]["message"], stops[0]
    outcome = [e for e in events if e["kind"] == "outcome"]
    assert len(outcome) == 1, out
    assert "interrupted" in out  # the closing table's title
    return stops[0], outcome[0]


@pytest.fixture
def runs():
    started: list[GcsRun] = []
    yield started
    for r in started:
        r.kill()


@pytest.mark.timeout(300)
def test_ctrl_c_while_connecting_arms_nothing_and_says_so(tmp_path, runs):
    """System 4 never answers (removed at 0 s), so connect waits (connect_timeout 60 s); a Ctrl-C there:
    the `interrupted` event in phase connect, nothing armed, every agent `not armed` in the table and the
    outcome (none of them landed or lost: they never left the ground, and 3 never answered), exit 130.
    On main: no `interrupted` event, agent 3 `lost`, 0-2 `landed`, exit 1."""
    mission = tmp_path / "m.toml"
    mission.write_text(Path(PAPER).read_text() + "\n[vehicles]\nconnect_timeout = 60.0\n")
    run = GcsRun(tmp_path / "run", "--speed-up", "1", "--sim-arg=--remove 4@0", tty=True, mission=str(mission))
    runs.append(run)
    tlog = run.log / "mission.tlog"
    # The links are read only while connecting: a HEARTBEAT of each of the three answering vehicles in
    # the tlog says we are there and each of them has been heard (telemetry alone can come before a
    # vehicle's first 1 Hz HEARTBEAT, and a vehicle never heard is rightly "never answered").
    _wait(run, lambda: tlog.exists() and {1, 2, 3} <= tlog_scan(tlog)["heartbeats"], 200, "a HEARTBEAT of systems 1-3")
    run.ctrl_c()
    rc = run.wait(timeout=120)
    stop, outcome = _interrupted(run, rc, "SIGINT")
    assert stop["phase"] == "connect", stop
    assert rc == 130, run.text()
    assert outcome["not_armed"] == [0, 1, 2, 3] and not (outcome["landed"] or outcome["lost"]), outcome
    assert outcome["why"]["3"] == "never answered" and outcome["why"]["0"] == "on the ground, never armed"
    assert "not armed" in run.text() and "never answered" in run.text()
    scan = tlog_scan(tlog)
    assert not [c for c in scan["commands"] if c[1] in (400, 22, 21)], scan["commands"]  # no arm, take-off, land


@pytest.mark.timeout(400)
@pytest.mark.parametrize("how", ["ctrl_c", "sigterm"])
def test_interrupt_during_takeoff_lands_the_armed(tmp_path, runs, how):
    """A Ctrl-C (in a real terminal) or SIGTERM once every take-off command was accepted, the simulator
    at a quarter of real time so that the climb lasts ~10 s: the `interrupted` event in phase takeoff,
    every vehicle (all armed, all climbing) held and landed, `landed` in the outcome, exit 130.
    On main: no `interrupted` event (the closing table said interrupted)."""
    run = GcsRun(tmp_path / "run", "--speed-up", "0.25", tty=how == "ctrl_c")
    runs.append(run)
    _wait(run, _has_event(run, "takeoff_agent_3"), 200, "the last take-off command accepted")
    _signal(run, how)
    rc = run.wait(timeout=200)
    stop, outcome = _interrupted(run, rc, "SIGINT" if how == "ctrl_c" else "SIGTERM")
    assert stop["phase"] == "takeoff", stop
    assert rc == 130, run.text()
    assert outcome["landed"] == [0, 1, 2, 3] and not (outcome["lost"] or outcome["not_armed"]), outcome
    assert not [r for r in run.records() if r.get("type") == "step"]  # the mission never started
    kinds = [e["kind"] for e in run.events()]
    assert kinds.index("interrupted") < kinds.index("hold") < kinds.index("land") < kinds.index("landed"), kinds
    scan = tlog_scan(run.log / "mission.tlog")
    assert scan["landed"] == {1: 1, 2: 1, 3: 1, 4: 1}
    assert all(scan["commands"][(k, 21)] >= 1 for k in (1, 2, 3, 4)), scan["commands"]


@pytest.mark.timeout(300)
def test_sigterm_while_waiting_for_external_agents(tmp_path, runs):
    """`--external-agents` and no agent comes: SIGTERM while the run waits for them (before it listened
    to any vehicle): the `interrupted` event in phase agents, nothing armed, every agent `not armed`
    (not connected), exit 130. On main: no `interrupted` event, every agent `lost`, exit 1."""
    run = GcsRun(tmp_path / "run", "--speed-up", "1", "--external-agents")
    runs.append(run)
    _wait(run, _has_event(run, "zenoh_up"), 200, "the zenoh router")
    time.sleep(0.5)  # zenoh_up is the last event of the setup; the wait for the agents follows at once
    run.proc.send_signal(signal.SIGTERM)
    rc = run.wait(timeout=120)
    stop, outcome = _interrupted(run, rc, "SIGTERM")
    assert stop["phase"] == "agents", stop
    assert rc == 130, run.text()
    assert outcome["not_armed"] == [0, 1, 2, 3] and not outcome["lost"], outcome
    assert not [c for c in tlog_scan(run.log / "mission.tlog")["commands"] if c[1] in (400, 22)]


@pytest.mark.timeout(300)
def test_a_vehicle_silenced_during_takeoff_is_lost_within_the_link_timeout(tmp_path, runs):
    """System 2 goes silent at sim time 1.0 s, in the middle of the take-off (lockstep: 0.11-2.7 s):
    the run ends within the link timeout (3 s, run clock) with the reason "link lost" naming it, the
    others are landed, agent 1 is `lost`, exit 1. On main: 60 s (the take-off timeout) later, "did not
    reach their start altitude"."""
    run = GcsRun(tmp_path / "run", "--sim-arg=--silence 2@1.0")
    runs.append(run)
    rc = run.wait(timeout=240)
    out = run.text()
    assert rc == 1, out
    assert "Traceback" not in out and "start altitude" not in out, out
    errors = [e for e in run.events() if e["kind"] == "error"]
    assert len(errors) == 1 and "link lost" in errors[0]["message"] and "system 2" in errors[0]["message"], errors
    assert errors[0]["phase"] == "takeoff", errors[0]
    took = errors[0]["clock"] - 1.0  # run clock = the simulator's time in lockstep
    print(f"silenced at 1.0 s, lost at {errors[0]['clock']:.2f} s: {took:.2f} s")
    assert took <= 3.0 + 0.5, errors[0]  # link_timeout, plus the last heartbeat's period and a poll
    outcome = next(e for e in run.events() if e["kind"] == "outcome")
    assert outcome["lost"] == [1] and "link lost" in outcome["why"]["1"], outcome
    assert outcome["landed"] == [0, 2, 3], outcome
    assert "link lost" in out
    scan = tlog_scan(run.log / "mission.tlog")
    assert scan["landed"][1] == 1 and scan["landed"][3] == 1 and scan["landed"][4] == 1


def _tlog_truth(tlog: Path) -> dict:
    """Per system, from the tlog alone: ever armed, armed at its last HEARTBEAT, its last landed_state,
    take-off commands and disarm commands sent to it."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(tlog), dialect="common")
    ever, last_armed, landed = set(), {}, {}
    takeoff, disarm = Counter(), Counter()
    while (msg := mlog.recv_match()) is not None:
        kind = msg.get_type()
        if kind == "HEARTBEAT" and msg.get_srcComponent() == 1 and msg.get_srcSystem() != 255:
            armed = bool(msg.base_mode & 128)  # MAV_MODE_FLAG_SAFETY_ARMED
            last_armed[msg.get_srcSystem()] = armed
            if armed:
                ever.add(msg.get_srcSystem())
        elif kind == "EXTENDED_SYS_STATE":
            landed[msg.get_srcSystem()] = msg.landed_state
        elif kind == "COMMAND_LONG" and msg.command == 22:
            takeoff[msg.target_system] += 1
        elif kind == "COMMAND_LONG" and msg.command == 400 and msg.param1 == 0:
            disarm[msg.target_system] += 1
    return {"ever": ever, "last_armed": last_armed, "landed": landed, "takeoff": takeoff, "disarm": disarm}


@pytest.mark.timeout(300)
@pytest.mark.parametrize("after", ["sim_started", "connected", "arm", "takeoff_agent_1", "offboard", "mission_start"])
def test_sigint_at_any_phase_is_logged_and_lands_exactly_the_armed(tmp_path, runs, after):
    """SIGINT to the run's process group as soon as the log shows `after` (lockstep: the phase it lands
    in varies; the log says which): logged once, exit 130, and judged from the tlog alone, every vehicle
    that was ever armed is on the ground or disarmed at the end (released, i.e. disarmed, if no take-off
    was sent to it) and is `landed` in the outcome; every other one is `not_armed`."""
    run = GcsRun(tmp_path / "run")
    runs.append(run)
    _wait(run, _has_event(run, after), 200, f"the {after} event")
    os.killpg(run.proc.pid, signal.SIGINT)  # the run is its own session: only gcs run gets it
    rc = run.wait(timeout=150)
    stop, outcome = _interrupted(run, rc, "SIGINT")
    print(f"SIGINT after {after}: honoured during {stop['phase']}, exit {rc}, outcome {outcome['message']}")
    assert rc == 130, run.text()
    truth = _tlog_truth(run.log / "mission.tlog")
    armed = sorted(s - 1 for s in truth["ever"])  # agent k is system k + 1
    assert outcome["landed"] == armed, (outcome, truth)
    assert outcome["not_armed"] == sorted(set(range(4)) - set(armed)), (outcome, truth)
    assert not (outcome["lost"] or outcome["held"] or outcome["not_landed"]), outcome
    for s in truth["ever"]:
        assert not truth["last_armed"][s] or truth["landed"].get(s) == 1, (s, truth)
        if not truth["takeoff"][s]:
            assert truth["disarm"][s] >= 1 and not truth["last_armed"][s], (s, truth)  # released
    if stop["phase"] != "mission":
        assert not [r for r in run.records() if r.get("type") == "step"]


# --- the landing after a stop, on a real agent-sim (lockstep): which are released, landed, left alone, lost

def test_landing_releases_the_armed_on_the_ground_and_leaves_the_never_armed_alone(tmp_path):
    """The flight procedure on real links to a real agent-sim, stepped in lockstep, brought by hand to
    where a Ctrl-C can leave a team between arm and take-off: agent 0 armed and never sent off the ground;
    agent 1 armed and climbing; agent 2 never armed; agent 3 armed, climbing, then silenced past the link
    timeout. The stop's landing releases (disarms) 0 without hold or land, holds then lands 1, sends
    nothing to 2 and nothing to 3 (its link is dead: lost); the stop request stays. Judged from the tlog."""
    from gcs.mission import load_mission
    from gcs.run.clock import LockstepClock
    from gcs.run.events import RunEvents, StopRequest
    from gcs.run.flight import ARM, Flight
    from gcs.run.link import Links
    from gcs.run.settings import run_settings
    from gcs.run.tlog import TlogWriter
    from protocol.camera import LensRange
    from protocol.mavlink import MavCmd
    from tests.simtools.process import SimProcess

    m = load_mission(PAPER)
    s = run_settings(m)
    seen: list[str] = []
    events = RunEvents(say=seen.append)
    stop = StopRequest()
    with SimProcess(n=4, lockstep=True) as sim:
        clock = LockstepClock(sim.ctl)
        events.clock = clock
        tlog = TlogWriter(tmp_path / "landing.tlog", events)
        specs = [(a.id, s.sysids[k], f"udpin:127.0.0.1:{port}")
                 for k, (a, port) in enumerate(zip(m.agents, sim.ready["client_ports"], strict=True))]
        links = Links(specs, tlog=tlog, autopilot=s.autopilot_compid, camera=s.camera_compid,
                      lens=LensRange(m.limits.focal_min, m.limits.focal_max), origin=s.origin, events=events)
        try:
            flight = Flight(m, s, links, clock, events, stop)
            flight.connect()
            vs = links.vehicles
            flight._command([vs[0], vs[1], vs[3]], MavCmd.COMPONENT_ARM_DISARM, ARM, "arm")
            for v in (vs[1], vs[3]):
                flight._command([v], MavCmd.NAV_TAKEOFF, (0, 0, 0, math.nan, math.nan, math.nan,
                                                           s.origin.alt_m + 3.0), f"takeoff agent {v.agent_id}")
            assert flight._wait_until(lambda: all(v.world()[0][2] > 1.0 for v in (vs[1], vs[3])), 30.0)
            sim.ctl.fault(vs[3].sysid, "silence")
            flight._wait_until(lambda: False, s.link_timeout + 1.0, watch_links=False)
            before = tlog_scan(tmp_path / "landing.tlog")["commands"]
            stop.reason = "SIGINT"
            landing = flight.land()
        finally:
            links.close()
            tlog.close()
            events.close()
    assert stop.reason == "SIGINT"
    assert landing.released == [0] and sorted(landing.landed) == [0, 1], landing
    assert landing.lost == [3] and not landing.not_landed, landing
    sent = tlog_scan(tmp_path / "landing.tlog")["commands"] - before  # what the landing sent, per system
    by_system = {sysid: sorted(cmd for (t, cmd) in sent if t == sysid) for sysid in (1, 2, 3, 4)}
    assert by_system[1] == [400], sent  # released: MAV_CMD_COMPONENT_ARM_DISARM only
    assert by_system[2] == [21, 176], sent  # held (DO_SET_MODE), then landed (NAV_LAND)
    assert by_system[3] == [] and by_system[4] == [], sent  # never armed; link dead
    assert any("link lost" in line for line in seen), seen


@pytest.mark.timeout(300)
def test_a_second_ctrl_c_during_the_landing_is_logged_and_does_not_cut_it_short(tmp_path, runs):
    """Ctrl-C mid-mission, then another once the land command was accepted (real time: the descent takes
    seconds): both logged (`interrupted` in phase mission, then in phase landing, saying the landing went
    on), every vehicle on the ground, exit 130. On main the second one cut the landing's wait short: an
    `Interrupted` traceback, exit 1, no outcome (the README said a second Ctrl-C does not interrupt it)."""
    run = GcsRun(tmp_path / "run", "--speed-up", "1", tty=True)
    runs.append(run)
    run.wait_steps(10)
    run.ctrl_c()
    _wait(run, _has_event(run, "land"), 120, "the land command accepted")
    run.ctrl_c()
    rc = run.wait(timeout=150)
    out = run.text()
    assert rc == 130 and "Traceback" not in out, out
    stops = [e for e in run.events() if e["kind"] == "interrupted"]
    assert [e["phase"] for e in stops] == ["mission", "landing"], stops
    assert "landing went on" in stops[1]["message"], stops[1]
    outcome = next(e for e in run.events() if e["kind"] == "outcome")
    assert outcome["landed"] == [0, 1, 2, 3], outcome
    assert tlog_scan(run.log / "mission.tlog")["landed"] == {1: 1, 2: 1, 3: 1, 4: 1}
