"""Figures from mission logs: the paper's Fig. 3 (H over time) and Fig. 4 (fields of view over the density).

Fig. 3 draws every log given on one chart (the paper compares the runs with and without the barrier).
Fig. 4 draws, for each log, the fields of view at chosen times over the density, holes shaded.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only; no display needed
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Circle, Polygon

from gcs.core.holes import find_holes
from gcs.core.sensing import fov_radius
from gcs.log import MissionLog, open_log_file
from gcs.mission import load_mission


def _save(fig: Any, path: Path) -> None:
    """The figure as PNG at path, never written through a symbolic link (gcs.log.open_log_file)."""
    try:
        with open_log_file(path, binary=True) as fh:
            fig.savefig(fh, format="png")
    finally:
        plt.close(fig)


def log_label(log: MissionLog) -> str:
    """The log's own label when its producer gave one (`gcs run`, a rerun, a resim), else mission and barrier."""
    if log.header.get("label"):
        return str(log.header["label"])
    return f"{log.mission['mission']['name']} ({'with' if log.cbf else 'without'} barrier)"


def plot_cost(logs: list[MissionLog], path: Path) -> Path:
    """Fig. 3: H against time for every log, on one chart, with the first hole of each run marked."""
    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=130)
    for log in logs:
        (line,) = ax.plot(log.t, log.H, lw=2, label=f"H, {log_label(log)}")
        first = np.flatnonzero(log.holes > 0)
        if first.size:
            ax.axvline(log.t[first[0]], color=line.get_color(), ls=":", lw=1)
            ax.annotate("first hole", (log.t[first[0]], log.H[first[0]]), textcoords="offset points",
                        xytext=(6, -14), fontsize=8, color=line.get_color())
    ax.set_xlabel("time [s]")
    ax.set_ylabel("locational cost H = H_C - H_O")
    ax.set_title("Coverage cost (Fig. 3)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)
    return path


def default_times(log: MissionLog) -> list[float]:
    """The start, the first step with a hole (if any), and the end."""
    times = [float(log.t[0])]
    first = np.flatnonzero(log.holes > 0)
    if first.size and log.t.size > 1:
        times.append(float(log.t[min(first[0] + max(int(0.5 / max(log.t[1] - log.t[0], 1e-9)), 1),
                                     len(log.t) - 1)]))
    else:
        times.append(float(log.t[len(log.t) // 2]))
    times.append(float(log.t[-1]))
    return times


def plot_fields(log: MissionLog, path: Path, times: list[float] | None = None) -> Path:
    """Fig. 4: fields of view over the density at `times` [s] (nearest logged steps), holes shaded."""
    mission = load_mission(log.mission)
    grid = mission.grid(max(mission.resolution, 0.05))
    times = times or default_times(log)
    steps = sorted({int(np.argmin(np.abs(log.t - t))) for t in times})
    fig, axes = plt.subplots(1, len(steps), figsize=(4.2 * len(steps), 4.4), dpi=130, squeeze=False)
    extent = (grid.x[0] - grid.res / 2, grid.x[-1] + grid.res / 2, grid.y[0] - grid.res / 2, grid.y[-1] + grid.res / 2)
    phi = np.where(grid.inside, grid.phi, np.nan)
    for ax, k in zip(axes[0], steps, strict=True):
        ax.imshow(phi, origin="lower", extent=extent, cmap="Greys", alpha=0.55)
        s = log.states[k]
        act = log.active[k]
        radii = fov_radius(s[:, 2], s[:, 3], mission.sensing.r)
        holes = find_holes(s[act, :2], radii[act], grid)
        if holes.count:
            ax.imshow(np.ma.masked_equal(holes.labels, 0) > 0, origin="lower", extent=extent, cmap="autumn",
                      alpha=0.9, interpolation="nearest")
        ax.add_patch(Polygon(mission.polygon, closed=True, fill=False, ec="k", lw=1.2))
        for (x, y), rad, a, aid in zip(s[:, :2], radii, act, log.ids, strict=True):
            ax.add_patch(Circle((x, y), rad, fill=a, alpha=0.18 if a else 1.0, fc="tab:blue",
                                ec="tab:blue" if a else "tab:gray", lw=1.4, ls="-" if a else "--"))
            ax.plot(x, y, "o", ms=3, color="tab:blue" if a else "tab:gray")
            ax.annotate(str(aid), (x, y), textcoords="offset points", xytext=(3, 3), fontsize=7)
        title = f"t = {log.t[k]:.1f} s, H = {log.H[k]:.0f}"
        title += f", {holes.count} hole{'s' if holes.count != 1 else ''}" if holes.count else ", no hole"
        ax.set_title(title, fontsize=9)
        ax.set_aspect("equal")
        ax.set_xlim(extent[0] - 0.5, extent[1] + 0.5)
        ax.set_ylim(extent[2] - 0.5, extent[3] + 0.5)
        ax.set_xlabel("x east [m]")
        ax.set_ylabel("y north [m]")
    fig.suptitle(f"Fields of view over the density (Fig. 4): {log_label(log)}", fontsize=10)
    fig.tight_layout()
    _save(fig, path)
    return path
