"""What a run reports: its events (to the mission log and the console), the stop request of a signal,
and the closing summary with the exit status.

Every event is stamped with the mission time and the phase it happened in; the per-step kinds that can
repeat every control period are logged but not printed. Events can come from any thread (the main
loop, zenoh's, the links'): the caller only appends the record to a queue, and one writer thread writes
the log lines and the console lines, so that no input volume can stall the thread that raised it. Each
kind is rate-limited (not each key or agent: a flood on 3,000 keys is one kind): the first
`RATE_BURST` events of a kind pass, then at most `RATE_PER_S` per second; what was held back is
counted, said with the next event of that kind that passes (`suppressed`), and in one `suppressed`
event per kind at the end. The kinds of the run's own life (connected, vehicle_lost, landed, ...) are
bounded by construction (at most a few per agent) and never held back.
"""

from __future__ import annotations

import queue
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

from gcs.log import MissionLogWriter

EXIT_OK, EXIT_FAILED, EXIT_INTERRUPTED = 0, 1, 130
EXIT_SETUP = 2  # nothing could be started (a busy port, a simulator that would not start, unusable keys)
QUIET_KINDS = frozenset({"stale_state", "stale_edges", "no_command", "bad_telemetry", "zoom_refused",
                         "setpoint_clamped", "command_refused", "late_command", "duplicate_command",
                         "future_state", "future_edges", "unknown_agent", "state_refused"})
RATE_BURST = 20  # events of one kind that always pass
RATE_PER_S = 5.0  # then at most this many per wall second
# The run's own life: bounded by construction (once per run, per phase or per agent), never held back.
LIFECYCLE_KINDS = frozenset({
    "phase", "sim_started", "sim_stopped", "sim_fault", "zenoh_up", "agents_up", "connected", "camera_mismatch",
    "camera_information_request", "stream_rate", "link_budget", "arm", "takeoff_done", "offboard", "at_start",
    "mission_start",
    "mission_end", "no_vehicle", "vehicle_lost", "link_back", "held", "hold_failed",
    "interrupted", "error", "hold", "land", "landed", "land_timeout", "land_error", "lost", "release", "outcome",
    "suppressed", "agent_ready", "agent_done", "agent_timeout", "shadow", "readmitted", "admit_failed"})


class Interrupted(Exception):
    """SIGINT or SIGTERM arrived."""


@dataclass
class RunSummary:
    """The closing summary. Each agent ends in exactly one of landed, held, lost, not_landed, not_armed
    (set at the end of the run; in shadow mode: watched or lost); `inactive` says which were marked
    inactive during the mission, when and why. The same five names in the closing table, the `outcome`
    event and the README: lost = its link is dead at the end (or it was disarmed in the air, taken over,
    or its simulator died); not_landed = reachable but still flying; not_armed = never armed during
    the run (never answered, or left on the ground)."""

    mission: str
    exit_code: int
    reason: str
    steps: int = 0
    planned_steps: int = 0
    duration: float = 0.0
    wall: float = 0.0
    H_initial: float | None = None
    H_final: float | None = None
    steps_with_holes: int = 0
    h_min: float | None = None
    qp_fallbacks: int = 0
    missing_commands: int = 0
    commands_refused: int = 0  # for another step, from another agent's key, or duplicates
    setpoints_clamped: int = 0  # commands the envelope changed (beyond the QP's tolerance)
    brakes: int = 0  # times the envelope's brake started changing an agent's commands
    separation_holds: int = 0  # vehicles held by the envelope for closing on another (`separation_hold`)
    strangers: int = 0  # MAVLink datagrams from addresses other than their vehicle's, dropped unparsed
    inactive: dict[int, str] = field(default_factory=dict)  # agent -> why (with the time), in order
    inactive_kind: dict[int, str] = field(default_factory=dict)  # agent -> link, disarmed, taken_over, ...
    mission_flown: bool = False  # every step of the mission flown (not cut short)
    landed: list[int] = field(default_factory=list)
    held: list[int] = field(default_factory=list)
    lost: list[int] = field(default_factory=list)
    not_landed: list[int] = field(default_factory=list)
    not_armed: list[int] = field(default_factory=list)
    watched: list[int] = field(default_factory=list)  # shadow mode: heard to the end (flown by someone else)
    readmitted: list[int] = field(default_factory=list)  # agents the operator re-admitted (in order)
    shadow: bool = False
    outcome_why: dict[int, str] = field(default_factory=dict)  # agent -> why it ended where it did
    latency_ms: list[float] = field(default_factory=list)
    loop_ms: list[float] = field(default_factory=list)
    tracking_max: float = 0.0  # [m/s] the largest windowed velocity error of an active vehicle
    log_dir: str = ""
    zenoh_endpoint: str = ""


class _Bucket:
    __slots__ = ("tokens", "last", "held")

    def __init__(self, burst: float):
        self.tokens, self.last, self.held = float(burst), time.monotonic(), 0


