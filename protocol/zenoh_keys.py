"""zenoh key expressions of a mission. One place, so publishers and subscribers cannot drift apart.

    coverage/<mission>/agent/<id>/state    AgentState, published by the supervisor from agent <id>'s telemetry
    coverage/<mission>/agent/<id>/edges    AgentEdges (protocol.exchange), agent <id>'s neighbour data
    coverage/<mission>/agent/<id>/command  AgentCommand (protocol.exchange), agent <id>'s controller output
    coverage/<mission>/camera/<id>/zoom    ZoomState, published by the camera (the simulator's or a bridge)
    coverage/<mission>/alive/<id>          liveliness token of agent <id>'s controller
    coverage/<mission>/camera/<id>/alive   liveliness token of camera <id>

<mission> and <id> are single key chunks: non-empty, no '/', and none of zenoh's special characters.
"""

from __future__ import annotations

import re

__all__ = ["ROOT", "agent_command_key", "agent_edges_key", "agent_state_key", "alive_key", "camera_alive_key",
           "camera_zoom_key", "chunk",
           "id_from_key"]

ROOT = "coverage"
_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")


def chunk(value: str | int, what: str = "key chunk") -> str:
    """Validate one key chunk; `*` is allowed alone, as the single-chunk wildcard for subscribers."""
    if isinstance(value, bool):
        raise ValueError(f"{what} must be a string or an integer, got {value!r}")
    if isinstance(value, int):
        if value < 0:
            raise ValueError(f"{what} must be >= 0, got {value}")
        return str(value)
    if value == "*" or (isinstance(value, str) and _CHUNK.match(value)):
        return value
    raise ValueError(f"{what} must match [A-Za-z0-9_.-]+ (or be '*'), got {value!r}")


def agent_state_key(mission: str, agent_id: str | int = "*") -> str:
    return f"{ROOT}/{chunk(mission, 'mission')}/agent/{chunk(agent_id, 'agent id')}/state"


def agent_edges_key(mission: str, agent_id: str | int = "*") -> str:
    return f"{ROOT}/{chunk(mission, 'mission')}/agent/{chunk(agent_id, 'agent id')}/edges"


def agent_command_key(mission: str, agent_id: str | int = "*") -> str:
    return f"{ROOT}/{chunk(mission, 'mission')}/agent/{chunk(agent_id, 'agent id')}/command"


def camera_zoom_key(mission: str, agent_id: str | int = "*") -> str:
    return f"{ROOT}/{chunk(mission, 'mission')}/camera/{chunk(agent_id, 'agent id')}/zoom"


def alive_key(mission: str, agent_id: str | int = "*") -> str:
    return f"{ROOT}/{chunk(mission, 'mission')}/alive/{chunk(agent_id, 'agent id')}"


def camera_alive_key(mission: str, agent_id: str | int = "*") -> str:
    return f"{ROOT}/{chunk(mission, 'mission')}/camera/{chunk(agent_id, 'agent id')}/alive"


def id_from_key(key: str) -> str:
    """The <id> chunk of any of the keys above (e.g. for a liveliness sample). Raises ValueError."""
    parts = str(key).split("/")
    if len(parts) >= 4 and parts[0] == ROOT and parts[2] in ("agent", "camera", "alive"):
        return parts[3]
    raise ValueError(f"not a coverage key with an id: {key!r}")
