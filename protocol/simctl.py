"""Control interface of the simulator (agent_sim): JSON over UDP on 127.0.0.1, one datagram each way.

The supervisor and tests drive the simulator through this, never by importing agent_sim.

Request  `{"v": 1, "id": <int>, "op": <op>, ...}`; reply `{"v": 1, "id": <same>, "ok": true, ...}` or
`{"v": 1, "id": <same>, "ok": false, "error": "<reason>"}`. Ops:

    ping                                  -> t, lockstep
    step     dt [s] (sim time, > 0)       -> t, ticks. Lockstep only: advances by whole physics ticks
                                             until at least dt has passed; the reply is sent after the
                                             telemetry of the last tick has gone out.
    status                                -> t, lockstep, vehicles, speed_up, tick_hz, stats {...}
    truth                                 -> t, vehicles: [{sysid, position, velocity (world ENU), yaw
                                             (ENU, rad), focal_length, mode, armed, link}]
    fault    sysid, kind, at (sim s|null) -> scheduled. kind "silence": the vehicle's link goes dead (no
                                             MAVLink in or out, no zenoh), the vehicle flies on and runs
                                             its own failsafe; "remove": it vanishes (link dead and its
                                             motion frozen); "restore" (a silenced link back), "clear",
                                             or settings "loss=0.2,latency=0.1"
                                             (protocol.simfaults' WHAT: loss, latency, jitter, noise,
                                             bias, wind, gust, battery, ...). sysid 0: every vehicle (not
                                             for silence and remove). at null = now.
    restore  sysid                        -> the link of a silenced vehicle comes back.

The server remembers the last reply per client address, so a request re-sent with the same id after a
lost reply is answered again without being executed twice.

Authentication: a simulator started with a control token (`AGENT_SIM_CONTROL_TOKEN` in its environment, as
`gcs run --sim` starts it) answers only requests that carry it, `"token": "<the token>"` in every request;
anything else (no token, a wrong one, not even JSON) is dropped unanswered, so another local process can
neither step, fault nor read the simulator, nor learn that it listens. The client sends the token it was
given, by default `AGENT_SIM_CONTROL_TOKEN` from its own environment. The token travels in the clear on
127.0.0.1, which only root can capture.

The client's socket is connected to the server's address, so a simulator that is gone (nothing bound to
the port: the kernel answers ICMP port unreachable) fails a request at once with "connection refused"
instead of after every timeout.
"""

from __future__ import annotations

import hmac
import itertools
import json
import math
import os
import socket
import time
from typing import Any

from . import _checks as c
from .simfaults import FaultSyntaxError, parse_what

__all__ = ["FAULT_KINDS", "MAX_DATAGRAM", "OPS", "PROBE", "TOKEN_ENV", "SimControlClient", "SimControlError",
           "Unauthorized", "decode_reply", "decode_request", "encode_reply", "encode_request"]

VERSION = 1
MAX_DATAGRAM = 65000
OPS = ("ping", "step", "status", "truth", "fault", "restore")
FAULT_KINDS = ("silence", "remove", "restore", "clear")  # and settings (protocol.simfaults)
PROBE = 0.25  # [s] a request without a reply is re-sent this often
REFUSED_LIMIT = 2  # "connection refused" this many times for one request: the simulator is gone
TOKEN_ENV = "AGENT_SIM_CONTROL_TOKEN"  # the control token, passed in the environment (not visible in `ps`)


class SimControlError(RuntimeError):
    """The simulator refused a control request, or a control message was malformed."""


class _Malformed(ValueError):
    pass


class Unauthorized(ValueError):
    """A request without the server's control token (or with another): to be dropped unanswered."""


def encode_request(req_id: int, op: str, token: str | None = None, **args: Any) -> bytes:
    req = {"v": VERSION, "id": req_id, "op": op, **args}
    if token is not None:
        req["token"] = token
    decode_request(json.dumps(req).encode(), token)  # validate what we send with the server's own check
    return json.dumps(req, allow_nan=False).encode()


