"""The controllers of a rerun, built as a log's producer built them (`gcs replay --rerun`, rerun.py).

- `TeamControllers`: the offline team (`gcs.core.team.Team`) of `gcs simulate`;
- `FlightControllers`: `gcs run`'s own `AgentController` per agent, on a `LoopbackBus` that carries the
  zenoh payloads in memory, in-process (the supervisor's phase 1) or as `gcs agent` processes; with the
  search for what each controller had heard at a flight's first step.
"""

from __future__ import annotations

import inspect
import itertools
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gcs.core.team import Team
from gcs.mission import Mission

PRODUCERS = ("team", "inprocess", "external")


def producer_of(header: dict[str, Any]) -> str:
    """How the log's controllers ran: "team" (gcs simulate), "inprocess" (gcs run) or "external"
    (gcs run --external-agents); a rerun log names its own producer."""
    if header.get("producer") in PRODUCERS:
        return str(header["producer"])
    if header.get("source") == "gcs run":
        return "external" if header.get("external_agents") else "inprocess"
    return "team"


@dataclass
class StepOut:
    """One step of the rerun's controllers: (n, 4) arrays in mission order, per-agent least barrier (NaN
    without triangles), QP statuses that were not "solved"."""

    grad: np.ndarray
    u_nom: np.ndarray
    u: np.ndarray
    h_agent: np.ndarray
    barriers: dict[int, tuple[tuple[int, int, float], ...]]
    fallbacks: list[tuple[int, str]]
    missing: list[int] = field(default_factory=list)  # active agents that gave no command
    heard: dict[int, list[int]] = field(default_factory=dict)  # first step: agent -> the neighbours it had heard


class TeamControllers:
    """The offline simulator's controllers (`Team`)."""

    def __init__(self, mission: Mission, cfg: Any, grid: Any):
        self.ids = mission.ids
        self.team = Team(mission.ids, cfg, grid)

    def step(self, t: float, states: np.ndarray, active: np.ndarray, newly_inactive: np.ndarray,
             u_log: np.ndarray | None = None, tol: float = 0.0) -> StepOut:
        ts = self.team.step(states, active)
        h = np.full(len(self.ids), np.nan)
        for a, i in enumerate(self.ids.tolist()):
            bs = ts.barriers.get(int(i), ())
            if bs:
                h[a] = min(b[2] for b in bs)
        return StepOut(ts.grad, ts.u_nom, ts.u, h, ts.barriers, list(ts.fallbacks))

    def close(self) -> None:
        pass


class _Token:
    def undeclare(self) -> None:
        pass


class LoopbackBus:
    """The part of `gcs.run.bus.Bus` the controllers use, in memory and synchronous: `put` hands the
    payload bytes to every subscriber whose key expression matches (zenoh's `*` chunk wildcard)."""

    def __init__(self) -> None:
        self._subs: list[tuple[list[str], Any, Any, set[str] | None]] = []
        self.last: dict[str, bytes] = {}  # the last payload put on each key

    @staticmethod
    def _match(pattern: list[str], key: list[str]) -> bool:
        return len(pattern) == len(key) and all(p in ("*", k) for p, k in zip(pattern, key, strict=True))

    def subscribe(self, key: str, decode: Any, handler: Any, ids: Any = None) -> None:
        self._subs.append((key.split("/"), decode, handler, None if ids is None else {str(i) for i in ids}))

    def put(self, key: str, data: bytes) -> None:
        self.last[key] = data
        parts = key.split("/")
        for pattern, decode, handler, ids in self._subs:
            if self._match(pattern, parts) and (ids is None or (len(parts) > 3 and parts[3] in ids)):
                handler(decode(data))

    def liveliness(self, key: str, handler: Any) -> None:
        pass

    def token(self, key: str) -> _Token:
        return _Token()

    def close(self) -> None:
        pass


