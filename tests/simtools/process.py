"""Start a real `agent-sim` process on free loopback ports, wait until it is ready, stop it cleanly."""

from __future__ import annotations

import json
import os
import secrets
import signal
import subprocess
import sys
import tempfile
import time

from protocol.simctl import TOKEN_ENV, SimControlClient

from .ports import free_tcp_port, free_udp_block, free_udp_ports


class SimProcess:
    """`with SimProcess(n=2, lockstep=True) as sim:` -> sim.ready (the ready line), sim.ctl (control client).

    Every port is picked free: client ports base..base+n-1 (`sim.base_port`), the control port, and
    optionally a zenoh port. stderr goes to a file (`sim.log()`), so warnings can be asserted on. With
    `watch` (the default) the simulator dies with the test process (`--watch-fd`), so a killed test run
    leaves no simulator behind.

    The control port always has a token (`sim.token`, given to the child in its environment; `sim.ctl` sends
    it). `signing_key`: the vehicles' MAVLink 2 key (32 bytes), given through an inherited pipe; `usb`: each
    vehicle also gets a USB link (`sim.ready["usb_ports"]`), where SETUP_SIGNING is taken.
    """

    def __init__(self, n: int = 1, *, lockstep: bool = False, speed_up: float | None = None,
                 zenoh: bool = False,
                 mission: str | None = None, extra: list[str] | None = None, base_port: int | None = None,
                 gcs: bool = False, pass_fds: tuple[int, ...] = (), watch: bool = True,
                 signing_key: bytes | None = None, usb: bool = False):
        self.n = n
        self.token = secrets.token_hex(16)
        self.signing_key = signing_key
        self._watch_r, self._watch_w = os.pipe() if watch else (-1, -1)
        self.pass_fds = tuple(pass_fds) + ((self._watch_r,) if watch else ())
        self.base_port = base_port or free_udp_block(n)
        self.control_port, self.gcs_port = free_udp_ports(2)
        self.zenoh_port = free_tcp_port() if zenoh else 0
        args = [sys.executable, "-m", "agent_sim", "--base-port", str(self.base_port),
                "--gcs-port", str(self.gcs_port if gcs else 0), "--control-port", str(self.control_port),
                "--zenoh-port", str(self.zenoh_port)]
        args += ["--mission", mission] if mission else ["--vehicles", str(n)]
        if lockstep:
            args.append("--lockstep")
        if speed_up:
            args += ["--speed-up", str(speed_up)]
        self._key_r = -1
        if signing_key is not None:
            self._key_r, key_w = os.pipe()
            os.write(key_w, signing_key.hex().encode() + b"\n")
            os.close(key_w)
            self.pass_fds += (self._key_r,)
            args += ["--signing-key-fd", str(self._key_r)]
        if usb:
            args += ["--usb-base-port", str(free_udp_block(n))]
        self.args = args + (["--watch-fd", str(self._watch_r)] if watch else []) + (extra or [])
        self._err = tempfile.NamedTemporaryFile("w+", prefix="agent-sim-", suffix=".log", delete=False)
        self.proc: subprocess.Popen | None = None
        self.ready: dict = {}
        self.ctl: SimControlClient | None = None
        self.returncode: int | None = None

    def __enter__(self) -> SimProcess:
        env = dict(os.environ, PYTHONUNBUFFERED="1", **{TOKEN_ENV: self.token})
        try:
            self.proc = subprocess.Popen(self.args, stdout=subprocess.PIPE, stderr=self._err, text=True, env=env,
                                         pass_fds=self.pass_fds)
        finally:
            for attr in ("_watch_r", "_key_r"):
                if getattr(self, attr) >= 0:
                    os.close(getattr(self, attr))
                    setattr(self, attr, -1)
        deadline = time.monotonic() + 20.0
        line = ""
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if line.startswith("agent-sim ready "):
                self.ready = json.loads(line[len("agent-sim ready "):])
                break
            if not line and self.proc.poll() is not None:
                break
        if not self.ready:
            self.stop()
            raise RuntimeError(f"agent-sim did not start: {line!r}\n{self.log()}")
        self.ctl = SimControlClient(self.control_port, timeout=10.0, token=self.token)
        return self

    def log(self) -> str:
        self._err.flush()
        with open(self._err.name) as f:
            return f.read()

    def stop(self, sig: int = signal.SIGTERM) -> int:
        if self.proc is None:
            return -1
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.returncode = self.proc.returncode
        if self._watch_w >= 0:
            os.close(self._watch_w)
            self._watch_w = -1
        if self.ctl:
            self.ctl.close()
        if self.proc.stdout:
            self.proc.stdout.close()
        return self.returncode

    def __exit__(self, *exc: object) -> None:
        self.stop()
        self._err.close()
        os.unlink(self._err.name)
