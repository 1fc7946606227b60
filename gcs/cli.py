"""The `gcs` command: offline simulation, figures, the MAVLink supervisor (`run`), one agent's controller
(`agent`) and the replays of a recorded mission (`replay`, gcs/replay/)."""

from __future__ import annotations

import argparse
import math
import re
import sys
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from gcs.log import read_log
from gcs.mission import MissionError
from protocol.simfaults import FaultSyntaxError, parse_fault

EXIT_BAD_INPUT = 2
COMPUTING = {"simulate", "run", "agent", "replay"}  # the commands that run the core's compiled kernels


def _cmd_simulate(args: argparse.Namespace, console: Console) -> int:
    from gcs.replay import load_source, refuse_overwrite
    from gcs.simulate import simulate

    mission = load_source(args.mission)  # a mission file, or a run directory / its mission.jsonl
    refuse_overwrite(args.mission, args.log)
    if args.duration is not None:
        if not (math.isfinite(args.duration) and args.duration > 0):
            raise MissionError(f"--duration = {args.duration!r}: must be a positive number of seconds")
        mission = mission.with_section("mission", duration=float(args.duration))  # the loader's bounds
    cbf = False if args.no_cbf else None
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TimeRemainingColumn(), console=console, transient=True, disable=args.quiet) as bar:
        task = bar.add_task(f"simulating {mission.name}", total=None)

        def progress(k: int, total: int) -> None:
            bar.update(task, completed=k, total=total)

        result = simulate(mission, cbf=cbf, duration=args.duration, log_dir=args.log, progress=progress)
    s = result.summary()
    table = Table(title=f"{s['mission']}: {'with' if s['cbf'] else 'without'} barrier", show_header=False)
    rows = [
        ("simulated", f"{s['duration']:.2f} s, {s['steps']} steps"),
        ("H initial -> final", f"{s['H_initial']:.1f} -> {s['H_final']:.1f} (max {s['H_max']:.1f})"),
        ("steps with holes", f"{s['steps_with_holes']} (most at once: {s['max_holes']}"
         + (f", first at t = {s['first_hole_t']:.2f} s)" if s["first_hole_t"] is not None else ")")),
        ("least h_ijk", "no triangle" if s["h_min"] is None else f"{s['h_min']:.4f} m^2"),
        ("QP fallbacks", str(s["qp_fallbacks"])),
    ]
    if args.log:
        rows.append(("log", str(Path(args.log) / "mission.jsonl")))
    for k, v in rows:
        table.add_row(k, v)
    console.print(table)
    return 0


def _parse_times(text: str | None) -> list[float] | None:
    if not text:
        return None
    try:
        return [float(t) for t in re.split(r"[,\s]+", text.strip()) if t]
    except ValueError as exc:
        raise MissionError(f"--times = {text!r}: expected comma-separated seconds") from exc


def _cmd_plot(args: argparse.Namespace, console: Console) -> int:
    from gcs.plot import log_label, plot_cost, plot_fields

    logs = []
    for path in args.logs:
        try:
            logs.append(read_log(path))
        except (OSError, ValueError) as exc:
            raise MissionError(f"{path}: cannot read mission log: {exc}") from exc
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    written = [plot_cost(logs, out / "fig3_cost.png")]
    times = _parse_times(args.times)
    for k, log in enumerate(logs):
        slug = re.sub(r"[^A-Za-z0-9]+", "-", log_label(log)).strip("-").lower()
        name = f"fig4_fields_{slug}.png" if len({log_label(x) for x in logs}) == len(logs) else f"fig4_fields_{k}.png"
        written.append(plot_fields(log, out / name, times))
    for p in written:
        console.print(f"wrote {p}")
    return 0


