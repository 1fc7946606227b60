#!/usr/bin/env python3
"""The random-mission campaign: does the barrier keep its promise on missions nobody tuned?

N random missions from a seed, each flown offline (`gcs.simulate`) with and without the barrier. A
mission is random in every way the issue lists: 3-12 agents, a random convex domain 8-20 m across, a
random density (a base and 0-4 Gaussians with random SPD covariances), cbf.M in 0.1-0.4 m and
cbf.w_lambda log-uniform in 1e-2..1e5. Its start is a jittered, rotated square or triangular lattice of
agents whose fields of view just overlap their neighbours' (the paper's tight square, at random sizes):
close enough that plain gradient ascent opens holes. A start is re-drawn until it passes the loader's
checks (agents inside the domain and the limits, cbf.M below every field-of-view radius) and
preflight: no hole by the exact detector nor by `gcs.evaluate`, and no barrier triangle with h <= 0.

Per mission and run it reports the exact hole steps (recomputed at every step from the states with the
exact, grid-free detector of gcs/core/holes.py), the log's own hole steps beside them, the least
barrier value h, the QP fallbacks, H at the start, its maximum and its end, and the ratio of the final
H to the no-barrier run's. Mission i of seed S is the same mission whatever N is (its generator is
seeded by (S, i)); `--only I ...` flies chosen ones, `--save-missions DIR` writes them as mission files
for `gcs simulate`.

    python tools/campaign.py [--missions 300] [--seed 1] [--duration 20] [--resolution 0.05]
                             [--jobs 2] [--json FILE] [--only I ...] [--save-missions DIR] [--quiet] [--check]
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import signal
import statistics
import sys
import time
import traceback
from collections import Counter
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from gcs import MissionError, MissionLog, evaluate, load_mission, simulate  # noqa: E402
from gcs.core import holes as core_holes  # noqa: E402
from gcs.core.sensing import fov_radius  # noqa: E402
from gcs.mission import Mission  # noqa: E402

# The campaign's targets (issue 10): what the barrier promises on every mission.
H_TOLERANCE = -0.01  # least h [m^2]

# Fixed parts of every random mission: the paper's sensing model, lens, limits and control period.
SENSING = {"r": 4.0, "kappa": 4.0, "R": 3.0, "sigma": 0.3}
LIMITS = {"speed": 1.0, "climb": 0.5, "zoom_rate": 2.0, "z_min": 1.5, "z_max": 8.0, "focal_min": 2.8,
          "focal_max": 12.0}
DT = 0.05
RESOLUTION = 0.05  # grid cell [m] of the random missions unless --resolution
# The paper's gain 2e-4 goes with a density peaking near 3000; a random density gets the same gain per
# unit of its own peak, so that every mission moves about as fast as the paper's.
GAIN_AT_PEAK = 2e-4 * 3000.0


# --- the hole detector ---------------------------------------------------------------------------------

def detector_name() -> str:
    """'exact' when gcs.core.holes has the grid-free detector, else 'grid' (the grid counter stands in)."""
    return "exact" if hasattr(core_holes, "exact_holes") else "grid"


def hole_check(mission: Mission) -> Callable[[np.ndarray], tuple[int, float]]:
    """A function of team states (n, 4) -> (hole count, hole area [m^2]) for the mission's domain, from
    the fields of view alone: the exact detector, or (until it exists) the grid counter on the mission's
    grid."""
    r = mission.sensing.r
    polygon = np.asarray(mission.polygon, float)
    exact = getattr(core_holes, "exact_holes", None)
    if exact is not None:
        def check(states: np.ndarray) -> tuple[int, float]:
            s = np.asarray(states, float).reshape(-1, 4)
            res = exact(s[:, :2], fov_radius(s[:, 2], s[:, 3], r), polygon)
            return int(res.count), float(res.area)
        return check
    grid = mission.grid()

    def grid_check(states: np.ndarray) -> tuple[int, float]:
        s = np.asarray(states, float).reshape(-1, 4)
        res = core_holes.find_holes(s[:, :2], fov_radius(s[:, 2], s[:, 3], r), grid)
        return int(res.count), float(res.area)
    return grid_check


# --- random missions -----------------------------------------------------------------------------------

def _polygon(rng: np.random.Generator) -> np.ndarray:
    """A random convex polygon (V, 2), counter-clockwise, 4-8 vertices on a rotated ellipse 8-20 m across,
    somewhere near the origin."""
    across = rng.uniform(8.0, 20.0)
    v = int(rng.integers(4, 9))
    while True:
        ang = np.sort(rng.uniform(0.0, 2 * np.pi, v))
        gaps = np.diff(np.r_[ang, ang[0] + 2 * np.pi])
        if gaps.min() > 0.4 * 2 * np.pi / v and gaps.max() < 0.8 * np.pi:
            break
    a = across / 2
    b = a * rng.uniform(0.65, 1.0)
    th = rng.uniform(0.0, np.pi)
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    pts = np.c_[a * np.cos(ang), b * np.sin(ang)] @ rot.T
    return pts + rng.uniform(-5.0, 5.0, 2)


def _area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _inside_margin(points: np.ndarray, ccw: np.ndarray) -> np.ndarray:
    """Signed distance of each point (m, 2) to the boundary of the convex ccw polygon (positive inside)."""
    a, b = ccw, np.roll(ccw, -1, axis=0)
    e = b - a
    length = np.linalg.norm(e, axis=1)
    rel = points[:, None, :] - a[None]
    cross = e[None, :, 0] * rel[..., 1] - e[None, :, 1] * rel[..., 0]
    return (cross / length[None]).min(axis=1)


def _random_point(rng: np.random.Generator, poly: np.ndarray, margin: float = 0.0) -> np.ndarray:
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    for _ in range(1000):
        p = rng.uniform(lo, hi)
        if _inside_margin(p[None], poly)[0] >= margin:
            return p
    return poly.mean(axis=0)


def _density(rng: np.random.Generator, poly: np.ndarray) -> dict[str, Any]:
    """A base and 0-4 Gaussians with means in Q and random SPD covariances scaled to the domain."""
    scale = (float(np.max(np.ptp(poly, axis=0))) / 2) ** 2
    gaussians = []
    for _ in range(int(rng.integers(0, 5))):
        th = rng.uniform(0.0, np.pi)
        rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        cov = rot @ np.diag(rng.uniform(0.12, 0.6, 2) * scale) @ rot.T
        cov = (cov + cov.T) / 2
        gaussians.append({"weight": float(rng.uniform(300.0, 3000.0)),
                          "mean": [float(c) for c in _random_point(rng, poly)],
                          "cov": [[float(cov[0, 0]), float(cov[0, 1])], [float(cov[1, 0]), float(cov[1, 1])]]})
    return {"base": float(rng.uniform(1.0, 20.0)), "gaussian": gaussians}


def _lattice(rng: np.random.Generator, n: int, s: float, kind: str) -> np.ndarray:
    """The n points of a square or triangular lattice of spacing s nearest a random point of a cell: a
    compact blob (n, 2) around the origin, jittered, rotated."""
    k = int(math.ceil(math.sqrt(n))) + 2
    i, j = np.meshgrid(np.arange(-k, k + 1), np.arange(-k, k + 1))
    if kind == "square":
        pts = np.c_[i.ravel() * s, j.ravel() * s]
    else:
        pts = np.c_[(i.ravel() + 0.5 * (j.ravel() % 2)) * s, j.ravel() * s * math.sqrt(3) / 2]
    off = rng.uniform(-0.5, 0.5, 2) * s
    d = np.linalg.norm(pts - off, axis=1) + rng.uniform(0.0, 1e-6, len(pts))
    pts = pts[np.argsort(d)[:n]] - off
    pts = pts + rng.uniform(-0.08, 0.08, pts.shape) * s
    th = rng.uniform(0.0, np.pi)
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    return pts @ rot.T


def _agents(rng: np.random.Generator, poly: np.ndarray, n: int, M: float) -> tuple[list[dict[str, Any]], dict]:
    """Start states: a lattice blob in Q whose fields of view overlap their neighbours' just enough that
    every lattice cell's centre is M inside them (Delta = circumradius + M + a little)."""
    kind = str(rng.choice(["square", "hex"]))
    circum = 1 / math.sqrt(2) if kind == "square" else 1 / math.sqrt(3)
    s = float(np.clip(math.sqrt(rng.uniform(0.25, 0.55) * _area(poly) / n), 1.5, 5.0))
    r = SENSING["r"]
    for _ in range(40):
        local = _lattice(rng, n, s, kind)
        fits = None
        for _ in range(30):
            c = _random_point(rng, poly)
            if _inside_margin(local + c, poly).min() >= 0.25:
                fits = local + c
                break
        if fits is None:
            s *= 0.9
            continue
        agents = []
        for k, (x, y) in enumerate(fits):
            delta = circum * s + M + rng.uniform(0.02, 0.15) * s
            z = float(rng.uniform(2.5, 4.5))
            lam = float(np.clip(r * z / delta, LIMITS["focal_min"] + 0.2, LIMITS["focal_max"] - 0.5))
            z = delta * lam / r
            if not LIMITS["z_min"] + 0.1 <= z <= LIMITS["z_max"] - 0.1:
                break
            agents.append({"id": k, "position": [float(x), float(y), float(z)], "focal_length": lam})
        else:
            return agents, {"lattice": kind, "spacing": s}
        s *= 0.95
    raise MissionError("no start fits the domain")


