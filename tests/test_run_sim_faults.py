"""`gcs run --sim --sim-fault` with the simulator's realistic faults (protocol.simfaults' grammar), on a real
agent-sim child: the faults reach the simulator at their mission times, and a bad one is refused before
anything starts."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from tests.simtools.gcsrun import PAPER, ROOT, _env


def _gcs(*args: str) -> list[str]:
    return [sys.executable, "-m", "gcs.cli", *args]


def test_bad_sim_fault_is_refused_with_the_reason(tmp_path):
    for bad, why in [("2:loss=200%@1", "loss='200%': must be within 0..100 %"),
                     ("9:loss=10%@1", "no vehicle with system id 9"), ("all:remove@1", "not all"),
                     ("2:gale=3@1", "unknown fault setting 'gale'")]:
        proc = subprocess.run(_gcs("run", PAPER, "--sim", "--log", str(tmp_path / "x"), "--quiet", "--sim-fault", bad),
                              capture_output=True, text=True, timeout=60, cwd=ROOT, env=_env())
        assert proc.returncode == 2 and why in proc.stdout + proc.stderr, (bad, proc.stdout, proc.stderr)
        assert "Traceback" not in proc.stdout + proc.stderr
        assert not (tmp_path / "x").exists()


def test_sim_faults_reach_the_simulator_at_mission_time(tmp_path):
    """Loss, latency and jitter, noise, wind with gusts and a draining battery, on every vehicle or one, through
    --sim-fault, and the seed through --sim-arg: each scheduled (sim_fault events) and applied by agent-sim
    (its log) at its mission time."""
    log = tmp_path / "faulted"
    faults = ["all:loss=5%,latency=0.05,jitter=0.01,noise=0.02@0", "all:wind=1,gust=0.5@1",
              "3:battery=50%,drain=10@2"]
    args = ["run", PAPER, "--sim", "--duration", "6", "--log", str(log), "--quiet", "--sim-arg=--fault-seed 3"]
    for f in faults:
        args += ["--sim-fault", f]
    proc = subprocess.run(_gcs(*args), capture_output=True, text=True, timeout=240, cwd=ROOT, env=_env())
    out = proc.stdout + proc.stderr
    assert proc.returncode in (0, 1) and "Traceback" not in out, out
    events = [json.loads(ln) for ln in (log / "mission.jsonl").read_text().splitlines()[1:]]
    scheduled = [e for e in events if e.get("kind") == "sim_fault"]
    assert [(e["sysid"], e["at"]) for e in scheduled] == [(0, 0.0), (0, 1.0), (3, 2.0)]
    assert scheduled[0]["fault"] == "loss=0.05,latency=0.05,jitter=0.01,noise=0.02"
    sim_log = (log / "agent-sim.log").read_text()
    assert sim_log.count("every vehicle loss=0.05, latency=0.05, jitter=0.01, noise=0.02") == 1
    assert "every vehicle wind=1.0, gust=0.5" in sim_log and "vehicle 3 battery=0.5, drain=10.0" in sim_log


def test_battery_failsafe_of_its_own_in_a_gcs_run(tmp_path):
    """System 2 at 10 % from mission time 1 s, draining 1 %/s, with COM_LOW_BAT_ACT 3 (--sim-arg --param):
    below BAT_CRIT_THR 0.07 three seconds later it takes Return by itself (PX4's commander), and the
    supervisor sees it leave OFFBOARD at mission time 4 s (within a control step, 0.05 s); below
    BAT_EMERGEN_THR 0.05 two seconds after that it lands. The tlog (read independently) has its texts and
    modes in that order; no other vehicle returns."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    from protocol.px4 import Px4Mode

    log = tmp_path / "battery"
    proc = subprocess.run(_gcs("run", PAPER, "--sim", "--duration", "10", "--log", str(log), "--quiet",
                               "--sim-fault", "2:battery=10%,drain=60@1", "--sim-arg=--param COM_LOW_BAT_ACT=3"),
                          capture_output=True, text=True, timeout=240, cwd=ROOT, env=_env())
    out = proc.stdout + proc.stderr
    assert proc.returncode == 1 and "Traceback" not in out, out  # an agent went inactive; all landed
    events = [json.loads(ln) for ln in (log / "mission.jsonl").read_text().splitlines()[1:]]
    left = [e for e in events if e.get("kind") == "vehicle_lost"]
    assert len(left) == 1 and left[0]["agent"] == 1 and "AUTO.RTL" in left[0]["message"], left
    assert 4.0 - 1e-9 <= left[0]["t"] <= 4.05 + 1e-9
    seq = []
    mlog = mavutil.mavlink_connection(str(log / "mission.tlog"), dialect="common")
    while (msg := mlog.recv_match(type=["STATUSTEXT", "HEARTBEAT"])) is not None:
        if msg.get_srcComponent() != 1 or msg.get_srcSystem() > 4:
            continue
        if msg.get_type() == "STATUSTEXT" and "battery level" in msg.text:
            seq.append((msg.get_srcSystem(), msg.text.split(":")[0]))
        elif msg.get_type() == "HEARTBEAT" and msg.base_mode & 1:
            mode = Px4Mode.from_custom_mode(msg.custom_mode)
            if mode in (Px4Mode.AUTO_RTL, Px4Mode.AUTO_LAND) and (msg.get_srcSystem(), mode) not in seq:
                seq.append((msg.get_srcSystem(), mode))
    mine = [x for x in seq if x[0] == 2]
    assert mine[:5] == [(2, "Low battery level"), (2, "Critical battery level"), (2, Px4Mode.AUTO_RTL),
                        (2, "Emergency battery level"), (2, Px4Mode.AUTO_LAND)], mine
    assert not any(s != 2 and mode is Px4Mode.AUTO_RTL for s, mode in seq)
