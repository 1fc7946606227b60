"""The `gcs replay` subcommand: its options (`add_parser`) and what it prints (`cmd_replay`)."""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn
from rich.table import Table

from gcs.mission import MissionError

from . import apply_sets, describe_sets, load_source, locate, parse_sets, refuse_overwrite

MODES = ("stream", "rerun", "resim", "zenoh")


def add_parser(sub: Any, func: Any = None) -> argparse.ArgumentParser:
    rp = sub.add_parser("replay", help="replay a recorded mission: re-stream its tlog, rerun its controllers "
                        "open loop, fly it again, or publish it on zenoh",
                        description="LOG is a run directory (gcs simulate --log, gcs run) or its mission.jsonl "
                        "or mission.tlog. Give one mode.")
    rp.add_argument("log", help="run directory, or its mission.jsonl / mission.tlog")
    mode = rp.add_mutually_exclusive_group(required=True)
    mode.add_argument("--stream", action="store_true", help="re-send the tlog as MAVLink at its recorded pace")
    mode.add_argument("--rerun", action="store_true", help="open loop: this build's controllers on every logged "
                      "step's states, compared with the logged u")
    mode.add_argument("--resim", action="store_true", help="closed loop: fly the log's mission again from its "
                      "logged start into a new log (offline, or --sim)")
    mode.add_argument("--zenoh", action="store_true", help="publish the logged states and zoom on the mission's "
                      "zenoh keys at the recorded pace")
    rp.add_argument("--speed", type=float, default=1.0, metavar="K", help="--stream, --zenoh: K times the "
                    "recorded pace (default 1)")
    rp.add_argument("--to", default=None, metavar="URL", help="--stream: where to (default udpout:127.0.0.1:14550;"
                    " also udpin:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT, serial:DEVICE:BAUD)")
    rp.add_argument("--vehicles-only", action="store_true", help="--stream: leave out the supervisor's own "
                    "messages (system id 255)")
    rp.add_argument("--from", dest="t_from", type=float, metavar="S", help="--stream: start S seconds after "
                    "the tlog's first record")
    rp.add_argument("--until", dest="t_until", type=float, metavar="S", help="--stream: stop S seconds after "
                    "the tlog's first record")
    rp.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="--rerun, --resim: override a "
                    "mission key, e.g. --set cbf.M=0.3 (repeatable; checked as the mission file is)")
    rp.add_argument("--log", dest="out", metavar="DIR", help="--rerun: write the rerun as a mission log; "
                    "--resim: the new log's directory (default LOG-resim)")
    rp.add_argument("--sim", action="store_true", help="--resim: fly on agent-sim with gcs run --sim")
    rp.add_argument("--tol", type=float, default=None, help="--rerun: a command differs when a component "
                    "differs by more than this (default 1e-12 for gcs simulate logs, 1e-6 x the largest of "
                    "speed, climb, zoom_rate for flights)")
    rp.add_argument("--rows", type=int, default=20, help="--rerun: steps shown in the table (default 20; 0: all)")
    rp.add_argument("--csv", metavar="FILE", help="--rerun: every (step, agent) row of the comparison as CSV")
    rp.add_argument("--check", action="store_true", help="--rerun: exit 1 unless every compared command is "
                    "reproduced within --tol")
    rp.add_argument("--zenoh-connect", action="append", metavar="tcp/HOST:PORT", help="--zenoh: be a client of "
                    "this router (repeatable)")
    rp.add_argument("--zenoh-listen", action="append", metavar="tcp/HOST:PORT", help="--zenoh: be a router on "
                    "this endpoint (default tcp/[network] zenoh_host:zenoh_port, 7447 if 0)")
    rp.add_argument("--wait-agents", type=float, default=0.0, metavar="S", help="--zenoh: wait up to S seconds "
                    "for every agent's controller (gcs agent) before the first step")
    rp.add_argument("--quiet", action="store_true", help="no progress bar")
    rp.set_defaults(func=func or cmd_replay)
    return rp


def _progress(console: Console, quiet: bool, what: str) -> Progress:
    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                    console=console, transient=True, disable=quiet)


