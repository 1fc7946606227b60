"""The optional `[network]` and `[vehicles]` sections of a mission file, read by `gcs run` and `gcs agent`.

    [network]
    zenoh_port = 0             # the supervisor's zenoh router listens on tcp/127.0.0.1:PORT (0 = a free port)
    zenoh_host = "127.0.0.1"   # the address it listens on (loopback by default)
    link_timeout = 3.0         # [s] a vehicle without HEARTBEAT for longer is lost (inactive for the run)
    stale_age = 0.25           # [s] neighbour data older than this (against the step time) is dropped
    exchange_timeout = 0.0     # [s wall] how long a controller waits for each phase's data of a step (0 =
                               #   auto: 0.3 dt in real time, 1 s in lockstep); the supervisor waits
                               #   2 x this + min(50 ms, this) for the step's commands
    command_timeout = 0.5      # [s] COMMAND_ACK wait per attempt
    command_retries = 3        # attempts per command
    origin = [47.397742, 8.545594, 488.0]   # lat, lon [deg], alt [m AMSL] of world (0, 0, 0)

    [vehicles]
    sysids = []                # system id per agent, in file order (default: 1, 2, ... as PX4 SITL)
    autopilot_compid = 1
    camera_compid = 100
    start_tolerance = 0.15     # [m] how close to its start position each vehicle must come
    focal_tolerance = 0.05     # [lens unit] same for the focal length
    takeoff_timeout = 60.0     # [s] take off and reach the start (each)
    land_timeout = 90.0        # [s] every vehicle landed after the land command
    connect_timeout = 10.0     # [s] first HEARTBEAT and valid telemetry of every vehicle

A bad key or value raises MissionError naming it (`network.link_timeout = -1: must be positive`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from gcs.mission import Mission, MissionError
from protocol.geodesy import GeoOrigin
from protocol.mavlink import AUTOPILOT_COMPID, CAMERA_COMPID

_NETWORK: dict[str, Any] = {"zenoh_port": 0, "zenoh_host": "127.0.0.1", "link_timeout": 3.0, "stale_age": 0.25,
                            "exchange_timeout": 0.0, "command_timeout": 0.5, "command_retries": 3,
                            "origin": [47.397742, 8.545594, 488.0]}
_VEHICLES: dict[str, Any] = {"sysids": [], "autopilot_compid": AUTOPILOT_COMPID, "camera_compid": CAMERA_COMPID,
                             "start_tolerance": 0.15, "focal_tolerance": 0.05, "takeoff_timeout": 60.0,
                             "land_timeout": 90.0, "connect_timeout": 10.0}


# --- value checks -------------------------------------------------------------------------------------------
# The same checks as the mission loader's, with its error wording, until these sections are checked by
# gcs.mission's own checker; they stay together here so that the switch replaces this block only.
def _fail(key: str, value: Any, why: str) -> MissionError:
    return MissionError(f"{key} = {value!r}: {why}")


def _pos(key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
        raise _fail(key, v, "must be a positive number")
    return float(v)


def _nonneg(key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
        raise _fail(key, v, "must be a number >= 0")
    return float(v)


def _int(key: str, v: Any, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise _fail(key, v, f"must be an integer within {lo}..{hi}")
    return v


def _section(m: Mission, name: str, defaults: dict[str, Any]) -> dict[str, Any]:
    raw = m.extra.get(name, {})
    if not isinstance(raw, dict):
        raise _fail(name, raw, "must be a table of keys")
    unknown = sorted(set(raw) - set(defaults))
    if unknown:
        raise _fail(f"{name}.{unknown[0]}", raw[unknown[0]], f"unknown key (known: {', '.join(sorted(defaults))})")
    return {**defaults, **raw}


# --- the settings -----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RunSettings:
    """Link, bus and flight settings of one run (see the module docstring for the keys and units)."""

    zenoh_port: int = 0
    zenoh_host: str = "127.0.0.1"
    link_timeout: float = 3.0
    stale_age: float = 0.25
    exchange_timeout: float = 0.0
    command_timeout: float = 0.5
    command_retries: int = 3
    origin: GeoOrigin = field(default_factory=GeoOrigin)
    sysids: tuple[int, ...] = ()
    autopilot_compid: int = AUTOPILOT_COMPID
    camera_compid: int = CAMERA_COMPID
    start_tolerance: float = 0.15
    focal_tolerance: float = 0.05
    takeoff_timeout: float = 60.0
    land_timeout: float = 90.0
    connect_timeout: float = 10.0

    def exchange_wait(self, dt: float, lockstep: bool) -> float:
        """Wall seconds a controller waits for each phase's data (the states, then the neighbours' edges)."""
        if self.exchange_timeout > 0:
            return self.exchange_timeout
        return 1.0 if lockstep else 0.3 * dt

    def command_wait(self, dt: float, lockstep: bool) -> float:
        """Wall seconds the supervisor waits for a step's commands: longer than both phases of a controller."""
        w = self.exchange_wait(dt, lockstep)
        return 2 * w + min(0.05, w)


def run_settings(m: Mission) -> RunSettings:
    """Validate the mission's [network] and [vehicles] sections (defaults filled in)."""
    net = _section(m, "network", _NETWORK)
    veh = _section(m, "vehicles", _VEHICLES)
    host = net["zenoh_host"]
    if not isinstance(host, str) or not host or any(ch in host for ch in "/ "):
        raise _fail("network.zenoh_host", host, "must be a host name or address")
    origin = net["origin"]
    if (not isinstance(origin, list) or len(origin) != 3
            or not all(isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in origin)
            or not (-89 <= origin[0] <= 89 and -180 <= origin[1] <= 180)):
        raise _fail("network.origin", origin, "must be [lat (-89..89), lon (-180..180), alt m]")
    sysids = veh["sysids"]
    if not isinstance(sysids, list) or (sysids and len(sysids) != m.n):
        raise _fail("vehicles.sysids", sysids, f"must be a list of {m.n} system ids (one per agent) or empty")
    sysids = [_int(f"vehicles.sysids[{k}]", s, 1, 254) for k, s in enumerate(sysids)]
    if len(set(sysids)) != len(sysids):
        raise _fail("vehicles.sysids", sysids, "system ids must be unique")
    return RunSettings(
        zenoh_port=_int("network.zenoh_port", net["zenoh_port"], 0, 65535), zenoh_host=host,
        link_timeout=_pos("network.link_timeout", net["link_timeout"]),
        stale_age=_pos("network.stale_age", net["stale_age"]),
        exchange_timeout=_nonneg("network.exchange_timeout", net["exchange_timeout"]),
        command_timeout=_pos("network.command_timeout", net["command_timeout"]),
        command_retries=_int("network.command_retries", net["command_retries"], 1, 100),
        origin=GeoOrigin(*map(float, origin)),
        sysids=tuple(sysids) or tuple(range(1, m.n + 1)),
        autopilot_compid=_int("vehicles.autopilot_compid", veh["autopilot_compid"], 0, 255),
        camera_compid=_int("vehicles.camera_compid", veh["camera_compid"], 0, 255),
        start_tolerance=_pos("vehicles.start_tolerance", veh["start_tolerance"]),
        focal_tolerance=_pos("vehicles.focal_tolerance", veh["focal_tolerance"]),
        takeoff_timeout=_pos("vehicles.takeoff_timeout", veh["takeoff_timeout"]),
        land_timeout=_pos("vehicles.land_timeout", veh["land_timeout"]),
        connect_timeout=_pos("vehicles.connect_timeout", veh["connect_timeout"]),
    )
