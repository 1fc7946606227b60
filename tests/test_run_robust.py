"""The robust margin in closed loop, on real processes: `gcs run --sim` (lockstep) with agent-sim's position
noise or latency on every vehicle, the mission declaring that bound ([cbf] state_error), judged from the simulator's
ground truth (its control port's `truth` op, polled while the run flies) and from the run's own log.

The paper's start allows a state_error up to 0.047 m (tests/test_core_robust.py); this mission is the paper's
with focal length 3.8 mm at the start (fields of view 3.16 m in radius, up to 0.086 m), so that it can declare
0.05 m, agent-sim's noise standard deviation here (docs/design.md, "Bounded state error", on what the bound
of a Gaussian noise means).
"""

from __future__ import annotations

import os
import secrets
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from gcs.core.barrier import shared_barrier
from gcs.core.neighbours import regular_triangles
from gcs.core.sensing import fov_radius
from gcs.mission import load_mission
from protocol.simctl import SimControlClient
from tests.simtools.gcsrun import log_records

ROOT = Path(__file__).resolve().parents[1]
NOISE = 0.05  # [m] agent-sim's noise per axis, and the declared state_error
DURATION = 8.0  # [s] mission time


def _mission(tmp_path: Path, state_error: float, focal: float = 3.8) -> Path:
    text = (ROOT / "missions" / "paper.toml").read_text()
    text = text.replace("focal_length = 4.0", f"focal_length = {focal}")
    text = text.replace("limits_gain = 1.0", f"limits_gain = 1.0\nstate_error = {state_error}", 1)
    path = tmp_path / "robust.toml"
    path.write_text(text)
    return path


def _fly(mission: Path, log: Path, fault: str = f"all:noise={NOISE}@0", duration: float = DURATION
         ) -> tuple[int, str, list[dict]]:
    """`gcs run --sim` with a fault on every vehicle; the simulator's truth polled while it flies."""
    token = secrets.token_hex(16)
    env = dict(os.environ, PYTHONUNBUFFERED="1", AGENT_SIM_CONTROL_TOKEN=token)
    cmd = [sys.executable, "-m", "gcs.cli", "run", str(mission), "--sim", "--duration", str(duration), "--log",
           str(log), "--quiet", "--sim-fault", fault]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT, env=env)
    samples: list[dict] = []
    stop = threading.Event()

    def poll(port: int) -> None:
        client = SimControlClient(port, timeout=2.0, token=token)
        try:
            while not stop.is_set():
                try:
                    samples.append(client.truth())
                except Exception:  # the simulator gone at the end
                    pass
                time.sleep(0.005)
        finally:
            client.close()

    thread = None
    try:
        end = time.monotonic() + 180
        while thread is None and proc.poll() is None and time.monotonic() < end:
            started = [r for r in log_records(log / "mission.jsonl") if r.get("kind") == "sim_started"]
            if started:
                thread = threading.Thread(target=poll, args=(started[0]["ready"]["control_port"],), daemon=True)
                thread.start()
            time.sleep(0.01)
        out = proc.communicate(timeout=240)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        stop.set()
        if thread is not None:
            thread.join(timeout=5)
    return proc.returncode, out, samples


def _mission_window(recs: list[dict]) -> tuple[float, float]:
    """The simulator times [s] of the mission phase: the run clock of its start plus the simulator's time
    at the run clock's 0 (lockstep), to the mission's end."""
    ev = [r for r in recs if r.get("type") == "event"]
    base = next(e["sim_t"] for e in ev if e["kind"] == "tlog_clock")
    on = next(e["clock"] for e in ev if e["kind"] == "phase" and e["phase"] == "mission") + base
    end = next(e["t"] for e in ev if e["kind"] == "mission_end")
    return on + 0.05, on + end


def _true_h(mission: Path, recs: list[dict], samples: list[dict]) -> list[float]:
    """Per truth sample in the mission phase, the least h_ijk over the filled regular triangles of the true
    states (positions and focal lengths of the simulator)."""
    m = load_mission(mission)
    r, M = m.sensing.r, m.cbf.M
    on, off = _mission_window(recs)
    out = []
    for s in samples:
        if not on <= s["t"] <= off:
            continue
        p = np.array([[*v["position"], v["focal_length"]] for v in s["vehicles"]])
        least = None
        for a, b, c in regular_triangles(p[:, :2], fov_radius(p[:, 2], p[:, 3], r), np.array(m.ids)):
            if shared_barrier(p[a], p[b], p[c], r, M).power < 0:
                for x, y, z in ((a, b, c), (b, a, c), (c, a, b)):
                    h = shared_barrier(p[x], p[y], p[z], r, M).h
                    least = h if least is None else min(least, h)
        if least is not None:
            out.append(least)
    return out


def test_noise_within_the_declared_bound_keeps_the_true_barrier(tmp_path):
    """With the margin of state_error = 0.05 m, the true h_ijk (the simulator's states) stays positive,
    and so does the h the run computes from the noisy estimates (the margin keeps the estimate's barrier
    above it). Without the margin the same flight's estimated h falls to -0.16 m^2 (20 s; the true h stayed
    at +0.08 there: docs/design.md)."""
    mission = _mission(tmp_path, NOISE)
    rc, out, samples = _fly(mission, tmp_path / "log")
    assert rc == 0, out
    recs = log_records(tmp_path / "log" / "mission.jsonl")
    steps = [r for r in recs if r.get("type") == "step"]
    assert len(steps) == round(DURATION / 0.05) + 1
    true_h = _true_h(mission, recs, samples)
    assert len(true_h) >= 50, len(true_h)  # the poller saw the flight
    assert min(true_h) >= 0.0, min(true_h)
    reported = [s["h_min"] for s in steps if s["h_min"] is not None]
    assert min(reported) >= 0.0, min(reported)
    assert all(s["holes"] == 0 for s in steps)


def test_latency_as_a_state_error_keeps_the_true_barrier(tmp_path):
    """Latency L is a state error of at most speed * L (docs/design.md): 0.1 s at the 1 m/s speed limit,
    declared as state_error = 0.1 m (a start at focal length 3.7 mm, which allows 0.103 m). The true h_ijk
    stays positive (+1.0 m^2 here); without the margin the same 14 s flight's true h fell to -0.032 m^2
    (-0.058 over 20 s), below the issue's -0.01."""
    mission = _mission(tmp_path, 0.1, focal=3.7)
    rc, out, samples = _fly(mission, tmp_path / "log", "all:latency=0.1@0", duration=14.0)
    assert rc == 0, out
    recs = log_records(tmp_path / "log" / "mission.jsonl")
    true_h = _true_h(mission, recs, samples)
    assert len(true_h) >= 50, len(true_h)
    assert min(true_h) >= 0.0, min(true_h)
    assert all(s["holes"] == 0 for s in recs if s.get("type") == "step")