def _check_options(args: argparse.Namespace) -> None:
    mode = next(m for m in MODES if getattr(args, m))
    allowed = {"stream": {"speed", "to", "vehicles_only", "t_from", "t_until"},
               "rerun": {"set", "out", "tol", "rows", "csv", "check"},
               "resim": {"set", "out", "sim"},
               "zenoh": {"speed", "zenoh_connect", "zenoh_listen", "wait_agents"}}[mode]
    defaults = {"speed": 1.0, "to": None, "vehicles_only": False, "t_from": None, "t_until": None, "set": None,
                "out": None, "sim": False, "tol": None, "rows": 20, "csv": None, "check": False,
                "zenoh_connect": None, "zenoh_listen": None, "wait_agents": 0.0}
    flag = {"t_from": "from", "t_until": "until", "out": "log"}
    for key, default in defaults.items():
        if key not in allowed and getattr(args, key) != default:
            raise MissionError(f"--{flag.get(key, key).replace('_', '-')} does not apply to --{mode}")
    if not (math.isfinite(args.speed) and 0 < args.speed <= 1e4):
        raise MissionError(f"--speed = {args.speed!r}: must be within (0, 10000]")


def cmd_replay(args: argparse.Namespace, console: Console) -> int:
    _check_options(args)
    if args.stream:
        return _stream(args, console)
    if args.rerun:
        return _rerun(args, console)
    if args.resim:
        return _resim(args, console)
    return _zenoh(args, console)


def _read(src_jsonl: Path) -> Any:
    from gcs.log import read_log

    try:
        return read_log(src_jsonl)
    except (OSError, ValueError) as exc:
        raise MissionError(f"{src_jsonl}: cannot read the mission log: {exc}") from exc


# --- stream --------------------------------------------------------------------------------------------
def _stream(args: argparse.Namespace, console: Console) -> int:
    from .stream import DEFAULT_TO, stream

    tlog = locate(args.log).need_tlog()
    to = args.to or DEFAULT_TO
    with _progress(console, args.quiet, "stream") as bar:
        task = bar.add_task(f"streaming {tlog.name} to {to}", total=None)
        st = stream(tlog, to, speed=args.speed, vehicles_only=args.vehicles_only, start=args.t_from,
                    end=args.t_until, progress=lambda k, n: bar.update(task, completed=k, total=n),
                    say=lambda s: console.print(s, highlight=False, markup=False))
    table = Table(title=f"replay --stream {tlog}", show_header=False)
    table.add_row("sent", f"{st.sent} messages to {to}")
    table.add_row("recorded / streamed", f"{st.recorded_span:.2f} s / {st.wall_span:.2f} s at {args.speed:g}x")
    table.add_row("late", f"at most {st.max_late * 1e3:.1f} ms; {st.late_over_10ms} messages more than 10 ms")
    by_sys: dict[int, int] = {}
    for (sysid, _), n in st.by_source.items():
        by_sys[sysid] = by_sys.get(sysid, 0) + n
    table.add_row("by system id", ", ".join(f"{s}: {n}" for s, n in sorted(by_sys.items())))
    console.print(table)
    return 0


# --- rerun ---------------------------------------------------------------------------------------------
def _fmt(x: float, spec: str = ".3g") -> str:
    return "-" if x is None or not math.isfinite(x) else format(x, spec)


def _intervals(t: np.ndarray, flags: np.ndarray) -> str:
    """Runs of flagged steps as 't0-t1 s (n)'."""
    out, k, T = [], 0, len(flags)
    while k < T:
        if not flags[k]:
            k += 1
            continue
        j = k
        while j + 1 < T and flags[j + 1]:
            j += 1
        out.append(f"{t[k]:.2f}" + (f"-{t[j]:.2f}" if j > k else "") + f" s ({j - k + 1})")
        k = j + 1
    return ", ".join(out[:12]) + (f", ... ({len(out)} runs)" if len(out) > 12 else "")


