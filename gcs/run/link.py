"""Vehicle links over MAVLink (pymavlink), one per vehicle, for a whole team in one process.

Each vehicle is reached through a link string: `udpin:HOST:PORT` (PX4 SITL: the vehicle sends to
14540 + i, we listen), `udpout:HOST:PORT`, `tcp:HOST:PORT`, or `serial:DEVICE[:BAUD]` (a telemetry radio),
or any MAVSDK, pymavlink or MAVProxy form of them (`protocol.links`: `udpin://0.0.0.0:14540`,
`serial:///dev/ttyUSB0:57600`, `/dev/ttyUSB0,57600`, ...).
Vehicles that share a link string share one connection (a serial device: whatever its spelling, one
radio); messages are sorted by system id.

Serial links (`SerialConnection`, pymavlink's serial connection): written without ever blocking the run.
A telemetry radio carries baud / 10 bytes per second; what the supervisor sends beyond what the device
takes (its kernel buffer full, and SERIAL_QUEUE_MAX bytes queued here) is dropped as whole frames, counted
and reported as a `serial_dropped` event, never half a frame and never a stalled control loop. A device
that fails (unplugged) is reported once as a `link_error` event, and again when it works again.

Telemetry is parsed into `Telemetry` with NaN/inf rejection (the previous value stays, the rejection
is reported once per message type and then every 100th time). Every frame sent and received goes to
the tlog. Commands wait for the COMMAND_ACK of the right system and component, with retries.

The supervisor is the vehicles' ground station: `Links.poll()` sends a GCS HEARTBEAT (MAV_TYPE_GCS,
autopilot INVALID) on every connection once a second of the run's clock, as QGroundControl does. PX4
takes it as its data link: without it PX4 refuses to arm, and when it stops for COM_DL_LOSS_T it runs
its NAV_DLL_ACT failsafe. Every wait of the run polls, so the heartbeat goes on in every phase.

MAVLink 2 signing (`signing_keys`, one 32-byte key per agent; agents sharing a link string share its key):
every frame sent on a connection is signed (link id = the connection's index, timestamps from the signing
clock, 10 us since 2015, never behind the wall clock), and only frames signed with the key and newer than
the last of their stream (link id, system, component) are used: unsigned frames (but RADIO_STATUS, which a
radio cannot sign), badly signed ones and replays are dropped, counted (`Links.rejected`) and reported as
a `mavlink_rejected` event at most every REJECT_EVENT_PERIOD s per link. A `udpin` link answers only the
addresses from which a valid frame of one of its vehicles has come (pymavlink answers any sender), so a
stranger who writes to the supervisor's port gets nothing back. The keys come from `[vehicles]
signing_key` / `signing_keys` files (`signing_keys_for`); they are never logged.

A UDP link takes frames only from its vehicle (`UdpGuard`, issue 18): once every vehicle of a udpin or
udpout link has sent a valid frame (signed, with signing on) from one address, the link is pinned to it
(a `mavlink_pinned` event): the vehicle's datagrams arrive on a socket of their own, `connect()`ed to
that address, drained within their own budget (MAX_DATAGRAMS_PER_POLL a poll); everyone else's land on
the connection's socket, where at most STRANGER_READS_PER_POLL a poll are read and dropped unparsed, the
rest dropped by the kernel, all counted (`Links.strangers`, `mavlink_strangers` events at most every
REJECT_EVENT_PERIOD s per link, and one when the links close). A flood at the supervisor's ports so
costs each poll a bounded, small amount of work and cannot crowd the vehicle's own datagrams out of a
full buffer. A vehicle silent for RELEARN_AFTER s is looked for again (a restart on a new port). On a
signed link a datagram that is one unsigned frame (not in ACCEPT_UNSIGNED) is rejected from its header,
without parsing. TCP and serial links are point to point; their frames have the same per-poll budget
(MAX_FRAMES_PER_POLL).
"""

from __future__ import annotations

import errno
import math
import os
import secrets
import socket
import struct
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from typing import Any

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

from gcs.mission import MissionError
from protocol.camera import LensRange, ZoomType, encode_zoom
from protocol.frames import ned_to_enu
from protocol.geodesy import GeoOrigin, geodetic_to_enu
from protocol.links import LinkSyntaxError, parse_link
from protocol.mavlink import (
    GCS_HEARTBEAT_PERIOD,
    GCS_SYSID,
    SIGNING_KEY_BYTES,
    GcsHeartbeat,
    MavCmd,
    MavResult,
    SigningKeyError,
    install_signing,
    load_signing_keys,
    signing_timestamp,
    velocity_setpoint,
)
from protocol.px4 import Px4Mode
from protocol.wire import parse_datagram, send

from .tlog import TlogWriter

GCS_COMPID = mav.MAV_COMP_ID_MISSIONPLANNER  # what ground stations use
LANDED_ON_GROUND = mav.MAV_LANDED_STATE_ON_GROUND
LANDED_IN_AIR = mav.MAV_LANDED_STATE_IN_AIR
# SYS_STATUS bits a vehicle needs healthy to fly a coverage mission: gyro, accel, mag, baro, GPS.
REQUIRED_SENSORS = (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                    | mav.MAV_SYS_STATUS_SENSOR_3D_MAG | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                    | mav.MAV_SYS_STATUS_SENSOR_GPS)

