"""One agent's controller on the zenoh bus: the same core as `gcs simulate` (perceive, then decide).

Per control step t (the supervisor publishes every active agent's state with time t):
1. wait until this agent's own state of step t has arrived, and the states of step t of the agents
   heard from recently (at most `wait` seconds of wall time, never more than a control period in
   `gcs agent`);
2. `perceive` from the neighbours' states (only what came over zenoh; states older than `stale_age`
   against t, or marked inactive, are dropped and an event says so), publish the edges (AgentEdges);
3. `decide` and publish the command (AgentCommand: u, u_nom, grad, h_min, status), waiting for nobody:
   the gradients of the members of this agent's triangles (the budget trades of `decide`) are computed
   here from the step's states (`partner_grads`), never taken from what a teammate publishes, so a
   teammate late, silent, withholding or lying costs this agent nothing (docs/design.md, "What a
   teammate can change").
No lag when every state of the step arrives in time (then the result is the offline simulator's for
the same states); a neighbour's state that is late is replaced by its newest one younger than
`stale_age`, and anything older is left out.

Time-sane inputs: only the mission's agents' keys are heard, a payload must carry its key's id, and a
state or edges sample stamped more than `future_tolerance` after the step being computed is refused
(`future_state`, `future_edges`) unless the next sample of the same agent confirms it (it follows
within the tolerance): an agent that fell behind (stopped, starved of CPU) resynchronises to the newest
step instead of refusing its own states for good. The inbox keeps the last few samples of each agent in
arrival order and every read picks by time (the sample of the step, else the newest before it within
`stale_age`), so a bad sample never hides the good ones. In `gcs agent` the step to compute comes from
the agent's own state stream, through `StepGate`: a stamp more than `future_tolerance` (at least 2 dt)
past the last accepted one is refused unless a second sample confirms the jump (a late start, a restart,
a stall), and of the states that came while it computed it takes the newest.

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
from pathlib import Path
from typing import Any

import numpy as np

from gcs.core.controller import ControllerConfig, GuardMemory, Perception, decide, perceive, reaching
from gcs.core.coverage import FieldCache, LocalCoverage, local_coverage, team_local_coverage
from gcs.core.grid import Grid
from gcs.core.qp import warm_up as qp_warm_up
from gcs.core.team import Team
from gcs.mission import Mission
from protocol.exchange import AgentCommand, AgentEdges, decode_agent_command, decode_agent_edges, encode_exchange
from protocol.payloads import AgentState, decode_agent_state
from protocol.zenoh_config import TlsFiles, UserPassword, agent_user
from protocol.zenoh_keys import agent_command_key, agent_edges_key, agent_state_key, alive_key, id_from_key

from .bus import EPS, Bus, TimedSamples, open_config
from .events import RunEvents

SUPERVISOR_TOKEN = "gcs"  # alive_key(mission, "gcs"): the supervisor's liveliness token
FUTURE_TOLERANCE = 0.5  # [s] default: a sample stamped more than this after the current step is refused
EventSink = Callable[..., None]


@dataclass
class _Pending:
    t: float
    p: np.ndarray
    perception: Perception
    nbr_ids: np.ndarray
    nbr_states: np.ndarray
    team: dict[int, np.ndarray]  # id -> dH/dp of the step, computed here from the states (`partner_grads`)


class Inbox:
    """The last few agent states and edges heard on the bus, per agent, decoded once per sample.

    The controllers of one process share one inbox: with n controllers each subscribing for itself,
    every sample would be decoded n times (n^2 decodes per step), which is what limited large teams.
    `now` is the step being computed (set by the controllers); a sample stamped more than
    `future_tolerance` after it is refused on arrival, with an event.
    """

    def __init__(self, bus: Bus, mission_name: str, ids=None, *, events: EventSink | None = None,
                 future_tolerance: float = FUTURE_TOLERANCE, depth: int = 8, start: float | None = None,
                 hear_edges: bool = True):
        """ids: the mission's agent ids (None: any id, no key check). start: the mission time of the first
        step where it is known before the first step (`gcs run`: 0), so that a sample heard between the
        mission's start and its first step is judged against it too; None (`gcs agent`, which may join a
        mission under way and takes its step from its own state) judges nothing before the first step.
        hear_edges: subscribe to the agents' edges (False in `gcs agent`: it relies on no teammate's, and a
        flood on a teammate's edges then never reaches its process)."""
        self.states = TimedSamples(depth)
        self.edges = TimedSamples(depth)
        self.cond = threading.Condition()
        self._ahead: dict[tuple[str, int], float] = {}  # (what, id) -> the stamp of its last refused sample
        # The gradients this process computed itself at each step, id -> (t, dH/dp): what its controllers
        # may take for a partner without recomputing it (nothing a session on the network says is used).
        self.computed: dict[int, tuple[float, np.ndarray]] = {}
        self.now: float | None = None if start is None else float(start)
        self.future_tolerance = float(future_tolerance)
        self.events = events
        self.refused = 0
        id_list = None if ids is None else [int(i) for i in ids]
        bus.subscribe(agent_state_key(mission_name), decode_agent_state, self._on_state, ids=id_list)
        if hear_edges:
            bus.subscribe(agent_edges_key(mission_name), decode_agent_edges, self._on_edges, ids=id_list)

    def advance(self, t: float) -> None:
        with self.cond:
            if self.now is None or t > self.now:
                self.now = t

    # zenoh threads
    def _add(self, store: TimedSamples, item, what: str) -> None:
        with self.cond:
            now = self.now
            future = now is not None and item.t > now + self.future_tolerance + EPS
            if future:
                # A controller that fell behind (stopped, swapped out) finds the team's stamps ahead of its
                # step: a future sample that follows the last refused one of the same agent within the
                # tolerance confirms the jump and is kept, so the controller resynchronises to the newest
                # step; one stray stamp (1e9) confirms nothing.
                prev = self._ahead.get((what, item.id))
                self._ahead[(what, item.id)] = item.t
                future = not (prev is not None and prev + EPS < item.t <= prev + self.future_tolerance + EPS)
            if future:
                self.refused += 1
                n = self.refused
            else:
                store.add(item)
                self.cond.notify_all()
        if future and self.events is not None:
            self.events(f"future_{what}", f"{what} of agent {item.id} stamped t = {item.t:.6g} s refused: more than "
                        f"{self.future_tolerance:g} s after the step t = {now:.3f} s ({n} so far)", agent=item.id,
                        stamp=item.t, count=n)

    def _on_state(self, s: AgentState) -> None:
        if not isinstance(s.id, int):
            return
        self._add(self.states, s, "state")

    def _on_edges(self, e: AgentEdges) -> None:
        self._add(self.edges, e, "edges")


