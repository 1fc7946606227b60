"""Free loopback ports, so tests can run side by side."""

import socket


def free_udp_ports(n: int) -> list[int]:
    """n distinct UDP ports that were free on 127.0.0.1 a moment ago (bound together, then released)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def free_udp_block(n: int, tries: int = 200) -> int:
    """A base port b such that b..b+n-1 are all free UDP ports on 127.0.0.1 (for --base-port)."""
    import random

    for _ in range(tries):
        # Below Linux's ephemeral range (32768+), where the simulator's own sockets are bound.
        base = random.randint(20000, 32000 - n)
        socks = []
        try:
            for k in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + k))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError(f"no block of {n} free UDP ports found")


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
