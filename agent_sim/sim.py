"""The simulator: N vehicles, their links, cameras, clock, faults and control port in one process.

Each tick (1 / tick_hz of sim time): scheduled faults, mode logic and motion of the whole fleet
(arrays), the cameras' zoom, then the telemetry that is due, the parameter lists being streamed, then
zenoh. Incoming MAVLink is read whenever it arrives (real time) or before each tick (lockstep), so in
lockstep a setpoint sent before a `step` request is always in force during that step.

Signing (`SimConfig.signing_keys`, or SETUP_SIGNING on a vehicle's USB link) and the bounds on what the
vehicles read and send are in `agent_sim.link`; the control port's token in `agent_sim.control`.

Datagrams: in lockstep (or with `SimConfig.coalesce`) a vehicle's UDP links hold back what they send and the
simulator flushes them at the end of every step (real time: every tick) and after answering what it read, so
a step's frames to one destination travel in one datagram or a few (`link.DATAGRAM_MAX`), not one each.

Faults (`SimConfig.faults`, `Fault`; the grammar protocol.simfaults'): silence and remove here; loss, latency
and jitter on each UDP link (`link.Link.faults`), position noise and bias, wind and the battery with PX4's
low-battery failsafe in `agent_sim.faults`, all in sim time and seeded (`SimConfig.fault_seed`).

A vehicle in `SimConfig.serial` has its MAVLink link on a serial device instead of UDP (`link.SerialLink`:
a pseudo-terminal made here, or an existing device), with the radio's byte budget in sim time; its file
descriptor is waited on with the sockets and read without blocking, in lockstep too.
"""

from __future__ import annotations

import logging
import math
import os
import selectors
import signal
import socket
import statistics
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as m

from protocol.geodesy import GeoOrigin
from protocol.payloads import ZoomState
from protocol.simfaults import ALL, FaultSpec, parse_what

from . import handlers, messages
from .camera import CameraBank
from .control import ControlServer
from .faults import WIND_DRAG, Impairments, LinkFaults, battery_failsafe
from .fleet import Fleet, ModeEvent
from .link import Link, LinkBase, RateLimitedLog, SerialLink, VehicleSigning
from .mission import SimMission
from .params import ParamTable
from .telemetry import STREAM_IDS, Streams, camera_heartbeat, heartbeat

__all__ = ["Fault", "SimConfig", "Simulator"]

log = logging.getLogger("agent_sim")
CAMERA_PUBLISH_PERIOD = 1.0  # [s] zoom state keep-alive on zenoh when nothing changes
CAMERA_MOVING_PERIOD = 0.2  # [s] CAMERA_SETTINGS / FOV_STATUS while the zoom moves
PARAM_STREAM_RATE = 200.0  # [PARAM_VALUE / s sim] a requested parameter list is streamed at this rate
PEER_CHECK_PERIOD = 1.0  # [s sim] how often silent heartbeat peers are dropped
USB_LINK_ID = 1  # the signing link id of the USB link (the network link is 0)


@dataclass
class Fault:
    """A fault at sim time `at` [s] (protocol.simfaults): vehicle `sysid` (0: every vehicle; not for silence
    and remove), `kind` "silence" | "remove" | "restore" | "clear" | "set" (`settings`, protocol.simfaults
    names)."""

    sysid: int
    kind: str
    at: float
    settings: dict = field(default_factory=dict)

    @classmethod
    def from_spec(cls, spec: FaultSpec, at: float | None = None) -> Fault:
        return cls(spec.who, spec.action, spec.at if at is None else at, spec.as_dict())

    def describe(self) -> str:
        who = "every vehicle" if self.sysid == ALL else f"vehicle {self.sysid}"
        what = {"silence": "silenced", "remove": "removed", "restore": "link restored (if silenced)",
                "clear": "faults cleared"}.get(self.kind)
        return f"{who} {what or ', '.join(f'{k}={v}' for k, v in self.settings.items())}"


@dataclass(frozen=True)
class SerialSpec:
    """A vehicle's MAVLink link on a serial device: `device` None = a new pseudo-terminal (its slave path is
    reported), else an existing device such as /dev/ttyUSB0; `baud` bits/s, 8N1."""

    baud: int = 57600
    device: str | None = None

    def __post_init__(self) -> None:
        if not 50 <= self.baud <= 4_000_000:
            raise ValueError(f"serial baud rate {self.baud} outside 50..4000000")
        if self.device is not None and not self.device.startswith("/"):
            raise ValueError(f"serial device {self.device!r} must be an absolute path such as /dev/ttyUSB0")


