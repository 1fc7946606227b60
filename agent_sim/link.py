"""One vehicle's MAVLink 2 link over UDP on loopback, PX4 SITL style.

The vehicle binds its own socket (127.0.0.1, ephemeral port or a fixed one) and sends everything to
its default destinations (the offboard client at base+i, the ground station port) and to every peer
that has sent it a valid MAVLink frame (so it answers whichever peer talks to it). Each peer address
gets its own parser, so garbage from one peer cannot corrupt another's frames.
"""

from __future__ import annotations

import logging
import socket
import time
from collections import OrderedDict

from pymavlink.dialects.v20 import common as mavlink2

from protocol.mavlink import AUTOPILOT_COMPID, CAMERA_COMPID

__all__ = ["Link", "RateLimitedLog"]

MAX_PEERS = 8
MAX_DATAGRAMS_PER_READ = 256
log = logging.getLogger("agent_sim")


class RateLimitedLog:
    """Warnings that cannot flood the log: the first of each kind, then at most one per `period` s."""

    def __init__(self, period: float = 5.0):
        self.period = period
        self._last: dict[tuple, float] = {}
        self._suppressed: dict[tuple, int] = {}

    def warning(self, key: tuple, msg: str, *args: object) -> None:
        now = time.monotonic()
        last = self._last.get(key)
        if last is not None and now - last < self.period:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return
        n = self._suppressed.pop(key, 0)
        self._last[key] = now
        log.warning(msg + (f" ({n} more like it suppressed)" if n else ""), *args)


class Link:
    """sysid's socket, encoders for its autopilot (compid 1) and camera (compid 100), and its peers."""

    def __init__(self, sysid: int, dests: list[tuple[str, int]], local_port: int = 0,
                 host: str = "127.0.0.1"):
        self.sysid = sysid
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind((host, local_port))
        self.sock.setblocking(False)
        self.default_dests = list(dict.fromkeys(dests))
        self.peers: OrderedDict[tuple[str, int], mavlink2.MAVLink] = OrderedDict()
        self.talkers: OrderedDict[tuple[str, int], bool] = OrderedDict()
        self.targets = list(self.default_dests)
        self.ap = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=AUTOPILOT_COMPID)
        self.cam = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=CAMERA_COMPID)
        self.enabled = True  # False while the link is silenced by a fault
        self.sent = 0
        self.received = 0
        self.bad = 0

    @property
    def local_port(self) -> int:
        return self.sock.getsockname()[1]

    def send(self, msg, camera: bool = False) -> None:
        """Pack `msg` (a pymavlink message object) from the autopilot or the camera and send it to all."""
        if not self.enabled:
            return
        mav = self.cam if camera else self.ap
        buf = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256  # pack() alone does not advance the sequence number
        for dest in self.targets:
            try:
                self.sock.sendto(buf, dest)
                self.sent += 1
            except OSError:
                # Nobody listening yet (ICMP port unreachable) or a full buffer: UDP semantics, drop it.
                pass

    def _parser_for(self, addr: tuple[str, int]) -> mavlink2.MAVLink:
        p = self.peers.get(addr)
        if p is None:
            p = mavlink2.MAVLink(None, srcSystem=self.sysid, srcComponent=AUTOPILOT_COMPID)
            p.robust_parsing = True
            self.peers[addr] = p
            if len(self.peers) > MAX_PEERS:
                self.peers.popitem(last=False)
        return p

    def _learn(self, addr: tuple[str, int]) -> None:
        """A peer sent valid MAVLink: send to it from now on (at most MAX_PEERS, oldest dropped)."""
        if addr in self.talkers:
            return
        self.talkers[addr] = True
        if len(self.talkers) > MAX_PEERS:
            self.talkers.popitem(last=False)
        self.targets = list(dict.fromkeys(self.default_dests + list(self.talkers)))

    def receive(self, warn: RateLimitedLog) -> list:
        """Read what is waiting (non-blocking). Returns the valid messages; warns about invalid input."""
        out = []
        for _ in range(MAX_DATAGRAMS_PER_READ):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                continue  # e.g. ECONNREFUSED reported for an earlier send
            if not self.enabled:
                continue  # a silenced vehicle hears nothing
            parser = self._parser_for(addr)
            try:
                msgs = parser.parse_buffer(data) or []
            except Exception as e:  # pymavlink raises a variety of errors on hostile input
                self.bad += 1
                warn.warning((self.sysid, "parse"), "vehicle %d: unparseable datagram from %s: %s",
                             self.sysid, addr, e)
                parser.buf = bytearray()
                parser.buf_index = 0
                continue
            good = False
            for m in msgs:
                if m.get_type() == "BAD_DATA":
                    self.bad += 1
                    warn.warning((self.sysid, "bad"), "vehicle %d: invalid MAVLink bytes from %s (%s)",
                                 self.sysid, addr, getattr(m, "reason", "bad data"))
                    continue
                good = True
                out.append(m)
            if good:
                self.received += 1
                self._learn(addr)
        return out

    def close(self) -> None:
        self.sock.close()
