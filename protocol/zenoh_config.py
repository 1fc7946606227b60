"""zenoh configuration for this project: explicit endpoints, multicast scouting always off, and the bus's
authentication (user-password, optionally over TLS) and access control.

A zenoh peer with default settings listens on every interface and scouts by UDP multicast; neither is
acceptable here (design.md, network rules). `loopback_config` builds the only kind of config the
project opens: mode peer/client/router, `listen/endpoints` and `connect/endpoints` given explicitly as
`tcp/127.0.0.1:PORT` (or another host when a user points a mission elsewhere; `tls/HOST:PORT` with
certificates), multicast scouting off. With multicast off, a peer that listens nowhere cannot be reached:
give every peer a listen port, or make everyone a client of one router.

Security (zenoh's own mechanisms, nothing home-made):
- `transport/auth/usrpwd`: a client logs in with `user` + `password` (`UserPassword`); a router given a
  `dictionary_file` (`user:password` lines) refuses any session that does not (anonymous or wrong
  password: "Unable to connect").
- `access_control` (`bus_access_control`): default deny; user `agent-<id>` (`agent_user`) may put only its
  own `agent/<id>/edges` and `agent/<id>/command`, declare only its own liveliness token
  `alive/<id>`, and subscribe to the states, the zoom, the edges and the liveliness tokens; user `gcs`
  (`SUPERVISOR_USER`, the supervisor's identity for a session that is not the router itself, e.g. a
  replay connecting as a client) may do everything under `coverage/<mission>/**`. The router's own
  session (the supervisor, and the controllers it runs in-process) is not a remote face: the rules do
  not apply to it.
- TLS (`TlsFiles`): the router listens on `tls/HOST:PORT` with a certificate and its private key; clients
  check it against a root CA (`transport/link/tls/...`); the user-password login runs inside TLS.
"""

from __future__ import annotations

import json
import operator
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from .zenoh_keys import ROOT, chunk

__all__ = ["LOOPBACK", "SUPERVISOR_USER", "TlsFiles", "UserPassword", "agent_user", "bus_access_control",
           "config_dict", "endpoint", "loopback_config"]

LOOPBACK = "127.0.0.1"
SUPERVISOR_USER = "gcs"  # the supervisor's user name on the bus
_MODES = ("peer", "client", "router")
_SCHEMES = ("tcp/", "tls/")


def endpoint(port: int, host: str = LOOPBACK, scheme: str = "tcp") -> str:
    """`tcp/HOST:PORT` (or `tls/HOST:PORT`), the only locator forms the project uses."""
    if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
        raise ValueError(f"zenoh port must be an integer within 1..65535, got {port!r}")
    if not host or any(ch in host for ch in "/ "):
        raise ValueError(f"bad zenoh host {host!r}")
    if scheme not in ("tcp", "tls"):
        raise ValueError(f"zenoh endpoint scheme must be tcp or tls, got {scheme!r}")
    return f"{scheme}/{host}:{port}"


def _id(agent_id: Any) -> str:
    """An agent id as its key chunk (ints of any kind, numpy's included, or strings)."""
    if not isinstance(agent_id, str | bool):
        agent_id = operator.index(agent_id)
    out = chunk(agent_id, "agent id")
    if out == "*":
        raise ValueError("agent id must be one agent's, not the wildcard '*'")
    return out


def agent_user(agent_id: Any) -> str:
    """The bus user name of agent `agent_id`'s controller: `agent-<id>`."""
    return f"agent-{_id(agent_id)}"


@dataclass(frozen=True)
class UserPassword:
    """A client's login (zenoh `transport/auth/usrpwd`). The password never appears in repr or logs."""

    user: str
    password: str = field(repr=False)


@dataclass(frozen=True)
class TlsFiles:
    """PEM files for TLS links: a router's `certificate` + `private_key`, a client's `root_ca` (the CA
    that signed the router's certificate). Paths only."""

    certificate: str = ""
    private_key: str = ""
    root_ca: str = ""