def _rerun(args: argparse.Namespace, console: Console) -> int:
    from .rerun import rerun

    src = locate(args.log)
    refuse_overwrite(args.log, args.out)
    log = _read(src.need_jsonl())
    sets = parse_sets(args.set)
    mission = apply_sets(load_source(src.need_jsonl()), sets)
    changes = describe_sets(sets)
    if args.tol is not None and not (math.isfinite(args.tol) and args.tol >= 0):
        raise MissionError(f"--tol = {args.tol!r}: must be a non-negative number")
    with _progress(console, args.quiet, "rerun") as bar:
        task = bar.add_task(f"rerunning {log.t.size} steps", total=log.t.size)
        res = rerun(log, mission, log_dir=args.out, tol=args.tol,
                    progress=lambda k, n: bar.update(task, completed=k),
                    header_extra={"replay_of": str(src.need_jsonl()), "overrides": changes,
                                  "label": f"{mission.name} rerun ({', '.join(changes) or 'unchanged'})"})
    tol = res.tol
    diff = res.differing(tol)
    steps_diff = np.flatnonzero(diff.any(axis=1))
    T, n = res.compared.shape
    console.print(f"rerun of {src.need_jsonl()} ({log.header.get('source', '?')}, controllers: {res.producer}); "
                  f"settings: {', '.join(changes) or 'unchanged'}", highlight=False)
    if steps_diff.size:
        show = steps_diff if args.rows <= 0 or steps_diff.size <= args.rows else \
            steps_diff[np.unique(np.linspace(0, steps_diff.size - 1, args.rows).round().astype(int))]
        table = Table(title=f"commands that differ (> {tol:g}): {len(show)} of {steps_diff.size} steps shown")
        for col in ("t [s]", "agent", "d vx", "d vy", "d vz", "d zoom", "max |d|", "h new", "h team logged",
                    "sees"):
            table.add_column(col, justify="right")
        for k in show:
            for a in range(n):
                if not diff[k, a]:
                    continue
                d = res.du[k, a]
                sees = "hole" if res.holes_new[k] else ("h<0" if res.margin_lost[k, a] else "")
                table.add_row(f"{res.t[k]:.2f}", str(int(res.ids[a])), *(_fmt(x, "+.2e") for x in d),
                              _fmt(float(np.abs(d).max()), ".2e"), _fmt(res.h_new[k, a], ".4f"),
                              _fmt(float(log.h_min[k]), ".4f"), sees)
        console.print(table)
    summary = Table(title="rerun", show_header=False)
    cmp_n = int(res.compared.sum())
    am = res.argmax()
    where = "" if am is None else f" (t = {res.t[am[0]]:.2f} s, agent {int(res.ids[am[1]])})"
    summary.add_row("compared", f"{cmp_n} commands ({T} steps x {n} agents; {len(res.skipped)} with inputs not in "
                    "the log, " + f"{int((~log.active.astype(bool)).sum())} inactive)")
    summary.add_row("max |u new - u logged|", f"{res.max_abs:.3e}{where}")
    if res.first_heard:
        heard = [f"agent {i} had heard only {', '.join(map(str, js)) or 'itself'}"
                 for i, js in sorted(res.first_heard.items())]
        summary.add_row("first step of the flight", "; ".join(heard) + " (a controller waits only for agents "
                        "heard from recently: none yet at its first step)")
    summary.add_row("commands differing", f"{int(diff.sum())} in {steps_diff.size} steps (tolerance {tol:g})")
    for a in range(n):
        d = np.abs(res.du[:, a])
        ok = res.compared[:, a]
        if ok.any():
            m = np.nanmax(d[ok], axis=0)
            summary.add_row(f"agent {int(res.ids[a])} max |d|", "vx {:.2e}, vy {:.2e}, vz {:.2e}, zoom {:.2e}"
                            .format(*m))
    hn = res.h_new[np.isfinite(res.h_new)]
    hl = log.h_min[np.isfinite(log.h_min)]
    summary.add_row("least h new / logged", f"{_fmt(float(hn.min()) if hn.size else math.nan, '.4f')} / "
                    f"{_fmt(float(hl.min()) if hl.size else math.nan, '.4f')} m^2")
    holes = res.hole_steps
    summary.add_row("would have seen a hole", f"{int(holes.sum())} steps" + (f": {_intervals(res.t, holes)}"
                                                                              if holes.any() else ""))
    summary.add_row("logged steps with holes", str(int(np.count_nonzero(log.holes))))
    summary.add_row("QP fallbacks new / logged", f"{len(res.fallbacks)} / {log.fallbacks}")
    reproduced = not diff.any()
    summary.add_row("reproduced", "yes" if reproduced else "no")
    if args.out:
        summary.add_row("log", str(Path(args.out) / "mission.jsonl"))
    console.print(summary)
    if args.csv:
        _write_csv(Path(args.csv), res, log)
        console.print(f"wrote {args.csv}")
    return 1 if args.check and not reproduced else 0


def _write_csv(path: Path, res: Any, log: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["t", "agent", "compared", "u_vx", "u_vy", "u_vz", "u_zoom", "logged_vx", "logged_vy",
                    "logged_vz", "logged_zoom", "d_vx", "d_vy", "d_vz", "d_zoom", "h_new", "h_logged_team",
                    "holes_new", "margin_lost"])
        T, n = res.compared.shape
        for k in range(T):
            for a in range(n):
                w.writerow([repr(float(res.t[k])), int(res.ids[a]), int(res.compared[k, a]),
                            *map(repr, map(float, res.u_new[k, a])), *map(repr, map(float, res.u_log[k, a])),
                            *map(repr, map(float, res.du[k, a])), repr(float(res.h_new[k, a])),
                            repr(float(log.h_min[k])), int(res.holes_new[k]), int(res.margin_lost[k, a])])


