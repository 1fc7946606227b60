"""`gcs run --sim`: the built-in simulator (`agent-sim`) as a child process on free loopback ports.

The child gets a minimal mission file with the keys it reads (written into the log directory as
`sim-mission.toml`), `--base-port` on a free block of UDP ports (vehicle k sends to base + k), the
ground-station port (`--gcs-port`, 14550 by default, as PX4 SITL: QGroundControl or MAVProxy there watch
the flight; 0: none), a control port, and `--lockstep` (the supervisor steps it: fast and repeatable)
or `--speed-up K`. Its stderr goes to `agent-sim.log` in the log directory. `stop()` sends SIGTERM
and waits; the process is killed if it does not exit within 10 s.

Lifecycle:
- The child runs in its own session (`start_new_session`): a terminal's Ctrl-C (SIGINT to the terminal's
  foreground process group) reaches the supervisor only, which lands the team on the still running
  simulator and then stops it.
- It dies with its parent, whatever kills the parent: it inherits the read end of a pipe whose only write
  end the supervisor holds (`--watch-fd`): at EOF, which the kernel gives when the supervisor exits for any
  reason, SIGKILL included, agent-sim stops cleanly; on Linux it also asks for SIGTERM at its parent's
  death (PR_SET_PDEATHSIG). The parent-death signal follows the thread that started the child: start it
  from the thread that runs the whole flight (the main thread in `gcs run`).
- `check()` tells at once whether it is still there: it raises `SimulatorDied` (and logs a `simulator`
  event) once the process has exited; the run's clock calls it in every wait.

Secrets, never on the command line (`ps` shows it to every user) nor in a file:
- the control token: a random one per run (or the supervisor's own `AGENT_SIM_CONTROL_TOKEN`, so that a
  harness that starts `gcs run --sim` may read the simulator's truth too) in the child's environment; the
  child then answers only control requests that carry it (`control_client()` does);
- the signing keys (`signing_keys`, one per agent: the mission's, or a throw-away key for the run): hex,
  one per line, written into a pipe the child inherits (`--signing-key-fd`) and reads to EOF at start.
"""

from __future__ import annotations

import json
import os
import secrets
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

from gcs.log import claim_log_dir, open_log_file
from gcs.mission import Mission
from protocol.mavlink import DEFAULT_GCS_PORT
from protocol.ports import free_port, free_udp_block
from protocol.simctl import TOKEN_ENV, SimControlClient

from .link import LinkError


class SimulatorDied(LinkError):
    """The simulator child exited (or stopped answering) during the run: its vehicles are gone with it."""