def decode_request(data: bytes, token: str | None = None) -> dict[str, Any]:
    """Validate a request; returns a dict with `id`, `op` and the op's arguments. Raises ValueError; with a
    `token`, first Unauthorized unless the request is a JSON object carrying exactly that token."""
    try:
        obj = c.load_json_object(data, MAX_DATAGRAM, _Malformed)
    except _Malformed:
        if token is not None:
            raise Unauthorized("not a request") from None
        raise
    if token is not None:
        given = obj.get("token")
        if not isinstance(given, str) or not hmac.compare_digest(given.encode(), token.encode()):
            raise Unauthorized("no control token" if given is None else "wrong control token")
    elif "token" in obj and not isinstance(obj["token"], str):
        raise _Malformed("request: token must be a string")
    obj.pop("token", None)
    what = "request"
    if obj.get("v") != VERSION:
        raise _Malformed(f"unsupported control version {obj.get('v')!r}, this side speaks {VERSION}")
    for k in ("id", "op"):
        if k not in obj:
            raise _Malformed(f"request: missing key {k!r}")
    c.integer(obj, "id", _Malformed, what, lo=0, hi=2**53)
    op = obj["op"]
    if op not in OPS:
        raise _Malformed(f"unknown op {op!r}; known: {', '.join(OPS)}")
    base = {"v", "id", "op"}
    if op == "step":
        c.exact_keys(obj, base | {"dt"}, set(), _Malformed, what)
        c.finite(obj, "dt", _Malformed, what, positive=True, hi=3600.0)
    elif op == "fault":
        c.exact_keys(obj, base | {"sysid", "kind"}, {"at"}, _Malformed, what)
        c.integer(obj, "sysid", _Malformed, what, lo=0, hi=254)
        if not isinstance(obj["kind"], str) or len(obj["kind"]) > 1000:
            raise _Malformed("fault kind must be a string (at most 1000 characters)")
        try:
            action, _ = parse_what(obj["kind"])
        except FaultSyntaxError as e:
            raise _Malformed(f"fault kind: {e}") from None
        if obj["sysid"] == 0 and action in ("silence", "remove"):
            raise _Malformed(f"fault {action}: one vehicle's sysid, not 0 (all)")
        if obj.get("at") is not None:
            c.finite(obj, "at", _Malformed, what, lo=0.0)
    elif op == "restore":
        c.exact_keys(obj, base | {"sysid"}, set(), _Malformed, what)
        c.integer(obj, "sysid", _Malformed, what, lo=1, hi=254)
    else:
        c.exact_keys(obj, base, set(), _Malformed, what)
    return obj


def encode_reply(req_id: int | None, ok: bool, error: str | None = None, **fields: Any) -> bytes:
    rep: dict[str, Any] = {"v": VERSION, "id": req_id, "ok": ok, **fields}
    if not ok:
        rep["error"] = error or "error"
    return json.dumps(rep, allow_nan=False).encode()


def decode_reply(data: bytes) -> dict[str, Any]:
    obj = c.load_json_object(data, MAX_DATAGRAM, _Malformed)
    if obj.get("v") != VERSION or "ok" not in obj or "id" not in obj:
        raise _Malformed(f"not a control reply: {str(obj)[:200]}")
    return obj


