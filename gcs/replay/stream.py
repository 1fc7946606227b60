"""`gcs replay LOG --stream`: a flight's tlog re-sent as MAVLink at its recorded pace (or K times faster).

Every record goes out as it was recorded, byte for byte (each vehicle's and camera's own system and
component ids, heartbeats included; the supervisor's own commands too unless `vehicles_only`), in file
order, record i at `start + (stamp_i - stamp_0) / K`. A record that is due while the sender is behind goes
at once: the order is never changed, and the lateness is reported.

Destinations are pymavlink connection strings: `udpout:HOST:PORT` (default `udpout:127.0.0.1:14550`,
where QGroundControl and MAVProxy listen), `udpin:HOST:PORT` (wait for a client's first datagram, then
stream to it, as a vehicle does), `tcp:HOST:PORT` (connect to a listener), `tcpin:HOST:PORT`, or
`serial:DEVICE:BAUD`.
"""

from __future__ import annotations

import re
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gcs.mission import MissionError
from gcs.replay import refuse_gaps
from gcs.run.tlog import frame_source, iter_tlog
from protocol.mavlink import GCS_SYSID

DEFAULT_TO = "udpout:127.0.0.1:14550"
_URL = re.compile(r"^(udpout|udpin|udp|tcp|tcpin):[^:]*:\d{1,5}$|^serial:.+$")


@dataclass
class StreamStats:
    """What a stream sent: records, per (system id, component id), span [s of recording and wall],
    the largest lateness [s] of a record against its schedule."""

    sent: int = 0
    by_source: Counter[tuple[int, int]] = field(default_factory=Counter)
    recorded_span: float = 0.0
    wall_span: float = 0.0
    max_late: float = 0.0
    late_over_10ms: int = 0


def select(records: Iterable[tuple[int, bytes]], *, vehicles_only: bool = False, start: float | None = None,
           end: float | None = None) -> list[tuple[int, bytes]]:
    """The records to stream: without the supervisor's own (system id GCS_SYSID) when vehicles_only;
    within [start, end] seconds after the first record of the file when given."""
    return list(iter_select(records, vehicles_only=vehicles_only, start=start, end=end))


def iter_select(records: Iterable[tuple[int, bytes]], *, vehicles_only: bool = False, start: float | None = None,
                end: float | None = None) -> Iterator[tuple[int, bytes]]:
    """`select`, one record at a time."""
    t0: int | None = None
    for us, frame in records:
        if t0 is None:
            t0 = us
        rel = (us - t0) / 1e6
        if start is not None and rel < start - 1e-9:
            continue
        if end is not None and rel > end + 1e-9:
            return
        if vehicles_only and frame_source(frame)[0] == GCS_SYSID:
            continue
        yield us, frame


def open_destination(url: str, wait: float = 60.0, say: Callable[[str], None] = print) -> Any:
    """A pymavlink connection to write raw frames to. udpin/tcpin: waits (at most `wait` s) for a peer."""
    from pymavlink import mavutil

    if not _URL.match(url):
        raise MissionError(f"--to {url!r}: expected udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT, "
                           "tcpin:HOST:PORT or serial:DEVICE:BAUD")
    try:
        if url.startswith("serial:"):
            device, _, baud = url[len("serial:"):].rpartition(":")
            if not device or not baud.isdigit():
                raise MissionError(f"--to {url!r}: expected serial:DEVICE:BAUD")
            conn = mavutil.mavlink_connection(device, baud=int(baud), source_system=GCS_SYSID)
        else:
            conn = mavutil.mavlink_connection(url, source_system=GCS_SYSID)
    except MissionError:
        raise
    except Exception as exc:  # a busy port, a bad host, no such device
        raise MissionError(f"--to {url!r}: cannot open: {exc}") from exc
    if url.startswith(("udpin:", "udp:")):
        say(f"waiting for a client on {url} (it must send first, e.g. a HEARTBEAT)")
        end = time.monotonic() + wait
        while getattr(conn, "last_address", None) is None:
            if time.monotonic() > end:
                conn.close()
                raise MissionError(f"--to {url!r}: no client sent anything within {wait:g} s")
            conn.recv_msg()
            time.sleep(0.01)
    return conn


def _sleep_until(t: float) -> None:
    while True:
        left = t - time.monotonic()
        if left <= 0:
            return
        time.sleep(min(left, 0.05))


def stream(tlog: str | Path, to: str = DEFAULT_TO, *, speed: float = 1.0, vehicles_only: bool = False,
           start: float | None = None, end: float | None = None, lead: float = 0.0,
           progress: Callable[[int, int], None] | None = None, say: Callable[[str], None] = print) -> StreamStats:
    """Send the records of `tlog` to `to` at `speed` times their recorded pace. lead: seconds to wait
    after opening the destination before the first record."""
    if not (speed > 0 and speed <= 1e4):
        raise MissionError(f"--speed = {speed!r}: must be within (0, 10000]")
    def records() -> Iterator[tuple[int, bytes]]:  # read again for each pass: memory is one chunk of the file
        return iter_select(iter_tlog(tlog), vehicles_only=vehicles_only, start=start, end=end)

    total, first, last = 0, 0, 0

    def stamps() -> Iterator[float]:  # the first pass: every record and the stamps checked before sending
        nonlocal total, first, last
        for us, _ in records():
            total += 1
            first = us if total == 1 else first
            last = us
            yield us / 1e6

    try:
        refuse_gaps(stamps(), str(tlog), hint=" (--from/--until cut a window)")
    except MissionError:
        raise
    except (OSError, ValueError) as exc:
        raise MissionError(f"{tlog}: cannot read the MAVLink log: {exc}") from exc
    if not total:
        raise MissionError(f"{tlog}: no MAVLink records to stream (in the window given)")
    conn = open_destination(to, say=say)
    stats = StreamStats(recorded_span=(last - first) / 1e6)
    try:
        if lead > 0:
            time.sleep(lead)
        s0, prev = first, first
        w0 = time.monotonic()
        for k, (us, frame) in enumerate(records()):
            due = w0 + (us - s0) / 1e6 / speed
            if due - time.monotonic() > 5.0:
                say(f"record {k + 1}: {(us - prev) / 1e6:.3g} s of the recording without a record; "
                    f"waiting {due - time.monotonic():.3g} s")
            prev = us
            _sleep_until(due)
            late = time.monotonic() - due
            stats.max_late = max(stats.max_late, late)
            stats.late_over_10ms += int(late > 0.010)
            conn.write(frame)
            stats.sent += 1
            stats.by_source[frame_source(frame)] += 1
            if progress and (k % 200 == 0 or k + 1 == total):
                progress(k + 1, total)
        stats.wall_span = time.monotonic() - w0
    except ValueError as exc:  # the file changed between the passes
        raise MissionError(f"{tlog}: cannot read the MAVLink log: {exc}") from exc
    finally:
        conn.close()
    return stats
