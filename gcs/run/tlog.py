"""The MAVLink telemetry log (`*.tlog`): every message sent and received, as QGroundControl and MAVProxy
write it: for each message an 8-byte big-endian timestamp [microseconds since the Unix epoch], then
the raw MAVLink frame. pymavlink's `mavlogdump.py` and `mavutil.mavlink_connection(path)` read it.

The file is opened with gcs.log.open_log_file (never through a symbolic link, never a file with other
hard links). It is unbuffered: every record reaches the operating system as it is written, so a crash loses
nothing that was sent or received; inside `held()` (one poll of the links, one step's setpoints to a
vehicle) the records are kept in order and reach it in one write when the block ends, however it ends.

Stamps come from the wall clock, or from the run's mission clock: in lockstep (agent-sim stepped by the
supervisor, faster than real time) a wall-clock stamp would squeeze a 12.5 s flight into the 2 s it took
to compute, so `TlogWriter(path, events, clock=...)` stamps every record with the wall time at which the
writer was opened plus the simulator's time, and MAVLink tools see the flight's true durations. The wall clock is
then kept in the mission log: a `tlog_clock` event at the first stamp (wall time, simulator time, the
stamps' epoch) and a `tlog_end` event when the writer closes.

`iter_tlog(path)` reads a tlog back as (stamp [us], frame) records, a chunk of the file at a time and
without decoding the messages (`read_tlog`: the same as a list); only a regular file is read.
"""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO

from gcs.log import open_for_reading, open_log_file

_STAMP = struct.Struct(">Q")
MAVLINK_V1, MAVLINK_V2 = 0xFE, 0xFD
_SIGNED = 0x01  # MAVLink 2 incompat flag: a 13-byte signature follows the checksum


