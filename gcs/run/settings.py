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
    future_tolerance = 0.5     # [s] a state or edges sample stamped more than this after the step a
                               #   controller computes is refused (the supervisor takes a command for
                               #   exactly the current step only)
    credentials = ""           # the zenoh bus's users file (`gcs keys init DIR`: DIR/zenoh-users, mode 0600):
                               #   the supervisor's router requires these logins; `gcs agent` takes its own
                               #   line from it when no --credentials is given. "" = throw-away credentials
                               #   made for each run
    tls_certificate = ""       # TLS for links between machines: the router's certificate (PEM) ...
    tls_private_key = ""       #   ... and its private key (PEM, mode 0600): the router listens on tls/HOST:PORT
    tls_root_ca = ""           # the CA certificate (PEM) `gcs agent` checks the router's certificate with

    [vehicles]
    sysids = []                # system id per agent, in file order (default: 1, 2, ... as PX4 SITL)
    autopilot_compid = 1
    camera_compid = 100
    start_tolerance = 0.15     # [m] how close to its start position each vehicle must come
    focal_tolerance = 0.05     # [lens unit] same for the focal length
    takeoff_timeout = 60.0     # [s] take off and reach the start (each)
    land_timeout = 90.0        # [s] every vehicle landed after the land command
    connect_timeout = 10.0     # [s] first HEARTBEAT and valid telemetry of every vehicle
    envelope_margin = 0.5      # [m] a vehicle below z_min, above z_max or outside the geofence (the domain
                               #   polygon) by more than this is marked inactive and held
    separation = 1.0           # [m] no two vehicles closer (3-D) than this, about twice a vehicle's size (an
                               #   X500-class quad is 0.5 m across): the envelope brakes a vehicle commanded
                               #   to close on another within it (SEPARATION_GAIN x the distance left) and
                               #   holds it, and holds one found within it (0 = off). By default 1.0 m, or
                               #   limits.min_separation when that is on and smaller; a value above an active
                               #   limits.min_separation, or agents starting closer than it, are refused
    position_timeout = 1.0     # [s] LOCAL_POSITION_NED older than this while the HEARTBEAT still comes (one
                               #   0.25 s old, or two, since the last position): the vehicle is marked
                               #   inactive (stale) and held
    tracking_window = 1.0      # [s] the window of the setpoint-tracking check
    tracking_tolerance = 0.5   # [m/s] a vehicle whose velocity is off its setpoints (the nearest of those
                               #   sent over the last 0.3 s: its response lags) by more than this on average
                               #   over the window is not following: inactive and held (0 = off)
    signing_key = ""           # MAVLink 2 signing: a key file (32 raw bytes or 64 hex digits, mode 0600, this
                               #   user's) for every vehicle; "" = signing off (gcs run --sim: a throw-away key)
    signing_keys = []          # or one key file per agent, in file order (overrides signing_key)

