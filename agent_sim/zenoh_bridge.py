"""Publish each camera's zoom state on zenoh (peer session, loopback endpoint, multicast scouting off).

Key `coverage/<mission>/camera/<agent id>/zoom`, payload protocol.payloads.ZoomState; a liveliness
token `coverage/<mission>/camera/<agent id>/alive` per camera while its vehicle's link is up.
"""

from __future__ import annotations

import logging

from protocol.payloads import ZoomState, encode
from protocol.zenoh_config import loopback_config
from protocol.zenoh_keys import camera_alive_key, camera_zoom_key

__all__ = ["ZenohBridge"]

log = logging.getLogger("agent_sim")


class ZenohBridge:
    def __init__(self, mission: str, agent_ids: list, listen_port: int, connect: list[str]):
        import zenoh

        self.session = zenoh.open(loopback_config("peer", listen=[listen_port], connect=connect))
        self.mission = mission
        self.agent_ids = agent_ids
        self.pubs = [self.session.declare_publisher(camera_zoom_key(mission, a)) for a in agent_ids]
        self.tokens: list = [None] * len(agent_ids)
        for i in range(len(agent_ids)):
            self.set_alive(i, True)

    def set_alive(self, i: int, alive: bool) -> None:
        if alive and self.tokens[i] is None:
            self.tokens[i] = self.session.liveliness().declare_token(camera_alive_key(self.mission,
                                                                                      self.agent_ids[i]))
        elif not alive and self.tokens[i] is not None:
            self.tokens[i].undeclare()
            self.tokens[i] = None

    def publish(self, i: int, state: ZoomState) -> None:
        try:
            self.pubs[i].put(encode(state))
        except Exception as e:  # never let a zenoh hiccup stop the simulation
            log.warning("zenoh publish for camera %s failed: %s", self.agent_ids[i], e)

    def close(self) -> None:
        try:
            self.session.close()
        except Exception as e:
            log.warning("closing zenoh session: %s", e)