def random_mission(seed: int, index: int, duration: float = 20.0,
                   resolution: float | None = None) -> tuple[Mission, dict[str, Any]]:
    """Mission `index` of the campaign `seed`, with its start checked (loader, exact holes, preflight).
    Returns the mission and what was drawn (n, domain size, lattice, M, w_lambda, tries)."""
    rng = np.random.default_rng([seed, index])
    res = RESOLUTION if resolution is None else float(resolution)
    tries = 0
    for _ in range(20):  # the domain, density and barrier settings
        poly = _polygon(rng)
        density = _density(rng, poly)
        n = int(rng.integers(3, 13))
        M = float(rng.uniform(0.1, 0.4))
        w_lambda = float(10 ** rng.uniform(-2.0, 5.0))
        base: dict[str, Any] = {
            "mission": {"name": f"campaign-{seed}-{index}", "dt": DT, "duration": float(duration)},
            "domain": {"polygon": poly.tolist(), "resolution": res},
            "density": density, "sensing": dict(SENSING),
            "cbf": {"enabled": True, "M": M, "w_lambda": w_lambda},
            "limits": dict(LIMITS), "controller": {"gain": 1e-3, "zoom_gain": 1e-3},
        }
        peak = float(load_mission({**base, "agents": [{"id": 0, "position": [*poly.mean(axis=0), 3.0],
                                                        "focal_length": 4.0}]}).grid().phi.max())
        gain = GAIN_AT_PEAK / peak
        base["controller"] = {"gain": gain, "zoom_gain": gain}
        for _ in range(15):  # the start
            tries += 1
            try:
                agents, drawn = _agents(rng, poly, n, M)
                mission = load_mission({**base, "agents": agents})
            except MissionError:
                continue
            count, _area_ = hole_check(mission)(mission.initial_states())
            if count:
                continue
            ev = evaluate(mission)
            if ev.holes or (ev.h_min is not None and ev.h_min <= 0):
                continue
            across = float(np.max(np.linalg.norm(poly[:, None] - poly[None], axis=2)))
            info = {"n": n, "across": round(across, 2), "vertices": len(poly), "gaussians": len(density["gaussian"]),
                    "M": M, "w_lambda": w_lambda, "gain": gain, "resolution": res, "tries": tries,
                    "start_h_min": ev.h_min, "start_H": ev.cost.H, **drawn}
            return mission, info
    raise MissionError(f"campaign {seed}: mission {index} found no start passing preflight in {tries} tries")


