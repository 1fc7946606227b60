#!/usr/bin/env python3
"""The faulted campaign: random missions flown by the real `gcs run MISSION --sim` under random faults,
each flight judged from its own files (issue 18).

Mission i of seed S is tools/campaign.py's random mission (its generator, imported), the first of
(S, i), (S, i + 100000), ... with at most MAX_AGENTS agents, so that a lockstep flight lasts seconds and
mission i is the same whatever N is. Its faults are drawn from the generator seeded by (S, i, 18): one
family per flight (FAMILIES: none, loss up to 20 %, latency up to 200 ms with jitter, position noise up
to 0.1 m, gusts up to 3 m/s, battery drain reaching PX4's low-battery failsafe, a silenced or a removed
vehicle, or a mix of loss, latency, noise and gusts), and for about a third of the flights a SIGINT
(a Ctrl-C typed in a real pseudo-terminal) or a SIGTERM at a random moment of a random phase (connect,
take-off, approach, mission).

Each flight is `gcs run` in its own session with its own log folder (tests/simtools/gcsrun.GcsRun, the
one way the tests start it), and is judged from its mission log, its tlog (pymavlink, read here) and
agent-sim.log, not from what the run says of itself (`judge`, a pure function of the flight's folder,
its exit status and what was sent to it):

- exit: 0 only if the mission was flown to its end with every agent active throughout and every vehicle
  on the ground (tlog: last EXTENDED_SYS_STATE or HEARTBEAT disarmed); 130 for an interrupted run whose
  armed vehicles (tlog: a HEARTBEAT armed) all are on the ground; 1 otherwise;
- outcome: every agent landed, held, or lost with a reason its fault explains (a link fault: "link";
  battery: taken over / mode / battery; otherwise none is allowed to be lost); `landed` agents on the
  ground in the tlog and, when it armed, commanded down (LAND 21 or a disarm) unless its own battery
  failsafe landed it; no `not_landed`; nothing armed or sent up after a stop while connecting;
- signal: a signal sent is honoured: one `interrupted` event, with the signal, in the phase the run was
  in when it was sent or a later one;
- holes: no hole among the active agents (gcs.core.holes.exact_holes on the logged states) at any step
  while the whole team is active (after a member left the team, hole steps are reported, not judged: the
  barrier promises nothing about the gap a departed camera leaves);
- least h: the logged h_min and h recomputed (gcs.core Team.step on the logged states and active set);
  judged >= -0.01 m^2 only for flights without noise, latency or loss (what the barrier is designed
  for; the robust margin for bounded state error is another part of the issue), reported for all;
- separation: the least 3-D distance between two vehicles' LOCAL_POSITION_NED in the tlog (each
  vehicle's newest report, both within 0.25 s) against [vehicles] separation (with noise, the reports
  are the noisy estimates: reported, judged only without noise);
- hygiene: agent-sim (pid of the `sim_started` event) gone within 10 s of the run's end; no "Traceback"
  in the run's output or agent-sim.log.

    python tools/faulted_campaign.py [--missions 300] [--seed 1] [--jobs 2] [--duration 8]
                                     [--only I ...] [--json FILE] [--keep DIR] [--quiet]

Exit 1 when any judgement fails.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import re
import shutil
import signal
import sys
import tempfile
import time
import traceback
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))

import campaign  # noqa: E402  (tools/campaign.py: the random missions)

from gcs.core import holes as core_holes  # noqa: E402
from gcs.core.sensing import fov_radius  # noqa: E402
from gcs.log import iter_records, read_log  # noqa: E402
from gcs.mission import load_mission  # noqa: E402
from protocol.geodesy import GeoOrigin, geodetic_to_enu  # noqa: E402
from tests.simtools.gcsrun import GcsRun, wait_gone  # noqa: E402

H_TOLERANCE = -0.01  # least h [m^2] (the target)
MAX_AGENTS = 8
DURATION = 8.0  # mission length [s] of every flight unless --duration
FAMILIES = ("none", "loss", "latency", "noise", "gust", "battery", "silence", "remove", "mixed")
SIGNAL_SHARE = 0.35
PHASES = ("connect", "takeoff", "approach", "mission")
ORDER = ("setup", "connect", "arm", "takeoff", "approach", "mission", "landing")
# The faults the barrier is not designed for: state error and delay (judged only by report).
UNMODELLED = ("noise", "latency", "jitter", "bias", "loss")
ON_GROUND = 1  # MAV_LANDED_STATE_ON_GROUND
ARMED = 128  # MAV_MODE_FLAG_SAFETY_ARMED


# --- drawing a flight ----------------------------------------------------------------------------------

def draw_mission(seed: int, index: int, duration: float) -> tuple[Any, dict[str, Any]]:
    """Mission `index` of the faulted campaign `seed`: tools/campaign.py's random mission, the first with
    at most MAX_AGENTS agents among its indices index, index + 100000, ..."""
    for k in range(50):
        mission, info = campaign.random_mission(seed, index + 100000 * k, duration)
        if mission.n <= MAX_AGENTS:
            return mission, {**info, "generator_index": index + 100000 * k}
    raise RuntimeError(f"mission {index}: no random mission with at most {MAX_AGENTS} agents")


def draw_faults(seed: int, index: int, n: int, duration: float) -> dict[str, Any]:
    """The flight's faults: its family, the --sim-fault / --sim-arg options, and the signal, if any."""
    rng = np.random.default_rng([seed, index, 18])
    family = FAMILIES[int(rng.integers(len(FAMILIES)))]
    sysid = int(rng.integers(1, n + 1))
    at = round(float(rng.uniform(0.5, duration / 2)), 2)
    faults: list[str] = []
    args: list[str] = [f"--sim-arg=--fault-seed {int(rng.integers(1, 1 << 30))}"]
    faulty: set[int] = set()
    loss = round(float(rng.uniform(0.02, 0.20)), 3)
    lat = round(float(rng.uniform(0.02, 0.20)), 3)
    jit = round(float(rng.uniform(0.0, 0.5)) * lat, 3)
    noise = round(float(rng.uniform(0.01, 0.10)), 3)
    gust = round(float(rng.uniform(0.5, 3.0)), 2)
    wind = round(float(rng.uniform(0.0, 2.0)), 2)
    who = "all" if rng.random() < 0.5 else str(sysid)
    if family == "loss":
        faults.append(f"{who}:loss={loss}@{at}")
    elif family == "latency":
        faults.append(f"{who}:latency={lat},jitter={jit}@{at}")
    elif family == "noise":
        faults.append(f"{who}:noise={noise}@{at}")
    elif family == "gust":
        faults.append(f"{who}:wind={wind},dir={int(rng.integers(0, 360))},gust={gust}@{at}")
    elif family == "battery":  # 12 % left, crossing BAT_CRIT_THR (7 %) 1-3 s later: Return or Land
        who = str(sysid)
        drain = round(5.0 / float(rng.uniform(1.0, 3.0)) * 60.0, 1)
        faults.append(f"{who}:battery=12%,drain={drain}@{at}")
        args.append(f"--sim-arg=--param COM_LOW_BAT_ACT={int(rng.choice([2, 3]))}")
    elif family in ("silence", "remove"):
        who = str(sysid)
        faults.append(f"{who}:{family}@{at}")
    elif family == "mixed":
        who = "all"
        faults.append(f"all:loss={loss},latency={lat},jitter={jit},noise={noise},wind={wind},gust={gust}@{at}")
    if family != "none":
        faulty = set(range(1, n + 1)) if who == "all" else {int(who)}
    sig = None
    if rng.random() < SIGNAL_SHARE:
        phase = PHASES[int(rng.integers(len(PHASES)))]
        sig = {"signal": str(rng.choice(["SIGINT", "SIGTERM"])), "phase": phase,
               "delay": round(float(rng.uniform(0.0, 0.4)), 3),
               "step": int(rng.integers(1, max(2, int(duration / campaign.DT) - 5)))}
    return {"family": family, "faults": faults, "args": args, "faulty": sorted(faulty), "signal": sig}