def bus_access_control(mission: str, agent_ids: Iterable[str | int]) -> dict[str, Any]:
    """zenoh's `access_control` for a mission's router: default deny, one subject per agent user, the
    supervisor user allowed everything under the mission's keys. Declarations are filtered too: what an
    agent may not subscribe to, it never receives."""
    m = f"{ROOT}/{chunk(mission, 'mission')}"
    ids = [_id(i) for i in agent_ids]
    readable = [f"{m}/agent/*/state", f"{m}/camera/*/zoom", f"{m}/agent/*/edges"]
    alive = f"{m}/alive/*"
    rules: list[dict[str, Any]] = [
        # What every controller may subscribe to, and receive.
        {"id": "agents-subscribe", "messages": ["declare_subscriber"], "flows": ["ingress", "egress"],
         "permission": "allow", "key_exprs": readable},
        {"id": "agents-watch", "messages": ["declare_liveliness_subscriber"], "flows": ["ingress", "egress"],
         "permission": "allow", "key_exprs": [alive]},
        {"id": "agents-receive", "messages": ["put"], "flows": ["egress"], "permission": "allow",
         "key_exprs": readable},
        {"id": "agents-see-alive", "messages": ["liveliness_token"], "flows": ["egress"], "permission": "allow",
         "key_exprs": [alive]},
        # A publisher sends only where it knows of a subscriber: a controller learns of the supervisor's
        # command subscriber (it may not subscribe to commands itself: egress only).
        {"id": "agents-learn-command-subscriber", "messages": ["declare_subscriber"], "flows": ["egress"],
         "permission": "allow", "key_exprs": [f"{m}/agent/*/command"]},
        {"id": "supervisor-all", "messages": ["put", "delete", "declare_subscriber", "query", "reply",
                                              "declare_queryable", "liveliness_token", "liveliness_query",
                                              "declare_liveliness_subscriber"],
         "flows": ["ingress", "egress"], "permission": "allow", "key_exprs": [f"{m}/**"]},
    ]
    subjects: list[dict[str, Any]] = [{"id": "supervisor", "usernames": [SUPERVISOR_USER]}]
    policies: list[dict[str, Any]] = [{"id": "supervisor", "rules": ["supervisor-all"], "subjects": ["supervisor"]}]
    shared = ["agents-subscribe", "agents-watch", "agents-receive", "agents-see-alive",
              "agents-learn-command-subscriber"]
    for i in ids:
        rules.append({"id": f"agent-{i}-publish", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
                      "key_exprs": [f"{m}/agent/{i}/edges", f"{m}/agent/{i}/command"]})
        rules.append({"id": f"agent-{i}-token", "messages": ["liveliness_token"], "flows": ["ingress"],
                      "permission": "allow", "key_exprs": [f"{m}/alive/{i}"]})
        subjects.append({"id": f"agent-{i}", "usernames": [agent_user(i)]})
        policies.append({"id": f"agent-{i}", "rules": [f"agent-{i}-publish", f"agent-{i}-token", *shared],
                         "subjects": [f"agent-{i}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def config_dict(mode: str = "peer", listen: Iterable[int | str] = (), connect: Iterable[int | str] = (), *,
                user: str | None = None, dictionary_file: str | None = None,
                access_control: dict[str, Any] | None = None, tls: TlsFiles | None = None) -> dict[str, Any]:
    """The settings `loopback_config` applies, as a plain dict (key path -> value), for logs and tests: the
    login's user name but never its password.

    `listen`/`connect` items are ports (-> tcp/127.0.0.1:PORT) or full `tcp/HOST:PORT` (`tls/HOST:PORT`)
    endpoints. user: the client's login name; dictionary_file: a router's `user:password` file (every
    session must log in); access_control: a router's rules (`bus_access_control`); tls: PEM paths.
    """
    if mode not in _MODES:
        raise ValueError(f"zenoh mode must be one of {_MODES}, got {mode!r}")
    lis = [e if isinstance(e, str) else endpoint(e) for e in listen]
    con = [e if isinstance(e, str) else endpoint(e) for e in connect]
    for e in lis + con:
        if not e.startswith(_SCHEMES):
            raise ValueError(f"zenoh endpoints must be tcp/HOST:PORT (or tls/HOST:PORT), got {e!r}")
    if mode == "client" and (lis or not con):
        raise ValueError("a zenoh client connects to at least one endpoint and listens on none")
    if mode in ("peer", "router") and not lis:
        raise ValueError(f"a zenoh {mode} needs a listen endpoint: with multicast scouting off nobody "
                         "could reach it otherwise")
    out: dict[str, Any] = {"mode": mode, "listen/endpoints": lis, "connect/endpoints": con,
                           "scouting/multicast/enabled": False}
    if user is not None:
        if not user or ":" in user:
            raise ValueError(f"zenoh user name must be non-empty without ':', got {user!r}")
        out["transport/auth/usrpwd/user"] = user
    if dictionary_file is not None:
        out["transport/auth/usrpwd/dictionary_file"] = str(dictionary_file)
    if access_control is not None:
        out["access_control"] = access_control
    uses_tls = any(e.startswith("tls/") for e in lis + con)
    if tls is not None:
        if any(e.startswith("tls/") for e in lis):
            if not (tls.certificate and tls.private_key):
                raise ValueError("a tls/ listen endpoint needs a certificate and its private key")
            out["transport/link/tls/listen_certificate"] = str(tls.certificate)
            out["transport/link/tls/listen_private_key"] = str(tls.private_key)
        if any(e.startswith("tls/") for e in con):
            if not tls.root_ca:
                raise ValueError("a tls/ connect endpoint needs the root CA certificate that signed the router's")
            out["transport/link/tls/root_ca_certificate"] = str(tls.root_ca)
    elif uses_tls:
        raise ValueError("tls/ endpoints need certificate files (TlsFiles)")
    return out


def loopback_config(mode: str = "peer", listen: Iterable[int | str] = (), connect: Iterable[int | str] = (), *,
                    login: UserPassword | None = None, dictionary_file: str | None = None,
                    access_control: dict[str, Any] | None = None, tls: TlsFiles | None = None) -> Any:
    """A `zenoh.Config` with the settings of `config_dict` (and the login's password). Import of zenoh is
    deferred to here."""
    import zenoh

    settings = config_dict(mode, listen, connect, user=login.user if login else None,
                           dictionary_file=dictionary_file, access_control=access_control, tls=tls)
    if login is not None:
        if not login.password:
            raise ValueError(f"zenoh user {login.user!r}: empty password")
        settings["transport/auth/usrpwd/password"] = login.password
    cfg = zenoh.Config()
    for key, value in settings.items():
        cfg.insert_json5(key, json.dumps(value))
    return cfg