class StepGate:
    """Which of an agent's own state stamps to compute a step for (`gcs agent`, where the step comes from
    the bus). A stamp is accepted if it is later than the last accepted one by at most `jump` [s]; the
    first one if it is within `jump` of the mission's start; a stamp outside that is refused, unless the
    next refused-or-accepted stamp confirms it (later by at most `jump`), which resynchronises after a
    late start or a stall. One sample stamped 1e9 (or 0 late in the run) is refused and changes nothing."""

    def __init__(self, jump: float):
        self.jump = float(jump)
        self.t: float | None = None
        self.candidate: float | None = None

    def _follows(self, t: float, ref: float | None) -> bool:
        return ref is not None and ref + EPS < t <= ref + self.jump + EPS

    def offer(self, t: float) -> bool:
        ok = (-EPS <= t <= self.jump + EPS) if self.t is None else self._follows(t, self.t)
        if ok or self._follows(t, self.candidate):
            self.t, self.candidate = t, None
            return True
        self.candidate = t
        return False


class AgentController:
    """Agent `agent_id`'s controller on `bus`. `step(t)` = `perceive_step(t)` then `decide_step(t)`.
    inbox: shared with the other controllers of this process (default: its own)."""

    def __init__(self, agent_id: int, mission: Mission, cfg: ControllerConfig, grid: Grid, bus: Bus, *,
                 stale_age: float, wait: float, events: EventSink, inbox: Inbox | None = None,
                 future_tolerance: float = FUTURE_TOLERANCE, hear_edges: bool = True):
        self.id = int(agent_id)
        self.mission, self.cfg, self.grid, self.bus = mission, cfg, grid, bus
        self.stale_age, self.wait = float(stale_age), float(wait)
        self._gathered = False
        self.memory = GuardMemory()  # this agent's guards, carried from step to step (decide), as in Team
        self.events = events
        self.qp = cfg.make_qp()
        self.inbox = inbox if inbox is not None else Inbox(bus, mission.name, mission.ids, events=events,
                                                           future_tolerance=future_tolerance,
                                                           hear_edges=hear_edges)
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

    def _pick(self, samples: TimedSamples, j: int, t: float) -> tuple[Any, Any]:
        """(j's sample for step t or None, and where there is none the newest at all, for the staleness
        event, else None)."""
        x = samples.pick(j, t, self.stale_age)
        return x, (samples.newest_before(j, t) if x is None else None)

    # --- the two phases ----------------------------------------------------------------------------------
    def own_state(self, t: float) -> AgentState | None:
        """This agent's own state of step t (stamped exactly t), or None."""
        with self.cond:
            return self.states.exact(self.id, t)

    def gather(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """This agent's inputs for step t: its own state p (4,) and the fresh, active neighbours' ids (m,)
        and states (m, 4), after waiting (at most `wait`) for the step's states. None without its own
        state of step t. Only samples stamped t, or before t within `stale_age`, are used."""
        first = not self._gathered
        # At its first step a controller has heard from nobody yet, so "everyone recently heard" would be
        # nobody: it then also waits for every agent of the mission, up to a whole control period (its
        # guard memory starts from this step: decided alone, it would differ from the team's for long),
        # or it would decide its first step from whichever states happened to arrive first.
        deadline = time.monotonic() + (max(self.wait, self.mission.dt) if first else self.wait)
        self.inbox.advance(t)
        states = self.states
        self._gathered = True
        everyone = [int(j) for j in self.mission.ids if int(j) != self.id]
        seen: list[Any] = []

        def ready() -> bool:
            """Every agent recently heard (active) has its state of step t here, and so has this one; what
            was read is kept (`seen`), one look-up an agent: the picks of the moment it became true."""
            own = states.exact(self.id, t)
            picked: dict[int, tuple[Any, Any]] = {}
            ok = own is not None
            for j in states.ids():
                if j == self.id:
                    continue
                x = states.exact(j, t)
                if x is None:
                    x = states.pick(j, t, self.stale_age)
                    ok = ok and (x is None or not x.active)  # heard recently, its step-t state still to come
                picked[j] = (x, states.newest_before(j, t) if x is None else None)
            if first:
                ok = own is not None and all(states.exact(j, t) is not None for j in everyone)
            seen[:] = [own, picked]
            return ok

        if not self._wait_for(ready, deadline):  # timed out: what has come by now
            with self.cond:
                ready()
        own, picked = seen
        if own is None or not own.active:
            return None
        ids, rows = [], []
        for j, (s, newest) in sorted(picked.items()):
            if s is None:
                if newest is not None:
                    self._fresh("state", j, newest.t, t)  # an event: too old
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
        team: dict[int, np.ndarray] = {}
        if cache is None and coverage is None:
            # Alone in its process (`gcs agent`): its own coverage and that of every agent it heard, in
            # one compiled pass (what each computes from the same states, bit for bit): its partners'
            # gradients, which it relies on nothing else for (`partner_grads`).
            team = self._team_grads(p, nbr_ids, nbr_states)
            coverage = team.pop(-1, None)  # type: ignore[assignment]
        perception = perceive(self.id, p, nbr_ids, nbr_states, self.grid, self.cfg, cache, coverage)
        self._pending = _Pending(t, p, perception, nbr_ids, nbr_states, team)
        with self.cond:
            self.inbox.computed[self.id] = (float(t), perception.grad)
        grad = tuple(float(g) for g in perception.grad)
        edges = AgentEdges(self.id, float(t), tuple(sorted(int(j) for j in perception.edges)), grad)
        self._put(self._edges_key, encode_exchange(edges), decode_agent_edges, edges)
        return True

    def _put(self, key: str, data: bytes, decode: Callable[[bytes], object], obj: object) -> None:
        """data (just encoded from obj, whose fields are plain ints, floats, tuples and strings as `decode`
        returns them) on the bus; the run's zenoh bus hands obj itself to the in-process subscribers."""
        if isinstance(self.bus, Bus):
            self.bus.put(key, data, known=(decode, obj))
        else:  # another bus (gcs replay's loopback) decodes what it is given
            self.bus.put(key, data)

    def decide_step(self, t: float) -> AgentCommand | None:
        """Phase 2 of step t: decide from the step's states alone, publish the command. Nothing a teammate
        publishes is waited for or relied on: the gradients of the members of this agent's triangles (with
        which a guarded triangle's members share its budget as the team's joint filter would) are computed
        here from the states of the step (`partner_grads`), so a teammate that is late, silent, withholding
        or lying costs this agent nothing. The neighbours' edges are only looked at (without waiting), for
        the staleness events."""
        pend = self._pending
        if pend is None or abs(pend.t - t) > 1e-9:
            return None
        with self.cond:
            picked = {j: self._pick(self.edges, j, t) for j in pend.nbr_ids.tolist()}
        for j, (e, newest) in picked.items():
            if e is None:
                if newest is not None:
                    self._fresh("edges", j, newest.t, t)  # an event: too old
                continue
            self._fresh("edges", j, e.t, t)
        grads = self.partner_grads(pend)
        d = decide(self.id, pend.p, pend.perception, pend.nbr_ids, pend.nbr_states, {}, self.cfg, self.qp,
                   self.memory, grads)
        if d.memory is not None:
            self.memory = d.memory
        if d.status != "solved":
            self.events("qp_fallback", d.status, agent=self.id)
        cmd = AgentCommand(self.id, t, tuple(map(float, d.u)), tuple(map(float, d.u_nom)),  # type: ignore[arg-type]
                           tuple(map(float, pend.perception.grad)), d.h_min, d.status)  # type: ignore[arg-type]
        data = encode_exchange(cmd)
        # as decode_agent_command returns it (plain floats, the status as encoded)
        sent = AgentCommand(cmd.id, float(t), cmd.u, cmd.u_nom, cmd.grad, None if d.h_min is None else float(d.h_min),
                            str(d.status)[:200])
        self._put(self._command_key, data, decode_agent_command, sent)
        self.last_command = cmd
        self._pending = None
        return cmd

    TEAM_PASS_MAX = 24  # agents heard: up to this many, every one's gradient in one pass; beyond, per partner

    def _team_grads(self, p: np.ndarray, nbr_ids: np.ndarray, nbr_states: np.ndarray) -> dict[int, Any]:
        """{-1: this agent's LocalCoverage, j: dH/dp_j of every agent heard}, from the gathered states
        (`team_local_coverage`, each agent from the others whose field of view reaches its own, in id
        order as its own controller lists them); {} when more agents were heard than TEAM_PASS_MAX."""
        n = 1 + len(nbr_ids)
        if n > self.TEAM_PASS_MAX:
            return {}
        ids = [self.id, *nbr_ids.tolist()]
        table = np.vstack([np.asarray(p, dtype=float).reshape(1, 4), nbr_states])
        order = sorted(range(n), key=lambda b: ids[b])
        r = self.cfg.model.r
        lists = []
        for a in range(n):
            others = np.array([b for b in order if b != a], dtype=np.int64)
            lists.append(others[reaching(table[a], table[others], r)] if others.size else others)
        local = team_local_coverage(table, lists, self.grid, self.cfg.model)
        out: dict[int, Any] = {j: local[a].grad for a, j in enumerate(ids) if a}
        out[-1] = local[0]
        return out

    def partner_grads(self, pend: _Pending) -> dict[int, np.ndarray]:
        """dH/dp of this agent and of every member j of its triangles at step `pend.t`, from the states it
        gathered: j's gradient as j computes it from the same states (`local_coverage` over the agents whose
        field of view reaches j's, in id order, as `perceive` takes them), bit for bit; or, for a partner
        whose controller runs in this process and has perceived the step, the gradient it computed (the
        same number, not recomputed). Never what a session on the bus says (docs/design.md, "What a
        teammate can change")."""
        grads: dict[int, np.ndarray] = {self.id: pend.perception.grad}
        needed = sorted({j for tri in pend.perception.triangles for j in tri})
        if not needed:
            return grads
        ids = [self.id, *pend.nbr_ids.tolist()]
        table = np.vstack([pend.p.reshape(1, 4), pend.nbr_states])
        order = sorted(range(len(ids)), key=lambda b: ids[b])
        cache = FieldCache(self.grid, self.cfg.model)
        with self.cond:
            known = {j: self.inbox.computed.get(j) for j in needed}
        r = self.cfg.model.r
        for j in needed:
            hit = known[j]
            if j in pend.team:
                grads[j] = pend.team[j]
                continue
            if hit is not None and abs(hit[0] - pend.t) <= EPS:
                grads[j] = hit[1]
                continue
            if j not in ids:
                continue
            a = ids.index(j)
            others = table[[b for b in order if b != a]]
            near = reaching(table[a], others, r)
            grads[j] = local_coverage(table[a], others[near], self.grid, self.cfg.model, cache).grad
        return grads

    def step(self, t: float) -> AgentCommand | None:
        return self.decide_step(t) if self.perceive_step(t) else None

    def reset_memory(self) -> None:
        """Forget the guards (an agent re-admitted after a gap: what it guarded then is no guide now)."""
        self.memory = GuardMemory()

    def close(self) -> None:
        try:
            self.token.undeclare()
        except Exception:
            pass


def _stderr_record(rec: dict) -> None:
    """One event as a JSON line on stderr (`gcs agent`), from the events' writer thread."""
    out = {"t_wall": time.time(), **{k: v for k, v in rec.items() if k not in ("t", "phase")}}
    print(json.dumps(out, default=str), file=sys.stderr, flush=True)


def warm_up(mission: Mission, cfg: ControllerConfig, grid: Grid) -> None:
    """Two steps of the whole team from the mission's start, and the filter on problems that reach each
    of its steps (`gcs.core.qp.warm_up`), so that every compiled kernel of a step (the first one, the
    later ones that carry guard memory and the neighbours' gradients, the filter's relaxed steps that a
    flight reaches only when some agent's barrier rows cannot all hold) is loaded before the first
    control step: a first call costs tens of milliseconds with numba's cache (measured: the relaxed
    steps' first solve 57-64 ms mid-flight, 1-2 ms after this), and the compile itself (over a minute
    on this machine) on a clean checkout where the cache is still empty. tests/test_run_warmup.py
    checks that nothing is loaded after it."""
    team = Team(mission.ids, cfg, grid)
    states, active = mission.initial_states(), np.ones(mission.n, dtype=bool)
    for _ in range(2):
        states = states + cfg.dt * team.step(states, active).u
    qp_warm_up()


REFUSED_AFTER = 5.0  # [s] a router that accepts TCP but refuses the session this long refuses the login


def _listening(connect: list[str]) -> bool:
    """Whether some endpoint accepts a TCP connection (the router is up, whatever it thinks of us)."""
    import socket

    for ep in connect:
        host, _, port = ep.split("/", 1)[1].rpartition(":")
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=0.5):
                return True
        except (OSError, ValueError):
            continue
    return False