def _mission_dict(mission: Any) -> dict[str, Any]:
    d = mission.to_dict()
    d["vehicles"] = {**d.get("vehicles", {}), "connect_timeout": 30.0, "land_timeout": 60.0}
    return d


# --- flying ----------------------------------------------------------------------------------------------

def _last_phase(run: GcsRun) -> str:
    phases = [e["message"].split(" ", 1)[0] for e in run.events() if e.get("kind") == "phase"]
    return phases[-1] if phases else "setup"


def _send_signal(run: GcsRun, sig: dict[str, Any], deadline: float) -> dict[str, Any] | None:
    """Wait for the signal's phase (and its step in the mission), then send it: what was sent and the
    phase the log showed then; None when the run ended first."""
    target = ORDER.index(sig["phase"])
    while time.monotonic() < deadline and run.proc.poll() is None:
        phase = _last_phase(run)
        if phase in ORDER and ORDER.index(phase) >= target:
            if sig["phase"] == "mission" and phase == "mission":
                if sum(1 for r in run.records() if r.get("type") == "step") < sig["step"]:
                    time.sleep(0.02)
                    continue
            else:
                time.sleep(sig["delay"])
            if run.proc.poll() is not None:
                return None
            seen = _last_phase(run)
            if sig["signal"] == "SIGINT":
                run.ctrl_c()
            else:
                run.proc.send_signal(signal.SIGTERM)
            return {"signal": sig["signal"], "phase_seen": seen, "wanted": sig["phase"]}
        time.sleep(0.02)
    return None


