"""The operator's commands typed into `gcs run`'s terminal during a flight.

A vehicle marked inactive is never taken back by the supervisor on its own: re-admission is the
operator's explicit act, a line typed into the terminal that runs `gcs run` (its standard input, when it
is a terminal):

    admit K     re-admit agent K (taken over, held, in its own failsafe, or its link back): the
                supervisor streams hold setpoints to it, switches it to OFFBOARD, and its controller
                flies it again from where it is
    status      every agent's state (active, inactive and why, being re-admitted)
    help        these lines

Lines are read by a daemon thread and queued (`OperatorInput.take`); the control loop takes them at the
start of its next step, so a command never races the loop. Anything else typed is answered with the
help, never executed. The answers and every command are events in the mission log (`operator`).
"""

from __future__ import annotations

import queue
import re
import threading
from dataclasses import dataclass
from typing import IO

__all__ = ["HELP", "OperatorCommand", "OperatorInput", "parse_command"]

HELP = "operator commands: `admit K` (re-admit agent K), `status`, `help`"
MAX_LINE = 200  # characters of a line that are looked at (a paste of garbage is cut, not parsed)
MAX_QUEUED = 32  # commands waiting for the loop; beyond it lines are dropped, counted (`dropped`) and reported


@dataclass(frozen=True)
class OperatorCommand:
    """One command: `verb` in admit, status, help, or `invalid` (`text` says why); `agent` for admit."""

    verb: str
    agent: int | None = None
    text: str = ""


def parse_command(line: str) -> OperatorCommand | None:
    """The command in one typed line (None for an empty line)."""
    words = line[:MAX_LINE].strip().split()
    if not words:
        return None
    verb = words[0].lower()
    if verb in ("status", "help", "?") and len(words) == 1:
        return OperatorCommand("help" if verb == "?" else verb)
    if verb == "admit":
        if len(words) == 2 and re.fullmatch(r"[0-9]{1,5}", words[1]):  # ASCII digits: `admit ٣` is not `admit 3`
            return OperatorCommand("admit", int(words[1]))
        return OperatorCommand("invalid", text=f"{line.strip()[:60]!r}: admit takes one agent id, e.g. `admit 3`")
    return OperatorCommand("invalid", text=f"{line.strip()[:60]!r} is not a command; {HELP}")


class OperatorInput:
    """Reads `stream` line by line on a daemon thread; `take()` gives the commands queued so far."""

    def __init__(self, stream: IO[str]):
        self._q: queue.Queue[OperatorCommand] = queue.Queue(MAX_QUEUED)
        self.dropped = 0
        self._thread = threading.Thread(target=self._read, args=(stream,), name="operator-input", daemon=True)
        self._thread.start()

    def _read(self, stream: IO[str]) -> None:
        while True:
            try:
                line = stream.readline()
            except (OSError, ValueError, UnicodeDecodeError):  # the terminal went away, a closed file, bad bytes
                return
            if not line:  # EOF: the operator closed the input
                return
            cmd = parse_command(line)
            if cmd is None:
                continue
            try:
                self._q.put_nowait(cmd)
            except queue.Full:
                self.dropped += 1

    def take(self) -> list[OperatorCommand]:
        out = []
        while True:
            try:
                out.append(self._q.get_nowait())
            except queue.Empty:
                return out
