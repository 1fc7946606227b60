"""The zenoh bus of a run: one session, the mission's key expressions, decoded samples to handlers.

The supervisor (`gcs run`) opens a `router` on tcp/127.0.0.1:PORT (multicast scouting off; `router_config`:
every session logs in, access control per agent); controllers in the same process use that session,
`gcs agent` processes connect to it as clients with their own login. Every handler
gets decoded payloads only, and only of the mission's agents: a sample on the key of an id that is no
agent of the mission is dropped before it is decoded (`unknown_agent`), a malformed one, or one whose
payload id is not its key's id, is dropped (`bad_payload`); both are counted and reported through
`events`, which rate-limits them per kind. Close the bus (or use it as a context manager): zenoh runs
plain-function handlers on non-daemon threads, and an open session would keep the interpreter alive.

What this session puts reaches this session's own subscribers in the putting thread, at once (`put`: the
same checks and decoding as a sample from the network, one decode per put for all of them), and goes to
the network for every other session (publishers declared `allowed_destination=REMOTE`): zenoh would hand
a local sample to its own thread, which then holds the GIL while it decodes, and the putting thread waits
for it (about 2 ms a put in a flight, most of a control step's exchange). The in-process controllers
and the supervisor thus exchange through memory, in order and deterministically, while everything still
goes out on zenoh for anyone who listens.

What comes from the network is decoded within a budget per key (`KEY_BURST` at once, `KEY_RATE` a
second): a flood on one key, a teammate's included, is dropped undecoded beyond it (`rate_limited`).

`TimedSamples` keeps what arrived per agent for readers that pick by time: a sample stamped far in the
future or the past never hides the good ones (the "keep the newest by t" rule it replaces let one sample
stamped t = 1e9 block an agent for good).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from protocol.payloads import PayloadError
from protocol.zenoh_config import TlsFiles, UserPassword, bus_access_control, loopback_config

EventSink = Callable[..., None]
EPS = 1e-9  # [s] two stamps this close are the same step
# Per key, what a session hears from the network is decoded within a budget: KEY_BURST samples at once,
# KEY_RATE a wall second on average (a key carries one sample a control step: 20 a second at dt = 50 ms,
# a few hundred in a lockstep flight far faster than real time); the rest is dropped undecoded and
# counted (`rate_limited`). A flood on a teammate's key costs the receivers that budget, not a core.
KEY_BURST = 32
KEY_RATE = 200.0  # [samples / wall s]
_MAX_BUCKETS = 4096  # keys tracked at once (a flood on many keys resets the table, never grows it)


def open_config(mode: str, listen: list[str] | None = None, connect: list[str] | None = None, *,
                login: UserPassword | None = None, tls: TlsFiles | None = None):
    """A session's config; login: a client's user and password (the supervisor's router requires one)."""
    return loopback_config(mode, listen=listen or [], connect=connect or [], login=login, tls=tls)


def router_config(mission_name: str, agent_ids: Iterable[int | str], listen: list[str], users_file: str | None,
                  tls: TlsFiles | None = None):
    """The supervisor's router: every session must log in with a user of `users_file` (zenoh's
    `dictionary_file`), and the mission's access control applies (protocol.zenoh_config.bus_access_control:
    default deny, each agent puts only its own edges and command and declares only its own token).
    users_file None: no authentication, no access control (an open bus, for tests of the bus itself)."""
    if users_file is None:
        return loopback_config("router", listen=listen, tls=tls)
    return loopback_config("router", listen=listen, dictionary_file=str(users_file),
                           access_control=bus_access_control(mission_name, agent_ids), tls=tls)


def key_id(key: str) -> str | None:
    """The <id> chunk of coverage/<mission>/<kind>/<id>/..., or None."""
    parts = key.split("/")
    return parts[3] if len(parts) >= 4 else None


class TimedSamples:
    """The last `depth` samples (anything with `.id` and `.t`) of each id, in arrival order, with an
    arrival number. Not locked: the owner holds its condition around every call."""

    def __init__(self, depth: int = 8):
        self.depth = int(depth)
        self._by_id: dict[int, deque[tuple[int, Any]]] = {}
        self.seq = 0

    def add(self, item: Any) -> int:
        dq = self._by_id.get(item.id)
        if dq is None:
            dq = self._by_id[item.id] = deque(maxlen=self.depth)
        self.seq += 1
        dq.append((self.seq, item))
        return self.seq

    def ids(self) -> list[int]:
        return sorted(self._by_id)

    def __contains__(self, j: object) -> bool:
        return j in self._by_id

    def since(self, j: int, seq: int) -> list[tuple[int, Any]]:
        """(arrival number, sample) of id j that arrived after arrival number `seq`, oldest first."""
        return [(n, x) for n, x in self._by_id.get(j, ()) if n > seq]

    def exact(self, j: int, t: float) -> Any | None:
        """Id j's sample stamped t (the last to arrive if several), or None."""
        for _, x in reversed(self._by_id.get(j, ())):
            if abs(x.t - t) <= EPS:
                return x
        return None

    def pick(self, j: int, t: float, max_age: float) -> Any | None:
        """Id j's sample for step t: the one stamped t, else the newest stamped before t and no older than
        `max_age`; never one stamped after t (it belongs to a later step, or to nobody)."""
        x = self.exact(j, t)
        if x is not None:
            return x
        best = None
        for _, y in self._by_id.get(j, ()):
            if t - max_age - EPS <= y.t < t and (best is None or y.t > best.t):
                best = y
        return best

    def newest_before(self, j: int, t: float) -> Any | None:
        """Id j's newest sample stamped at or before t (+ EPS), however old, or None."""
        best = None
        for _, y in self._by_id.get(j, ()):
            if y.t <= t + EPS and (best is None or y.t > best.t):
                best = y
        return best


class Bus:
    """A zenoh session with decoding subscribers, publishers, and liveliness tokens."""

    def __init__(self, config, events: EventSink, *, key_rate: float = KEY_RATE, key_burst: int = KEY_BURST):
        self.events = events
        self.key_rate, self.key_burst = float(key_rate), float(key_burst)
        self.limited = 0  # network samples dropped undecoded by the per-key budget
        self.session = zenoh.open(config)
        self._declared: list[Any] = []
        self._pubs: dict[str, Any] = {}
        self.bad = 0  # samples dropped as malformed or with a payload id that is not the key's
        self.unknown = 0  # samples dropped for a key of no agent of the mission
        self._lock = threading.Lock()
        self.closed = False
        # This session's own subscriptions, for local delivery: (key expression, its sample handler).
        self._local: list[tuple[zenoh.KeyExpr, Callable[[str, bytes, dict], None]]] = []
        self._routes: dict[str, list[Callable[[str, bytes, dict], None]]] = {}  # key -> the handlers it reaches

    def put(self, key: str, data: bytes, known: tuple[Callable[[bytes], Any], Any] | None = None) -> None:
        """`data` on `key`: to the network (every other session), and to this session's own subscribers
        now, in this thread (see the module docstring). known: (decode, obj) where obj is what decode(data)
        returns, from the in-process code that has just encoded obj into data (the encoders decode their own
        output as a check, so data is known to decode, and to obj when obj holds plain ints, floats, tuples
        and strings as the decoders return them): this session's subscribers with that decode get obj
        without decoding data once more; the key checks (an agent of the mission, the payload's id that of
        its key) apply as to any sample."""
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.session.declare_publisher(key, allowed_destination=zenoh.Locality.REMOTE)
        pub.put(data)
        routes = self._routes.get(key)
        if routes is None:
            ke = zenoh.KeyExpr(key)
            routes = self._routes[key] = [h for sub_ke, h in self._local if sub_ke.intersects(ke)]
        # decode function -> its result (or the PayloadError), shared by the handlers
        decoded: dict = {} if known is None else {known[0]: known[1]}
        for h in routes:
            h(key, data, decoded)

    def _admit(self, key: str, buckets: dict[str, list[float]]) -> bool:
        """Whether a sample from the network on `key` fits the key's budget (a token bucket per key and
        subscription, in `buckets`: [tokens, wall time of the last refill])."""
        now = time.monotonic()
        with self._lock:
            b = buckets.get(key)
            if b is None:
                if len(buckets) >= _MAX_BUCKETS:
                    buckets.clear()
                b = buckets[key] = [self.key_burst, now]
            b[0] = min(self.key_burst, b[0] + (now - b[1]) * self.key_rate)
            b[1] = now
            if b[0] >= 1.0:
                b[0] -= 1.0
                return True
            self.limited += 1
            n = self.limited
        if n == 1 or n % 1000 == 0:
            self.events("rate_limited", f"{key[:200]}: more than {self.key_burst:g} samples at once or "
                        f"{self.key_rate:g}/s; dropped undecoded ({n} so far)", key=key[:200], count=n)
        return False

    def _bad_sample(self, key: str, exc: Exception | str) -> None:
        with self._lock:
            self.bad += 1
            n = self.bad
        self.events("bad_payload", f"{key[:200]}: {str(exc)[:300]} ({n} so far; dropped)", key=key[:200], count=n)

    def _unknown(self, key: str) -> None:
        with self._lock:
            self.unknown += 1
            n = self.unknown
        self.events("unknown_agent", f"{key[:200]}: no agent of this mission has that id ({n} so far; dropped)",
                    key=key[:200], count=n)

    def subscribe(self, key: str, decode: Callable[[bytes], Any], handler: Callable[[Any], None],
                  ids: Iterable[int | str] | None = None) -> None:
        """handler(decoded) for every sample on `key` (a key expression); undecodable samples are dropped.
        ids: the agent ids whose keys are heard (the key's <id> chunk; others are dropped undecoded), and
        whose payload must carry the key's id; None: any key, no id check."""
        allowed = None if ids is None else {str(i) for i in ids}

        def on_bytes(k: str, data: bytes, decoded: dict) -> None:
            kid = None
            if allowed is not None:
                kid = key_id(k)
                if kid not in allowed:
                    self._unknown(k)
                    return
            if decode not in decoded:
                try:
                    decoded[decode] = decode(data)
                except PayloadError as exc:
                    decoded[decode] = exc
            obj = decoded[decode]
            if isinstance(obj, PayloadError):
                self._bad_sample(k, obj)
                return
            if kid is not None and str(getattr(obj, "id", kid)) != kid:
                self._bad_sample(k, f"payload id {getattr(obj, 'id', None)!r} on the key of agent {kid}")
                return
            try:
                handler(obj)
            except Exception as exc:  # a handler bug must not kill zenoh's thread silently
                self.events("handler_error", f"{k}: {type(exc).__name__}: {exc}", key=k)

        buckets: dict[str, list[float]] = {}

        def on_sample(sample) -> None:
            k = str(sample.key_expr)
            if self._admit(k, buckets):
                on_bytes(k, sample.payload.to_bytes(), {})

        self._local.append((zenoh.KeyExpr(key), on_bytes))
        self._routes.clear()
        self._declared.append(self.session.declare_subscriber(key, on_sample))

    def liveliness(self, key: str, handler: Callable[[str, bool], None]) -> None:
        """handler(key, alive) for every liveliness token matching `key`, the current ones first."""

        def on_sample(sample) -> None:
            try:
                handler(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            except Exception as exc:
                self.events("handler_error", f"liveliness {sample.key_expr}: {type(exc).__name__}: {exc}")

        self._declared.append(self.session.liveliness().declare_subscriber(key, on_sample, history=True))

    def token(self, key: str):
        tok = self.session.liveliness().declare_token(key)
        self._declared.append(tok)
        return tok

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for d in reversed(self._declared):
            try:
                d.undeclare()
            except Exception:  # already undeclared (a token dropped on purpose)
                pass
        for p in self._pubs.values():
            try:
                p.undeclare()
            except Exception:
                pass
        self.session.close()

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