# --- flying one mission --------------------------------------------------------------------------------

def run_metrics(log: MissionLog, check: Callable[[np.ndarray], tuple[int, float]]) -> dict[str, Any]:
    """What one run shows: exact holes at every step, the log's own count, least h, fallbacks, H."""
    exact = [check(s) for s in log.states]
    counts = np.array([c for c, _ in exact])
    areas = np.array([a for _, a in exact])
    h = log.h_min[np.isfinite(log.h_min)]
    reasons = Counter(str(e.get("message")) for e in log.events if e.get("kind") == "qp_fallback")
    first = int(np.argmax(counts > 0)) if counts.any() else None
    return {
        "steps": int(log.t.size),
        "hole_steps": int(np.count_nonzero(counts)),
        "first_hole_t": None if first is None else float(log.t[first]),
        "max_holes": int(counts.max()) if counts.size else 0,
        "max_hole_area": float(areas.max()) if areas.size else 0.0,
        "log_hole_steps": int(np.count_nonzero(log.holes)),
        "h_min": float(h.min()) if h.size else None,
        "fallbacks": int(log.fallbacks),
        "fallback_steps": int(len({e["t"] for e in log.events if e.get("kind") == "qp_fallback"})),
        "fallback_reasons": dict(reasons),
        "H_start": float(log.H[0]), "H_max": float(log.H.max()), "H_end": float(log.H[-1]),
    }


