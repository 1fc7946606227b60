"""Free loopback ports, so tests can run side by side (the project's helpers, under the names tests use)."""

import socket

from protocol.ports import free_port, free_udp_block, free_udp_ports

__all__ = ["free_tcp_port", "free_udp_block", "free_udp_ports"]


def free_tcp_port() -> int:
    return free_port(socket.SOCK_STREAM)
