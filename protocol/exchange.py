"""zenoh payloads of the per-agent controllers' exchange: neighbour data (edges) and commands (JSON, UTF-8).

    {"schema": "coverage.agent_edges", "v": 1, "id": 3, "t": 12.5, "edges": [1, 4]}
    {"schema": "coverage.agent_command", "v": 1, "id": 3, "t": 12.5, "u": [vx, vy, vz, dl],
     "u_nom": [...], "grad": [...], "h_min": 0.4 | null, "status": "solved"}

`edges`: the ids j with (i, j) in the neighbour graph G, as agent i perceived them from the states of
step `t` (what its neighbours need for their barriers). `u`: the filtered input for the step starting at
`t`, world ENU [m/s] and focal-length rate [mm/s]; `u_nom` the nominal input, `grad` the raw dH/dp_i,
`h_min` the least barrier value of i's triangles (null without triangles), `status` the QP's status.
`t` [s] is the mission clock of the state the controller used (the step's identity).

Decoding is all or nothing, as in `protocol.payloads`: PayloadError with the reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from . import _checks as c
from .payloads import MAX_PAYLOAD_BYTES, VERSION, PayloadError, _agent_id, _header

__all__ = ["AGENT_COMMAND_SCHEMA", "AGENT_EDGES_SCHEMA", "AgentCommand", "AgentEdges", "decode_agent_command",
           "decode_agent_edges", "encode_exchange"]

AGENT_EDGES_SCHEMA = "coverage.agent_edges"
AGENT_COMMAND_SCHEMA = "coverage.agent_command"
_MAX_EDGES = 254
_MAX_STATUS = 200


@dataclass(frozen=True)
class AgentEdges:
    """Agent `id`'s neighbours in G at step time `t` [s]: ids, ascending, without `id` itself; and,
    optionally, its gradient dH/dp_id of that step (4 numbers), with which the members of a guarded
    triangle share its decrease budget as the team's joint filter would (gcs.core.controller.decide)."""

    id: int
    t: float
    edges: tuple[int, ...]
    grad: tuple[float, ...] | None = None

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"schema": AGENT_EDGES_SCHEMA, "v": VERSION, "id": self.id,
                               "t": c.check_finite_out(self.t, "t", PayloadError),
                               "edges": sorted(int(j) for j in self.edges)}
        if self.grad is not None:
            out["grad"] = [c.check_finite_out(float(g), "grad", PayloadError) for g in self.grad]
        return out


@dataclass(frozen=True)
class AgentCommand:
    """Agent `id`'s decision for the step at `t` [s]: u, u_nom, grad (4 each), h_min (or None), status."""

    id: int
    t: float
    u: tuple[float, float, float, float]
    u_nom: tuple[float, float, float, float]
    grad: tuple[float, float, float, float]
    h_min: float | None
    status: str

    def to_json(self) -> dict[str, Any]:
        def vec(name: str) -> list[float]:
            v = getattr(self, name)
            if len(v) != 4:
                raise PayloadError(f"{name} must have 4 numbers, got {len(v)}")
            return [c.check_finite_out(float(x), name, PayloadError) for x in v]

        h = None if self.h_min is None else c.check_finite_out(float(self.h_min), "h_min", PayloadError)
        return {"schema": AGENT_COMMAND_SCHEMA, "v": VERSION, "id": self.id,
                "t": c.check_finite_out(self.t, "t", PayloadError), "u": vec("u"), "u_nom": vec("u_nom"),
                "grad": vec("grad"), "h_min": h, "status": str(self.status)[:_MAX_STATUS]}


def encode_exchange(obj: AgentEdges | AgentCommand) -> bytes:
    """Payload -> compact UTF-8 JSON bytes; refuses (PayloadError) what the decoder would refuse (its own
    checks run on the payload before it goes, `_checks.dump_checked`)."""
    return c.dump_checked(obj.to_json(), MAX_PAYLOAD_BYTES, PayloadError,
                          _agent_edges if isinstance(obj, AgentEdges) else _agent_command)


def _int_id(obj: dict[str, Any], what: str) -> int:
    v = _agent_id(obj, what)
    if not isinstance(v, int):
        raise PayloadError(f"{what}.id must be a non-negative integer, got {v!r}")
    return v


def decode_agent_edges(data: bytes | bytearray | memoryview | str) -> AgentEdges:
    """Bytes -> AgentEdges, or PayloadError with the reason."""
    return _agent_edges(c.load_json_object(data, MAX_PAYLOAD_BYTES, PayloadError))


def _agent_edges(obj: dict[str, Any]) -> AgentEdges:
    _header(obj, AGENT_EDGES_SCHEMA)
    w = "agent_edges"
    c.exact_keys(obj, {"schema", "v", "id", "t", "edges"}, {"grad"}, PayloadError, w)
    own = _int_id(obj, w)
    grad = c.vector(obj, "grad", 4, PayloadError, w) if "grad" in obj else None
    edges = obj["edges"]
    if not isinstance(edges, list) or len(edges) > _MAX_EDGES:
        raise PayloadError(f"{w}.edges must be a list of at most {_MAX_EDGES} agent ids, got {edges!r}"[:300])
    for k, j in enumerate(edges):
        if isinstance(j, bool) or not isinstance(j, int) or j < 0:
            raise PayloadError(f"{w}.edges[{k}] must be a non-negative integer, got {j!r}")
        if j == own:
            raise PayloadError(f"{w}.edges[{k}] = {j}: an agent is not its own neighbour")
    if len(set(edges)) != len(edges):
        raise PayloadError(f"{w}.edges has repeated ids: {edges!r}")
    return AgentEdges(own, c.finite(obj, "t", PayloadError, w), tuple(sorted(edges)), grad)


def decode_agent_command(data: bytes | bytearray | memoryview | str) -> AgentCommand:
    """Bytes -> AgentCommand, or PayloadError with the reason."""
    return _agent_command(c.load_json_object(data, MAX_PAYLOAD_BYTES, PayloadError))


def _agent_command(obj: dict[str, Any]) -> AgentCommand:
    _header(obj, AGENT_COMMAND_SCHEMA)
    w = "agent_command"
    c.exact_keys(obj, {"schema", "v", "id", "t", "u", "u_nom", "grad", "h_min", "status"}, set(), PayloadError, w)
    h = obj["h_min"]
    if h is not None:
        h = c.finite(obj, "h_min", PayloadError, w)
    status = obj["status"]
    if not isinstance(status, str) or len(status) > _MAX_STATUS:
        raise PayloadError(f"{w}.status must be a string of at most {_MAX_STATUS} characters")
    return AgentCommand(_int_id(obj, w), c.finite(obj, "t", PayloadError, w),
                        c.vector(obj, "u", 4, PayloadError, w),  # type: ignore[arg-type]
                        c.vector(obj, "u_nom", 4, PayloadError, w),  # type: ignore[arg-type]
                        c.vector(obj, "grad", 4, PayloadError, w),  # type: ignore[arg-type]
                        h if h is None or math.isfinite(h) else None, status)
