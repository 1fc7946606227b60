"""What a run reports: its events (to the mission log and the console), the stop request of a signal,
and the closing summary with the exit status.

Every event is stamped with the mission time and the phase it happened in; the per-step kinds that can
repeat every control period are logged but not printed.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

from gcs.log import MissionLogWriter

EXIT_OK, EXIT_FAILED, EXIT_INTERRUPTED = 0, 1, 130
QUIET_KINDS = frozenset({"stale_state", "stale_edges", "no_command", "bad_telemetry", "zoom_refused"})


class Interrupted(Exception):
    """SIGINT or SIGTERM arrived."""


@dataclass
class RunSummary:
    mission: str
    exit_code: int
    reason: str
    steps: int = 0
    duration: float = 0.0
    wall: float = 0.0
    H_initial: float | None = None
    H_final: float | None = None
    steps_with_holes: int = 0
    h_min: float | None = None
    qp_fallbacks: int = 0
    missing_commands: int = 0
    lost: list[int] = field(default_factory=list)
    landed: list[int] = field(default_factory=list)
    not_landed: list[int] = field(default_factory=list)
    latency_ms: list[float] = field(default_factory=list)
    loop_ms: list[float] = field(default_factory=list)
    log_dir: str = ""
    zenoh_endpoint: str = ""


class RunEvents:
    """The run's event sink, `events(kind, message, agent=None, **extra)`, called from the main loop and
    from zenoh and link threads. Times are mission time once `t0` is set (0 before); `clock` and `writer`
    are attached when the run opens them."""

    def __init__(self, say=print):
        self.say = say
        self.phase = "setup"
        self.clock: Any = None
        self.t0: float | None = None  # the clock's time at the mission's first step
        self.writer: MissionLogWriter | None = None
        self.seen: list[dict[str, Any]] = []
        self._lock = threading.Lock()

    def mission_t(self) -> float:
        if self.clock is None or self.t0 is None:
            return 0.0
        return self.clock.now() - self.t0

    def __call__(self, kind: str, message: str, agent: int | None = None, **extra: Any) -> None:
        t = self.mission_t()
        rec = {"t": t, "kind": kind, "agent": agent, "message": message, "phase": self.phase, **extra}
        with self._lock:
            self.seen.append(rec)
            if self.writer is not None:
                self.writer.event(t, kind, message, agent=agent, phase=self.phase, **extra)
        if kind not in QUIET_KINDS:
            self.say(f"[{self.phase}] {kind}: {message}")


class StopRequest:
    """SIGINT / SIGTERM as a flag: the handler only records the signal, and the flight code raises
    `Interrupted` at its next check, so that the team is always landed by the main thread."""

    def __init__(self):
        self.reason: str | None = None

    def on_signal(self, signum, frame) -> None:
        if self.reason is None:
            self.reason = signal.Signals(signum).name

    def check(self) -> None:
        if self.reason is not None:
            raise Interrupted(self.reason)

    @contextmanager
    def suspended(self) -> Iterator[None]:
        """Set aside the request made so far inside the block (the stop that led to a landing must not cut it
        short), and restore it after."""
        saved, self.reason = self.reason, None
        try:
            yield
        finally:
            self.reason = saved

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