A bad key or value raises MissionError naming it (`network.link_timeout = -1: must be positive`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gcs.mission import Mission, check_value, key_error
from protocol.geodesy import GeoOrigin
from protocol.mavlink import AUTOPILOT_COMPID, CAMERA_COMPID

_NETWORK: dict[str, Any] = {"zenoh_port": 0, "zenoh_host": "127.0.0.1", "link_timeout": 3.0, "stale_age": 0.25,
                            "exchange_timeout": 0.0, "command_timeout": 0.5, "command_retries": 3,
                            "origin": [47.397742, 8.545594, 488.0], "future_tolerance": 0.5,
                            "credentials": "", "tls_certificate": "", "tls_private_key": "", "tls_root_ca": ""}
_VEHICLES: dict[str, Any] = {"sysids": [], "autopilot_compid": AUTOPILOT_COMPID, "camera_compid": CAMERA_COMPID,
                             "start_tolerance": 0.15, "focal_tolerance": 0.05, "takeoff_timeout": 60.0,
                             "land_timeout": 90.0, "connect_timeout": 10.0, "envelope_margin": 0.5,
                             "position_timeout": 1.0, "tracking_window": 1.0, "tracking_tolerance": 0.5,
                             "signing_key": "", "signing_keys": [], "separation": None}
SEPARATION = 1.0  # [m] [vehicles] separation by default: about twice a vehicle's size


# --- value checks: the mission loader's own (gcs.mission.check_value, key_error), plus ranges ------------
def _pos(key: str, v: Any) -> float:
    return float(check_value("pos", key, v))


def _nonneg(key: str, v: Any) -> float:
    return float(check_value("nonneg", key, v))


def _within(key: str, v: Any, lo: float, hi: float, unit: str, positive: bool = True) -> float:
    """A number within (lo, hi] (positive) or [lo, hi]: the physical bounds of a key."""
    f = float(check_value("num", key, v))
    if not (lo < f <= hi if positive else lo <= f <= hi):
        span = f"{'>' if positive else '>='} {lo:g} and <= {hi:g} {unit}"
        raise key_error(key, v, f"must be a number {span}")
    return f


def _int(key: str, v: Any, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise key_error(key, v, f"must be an integer within {lo}..{hi}")
    return v


def _section(m: Mission, name: str, defaults: dict[str, Any]) -> dict[str, Any]:
    raw = m.extra.get(name, {})
    if not isinstance(raw, dict):
        raise key_error(name, raw, "must be a table of keys")
    unknown = sorted(set(raw) - set(defaults))
    if unknown:
        raise key_error(f"{name}.{unknown[0]}", raw[unknown[0]], f"unknown key (known: {', '.join(sorted(defaults))})")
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
    future_tolerance: float = 0.5
    envelope_margin: float = 0.5
    separation: float = SEPARATION  # [m] 3-D, between any two vehicles (0: off)
    position_timeout: float = 1.0
    tracking_window: float = 1.0
    tracking_tolerance: float = 0.5
    signing_key: str = ""  # a key file's path (never the key)
    signing_keys: tuple[str, ...] = ()
    credentials: str = ""  # the zenoh users file's path (never a password)
    tls_certificate: str = ""
    tls_private_key: str = ""
    tls_root_ca: str = ""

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
        raise key_error("network.zenoh_host", host, "must be a host name or address")
    origin = net["origin"]
    if (not isinstance(origin, list) or len(origin) != 3
            or not all(isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in origin)
            or not (-89 <= origin[0] <= 89 and -180 <= origin[1] <= 180)):
        raise key_error("network.origin", origin, "must be [lat (-89..89), lon (-180..180), alt m]")
    sysids = veh["sysids"]
    if not isinstance(sysids, list) or (sysids and len(sysids) != m.n):
        raise key_error("vehicles.sysids", sysids, f"must be a list of {m.n} system ids (one per agent) or empty")
    sysids = [_int(f"vehicles.sysids[{k}]", s, 1, 254) for k, s in enumerate(sysids)]
    key = veh["signing_key"]
    if not isinstance(key, str) or "\0" in key:
        raise key_error("vehicles.signing_key", key, "must be the path of a key file (a string), or \"\"")
    keys = veh["signing_keys"]
    if (not isinstance(keys, list) or (keys and len(keys) != m.n)
            or not all(isinstance(x, str) and x and "\0" not in x for x in keys)):
        raise key_error("vehicles.signing_keys", keys,
                        f"must be a list of {m.n} key file paths (one per agent) or empty")
    paths = {}
    for name in ("credentials", "tls_certificate", "tls_private_key", "tls_root_ca"):
        v = net[name]
        if not isinstance(v, str) or "\0" in v:
            raise key_error(f"network.{name}", v, "must be the path of a file (a string), or \"\"")
        paths[name] = v
    if bool(paths["tls_certificate"]) != bool(paths["tls_private_key"]):
        raise key_error("network.tls_certificate", paths["tls_certificate"],
                    "tls_certificate and tls_private_key go together (the router's certificate and its key)")
    if len(set(sysids)) != len(sysids):
        raise key_error("vehicles.sysids", sysids, "system ids must be unique")
    separation = _separation(m, veh["separation"])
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
        future_tolerance=_within("network.future_tolerance", net["future_tolerance"], 0, 3600, "s"),
        envelope_margin=_within("vehicles.envelope_margin", veh["envelope_margin"], 0, 100, "m", positive=False),
        separation=separation,
        position_timeout=_within("vehicles.position_timeout", veh["position_timeout"], 0, 60, "s"),
        tracking_window=_within("vehicles.tracking_window", veh["tracking_window"], 0, 60, "s"),
        tracking_tolerance=_within("vehicles.tracking_tolerance", veh["tracking_tolerance"], 0, 100, "m/s",
                                   positive=False),
        signing_key=key, signing_keys=tuple(keys), **paths,
    )


def _separation(m: Mission, given: Any) -> float:
    """[vehicles] separation: given, or the default (SEPARATION, or limits.min_separation when that is on and
    smaller); refused above an active limits.min_separation (the controller's barrier lets them come that
    close: the supervisor would hold honest vehicles) and when two agents start closer than it."""
    qp = float(m.limits.min_separation)
    if given is None:
        sep = min(SEPARATION, qp) if qp > 0 else SEPARATION
    else:
        sep = _within("vehicles.separation", given, 0, 1e4, "m", positive=False)
        if qp > 0 and sep > qp:
            raise key_error("vehicles.separation", given, f"must be at most limits.min_separation = {qp:g} m (the "
                            "controllers' own separation barrier)")
    if sep > 0 and m.n > 1:
        p = np.array([a.position for a in m.agents], dtype=float)
        dist = np.linalg.norm(p[:, None] - p[None], axis=2) + np.eye(len(p)) * 1e300
        i, j = np.unravel_index(int(np.argmin(dist)), dist.shape)
        if dist[i, j] < sep:
            raise key_error("vehicles.separation", sep if given is None else given,
                            f"agents {m.agents[i].id} and {m.agents[j].id} start {dist[i, j]:.3g} m apart"
                            + (" (the default; set it lower, or 0 for off)" if given is None else ""))
    return sep
