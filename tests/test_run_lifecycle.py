"""`gcs run --sim` and its simulator child as processes: Ctrl-C typed in a real terminal (a pseudo-terminal
whose foreground process group gets the SIGINT, as a user's Ctrl-C does), SIGKILL of the supervisor (no
orphan may survive it), SIGKILL of the simulator (the run ends at once, exit 1, closing table), and the
supervisor's GCS heartbeat (agent-sim, as PX4, refuses to arm without one). Real processes, real sockets;
the outcomes are read from the mission log, the tlog and /proc."""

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
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAPER = str(ROOT / "missions" / "paper.toml")
CLOCKS = {"lockstep": [], "realtime": ["--speed-up", "1"]}


def _env() -> dict:
    return dict(os.environ, PYTHONUNBUFFERED="1", COLUMNS="200", MAVLINK20="1")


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

    def __init__(self, log: Path, *extra: str, tty: bool = False, duration: float = 60.0):
        self.log = log
        args = [sys.executable, "-m", "gcs.cli", "run", PAPER, "--sim", "--duration", str(duration), "--log",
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
        path = self.log / "mission.jsonl"
        out = []
        if path.exists():
            for ln in path.read_text().splitlines():
                try:
                    out.append(json.loads(ln))
                except json.JSONDecodeError:  # the line being written
                    pass
        return out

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


@pytest.fixture
def cleanup():
    """Kill whatever a failed test leaves: the runs and every simulator pid they reported."""
    runs: list[GcsRun] = []
    pids: list[int] = []
    yield runs, pids
    for r in runs:
        r.kill()
    for pid in pids:
        if alive(pid):
            os.kill(pid, signal.SIGKILL)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("clock", list(CLOCKS))
def test_ctrl_c_in_a_terminal_lands_the_team(tmp_path, cleanup, clock):
    run = GcsRun(tmp_path / "run", *CLOCKS[clock], tty=True)
    cleanup[0].append(run)
    run.wait_steps(20)
    pid = run.sim_pid()
    cleanup[1].append(pid)
    t0 = time.monotonic()
    run.ctrl_c()
    rc = run.wait(timeout=150)
    took = time.monotonic() - t0
    out = run.text()
    print(f"{clock}: Ctrl-C -> exit {rc} after {took:.1f} s")
    assert rc == 130, out
    assert "Traceback" not in out, out
    assert "interrupted" in out  # the closing table's title
    kinds = [e["kind"] for e in run.events()]
    assert "interrupted" in kinds and "landed" in kinds, kinds
    assert kinds.index("interrupted") < kinds.index("hold") < kinds.index("land") < kinds.index("landed")
    assert "land_error" not in kinds and "land_timeout" not in kinds, kinds
    assert tlog_landed(run.log / "mission.tlog") == {1: 1, 2: 1, 3: 1, 4: 1}  # every vehicle on the ground
    assert "sim_stopped" in kinds
    assert wait_gone(pid, 5.0) is not None, "the simulator child survived the run"
    log = (run.log / "agent-sim.log").read_text()
    assert "Traceback" not in log, log


@pytest.mark.timeout(300)
@pytest.mark.parametrize("clock", list(CLOCKS))
def test_sigkill_of_gcs_leaves_no_orphan(tmp_path, cleanup, clock):
    run = GcsRun(tmp_path / "run", *CLOCKS[clock])
    cleanup[0].append(run)
    run.wait_steps(20)
    pid = run.sim_pid()
    cleanup[1].append(pid)
    assert alive(pid)
    os.kill(run.proc.pid, signal.SIGKILL)  # the supervisor only, not its process group
    run.proc.wait()
    took = wait_gone(pid, 10.0)
    print(f"{clock}: simulator gone {took} s after SIGKILL of gcs run")
    assert took is not None, f"agent-sim {pid} still alive 10 s after gcs run was killed"  # a deadline
    log = (run.log / "agent-sim.log").read_text()
    assert "Traceback" not in log, log


@pytest.mark.timeout(300)
@pytest.mark.parametrize("clock", list(CLOCKS))
def test_sigkill_of_the_simulator_ends_the_run(tmp_path, cleanup, clock):
    run = GcsRun(tmp_path / "run", *CLOCKS[clock])
    cleanup[0].append(run)
    run.wait_steps(20)
    pid = run.sim_pid()
    cleanup[1].append(pid)
    t0 = time.monotonic()
    os.kill(pid, signal.SIGKILL)
    rc = run.wait(timeout=30)  # a deadline, not a speed claim: before, a dead simulator took 60 s to notice
    took = time.monotonic() - t0
    out = run.text()
    print(f"{clock}: gcs run exited {rc} {took:.1f} s after SIGKILL of the simulator")
    assert rc == 1, out
    assert "Traceback" not in out, out
    assert "simulator" in out and "not landed" in out, out  # the closing table
    ev = [e for e in run.events() if e["kind"] == "simulator"]
    assert len(ev) == 1 and f"pid {pid}" in ev[0]["message"] and "SIGKILL" in ev[0]["message"], ev
    kinds = [e["kind"] for e in run.events()]
    assert "hold" not in kinds and "land_timeout" not in kinds, kinds  # nothing left to command


@pytest.mark.timeout(300)
def test_gcs_run_sends_gcs_heartbeats(tmp_path):
    """The supervisor's HEARTBEAT (MAV_TYPE_GCS) at 1 Hz on every link: without it agent-sim, as PX4, refuses
    to arm, so this flight fails if the supervisor stops sending them; the tlog shows the rate."""
    log = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "gcs.cli", "run", PAPER, "--sim", "--duration", "4", "--log",
                           str(log), "--quiet"], capture_output=True, text=True, timeout=240, cwd=ROOT, env=_env())
    assert proc.returncode == 0, proc.stdout + proc.stderr
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(log / "mission.tlog"), dialect="common")
    # Stamp each of our heartbeats with the vehicles' clock (the newest time_boot_ms received before it):
    # in lockstep that is the clock the vehicles' COM_DL_LOSS_T runs on.
    sim_t = 0.0
    ours: list[float] = []
    armed_at: float | None = None
    while (msg := mlog.recv_match()) is not None:
        kind = msg.get_type()
        if msg.get_srcSystem() != 255 and hasattr(msg, "time_boot_ms"):
            sim_t = max(sim_t, msg.time_boot_ms / 1000.0)
        if kind == "HEARTBEAT" and msg.get_srcSystem() == 255:
            assert (msg.type, msg.autopilot) == (6, 8)  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID
            ours.append(sim_t)
        elif kind == "COMMAND_ACK" and msg.command == 400 and armed_at is None:
            assert msg.result == 0, msg  # armed at the first attempt: the heartbeats were there before
            armed_at = sim_t
    assert armed_at is not None and ours and ours[0] <= armed_at
    span = ours[-1] - ours[0]
    gaps = [b - a for a, b in zip(ours, ours[1:], strict=False)]
    print(f"{len(ours)} GCS heartbeats over {span:.1f} s of sim time, largest gap {max(gaps):.2f} s")
    assert span > 8.0  # take-off, approach, 4 s of mission, landing
    assert max(gaps) <= 1.1  # 1 Hz on the vehicles' clock, every phase
    assert len(ours) >= 4 * int(span)  # on each of the 4 links