EventSink = Callable[..., None]  # (kind, message, agent=None, **extra)
REJECT_EVENT_PERIOD = 5.0  # [s wall] at most one mavlink_rejected event per link this often
MAX_DATAGRAMS_PER_POLL = 1000  # the vehicle's datagrams read per UDP connection and poll (its own budget)
MAX_FRAMES_PER_POLL = 2000  # messages read per TCP or serial connection and poll
STRANGER_READS_PER_POLL = 256  # datagrams from other addresses read (unparsed, counted) per pinned link and poll
RELEARN_AFTER = 2.0  # [s run clock] a pinned link whose vehicle is silent this long looks for it at a new address
PINNED_RCVBUF = 1 << 20  # [bytes] asked for the pinned socket's receive buffer (the kernel caps it at rmem_max)
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)  # Linux: each datagram carries the socket's count of drops
ACCEPT_UNSIGNED = frozenset({mav.MAVLINK_MSG_ID_RADIO_STATUS})  # what a radio sends and cannot sign
SERIAL_QUEUE_MAX = 4096  # [bytes] queued per serial link while the device takes no more; beyond: frames dropped
SERIAL_EVENT_PERIOD = 5.0  # [s wall] at most one serial_dropped event per link this often


class LinkError(RuntimeError):
    """A vehicle that cannot be reached or refuses what the mission needs; the message names it."""


class ListenOnly(LinkError):
    """Something was about to be sent on a listen-only (shadow) link."""


def _refuse_write(buf) -> None:
    raise ListenOnly(f"{len(buf)} bytes not sent: the link is listen-only (shadow mode)")


class SerialConnection(mavutil.mavserial):
    """pymavlink's serial connection, with writes that never block: each frame is written whole or queued
    (up to SERIAL_QUEUE_MAX bytes, finished before the next one, so the device only ever gets whole frames),
    and dropped whole, counted, when the queue is full (the device does not take what is sent: a radio
    slower than the traffic). `flush()` writes what is queued (Links.poll does, on every poll)."""

    def __init__(self, device: str, baud: int, **kwargs: Any):
        self._queue: deque[bytes] = deque()
        self._queue_off = 0
        self.queued_bytes = 0
        self.written_bytes = 0
        self.dropped = 0  # frames dropped whole: the queue was full
        self.dropped_bytes = 0
        self.error: str | None = None  # the last write error (cleared by a write that works)
        super().__init__(device, baud=baud, **kwargs)
        os.set_blocking(self.port.fileno(), False)

    def write(self, buf: Any) -> int:
        data = bytes(buf)
        if self.queued_bytes + len(data) > SERIAL_QUEUE_MAX:
            self.flush()
            if self.queued_bytes + len(data) > SERIAL_QUEUE_MAX:
                self.dropped += 1
                self.dropped_bytes += len(data)
                return 0
        self._queue.append(data)
        self.queued_bytes += len(data)
        self.flush()
        return len(data)

    def flush(self) -> None:
        fd = self.port.fileno() if self.port.is_open else None
        while self._queue and fd is not None:
            head = self._queue[0]
            try:
                n = os.write(fd, memoryview(head)[self._queue_off:])
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                if exc.errno == errno.EAGAIN:
                    return
                self.error = f"write failed: {exc}"
                self.dropped += len(self._queue)
                self.dropped_bytes += self.queued_bytes - self._queue_off
                self._queue.clear()
                self._queue_off = self.queued_bytes = 0
                return
            self.error = None
            self.written_bytes += n
            self._queue_off += n
            self.queued_bytes -= n
            if self._queue_off >= len(head):
                self._queue.popleft()
                self._queue_off = 0


