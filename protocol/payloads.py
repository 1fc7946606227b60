"""Versioned, validated zenoh payloads for agent state and camera zoom state (JSON, UTF-8).

Each payload is one JSON object with a `schema` name and a version `v`:

    {"schema": "coverage.agent_state", "v": 1, "id": 3, "t": 12.5,
     "position": [x, y, z], "velocity": [vx, vy, vz], "focal_length": 8.0, "active": true}
    {"schema": "coverage.camera_zoom", "v": 1, "id": 3, "t": 12.5, "focal_length": 8.0,
     "target_focal_length": 9.0, "focal_min": 4.0, "focal_max": 12.0, "zoom_rate": 2.0, "hfov_deg": 60.1}

position/velocity are world ENU [m], [m/s]; focal lengths [mm] (the mission's lens unit), zoom_rate
[mm/s], t [s] on the publisher's clock (simulation time for agent_sim). Samples carry no zenoh timestamp
in peer mode, hence `t` in the payload.

Decoding is all or nothing: a payload with a wrong schema or version, a missing or unexpected key, a
wrong type, or a NaN/inf anywhere raises PayloadError with the reason; nothing is half-read.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from . import _checks as c
from .zenoh_keys import chunk

__all__ = ["AGENT_STATE_SCHEMA", "CAMERA_ZOOM_SCHEMA", "MAX_PAYLOAD_BYTES", "VERSION", "AgentState",
           "PayloadError", "ZoomState", "decode_agent_state", "decode_zoom_state", "encode"]

VERSION = 1
AGENT_STATE_SCHEMA = "coverage.agent_state"
CAMERA_ZOOM_SCHEMA = "coverage.camera_zoom"
MAX_PAYLOAD_BYTES = 4096
_ZOOM_NUMBERS = ("t", "focal_length", "target_focal_length", "focal_min", "focal_max", "zoom_rate",
                 "hfov_deg")


class PayloadError(ValueError):
    """A zenoh payload that cannot be accepted; the message says why."""


def _agent_id(obj: dict[str, Any], what: str) -> int | str:
    v = obj["id"]
    try:
        chunk(v, "id")
    except ValueError as e:
        raise PayloadError(f"{what}.id: {e}") from None
    if v == "*":
        raise PayloadError(f"{what}.id must not be a wildcard")
    return v  # type: ignore[no-any-return]  # chunk() accepted it: an int or a key-chunk string


@dataclass(frozen=True)
class AgentState:
    """One agent's state. position `(x, y, z)` [m] and velocity [m/s] in world ENU, focal_length [mm]."""

    id: int | str
    t: float
    position: tuple[float, float, float]
    velocity: tuple[float, float, float]
    focal_length: float
    active: bool = True

    def to_json(self) -> dict[str, Any]:
        return {"schema": AGENT_STATE_SCHEMA, "v": VERSION, "id": self.id,
                "t": c.check_finite_out(self.t, "t", PayloadError),
                "position": [c.check_finite_out(x, "position", PayloadError) for x in self.position],
                "velocity": [c.check_finite_out(x, "velocity", PayloadError) for x in self.velocity],
                "focal_length": c.check_finite_out(self.focal_length, "focal_length", PayloadError),
                "active": bool(self.active)}


@dataclass(frozen=True)
class ZoomState:
    """One camera's zoom: current and commanded focal length, lens range [mm], rate [mm/s], hfov [deg]."""

    id: int | str
    t: float
    focal_length: float
    target_focal_length: float
    focal_min: float
    focal_max: float
    zoom_rate: float
    hfov_deg: float

    def to_json(self) -> dict[str, Any]:
        d = {"schema": CAMERA_ZOOM_SCHEMA, "v": VERSION, "id": self.id}
        for k in _ZOOM_NUMBERS:
            d[k] = c.check_finite_out(getattr(self, k), k, PayloadError)
        return d


def encode(state: AgentState | ZoomState) -> bytes:
    """Payload -> compact UTF-8 JSON bytes. Refuses (PayloadError) what decode would refuse: the
    decoder's own checks run on the payload before it goes (`_checks.dump_checked`), so the two cannot
    drift apart."""
    return c.dump_checked(state.to_json(), MAX_PAYLOAD_BYTES, PayloadError,
                          _agent_state if isinstance(state, AgentState) else _zoom_state)


def _header(obj: dict[str, Any], schema: str) -> None:
    if obj.get("schema") != schema:
        raise PayloadError(f"schema must be {schema!r}, got {obj.get('schema')!r}")
    v = obj.get("v")
    if v != VERSION or isinstance(v, bool):
        raise PayloadError(f"unsupported {schema} version {v!r} (this side reads version {VERSION})")


def decode_agent_state(data: bytes | bytearray | memoryview | str) -> AgentState:
    """Bytes -> AgentState, or PayloadError with the reason."""
    return _agent_state(c.load_json_object(data, MAX_PAYLOAD_BYTES, PayloadError))


def _agent_state(obj: dict[str, Any]) -> AgentState:
    _header(obj, AGENT_STATE_SCHEMA)
    w = "agent_state"
    c.exact_keys(obj, {"schema", "v", "id", "t", "position", "velocity", "focal_length", "active"}, set(),
                 PayloadError, w)
    return AgentState(id=_agent_id(obj, w), t=c.finite(obj, "t", PayloadError, w),
                      position=c.vector(obj, "position", 3, PayloadError, w),  # type: ignore[arg-type]
                      velocity=c.vector(obj, "velocity", 3, PayloadError, w),  # type: ignore[arg-type]
                      focal_length=c.finite(obj, "focal_length", PayloadError, w, positive=True),
                      active=c.boolean(obj, "active", PayloadError, w))


def decode_zoom_state(data: bytes | bytearray | memoryview | str) -> ZoomState:
    """Bytes -> ZoomState, or PayloadError with the reason."""
    return _zoom_state(c.load_json_object(data, MAX_PAYLOAD_BYTES, PayloadError))


def _zoom_state(obj: dict[str, Any]) -> ZoomState:
    _header(obj, CAMERA_ZOOM_SCHEMA)
    w = "camera_zoom"
    keys = set(_ZOOM_NUMBERS)
    c.exact_keys(obj, {"schema", "v", "id"} | keys, set(), PayloadError, w)
    z = ZoomState(id=_agent_id(obj, w), t=c.finite(obj, "t", PayloadError, w),
                  focal_length=c.finite(obj, "focal_length", PayloadError, w, positive=True),
                  target_focal_length=c.finite(obj, "target_focal_length", PayloadError, w, positive=True),
                  focal_min=c.finite(obj, "focal_min", PayloadError, w, positive=True),
                  focal_max=c.finite(obj, "focal_max", PayloadError, w, positive=True),
                  zoom_rate=c.finite(obj, "zoom_rate", PayloadError, w, lo=0.0),
                  hfov_deg=c.finite(obj, "hfov_deg", PayloadError, w, lo=0.0, hi=180.0))
    if not z.focal_min < z.focal_max:
        raise PayloadError(f"camera_zoom: need focal_min < focal_max, got {z.focal_min}, {z.focal_max}")
    return z
