"""A small pymavlink ground-station client for the tests (MAVLink 2, system id 255).

It sends its GCS HEARTBEAT as QGroundControl and MAVSDK do (agent-sim, as PX4, refuses to arm without a
data link): before every command, and whenever it reads and HEARTBEAT_EVERY wall seconds have passed.
`gcs_heartbeat = False` stops them (the data-link tests)."""

from __future__ import annotations

import math
import os
import socket
import struct
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as m

from protocol.mavlink import GcsHeartbeat, install_signing
from protocol.px4 import Px4Mode

# [wall s] In lockstep a test steps 0.02 s of sim time in about a millisecond: this keeps the heartbeats
# within a few seconds of sim time of each other, well inside COM_DL_LOSS_T (10 s).
HEARTBEAT_EVERY = 0.2


class MavClient:
    """Listens on udpin:127.0.0.1:PORT, where the simulator's vehicles send; keeps the last message of
    each (sysid, compid, type) and every message in `log` for the tests to inspect."""

    def __init__(self, port: int, gcs_heartbeat: bool = True, signing_key: bytes | None = None, link_id: int = 0):
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255,
                                               source_component=190, dialect="common")
        if signing_key is not None:  # sign what it sends, drop what is not signed with the key
            install_signing(self.conn.mav, signing_key, link_id)
        self.log: list = []
        self.pending: list = []
        self.gcs_heartbeat = gcs_heartbeat
        self._hb_wall = -math.inf

    def heartbeat(self) -> None:
        """One GCS HEARTBEAT (udpin: to the last peer heard; nowhere before the first message)."""
        self.conn.mav.heartbeat_send(*GcsHeartbeat().as_args())
        self._hb_wall = time.monotonic()

    def _fill(self) -> None:
        while True:
            msg = self.conn.recv_match(blocking=False)
            if msg is None:
                break
            if msg.get_type() != "BAD_DATA":
                self.pending.append(msg)
                self.log.append(msg)
        if self.gcs_heartbeat and time.monotonic() - self._hb_wall >= HEARTBEAT_EVERY:
            self.heartbeat()

    def drain(self) -> list:
        """Every message not yet consumed (waiting in the socket or read earlier), without blocking."""
        self._fill()
        got, self.pending = self.pending, []
        return got

    def wait(self, pred, timeout: float = 5.0, step=None):
        """Wait for a message satisfying pred, consuming messages up to it (later ones stay pending).
        `step()` (lockstep) advances the sim between polls."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self._fill()
            while self.pending:
                msg = self.pending.pop(0)
                if pred(msg):
                    return msg
            if step is not None:
                step()
            else:
                time.sleep(0.005)
        raise TimeoutError("no matching message")

    def command(self, sysid: int, compid: int, cmd: int, *params: float, step=None, timeout: float = 3.0):
        p = list(params) + [0.0] * (7 - len(params))
        if self.gcs_heartbeat:
            self.heartbeat()
        self.conn.mav.command_long_send(sysid, compid, cmd, 0, *p)
        ack = self.wait(lambda msg: msg.get_type() == "COMMAND_ACK" and msg.command == cmd
                        and msg.get_srcSystem() == sysid, timeout, step)
        return ack

    def set_mode(self, sysid: int, mode: Px4Mode, step=None):
        return self.command(sysid, 1, 176, 1, mode.main, mode.sub, step=step)

    def setpoint_velocity_ned(self, sysid: int, vn: float, ve: float, vd: float, mask: int = 3527,
                              frame: int = 1):
        self.conn.mav.set_position_target_local_ned_send(0, sysid, 1, frame, mask, 0, 0, 0, vn, ve, vd,
                                                         0, 0, 0, 0, 0)

    def statustexts(self, sysid: int | None = None) -> list[tuple[int, str]]:
        """(severity, text) of every STATUSTEXT received so far, MAVLink 2 chunks joined."""
        self._fill()
        out, parts = [], {}
        for msg in self.log:
            if msg.get_type() != "STATUSTEXT" or (sysid is not None and msg.get_srcSystem() != sysid):
                continue
            if not msg.id:
                out.append((msg.severity, msg.text))
                continue
            key = (msg.get_srcSystem(), msg.id)
            parts.setdefault(key, []).append(msg.text)
            if len(msg.text) < 50:
                out.append((msg.severity, "".join(parts.pop(key))))
        return out

    def mode_of(self, hb) -> Px4Mode:
        return Px4Mode.from_custom_mode(hb.custom_mode)

    def close(self) -> None:
        self.conn.close()


def int_bits(f: float) -> int:
    return struct.unpack("<i", struct.pack("<f", f))[0]


def raw_socket_to(ports: list[int], data: bytes) -> None:
    """Send one datagram to each of the vehicles' own ports (what a careless peer or an attacker does)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for p in ports:
            s.sendto(data, ("127.0.0.1", p))


def packer(sysid: int = 255, compid: int = 190, signing_key: bytes | None = None, link_id: int = 0):
    """A pymavlink encoder (frames for raw_socket_to), signing with `signing_key` if given."""
    p = m.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if signing_key is not None:
        install_signing(p, signing_key, link_id)
    return p


def gcs_heartbeat_frame(p) -> bytes:
    """A GCS HEARTBEAT packed by packer p (for raw_socket_to: every vehicle's own port at once)."""
    buf = p.heartbeat_encode(*GcsHeartbeat().as_args()).pack(p)
    p.seq = (p.seq + 1) % 256
    return buf


class Attacker:
    """A peer with its own socket: sends frames to the vehicle's port, counts whatever comes back."""

    def __init__(self, port: int):
        self.dest = ("127.0.0.1", port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.sent = 0

    def send(self, *frames: bytes) -> None:
        for f in frames:
            try:
                self.sock.sendto(f, self.dest)
                self.sent += 1
            except ConnectionRefusedError:  # an ICMP port unreachable for an earlier datagram: nobody there
                pass

    def received_frames(self) -> list[bytes]:
        """The MAVLink frames in what has arrived (a datagram may hold several: agent-sim coalesces in lockstep)."""
        return [f for d in self.received() for f in split_frames(d)]

    def received(self) -> list[bytes]:
        """The datagrams that have arrived."""
        got = []
        while True:
            try:
                got.append(self.sock.recv(65535))
            except ConnectionRefusedError:  # (not a datagram: the kernel's report of an earlier one)
                continue
            except BlockingIOError:
                return got

    def close(self) -> None:
        self.sock.close()


def split_frames(datagram: bytes) -> list[bytes]:
    """The MAVLink frames of one datagram, cut by their headers' lengths (no CRC check: parse them for that);
    what is left after the last whole frame, if anything, comes last as it is."""
    out, k, n = [], 0, len(datagram)
    while k < n:
        b = datagram[k]
        if b == 0xFD and k + 3 <= n:
            size = 12 + datagram[k + 1] + (13 if datagram[k + 2] & 1 else 0)
        elif b == 0xFE and k + 2 <= n:
            size = 8 + datagram[k + 1]
        else:
            size = n - k
        out.append(datagram[k:k + size])
        k += size
    return out


def frame(p, msg) -> bytes:
    """msg packed by packer p (its sequence number advanced)."""
    buf = msg.pack(p)
    p.seq = (p.seq + 1) % 256
    return buf


NAN = math.nan


class Events:
    """What a link reports, as `RunEvents` is called: (kind, message, extra) in order."""

    def __init__(self):
        self.seen: list[tuple[str, str, dict]] = []

    def __call__(self, kind, message, agent=None, **extra):
        self.seen.append((kind, message, extra))

    def kinds(self, kind):
        return [e for e in self.seen if e[0] == kind]