class TlogWriter:
    """Appends (stamp, frame) records to `path`. Thread-safe.

    events: the run's event sink (`events(kind, message, **extra)`), where a mission-clock writer logs its
    mapping to the wall clock. clock: None (stamps are the wall clock), or a function giving the run's
    clock (an object with `now()` [s], the simulator's time in lockstep) or None while the records are to
    be stamped with the wall clock; with a clock, a record is stamped with the wall time at which the
    writer was opened plus the clock's `now()`. Stamps never go backwards.
    """

    def __init__(self, path: str | Path, events: Callable[..., Any] | None = None,
                 clock: Callable[[], Any] | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: BinaryIO | None = open_log_file(self.path, binary=True, buffering=0)  # type: ignore[assignment]
        self._lock = threading.Lock()
        self.records = 0
        self.clock = clock
        self.events = events
        self.epoch = time.time()  # [s] the wall time the mission clock's stamps count from
        self._last_us = 0
        self._sim_t: float | None = None
        self._held = 0  # depth of held() blocks: records wait in _pending until the outermost ends
        self._pending: list[bytes] = []

    def stamp(self) -> int:
        """The stamp of a record written now [us since the epoch] (`write` calls it under its lock)."""
        clk = self.clock() if self.clock is not None else None
        if clk is None:
            us = int(time.time() * 1e6)
        else:
            c = float(clk.now())
            if self._sim_t is None:
                self._event("tlog_clock", f"tlog stamps are wall time {self.epoch:.6f} + simulator time (lockstep); "
                            f"simulator t = {c:.3f} s at wall time {time.time():.6f}", sim_t=c)
            self._sim_t = c
            us = int(round((self.epoch + c) * 1e6))
        us = max(us, self._last_us)
        self._last_us = us
        return us

    def _event(self, kind: str, message: str, **extra: Any) -> None:
        if self.events is not None:
            try:
                self.events(kind, message, wall=time.time(), epoch=self.epoch, **extra)
            except Exception:  # the log must never stop the telemetry
                pass

    def write(self, frame: bytes | bytearray, stamp_us: int | None = None) -> None:
        if not frame:
            return
        with self._lock:
            if self._fh is None:
                return
            us = self.stamp() if stamp_us is None else int(stamp_us)
            record = _STAMP.pack(us) + bytes(frame)
            if self._held:
                self._pending.append(record)
            else:
                self._fh.write(record)
            self.records += 1

    @contextmanager
    def held(self) -> Iterator[None]:
        """The records written inside the block reach the file in one write at its end (one system call for
        a poll's dozens of frames), in the order they were written."""
        with self._lock:
            self._held += 1
        try:
            yield
        finally:
            with self._lock:
                self._held -= 1
                if not self._held:
                    self._flush()

    def _flush(self) -> None:
        if self._pending and self._fh is not None:
            self._fh.write(b"".join(self._pending))
        self._pending.clear()

    def close(self) -> None:
        with self._lock:
            if self._fh is None:
                return
            self._flush()
            self._fh.close()
            self._fh = None
        if self._sim_t is not None:
            self._event("tlog_end", f"tlog closed: {self.records} records, simulator t = {self._sim_t:.3f} s at "
                        f"wall time {time.time():.6f}", sim_t=self._sim_t, records=self.records)


def frame_length(buf: bytes | bytearray | memoryview, at: int = 0) -> int:
    """Length of the MAVLink frame starting at buf[at] (v1 or v2, signed or not). ValueError if no frame
    starts there."""
    if len(buf) - at < 3:
        raise ValueError(f"offset {at}: truncated MAVLink frame")
    magic, n = buf[at], buf[at + 1]
    if magic == MAVLINK_V2:
        return 12 + n + (13 if buf[at + 2] & _SIGNED else 0)
    if magic == MAVLINK_V1:
        return 8 + n
    raise ValueError(f"offset {at}: no MAVLink frame (byte 0x{magic:02x})")


def frame_source(frame: bytes | bytearray) -> tuple[int, int]:
    """(system id, component id) of a raw frame."""
    return (frame[5], frame[6]) if frame[0] == MAVLINK_V2 else (frame[3], frame[4])


def frame_msgid(frame: bytes | bytearray) -> int:
    """The message id of a raw frame."""
    if frame[0] == MAVLINK_V2:
        return frame[7] | frame[8] << 8 | frame[9] << 16
    return frame[5]


MAX_RECORD = _STAMP.size + 12 + 255 + 13  # a stamp and the longest frame (MAVLink 2, signed)


def iter_tlog(path: str | Path, chunk: int = 1 << 20) -> Iterator[tuple[int, bytes]]:
    """The records of a tlog, (stamp [us since the epoch], raw frame) in file order, read `chunk` bytes
    at a time (a tlog of any size, a sparse one included, costs a chunk of memory). A truncated last record
    (a crash) is dropped; anything else that is not a record is a ValueError naming the offset."""
    with open_for_reading(path, "MAVLink log") as fh:  # a pipe named mission.tlog would block forever
        buf, base, at, eof = b"", 0, 0, False
        while True:
            if not eof and len(buf) - at < MAX_RECORD:
                more = fh.read(chunk)
                eof = not more
                buf, base, at = buf[at:] + more, base + at, 0
                continue
            if len(buf) - at < _STAMP.size + 3:
                return
            (us,) = _STAMP.unpack_from(buf, at)
            try:
                n = frame_length(buf, at + _STAMP.size)
            except ValueError as exc:
                why = str(exc).partition(": ")[2]
                raise ValueError(f"{path}: record at byte {base + at}: offset {base + at + _STAMP.size}: {why}") \
                    from None
            end = at + _STAMP.size + n
            if end > len(buf):  # only at the end of the file: a record cut by a crash
                return
            yield us, bytes(buf[at + _STAMP.size:end])
            at = end


def read_tlog(path: str | Path) -> list[tuple[int, bytes]]:
    """The records of a tlog as a list (`iter_tlog`)."""
    return list(iter_tlog(path))