def _cmd_run(args: argparse.Namespace, console: Console) -> int:
    import shlex

    import numpy as np

    from gcs.replay import load_source, refuse_overwrite
    from gcs.run import MissionRunner, RunOptions
    from protocol.mavlink import DEFAULT_GCS_PORT

    mission = load_source(args.mission)  # a mission file, or a run directory / its mission.jsonl
    if args.speed_up is not None and not (0 < args.speed_up <= 1000):
        raise MissionError(f"--speed-up = {args.speed_up!r}: must be within (0, 1000]")
    sim_args = [a for arg in (args.sim_arg or []) for a in shlex.split(arg)]
    faults = []
    for text in args.sim_fault or []:
        try:  # the simulator's own grammar (protocol.simfaults); T is mission time here
            spec = parse_fault(text)
        except FaultSyntaxError as e:
            raise MissionError(f"--sim-fault: {e}") from None
        if spec.who > mission.n:
            raise MissionError(f"--sim-fault = {text!r}: no vehicle with system id {spec.who} (the mission has "
                               f"{mission.n}: 1..{mission.n}, or 'all')")
        faults.append((spec.who, spec.kind, spec.at))  # who 0: every vehicle
    if faults and not args.sim:
        raise MissionError("--sim-fault needs --sim")
    if args.gcs_port is not None and not args.sim:
        raise MissionError("--gcs-port needs --sim (real vehicles send where their own MAVLink settings say)")
    if args.gcs_port is not None and not 0 <= args.gcs_port <= 65535:
        raise MissionError(f"--gcs-port = {args.gcs_port}: must be a UDP port, 1-65535 (0: off)")
    gcs_port = DEFAULT_GCS_PORT if args.gcs_port is None else args.gcs_port
    log = Path(args.log) if args.log else Path("runs") / f"{mission.name}-run"
    refuse_overwrite(args.mission, log)
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  console=console, transient=True, disable=args.quiet) as bar:
        task = bar.add_task(f"flying {mission.name}", total=None)

        def progress(k: int, total: int) -> None:
            bar.update(task, completed=k, total=total)

        def say(text: str) -> None:
            if not args.quiet:
                console.print(text, highlight=False, markup=False)

        opts = RunOptions(sim=args.sim, lockstep=args.speed_up is None, speed_up=args.speed_up, sim_args=sim_args,
                          sim_faults=faults, duration=args.duration, log_dir=log, cbf=False if args.no_cbf else None,
                          external_agents=args.external_agents, agents_timeout=args.agents_timeout, shadow=args.shadow,
                          zenoh_port=args.zenoh_port, sim_unsigned=args.sim_unsigned, gcs_port=gcs_port,
                          progress=progress, operator=_terminal_input())
        s = MissionRunner(mission, opts, say=say).run()
    table = Table(title=f"gcs run {s.mission}: {s.reason}", show_header=False)
    rows = [("shadowed" if s.shadow else "flown",
             f"{s.duration:.2f} s of mission time, {s.steps} steps, {s.wall:.1f} s wall")]
    if s.H_initial is not None:
        rows.append(("H initial -> final", f"{s.H_initial:.1f} -> {s.H_final:.1f}"))
    rows += [("steps with holes", str(s.steps_with_holes)),
             ("least h_ijk", "no triangle" if s.h_min is None else f"{s.h_min:.4f} m^2"),
             ("QP fallbacks / missing commands", f"{s.qp_fallbacks} / {s.missing_commands}"),
             ("commands refused / clamped", f"{s.commands_refused} / {s.setpoints_clamped}"),
             ("envelope brakes", str(s.brakes)), ("separation holds", str(s.separation_holds))]
    if s.strangers:
        rows.append(("MAVLink from other addresses", f"{s.strangers} datagrams dropped unparsed "
                     "(mavlink_strangers events)"))
    # Every agent once: where it ended, and why when that is not simply landed.
    buckets = ((("watched", s.watched), ("lost", s.lost)) if s.shadow else
               (("landed", s.landed), ("held", s.held), ("lost", s.lost), ("not landed", s.not_landed),
                ("not armed", s.not_armed)))
    for name, ids in buckets:
        plain = {a for a in ids if name == "landed" and not s.inactive.get(a)
                 and s.outcome_why.get(a) == "on the ground"}
        text = ", ".join(f"{a}" if a in plain else f"{a} ({s.outcome_why.get(a, '')})" for a in ids)
        rows.append((name, text or "none"))
    for a, why in s.inactive.items():
        rows.append((f"agent {a} inactive", why))
    if s.latency_ms:
        lat = np.array(s.latency_ms)
        what = "telemetry -> command (not sent)" if s.shadow else "telemetry -> setpoint"
        rows.append((what, f"median {np.median(lat):.2f} ms, p99 {np.percentile(lat, 99):.2f} ms"))
    if s.readmitted:
        rows.append(("re-admitted by the operator", ", ".join(map(str, s.readmitted))))
    rows.append(("log", f"{log / 'mission.jsonl'}, {log / 'mission.tlog'}"))
    for k, v in rows:
        table.add_row(k, v)
    console.print(table)
    return s.exit_code