class UdpGuard:
    """Who a UDP connection hears: until every vehicle of the link has sent a valid frame (signed with its
    key when signing is on) from one address, every datagram is parsed (at most MAX_DATAGRAMS_PER_POLL a
    poll); from then on the link is pinned to that address: a second socket bound to the same local
    address and `connect()`ed to the vehicle's, to which the kernel hands the vehicle's datagrams only.
    Whatever anyone else sends lands on the connection's own socket, where at most
    STRANGER_READS_PER_POLL datagrams a poll are read, counted and dropped unparsed (`strangers`), and the
    rest are dropped by the kernel when its buffer is full (`overflow`, the socket's SO_RXQ_OVFL count).
    So a flood costs a poll a bounded, small amount of work and cannot crowd the vehicle's datagrams out
    of a full buffer. A pinned link whose vehicle has been silent RELEARN_AFTER s (a vehicle restarted
    on a new port) parses what lands on the connection's socket again (within the strangers' budget) and
    moves the pin to the address a valid frame of its vehicles comes from. Sends go out of the
    connection's socket as before (same local address: the vehicle sees one peer)."""

    def __init__(self, conn: Any, sysids: Iterable[int]):
        self.conn = conn
        self.sysids = set(sysids)
        self.heard: dict[int, tuple[str, int]] = {}  # sysid -> address of its last valid frame (before the pin)
        self.peer: tuple[str, int] | None = None  # the vehicle's address once pinned
        self.pinned: socket.socket | None = None
        self.last_genuine = -math.inf  # [s run clock] the last valid frame of the vehicle from the peer
        self.strangers = 0  # datagrams from other addresses read and dropped unparsed
        self.overflow = 0  # datagrams the kernel dropped on the connection's socket (its buffer full)
        self.moves = 0  # times the pin moved to a new address
        self.reported = (0, -math.inf)  # (strangers + overflow at the last event, wall time of it)
        if sys.platform.startswith("linux"):
            try:
                conn.port.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
            except OSError:
                pass
        # (pymavlink sets SO_REUSEADDR on a udpin socket; a udpout one needs it before its first send
        # binds it, so that the pinned socket can share its port)
        conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)

    @property
    def dropped(self) -> int:
        return self.strangers + self.overflow

    def heard_valid(self, sysid: int, addr: tuple[str, int], t: float) -> bool:
        """A valid frame of sysid (one of the link's) came from addr (on the connection's socket). True
        when the link is to be pinned (or moved) to addr now: every vehicle of the link heard from it."""
        self.heard[sysid] = addr
        return self.sysids <= set(self.heard) and set(self.heard.values()) == {addr} and addr != self.peer

    def pin(self, addr: tuple[str, int], t: float) -> None:
        """From now on the vehicle's datagrams come from addr only, on a socket of their own."""
        local = self.conn.port.getsockname()
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, PINNED_RCVBUF)
            except OSError:
                pass
            s.bind(local)
            s.connect(addr)
            s.setblocking(False)
        except BaseException:
            s.close()
            raise
        os.set_inheritable(s.fileno(), False)
        if self.pinned is not None:
            self.pinned.close()
            self.moves += 1
        self.pinned, self.peer, self.last_genuine = s, addr, t
        self.heard = {}
        if self.conn.udp_server:  # answer the vehicle only
            self.conn.clients = {addr}
            self.conn.clients_last_alive = {addr: time.time()}

    def relearning(self, t: float) -> bool:
        """Pinned, and the vehicle silent so long that it may have moved."""
        return self.pinned is not None and t - self.last_genuine > RELEARN_AFTER

    def read_stranger(self) -> tuple[bytes, tuple[str, int]] | None:
        """One datagram from the connection's own socket (its drop count noted), or None."""
        try:
            data, anc, _flags, addr = self.conn.port.recvmsg(65535, socket.CMSG_SPACE(4))
        except (BlockingIOError, InterruptedError):
            return None
        except OSError:  # ICMP port unreachable for an earlier send
            return b"", ("", 0)
        for level, kind, value in anc:
            if level == socket.SOL_SOCKET and kind == SO_RXQ_OVFL and len(value) >= 4:
                self.overflow = max(self.overflow, struct.unpack("=I", value[:4])[0])
        return data, addr

    def close(self) -> None:
        if self.pinned is not None:
            self.pinned.close()
            self.pinned = None


def connection_key(url: str) -> str:
    """What identifies the physical link of a link string: a serial device whatever its spelling (one radio,
    one connection), else the string itself."""
    try:
        link = parse_link(url)
    except LinkSyntaxError:
        return url
    return link.key if link.is_serial else url


def open_connection(url: str):
    """A pymavlink connection for a link string: any form protocol.links parses (MAVSDK's udpin:// udp://
    udpout:// tcp:// serial://, pymavlink's and MAVProxy's udpin: udpout: tcp: tcpin: /dev/X,BAUD, and
    serial:DEVICE[:BAUD]). A string that is not a link, or a link that cannot be opened, is a LinkError."""
    try:
        link = parse_link(url)
    except LinkSyntaxError as exc:
        raise LinkError(f"mavlink = {url!r}: {exc.why}") from None
    try:
        if link.is_serial:  # mavserial itself: mavlink_connection reads a device path with ':' in it as UDP
            mavutil.set_dialect("common")
            assert link.device is not None and link.baud is not None
            conn = SerialConnection(link.device, link.baud, source_system=GCS_SYSID, source_component=GCS_COMPID)
            if link.flow_control:
                conn.set_rtscts(True)
            return conn
        return mavutil.mavlink_connection(link.pymavlink(), source_system=GCS_SYSID, source_component=GCS_COMPID,
                                          dialect="common")
    except ImportError as exc:  # pyserial is a dependency (pyproject.toml); a broken install says so here
        raise LinkError(f"mavlink = {url!r}: serial links need pyserial ({exc})") from exc
    except OSError as exc:  # includes serial.SerialException: no such device, permission denied, busy
        raise LinkError(f"mavlink = {url!r} ({link}): cannot open: {exc}") from exc


def signing_keys_for(settings: Any, n: int, *, sim: bool = False, unsigned: bool = False) -> list[bytes] | None:
    """The signing key of each of the n agents: from `[vehicles] signing_keys` (one file per agent) or
    `signing_key` (one file for all); with `sim` and no key configured, a throw-away key for this run only
    (so `gcs run --sim` flies signed links); None: signing off (always with `sim` and `unsigned`). Key files
    are checked (a regular file of this user, no access for group or others, one 32-byte key); a bad one
    raises MissionError naming the key."""
    if sim and unsigned:
        return None
    per_agent = list(getattr(settings, "signing_keys", ()) or ())
    one = getattr(settings, "signing_key", "") or ""
    paths = per_agent or ([one] * n if one else [])
    if not paths:
        return [secrets.token_bytes(SIGNING_KEY_BYTES)] * n if sim else None
    keys: list[bytes] = []
    cache: dict[str, bytes] = {}
    for k, path in enumerate(paths):
        name = f"vehicles.signing_keys[{k}]" if per_agent else "vehicles.signing_key"
        if path not in cache:
            try:
                found = load_signing_keys(path)
            except SigningKeyError as exc:
                raise MissionError(f"{name} = {path!r}: {exc}") from None
            if len(found) != 1:
                raise MissionError(f"{name} = {path!r}: {len(found)} keys in the file, expected one")
            cache[path] = found[0]
        keys.append(cache[path])
    return keys


