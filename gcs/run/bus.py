"""The zenoh bus of a run: one session, the mission's key expressions, decoded samples to handlers.

The supervisor (`gcs run`) opens a `router` on tcp/127.0.0.1:PORT (multicast scouting off); controllers
in the same process use that session, `gcs agent` processes connect to it as clients. Every handler
gets decoded payloads only: a malformed sample is reported through `events` (once per key, then every
100th) and dropped. Close the bus (or use it as a context manager): zenoh runs plain-function handlers
on non-daemon threads, and an open session would keep the interpreter alive.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import zenoh

from protocol.payloads import PayloadError
from protocol.zenoh_config import loopback_config

EventSink = Callable[..., None]


def open_config(mode: str, listen: list[str] | None = None, connect: list[str] | None = None):
    return loopback_config(mode, listen=listen or [], connect=connect or [])


def keep_newest(store: dict, cond: threading.Condition, item: Any) -> None:
    """store[item.id] = item unless an entry with a later time `t` is there; wake whoever waits on cond.
    (Samples can arrive out of order across zenoh's threads: an older one must not replace a newer one.)"""
    with cond:
        old = store.get(item.id)
        if old is None or item.t >= old.t:
            store[item.id] = item
            cond.notify_all()


class Bus:
    """A zenoh session with decoding subscribers, publishers, and liveliness tokens."""

    def __init__(self, config, events: EventSink):
        self.events = events
        self.session = zenoh.open(config)
        self._declared: list[Any] = []
        self._pubs: dict[str, Any] = {}
        self._bad: dict[str, int] = {}
        self._lock = threading.Lock()
        self.closed = False

    def put(self, key: str, data: bytes) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.session.declare_publisher(key)
        pub.put(data)

    def _bad_sample(self, key: str, exc: Exception) -> None:
        with self._lock:
            n = self._bad.get(key, 0) + 1
            self._bad[key] = n
        if n == 1 or n % 100 == 0:
            self.events("bad_payload", f"{key}: {exc} ({n} so far; dropped)", key=key, count=n)

    def subscribe(self, key: str, decode: Callable[[bytes], Any], handler: Callable[[Any], None]) -> None:
        """handler(decoded) for every sample on `key` (a key expression); undecodable samples are dropped."""

        def on_sample(sample) -> None:
            k = str(sample.key_expr)
            try:
                obj = decode(sample.payload.to_bytes())
            except PayloadError as exc:
                self._bad_sample(k, exc)
                return
            try:
                handler(obj)
            except Exception as exc:  # a handler bug must not kill zenoh's thread silently
                self.events("handler_error", f"{k}: {type(exc).__name__}: {exc}", key=k)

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
