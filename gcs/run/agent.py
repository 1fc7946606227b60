"""One agent's controller on the zenoh bus: the same core as `gcs simulate` (perceive, then decide).

Per control step t (the supervisor publishes every active agent's state with time t):
1. wait until this agent's own state of step t has arrived, and the states of step t of the agents
   heard from recently (at most `wait` seconds of wall time);
2. `perceive` from the neighbours' states (only what came over zenoh; states older than `stale_age`
   against t, or marked inactive, are dropped and an event says so), publish the edges (AgentEdges);
3. wait for the edges of step t of the neighbours in this agent's triangles, `decide`, publish the
   command (AgentCommand: u, u_nom, grad, h_min, status).
No lag when every message of the step arrives in time (then the result is the offline simulator's for
the same states); a neighbour's data that is late is replaced by its newest data younger than
`stale_age`, and anything older is left out.

`AgentController` runs inside `gcs run` (all agents in the supervisor's session) or alone in
`gcs agent MISSION --id K` (`run_agent`), against the supervisor's zenoh router.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from gcs.core.controller import ControllerConfig, Perception, decide, perceive
from gcs.core.coverage import FieldCache, LocalCoverage
from gcs.core.grid import Grid
from gcs.mission import Mission
from protocol.exchange import AgentCommand, AgentEdges, decode_agent_edges, encode_exchange
from protocol.payloads import AgentState, decode_agent_state
from protocol.zenoh_keys import agent_command_key, agent_edges_key, agent_state_key, alive_key, id_from_key

from .bus import Bus, keep_newest, open_config

SUPERVISOR_TOKEN = "gcs"  # alive_key(mission, "gcs"): the supervisor's liveliness token
EventSink = Callable[..., None]


@dataclass
class _Pending:
    t: float
    p: np.ndarray
    perception: Perception
    nbr_ids: np.ndarray
    nbr_states: np.ndarray


class Inbox:
    """The newest agent states and edges heard on the bus, decoded once per sample.

    The controllers of one process share one inbox: with n controllers each subscribing for itself,
    every sample would be decoded n times (n^2 decodes per step), which is what limited large teams.
    """

    def __init__(self, bus: Bus, mission_name: str):
        self.states: dict[int, AgentState] = {}
        self.edges: dict[int, AgentEdges] = {}
        self.cond = threading.Condition()
        bus.subscribe(agent_state_key(mission_name), decode_agent_state, self._on_state)
        bus.subscribe(agent_edges_key(mission_name), decode_agent_edges, self._on_edges)

    # zenoh threads
    def _on_state(self, s: AgentState) -> None:
        if not isinstance(s.id, int):
            return
        keep_newest(self.states, self.cond, s)

    def _on_edges(self, e: AgentEdges) -> None:
        keep_newest(self.edges, self.cond, e)


class AgentController:
    """Agent `agent_id`'s controller on `bus`. `step(t)` = `perceive_step(t)` then `decide_step(t)`.
    inbox: shared with the other controllers of this process (default: its own)."""

    def __init__(self, agent_id: int, mission: Mission, cfg: ControllerConfig, grid: Grid, bus: Bus, *,
                 stale_age: float, wait: float, events: EventSink, inbox: Inbox | None = None):
        self.id = int(agent_id)
        self.mission, self.cfg, self.grid, self.bus = mission, cfg, grid, bus
        self.stale_age, self.wait = float(stale_age), float(wait)
        self.events = events
        self.qp = cfg.make_qp()
        self.inbox = inbox if inbox is not None else Inbox(bus, mission.name)
        self.states, self.edges, self.cond = self.inbox.states, self.inbox.edges, self.inbox.cond
        self._pending: _Pending | None = None
        self._dropped: set[tuple[str, int]] = set()
        self.last_command: AgentCommand | None = None
        name = mission.name
        self._edges_key = agent_edges_key(name, self.id)
        self._command_key = agent_command_key(name, self.id)
        self.token = bus.token(alive_key(name, self.id))

    def _wait_for(self, ready: Callable[[], bool], deadline: float) -> bool:
        with self.cond:
            while not ready():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.cond.wait(left)
            return True

    def _drop(self, what: str, j: int, t: float, why: str) -> None:
        if (what, j) not in self._dropped:
            self._dropped.add((what, j))
            self.events(f"stale_{what}", f"agent {self.id}: {what} of agent {j} dropped ({why})", agent=self.id,
                        neighbour=j, step_t=t)

    def _fresh(self, what: str, j: int, t_msg: float, t: float) -> bool:
        if t - t_msg <= self.stale_age + 1e-9:
            self._dropped.discard((what, j))
            return True
        self._drop(what, j, t, f"{t - t_msg:.3f} s old, limit {self.stale_age} s")
        return False

    # --- the two phases ----------------------------------------------------------------------------------
    def own_state(self, t: float) -> AgentState | None:
        with self.cond:
            s = self.states.get(self.id)
        return s if s is not None and s.t >= t - 1e-9 else None

    def gather(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """This agent's inputs for step t: its own state p (4,) and the fresh, active neighbours' ids (m,)
        and states (m, 4), after waiting (at most `wait`) for the step's states. None without its own."""
        deadline = time.monotonic() + self.wait
        eps = 1e-9

        def recent() -> list[int]:
            return [j for j, s in self.states.items() if s.active and t - s.t <= self.stale_age + eps]

        def ready() -> bool:
            own = self.states.get(self.id)
            return own is not None and own.t >= t - eps and all(self.states[j].t >= t - eps for j in recent())

        self._wait_for(ready, deadline)
        with self.cond:
            states = dict(self.states)
        own = states.get(self.id)
        if own is None or own.t < t - eps or not own.active:
            return None
        ids, rows = [], []
        for j, s in sorted(states.items()):
            if j == self.id:
                continue
            if not s.active:
                self._drop("state", j, t, "inactive")
                continue
            if self._fresh("state", j, s.t, t):
                ids.append(j)
                rows.append([*s.position, s.focal_length])
        return (np.array([*own.position, own.focal_length]), np.array(ids, dtype=int),
                np.array(rows, dtype=float).reshape(-1, 4))

    def perceive_step(self, t: float, cache: FieldCache | None = None,
                      gathered: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                      coverage: LocalCoverage | None = None) -> bool:
        """Phase 1 of step t: gather states, perceive, publish the edges. False if the own state is missing.
        cache: fields memoised by exact state, shared by the controllers of one process for one step;
        gathered, coverage: this agent's `gather(t)` and its `local_coverage` over the neighbours that
        reach it, when the process computed them for all its controllers at once. Results do not depend
        on any of them."""
        got = gathered if gathered is not None else self.gather(t)
        if got is None:
            self._pending = None
            return False
        p, nbr_ids, nbr_states = got
        perception = perceive(self.id, p, nbr_ids, nbr_states, self.grid, self.cfg, cache, coverage)
        self._pending = _Pending(t, p, perception, nbr_ids, nbr_states)
        self.bus.put(self._edges_key, encode_exchange(AgentEdges(self.id, t, tuple(perception.edges))))
        return True

    def decide_step(self, t: float) -> AgentCommand | None:
        """Phase 2 of step t: wait for the neighbours' edges, decide, publish the command."""
        pend = self._pending
        if pend is None or abs(pend.t - t) > 1e-9:
            return None
        needed = {j for tri in pend.perception.triangles for j in tri}
        eps = 1e-9

        def ready() -> bool:
            return all(j in self.edges and self.edges[j].t >= t - eps for j in needed)

        self._wait_for(ready, time.monotonic() + self.wait)
        with self.cond:
            edges = dict(self.edges)
        nbr_edges = {}
        for j in pend.nbr_ids:
            e = edges.get(int(j))
            if e is not None and self._fresh("edges", int(j), e.t, t):
                nbr_edges[int(j)] = frozenset(e.edges)
        d = decide(self.id, pend.p, pend.perception, pend.nbr_ids, pend.nbr_states, nbr_edges, self.cfg, self.qp)
        if d.status != "solved":
            self.events("qp_fallback", d.status, agent=self.id)
        cmd = AgentCommand(self.id, t, tuple(map(float, d.u)), tuple(map(float, d.u_nom)),  # type: ignore[arg-type]
                           tuple(map(float, pend.perception.grad)), d.h_min, d.status)  # type: ignore[arg-type]
        self.bus.put(self._command_key, encode_exchange(cmd))
        self.last_command = cmd
        self._pending = None
        return cmd

    def step(self, t: float) -> AgentCommand | None:
        return self.decide_step(t) if self.perceive_step(t) else None

    def close(self) -> None:
        try:
            self.token.undeclare()
        except Exception:
            pass