@dataclass
class SimConfig:
    mission: SimMission
    base_port: int = 14540
    gcs_port: int = 14550  # 0: no ground-station destination
    local_base_port: int = 0  # 0: each vehicle binds an ephemeral port
    speed_up: float = 1.0
    lockstep: bool = False
    tick_hz: float = 100.0
    control_port: int = 0  # 0: none (required by lockstep)
    zenoh_port: int = 0  # 0: no zenoh
    zenoh_connect: list[str] = field(default_factory=list)
    origin: GeoOrigin = field(default_factory=GeoOrigin)
    faults: list[Fault] = field(default_factory=list)
    watch_fd: int | None = None  # stop when this fd reaches EOF (the parent's end of a pipe closed)
    # MAVLink 2 signing keys: none (signing off until a key is set over USB), one for every vehicle, or one
    # per vehicle. In memory only; never printed.
    signing_keys: list[bytes] = field(default_factory=list, repr=False)
    usb_base_port: int = 0  # vehicle i's USB link (SETUP_SIGNING) on 127.0.0.1:(P+i); 0: none
    control_token: str | None = field(default=None, repr=False)  # required in every control request
    serial: dict[int, SerialSpec] = field(default_factory=dict)  # sysid -> its link on a serial device
    # Several frames per UDP datagram (link.DATAGRAM_MAX): True, False, or None = in lockstep only (in real
    # time every frame is its own datagram, as PX4 sends them).
    coalesce: bool | None = None
    fault_seed: int = 0  # seeds every random fault (agent_sim.faults): the same seed, the same lockstep run
    params: dict[str, float] = field(default_factory=dict)  # PX4 parameters at boot, every vehicle (--param)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speed_up) and 0 < self.speed_up <= 1000):
            raise ValueError(f"speed_up must be within (0, 1000], got {self.speed_up}")
        if not (math.isfinite(self.tick_hz) and 10 <= self.tick_hz <= 1000):
            raise ValueError(f"tick_hz must be within [10, 1000], got {self.tick_hz}")
        if self.lockstep and not self.control_port:
            raise ValueError("lockstep needs a control port (--control-port) to be stepped through")
        if self.watch_fd is not None:
            try:
                os.fstat(self.watch_fd)
            except OSError as e:
                raise ValueError(f"--watch-fd {self.watch_fd}: not an open file descriptor ({e})") from None
        n = self.mission.n
        if len(self.signing_keys) not in (0, 1, n):
            raise ValueError(f"{len(self.signing_keys)} signing keys for {n} vehicles: give one for all or one "
                             "per vehicle")
        if any(len(k) != 32 for k in self.signing_keys):
            raise ValueError("a signing key is 32 bytes")
        if self.usb_base_port and self.usb_base_port + n - 1 > 65535:
            raise ValueError(f"usb_base_port {self.usb_base_port} + {n} vehicles runs past port 65535")
        if self.control_token is not None and not 16 <= len(self.control_token) <= 256:
            raise ValueError("the control token must be 16 to 256 characters")
        for f in self.faults:
            if not (1 <= f.sysid <= n or (f.sysid == ALL and f.kind in ("set", "clear", "restore"))):
                raise ValueError(f"fault for sysid {f.sysid}: there are vehicles 1..{n}")
        if not 0 <= self.fault_seed < 2**63:
            raise ValueError(f"fault seed {self.fault_seed} outside 0..2**63-1")
        for sysid in self.serial:
            if not 1 <= sysid <= n:
                raise ValueError(f"serial link for sysid {sysid}: there are vehicles 1..{n}")
        devices = [sp.device for sp in self.serial.values() if sp.device is not None]
        if len(set(devices)) != len(devices):
            raise ValueError("two vehicles on the same serial device: one device, one vehicle")


