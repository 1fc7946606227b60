"""`gcs run` as a child process the way users start it: in its own session, on a fresh pseudo-terminal
that is its controlling terminal when asked (so that a Ctrl-C typed there is the terminal driver's
SIGINT to the foreground group, and typed lines reach its standard input), with its output kept, its
mission log and tlog read as they grow, and everything killed at the end."""

from __future__ import annotations

import fcntl
import json
import os
import re
import signal
import subprocess
import sys
import termios
import threading
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PAPER = str(ROOT / "missions" / "paper.toml")


def _env() -> dict:
    return dict(os.environ, PYTHONUNBUFFERED="1", COLUMNS="200", MAVLINK20="1")


def log_records(path: Path) -> list[dict]:
    """The lines of a mission log that may still be being written (the last, partial one left out)."""
    out = []
    if path.exists():
        for ln in path.read_text().splitlines():
            try:
                out.append(json.loads(ln))
            except json.JSONDecodeError:  # the line being written
                break
    return out


def alive(pid: int) -> bool:
    """The process exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            state = f.read().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    return state not in ("Z", "X")


def wait_gone(pid: int, timeout: float) -> float | None:
    """Seconds until pid is gone, None if it is still alive after timeout."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if not alive(pid):
            return time.monotonic() - t0
        time.sleep(0.02)
    return None


def _controlling_tty() -> None:  # in the child, after setsid: the pty on fd 0 becomes its terminal
    fcntl.ioctl(0, termios.TIOCSCTTY, 0)


class GcsRun:
    """`gcs run PAPER --sim ...` as a child process in its own session; with `tty=True` on a fresh
    pseudo-terminal that is its controlling terminal, the process being its foreground job."""

    def __init__(self, log: Path, *extra: str, tty: bool = False, duration: float = 60.0, mission: str = PAPER):
        self.log = log
        args = [sys.executable, "-m", "gcs.cli", "run", mission, "--sim", "--duration", str(duration), "--log",
                str(log), "--quiet", *extra]
        self.out = bytearray()
        self.master: int | None = None
        if tty:
            self.master, slave = os.openpty()
            self.proc = subprocess.Popen(args, stdin=slave, stdout=slave, stderr=slave, cwd=ROOT, env=_env(),
                                         start_new_session=True, preexec_fn=_controlling_tty)
            os.close(slave)
            self._reader = threading.Thread(target=self._read_pty, daemon=True)
        else:
            self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=ROOT,
                                         env=_env(), start_new_session=True)
            self._reader = threading.Thread(target=self._read_pipe, daemon=True)
        self._reader.start()

    def _read_pty(self) -> None:
        while True:
            try:
                data = os.read(self.master, 65536)
            except OSError:  # EIO: every holder of the slave side is gone
                return
            if not data:
                return
            self.out += data

    def _read_pipe(self) -> None:
        for data in iter(lambda: self.proc.stdout.read1(65536), b""):
            self.out += data

    def text(self) -> str:
        return self.out.decode(errors="replace")

    def records(self) -> list[dict]:
        return log_records(self.log / "mission.jsonl")

    def events(self) -> list[dict]:
        return [r for r in self.records() if r.get("type") == "event"]

    def wait_steps(self, n: int, timeout: float = 180.0) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if sum(1 for r in self.records() if r.get("type") == "step") >= n:
                return
            assert self.proc.poll() is None, f"gcs run ended early ({self.proc.returncode}):\n{self.text()}"
            time.sleep(0.1)
        raise AssertionError(f"fewer than {n} steps within {timeout} s:\n{self.text()}")

    def sim_pid(self) -> int:
        ev = next(e for e in self.events() if e["kind"] == "sim_started")
        return int(re.search(r"pid (\d+)", ev["message"]).group(1))

    def type(self, line: str) -> None:
        """A line typed into the terminal (its standard input), Enter included."""
        assert self.master is not None
        os.write(self.master, line.encode() + b"\n")

    def ctrl_c(self) -> None:
        """What a user's Ctrl-C does: the terminal driver sends SIGINT to the terminal's foreground group."""
        assert self.master is not None
        os.write(self.master, b"\x03")

    def wait(self, timeout: float) -> int:
        try:
            rc = self.proc.wait(timeout=timeout)
        finally:
            self.kill()
        self._reader.join(timeout=5)
        return rc

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
        if self.master is not None:
            try:
                os.close(self.master)
            except OSError:
                pass
            self.master = None


def tlog_landed(tlog: Path) -> dict[int, int]:
    """Each system's last EXTENDED_SYS_STATE landed_state in the tlog (1 = on the ground)."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(tlog), dialect="common")
    last: dict[int, int] = {}
    while (msg := mlog.recv_match(type="EXTENDED_SYS_STATE")) is not None:
        last[msg.get_srcSystem()] = msg.landed_state
    return last


def tlog_scan(tlog: Path) -> dict:
    """Independent reading of a tlog (it may end mid-record): per system, the last landed state, the
    commands sent to it ((target system, command) -> count), the setpoints sent to it, and the systems
    whose autopilot (component 1) sent a HEARTBEAT."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(tlog), dialect="common")
    landed: dict[int, int] = {}
    commands: Counter = Counter()
    setpoints: Counter = Counter()
    heartbeats: set[int] = set()
    while (msg := mlog.recv_match()) is not None:
        kind = msg.get_type()
        if kind == "EXTENDED_SYS_STATE":
            landed[msg.get_srcSystem()] = msg.landed_state
        elif kind == "COMMAND_LONG":
            commands[(msg.target_system, msg.command)] += 1
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            setpoints[msg.target_system] += 1
        elif kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
            heartbeats.add(msg.get_srcSystem())
    return {"landed": landed, "commands": commands, "setpoints": setpoints, "heartbeats": heartbeats}