def _stderr_events(kind: str, message: str, agent: int | None = None, **extra) -> None:
    print(json.dumps({"t_wall": time.time(), "kind": kind, "agent": agent, "message": message, **extra},
                     default=str), file=sys.stderr, flush=True)


def warm_up(mission: Mission, cfg: ControllerConfig, grid: Grid) -> None:
    """One perceive + decide on the mission's start, so that the compiled kernels are loaded before the
    first control step (a cold first call costs hundreds of milliseconds)."""
    states, ids = mission.initial_states(), mission.ids
    others = np.arange(1, len(ids))
    per = perceive(int(ids[0]), states[0], ids[others], states[others], grid, cfg)
    decide(int(ids[0]), states[0], per, ids[others], states[others], {}, cfg, cfg.make_qp())


def _open_retrying(connect: list[str], events: EventSink, timeout: float, stop: threading.Event,
                   agent_id: int) -> Bus | None:
    """A client session to the supervisor's router, retried until `timeout` (the router may start later)."""
    import zenoh

    end = time.monotonic() + timeout
    while True:
        try:
            return Bus(open_config("client", connect=connect), events)
        except zenoh.ZError as exc:
            if stop.is_set() or time.monotonic() >= end:
                events("agent_timeout", f"agent {agent_id}: cannot reach the supervisor's router at "
                       f"{', '.join(connect)} within {timeout} s ({exc})", agent=agent_id)
                return None
            time.sleep(0.2)


