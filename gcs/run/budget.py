"""The link budget of a mission: the bytes per second its MAVLink traffic needs on each link, against what
the link carries, and the lower telemetry rates that fit a link that cannot carry the supervisor's own.

Pure functions of the mission (no I/O): `link_budgets(m)` gives one `LinkBudget` per physical link (the
agents that share a serial device, a telemetry radio for several vehicles, are one link whatever the
spelling of their `mavlink` strings), `fit_rates(m)` one `RateFit` per link.

What is counted, per vehicle (rates in Hz; dt = [mission] dt):

    vehicle -> supervisor (down)
      LOCAL_POSITION_NED     max(30, 2/dt)   requested by the supervisor (gcs/run/flight.py, SET_MESSAGE_INTERVAL)
      GLOBAL_POSITION_INT    2               requested; read at connect (the world origin)
      ATTITUDE               2               requested; not used by the controller
      GPS_RAW_INT            1               requested
      HEARTBEAT              1 + 1           the autopilot's and the camera's
      SYS_STATUS             1               sent by PX4 on every link (rates vary with MAV_x_MODE: 1 Hz assumed)
      EXTENDED_SYS_STATE     1               same (the landing detection reads it)
      COMMAND_ACK, CAMERA_SETTINGS, CAMERA_FOV_STATUS   1/dt each: the camera's answers to the zoom command
                                             of every step, the worst case (a camera that reports its state
                                             after each command; agent-sim's reports it at most at 5 Hz)
    supervisor -> vehicle (up)
      SET_POSITION_TARGET_LOCAL_NED   1/dt   the velocity setpoint of every step
      COMMAND_LONG                    1/dt   MAV_CMD_SET_CAMERA_ZOOM of every step
    and once per link (not per vehicle): the supervisor's HEARTBEAT, 1 Hz.

A frame is MAVLink 2's: 10 header bytes + the payload + 2 CRC bytes, + 13 with signing (link id,
timestamp, signature). The payload is the message's full length from pymavlink's message classes,
extensions included: MAVLink 2 drops trailing zero bytes, so real frames are often shorter and these figures
are the worst case. Parameter traffic, command retries, STATUSTEXT and the other streams a PX4 link carries
by default (which the supervisor does not turn off) come on top: that is what the headroom is for.

Capacity: a serial link carries baud / 10 bytes per second (8N1: a start bit, 8 data bits, a stop bit);
a network link (udp, tcp) the nominal NETWORK_BYTES_PER_S (10 Mbit/s: a conservative figure for one Wi-Fi
or Ethernet hop; loopback and wired networks carry far more; IP/UDP headers are not counted). Both directions
are added and counted against it: a telemetry radio shares its air time between them (SiK radios are
time-division duplex), and so does Wi-Fi. A link fits when the need is at most MAX_LOAD (80 %) of its
capacity. PX4 itself caps what it sends on each MAVLink instance at MAV_x_RATE bytes/s (default 1200 on
TELEM1; 0 means baud / 20) and slows every stream down to fit, LOCAL_POSITION_NED included: on a radio,
set it to what the budget's down figure needs.

Fitting (`fit_rates`), on a link that does not fit: first the non-essential streams are halved, all
together, down to their floors (GLOBAL_POSITION_INT and GPS_RAW_INT 0.2 Hz, ATTITUDE off); then
LOCAL_POSITION_NED is lowered to what fits, never below 2/dt (the supervisor reads the position twice per
control period); if that is still too much, the link cannot carry the mission, and the fit says so, with
the smallest standard baud rate that carries it at the supervisor's rates (serial) and the shortest control
period that fits at the floors.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mav

from gcs.mission import Mission
from protocol.links import Link, parse_link
from protocol.mavlink import client_port

__all__ = ["MAX_LOAD", "NETWORK_BYTES_PER_S", "STANDARD_BAUDS", "Flow", "LinkBudget", "RateFit", "fit_rates",
           "frame_bytes", "link_budgets", "link_capacity", "mission_links", "supervisor_rates"]

HEADER_BYTES = 10  # MAVLink 2: magic, len, incompat, compat, seq, sysid, compid, msgid (3)
CRC_BYTES = 2
SIGNATURE_BYTES = 13  # link id (1), timestamp (6), signature (6)
NETWORK_BYTES_PER_S = 1_250_000.0  # 10 Mbit/s
MAX_LOAD = 0.8  # a link fits when its need is at most this share of its capacity
STANDARD_BAUDS = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600, 1500000, 3000000)

POSITION = "LOCAL_POSITION_NED"
# The supervisor's streams that may go lower, and how low (Hz; 0: off).
NON_ESSENTIAL_FLOOR = {"GLOBAL_POSITION_INT": 0.2, "ATTITUDE": 0.0, "GPS_RAW_INT": 0.2}
OFF_BELOW = 0.25  # [Hz] a stream whose floor is 0 is turned off once halving takes it below this
# What the vehicle sends without being asked, per vehicle [Hz] (see the module docstring).
VEHICLE_STREAMS = (("HEARTBEAT", 2.0), ("SYS_STATUS", 1.0), ("EXTENDED_SYS_STATE", 1.0))
# One per control step and vehicle: (message, direction).
PER_STEP = (("SET_POSITION_TARGET_LOCAL_NED", "up"), ("COMMAND_LONG", "up"), ("COMMAND_ACK", "down"),
            ("CAMERA_SETTINGS", "down"), ("CAMERA_FOV_STATUS", "down"))
GCS_HEARTBEAT_HZ = 1.0  # per link


def frame_bytes(message: str, signed: bool = False) -> int:
    """Bytes of one MAVLink 2 frame of `message` (e.g. 'LOCAL_POSITION_NED'): header + full payload + CRC
    (+ signature)."""
    msg_id = getattr(mav, f"MAVLINK_MSG_ID_{message}", None)
    if msg_id is None:
        raise ValueError(f"no MAVLink message {message!r} in the common dialect")
    payload = mav.mavlink_map[msg_id].unpacker.size
    return HEADER_BYTES + payload + CRC_BYTES + (SIGNATURE_BYTES if signed else 0)


def link_capacity(link: Link) -> float:
    """Bytes per second a link carries: baud / 10 for serial (8N1), NETWORK_BYTES_PER_S otherwise."""
    return link.baud / 10.0 if link.is_serial and link.baud else NETWORK_BYTES_PER_S


def supervisor_rates(m: Mission) -> dict[str, float]:
    """The stream rates [Hz] `gcs run` requests at connect (gcs/run/flight.py `Flight._stream_rates`; a test
    keeps the two equal)."""
    return {POSITION: max(30.0, 2.0 / m.dt), "GLOBAL_POSITION_INT": 2.0, "ATTITUDE": 2.0, "GPS_RAW_INT": 1.0}


def mission_links(m: Mission) -> list[tuple[int, Link]]:
    """(agent id, link) per agent, in file order: its `mavlink`, or `udpin:127.0.0.1:14540+k` as `gcs run`."""
    return [(a.id, parse_link(a.mavlink or f"udpin:127.0.0.1:{client_port(k)}")) for k, a in enumerate(m.agents)]


@dataclass(frozen=True)
class Flow:
    """One kind of message on a link: `hz` per vehicle (or per link), `count` vehicles (1 for per-link)."""

    message: str
    direction: str  # "down": vehicle -> supervisor, "up": supervisor -> vehicle
    hz: float
    frame: int  # bytes a frame
    count: int = 1
    why: str = ""

    @property
    def bytes_per_s(self) -> float:
        return self.hz * self.frame * self.count


@dataclass(frozen=True)
class LinkBudget:
    """What one link must carry: `need` = down + up [B/s] against `capacity` [B/s]."""

    link: Link
    agents: tuple[int, ...]
    flows: tuple[Flow, ...]
    capacity: float
    rates: dict[str, float] = field(default_factory=dict)
    max_load: float = MAX_LOAD
    signed: bool = False

    @property
    def down(self) -> float:
        return sum(f.bytes_per_s for f in self.flows if f.direction == "down")

    @property
    def up(self) -> float:
        return sum(f.bytes_per_s for f in self.flows if f.direction == "up")

    @property
    def need(self) -> float:
        return self.down + self.up

    @property
    def usable(self) -> float:
        return self.capacity * self.max_load

    @property
    def load(self) -> float:
        """need / capacity (1.0 = the link is full)."""
        return self.need / self.capacity

    @property
    def fits(self) -> bool:
        return self.need <= self.usable + 1e-9

    def summary(self) -> str:
        return (f"{self.need:.0f} B/s ({self.down:.0f} down, {self.up:.0f} up) of {self.capacity:.0f} "
                f"({100 * self.load:.0f} %, fits below {100 * self.max_load:.0f} %)")


def _budget(link: Link, agents: tuple[int, ...], rates: dict[str, float], dt: float, signed: bool,
            max_load: float) -> LinkBudget:
    n = len(agents)
    flows = [Flow(name, "down", hz, frame_bytes(name, signed), n, "requested by the supervisor")
             for name, hz in rates.items() if hz > 0]
    flows += [Flow(name, "down", hz, frame_bytes(name, signed), n, "sent by the vehicle")
              for name, hz in VEHICLE_STREAMS]
    flows += [Flow(name, direction, 1.0 / dt, frame_bytes(name, signed), n, "one per control step")
              for name, direction in PER_STEP]
    flows.append(Flow("HEARTBEAT", "up", GCS_HEARTBEAT_HZ, frame_bytes("HEARTBEAT", signed), 1,
                      "the supervisor's, once per link"))
    return LinkBudget(link, agents, tuple(flows), link_capacity(link), dict(rates), max_load, signed)


def _groups(m: Mission, links: list[tuple[int, Link]] | None) -> list[tuple[Link, tuple[int, ...]]]:
    """The physical links and their agents, in order of first appearance."""
    out: dict[str, tuple[Link, list[int]]] = {}
    for agent, link in links if links is not None else mission_links(m):
        out.setdefault(link.key, (link, []))[1].append(agent)
    return [(link, tuple(agents)) for link, agents in out.values()]


def link_budgets(m: Mission, rates: dict[str, float] | None = None, *, signed: bool = False,
                 links: list[tuple[int, Link]] | None = None, max_load: float = MAX_LOAD) -> list[LinkBudget]:
    """One LinkBudget per physical link of the mission, at `rates` (default: the supervisor's)."""
    r = supervisor_rates(m) if rates is None else rates
    return [_budget(link, agents, r, m.dt, signed, max_load) for link, agents in _groups(m, links)]


@dataclass(frozen=True)
class RateFit:
    """The rates one link can carry. `before`: at the supervisor's rates; `after`: at `rates`; `ok`: after
    fits with LOCAL_POSITION_NED at >= 2/dt. `changes`: what was lowered; `why` and `advice` when not ok."""

    before: LinkBudget
    after: LinkBudget
    rates: dict[str, float]
    ok: bool
    changes: tuple[str, ...] = ()
    why: str = ""
    advice: str = ""

    @property
    def changed(self) -> bool:
        return bool(self.changes)


def _floors(rates: dict[str, float], dt: float) -> dict[str, float]:
    out = {k: NON_ESSENTIAL_FLOOR.get(k, v) for k, v in rates.items()}
    out[POSITION] = 2.0 / dt
    return out


def _fit_one(link: Link, agents: tuple[int, ...], m: Mission, signed: bool, max_load: float) -> RateFit:
    dt = m.dt
    start = supervisor_rates(m)
    before = _budget(link, agents, start, dt, signed, max_load)
    if before.fits:
        return RateFit(before, before, start, True)
    rates = dict(start)
    budget = before
    # 1. Halve the non-essential streams together, down to their floors.
    while not budget.fits and any(rates[k] > NON_ESSENTIAL_FLOOR[k] for k in NON_ESSENTIAL_FLOOR if k in rates):
        for k, floor in NON_ESSENTIAL_FLOOR.items():
            if k in rates and rates[k] > floor:
                half = rates[k] / 2
                rates[k] = half if half >= max(floor, OFF_BELOW if floor == 0 else floor) else floor
        budget = _budget(link, agents, rates, dt, signed, max_load)
    # 2. The position stream: what fits, not below 2/dt.
    lp_floor = 2.0 / dt
    if not budget.fits:
        lp_frame = frame_bytes(POSITION, signed) * len(agents)
        others = budget.need - rates[POSITION] * lp_frame
        fit_hz = (budget.usable - others) / lp_frame
        rates[POSITION] = max(lp_floor, min(rates[POSITION], math.floor(fit_hz))) if fit_hz >= lp_floor else lp_floor
        budget = _budget(link, agents, rates, dt, signed, max_load)
    changes = tuple(f"{k} {start[k]:g} -> {rates[k]:g} Hz" for k in start if rates[k] != start[k])
    if budget.fits:
        return RateFit(before, budget, rates, True, changes)
    floor_budget = _budget(link, agents, _floors(start, dt), dt, signed, max_load)
    why = (f"{floor_budget.need:.0f} B/s with every stream at its floor (LOCAL_POSITION_NED at 2/dt = {lp_floor:g} "
           f"Hz), {floor_budget.usable:.0f} usable on {link}")
    return RateFit(before, budget, rates, False, changes, why, _advice(link, agents, m, signed, max_load))


def _advice(link: Link, agents: tuple[int, ...], m: Mission, signed: bool, max_load: float) -> str:
    """What would carry the mission: a faster serial link, or a longer control period."""
    tips = []
    if link.is_serial:
        need = _budget(link, agents, supervisor_rates(m), m.dt, signed, max_load).need
        baud = next((b for b in STANDARD_BAUDS if b / 10.0 * max_load >= need), None)
        if baud is not None:
            tips.append(f"a {baud} baud link carries it at the supervisor's rates")
    # At the floors, what is sent per step scales with 1/dt: need(dt) = fixed + per_step / dt.
    n = len(agents)
    per_step = sum(frame_bytes(name, signed) for name, _ in PER_STEP) * n + 2 * frame_bytes(POSITION, signed) * n
    fixed = sum(hz * frame_bytes(k, signed) * n for k, hz in NON_ESSENTIAL_FLOOR.items())
    fixed += sum(hz * frame_bytes(k, signed) * n for k, hz in VEHICLE_STREAMS)
    fixed += GCS_HEARTBEAT_HZ * frame_bytes("HEARTBEAT", signed)
    spare = link_capacity(link) * max_load - fixed
    if spare > 0:
        dt_min = math.ceil(per_step / spare * 1000) / 1000
        tips.append(f"mission.dt >= {dt_min:g} s fits at the floors")
    if len(agents) > 1:
        tips.append(f"or one link per vehicle instead of {len(agents)} on one")
    return "; ".join(tips)


def fit_rates(m: Mission, *, signed: bool = False, links: list[tuple[int, Link]] | None = None,
              max_load: float = MAX_LOAD) -> list[RateFit]:
    """Per physical link: the supervisor's rates if they fit, else lower ones that do (see the module
    docstring), or `ok = False` with why and what would."""
    return [_fit_one(link, agents, m, signed, max_load) for link, agents in _groups(m, links)]
