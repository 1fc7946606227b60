"""The simulator's side of the control port (wire format and client in protocol.simctl).

With a token (`gcs run --sim` always gives one) every request must carry it; a request without it, with
another or that is not even a JSON object is dropped unanswered (counted in `refused`, warned about at
most every 5 s), so no other local process can step, fault or read the simulator."""

from __future__ import annotations

import logging
import socket
from typing import TYPE_CHECKING

from protocol.simctl import MAX_DATAGRAM, Unauthorized, decode_request, encode_reply

if TYPE_CHECKING:
    from .sim import Simulator

__all__ = ["ControlServer"]

log = logging.getLogger("agent_sim")


class ControlServer:
    def __init__(self, port: int, host: str = "127.0.0.1", token: str | None = None):
        self.token = token
        self.refused = 0  # requests dropped for want of the token
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.sock.setblocking(False)
        self._last: dict[tuple, tuple[int, bytes]] = {}  # client -> (request id, reply) for re-sends

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def serve(self, sim: Simulator) -> None:
        """Answer every waiting request (non-blocking)."""
        while True:
            try:
                data, addr = self.sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue
            try:
                req = decode_request(data, self.token)
            except Unauthorized as e:
                self.refused += 1
                sim.warn.warning(("ctl", "auth"), "control: request from %s ignored: %s", addr, e)
                continue
            except ValueError as e:
                sim.warn.warning(("ctl",), "control: malformed request from %s: %s", addr, e)
                self._send(encode_reply(None, False, f"malformed request: {e}"), addr)
                continue
            last = self._last.get(addr)
            if last is not None and last[0] == req["id"]:
                self._send(last[1], addr)  # a re-sent request: same answer, not executed twice
                continue
            try:
                fields = sim.handle_control(req)
                reply = encode_reply(req["id"], True, **fields)
            except Exception as e:  # a bad request must not stop the simulator
                reply = encode_reply(req["id"], False, str(e))
            self._last[addr] = (req["id"], reply)
            if len(self._last) > 64:
                self._last.pop(next(iter(self._last)))
            self._send(reply, addr)

    def _send(self, data: bytes, addr) -> None:
        try:
            self.sock.sendto(data, addr)
        except OSError as e:
            log.warning("control: cannot reply to %s: %s", addr, e)

    def close(self) -> None:
        self.sock.close()
