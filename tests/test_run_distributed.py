"""The same mission with four `gcs agent` processes on the supervisor's zenoh router: same result as the
in-process run within tolerance; a stalled controller stops its setpoints and the vehicle leaves OFFBOARD."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from gcs import read_log
from tests.simtools.ports import free_tcp_port

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "missions" / "paper.toml"


def _env() -> dict:
    return dict(os.environ, PYTHONUNBUFFERED="1", COLUMNS="200", MAVLINK20="1")


def _fly(tmp_path: Path, name: str, duration: float, mission: Path, stall: int | None = None):
    port = free_tcp_port()
    log = tmp_path / name
    sup = subprocess.Popen([sys.executable, "-m", "gcs.cli", "run", str(mission), "--sim", "--external-agents",
                            "--zenoh-port", str(port), "--duration", str(duration), "--log", str(log), "--quiet",
                            "--agents-timeout", "30"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           cwd=ROOT, env=_env())
    # The run's throw-away logins, written by the supervisor into its log directory (waited for).
    agents = [subprocess.Popen([sys.executable, "-m", "gcs.cli", "agent", str(mission), "--id", str(k), "--connect",
                                f"tcp/127.0.0.1:{port}", "--start-timeout", "30", "--credentials",
                                str(log / "zenoh-credentials")], stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True, cwd=ROOT, env=_env()) for k in range(4)]
    try:
        if stall is not None:
            jsonl = log / "mission.jsonl"
            end = time.monotonic() + 120
            while time.monotonic() < end:
                if jsonl.exists() and sum(1 for ln in jsonl.read_text().splitlines() if '"type":"step"' in ln) > 20:
                    break
                time.sleep(0.05)
            agents[stall].send_signal(signal.SIGSTOP)
        out, err = sup.communicate(timeout=240)
        if stall is not None:
            agents[stall].send_signal(signal.SIGCONT)
        codes = [a.wait(timeout=30) for a in agents]
    finally:
        for p in [sup, *agents]:
            if p.poll() is None:
                p.send_signal(signal.SIGCONT)
                p.kill()
                p.wait()
    return sup.returncode, out + err, codes, log


def test_four_agent_processes_match_the_in_process_run(tmp_path):
    rc, out, codes, log = _fly(tmp_path, "dist", 6.0, PAPER)
    assert rc == 0, out
    assert codes == [0, 0, 0, 0]  # each agent leaves when the supervisor's token goes away
    dist = read_log(log)
    rc2 = subprocess.run([sys.executable, "-m", "gcs.cli", "run", str(PAPER), "--sim", "--duration", "6", "--log",
                          str(tmp_path / "local"), "--quiet"], capture_output=True, text=True, timeout=180, cwd=ROOT,
                         env=_env()).returncode
    assert rc2 == 0
    local = read_log(tmp_path / "local")
    assert dist.t.size == local.t.size and dist.active.all()
    assert not dist.holes.any()
    assert abs(dist.H[-1] - local.H[-1]) <= 0.02 * local.H[-1], (dist.H[-1], local.H[-1])
    assert np.abs(dist.states[-1] - local.states[-1]).max() < 0.1
    kinds = [e["kind"] for e in dist.events]
    assert "agents_up" in kinds and "no_command" not in kinds and "landed" in kinds


def test_stalled_controller_stops_setpoints_and_vehicle_leaves_offboard(tmp_path):
    mission = tmp_path / "m.toml"
    mission.write_text(PAPER.read_text() + "\n[network]\nexchange_timeout = 0.1\n")
    rc, out, _, log = _fly(tmp_path, "stall", 6.0, mission, stall=2)
    run = read_log(log)
    lost = [e for e in run.events if e["kind"] == "vehicle_lost"]
    assert len(lost) == 1 and lost[0]["agent"] == 2 and "left OFFBOARD" in lost[0]["message"], run.events[-10:]
    assert any(e["kind"] == "no_command" and e["agent"] == 2 for e in run.events)
    # The vehicle's own failsafe (COM_OF_LOSS_T = 1 s) acted: it left OFFBOARD about 1 s after the stall.
    first_missing = min(e["t"] for e in run.events if e["kind"] == "no_command" and e["agent"] == 2)
    assert 0.8 <= lost[0]["t"] - first_missing <= 1.6
    assert run.active[:, [0, 1, 3]].all()
    # Everyone, the stalled agent's vehicle too, landed; but a vehicle left the mission, so the run says so.
    assert rc == 1, out
    assert "marked inactive" in out and "all landed" in out, out