class PendingRequest:
    """A request `SimControlClient.send` has sent, whose reply `reply()` waits for."""

    def __init__(self, client: SimControlClient, op: str, req_id: int, data: bytes):
        self.client, self.op, self.req_id, self.data = client, op, req_id, data
        self.deadline = time.monotonic() + client.timeout * (client.retries + 1)
        self.refused = 0
        self._unsent = not self._send()

    def _send(self) -> bool:
        try:
            self.client._sock.send(self.data)
        except ConnectionRefusedError:  # ICMP port unreachable from an earlier datagram: no socket on the port
            self.refused += 1
            return False
        return True

    def reply(self) -> dict[str, Any]:
        """The reply (raises SimControlError: refused, an error reply, or none before the deadline)."""
        c, op = self.client, self.op
        sock = c._sock
        while True:
            now = time.monotonic()
            if now >= self.deadline:
                break
            if self.refused >= REFUSED_LIMIT:
                raise SimControlError(f"{op}: connection refused: nothing listens on the control port "
                                      f"{c.address[0]}:{c.address[1]} (the simulator is gone)") from None
            if self._unsent:  # re-sent (same id) after a timeout or a refusal
                if not self._send():
                    time.sleep(0.02)
                    continue
            self._unsent = True
            try:
                sock.settimeout(max(1e-3, min(PROBE, c.timeout, self.deadline - now)))
                while True:
                    rep = decode_reply(sock.recv(MAX_DATAGRAM))
                    if rep["id"] == self.req_id:
                        break  # a late reply to an earlier request (or a re-sent one) is dropped
            except TimeoutError:
                continue
            except ConnectionRefusedError:
                self.refused += 1
                time.sleep(0.02)
                continue
            if not rep["ok"]:
                raise SimControlError(f"{op}: {rep.get('error')}")
            return rep
        raise SimControlError(f"{op}: no reply from the simulator at {c.address} "
                              f"within {c.timeout * (c.retries + 1):g} s")


class SimControlClient:
    """Client of the control port. Blocking; one request at a time; safe to re-send after a timeout.

    >>> sim = SimControlClient(14600)          # doctest: +SKIP
    >>> sim.step(0.02)                          # doctest: +SKIP
    0.02
    """

    def __init__(self, port: int, host: str = "127.0.0.1", timeout: float = 5.0, retries: int = 2,
                 token: str | None = None):
        """token: the simulator's control token (default: $AGENT_SIM_CONTROL_TOKEN, or none)."""
        if not 1 <= port <= 65535:
            raise ValueError(f"control port must be within 1..65535, got {port}")
        if not (math.isfinite(timeout) and timeout > 0):
            raise ValueError(f"timeout must be > 0, got {timeout}")
        self.address = (host, port)
        self.token = token if token is not None else (os.environ.get(TOKEN_ENV) or None)
        self.timeout = timeout
        self.retries = retries
        self._ids = itertools.count(1)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("127.0.0.1", 0))
        self._sock.connect(self.address)  # only the server's replies; its absence reported by the kernel

    def request(self, op: str, **args: Any) -> dict[str, Any]:
        """Send one request and wait for its reply, at most `timeout` x (1 + `retries`) seconds. Raises
        SimControlError. The request is re-sent every PROBE seconds without a reply (the server answers a
        re-sent id from its memory, never executing it twice): a simulator that dies while it holds the
        request is then seen within PROBE plus milliseconds (connection refused), not after the timeout."""
        return self.send(op, **args).reply()

    def send(self, op: str, **args: Any) -> PendingRequest:
        """Send one request now; its `reply()` waits for the answer later, with `request`'s rules (the
        deadline counts from now). One pending request at a time: a reply to any other id is dropped."""
        req_id = next(self._ids)
        return PendingRequest(self, op, req_id, encode_request(req_id, op, self.token, **args))

    def ping(self) -> dict[str, Any]:
        return self.request("ping")

    def step(self, dt: float) -> float:
        """Lockstep: advance the simulation by dt [s]; returns the new sim time [s]."""
        t: float = float(self.request("step", dt=float(dt))["t"])
        return t

    def advance(self, duration: float, dt: float) -> float:
        """Step repeatedly by dt until `duration` [s] of sim time has passed; returns the sim time."""
        t: float = float(self.ping()["t"])
        end = t + duration
        while t < end - 1e-9:
            t = self.step(min(dt, end - t))
        return t

    def status(self) -> dict[str, Any]:
        return self.request("status")

    def truth(self) -> dict[str, Any]:
        """Ground truth of every vehicle (world ENU), for tests and logs; not what a controller should use."""
        return self.request("truth")

    def fault(self, sysid: int, kind: str = "silence", at: float | None = None) -> dict[str, Any]:
        return self.request("fault", sysid=int(sysid), kind=kind, at=None if at is None else float(at))

    def restore(self, sysid: int) -> dict[str, Any]:
        return self.request("restore", sysid=int(sysid))

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> SimControlClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