class RunEvents:
    """The run's event sink, `events(kind, message, agent=None, **extra)`, called from the main loop and
    from zenoh and link threads. Times are mission time once `t0` is set (0 before); `clock` and `writer`
    are attached when the run opens them. sink(record): instead of the console line (`gcs agent` writes
    JSON lines). `close()` writes what is queued and stops the writer thread."""

    def __init__(self, say=print, *, sink: Callable[[dict[str, Any]], None] | None = None,
                 burst: int = RATE_BURST, rate: float = RATE_PER_S):
        self.say = say
        self.sink = sink
        self.phase = "setup"
        self.clock: Any = None
        self.t0: float | None = None  # the clock's time at the mission's first step
        self.writer: MissionLogWriter | None = None
        self.seen: list[dict[str, Any]] = []
        self.burst, self.rate = float(burst), float(rate)
        self._buckets: dict[str, _Bucket] = {}
        self._lock = threading.Lock()
        self._io = threading.Lock()  # the log file: event lines (writer thread) and step lines (main loop)
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._closed = False

    def mission_t(self) -> float:
        if self.clock is None or self.t0 is None:
            return 0.0
        return self.clock.now() - self.t0

    def _admit(self, kind: str) -> int | None:
        """None if this event is held back, else how many of its kind were held back before it."""
        if kind in LIFECYCLE_KINDS or kind.startswith("takeoff_"):
            return 0
        b = self._buckets.get(kind)
        if b is None:
            b = self._buckets[kind] = _Bucket(self.burst)
        now = time.monotonic()
        b.tokens = min(self.burst, b.tokens + (now - b.last) * self.rate)
        b.last = now
        if b.tokens < 1.0:
            b.held += 1
            return None
        b.tokens -= 1.0
        held, b.held = b.held, 0
        return held

    def __call__(self, kind: str, message: str, agent: int | None = None, **extra: Any) -> None:
        t = self.mission_t()
        with self._lock:
            held = self._admit(kind)
            if held is None:
                return
            rec = {"t": t, "kind": kind, "agent": agent, "message": message, "phase": self.phase, **extra}
            if held:
                rec["suppressed"] = held
            self.seen.append(rec)
            if self._closed:
                self._emit(rec)
                return
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="gcs-events", daemon=True)
                self._thread.start()
            self._queue.put(rec)

    def _emit(self, rec: dict[str, Any]) -> None:
        try:
            with self._io:
                if self.writer is not None:
                    r = dict(rec)
                    try:
                        self.writer.event(r.pop("t"), r.pop("kind"), r.pop("message"), agent=r.pop("agent"), **r)
                    except ValueError:  # the log is closed already (teardown)
                        pass
            if self.sink is not None:
                self.sink(rec)
            elif rec["kind"] not in QUIET_KINDS:
                more = f" ({rec['suppressed']} more like it held back)" if rec.get("suppressed") else ""
                self.say(f"[{rec['phase']}] {rec['kind']}: {rec['message']}{more}")
        except Exception as exc:  # a broken console or a full disk must not kill the writer thread
            try:
                self.say(f"event writer: {type(exc).__name__}: {exc}")
            except Exception:
                pass

    def _run(self) -> None:
        while True:
            rec = self._queue.get()
            if rec is None:
                return
            self._emit(rec)

    def log_step(self, *args: Any, **kwargs: Any) -> None:
        """One step line in the mission log (the main loop), serialised with the event lines."""
        with self._io:
            if self.writer is not None:
                self.writer.step(*args, **kwargs)

    def held_back(self) -> dict[str, int]:
        with self._lock:
            return {k: b.held for k, b in self._buckets.items() if b.held}

    def close(self) -> None:
        """Say how many events of each kind were held back, write everything queued, stop the writer."""
        for kind, n in sorted(self.held_back().items()):
            self("suppressed", f"{n} more {kind} event(s) held back by the rate limit", held_kind=kind, count=n)
        with self._lock:
            self._closed = True
            thread = self._thread
        if thread is not None:
            self._queue.put(None)
            thread.join(timeout=10.0)
        # anything a slow writer left behind
        while True:
            try:
                rec = self._queue.get_nowait()
            except queue.Empty:
                break
            if rec is not None:
                self._emit(rec)


class StopRequest:
    """SIGINT / SIGTERM as a flag: the handler only records the signal, and the flight code raises
    `Interrupted` at its next check, so that the team is always landed by the main thread."""

    def __init__(self):
        self.reason: str | None = None
        self.late: str | None = None  # a signal that came inside the last `suspended` block (the landing)
        self._suspended = False

    def on_signal(self, signum, frame) -> None:
        name = signal.Signals(signum).name
        if self._suspended:
            self.late = self.late or name
        elif self.reason is None:
            self.reason = name

    def check(self) -> None:
        if self.reason is not None:
            raise Interrupted(self.reason)

    @contextmanager
    def suspended(self) -> Iterator[None]:
        """Inside the block no request raises (the stop that led to a landing, or a second Ctrl-C during
        it, must not cut it short): a signal that comes is kept in `late` for the caller to log, and stands
        as the request after the block when there was none before."""
        saved, self._suspended, self.late, self.reason = self.reason, True, None, None
        try:
            yield
        finally:
            self._suspended = False
            self.reason = saved if saved is not None else self.late

    @contextmanager
    def installed(self) -> Iterator[None]:
        """Catch SIGINT and SIGTERM inside the block; signal handlers can only be set from the main thread,
        so a run on another thread (a test, a tool) keeps the process's own handlers."""
        old = {}
        if threading.current_thread() is threading.main_thread():
            old = {sg: signal.signal(sg, self.on_signal) for sg in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for sg, h in old.items():
                signal.signal(sg, h)