def fly(seed: int, index: int, duration: float, folder: Path) -> dict[str, Any]:
    """Draw flight `index` and fly it by `gcs run --sim` in `folder`; the judged record."""
    t0 = time.perf_counter()
    rec: dict[str, Any] = {"index": index, "seed": seed}
    try:
        mission, info = draw_mission(seed, index, duration)
        rec.update({"n": mission.n, "M": info["M"], "generator_index": info["generator_index"]})
        plan = draw_faults(seed, index, mission.n, duration)
        rec["plan"] = plan
        folder.mkdir(parents=True, exist_ok=True)
        mfile = folder / "mission.toml"
        campaign.write_toml(mfile, _mission_dict(mission))
        extra = [*plan["args"]]
        for f in plan["faults"]:
            extra += ["--sim-fault", f]
        rec["command"] = (f"gcs run {mfile} --sim --duration {duration} --log LOG --quiet "
                          + " ".join(f"'{a}'" if " " in a else a for a in extra))
        run = GcsRun(folder / "log", *extra, tty=plan["signal"] is not None and plan["signal"]["signal"] == "SIGINT",
                     duration=duration, mission=str(mfile))
        sent = None
        try:
            if plan["signal"]:
                sent = _send_signal(run, plan["signal"], time.monotonic() + 600)
            rc = run.wait(timeout=900)
        finally:
            run.kill()
        output = run.text()
        (folder / "output.txt").write_text(output)
        rec["sent"] = sent
        rec.update(judge(folder / "log", rc, output, sent, plan))
    except Exception:  # a campaign reports a broken flight and goes on
        rec["error"] = traceback.format_exc(limit=8)
        rec["ok"] = False
    rec["wall_s"] = time.perf_counter() - t0
    return rec


# --- judging one flight from its files ------------------------------------------------------------------