def fly_mission(seed: int, index: int, duration: float = 20.0, resolution: float | None = None,
                save_dir: str | None = None) -> dict[str, Any]:
    """Draw mission `index` of campaign `seed` and fly it with and without the barrier: one record."""
    t0 = time.perf_counter()
    record: dict[str, Any] = {"index": index, "seed": seed}
    try:
        mission, info = random_mission(seed, index, duration, resolution)
        record.update(info)
        record["mission"] = mission.to_dict()
        if save_dir:
            write_toml(Path(save_dir) / f"mission-{index:04d}.toml", record["mission"])
        check = hole_check(mission)
        record["cbf"] = run_metrics(simulate(mission, cbf=True, duration=duration), check)
        record["no_cbf"] = run_metrics(simulate(mission, cbf=False, duration=duration), check)
        end_n = record["no_cbf"]["H_end"]
        record["H_ratio"] = record["cbf"]["H_end"] / end_n if end_n > 0 else None
    except Exception:  # a campaign reports a broken mission and goes on
        record["error"] = traceback.format_exc(limit=8)
    record["detector"] = detector_name()
    record["wall_s"] = time.perf_counter() - t0
    return record


def _fly_star(args: tuple) -> dict[str, Any]:
    return fly_mission(*args)


def run_campaign(missions: int | Iterable[int] = 10, seed: int = 1, duration: float = 20.0,
                 resolution: float | None = None, jobs: int = 1, save_dir: str | Path | None = None,
                 progress: Callable[[int, int, dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """Fly the campaign's missions (a count: 0..N-1, or the indices) in `jobs` processes; the records in
    index order. progress(done, total, record) is called as each mission ends."""
    indices = list(range(missions)) if isinstance(missions, int) else list(missions)
    if save_dir:
        Path(save_dir).mkdir(parents=True, exist_ok=True)
    tasks = [(seed, i, duration, resolution, None if save_dir is None else str(save_dir)) for i in indices]
    out: list[dict[str, Any]] = []

    def done(rec: dict[str, Any]) -> None:
        out.append(rec)
        if progress:
            progress(len(out), len(tasks), rec)

    if jobs <= 1 or len(tasks) <= 1:
        for task in tasks:
            done(_fly_star(task))
    else:
        with multiprocessing.get_context("spawn").Pool(min(jobs, len(tasks))) as pool:
            for rec in pool.imap_unordered(_fly_star, tasks):
                done(rec)
    return sorted(out, key=lambda r: r["index"])


# --- the summary ---------------------------------------------------------------------------------------

def summarize(records: list[dict[str, Any]]) -> dict[str, Any]:
    """The campaign's figures over its flown missions, and whether the barrier's targets hold."""
    ok = [r for r in records if "error" not in r]
    cbf = [r["cbf"] for r in ok]
    nocbf = [r["no_cbf"] for r in ok]
    ratios = [r["H_ratio"] for r in ok if r.get("H_ratio") is not None]
    hs = [m["h_min"] for m in cbf if m["h_min"] is not None]
    hs_n = [m["h_min"] for m in nocbf if m["h_min"] is not None]
    reasons: Counter[str] = Counter()
    for m in cbf:
        reasons.update(m["fallback_reasons"])
    s = {
        "detector": detector_name(),
        "missions": len(records), "flown": len(ok), "errors": len(records) - len(ok),
        "cbf_missions_with_hole": sum(1 for m in cbf if m["hole_steps"]),
        "cbf_hole_steps": sum(m["hole_steps"] for m in cbf),
        "cbf_max_hole_area": max((m["max_hole_area"] for m in cbf), default=0.0),
        "cbf_missions_with_log_hole": sum(1 for m in cbf if m["log_hole_steps"]),
        "cbf_missions_with_fallbacks": sum(1 for m in cbf if m["fallbacks"]),
        "cbf_fallbacks": sum(m["fallbacks"] for m in cbf),
        "cbf_fallback_reasons": dict(reasons),
        "cbf_h_min": min(hs) if hs else None,
        "cbf_missions_h_below_tolerance": sum(1 for h in hs if h < H_TOLERANCE),
        "no_cbf_missions_with_hole": sum(1 for m in nocbf if m["hole_steps"]),
        "no_cbf_share_with_hole": (sum(1 for m in nocbf if m["hole_steps"]) / len(nocbf)) if nocbf else None,
        "no_cbf_hole_steps": sum(m["hole_steps"] for m in nocbf),
        "no_cbf_max_hole_area": max((m["max_hole_area"] for m in nocbf), default=0.0),
        "no_cbf_missions_with_log_hole": sum(1 for m in nocbf if m["log_hole_steps"]),
        "no_cbf_missions_with_fallbacks": sum(1 for m in nocbf if m["fallbacks"]),
        "no_cbf_h_min": min(hs_n) if hs_n else None,
        "H_ratio_median": statistics.median(ratios) if ratios else None,
        "H_ratio_min": min(ratios) if ratios else None,
        "H_ratio_below_0.9": sum(1 for x in ratios if x < 0.9),
        "wall_s_per_mission": statistics.median([r["wall_s"] for r in records]) if records else None,
    }
    s["targets"] = {
        "no real hole under the barrier": s["cbf_missions_with_hole"] == 0,
        "no QP fallback": s["cbf_fallbacks"] == 0,
        f"least h >= {H_TOLERANCE} m^2": s["cbf_h_min"] is None or s["cbf_h_min"] >= H_TOLERANCE,
        "no-barrier runs open holes": s["no_cbf_missions_with_hole"] > 0,
        "every mission flown": s["errors"] == 0,
    }
    s["ok"] = all(s["targets"].values())
    return s


def _g(v: Any, fmt: str = ".3g") -> str:
    return "-" if v is None else format(v, fmt)


def print_report(records: list[dict[str, Any]], summary: dict[str, Any], worst: int = 10) -> None:
    """The summary table, the worst missions and the targets (rich)."""
    from rich.console import Console
    from rich.table import Table

    con = Console()
    if not con.is_terminal:
        con.width = 150
    s = summary
    n = s["flown"]
    t = Table(title=f"Campaign: {s['missions']} random missions ({s['detector']} hole detector)")
    t.add_column("")
    t.add_column("with barrier", justify="right")
    t.add_column("without barrier", justify="right")
    t.add_row("missions flown", f"{n}" + (f" ({s['errors']} errors)" if s["errors"] else ""), f"{n}")
    t.add_row("missions with a real hole", f"{s['cbf_missions_with_hole']}", f"{s['no_cbf_missions_with_hole']}"
              + (f" ({100 * s['no_cbf_share_with_hole']:.0f} %)" if n else ""))
    t.add_row("steps with a real hole", f"{s['cbf_hole_steps']}", f"{s['no_cbf_hole_steps']}")
    t.add_row("largest real hole (m^2)", _g(s["cbf_max_hole_area"]), _g(s["no_cbf_max_hole_area"]))
    t.add_row("missions with a hole by the log's count", f"{s['cbf_missions_with_log_hole']}",
              f"{s['no_cbf_missions_with_log_hole']}")
    t.add_row("missions with QP fallbacks", f"{s['cbf_missions_with_fallbacks']}",
              f"{s['no_cbf_missions_with_fallbacks']}")
    t.add_row("QP fallbacks", f"{s['cbf_fallbacks']}", "")
    t.add_row("least h over all (m^2)", _g(s["cbf_h_min"]), _g(s["no_cbf_h_min"]))
    t.add_row(f"missions with least h < {H_TOLERANCE}", f"{s['cbf_missions_h_below_tolerance']}", "")
    t.add_row("final H / final H without barrier: median, min", f"{_g(s['H_ratio_median'])}, {_g(s['H_ratio_min'])}",
              "")
    t.add_row("missions with that ratio < 0.9", f"{s['H_ratio_below_0.9']}", "")
    t.add_row("wall time per mission (both runs), median", f"{_g(s['wall_s_per_mission'], '.1f')} s", "")
    con.print(t)
    if s["cbf_fallback_reasons"]:
        con.print("fallback reasons: " + ", ".join(f"{k} {v}" for k, v in s["cbf_fallback_reasons"].items()))

    def badness(r: dict[str, Any]) -> tuple:
        c = r["cbf"]
        return (c["hole_steps"] > 0, c["fallbacks"], -(c["h_min"] if c["h_min"] is not None else 0.0))

    bad = sorted((r for r in records if "error" not in r and (
        r["cbf"]["hole_steps"] or r["cbf"]["fallbacks"]
        or (r["cbf"]["h_min"] is not None and r["cbf"]["h_min"] < H_TOLERANCE))), key=badness, reverse=True)
    if bad:
        w = Table(title=f"Missions missing a target under the barrier ({len(bad)}; worst {min(worst, len(bad))})")
        for col in ("mission", "agents", "lattice", "M", "w_lambda", "hole steps", "log's hole steps",
                    "first hole (s)", "max hole (m^2)", "least h (m^2)", "fallbacks", "H ratio"):
            w.add_column(col, justify="right")
        for r in bad[:worst]:
            c = r["cbf"]
            w.add_row(str(r["index"]), str(r["n"]), r["lattice"], f"{r['M']:.2f}", f"{r['w_lambda']:.3g}",
                      str(c["hole_steps"]), str(c["log_hole_steps"]), _g(c["first_hole_t"]), _g(c["max_hole_area"]),
                      _g(c["h_min"]), str(c["fallbacks"]), _g(r.get("H_ratio")))
        con.print(w)
    for r in records:
        if "error" in r:
            con.print(f"[red]mission {r['index']} failed:[/red]\n{r['error']}")
    verdict = ", ".join(f"{k}: {'yes' if v else 'NO'}" for k, v in s["targets"].items())
    con.print(f"targets: {verdict}")


# --- mission files -------------------------------------------------------------------------------------

def _clean(v: Any) -> Any:
    """JSON-safe: non-finite floats as null, numpy scalars as Python numbers."""
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML for {v!r}")


def write_toml(path: Path, mission: dict[str, Any]) -> None:
    """Write a resolved mission dict as a mission file (`gcs simulate PATH` flies it)."""
    lines: list[str] = []
    for section, values in mission.items():
        if isinstance(values, list):  # [[agents]]
            for entry in values:
                lines += ["", f"[[{section}]]", *(f"{k} = {_toml_value(v)}" for k, v in entry.items())]
            continue
        lines += ["", f"[{section}]"]
        tables = {k: v for k, v in values.items() if isinstance(v, list) and v and isinstance(v[0], dict)}
        lines += [f"{k} = {_toml_value(v)}" for k, v in values.items() if k not in tables
                  and not (isinstance(v, list) and not v and k == "gaussian")]
        for k, entries in tables.items():
            for entry in entries:
                lines += ["", f"[[{section}.{k}]]", *(f"{kk} = {_toml_value(vv)}" for kk, vv in entry.items())]
    path.write_text("\n".join(lines).lstrip() + "\n")


# --- the command ---------------------------------------------------------------------------------------

def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--missions", type=int, default=300, help="number of random missions (default 300)")
    ap.add_argument("--seed", type=int, default=1, help="campaign seed (default 1)")
    ap.add_argument("--duration", type=float, default=20.0, help="mission length [s] (default 20)")
    ap.add_argument("--resolution", type=float, default=None,
                    help=f"grid cell [m] of every mission (default {RESOLUTION})")
    ap.add_argument("--jobs", type=int, default=1, help="missions flown in parallel processes (default 1)")
    ap.add_argument("--only", type=int, nargs="+", metavar="I", help="fly only these mission indices")
    ap.add_argument("--json", type=Path, help="write every record and the summary here")
    ap.add_argument("--save-missions", type=Path, metavar="DIR", help="write each mission as DIR/mission-I.toml")
    ap.add_argument("--quiet", action="store_true", help="no progress lines")
    ap.add_argument("--check", action="store_true", help="exit 1 when a target is missed")
    args = ap.parse_args(argv)
    if args.missions < 1 or args.jobs < 1 or not args.duration > 0:
        ap.error("--missions, --jobs and --duration must be positive")
    if args.resolution is not None and not args.resolution > 0:
        ap.error("--resolution must be positive")
    # SIGTERM unwinds like Ctrl-C, so that the worker pool is terminated with the campaign.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    t0 = time.perf_counter()

    def progress(done: int, total: int, r: dict[str, Any]) -> None:
        if args.quiet:
            return
        if "error" in r:
            line = f"mission {r['index']}: ERROR {r['error'].strip().splitlines()[-1]}"
        else:
            c, o = r["cbf"], r["no_cbf"]
            line = (f"mission {r['index']:4d}: {r['n']:2d} agents, M {r['M']:.2f}, w_lambda {r['w_lambda']:8.3g} | "
                    f"barrier: hole steps {c['hole_steps']:4d} (log {c['log_hole_steps']:4d}), "
                    f"fallbacks {c['fallbacks']:4d}, least h {_g(c['h_min'], '8.3g')}, "
                    f"H ratio {_g(r['H_ratio'], '.3f')} | no barrier: hole steps {o['hole_steps']:4d}")
        print(f"[{done:{len(str(total))}d}/{total}] {line}  ({r['wall_s']:.1f} s)", file=sys.stderr, flush=True)

    missions = args.only if args.only else args.missions
    records = run_campaign(missions, seed=args.seed, duration=args.duration, resolution=args.resolution,
                           jobs=args.jobs, save_dir=args.save_missions, progress=progress)
    summary = summarize(records)
    summary.update({"seed": args.seed, "duration": args.duration,
                    "resolution": args.resolution if args.resolution is not None else RESOLUTION,
                    "jobs": args.jobs, "wall_s": time.perf_counter() - t0})
    print_report(records, summary)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(_clean({"summary": summary, "missions": records}), indent=1,
                                        allow_nan=False) + "\n")
    return 1 if args.check and not summary["ok"] else 0


if __name__ == "__main__":
    sys.exit(main())