def exit_description(rc: int) -> str:
    """A Popen return code in words: 'killed by SIGKILL', 'exited with status 2'."""
    if rc < 0:
        try:
            return f"killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"killed by signal {-rc}"
    return f"exited with status {rc}"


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
                 extra_args: list[str] | None = None, events=None, signing_keys: list[bytes] | None = None,
                 gcs_port: int = DEFAULT_GCS_PORT):
        """events: the run's event sink (kind, message, **extra), told once if the child dies; signing_keys:
        the vehicles' MAVLink 2 keys (one per agent), None: the child runs unsigned; gcs_port: every vehicle
        also sends to 127.0.0.1:gcs_port, where a ground station (QGroundControl, MAVProxy) listens, as PX4
        SITL does (0: not)."""
        self.mission = mission
        self.events = events
        self.dead: str | None = None  # how the child ended, once check() has seen it gone
        self._watch_w: int | None = None
        self.directory = Path(directory)
        self.lockstep = lockstep
        self.speed_up = speed_up
        self.extra_args = list(extra_args or [])
        self.gcs_port = int(gcs_port)
        self.proc: subprocess.Popen | None = None
        self.ready: dict = {}
        self.base_port = 0
        self.control_port = 0
        self.control_token = os.environ.get(TOKEN_ENV) or secrets.token_hex(16)
        self._signing_keys = list(signing_keys) if signing_keys is not None else None

    def __repr__(self) -> str:  # never the token or the keys
        return f"SimChild(pid={self.proc.pid if self.proc else None}, signed={self._signing_keys is not None})"

    def control_client(self, timeout: float = 10.0) -> SimControlClient:
        """A client of the child's control port, with its token."""
        return SimControlClient(self.control_port, timeout=timeout, token=self.control_token)

    def start(self, timeout: float = 30.0) -> dict:
        claim_log_dir(self.directory)
        path = self.directory / "sim-mission.toml"
        with open_log_file(path) as fh:  # never through a symbolic link
            fh.write(sim_mission_text(self.mission))
        self.base_port = free_udp_block(self.mission.n)
        self.control_port = free_port()
        args = [sys.executable, "-m", "agent_sim", "--mission", str(path), "--base-port", str(self.base_port),
                "--gcs-port", str(self.gcs_port), "--control-port", str(self.control_port), "--log-level", "WARNING"]
        if self.lockstep:
            args.append("--lockstep")
        elif self.speed_up:
            args += ["--speed-up", str(self.speed_up)]
        # The watch pipe: the child gets the read end; the write end stays here only (not inheritable), so
        # the child sees EOF exactly when this process is gone.
        watch_r, self._watch_w = os.pipe()
        args += ["--watch-fd", str(watch_r)]
        fds = [watch_r]
        if self._signing_keys is not None:
            # The keys through a pipe the child inherits: written in full and closed here first (a few hundred
            # bytes fit in any pipe buffer), so the child reads them to EOF.
            key_r, key_w = os.pipe()
            fds.append(key_r)
            lines = self._signing_keys[:1] if len(set(self._signing_keys)) == 1 else self._signing_keys
            try:
                os.write(key_w, "".join(k.hex() + "\n" for k in lines).encode("ascii"))
            finally:
                os.close(key_w)
            args += ["--signing-key-fd", str(key_r)]
        args += self.extra_args
        self._err = open_log_file(self.directory / "agent-sim.log")
        env = dict(os.environ, PYTHONUNBUFFERED="1", **{TOKEN_ENV: self.control_token})
        try:
            self.proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=self._err,
                                         text=True, env=env, pass_fds=tuple(fds), start_new_session=True)
        finally:
            for fd in fds:
                os.close(fd)
        end = time.monotonic() + timeout
        buf = ""
        out = self.proc.stdout
        assert out is not None
        while time.monotonic() < end and not self.ready:
            r, _, _ = select.select([out], [], [], 0.2)
            if r:
                line = out.readline()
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

    def check(self, grace: float = 0.0) -> None:
        """Raise SimulatorDied if the child has exited (waiting up to `grace` s for it to finish exiting);
        the first time, log a `simulator` event saying how it ended."""
        if self.dead is not None:
            raise SimulatorDied(self.dead)
        if self.proc is None:
            return
        rc: int | None
        if grace > 0:
            try:
                rc = self.proc.wait(timeout=grace)
            except subprocess.TimeoutExpired:
                return
        else:
            rc = self.proc.poll()
        if rc is None:
            return
        self.dead = f"the simulator (agent-sim pid {self.proc.pid}) {exit_description(rc)}"
        if self.events is not None:
            self.events("simulator", f"{self.dead}: its vehicles are gone with it; nothing left to land",
                        pid=self.proc.pid, returncode=rc)
        raise SimulatorDied(self.dead)

    def links(self) -> list[str]:
        return [f"udpin:127.0.0.1:{self.base_port + k}" for k in range(self.mission.n)]

    def _close_watch(self) -> None:
        if self._watch_w is not None:
            os.close(self._watch_w)
            self._watch_w = None

    def stop(self) -> int | None:
        if self.proc is None:
            self._close_watch()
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
        self._close_watch()  # the child has exited by now: nobody reads it
        self._err.close()
        return self.proc.returncode
