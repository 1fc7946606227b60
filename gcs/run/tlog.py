"""The MAVLink telemetry log (`*.tlog`): every message sent and received, as QGroundControl and MAVProxy
write it: for each message an 8-byte big-endian timestamp [microseconds since the Unix epoch], then
the raw MAVLink frame. pymavlink's `mavlogdump.py` and `mavutil.mavlink_connection(path)` read it.

The file is unbuffered: every record reaches the operating system as it is written, so a crash loses
nothing that was sent or received.
"""

from __future__ import annotations

import struct
import threading
import time
from pathlib import Path

_STAMP = struct.Struct(">Q")


class TlogWriter:
    """Appends (stamp, frame) records to `path`. Thread-safe; `write(frame)` stamps with the wall clock."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = self.path.open("wb", buffering=0)
        self._lock = threading.Lock()
        self.records = 0

    def write(self, frame: bytes | bytearray, stamp_us: int | None = None) -> None:
        if not frame:
            return
        us = int(time.time() * 1e6) if stamp_us is None else int(stamp_us)
        with self._lock:
            if self._fh is None:
                return
            self._fh.write(_STAMP.pack(us) + bytes(frame))
            self.records += 1

    def close(self) -> None:
        with self._lock:
            if self._fh is not None:
                self._fh.close()
                self._fh = None