def scan_tlog(tlog: Path, origin: GeoOrigin) -> dict[str, Any]:
    """Per system: last landed state, last armed flag, ever armed, positions (tlog stamp [s], then world
    east, north, up [m] from GLOBAL_POSITION_INT: each vehicle's LOCAL_POSITION_NED is from its own
    home), and the commands sent ((target system, command) -> count)."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(tlog), dialect="common")
    landed: dict[int, int] = {}
    armed: dict[int, bool] = {}
    ever: set[int] = set()
    pos: dict[int, list[tuple[float, float, float, float]]] = {}
    commands: Counter[tuple[int, int]] = Counter()
    while (msg := mlog.recv_match()) is not None:
        kind = msg.get_type()
        src = msg.get_srcSystem()
        if kind == "EXTENDED_SYS_STATE":
            landed[src] = msg.landed_state
        elif kind == "HEARTBEAT" and msg.get_srcComponent() == 1 and src != 255:
            armed[src] = bool(msg.base_mode & ARMED)
            if armed[src]:
                ever.add(src)
        elif kind == "GLOBAL_POSITION_INT" and msg.get_srcComponent() == 1:
            enu = geodetic_to_enu((msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3), origin)
            e, n, u = (float(c) for c in enu)
            pos.setdefault(src, []).append((float(getattr(msg, "_timestamp", 0.0)), e, n, u))
        elif kind == "COMMAND_LONG":
            commands[(msg.target_system, msg.command)] += 1
    return {"landed": landed, "armed": armed, "ever_armed": ever, "pos": pos, "commands": commands}


def min_separation(pos: dict[int, list[tuple[float, float, float, float]]],
                   fresh: float = 0.25) -> tuple[float, dict[str, Any]] | None:
    """Least 3-D distance [m] between two systems' newest positions, both reported within `fresh` s, and
    where: the two systems and their heights above the world origin [m]; None with fewer than two."""
    events = sorted((p[0], s, p[1:]) for s, ps in pos.items() for p in ps)
    last: dict[int, tuple[float, np.ndarray]] = {}
    best, where = math.inf, {}
    for t, s, xyz in events:
        v = np.asarray(xyz, float)
        last[s] = (t, v)
        for o, (to, vo) in last.items():
            if o != s and t - to <= fresh:
                d = float(np.linalg.norm(v - vo))
                if d < best:
                    best, where = d, {"systems": [s, o], "heights": [round(float(v[2]), 2), round(float(vo[2]), 2)]}
    return None if best == math.inf else (best, where)


def _team(mission: Any) -> Any:
    from gcs.core.team import Team

    return Team(mission.ids, mission.controller_config(), mission.grid())


def judge(log_dir: Path, rc: int, output: str, sent: dict[str, Any] | None, plan: dict[str, Any]) -> dict[str, Any]:
    """Every judgement of one flight from its folder; 'ok' is their conjunction, 'failures' says which."""
    fail: list[str] = []
    out: dict[str, Any] = {"rc": rc}
    records = list(iter_records(log_dir / "mission.jsonl"))
    header = records[0]
    events = [r for r in records if r.get("type") == "event"]
    log = read_log(log_dir / "mission.jsonl") if any(r.get("type") == "step" for r in records) else None
    spec = header["mission"]
    mission = load_mission(spec)
    sysids = list(spec.get("vehicles", {}).get("sysids") or range(1, mission.n + 1))
    agent_of = {int(s): int(a) for s, a in zip(sysids, mission.ids, strict=True)}
    origin = GeoOrigin(*spec.get("network", {}).get("origin", (47.397742, 8.545594, 488.0)))
    scan = scan_tlog(log_dir / "mission.tlog", origin)
    on_ground = {s: scan["landed"].get(s) == ON_GROUND or scan["armed"].get(s) is False for s in sysids}
    armed = set(scan["ever_armed"]) & set(sysids)
    outcome = next((e for e in events if e.get("kind") == "outcome"), None)
    stops = [e for e in events if e.get("kind") == "interrupted"]
    out["interrupted"] = [e.get("phase") for e in stops]

    # exit status against what happened
    steps = 0 if log is None else int(log.t.size)
    full = log is not None and float(log.t[-1]) >= float(spec["mission"]["duration"]) - 1.5 * mission.dt
    all_active = log is not None and bool(log.active.all())
    if stops:
        expected = 130 if armed and all(on_ground[s] for s in armed) or not armed else 1
    else:
        expected = 0 if full and all_active and all(on_ground[s] for s in sysids) and armed == set(sysids) else 1
    out["expected_rc"] = expected
    if rc != expected:
        fail.append(f"exit {rc}, expected {expected}")

    # each agent's outcome
    counts: Counter[str] = Counter()
    if outcome is None:
        fail.append("no outcome event")
    else:
        why = outcome.get("why", {})
        for name in ("landed", "held", "lost", "not_landed", "not_armed"):
            for a in outcome.get(name, []):
                counts[name] += 1
                s = next(k for k, v in agent_of.items() if v == int(a))
                reason = str(why.get(str(a), ""))
                if name == "not_landed":
                    fail.append(f"agent {a} not landed")
                elif name == "landed" and not on_ground[s]:
                    fail.append(f"agent {a} 'landed' but not on the ground in the tlog")
                elif name == "lost":
                    family, faulty = plan["family"], s in plan["faulty"]
                    link = "link" in reason and family in ("silence", "remove", "loss", "mixed", "latency")
                    battery = family == "battery" and re.search(r"taken over|mode|battery|disarm", reason)
                    fits = faulty and (link or battery)
                    if not fits:
                        fail.append(f"agent {a} lost ({reason}) without a fault that explains it")
                elif name == "not_armed" and s in armed:
                    fail.append(f"agent {a} 'not armed' but armed in the tlog")
        # the commands sent (tlog): nothing armed or sent up after a stop before the arm; a vehicle that
        # armed and is `landed` was commanded down (LAND 21, or a disarm after the arm: 400 twice), unless
        # its own battery failsafe brought it down
        cmds = scan["commands"]
        if stops and stops[0].get("phase") in ("setup", "connect"):
            up = sorted({t for (t, c), k in cmds.items() if c in (400, 22) and k})
            if up:
                fail.append(f"arm/take-off sent to systems {up} after a stop in {stops[0].get('phase')}")
        for a in outcome.get("landed", []):
            s = next(k for k, v in agent_of.items() if v == int(a))
            own = plan["family"] == "battery" and s in plan["faulty"]
            if s in armed and not own and not cmds[(s, 21)] and cmds[(s, 400)] < 2:
                fail.append(f"agent {a} armed and 'landed' but no land or disarm command was sent to it")
        listed = sum(counts.values())
        if listed != mission.n:
            fail.append(f"outcome lists {listed} agents of {mission.n}")
    out["outcome"] = dict(counts)

    # the signal
    if sent is not None:
        if len(stops) != 1:
            fail.append(f"{sent['signal']} sent in {sent['phase_seen']}: {len(stops)} interrupted events")
        else:
            ph = stops[0].get("phase")
            seen = sent["phase_seen"]
            if stops[0].get("signal") != sent["signal"]:
                fail.append(f"interrupted by {stops[0].get('signal')}, sent {sent['signal']}")
            if ph not in ORDER or seen not in ORDER or ORDER.index(ph) < ORDER.index(seen):
                fail.append(f"{sent['signal']} sent in {seen}, logged in {ph}")
        out["honoured"] = len(stops) == 1 and not any("interrupted" in f or "sent in" in f for f in fail)
    elif stops:
        fail.append("interrupted without a signal sent")

    # holes among the active agents, least h
    r = mission.sensing.r
    poly = np.asarray(mission.polygon, float)
    team = _team(mission) if log is not None else None
    hole_whole, hole_after, h_re = 0, 0, math.inf
    gone = False
    for k in range(steps):
        assert log is not None
        act = np.asarray(log.active[k], bool)
        gone = gone or not act.all()
        s = np.asarray(log.states[k], float)[act]
        if len(s):
            res = core_holes.exact_holes(s[:, :2], fov_radius(s[:, 2], s[:, 3], r), poly)
            if res.count:
                if gone:
                    hole_after += 1
                else:
                    hole_whole += 1
        if team is not None and (k % 4 == 0 or k == steps - 1) and act.sum() >= 3:
            ts = team.step(np.asarray(log.states[k], float), act)
            if ts.h_min is not None:
                h_re = min(h_re, float(ts.h_min))
    hl = np.zeros(0) if log is None else log.h_min[np.isfinite(log.h_min)]
    out.update({"steps": steps, "hole_steps": hole_whole, "hole_steps_after_loss": hole_after,
                "h_min_log": float(hl.min()) if hl.size else None,
                "h_min_recomputed": None if h_re == math.inf else h_re})
    if hole_whole:
        fail.append(f"{hole_whole} steps with a hole among the whole active team")
    settings = " ".join(plan["faults"])
    modelled = not any(f"{k}=" in settings for k in UNMODELLED)
    out["h_judged"] = modelled
    hs = [h for h in (out["h_min_log"], out["h_min_recomputed"]) if h is not None]
    if modelled and hs and min(hs) < H_TOLERANCE:
        fail.append(f"least h {min(hs):.4g} < {H_TOLERANCE}")

    # separation
    sep_limit = float(spec.get("vehicles", {}).get("separation") or 1.0)
    closest = min_separation(scan["pos"])
    sep = None if closest is None else closest[0]
    out.update({"min_separation": sep, "separation": sep_limit, "closest": None if closest is None else closest[1]})
    if closest is not None and closest[0] < sep_limit and "noise=" not in settings and "bias=" not in settings:
        w = closest[1]
        fail.append(f"systems {w['systems'][0]} and {w['systems'][1]} {closest[0]:.3f} m apart at heights "
                    f"{w['heights'][0]} and {w['heights'][1]} m (separation {sep_limit} m)")

    # hygiene
    started = next((e for e in events if e.get("kind") == "sim_started"), None)
    if started is not None:
        m = re.search(r"pid (\d+)", str(started.get("message", "")))
        if m:
            pid = int(m.group(1))
            if wait_gone(pid, 10.0) is None:
                fail.append(f"agent-sim (pid {pid}) still running after the run")
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
    sim_log = log_dir / "agent-sim.log"
    if "Traceback" in output or (sim_log.exists() and "Traceback" in sim_log.read_text(errors="replace")):
        fail.append("a Traceback in the output or agent-sim.log")
    out["failures"] = fail
    out["ok"] = not fail
    return out


# --- the campaign ---------------------------------------------------------------------------------------

def _fly_star(task: tuple) -> dict[str, Any]:
    seed, index, duration, keep = task
    base = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="faulted-"))
    folder = base / f"flight-{index:04d}"
    if folder.exists():
        shutil.rmtree(folder)
    try:
        return fly(seed, index, duration, folder)
    finally:
        if not keep:
            shutil.rmtree(base, ignore_errors=True)


def run_campaign(indices: list[int], seed: int = 1, duration: float = DURATION, jobs: int = 1,
                 keep: str | None = None, progress: Any = None) -> list[dict[str, Any]]:
    tasks = [(seed, i, duration, keep) for i in indices]
    out: list[dict[str, Any]] = []
    if jobs <= 1 or len(tasks) <= 1:
        for t in tasks:
            out.append(_fly_star(t))
            if progress:
                progress(len(out), len(tasks), out[-1])
    else:
        with multiprocessing.get_context("spawn").Pool(min(jobs, len(tasks))) as pool:
            for rec in pool.imap_unordered(_fly_star, tasks):
                out.append(rec)
                if progress:
                    progress(len(out), len(tasks), rec)
    return sorted(out, key=lambda r: r["index"])


def _row(recs: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in recs if "error" not in r]
    oc: Counter[str] = Counter()
    for r in ok:
        oc.update(r.get("outcome", {}))
    hs = [h for r in ok for h in (r.get("h_min_log"), r.get("h_min_recomputed")) if h is not None]
    seps = [r["min_separation"] for r in ok if r.get("min_separation") is not None]
    sent = [r for r in ok if r.get("sent")]
    return {"flights": len(recs), "errors": len(recs) - len(ok), "ok": sum(1 for r in recs if r.get("ok")),
            "truthful_exit": sum(1 for r in ok if r["rc"] == r["expected_rc"]),
            "landed": oc["landed"], "held": oc["held"], "lost": oc["lost"], "not_landed": oc["not_landed"],
            "not_armed": oc["not_armed"],
            "hole_steps": sum(r["hole_steps"] for r in ok),
            "hole_steps_after_loss": sum(r["hole_steps_after_loss"] for r in ok),
            "h_min": min(hs) if hs else None, "min_separation": min(seps) if seps else None,
            "signals_sent": len(sent), "signals_honoured": sum(1 for r in sent if r.get("honoured"))}


def summarize(records: list[dict[str, Any]]) -> dict[str, Any]:
    by = {f: [r for r in records if r.get("plan", {}).get("family") == f] for f in FAMILIES}
    rows = {f: _row(rs) for f, rs in by.items() if rs}
    rows["all"] = _row(records)
    sig = [r for r in records if r.get("plan", {}).get("signal")]
    rows["with a signal"] = _row(sig) if sig else _row([])
    judged_h = [h for r in records if r.get("h_judged") for h in (r.get("h_min_log"), r.get("h_min_recomputed"))
                if h is not None]
    a = rows["all"]
    s = {"flights": len(records), "rows": rows,
         "h_min_judged": min(judged_h) if judged_h else None,
         "failed": [{"index": r["index"], "failures": r.get("failures") or [r.get("error", "")[-300:]],
                     "command": r.get("command")} for r in records if not r.get("ok")]}
    s["targets"] = {
        "exit status truthful": (a["truthful_exit"], a["flights"]),
        "nothing lost without its fault, none not landed": (a["flights"] - sum(
            1 for r in records if any("lost" in f or "not landed" in f for f in r.get("failures", []))), a["flights"]),
        "no hole among the whole active team": a["hole_steps"] == 0,
        f"least h >= {H_TOLERANCE} m^2 (flights without noise/latency/loss)": s["h_min_judged"],
        "SIGINT/SIGTERM honoured (>= 200 tries)": (a["signals_honoured"], a["signals_sent"]),
        "no two vehicles closer than the separation": a["min_separation"],
    }
    s["ok"] = all(r.get("ok") for r in records)
    return s


def _g(v: Any, fmt: str = ".3g") -> str:
    return "-" if v is None else format(v, fmt)


def print_report(summary: dict[str, Any]) -> None:
    """The table per fault family, the failed flights and the targets (plain text)."""
    cols = ("family", "flights", "judged ok", "truthful exit", "landed/held/lost", "hole steps (after a loss)",
            "least h", "min sep (m)", "signals honoured")
    lines = []
    for fam, r in summary["rows"].items():
        lines.append((fam, str(r["flights"]) + (f" ({r['errors']} err)" if r["errors"] else ""), str(r["ok"]),
                      f"{r['truthful_exit']}", f"{r['landed']}/{r['held']}/{r['lost']}"
                      + (f" +{r['not_landed']} not landed" if r["not_landed"] else ""),
                      f"{r['hole_steps']} ({r['hole_steps_after_loss']})", _g(r["h_min"], ".3g"),
                      _g(r["min_separation"], ".2f"), f"{r['signals_honoured']}/{r['signals_sent']}"))
    widths = [max(len(c), *(len(ln[i]) for ln in lines)) for i, c in enumerate(cols)]
    print(" | ".join(c.ljust(w) for c, w in zip(cols, widths, strict=True)))
    print("-|-".join("-" * w for w in widths))
    for ln in lines:
        print(" | ".join(v.ljust(w) for v, w in zip(ln, widths, strict=True)))
    for f in summary["failed"]:
        print(f"flight {f['index']} FAILED: {'; '.join(f['failures'])}\n    {f['command']}")
    print("targets (the issue's) and the figures:")
    for k, v in summary["targets"].items():
        if isinstance(v, tuple):
            v = f"{v[0]} of {v[1]}"
        elif isinstance(v, float):
            v = f"{v:.3g}"
        print(f"  {k}: {v}")
    print("verdict:", "every judgement passed" if summary["ok"] else f"{len(summary['failed'])} flight(s) failed")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--missions", type=int, default=300)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--duration", type=float, default=DURATION, help=f"mission length [s] (default {DURATION})")
    ap.add_argument("--only", type=int, nargs="+", metavar="I")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--keep", type=Path, metavar="DIR", help="keep each flight's folder as DIR/flight-I")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    if args.missions < 1 or args.jobs < 1 or not args.duration > 0:
        ap.error("--missions, --jobs and --duration must be positive")
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    t0 = time.perf_counter()

    def progress(done: int, total: int, r: dict[str, Any]) -> None:
        if args.quiet:
            return
        plan = r.get("plan", {})
        what = f"{plan.get('family')} {plan.get('faults')} signal {plan.get('signal')}"
        verdict = "ok" if r.get("ok") else "FAIL " + "; ".join(r.get("failures") or [str(r.get("error"))[-200:]])
        print(f"[{done}/{total}] flight {r['index']}: {r.get('n')} agents, {what}: rc {r.get('rc')} "
              f"{r.get('outcome')} {verdict} ({r['wall_s']:.0f} s)", file=sys.stderr, flush=True)

    indices = args.only if args.only else list(range(args.missions))
    records = run_campaign(indices, args.seed, args.duration, args.jobs,
                           None if args.keep is None else str(args.keep), progress)
    summary = summarize(records)
    summary.update({"seed": args.seed, "duration": args.duration, "jobs": args.jobs,
                    "wall_s": time.perf_counter() - t0, "load": os.getloadavg()})
    print_report(summary)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(campaign._clean({"summary": summary, "flights": records}), indent=1,
                                        default=str) + "\n")
    return 0 if summary["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