class FlightControllers:
    """The controllers of `gcs run`: one `AgentController` per agent on a `LoopbackBus`.

    A flight's first step is a race the log does not record: a controller waits only for the agents it
    heard from recently, none yet at the first step, so it computes from whichever states had arrived
    when it looked. Where an agent's first command is not reproduced from every state of the step, the
    neighbours it had heard are searched (the prefixes of the publication order first, then, for up to
    9 agents, every subset): the controller that reproduces the logged command replaces it, so that its
    memory (QP, guards) goes on as the flight's did, and the step reports what it had heard."""

    MAX_SEARCH = 9  # agents up to which every subset of neighbours is tried at a first step

    def __init__(self, mission: Mission, cfg: Any, grid: Any, events: Any, in_process: bool = True,
                 first_heard: dict[int, list[int]] | None = None):
        """first_heard: agent -> the neighbours it had heard at its first step, when already known (a
        rerun with overrides uses what the log's own settings found)."""
        from types import SimpleNamespace

        from gcs.run.agent import AgentController
        from gcs.run.settings import run_settings
        from gcs.run.step import ControlStep
        from protocol.payloads import AgentState, encode
        from protocol.zenoh_keys import agent_edges_key, agent_state_key

        self._state, self._encode, self._key, self._edges_key = AgentState, encode, agent_state_key, agent_edges_key
        self._cls = AgentController
        st = run_settings(mission)
        self.m, self.ids, self.cfg, self.grid = mission, mission.ids, cfg, grid
        self.bus = LoopbackBus()
        self.in_process = in_process
        # The supervisor's phase 1 as it is (gcs/run/step.py), on a stand-in for the step: it reads grid, cfg.
        self._perceive_all: Any = ControlStep._perceive_all
        self._step_view: Any = SimpleNamespace(grid=grid, cfg=cfg)
        # wait 0: everything the step needs is on the bus before a controller looks (nothing is late here)
        self._kw: dict[str, Any] = {"stale_age": st.stale_age, "wait": 0.0, "events": events}
        if "future_tolerance" in inspect.signature(AgentController).parameters and hasattr(st, "future_tolerance"):
            self._kw["future_tolerance"] = st.future_tolerance
        self.controllers = [self._make(int(i), self.bus) for i in mission.ids]
        self.started: set[int] = set()  # agents past their first step
        self.first_heard = dict(first_heard or {})

    def _make(self, i: int, bus: Any) -> Any:
        return self._cls(i, self.m, self.cfg, self.grid, bus, **self._kw)

    def _state_bytes(self, i: int, t: float, s: np.ndarray, active: bool) -> bytes:
        return self._encode(self._state(i, float(t), (float(s[0]), float(s[1]), float(s[2])), (0.0, 0.0, 0.0),
                                        float(s[3]), active=active))

    def step(self, t: float, states: np.ndarray, active: np.ndarray, newly_inactive: np.ndarray,
             u_log: np.ndarray | None = None, tol: float = 0.0) -> StepOut:
        n = len(self.ids)
        for b in np.flatnonzero(newly_inactive).tolist():
            j = int(self.ids[b])
            self.bus.put(self._key(self.m.name, j), self._state_bytes(j, t, states[b], False))
        for b in np.flatnonzero(active).tolist():
            j = int(self.ids[b])
            self.bus.put(self._key(self.m.name, j), self._state_bytes(j, t, states[b], True))
        live = [self.controllers[a] for a in np.flatnonzero(active)]
        if self.in_process:  # the supervisor's own phase 1 (one coverage pass for all its controllers)
            self._perceive_all(self._step_view, t, live)
        else:  # each `gcs agent` process alone
            for c in live:
                c.perceive_step(t)
        out = StepOut(np.zeros((n, 4)), np.zeros((n, 4)), np.zeros((n, 4)), np.full(n, np.nan), {}, [])
        for a in np.flatnonzero(active).tolist():
            cmd = self.controllers[a].decide_step(t)
            i = int(self.ids[a])
            first = i not in self.started
            self.started.add(i)
            if first and i in self.first_heard:
                where = {int(j): b for b, j in enumerate(self.ids.tolist())}
                sub = [where[j] for j in self.first_heard[i] if j in where and active[where[j]]]
                cmd, out.heard[i] = self._adopt(a, t, states, sub)
            elif (first and cmd is not None and u_log is not None and np.all(np.isfinite(u_log[a]))
                    and np.abs(np.asarray(cmd.u) - u_log[a]).max() > tol):
                found = self._search(a, t, states, active, u_log[a], tol)
                if found is not None:
                    cmd, out.heard[i] = found
            if cmd is None:
                out.missing.append(i)
                continue
            out.grad[a], out.u_nom[a], out.u[a] = cmd.grad, cmd.u_nom, cmd.u
            if cmd.h_min is not None:
                out.h_agent[a] = cmd.h_min
            if cmd.status != "solved":
                out.fallbacks.append((i, cmd.status))
        return out

    def _subsets(self, a: int, active: np.ndarray) -> list[list[int]]:
        others = [b for b in np.flatnonzero(active).tolist() if b != a]
        prefixes = [others[:k] for k in range(len(others) + 1)]  # the publication order is the mission's
        rest: list[list[int]] = []
        if len(others) + 1 <= self.MAX_SEARCH:
            rest = [list(c) for r in range(len(others), -1, -1) for c in itertools.combinations(others, r)]
        seen, out = set(), []
        for sub in prefixes[::-1] + rest:
            if tuple(sub) not in seen:
                seen.add(tuple(sub))
                out.append(sub)
        return out

    def _candidate(self, a: int, t: float, states: np.ndarray, sub: list[int]) -> tuple[Any, Any, LoopbackBus]:
        """Agent a's controller at its first step having heard only the agents `sub` (indices): (its
        command or None, the controller, its bus)."""
        i = int(self.ids[a])
        mini = LoopbackBus()
        cand = self._make(i, mini)
        for b in [*sub, a]:
            j = int(self.ids[b])
            mini.put(self._key(self.m.name, j), self._state_bytes(j, t, states[b], True))
        if not cand.perceive_step(t):
            return None, cand, mini
        for b in sub:  # the neighbours' edges of the step, as they published them
            key = self._edges_key(self.m.name, int(self.ids[b]))
            if key in self.bus.last:
                mini.put(key, self.bus.last[key])
        return cand.decide_step(t), cand, mini

    def _replace(self, a: int, cand: Any, mini: LoopbackBus) -> None:
        self.bus._subs.extend(mini._subs)  # from now on it hears the team's bus
        cand.bus = self.bus
        self.controllers[a].close()
        self.controllers[a] = cand

    def _adopt(self, a: int, t: float, states: np.ndarray, sub: list[int]) -> tuple[Any, list[int]]:
        cmd, cand, mini = self._candidate(a, t, states, sub)
        self._replace(a, cand, mini)
        return cmd, [int(self.ids[b]) for b in sub]

    def _search(self, a: int, t: float, states: np.ndarray, active: np.ndarray, u_ref: np.ndarray,
                tol: float) -> tuple[Any, list[int]] | None:
        """The command agent a gives at its first step having heard only some of its neighbours, the
        first that reproduces u_ref; its controller replaces agent a's."""
        for sub in self._subsets(a, active):
            cmd, cand, mini = self._candidate(a, t, states, sub)
            if cmd is not None and np.abs(np.asarray(cmd.u) - u_ref).max() <= tol:
                self._replace(a, cand, mini)
                return cmd, [int(self.ids[b]) for b in sub]
        return None

    def close(self) -> None:
        for c in self.controllers:
            c.close()
