"""zenoh configuration for this project: explicit loopback endpoints, multicast scouting always off.

A zenoh peer with default settings listens on every interface and scouts by UDP multicast; neither is
acceptable here (design.md, network rules). `loopback_config` builds the only kind of config the
project opens: mode peer/client/router, `listen/endpoints` and `connect/endpoints` given explicitly as
`tcp/127.0.0.1:PORT` (or another host when a user points a mission elsewhere), multicast scouting off.
With multicast off, a peer that listens nowhere cannot be reached: give every peer a listen port, or
make everyone a client of one router.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from typing import Any

__all__ = ["LOOPBACK", "endpoint", "loopback_config", "config_dict"]

LOOPBACK = "127.0.0.1"
_MODES = ("peer", "client", "router")


def endpoint(port: int, host: str = LOOPBACK) -> str:
    """`tcp/HOST:PORT`, the only locator form the project uses."""
    if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
        raise ValueError(f"zenoh port must be an integer within 1..65535, got {port!r}")
    if not host or any(ch in host for ch in "/ "):
        raise ValueError(f"bad zenoh host {host!r}")
    return f"tcp/{host}:{port}"


def config_dict(mode: str = "peer", listen: Iterable[int | str] = (),
                connect: Iterable[int | str] = ()) -> dict[str, Any]:
    """The settings `loopback_config` applies, as a plain dict (key path -> value), for logs and tests.

    `listen`/`connect` items are ports (-> tcp/127.0.0.1:PORT) or full `tcp/HOST:PORT` endpoints.
    """
    if mode not in _MODES:
        raise ValueError(f"zenoh mode must be one of {_MODES}, got {mode!r}")
    lis = [e if isinstance(e, str) else endpoint(e) for e in listen]
    con = [e if isinstance(e, str) else endpoint(e) for e in connect]
    for e in lis + con:
        if not e.startswith("tcp/"):
            raise ValueError(f"zenoh endpoints must be tcp/HOST:PORT, got {e!r}")
    if mode == "client" and (lis or not con):
        raise ValueError("a zenoh client connects to at least one endpoint and listens on none")
    if mode in ("peer", "router") and not lis:
        raise ValueError(f"a zenoh {mode} needs a listen endpoint: with multicast scouting off nobody "
                         "could reach it otherwise")
    return {"mode": mode, "listen/endpoints": lis, "connect/endpoints": con,
            "scouting/multicast/enabled": False}


def loopback_config(mode: str = "peer", listen: Iterable[int | str] = (),
                    connect: Iterable[int | str] = ()) -> Any:
    """A `zenoh.Config` with the settings of `config_dict`. Import of zenoh is deferred to here."""
    import zenoh

    cfg = zenoh.Config()
    for key, value in config_dict(mode, listen, connect).items():
        cfg.insert_json5(key, json.dumps(value))
    return cfg