def run_agent(mission: Mission, agent_id: int, connect: list[str], *, cbf: bool | None = None,
              stale_age: float = 0.25, wait: float = 2.0, start_timeout: float = 60.0,
              events: EventSink = _stderr_events) -> int:
    """`gcs agent`: run agent `agent_id`'s controller against the supervisor's router until the
    supervisor's token goes away, the agent is marked inactive, or SIGINT/SIGTERM. Returns an exit code."""
    if agent_id not in set(int(i) for i in mission.ids):
        raise ValueError(f"--id {agent_id}: not an agent of mission {mission.name!r} "
                         f"(ids: {', '.join(map(str, mission.ids))})")
    cfg = mission.controller_config(cbf=cbf)
    grid = mission.grid()
    warm_up(mission, cfg, grid)
    stop = threading.Event()
    supervisor = {"seen": False, "alive": False}

    def on_signal(signum, frame) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        bus = _open_retrying(connect, events, start_timeout, stop, agent_id)
        if bus is None:
            return 1
        with bus:
            ctl = AgentController(agent_id, mission, cfg, grid, bus, stale_age=stale_age, wait=wait,
                                  events=events)

            def on_alive(key: str, alive: bool) -> None:
                if id_from_key(key) == SUPERVISOR_TOKEN:
                    supervisor["alive"] = alive
                    supervisor["seen"] = supervisor["seen"] or alive
                    with ctl.cond:
                        ctl.cond.notify_all()

            bus.liveliness(alive_key(mission.name, SUPERVISOR_TOKEN), on_alive)
            events("agent_ready", f"agent {agent_id} controller up, connected to {', '.join(connect)}",
                   agent=agent_id)
            t_last = -1.0
            started = time.monotonic()
            steps = 0
            def woken(after: float) -> bool:
                own = ctl.states.get(agent_id)
                return stop.is_set() or (supervisor["seen"] and not supervisor["alive"]) or (
                    own is not None and own.t > after + 1e-9)

            while not stop.is_set():
                with ctl.cond:
                    ctl.cond.wait_for(lambda after=t_last: woken(after), timeout=0.5)
                    own = ctl.states.get(agent_id)
                if supervisor["seen"] and not supervisor["alive"]:
                    events("agent_done", f"agent {agent_id}: supervisor gone after {steps} steps", agent=agent_id)
                    break
                if own is None or own.t <= t_last + 1e-9:
                    if not supervisor["seen"] and time.monotonic() - started > start_timeout:
                        events("agent_timeout", f"agent {agent_id}: no supervisor within {start_timeout} s",
                               agent=agent_id)
                        return 1
                    continue
                if not own.active:
                    events("agent_done", f"agent {agent_id}: marked inactive by the supervisor", agent=agent_id)
                    break
                t_last = own.t
                if ctl.step(own.t) is not None:
                    steps += 1
            ctl.close()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return 0
