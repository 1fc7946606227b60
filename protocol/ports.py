"""Free loopback ports for processes this project starts (the simulator child, tests, benchmarks).

Everything here binds 127.0.0.1 only. A port found free can be taken by another process before it is
used; callers that start a server on it must handle a bind failure.
"""

from __future__ import annotations

import random
import socket

__all__ = ["free_port", "free_udp_block", "free_udp_ports"]

LOOPBACK = "127.0.0.1"


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """One port free on 127.0.0.1 a moment ago (UDP by default; socket.SOCK_STREAM for TCP)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind((LOOPBACK, 0))
        return int(s.getsockname()[1])


def free_udp_ports(n: int) -> list[int]:
    """n distinct UDP ports that were free on 127.0.0.1 a moment ago (bound together, then released)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind((LOOPBACK, 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def free_udp_block(n: int, tries: int = 200) -> int:
    """A base port b with b..b+n-1 all free UDP ports on 127.0.0.1 (for agent-sim's --base-port).

    Drawn below Linux's ephemeral range (32768+), where the simulator's own sockets are bound."""
    for _ in range(tries):
        base = random.randint(20000, 32000 - n)
        socks = []
        try:
            for k in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind((LOOPBACK, base + k))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError(f"no block of {n} free UDP ports found on 127.0.0.1")