def _terminal_input():
    """The operator's command input (gcs/run/operator.py): standard input when it is a terminal, else none
    (a run started from a script, a pipe or /dev/null reads nothing from it)."""
    try:
        return sys.stdin if sys.stdin is not None and sys.stdin.isatty() else None
    except (ValueError, OSError):  # a closed standard input
        return None


def _cmd_agent(args: argparse.Namespace, console: Console) -> int:
    from gcs.replay import load_source
    from gcs.run.agent import run_agent
    from gcs.run.settings import run_settings

    mission = load_source(args.mission)  # a mission file, or a run directory / its mission.jsonl
    st = run_settings(mission)
    scheme = "tls" if st.tls_root_ca else "tcp"
    connect = args.connect or [f"{scheme}/{st.zenoh_host}:{st.zenoh_port or 7447}"]
    for ep in connect:
        if not ep.startswith(("tcp/", "tls/")):
            raise MissionError(f"--connect = {ep!r}: expected tcp/HOST:PORT (or tls/HOST:PORT)")
        if ep.startswith("tls/") and not st.tls_root_ca:
            raise MissionError(f"--connect = {ep!r}: a tls/ endpoint needs [network] tls_root_ca (the CA "
                               "certificate that signed the router's)")
    try:
        return run_agent(mission, args.id, connect, cbf=False if args.no_cbf else None, stale_age=st.stale_age,
                         wait=st.exchange_wait(mission.dt, False), start_timeout=args.start_timeout,
                         credentials=args.credentials)
    except ValueError as exc:
        raise MissionError(str(exc)) from exc


def _cmd_keys(args: argparse.Namespace, console: Console) -> int:
    from gcs.run.keys import USERS_FILE, agent_file, init_keys

    if args.agents:
        ids = [a for text in args.agents for a in re.split(r"[,\s]+", text.strip()) if a]
    elif args.mission:
        from gcs.replay import load_source

        ids = [str(i) for i in load_source(args.mission).ids]
    else:
        raise MissionError("gcs keys init: give --agents 0,1,2,3 or --mission MISSION (the agents' ids)")
    from protocol.zenoh_config import agent_user

    for a in ids:
        try:
            agent_user(a)
        except ValueError as exc:
            raise MissionError(f"--agents: {exc}") from None
    init_keys(args.dir, ids)
    d = Path(args.dir).resolve()
    console.print(f"wrote {d / USERS_FILE} (mode 0600): every user; the supervisor's, in the mission:\n"
                  f"    [network]\n    credentials = \"{d / USERS_FILE}\"", highlight=False, markup=False,
                  soft_wrap=True)
    for a in ids:
        console.print(f"wrote {d / agent_file(a)} (mode 0600): agent {a}'s login, for "
                      f"`gcs agent MISSION --id {a} --credentials {agent_file(a)}` on its machine",
                      highlight=False, markup=False, soft_wrap=True)
    return 0