def _lone_unsigned(data: bytes) -> bool:
    """The datagram is one whole unsigned MAVLink 2 frame of a message that must be signed (not in
    ACCEPT_UNSIGNED): what a signed link rejects, told from its header alone (a flood's usual datagram)."""
    return (len(data) >= 12 and data[0] == 0xFD and not data[2] & 1 and len(data) == 12 + data[1]
            and (data[7] | data[8] << 8 | data[9] << 16) not in ACCEPT_UNSIGNED)


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _ack_is_ours(msg) -> bool:
    """A COMMAND_ACK that answers this supervisor: MAVLink 2's target_system / target_component (PX4 and
    agent-sim fill them with the requester's ids) are ours or unset (0: a MAVLink 1 ack, an autopilot that
    leaves them out). Behind a router (MAVProxy hands every vehicle message to every output) the acks of
    another station's commands (QGroundControl, MAVProxy itself as 255:230) arrive here too, and must not
    be taken for the answer to ours. A station with our own ids (255:190) cannot be told apart."""
    target_system = getattr(msg, "target_system", 0) or 0
    target_component = getattr(msg, "target_component", 0) or 0
    return target_system in (0, GCS_SYSID) and target_component in (0, GCS_COMPID)


@dataclass
class Telemetry:
    """The newest telemetry of one vehicle. Times `t_*` on the run's clock [s], `wall_*` time.monotonic()."""

    heartbeat_t: float | None = None
    mode: Px4Mode | None = None
    custom_mode: int = 0
    armed: bool = False
    sensors_ok: bool | None = None
    landed_state: int | None = None
    local_ned: np.ndarray | None = None  # (6,) x, y, z, vx, vy, vz in the vehicle's local NED [m, m/s]
    local_t: float | None = None
    local_wall: float = 0.0
    local_seq: int = 0
    global_lla: np.ndarray | None = None  # (3,) lat, lon [deg], alt [m AMSL]
    camera_focal: float | None = None  # [mm] from CAMERA_INFORMATION / CAMERA_SETTINGS
    camera_t: float | None = None
    sensor_size: tuple[float, float] | None = None  # [mm] from CAMERA_INFORMATION
    camera_info: bool = False
    rejected: dict[str, int] = field(default_factory=dict)