class Simulator:
    def __init__(self, cfg: SimConfig):
        self.cfg = cfg
        mis = cfg.mission
        n = mis.n
        self.n = n
        self.t = 0.0
        self.dt = 1.0 / cfg.tick_hz
        self.ticks = 0
        self.origin = cfg.origin
        self.warn = RateLimitedLog()
        overrides = {}
        # The vehicle must be able to fly what the mission's controller asks: raise PX4's limits if needed.
        if mis.speed is not None and mis.speed > 12.0:
            overrides["MPC_XY_VEL_MAX"] = min(mis.speed, 20.0)
        if mis.climb is not None and mis.climb > 3.0:
            overrides["MPC_Z_VEL_MAX_UP"] = min(mis.climb, 8.0)
        overrides.update(cfg.params)  # --param: as a SITL's parameter file, after the mission's
        self.params = ParamTable(n, overrides)
        self.fleet = Fleet(mis.starts, self.params)
        self.fleet.warm_up()  # compile (or load) the physics before the first tick, not during it
        self.cams = CameraBank(mis.focal, mis.lens, mis.zoom_rate, mis.r_mm)
        self.streams = Streams(n)
        self.pending_after_ack: list[Callable[[], None]] = []
        self._home_lla: list | None = None
        self.silenced = np.zeros(n, dtype=bool)
        self.imp = Impairments(n, cfg.fault_seed)
        self.fleet.wind = self.imp.wind_enu  # the same array: the wind the physics feels
        self._impaired: list[Link] = []  # the links with loss or delay (LinkFaults)
        self.faults = sorted(cfg.faults, key=lambda f: f.at)
        self.cam_hb_due = np.zeros(n)
        self.cam_pub_due = np.zeros(n)
        self.cam_moving_due = np.zeros(n)  # [s sim] camera i's state goes out no earlier than this
        self.cam_pending = np.zeros(n, dtype=bool)  # a report asked for before cam_moving_due: sent then
        self.links: list[LinkBase] = []
        self.usb: list[Link] = []
        self.coalesce = cfg.lockstep if cfg.coalesce is None else bool(cfg.coalesce)
        self._held: list[Link] = []  # the links that coalesce (flushed by flush_links)
        keys = cfg.signing_keys * n if len(cfg.signing_keys) == 1 else list(cfg.signing_keys)
        self.signing = [VehicleSigning(keys[i] if keys else None) for i in range(n)]
        self.param_next = np.full(n, -1, dtype=np.int64)  # next index of a parameter list being streamed
        self.param_credit = np.zeros(n)
        self._params_streaming = False  # some vehicle's parameter list is being streamed
        self._cam_hb_earliest = 0.0  # the earliest of cam_hb_due
        self.peers_due = 0.0
        self.sel = selectors.DefaultSelector()
        self.stop_requested = False
        self.parent_gone = False  # the watch fd reached EOF
        self._text_id = 0
        self.lateness: deque[float] = deque(maxlen=200_000)
        self.tick_cost: deque[float] = deque(maxlen=200_000)
        self.resyncs = 0
        try:
            # The control port first: the vehicles' ephemeral ports must not take a port chosen for it.
            self.control = ControlServer(cfg.control_port, token=cfg.control_token) if cfg.control_port else None
            for i in range(n):
                given = mis.client_ports[i] if mis.client_ports else None
                port = given if given else cfg.base_port + i
                dests: list[tuple[str, int]] = [("127.0.0.1", port)]
                if cfg.gcs_port:
                    dests.append(("127.0.0.1", cfg.gcs_port))
                local = cfg.local_base_port + i if cfg.local_base_port else 0
                spec = cfg.serial.get(i + 1)
                link: LinkBase
                if spec is not None:
                    link = SerialLink(i + 1, spec.baud, spec.device, clock=self._now, warn=self.warn,
                                      signing=self.signing[i])
                    log.info("vehicle %d: MAVLink on %s %s at %d baud (%d bytes/s each way)%s", i + 1,
                             "pseudo-terminal" if spec.device is None else "serial device", link.device, spec.baud,
                             spec.baud // 10, f": a client opens {link.url}" if spec.device is None else "")
                else:
                    link = Link(i + 1, dests, local, signing=self.signing[i], coalesce=self.coalesce)
                    if self.coalesce:
                        self._held.append(link)
                self.links.append(link)
                self.sel.register(link, selectors.EVENT_READ, i)
                if cfg.usb_base_port:
                    usb = Link(i + 1, [], cfg.usb_base_port + i, signing=self.signing[i], link_id=USB_LINK_ID,
                               usb=True, coalesce=self.coalesce)
                    self.usb.append(usb)
                    if self.coalesce:
                        self._held.append(usb)
                    self.sel.register(usb.sock, selectors.EVENT_READ, ("usb", i))
            if self.control:
                self.sel.register(self.control.sock, selectors.EVENT_READ, "control")
            self._wake_r, self._wake_w = socket.socketpair()
            self._wake_r.setblocking(False)
            self._wake_w.setblocking(False)
            self.sel.register(self._wake_r, selectors.EVENT_READ, "wake")
            if cfg.watch_fd is not None:
                os.set_blocking(cfg.watch_fd, False)
                self.sel.register(cfg.watch_fd, selectors.EVENT_READ, "watch")
            self.zenoh = None
            if cfg.zenoh_port:
                from .zenoh_bridge import ZenohBridge

                self.zenoh = ZenohBridge(mis.name, mis.agent_ids, cfg.zenoh_port, cfg.zenoh_connect)
        except Exception:
            self.close()
            raise

    def _now(self) -> float:
        return self.t

    def flush_links(self) -> None:
        """Send what the coalescing links hold (end of a step or tick, after answering what was read)."""
        for lk in self._held:
            if lk._held:
                lk.flush()

    @property
    def serial_links(self) -> list[SerialLink]:
        return [lk for lk in self.links if isinstance(lk, SerialLink)]

    # ----- hooks used by handlers -------------------------------------------------------------------
    def after_ack(self, fn: Callable[[], None]) -> None:
        """Run fn after the COMMAND_ACK being prepared has been sent (if the command is accepted)."""
        self.pending_after_ack.append(fn)

    def snapshot(self) -> messages.Snapshot:
        if self._home_lla is None:
            self._home_lla = messages.Snapshot.take(self.fleet, self.origin, self.t).home_lla
        return messages.Snapshot.take(self.fleet, self.origin, self.t, self._home_lla,
                                      err=self.imp.err if self.imp.any_noise else None, imp=self.imp)

    def send_heartbeat(self, i: int) -> None:
        f = self.fleet
        self.links[i].send(heartbeat(f.mode_of(i), bool(f.armed[i]), not bool(f.landed()[i])))

    def send_statustext(self, i: int, severity: int, text: str) -> None:
        """A STATUSTEXT from vehicle i's autopilot (chunked beyond 50 characters), as PX4's mavlink_log."""
        self._text_id = self._text_id % 65535 + 1
        for msg in messages.statustext(severity, text, self._text_id):
            self.links[i].send(msg)

    def on_request(self, i: int, mid: int) -> Callable[[], object] | None:
        """MAV_CMD_REQUEST_MESSAGE to the autopilot: a builder for message `mid`, or None."""
        if mid == m.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return lambda: messages.autopilot_version(i + 1)
        if mid in STREAM_IDS:
            return lambda: messages.build_stream(mid, self.snapshot(), i)
        return None

    def on_camera_request(self, i: int, mid: int) -> Callable[[], object] | None:
        ms = int(self.t * 1000)
        return {
            m.MAVLINK_MSG_ID_CAMERA_INFORMATION: lambda: messages.camera_information(self.cams, i, ms),
            m.MAVLINK_MSG_ID_CAMERA_SETTINGS: lambda: messages.camera_settings(self.cams, i, ms),
            m.MAVLINK_MSG_ID_CAMERA_FOV_STATUS:
                lambda: messages.camera_fov_status(self.cams, i, self.snapshot()),
            m.MAVLINK_MSG_ID_CAMERA_CAPTURE_STATUS: lambda: messages.camera_capture_status(ms),
            m.MAVLINK_MSG_ID_HEARTBEAT: camera_heartbeat,
        }.get(mid)

    def report_camera(self, i: int, snap: messages.Snapshot | None = None) -> None:
        """Camera i's state (`send_camera_state`) now, or at the end of its CAMERA_MOVING_PERIOD if it was
        sent less than that ago: at most 5 Hz however often it is commanded, and the last change always
        reported (a zoom command every control step, 20 Hz, would otherwise make the camera answer each
        command and each settling, about 35 Hz, half of what a vehicle sends in a mission)."""
        if self.cam_moving_due[i] <= self.t + 1e-9:
            self.send_camera_state(i, snap)
            self.cam_moving_due[i] = self.t + CAMERA_MOVING_PERIOD
            self.cam_pending[i] = False
        else:
            self.cam_pending[i] = True

    def send_camera_state(self, i: int, snap: messages.Snapshot | None = None) -> None:
        """CAMERA_SETTINGS and CAMERA_FOV_STATUS of camera i, and its zoom state on zenoh."""
        link = self.links[i]
        ms = int(self.t * 1000)
        link.send(messages.camera_settings(self.cams, i, ms), camera=True)
        link.send(messages.camera_fov_status(self.cams, i, snap or self.snapshot()), camera=True)
        self.publish_zoom(i)

    def publish_zoom(self, i: int) -> None:
        if self.zenoh is None or self.silenced[i]:
            return
        c = self.cams
        self.zenoh.publish(i, ZoomState(id=self.cfg.mission.agent_ids[i], t=self.t,
                                        focal_length=float(c.focal[i]),
                                        target_focal_length=float(c.target[i]),
                                        focal_min=c.lens.focal_min, focal_max=c.lens.focal_max,
                                        zoom_rate=c.zoom_rate, hfov_deg=c.hfov_deg(i)))
        self.cam_pub_due[i] = self.t + CAMERA_PUBLISH_PERIOD

    # ----- faults -----------------------------------------------------------------------------------
    def apply_fault(self, f: Fault) -> None:
        log.warning("fault at t=%.3f s: %s", self.t, f.describe())
        if f.kind in ("set", "clear"):
            self._impair(f)
            return
        if f.kind == "restore":
            for i in range(self.n) if f.sysid == ALL else [f.sysid - 1]:
                if self.silenced[i] and not self.fleet.frozen[i]:
                    self.restore(i + 1)
            return
        i = f.sysid - 1
        self.silenced[i] = True
        self.links[i].flush()  # what it sent before the fault goes out
        self.links[i].enabled = False
        lf = getattr(self.links[i], "faults", None)
        if lf is not None:
            lf.drop_queued()
        if f.kind == "remove":
            self.fleet.frozen[i] = True
        if self.zenoh:
            self.zenoh.set_alive(i, False)

    def _impair(self, f: Fault) -> None:
        """A `set` or `clear` fault (agent_sim.faults) on one vehicle or all."""
        idx = list(range(self.n)) if f.sysid == ALL else [f.sysid - 1]
        link_settings = {k: v for k, v in f.settings.items() if k in ("loss", "latency", "jitter")}
        if f.kind == "clear":
            self.imp.clear(idx)
            link_settings = {"loss": 0.0, "latency": 0.0, "jitter": 0.0}
        else:
            self.imp.apply(idx, f.settings)
        # Drag only on a vehicle with some wind set (calm: the plain velocity loop, bit for bit as without faults).
        self.fleet.drag[:] = np.where((self.imp.wind > 0) | (self.imp.gust > 0), WIND_DRAG, 0.0)
        for i in idx:
            link = self.links[i]
            if not isinstance(link, Link) or not link_settings:
                continue  # (serial links model their radio's byte budget, not loss or delay)
            if link.faults is None:
                link.faults = LinkFaults(self.cfg.fault_seed, i + 1, self._now)
                self._impaired.append(link)
            for k, v in link_settings.items():
                setattr(link.faults, k, float(v))

    def restore(self, sysid: int) -> None:
        i = sysid - 1
        if self.fleet.frozen[i]:
            raise ValueError(f"vehicle {sysid} was removed, not silenced: it cannot come back")
        self.silenced[i] = False
        self.links[i].enabled = True
        if self.zenoh:
            self.zenoh.set_alive(i, True)
        log.warning("t=%.3f s: vehicle %d link restored", self.t, sysid)

    # ----- the tick -----------------------------------------------------------------------------------
    def read_links(self) -> None:
        for i, usb in enumerate(self.usb):  # a key set over USB before a step is in force during it
            self._read_usb(i, usb)
        for i, link in enumerate(self.links):
            self._read_link(i, link)

    def _read_ready(self) -> None:
        """Before each tick of a step: read_links, but only the links that have something waiting (one
        system call to learn which, not one read per link). USB links first, as in read_links; with serial
        links, read_links itself (their receive also writes what waits for the device)."""
        if self.cfg.serial:
            self.read_links()
            return
        ready = [key.data for key, _ in self.sel.select(0)]
        for tag in ready:
            if isinstance(tag, tuple):
                self._read_usb(tag[1], self.usb[tag[1]])
        for tag in ready:
            if isinstance(tag, int):
                self._read_link(tag, self.links[tag])

    def _read_link(self, i: int, link: LinkBase) -> None:
        msgs = link.receive(self.warn, self.t)
        if isinstance(link, SerialLink) and link.broken and link.fd >= 0:
            try:  # an unplugged device is ready forever (hang-up): stop waiting on it
                self.sel.unregister(link)
            except (KeyError, ValueError):
                pass
        if not msgs:
            return
        for msg in msgs:
            link.begin_reply(self.t)  # what the handler sends answers msg: within the reply budget
            try:
                handlers.handle(self, i, msg)
            except Exception as e:  # hostile input must never stop the simulator
                self.pending_after_ack.clear()
                self.warn.warning((i, "handler", msg.get_type()), "vehicle %d: %s message not handled: %r",
                                  i + 1, msg.get_type(), e)
            finally:
                link.end_reply()

    def _read_usb(self, i: int, link: Link) -> None:
        """The USB link takes SETUP_SIGNING (and HEARTBEAT, which makes its sender a peer); nothing else."""
        for msg in link.receive(self.warn, self.t):
            if msg.get_type() == "SETUP_SIGNING" and getattr(msg, "target_system", 0) in (0, i + 1):
                self.setup_signing(i, msg)

    def setup_signing(self, i: int, msg) -> None:
        """SETUP_SIGNING received on vehicle i's USB link, as PX4 handles it: refused while armed; a new key
        (or an all-zero key and timestamp: signing off). While a key is set the message has passed the
        signature check, i.e. it was signed with the current key (PX4: changing a key needs the old one)."""
        sg = self.signing[i]
        key = bytes(msg.secret_key)
        blank = not any(key) and msg.initial_timestamp == 0
        if self.fleet.armed[i]:
            self.warn.warning((i, "setup_signing"), "vehicle %d: SETUP_SIGNING refused: armed", i + 1)
            return
        if len(key) != 32:
            return
        if blank:
            if sg.active:
                sg.set_key(None)
                log.warning("t=%.3f s: vehicle %d: signing turned off over USB (SETUP_SIGNING)", self.t, i + 1)
            return
        sg.set_key(key, msg.initial_timestamp)
        log.warning("t=%.3f s: vehicle %d: signing key set over USB (SETUP_SIGNING); unsigned commands are "
                    "ignored from now on", self.t, i + 1)

    def tick(self) -> None:
        t0 = time.perf_counter()
        while self.faults and self.faults[0].at <= self.t + 1e-9:
            self.apply_fault(self.faults.pop(0))
        for imp_link in self._impaired:  # datagrams delayed by a link fault that are due now
            if imp_link.faults is not None and imp_link.faults.pending("in", self.t):
                self._read_link(imp_link.sysid - 1, imp_link)
        dt = self.dt
        fleet = self.fleet
        imp = self.imp
        if imp.any_noise or imp.any_wind or imp.any_battery:
            imp.tick(dt, fleet.armed)
        events = fleet.step(self.t, dt)
        self.t = t = (self.ticks + 1) * dt
        self.ticks += 1
        if imp.any_battery:
            events += self._battery(t)
        if fleet.notices:
            notices, fleet.notices = fleet.notices, []
            for k, severity, text in notices:
                log.info("t=%.2f s vehicle %d: %s", t, k + 1, text)
                self.send_statustext(k, severity, text)
        for ev in events:
            log.info("t=%.2f s vehicle %d -> %s (%s)", t, ev.i + 1, ev.mode.label, ev.reason)
            if not self.silenced[ev.i]:
                self.send_heartbeat(ev.i)
        changed, settled = self.cams.step(dt)
        zooming = changed is not self.cams._still
        live = ~self.silenced
        due = self.streams.due(t, live)
        snap = self.snapshot() if len(due) or zooming else None
        if len(due):
            assert snap is not None
            links, usb, fast = self.links, self.usb, messages.FAST_STREAMS
            for i, k in due.tolist():
                mid = STREAM_IDS[k]
                if mid in fast:
                    links[i].send_payload(*messages.stream_payload(mid, snap, i))
                    continue
                msg = messages.build_stream(mid, snap, i)
                links[i].send(msg)
                if usb and mid == m.MAVLINK_MSG_ID_HEARTBEAT:
                    usb[i].send(msg)
        if self._params_streaming:
            self._stream_params()
        for imp_link in self._impaired:  # frames delayed by a link fault that are due now
            imp_link.release_due(t)
        if t >= self.peers_due:
            self.peers_due = t + PEER_CHECK_PERIOD
            for lk in self.links + self.usb:
                lk.expire_peers(t)
        # Camera: heartbeat at 1 Hz; its state when a zoom is commanded, while it moves and when it settles,
        # at most every CAMERA_MOVING_PERIOD (`report_camera`: what comes sooner waits for the period's end).
        if t + 1e-9 >= self._cam_hb_earliest:
            for i in np.flatnonzero(live & (self.cam_hb_due <= t + 1e-9)):
                self.links[i].send(camera_heartbeat(), camera=True)
                self.cam_hb_due[i] = t + 1.0
            self._cam_hb_earliest = float(self.cam_hb_due.min())
        if zooming:
            for i in np.flatnonzero(live & (settled | changed)):
                self.report_camera(int(i), snap)
        if self.cam_pending.any():
            for i in np.flatnonzero(live & self.cam_pending & (self.cam_moving_due <= t + 1e-9)):
                self.report_camera(int(i), snap)
        if self.zenoh is not None:
            for i in np.flatnonzero(live & (self.cam_pub_due <= t + 1e-9)):
                self.publish_zoom(int(i))
        self.tick_cost.append(time.perf_counter() - t0)

    def _battery(self, t: float) -> list[ModeEvent]:
        """PX4's low-battery warnings and failsafe (agent_sim.faults.battery_failsafe) at this tick."""
        f = self.fleet
        ev: list[ModeEvent] = []
        for i, mode, severity, text in battery_failsafe(self.imp, self.params, f.armed, f.landed(), f.mode_of, t):
            f.notices.append((i, severity, text))
            if mode is not None:
                f.notices.append((i, severity, f"Failsafe activated: battery, switching to {mode.label}"))
                f.set_mode(i, mode, t)
                ev.append(ModeEvent(i, mode, f"{text} (COM_LOW_BAT_ACT {int(self.params['COM_LOW_BAT_ACT'][i])})"))
        if f.notices:
            notices, f.notices = f.notices, []
            for k, severity, text in notices:
                log.info("t=%.2f s vehicle %d: %s", t, k + 1, text)
                self.send_statustext(k, severity, text)
        return ev

    def request_param_list(self, i: int) -> None:
        """PARAM_REQUEST_LIST: stream vehicle i's parameters at PARAM_STREAM_RATE (PX4 also rate-limits its
        parameter stream). A request while the list is streaming changes nothing: a flood of requests costs
        one list, not one per request."""
        if self.param_next[i] < 0:
            self.param_next[i] = 0
            self.param_credit[i] = 0.0
            self._params_streaming = True

    def _stream_params(self) -> None:
        if not (self.param_next >= 0).any():
            self._params_streaming = False
            return
        names = self.params.names
        for i in np.flatnonzero(self.param_next >= 0).tolist():
            per_tick = PARAM_STREAM_RATE * self.dt
            self.param_credit[i] = min(self.param_credit[i] + per_tick, per_tick + 1.0)
            while self.param_credit[i] >= 1.0 and self.param_next[i] < len(names):
                self.links[i].send(handlers.param_value(self, i, names[int(self.param_next[i])]))
                self.param_next[i] += 1
                self.param_credit[i] -= 1.0
            if self.param_next[i] >= len(names):
                self.param_next[i] = -1

    # ----- control port --------------------------------------------------------------------------------
    def handle_control(self, req: dict) -> dict:
        op = req["op"]
        if op == "ping":
            return {"t": self.t, "lockstep": self.cfg.lockstep}
        if op == "step":
            if not self.cfg.lockstep:
                raise ValueError("step: the simulator runs in real time (start it with --lockstep)")
            end = self.t + req["dt"] - 1e-9
            n0 = self.ticks
            while self.t < end:
                self._read_ready()  # everything received before the request is in force from the first tick
                self.tick()
            self.flush_links()  # the reply follows the telemetry of the last tick
            return {"t": self.t, "ticks": self.ticks - n0}
        if op == "status":
            return {"t": self.t, "lockstep": self.cfg.lockstep, "vehicles": self.n,
                    "speed_up": self.cfg.speed_up, "tick_hz": self.cfg.tick_hz, "stats": self.stats()}
        if op == "truth":
            f, c = self.fleet, self.cams
            enu_yaw = ((math.pi / 2 - f.yaw) + math.pi) % (2 * math.pi) - math.pi
            return {"t": self.t, "vehicles": [
                {"sysid": i + 1, "id": self.cfg.mission.agent_ids[i], "position": f.pos[i].tolist(),
                 "velocity": f.vel[i].tolist(), "yaw": float(enu_yaw[i]), "focal_length": float(c.focal[i]),
                 "mode": f.mode_of(i).label, "armed": bool(f.armed[i]),
                 "link": "removed" if f.frozen[i] else ("silenced" if self.silenced[i] else "up"),
                 **self.imp.truth(i)}
                for i in range(self.n)]}
        if op == "fault":
            sysid = req["sysid"]
            kind, settings = parse_what(req["kind"])  # (the request was checked with the same grammar)
            if not (1 <= sysid <= self.n or (sysid == ALL and kind in ("set", "clear", "restore"))):
                raise ValueError(f"fault: no vehicle with sysid {sysid} (1..{self.n}; 0: all, not for {kind})")
            at = self.t if req.get("at") is None else max(req["at"], self.t)
            self.faults.append(Fault(sysid, kind, at, dict(settings)))
            self.faults.sort(key=lambda x: x.at)
            return {"t": self.t, "at": at}
        if op == "restore":
            sysid = req["sysid"]
            if not 1 <= sysid <= self.n:
                raise ValueError(f"restore: no vehicle with sysid {sysid} (1..{self.n})")
            self.restore(sysid)
            return {"t": self.t}
        raise ValueError(f"unknown op {op!r}")

    def stats(self) -> dict:
        def pct(xs, q):
            if not xs:
                return None
            s = sorted(xs)
            return s[min(len(s) - 1, int(q * len(s)))]

        late = list(self.lateness)
        cost = list(self.tick_cost)
        return {"ticks": self.ticks, "resyncs": self.resyncs,
                "lateness_ms": {"median": 1e3 * statistics.median(late) if late else None,
                                "p99": 1e3 * pct(late, 0.99) if late else None,
                                "max": 1e3 * max(late) if late else None},
                "tick_ms": {"median": 1e3 * statistics.median(cost) if cost else None,
                            "p99": 1e3 * pct(cost, 0.99) if cost else None},
                "sent": sum(lk.sent for lk in self.links), "sent_bytes": sum(lk.sent_bytes for lk in self.links),
                "datagrams": sum(getattr(lk, "datagrams", 0) for lk in self.links), "coalesce": self.coalesce,
                "received": sum(lk.received for lk in self.links), "bad": sum(lk.bad for lk in self.links),
                "dropped": sum(lk.dropped for lk in self.links + self.usb),
                "replies_dropped": sum(lk.replies_dropped for lk in self.links),
                "peers_refused": sum(lk.peers_refused for lk in self.links + self.usb),
                "signing": sum(sg.active for sg in self.signing),
                "rejected": dict(sum((sg.rejected for sg in self.signing), Counter())),
                "control_refused": self.control.refused if self.control else 0,
                "serial": [lk.stats(self.t) for lk in self.serial_links] or None,
                "link_faults": {str(lk.sysid): lk.faults.stats() for lk in self._impaired if lk.faults} or None}

    # ----- main loop -------------------------------------------------------------------------------
    def request_stop(self, *_: object) -> None:
        self.stop_requested = True
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass

    def _dispatch(self, timeout: float | None) -> None:
        ready = self.sel.select(timeout)
        # USB links first: a key set there applies to what the network links brought at the same time.
        ready.sort(key=lambda ev: not isinstance(ev[0].data, tuple))
        for key, _ in ready:
            tag = key.data
            if tag == "control" and self.control is not None:
                self.control.serve(self)
            elif tag == "wake":
                try:
                    self._wake_r.recv(64)
                except OSError:
                    pass
            elif tag == "watch":
                self._read_watch(key.fd)
            elif isinstance(tag, tuple):
                self._read_usb(tag[1], self.usb[tag[1]])
            else:
                self._read_link(tag, self.links[tag])
        if self._held:
            self.flush_links()  # the answers to what was read go out now

    def _read_watch(self, fd: int) -> None:
        try:
            data = os.read(fd, 4096)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if data:
            return  # the parent writes nothing; whatever it is, only EOF matters
        self.sel.unregister(fd)
        self.parent_gone = True
        log.warning("t=%.3f s: the watch pipe closed (the process that started agent-sim is gone): stopping",
                    self.t)
        self.request_stop()

    def run(self) -> None:
        """Run until request_stop() (SIGINT/SIGTERM in the CLI, or EOF on the watch fd)."""
        period = self.dt / self.cfg.speed_up
        start = time.monotonic()
        k = 0
        while not self.stop_requested:
            if self.cfg.lockstep:
                self._dispatch(None)
                continue
            deadline = start + k * period
            now = time.monotonic()
            if now < deadline:
                # epoll rounds its timeout up to whole milliseconds: wait on sockets until about 1 ms
                # before the deadline, then sleep the rest (nanosleep is accurate to ~0.1 ms).
                if deadline - now > 0.0015:
                    self._dispatch(deadline - now - 0.001)
                else:
                    time.sleep(deadline - now)
                continue
            self._dispatch(0)
            self.lateness.append(now - deadline)
            self.tick()
            if self._held:
                self.flush_links()
            k += 1
            if time.monotonic() - (start + k * period) > 1.0:
                # More than a second behind: resynchronise instead of bursting through the backlog.
                self.resyncs += 1
                self.warn.warning(("behind",), "simulator fell behind real time by over 1 s; resynchronising")
                start = time.monotonic() - k * period

    def close(self) -> None:
        for link in self.links + getattr(self, "usb", []):
            link.close()
        control = getattr(self, "control", None)
        if control is not None:
            control.close()
        bridge = getattr(self, "zenoh", None)
        if bridge is not None:
            bridge.close()
        for s in ("_wake_r", "_wake_w"):
            if hasattr(self, s):
                getattr(self, s).close()


def install_signal_handlers(sim: Simulator) -> None:
    signal.signal(signal.SIGINT, sim.request_stop)
    signal.signal(signal.SIGTERM, sim.request_stop)
