"""gcs run under faults, each on a real agent-sim child: a vehicle lost mid-mission, a vehicle that never
answers, SIGTERM mid-mission. Outcomes checked in the mission log and independently in the tlog."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from gcs import read_log
from tests.simtools.gcsrun import PAPER, ROOT, _env, tlog_scan


def _gcs(*args: str) -> list[str]:
    return [sys.executable, "-m", "gcs.cli", *args]


def test_vehicle_lost_mid_mission(tmp_path):
    """System 2 goes silent at mission time 2 s: it is marked inactive after the link timeout, dropped from
    the others' graphs, no more setpoints go to it; the rest finish the mission and land."""
    log = tmp_path / "lost"
    proc = subprocess.run(_gcs("run", PAPER, "--sim", "--duration", "8", "--log", str(log), "--quiet",
                               "--sim-fault", "2:silence@2"), capture_output=True, text=True, timeout=180,
                          cwd=ROOT, env=_env())
    assert proc.returncode == 1, proc.stdout + proc.stderr  # the mission ran, but system 2 could not be landed
    run = read_log(log)
    assert run.t[-1] == np.float64(8.0)
    ev = [e for e in run.events if e["kind"] == "vehicle_lost"]
    assert len(ev) == 1 and ev[0]["agent"] == 1 and "HEARTBEAT" in ev[0]["message"]
    # Inactive from the step after the loss (link_timeout 3 s after the last heartbeat before t = 2 s).
    assert 4.0 <= ev[0]["t"] <= 5.2, ev[0]
    k_lost = int(np.argmax(~run.active[:, 1]))
    assert run.active[:k_lost].all() and not run.active[k_lost:, 1].any() and run.active[:, [0, 2, 3]].all()
    assert np.all(run.u[k_lost:, 1] == 0)  # no command for the lost agent
    # One name for a dead link at the end, in the log's events, the outcome and the closing table: lost.
    assert any(e["kind"] == "lost" and e["agent"] == 1 and "link lost" in e["message"] for e in run.events)
    outcome = next(e for e in run.events if e["kind"] == "outcome")
    assert outcome["lost"] == [1] and "link lost" in outcome["why"]["1"] and outcome["landed"] == [0, 2, 3]
    assert not outcome["not_landed"], outcome
    row = next(ln for ln in proc.stdout.splitlines() if "│ lost" in ln)
    assert "1 (link lost" in row, proc.stdout
    scan = tlog_scan(log / "mission.tlog")
    assert scan["landed"][1] == 1 and scan["landed"][3] == 1 and scan["landed"][4] == 1
    assert scan["commands"][(1, 21)] >= 1 and scan["commands"][(2, 21)] == 0  # land sent to the reachable only
    # Setpoints to system 2 stopped: at most the steps before the loss was detected (plus approach).
    assert scan["setpoints"][2] < scan["setpoints"][1] - 40


def test_vehicle_that_never_answers(tmp_path):
    """System 4 is gone from the start: a clear error naming it, nothing armed, nobody left flying."""
    log = tmp_path / "silent"
    mission = tmp_path / "m.toml"
    mission.write_text(Path(PAPER).read_text() + "\n[vehicles]\nconnect_timeout = 3.0\n")
    proc = subprocess.run(_gcs("run", str(mission), "--sim", "--log", str(log), "--quiet",
                               "--sim-arg=--remove 4@0"), capture_output=True, text=True, timeout=120, cwd=ROOT,
                          env=_env())
    assert proc.returncode == 1
    assert "agent 3 (system 4 on udpin:127.0.0.1:" in proc.stdout and "no HEARTBEAT within 3.0 s" in proc.stdout
    records = [json.loads(ln) for ln in (log / "mission.jsonl").read_text().splitlines()]
    errors = [r for r in records if r.get("kind") == "error"]
    assert len(errors) == 1 and "system 4" in errors[0]["message"]
    scan = tlog_scan(log / "mission.tlog")
    assert not [c for c in scan["commands"] if c[1] in (400, 22)]  # never armed, never took off
    assert set(scan["landed"].values()) == {1}  # everyone who answered is on the ground


def test_sigterm_mid_mission_lands_everyone(tmp_path):
    log = tmp_path / "term"
    proc = subprocess.Popen(_gcs("run", PAPER, "--sim", "--duration", "60", "--log", str(log), "--quiet"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=_env())
    try:
        jsonl = log / "mission.jsonl"
        end = time.monotonic() + 120
        while time.monotonic() < end:
            if jsonl.exists() and sum(1 for ln in jsonl.read_text().splitlines() if '"type":"step"' in ln) > 40:
                break
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, out + err
    run = read_log(log)
    kinds = [e["kind"] for e in run.events]
    assert "interrupted" in kinds and "hold" in kinds and "land" in kinds and "landed" in kinds
    assert kinds.index("interrupted") < kinds.index("hold") < kinds.index("land") < kinds.index("landed")
    assert 2.0 <= run.t[-1] < 30.0
    scan = tlog_scan(log / "mission.tlog")
    assert scan["landed"] == {1: 1, 2: 1, 3: 1, 4: 1}


def test_a_busy_zenoh_port_is_a_setup_failure_with_the_closing_table(tmp_path):
    # Something else already listens on the port the supervisor's router must take: nothing can start.
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        proc = subprocess.run(_gcs("run", PAPER, "--sim", "--zenoh-port", str(port), "--log", str(tmp_path / "run"),
                                   "--quiet"), capture_output=True, text=True, timeout=120, env=_env())
    out = proc.stdout + proc.stderr
    assert proc.returncode == 2, out
    assert "setup failed" in out and "Address already in use" in out and "Traceback" not in out, out
    # every agent in the closing table, with why: never armed (the run ended before connecting)
    assert "not armed" in out and "not connected" in out, out
    log = tmp_path / "run" / "mission.jsonl"
    kinds = [json.loads(line).get("kind") for line in log.read_text().splitlines()] if log.exists() else []
    assert "error" in kinds and "arm" not in kinds, kinds