class Vehicle:
    """One vehicle: its telemetry, its command acks, and the messages we send it."""

    def __init__(self, index: int, agent_id: int, sysid: int, url: str, conn, *, autopilot: int, camera: int,
                 lens: LensRange, origin: GeoOrigin, events: EventSink):
        self.index, self.agent_id, self.sysid, self.url, self.conn = index, agent_id, sysid, url, conn
        self.autopilot, self.camera = autopilot, camera
        self.lens, self.origin, self.events = lens, origin, events
        self.tel = Telemetry()
        self.acks: dict[tuple[int, int], tuple[int, int]] = {}  # (compid, command) -> (result, serial)
        self._ack_serial = 0
        self.offset: np.ndarray | None = None  # world ENU of the local NED origin [m]
        self._world: tuple | None = None  # (local_ned, offset, world()) of the last world() computed
        self.active = True  # part of the formation
        self.listen_only = False  # shadow mode: every send raises (`Links(listen_only=True)`)
        self.tlog_held: Callable[[], AbstractContextManager[Any]] = nullcontext  # the run's TlogWriter.held

    # --- receiving ---------------------------------------------------------------------------------
    def _reject(self, kind: str, why: str) -> None:
        n = self.tel.rejected.get(kind, 0) + 1
        self.tel.rejected[kind] = n
        if n == 1 or n % 100 == 0:
            self.events("bad_telemetry", f"{kind} from system {self.sysid} rejected ({why}); {n} so far",
                        agent=self.agent_id, count=n)

    def on_message(self, msg, t: float) -> None:
        kind = msg.get_type()
        comp = msg.get_srcComponent()
        tel = self.tel
        if comp == self.autopilot:
            if kind == "HEARTBEAT":
                tel.heartbeat_t = t
                tel.armed = bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
                tel.custom_mode = msg.custom_mode
                try:
                    tel.mode = Px4Mode.from_custom_mode(msg.custom_mode)
                except ValueError:
                    tel.mode = None
            elif kind == "LOCAL_POSITION_NED":
                v = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
                if not _finite(*v):
                    self._reject(kind, "non-finite position or velocity")
                    return
                tel.local_ned = np.array(v, dtype=float)
                tel.local_t, tel.local_wall = t, time.monotonic()
                tel.local_seq += 1
            elif kind == "GLOBAL_POSITION_INT":
                tel.global_lla = np.array([msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3])
            elif kind == "SYS_STATUS":
                present, health = msg.onboard_control_sensors_present, msg.onboard_control_sensors_health
                tel.sensors_ok = (present & REQUIRED_SENSORS) == REQUIRED_SENSORS and \
                    (health & REQUIRED_SENSORS) == REQUIRED_SENSORS
            elif kind == "EXTENDED_SYS_STATE":
                tel.landed_state = msg.landed_state
        if comp == self.camera:
            if kind == "CAMERA_INFORMATION":
                if not _finite(msg.focal_length, msg.sensor_size_h, msg.sensor_size_v) or msg.focal_length <= 0:
                    self._reject(kind, "non-finite or non-positive focal length or sensor size")
                    return
                tel.camera_focal, tel.camera_t, tel.camera_info = float(msg.focal_length), t, True
                tel.sensor_size = (float(msg.sensor_size_h), float(msg.sensor_size_v))
            elif kind == "CAMERA_SETTINGS":
                if not _finite(msg.zoomLevel):
                    self._reject(kind, "non-finite zoomLevel")
                    return
                tel.camera_focal, tel.camera_t = self.lens.from_percent(float(msg.zoomLevel)), t
        if kind == "COMMAND_ACK" and _ack_is_ours(msg):
            self._ack_serial += 1
            self.acks[(comp, msg.command)] = (msg.result, self._ack_serial)

    # --- derived state -----------------------------------------------------------------------------
    def calibrate(self) -> bool:
        """Fix the world position of the local NED origin from GLOBAL_POSITION_INT about the world origin."""
        if self.tel.local_ned is None or self.tel.global_lla is None:
            return False
        self.offset = geodetic_to_enu(self.tel.global_lla, self.origin) - ned_to_enu(self.tel.local_ned[:3])
        return True

    def world(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(position, velocity) in world ENU [m, m/s], or None before the first valid telemetry. Read-only
        arrays, computed once per LOCAL_POSITION_NED (a step asks several times)."""
        ned, offset = self.tel.local_ned, self.offset
        if ned is None or offset is None:
            return None
        memo = self._world
        if memo is not None and memo[0] is ned and memo[1] is offset:
            return memo[2]
        pos, vel = offset + ned_to_enu(ned[:3]), ned_to_enu(ned[3:])
        pos.flags.writeable = vel.flags.writeable = False
        self._world = (ned, offset, (pos, vel))
        return pos, vel

    def heartbeat_age(self, t: float) -> float:
        return math.inf if self.tel.heartbeat_t is None else t - self.tel.heartbeat_t

    # --- sending -----------------------------------------------------------------------------------
    def ack_marker(self, compid: int, cmd: int) -> int:
        return self.acks.get((compid, cmd), (0, 0))[1]

    def _refuse_in_shadow(self, what: str) -> None:
        if self.listen_only:
            raise ListenOnly(f"agent {self.agent_id}: {what} not sent: the links are listen-only (shadow mode)")

    def send_command(self, cmd: int, params: Iterable[float] = (), compid: int | None = None,
                     confirmation: int = 0) -> None:
        self._refuse_in_shadow(f"command {int(cmd)}")
        p = [float(x) for x in params] + [0.0] * 7
        mav = self.conn.mav
        send(mav, mav.command_long_encode(self.sysid, self.autopilot if compid is None else compid, int(cmd),
                                          confirmation, *p[:7]))

    def send_velocity(self, v_enu: np.ndarray, time_boot_ms: int = 0) -> None:
        """One velocity-only SET_POSITION_TARGET_LOCAL_NED (world ENU in, NED on the wire)."""
        self._refuse_in_shadow("velocity setpoint")
        sp = velocity_setpoint(v_enu)
        mav = self.conn.mav
        send(mav, mav.set_position_target_local_ned_encode(time_boot_ms & 0xFFFFFFFF, self.sysid, self.autopilot,
                                                           **sp.as_kwargs()))

    def send_zoom(self, focal: float) -> None:
        """MAV_CMD_SET_CAMERA_ZOOM with a focal length [mm] (zoom type 3) to the camera component."""
        p1, p2 = encode_zoom(ZoomType.FOCAL_LENGTH, self.lens.clamp(float(focal)))
        self.send_command(MavCmd.SET_CAMERA_ZOOM, (p1, p2), compid=self.camera)

    def send_setpoint(self, v_enu: np.ndarray, time_boot_ms: int, focal: float) -> None:
        """A control step's two messages, `send_velocity` then `send_zoom`, in one datagram on a UDP link
        (a datagram may hold several whole frames; PX4, agent-sim and pymavlink parse them all): one system
        call and one wake-up of the receiver instead of two. On other links (serial: each frame written or
        dropped whole; TCP) they go out one by one as before. Each frame is signed and goes to the tlog as
        when sent alone."""
        self._refuse_in_shadow("setpoint")
        conn = self.conn
        if not isinstance(conn, mavutil.mavudp):
            self.send_velocity(v_enu, time_boot_ms)
            self.send_zoom(focal)
            return
        mav_ = conn.mav
        out, corked = mav_.file, _Corked()
        mav_.file = corked  # pymavlink's MAVLink.send writes each packed frame to .file (the connection)
        try:
            with self.tlog_held():
                self.send_velocity(v_enu, time_boot_ms)
                self.send_zoom(focal)
        finally:
            mav_.file = out
        out.write(b"".join(corked.frames))


class _Corked:
    """Collects the frames pymavlink writes, to send them in one datagram."""

    __slots__ = ("frames",)

    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, buf: Any) -> None:
        self.frames.append(bytes(buf))


class Links:
    """All vehicle links of a run. `poll()` drains every connection without blocking."""

    def __init__(self, specs: list[tuple[int, int, str]], *, tlog: TlogWriter | None, autopilot: int, camera: int,
                 lens: LensRange, origin: GeoOrigin, events: EventSink, signing_keys: list[bytes] | None = None,
                 listen_only: bool = False):
        """specs: (agent id, system id, link string) per agent, in mission order; signing_keys: None (signing
        off) or one 32-byte key per agent; listen_only: shadow mode, not one byte goes out (no GCS heartbeat
        either, so that the supervisor never stands in for the pilot's ground station in PX4's data-link-loss
        check): every connection's write raises `ListenOnly`."""
        self.tlog = tlog
        self.listen_only = listen_only
        self.events = events
        self.conns: dict[str, Any] = {}
        self.by_conn: dict[str, dict[int, Vehicle]] = {}
        self.vehicles: list[Vehicle] = []
        self.signed = signing_keys is not None
        self.rejected = 0  # frames dropped for want of a valid signature, all connections
        self._rejects: dict[str, list] = {}  # link string -> [count, count at the last event, wall time of it]
        self._serial_seen: dict[str, list] = {}  # serial link -> [dropped at the last event, wall time of it, error]
        self.guards: dict[str, UdpGuard] = {}  # UDP link string -> who its connection hears
        self._closed_strangers = 0  # strangers' datagrams counted by guards already closed
        if signing_keys is not None and len(signing_keys) != len(specs):
            raise LinkError(f"{len(signing_keys)} signing keys for {len(specs)} agents")
        try:
            for k, (agent_id, sysid, given) in enumerate(specs):
                url = connection_key(given)  # a serial device is one connection whatever its spelling
                if url not in self.conns:
                    conn = open_connection(given)
                    if listen_only:
                        conn.write = _refuse_write  # pymavlink sends everything through the connection's write
                    if tlog is not None:
                        conn.mav.set_send_callback(self._sent)
                    if signing_keys is not None:
                        install_signing(conn.mav, signing_keys[k], link_id=len(self.conns) % 256,
                                        accept_unsigned=ACCEPT_UNSIGNED)
                    self.conns[url] = conn
                    self.by_conn[url] = {}
                elif signing_keys is not None and self.conns[url].mav.signing.secret_key != signing_keys[k]:
                    raise LinkError(f"agent {agent_id} shares the link {url} with another agent but not its signing "
                                    "key: one link, one key")
                v = Vehicle(k, agent_id, sysid, given, self.conns[url], autopilot=autopilot, camera=camera, lens=lens,
                            origin=origin, events=events)
                v.listen_only = listen_only
                if tlog is not None:
                    v.tlog_held = tlog.held
                self.by_conn[url][sysid] = v
                self.vehicles.append(v)
            self.guards = {url: UdpGuard(conn, self.by_conn[url]) for url, conn in self.conns.items()
                           if isinstance(conn, mavutil.mavudp)}
        except BaseException:
            self.close()
            raise
        if self.signed:
            events("signing", f"MAVLink 2 signing on ({len(self.conns)} link(s)): everything sent is signed; unsigned, "
                   "badly signed and replayed frames from the vehicles are rejected", links=len(self.conns))
        else:
            events("signing", "MAVLink 2 signing off: anyone who reaches a vehicle's MAVLink port can command it "
                   "([vehicles] signing_key)", links=len(self.conns))
        self.received = 0
        self.heartbeats = 0  # GCS HEARTBEATs sent, all connections
        self._heartbeat = GcsHeartbeat().as_args()
        self._heartbeat_t: dict[str, float] = {}  # link string -> run clock [s] of its last heartbeat

    def _sent(self, msg) -> None:
        if self.tlog is not None:
            self.tlog.write(msg.get_msgbuf())

    def poll(self, t: float) -> int:
        """Read everything waiting on every connection; returns the number of messages."""
        if self.tlog is None:
            return self._poll(t)
        with self.tlog.held():  # the poll's frames reach the tlog in one write
            return self._poll(t)

    def _poll(self, t: float) -> int:
        n = 0
        now_ts = signing_timestamp() if self.signed else 0
        for url, conn in self.conns.items():
            table = self.by_conn[url]
            if self.signed:  # the signing clock never falls behind the wall clock (pymavlink adds 1 per frame)
                conn.mav.signing.timestamp = max(int(conn.mav.signing.timestamp), now_ts)
            if isinstance(conn, mavutil.mavudp):
                n += self._poll_udp(url, conn, table, t)
                continue
            serial = isinstance(conn, SerialConnection)
            if serial:
                conn.flush()
            for _ in range(MAX_FRAMES_PER_POLL):  # the vehicle's own budget: a chatty one cannot hold the run
                try:
                    msg = conn.recv_msg()
                except (OSError, ValueError) as exc:  # a refused datagram, a garbled frame, a device gone
                    if serial:
                        self._serial_error(url, f"read failed: {exc}")
                    else:
                        self.events("link_error", f"{url}: {exc}")
                    break
                if msg is None:
                    break
                if self._use(url, conn, table, msg, t):
                    n += 1
            if serial:
                self._serial_report(url, conn)
        self.received += n
        self.send_heartbeats(t)
        return n

    def _serial_error(self, url: str, why: str | None) -> None:
        """A serial link's failure (why) or recovery (None), each reported once."""
        rec = self._serial_seen.setdefault(url, [0, -math.inf, None])
        if why == rec[2]:
            return
        if why is not None:
            self.events("link_error", f"{url}: {why}")
        elif rec[2] is not None:
            self.events("link_error", f"{url}: works again")
        rec[2] = why

    def _serial_report(self, url: str, conn: SerialConnection) -> None:
        """What the supervisor could not send on a serial link: a serial_dropped event at most every
        SERIAL_EVENT_PERIOD s; a write error once."""
        rec = self._serial_seen.setdefault(url, [0, -math.inf, None])
        if conn.error is not None:
            self._serial_error(url, conn.error)
        now = time.monotonic()
        if conn.dropped > rec[0] and now - rec[1] >= SERIAL_EVENT_PERIOD:
            new, rec[0], rec[1] = conn.dropped - rec[0], conn.dropped, now
            agent = next(iter(self.by_conn[url].values())).agent_id if len(self.by_conn[url]) == 1 else None
            self.events("serial_dropped", f"{url}: {new} frame(s) to the vehicle dropped: the device takes no more "
                        f"(at {conn.baud} baud it carries {int(conn.baud) // 10} bytes/s); {conn.dropped} so far",
                        agent=agent, count=conn.dropped, bytes=conn.dropped_bytes)

    def _use(self, url: str, conn, table: dict[int, Vehicle], msg, t: float) -> bool:
        """One parsed message: a rejected (unsigned, badly signed, replayed) frame is counted; a valid one
        goes to the tlog and to its vehicle. True if it was valid."""
        if msg.get_type() == "BAD_DATA":
            if str(getattr(msg, "reason", "")).startswith("Invalid signature"):
                self._rejected(url, conn, msg)
            return False
        if self.tlog is not None:
            self.tlog.write(msg.get_msgbuf())
        v = table.get(msg.get_srcSystem())
        if v is not None:
            v.on_message(msg, t)
        return True

    def _poll_udp(self, url: str, conn, table: dict[int, Vehicle], t: float) -> int:
        """A UDP connection, one datagram at a time (pymavlink's recv_msg cannot say which address a message
        came from), through its `UdpGuard`: before the pin every datagram is parsed (at most
        MAX_DATAGRAMS_PER_POLL); once pinned, the vehicle's socket is drained within that budget and at most
        STRANGER_READS_PER_POLL datagrams of others are read and dropped unparsed, counted."""
        g = self.guards[url]
        n = 0
        if g.pinned is None:
            for _ in range(MAX_DATAGRAMS_PER_POLL):
                got = g.read_stranger()
                if got is None:
                    break
                if got[0]:
                    n += self._datagram(url, conn, table, g, *got, t)
            self._report_strangers(url, g)
            return n
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            sock = g.pinned
            if sock is None:
                break
            try:
                data = sock.recv(65535)
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:  # ICMP port unreachable for an earlier send: nobody there now
                continue
            except OSError as exc:
                self.events("link_error", f"{url}: {exc}")
                break
            assert g.peer is not None
            n += self._datagram(url, conn, table, g, data, g.peer, t)
        relearn = g.relearning(t)
        for _ in range(STRANGER_READS_PER_POLL):
            got = g.read_stranger()
            if got is None:
                break
            data, addr = got
            if not data:
                continue
            if addr == g.peer or relearn:  # the vehicle's, queued before the pin; or a vehicle gone quiet
                n += self._datagram(url, conn, table, g, data, addr, t)
            else:
                g.strangers += 1
        self._report_strangers(url, g)
        return n

    def _datagram(self, url: str, conn, table: dict[int, Vehicle], g: UdpGuard, data: bytes, addr: tuple[str, int],
                  t: float) -> int:
        """One datagram from addr, parsed: its valid frames used; a valid frame of one of the link's vehicles
        from an address it is not pinned to may pin (or move) it there. Returns the valid messages."""
        if self.signed and _lone_unsigned(data):  # what parsing would reject, for a fraction of its cost
            self._rejected(url, conn, None, why="unsigned", src=data[5])
            return 0
        if conn.first_byte:
            conn.auto_mavlink_version(data)
        mav_ = conn.mav
        try:
            msgs = parse_datagram(mav_, data)
        except Exception as exc:  # pymavlink raises a variety of errors on hostile input
            msgs = []
            self.events("link_error", f"{url}: unparseable datagram from {addr}: {exc}")
        # A datagram holds whole frames: whatever is left of one does not continue in the next.
        mav_.buf, mav_.buf_index, mav_.expected_length = bytearray(), 0, 8
        n = 0
        ours: int | None = None
        # (not pymavlink's post_message: its per-system message table and loss counts are read by nobody
        # here; 2.6 us a message, about 0.4 ms of a 32-vehicle control step)
        for msg in msgs:
            if self._use(url, conn, table, msg, t):
                n += 1
                if msg.get_srcSystem() in table:
                    ours = msg.get_srcSystem()
        if ours is None:
            return n
        if addr == g.peer:
            g.last_genuine = t
        elif g.heard_valid(ours, addr, t):
            moved = g.pinned is not None
            try:
                g.pin(addr, t)
            except OSError as exc:
                self.events("link_error", f"{url}: cannot listen to {addr[0]}:{addr[1]} alone: {exc}")
                return n
            agent = next(iter(table.values())).agent_id if len(table) == 1 else None
            self.events("mavlink_pinned", f"{url}: system(s) {', '.join(map(str, sorted(table)))} "
                        + ("moved to" if moved else "heard at") + f" {addr[0]}:{addr[1]}: from now on only that "
                        "address's datagrams are parsed; others are counted and dropped unread", agent=agent,
                        peer=f"{addr[0]}:{addr[1]}", moved=moved)
        if conn.udp_server and g.pinned is None:
            conn.clients.add(addr)
            conn.clients_last_alive[addr] = time.time()
        return n

    @property
    def strangers(self) -> int:
        """Datagrams from addresses other than their vehicle's, dropped unparsed (all links; with the kernel's
        drops on the links' sockets)."""
        return self._closed_strangers + sum(g.dropped for g in self.guards.values())

    def _report_strangers(self, url: str, g: UdpGuard, force: bool = False) -> None:
        """A `mavlink_strangers` event when datagrams from other addresses were dropped: at once for the
        first, then at most every REJECT_EVENT_PERIOD s per link (`force`: now, if any are new)."""
        total = g.dropped
        last, when = g.reported
        now = time.monotonic()
        if total <= last or not (force or now - when >= REJECT_EVENT_PERIOD):
            return
        g.reported = (total, now)
        table = self.by_conn.get(url, {})
        agent = next(iter(table.values())).agent_id if len(table) == 1 else None
        peer = f"{g.peer[0]}:{g.peer[1]}" if g.peer else "not heard yet"
        self.events("mavlink_strangers", f"{url}: {total - last} datagram(s) from addresses other than the "
                    f"vehicle's ({peer}) dropped unparsed; {total} so far on this link ({g.strangers} read and "
                    f"counted, {g.overflow} dropped by the kernel with the socket's buffer full)", agent=agent,
                    count=total, read=g.strangers, overflow=g.overflow, peer=peer)

    def _rejected(self, url: str, conn, msg, why: str | None = None, src: int | None = None) -> None:
        """One frame rejected for want of a valid signature: `msg` (a BAD_DATA), or `why` and `src` (system
        id) of a frame refused before parsing."""
        self.rejected += 1
        if why is None:
            why = getattr(conn.mav, "signature_error", None) or "invalid signature"
            data = bytes(getattr(msg, "data", b"") or b"")
            src = data[5] if len(data) > 6 and data[0] == 0xFD else (data[3] if len(data) > 4 else None)
        rec = self._rejects.setdefault(url, [0, 0, -math.inf])
        rec[0] += 1
        now = time.monotonic()
        if now - rec[2] >= REJECT_EVENT_PERIOD:
            new, rec[1], rec[2] = rec[0] - rec[1], rec[0], now
            agent = next(iter(self.by_conn[url].values())).agent_id if len(self.by_conn[url]) == 1 else None
            self.events("mavlink_rejected", f"{url}: {new} MAVLink frame(s) rejected (signing is on): {why}, the last "
                        f"from system {src}; {rec[0]} so far on this link", agent=agent, count=rec[0], why=why,
                        sysid=src)

    def send_heartbeats(self, t: float, force: bool = False) -> int:
        """A GCS HEARTBEAT on every connection whose last one is GCS_HEARTBEAT_PERIOD old (run clock t [s];
        `force`: on all). A `udpin` link answers the addresses it has heard from, so it starts once the
        vehicle's first message has arrived. Returns the number sent (none when listen-only)."""
        n = 0
        if self.listen_only:
            return 0
        for url, conn in self.conns.items():
            last = self._heartbeat_t.get(url, -math.inf)
            # (a run clock stepped in lockstep lands on the period up to rounding: not a step later for that)
            if not (force or t - last >= GCS_HEARTBEAT_PERIOD - 1e-6 or t < last):
                continue
            if getattr(conn, "udp_server", False) and not (getattr(conn, "clients", None)
                                                            or getattr(conn, "last_address", None)):
                continue  # a udpin link that has heard nobody yet has nowhere to send
            self._heartbeat_t[url] = t
            try:
                conn.mav.heartbeat_send(*self._heartbeat)
                n += 1
            except OSError as exc:  # a refused datagram, a serial port gone: the link checks report the rest
                self.events("link_error", f"{url}: GCS heartbeat not sent: {exc}")
        self.heartbeats += n
        return n

    def close(self) -> None:
        for url, g in self.guards.items():
            try:
                g.read_stranger()  # (the kernel's drop count comes with a datagram)
                self._report_strangers(url, g, force=True)
            except Exception:
                pass
            g.close()
            self._closed_strangers += g.dropped  # the links' total stays readable after they close
        self.guards = {}
        for conn in self.conns.values():
            try:
                conn.close()
            except OSError:
                pass
        self.conns = {}


def command_all(links: Links, clock, vehicles: list[Vehicle], cmd: int, params: Iterable[float] = (), *,
                compid: int | None = None, timeout: float = 0.5, retries: int = 3, what: str = "",
                accept: Iterable[int] = (MavResult.ACCEPTED,), poll_dt: float = 0.01) -> dict[int, int | None]:
    """Send a COMMAND_LONG to each vehicle and wait for its COMMAND_ACK from (sysid, compid), retrying up
    to `retries` attempts of `timeout` [s] each (run clock). Returns sysid -> MAV_RESULT (None: no answer).
    Vehicles whose ack is not in `accept` are retried too (e.g. OFFBOARD TEMPORARILY_REJECTED)."""
    params = list(params)
    accept = set(accept)
    results: dict[int, int | None] = {v.sysid: None for v in vehicles}
    pending = list(vehicles)
    # In lockstep the answers are read after the simulator's next step, never before it: the simulator
    # answers a command as soon as it reads it, which may or may not be before this process looks, and
    # a lockstep run must not depend on which (the flight would start its mission a step earlier or later).
    lockstep = bool(getattr(clock, "lockstep", False))
    for attempt in range(retries):
        markers = {}
        for v in pending:
            c = v.autopilot if compid is None else compid
            markers[v.sysid] = v.ack_marker(c, cmd)
            v.send_command(cmd, params, compid=c, confirmation=min(attempt, 255))
        end = clock.now() + timeout
        waiting = {v.sysid for v in pending}
        while waiting:
            if lockstep:
                clock.wait(poll_dt)
            links.poll(clock.now())
            for v in pending:
                c = v.autopilot if compid is None else compid
                result, serial = v.acks.get((c, cmd), (None, 0))
                if v.sysid in waiting and serial > markers[v.sysid]:
                    results[v.sysid] = result
                    waiting.discard(v.sysid)
            if not waiting or clock.now() >= end:
                break
            if not lockstep:
                clock.wait(poll_dt)
        pending = [v for v in pending if results[v.sysid] not in accept]
        if not pending:
            break
        clock.wait(poll_dt)
    return results