def _open_retrying(connect: list[str], events: EventSink, timeout: float, stop: threading.Event,
                   agent_id: int, login: UserPassword | None = None, tls: TlsFiles | None = None) -> Bus | None:
    """A client session to the supervisor's router, retried until `timeout` (the router may start later).
    A router that is up but refuses the session for `REFUSED_AFTER` s refuses the login: given up at once."""
    import zenoh

    end = time.monotonic() + timeout
    refused_since: float | None = None
    while True:
        try:
            return Bus(open_config("client", connect=connect, login=login, tls=tls), events)
        except zenoh.ZError as exc:
            now = time.monotonic()
            if _listening(connect):
                refused_since = now if refused_since is None else refused_since
            else:
                refused_since = None
            if refused_since is not None and now - refused_since >= REFUSED_AFTER:
                who = f"as user {login.user!r}" if login else "without credentials (give --credentials FILE)"
                events("agent_refused", f"agent {agent_id}: the router at {', '.join(connect)} is up but refuses "
                       f"this session {who}: wrong or missing credentials, or another mission's router",
                       agent=agent_id)
                return None
            if stop.is_set() or now >= end:
                events("agent_timeout", f"agent {agent_id}: cannot reach the supervisor's router at "
                       f"{', '.join(connect)} within {timeout} s ({exc})", agent=agent_id)
                return None
            time.sleep(0.2)