def _cmd_check(args: argparse.Namespace, console: Console) -> int:
    from gcs.replay import load_source
    from gcs.run.check import FAIL, PASS, CheckOptions, group_rows, run_check
    from gcs.run.settings import run_settings

    mission = load_source(args.mission)  # a mission file, or a run directory / its mission.jsonl
    if args.timeout is not None and not (math.isfinite(args.timeout) and args.timeout > 0):
        raise MissionError(f"--timeout = {args.timeout!r}: must be a positive number of seconds")
    opts = CheckOptions(zoom_probe=not args.no_zoom_probe, strict=args.strict, connect_timeout=args.timeout)
    say = (lambda text: None) if args.quiet else (lambda text: console.print(text, highlight=False, markup=False))
    report = run_check(mission, run_settings(mission), opts, say=say)
    title = (f"gcs check {report.mission}: {len(report.failed)} failed, {len(report.warned)} warning(s)"
             if report.exit_code else f"gcs check {report.mission}: ready ({len(report.warned)} warning(s))")
    table = Table(title=title)
    for col in ("agent", "check", "vehicle", "mission needs", "result", "to change"):
        table.add_column(col, overflow="fold")
    style = {PASS: "green", FAIL: "bold red"}
    for r in group_rows(report.rows):
        table.add_row(r.who, r.item, r.value, r.need, f"[{style.get(r.status, 'yellow')}]{r.status}[/]", r.fix)
    console.print(table)
    return report.exit_code


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="gcs", description="Coverage supervisor for teams of camera quadcopters.")
    sub = ap.add_subparsers(dest="command", required=True)
    sim = sub.add_parser("simulate", help="fly a mission offline (single integrators), write the mission log")
    sim.add_argument("mission", help="mission file (TOML), or a run directory / its mission.jsonl (the logged "
                     "mission)")
    sim.add_argument("--no-cbf", action="store_true", help="plain gradient ascent, no hole barrier")
    sim.add_argument("--duration", type=float, help="override [mission] duration [s]")
    sim.add_argument("--log", help="directory for the mission log (mission.jsonl)")
    sim.add_argument("--quiet", action="store_true", help="no progress bar")
    sim.set_defaults(func=_cmd_simulate)
    plot = sub.add_parser("plot", help="Fig. 3 (H over time) and Fig. 4 (fields of view) from mission logs")
    plot.add_argument("logs", nargs="+", help="mission log directories (or their mission.jsonl)")
    plot.add_argument("--out", default="figures", help="output directory for the PNG files (default: figures)")
    plot.add_argument("--times", help="Fig. 4 times in seconds, comma-separated (default: start, first hole or "
                      "middle, end)")
    plot.set_defaults(func=_cmd_plot)
    run = sub.add_parser("run", help="fly a mission over MAVLink (per-agent controllers on zenoh), then land")
    run.add_argument("mission", help="mission file (TOML), or a run directory / its mission.jsonl (the logged "
                     "mission)")
    run.add_argument("--sim", action="store_true", help="start the built-in simulator (agent-sim) as a child on "
                     "free loopback ports, fly it, stop it")
    run.add_argument("--speed-up", type=float, help="with --sim: run the simulator K times faster than real time "
                     "instead of lockstep")
    run.add_argument("--sim-unsigned", action="store_true", help="with --sim: fly without MAVLink 2 signing (by "
                     "default the run signs every link with a throw-away key given to the simulator)")
    run.add_argument("--sim-arg", action="append", metavar="ARGS", help="with --sim: extra agent-sim options, "
                     "e.g. --sim-arg='--silence 2@8' (repeatable)")
    run.add_argument("--gcs-port", type=int, default=None, metavar="PORT", help="with --sim: the simulated "
                     "vehicles also send to 127.0.0.1:PORT, where QGroundControl or MAVProxy listen (default 14550, "
                     "as PX4 SITL; 0: off)")
    run.add_argument("--sim-fault", action="append", metavar="WHO:WHAT@T", help="with --sim: at mission time T "
                     "[s] a fault for vehicle WHO (a system id, or 'all'): silence, restore, remove, clear, or "
                     "settings NAME=VALUE[,...]: loss=20%%, latency=0.1, jitter=0.02, noise=0.05, bias=E/N/U, wind=3, "
                     "dir=270, gust=1, gust_tau=2, battery=50%%, drain=10 (%%/min); "
                     "e.g. 2:loss=20%%@30, all:wind=2,gust=1@0 "
                     "(agent_sim/README.md, Faults; repeatable)")
    run.add_argument("--duration", type=float, help="override [mission] duration [s]")
    run.add_argument("--log", help="log directory (mission.jsonl, mission.tlog; default runs/<mission>-run)")
    run.add_argument("--no-cbf", action="store_true", help="plain gradient ascent, no hole barrier")
    run.add_argument("--shadow", action="store_true", help="follow vehicles flown by someone else (a pilot, a "
                     "script): run every controller on their telemetry and log what it would command; send the "
                     "vehicles nothing (no heartbeat, arm, mode, setpoint or zoom)")
    run.add_argument("--external-agents", action="store_true", help="do not run the controllers here: wait for "
                     "one `gcs agent` process per agent on the zenoh router")
    run.add_argument("--agents-timeout", type=float, default=60.0, help="with --external-agents: seconds to wait "
                     "for every controller (default 60)")
    run.add_argument("--zenoh-port", type=int, help="the zenoh router's port on 127.0.0.1 (default: "
                     "[network] zenoh_port, 0 = a free port)")
    run.add_argument("--quiet", action="store_true", help="no progress bar or event lines")
    run.set_defaults(func=_cmd_run)
    agent = sub.add_parser("agent", help="run one agent's controller as its own process, on the zenoh bus of "
                           "`gcs run --external-agents`")
    agent.add_argument("mission", help="mission file (TOML), the same as the supervisor's (or a run directory "
                       "/ its mission.jsonl)")
    agent.add_argument("--id", type=int, required=True, help="the agent's id ([[agents]] id)")
    agent.add_argument("--connect", action="append", metavar="tcp/HOST:PORT", help="the supervisor's zenoh "
                       "router (default tcp/[network] zenoh_host:zenoh_port); repeatable")
    agent.add_argument("--no-cbf", action="store_true", help="plain gradient ascent, no hole barrier")
    agent.add_argument("--start-timeout", type=float, default=60.0, help="seconds to wait for the supervisor "
                       "(default 60)")
    agent.add_argument("--credentials", metavar="FILE", help="this agent's zenoh login: a file of user:password "
                       "lines holding user agent-<id> (`gcs keys init`, mode 0600; default [network] credentials; "
                       "a run's throw-away one: LOG/zenoh-credentials, waited for up to --start-timeout)")
    agent.set_defaults(func=_cmd_agent)
    keys = sub.add_parser("keys", help="credentials of the zenoh bus (`gcs keys init DIR`)")
    keys_sub = keys.add_subparsers(dest="keys_command", required=True)
    kinit = keys_sub.add_parser("init", help="make DIR/zenoh-users (the supervisor's [network] credentials) and "
                                "DIR/agent-<id>.cred per agent, mode 0600, never overwriting")
    kinit.add_argument("dir", help="the directory (created with mode 0700 if missing)")
    kinit.add_argument("--agents", action="append", metavar="IDS", help="agent ids, comma-separated (repeatable)")
    kinit.add_argument("--mission", help="or take the ids of this mission file (or run directory)")
    kinit.set_defaults(func=_cmd_keys)
    check = sub.add_parser("check", help="pre-flight check of the mission's vehicles over MAVLink, without arming: "
                           "parameters, camera, position, time sync, link budget")
    check.add_argument("mission", help="mission file (TOML), or a run directory / its mission.jsonl")
    check.add_argument("--no-zoom-probe", action="store_true", help="do not zoom the cameras to focal_max and "
                       "focal_min to see that the lens reaches them")
    check.add_argument("--strict", action="store_true", help="warnings fail the check too")
    check.add_argument("--timeout", type=float, help="seconds to wait for every vehicle (default [vehicles] "
                       "connect_timeout)")
    check.add_argument("--quiet", action="store_true", help="only the table")
    check.set_defaults(func=_cmd_check)
    from gcs.replay.cli import add_parser as add_replay_parser

    add_replay_parser(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    console = Console(stderr=False)
    err = Console(stderr=True)
    if args.command in COMPUTING:
        from gcs.kernel_cache import COLD_NOTE, cold_kernels

        if cold_kernels():  # (said even with --quiet: it explains a silence of a minute or two)
            err.print(f"note: {COLD_NOTE}", highlight=False, markup=False)
    try:
        return int(args.func(args, console))
    except MissionError as exc:
        err.print(f"[bold red]error:[/] {exc}", highlight=False)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        err.print("interrupted")
        return 130


if __name__ == "__main__":
    sys.exit(main())