# --- resim ---------------------------------------------------------------------------------------------
def _resim(args: argparse.Namespace, console: Console) -> int:
    from .resim import annotate, from_logged_start, resim_flight, resim_offline

    src = locate(args.log)
    jsonl = src.need_jsonl()
    log = _read(jsonl)
    sets = parse_sets(args.set)
    mission = from_logged_start(apply_sets(load_source(jsonl), sets), log)
    out = Path(args.out) if args.out else src.directory.with_name(src.directory.name + "-resim")
    refuse_overwrite(args.log, out)
    changes = describe_sets(sets)
    extra = {"resim_of": str(jsonl), "overrides": changes,
             "label": f"{mission.name} resim{' on agent-sim' if args.sim else ''} "
                      f"({', '.join(changes) or 'unchanged'})"}
    with _progress(console, args.quiet, "resim") as bar:
        task = bar.add_task(f"flying {mission.name} again", total=None)

        def progress(k: int, total: int) -> None:
            bar.update(task, completed=k, total=total)

        if args.sim:
            s = resim_flight(mission, out, progress=progress,
                             say=lambda text: None if args.quiet else console.print(text, highlight=False,
                                                                                    markup=False))
            code = int(s.exit_code)
        else:
            resim_offline(mission, out, progress=progress)
            code = 0
    annotate(out, **extra)
    new = _read(out / "mission.jsonl")
    table = Table(title=f"replay --resim {jsonl} ({', '.join(changes) or 'unchanged'})")
    table.add_column("")
    table.add_column("logged", justify="right")
    table.add_column("resim", justify="right")
    a, b = log.summary(), new.summary()
    for key, label, spec in (("steps", "steps", "d"), ("H_initial", "H initial", ".1f"), ("H_final", "H final", ".1f"),
                             ("H_max", "H max", ".1f"), ("steps_with_holes", "steps with holes", "d"),
                             ("h_min", "least h_ijk [m^2]", ".4f"), ("qp_fallbacks", "QP fallbacks", "d")):
        table.add_row(label, "-" if a[key] is None else format(a[key], spec), "-" if b[key] is None else
                      format(b[key], spec))
    k = min(log.t.size, new.t.size) - 1
    if k >= 0:
        gap = float(np.abs(new.states[k] - log.states[k]).max())
        table.add_row(f"max |state difference| at t = {log.t[k]:.2f} s", "", f"{gap:.3g}")
    console.print(table)
    console.print(f"wrote {out / 'mission.jsonl'}; compare: gcs plot {src.directory} {out}", highlight=False)
    return code


# --- zenoh ---------------------------------------------------------------------------------------------
def _zenoh(args: argparse.Namespace, console: Console) -> int:
    from .zenoh_replay import publish

    src = locate(args.log)
    log = _read(src.need_jsonl())
    mission = load_source(src.need_jsonl())
    for ep in (args.zenoh_connect or []) + (args.zenoh_listen or []):
        if not ep.startswith("tcp/"):
            raise MissionError(f"zenoh endpoint {ep!r}: expected tcp/HOST:PORT")
    if args.zenoh_connect and args.zenoh_listen:
        raise MissionError("--zenoh-connect and --zenoh-listen: give one (a client connects, a router listens)")
    with _progress(console, args.quiet, "zenoh") as bar:
        task = bar.add_task(f"publishing {mission.name}", total=log.t.size)
        st = publish(log, mission, speed=args.speed, listen=args.zenoh_listen, connect=args.zenoh_connect,
                     wait_agents=args.wait_agents, progress=lambda k, n: bar.update(task, completed=k),
                     say=lambda s: console.print(s, highlight=False, markup=False))
    table = Table(title=f"replay --zenoh {src.need_jsonl()}", show_header=False)
    table.add_row("session", f"{st.mode} on {st.endpoint}")
    table.add_row("published", f"{st.steps} steps: {st.states} agent states, {st.zooms} zoom states")
    table.add_row("late", f"at most {st.max_late * 1e3:.1f} ms at {args.speed:g}x")
    if args.wait_agents:
        table.add_row("controllers up at start", ", ".join(map(str, st.agents_seen)) or "none")
    if st.commands:
        from .rerun import default_tolerance

        tol = default_tolerance(log, mission)
        off = [(t, i, d) for t, i, d in st.diffs if d > tol]
        table.add_row("commands heard", f"{st.commands}; max |u - u logged| = {st.max_du:.3e}")
        table.add_row(f"differing (> {tol:g})", f"{len(off)}" + (": " + ", ".join(
            f"agent {i} at t = {t:.2f} s ({d:.2g})" for t, i, d in off[:6]) if off else ""))
    console.print(table)
    return 0
