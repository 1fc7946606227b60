"""`gcs replay LOG --zenoh`: the logged states and zoom published on the mission's zenoh keys at the
recorded pace (or K times faster), as the supervisor publishes them in a flight, so anything that
listens to a live mission (a dashboard, a `gcs agent`) can be tested against a recorded one.

Each step line t: every active agent's AgentState on `coverage/<mission>/agent/<id>/state` (stamped t,
the logged position and focal length; the velocity is the logged u for `gcs simulate` logs, whose
vehicles are single integrators, and the difference of the logged positions for flights), then its
ZoomState on `coverage/<mission>/camera/<id>/zoom` (focal length, the one commanded for the next step,
the lens range, the horizontal field of view of the 4:3 sensor of half diagonal r). An agent that turns
inactive gets one last state with `active = false`, as in a flight. The supervisor's liveliness token
(`coverage/<mission>/alive/gcs`) is held for the replay, so `gcs agent` processes run and stop with it.

The controllers' commands heard on `coverage/<mission>/agent/<id>/command` (from `gcs agent` processes
run against the replay) are compared with the logged ones: a recorded mission checks a controller
deployment end to end, over a real zenoh session.

The session is a zenoh router listening on one explicit endpoint (default tcp/[network] zenoh_host:
[network] zenoh_port, 7447 if that is 0), or a client of `connect` endpoints; multicast scouting off.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gcs.log import MissionLog
from gcs.mission import Mission, MissionError
from gcs.replay import refuse_gaps
from protocol.camera import hfov_rad, sensor_size_mm
from protocol.exchange import decode_agent_command
from protocol.payloads import AgentState, PayloadError, ZoomState, encode
from protocol.zenoh_config import SUPERVISOR_USER as SUPERVISOR_USER_NAME
from protocol.zenoh_config import config_dict, loopback_config
from protocol.zenoh_keys import agent_command_key, agent_state_key, alive_key, camera_zoom_key

SUPERVISOR_TOKEN = "gcs"  # gcs.run.agent.SUPERVISOR_TOKEN: the key a `gcs agent` watches


@dataclass
class ZenohStats:
    states: int = 0
    zooms: int = 0
    steps: int = 0
    endpoint: str = ""
    mode: str = ""
    max_late: float = 0.0
    agents_seen: list[int] = field(default_factory=list)
    commands: int = 0  # commands heard for a logged step
    max_du: float | None = None  # the largest |u heard - u logged| over them (None without any)
    diffs: list[tuple[float, int, float]] = field(default_factory=list)  # (t, agent, max |du|) per command


def velocities(log: MissionLog, dt: float) -> np.ndarray:
    """(T, n, 3) world velocities [m/s]: the logged u for offline logs, else the logged positions'
    differences (forward; the last step repeats the one before)."""
    if log.header.get("source") == "gcs simulate":
        return np.nan_to_num(log.u[..., :3])
    p = log.states[..., :3]
    if len(p) < 2:
        return np.zeros_like(p)
    v = np.diff(p, axis=0) / dt
    return np.nan_to_num(np.concatenate([v, v[-1:]], axis=0))


def session_config(mission: Mission, listen: list[str] | None, connect: list[str] | None) -> tuple[Any, str, str]:
    """(zenoh config, mode, endpoint description). Client of `connect` if given, else a router on `listen`
    (default the mission's [network] endpoint). With `[network] credentials` the replay is the supervisor
    on the bus: its router requires the file's logins under the mission's access control, as `gcs run`'s
    does, and as a client it logs in as the supervisor's user (`gcs`). Without, an open bus."""
    from gcs.run.bus import router_config
    from gcs.run.keys import login_for, run_credentials
    from gcs.run.settings import run_settings

    st = run_settings(mission)
    creds = run_credentials(st, mission.ids)
    if connect:
        mode, lis, con = "client", [], list(connect)
    else:
        lis = list(listen or [f"tcp/{st.zenoh_host}:{st.zenoh_port or 7447}"])
        mode, con = "router", []
    try:
        config_dict(mode, lis, con)  # the checks, with a clear message
    except ValueError as exc:
        raise MissionError(f"zenoh endpoints: {exc}") from exc
    if creds is None:
        return loopback_config(mode, lis, con), mode, ", ".join(lis or con)
    if mode == "router":
        return router_config(mission.name, mission.ids, lis, str(creds.users_file)), mode, ", ".join(lis)
    login = login_for(creds.users_file, SUPERVISOR_USER_NAME, "network.credentials")
    return loopback_config(mode, lis, con, login=login), mode, ", ".join(con)


def publish(log: MissionLog, mission: Mission, *, speed: float = 1.0, listen: list[str] | None = None,
            connect: list[str] | None = None, wait_agents: float = 0.0, linger: float = 0.5,
            progress: Callable[[int, int], None] | None = None, say: Callable[[str], None] = print) -> ZenohStats:
    """Publish the log's states and zoom at `speed` times the recorded pace. wait_agents: seconds to wait
    for every agent's controller token (`gcs agent` processes) before the first step; linger: seconds to
    keep the session (and the supervisor token) after the last step."""
    import zenoh

    if not (speed > 0 and speed <= 1e4):
        raise MissionError(f"--speed = {speed!r}: must be within (0, 10000]")
    refuse_gaps(log.t.tolist(), str(log.path), "step")
    cfg, mode, where = session_config(mission, listen, connect)
    name, dt = mission.name, mission.dt
    lim = mission.limits
    width = sensor_size_mm(mission.sensing.r)[0]
    vel = velocities(log, dt)
    from .rerun import commanded

    u_ref = commanded(log, dt)
    stats = ZenohStats(mode=mode, endpoint=where)
    try:
        session = zenoh.open(cfg)
    except Exception as exc:  # a busy port, a refused connection
        raise MissionError(f"zenoh {mode} on {where}: {exc}") from exc
    try:
        alive: set[int] = set()
        want = {int(i) for i in log.ids}

        def on_alive(sample: Any) -> None:
            key = str(sample.key_expr).rsplit("/", 1)[-1]
            if key.isdigit():
                (alive.add if sample.kind == zenoh.SampleKind.PUT else alive.discard)(int(key))

        watch = session.liveliness().declare_subscriber(alive_key(name), on_alive, history=True)
        heard: dict[tuple[int, int], Any] = {}

        def on_command(sample: Any) -> None:
            try:
                c = decode_agent_command(sample.payload.to_bytes())
            except PayloadError:
                return
            heard[(int(c.id), int(round(c.t / dt)))] = c

        commands = session.declare_subscriber(agent_command_key(name), on_command)
        token = session.liveliness().declare_token(alive_key(name, SUPERVISOR_TOKEN))
        pubs: dict[str, Any] = {}

        def put(key: str, data: bytes) -> None:
            pub = pubs.get(key)
            if pub is None:
                pub = pubs[key] = session.declare_publisher(key)
            pub.put(data)

        say(f"zenoh {mode} on {where}: publishing {log.t.size} steps of {name} at {speed:g}x")
        if wait_agents > 0:
            end = time.monotonic() + wait_agents
            while not want <= alive and time.monotonic() < end:
                time.sleep(0.05)
            say(f"controllers up: {sorted(alive & want) or 'none'} of {sorted(want)}")
        stats.agents_seen = sorted(alive & want)
        T = log.t.size
        prev = np.ones(log.ids.size, dtype=bool)
        w0, t_first = time.monotonic(), float(log.t[0])
        for k in range(T):
            t = float(log.t[k])
            due = w0 + (t - t_first) / speed
            while (left := due - time.monotonic()) > 0:
                time.sleep(min(left, 0.05))
            stats.max_late = max(stats.max_late, time.monotonic() - due)
            act = log.active[k].astype(bool)
            for a, i in enumerate(log.ids.tolist()):
                s = log.states[k, a]
                if not np.all(np.isfinite(s)) or not (act[a] or prev[a]):
                    continue
                v = vel[k, a]
                put(agent_state_key(name, i), encode(AgentState(
                    int(i), t, (float(s[0]), float(s[1]), float(s[2])), (float(v[0]), float(v[1]), float(v[2])),
                    float(s[3]), active=bool(act[a]))))
                stats.states += 1
                if not act[a]:
                    continue
                u = float(log.u[k, a, 3]) if math.isfinite(log.u[k, a, 3]) else 0.0
                target = min(max(float(s[3]) + u * dt, lim.focal_min), lim.focal_max)
                put(camera_zoom_key(name, i), encode(ZoomState(
                    int(i), t, float(s[3]), target, lim.focal_min, lim.focal_max, lim.zoom_rate,
                    math.degrees(hfov_rad(width, float(s[3]))))))
                stats.zooms += 1
            prev = act
            stats.steps += 1
            if progress:
                progress(k + 1, T)
        # The controllers that were up get up to 3 s for their last command; otherwise just linger.
        col = {int(i): a for a, i in enumerate(log.ids.tolist())}
        last = {(i, T - 1) for i in stats.agents_seen if log.active[-1, col[i]]}
        if last:
            end = time.monotonic() + max(linger, 3.0)
            while time.monotonic() < end and not last <= set(heard):
                time.sleep(0.02)
        elif linger > 0:
            time.sleep(linger)
        token.undeclare()
        watch.undeclare()
        commands.undeclare()
        for (i, k), c in sorted(heard.items(), key=lambda kv: (kv[0][1], kv[0][0])):
            if i in col and 0 <= k < T and abs(float(log.t[k]) - c.t) < 1e-9:
                ref = u_ref[k, col[i]]
                if np.all(np.isfinite(ref)):
                    stats.diffs.append((float(log.t[k]), i, float(np.abs(np.asarray(c.u) - ref).max())))
        stats.commands = len(stats.diffs)
        stats.max_du = max(d for _, _, d in stats.diffs) if stats.diffs else None
        for p in pubs.values():
            p.undeclare()
    finally:
        session.close()
    return stats
