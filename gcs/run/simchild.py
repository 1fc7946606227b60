"""`gcs run --sim`: the built-in simulator (`agent-sim`) as a child process on free loopback ports.

The child gets a minimal mission file with the keys it reads (written into the log directory as
`sim-mission.toml`), `--base-port` on a free block of UDP ports (vehicle k sends to base + k), no
ground-station port, a control port, and `--lockstep` (the supervisor steps it: fast and repeatable)
or `--speed-up K`. Its stderr goes to `agent-sim.log` in the log directory. `stop()` sends SIGTERM
and waits; the process is killed if it does not exit within 10 s.
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

from gcs.mission import Mission
from protocol.ports import free_port, free_udp_block


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return json.dumps(v)
    return "[" + ", ".join(_toml_value(x) for x in v) + "]"


def sim_mission_text(m: Mission) -> str:
    """The keys agent-sim reads, as TOML (no mavlink keys: the child's ports are picked here)."""
    lines = ["# written by gcs run --sim for its agent-sim child", "[mission]", f"name = {_toml_value(m.name)}",
             "[sensing]", f"r = {_toml_value(m.sensing.r)}", "[limits]"]
    for k in ("speed", "climb", "zoom_rate", "focal_min", "focal_max"):
        lines.append(f"{k} = {_toml_value(getattr(m.limits, k))}")
    for a in m.agents:
        lines += ["[[agents]]", f"id = {a.id}", f"position = {_toml_value(list(a.position))}",
                  f"focal_length = {_toml_value(a.focal_length)}"]
    return "\n".join(lines) + "\n"


class SimChild:
    """The simulator child of one run. `start()` returns the ready line (dict)."""

    def __init__(self, mission: Mission, directory: Path, *, lockstep: bool = True, speed_up: float | None = None,
                 extra_args: list[str] | None = None):
        self.mission = mission
        self.directory = Path(directory)
        self.lockstep = lockstep
        self.speed_up = speed_up
        self.extra_args = list(extra_args or [])
        self.proc: subprocess.Popen | None = None
        self.ready: dict = {}
        self.base_port = 0
        self.control_port = 0

    def start(self, timeout: float = 30.0) -> dict:
        self.directory.mkdir(parents=True, exist_ok=True)
        path = self.directory / "sim-mission.toml"
        path.write_text(sim_mission_text(self.mission), encoding="utf-8")
        self.base_port = free_udp_block(self.mission.n)
        self.control_port = free_port()
        args = [sys.executable, "-m", "agent_sim", "--mission", str(path), "--base-port", str(self.base_port),
                "--gcs-port", "0", "--control-port", str(self.control_port), "--log-level", "WARNING"]
        if self.lockstep:
            args.append("--lockstep")
        elif self.speed_up:
            args += ["--speed-up", str(self.speed_up)]
        args += self.extra_args
        self._err = (self.directory / "agent-sim.log").open("w", encoding="utf-8")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=self._err, text=True, env=env)
        end = time.monotonic() + timeout
        buf = ""
        while time.monotonic() < end and not self.ready:
            r, _, _ = select.select([self.proc.stdout], [], [], 0.2)
            if r:
                line = self.proc.stdout.readline()
                if line.startswith("agent-sim ready "):
                    self.ready = json.loads(line[len("agent-sim ready "):])
                    break
                buf += line
                if not line and self.proc.poll() is not None:
                    break
            elif self.proc.poll() is not None:
                break
        if not self.ready:
            self.stop()
            log = (self.directory / "agent-sim.log").read_text(encoding="utf-8", errors="replace")
            raise RuntimeError(f"agent-sim did not start (exit {self.proc.returncode}): {buf.strip()} {log[-2000:]}")
        return self.ready

    def links(self) -> list[str]:
        return [f"udpin:127.0.0.1:{self.base_port + k}" for k in range(self.mission.n)]

    def stop(self) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.proc.stdout:
            self.proc.stdout.close()
        self._err.close()
        return self.proc.returncode
