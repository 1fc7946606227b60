"""The `gcs` command: offline simulation and figures (the supervisor's MAVLink commands join here)."""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from gcs.log import read_log
from gcs.mission import MissionError, load_mission

EXIT_BAD_INPUT = 2


def _cmd_simulate(args: argparse.Namespace, console: Console) -> int:
    from gcs.simulate import simulate

    mission = load_mission(args.mission)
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


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="gcs", description="Coverage supervisor for teams of camera quadcopters.")
    sub = ap.add_subparsers(dest="command", required=True)
    sim = sub.add_parser("simulate", help="fly a mission offline (single integrators), write the mission log")
    sim.add_argument("mission", help="mission file (TOML)")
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
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    console = Console(stderr=False)
    err = Console(stderr=True)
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