def agent_login(mission: Mission, agent_id: int, credentials: str | Path | None, *, timeout: float = 0.0,
                stop: threading.Event | None = None) -> UserPassword | None:
    """Agent `agent_id`'s bus login: user `agent-<id>` from `credentials` (its own file, or a file of every
    user), else from the mission's `[network] credentials`; None when neither names a file (an
    unauthenticated session, which the supervisor's router refuses). A file named by `credentials` that
    does not exist yet is waited for up to `timeout` s (the supervisor writes a run's throw-away agents'
    file when it starts). Raises CredentialsError (a MissionError) for a file that cannot be used."""
    from .keys import login_for
    from .settings import run_settings

    if credentials is None:
        path = run_settings(mission).credentials
        if not path:
            return None
        return login_for(path, agent_user(agent_id), "network.credentials")
    end = time.monotonic() + timeout
    while not Path(credentials).exists() and time.monotonic() < end and not (stop is not None and stop.is_set()):
        time.sleep(0.1)
    return login_for(credentials, agent_user(agent_id), "--credentials")


def run_agent(mission: Mission, agent_id: int, connect: list[str], *, cbf: bool | None = None,
              stale_age: float = 0.25, wait: float | None = None, start_timeout: float = 60.0,
              future_tolerance: float | None = None, events: EventSink | None = None,
              credentials: str | Path | None = None) -> int:
    """`gcs agent`: run agent `agent_id`'s controller against the supervisor's router until the
    supervisor's token goes away, the agent is marked inactive, or SIGINT/SIGTERM. Returns an exit code.
    events: default JSON lines on stderr, rate-limited per kind and written off zenoh's threads.
    wait: the wall seconds of one exchange phase, default `[network] exchange_timeout` (auto: 0.3 dt);
    `gather` waits up to twice that for the step's states (the supervisor's window for the commands is
    three times it), never more than dt.
    future_tolerance: default `[network] future_tolerance` of the mission.
    credentials: the file with this agent's login (`agent_login`); tls/ endpoints are checked against
    `[network] tls_root_ca`."""
    if agent_id not in set(int(i) for i in mission.ids):
        raise ValueError(f"--id {agent_id}: not an agent of mission {mission.name!r} "
                         f"(ids: {', '.join(map(str, mission.ids))})")
    from .settings import run_settings

    if future_tolerance is None:
        future_tolerance = run_settings(mission).future_tolerance
    if wait is None:
        wait = run_settings(mission).exchange_wait(mission.dt, False)
    # The step's budget of both former phases (states, then the partners' edges) goes to the states now
    # that nothing else is waited for; and no wait is longer than a control period: a teammate's state
    # late by more is stale for the step.
    wait = min(2.0 * float(wait), mission.dt)
    # The login first: a file that may not be used is an error before anything else (exit 2).
    login = agent_login(mission, agent_id, credentials, timeout=start_timeout)
    tls = TlsFiles(root_ca=run_settings(mission).tls_root_ca) if any(ep.startswith("tls/") for ep in connect) \
        else None
    own_events = RunEvents(sink=_stderr_record) if events is None else None
    ev: EventSink = own_events if own_events is not None else events  # type: ignore[assignment]
    cfg = mission.controller_config(cbf=cbf)
    grid = mission.grid()
    warm_up(mission, cfg, grid)
    stop = threading.Event()
    supervisor = {"seen": False, "alive": False}

    def on_signal(signum, frame) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        bus = _open_retrying(connect, ev, start_timeout, stop, agent_id, login, tls)
        if bus is None:
            return 1
        with bus:
            ctl = AgentController(agent_id, mission, cfg, grid, bus, stale_age=stale_age, wait=wait,
                                  events=ev, future_tolerance=future_tolerance, hear_edges=False)

            def on_alive(key: str, alive: bool) -> None:
                if id_from_key(key) == SUPERVISOR_TOKEN:
                    supervisor["alive"] = alive
                    supervisor["seen"] = supervisor["seen"] or alive
                    with ctl.cond:
                        ctl.cond.notify_all()

            bus.liveliness(alive_key(mission.name, SUPERVISOR_TOKEN), on_alive)
            ev("agent_ready", f"agent {agent_id} controller up, connected to {', '.join(connect)} "
               f"{'as user ' + login.user if login else 'without credentials'}", agent=agent_id)
            gate = StepGate(max(future_tolerance, 2 * mission.dt))
            seen = 0  # arrival number of the last own state looked at
            started = time.monotonic()
            steps = 0

            def woken() -> bool:
                return stop.is_set() or (supervisor["seen"] and not supervisor["alive"]) or bool(
                    ctl.states.since(agent_id, seen))

            while not stop.is_set():
                with ctl.cond:
                    ctl.cond.wait_for(woken, timeout=0.5)
                    fresh = ctl.states.since(agent_id, seen)
                if supervisor["seen"] and not supervisor["alive"]:
                    ev("agent_done", f"agent {agent_id}: supervisor gone after {steps} steps", agent=agent_id)
                    break
                if not fresh:
                    if not supervisor["seen"] and time.monotonic() - started > start_timeout:
                        ev("agent_timeout", f"agent {agent_id}: no supervisor within {start_timeout} s", agent=agent_id)
                        return 1
                    continue
                seen = fresh[-1][0]
                own = None
                for _, s in fresh:  # in arrival order
                    if gate.offer(s.t):
                        own = s
                    else:
                        ev("state_refused", f"agent {agent_id}: own state stamped t = {s.t:.6g} s does not follow "
                           f"step t = {gate.t} s (within {gate.jump:g} s); not computed", agent=agent_id, stamp=s.t)
                if own is None:
                    continue
                if not own.active:
                    ev("agent_done", f"agent {agent_id}: marked inactive by the supervisor", agent=agent_id)
                    break
                if ctl.step(own.t) is not None:
                    steps += 1
            ctl.close()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if own_events is not None:
            own_events.close()
    return 0
