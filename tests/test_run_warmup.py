"""The supervisor's warm-up (`gcs.run.agent.warm_up`): after it, nothing a control step calls loads a
compiled kernel. numba puts a kernel that only compiled code calls into its caller's cache entry, so a
kernel that Python calls first mid-flight is loaded then: 57-64 ms of one control step (measured with
the filter's relaxed steps, which a flight reaches the first time some agent's barrier rows cannot all
hold).

Each check runs in a fresh interpreter (this one has loaded everything by now) and compares the
overloads of every numba dispatcher of `gcs` and `protocol` before and after: the filter on the families
of problems that reach each of its steps (tests/test_core_qp.py's), hostile team states, the paper
mission through `Team`, and a whole `gcs run --sim` flight in lockstep, compared from its first step.
Last, `gcs.kernel_cache`: a cache without the core's kernels (a fresh install) is told before a computing
command starts, and a warmed one is not.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_SNAPSHOT = r'''
import importlib, json, pkgutil, sys
import numpy as np
from numba.core.registry import CPUDispatcher
import gcs, protocol

MODULES = [importlib.import_module(m.name) for pkg in (gcs, protocol)
           for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + ".")]


def overloads():
    return {f"{mod.__name__}.{k}": {str(sig) for sig in v.overloads} for mod in MODULES
            for k, v in vars(mod).items() if isinstance(v, CPUDispatcher) and v.py_func.__module__ == mod.__name__}


def added(before, after):
    return {k: sorted(after[k] - before.get(k, set())) for k in after if after[k] - before.get(k, set())}
'''

_CORE = _SNAPSHOT + r'''
from gcs import load_mission
from gcs.core.qp import FilterQP
from gcs.core.team import Team
from gcs.run.agent import warm_up

m = load_mission(sys.argv[1])
cfg, grid = m.controller_config(cbf=None), m.grid()
start = overloads()
warm_up(m, cfg, grid)
warm = overloads()
out = {"loaded_by_warm_up": sorted(k for k in added(start, warm)), "after": {}}

rng = np.random.default_rng(5)
INF = np.inf


def soft_random(k_hard, k_soft, feasible):
    A = rng.normal(size=(k_hard + k_soft, 4))
    u0 = rng.normal(size=4)
    lo, hi = A @ u0 - rng.uniform(0.0, 1.0, k_hard + k_soft), A @ u0 + rng.uniform(0.0, 1.0, k_hard + k_soft)
    hi[k_hard:] = INF
    if not feasible:
        lo[k_hard:] += rng.uniform(0.5, 3.0, k_soft)
    return u0 + 3 * rng.normal(size=4), A, lo, hi, np.r_[np.zeros(k_hard), np.ones(k_soft)]


past_step_1 = []
solve_osqp = FilterQP._solve_osqp
FilterQP._solve_osqp = lambda self, *a, **k: past_step_1.append(1) or solve_osqp(self, *a, **k)
solves = 0
for w in (1.0, 1e-6, 1e5):
    qp = FilterQP(6, w, soft_rows=6)
    for trial in range(40):
        for feasible in (True, False):
            u_nom, A, lo, hi, soft = soft_random(1 + trial % 4, 1 + trial % 3, feasible)
            price = np.where(soft > 0, rng.uniform(0.0, 5.0, soft.size) * (rng.random(soft.size) < 0.5), 0.0)
            qp.solve(u_nom, A, lo, hi, np.zeros(4), soft=soft)
            qp.solve(u_nom, A, lo, hi, np.zeros(4), soft=soft, price=price)
            solves += 2
    bad = np.eye(4)
    qp.solve(np.full(4, np.nan), bad, -np.ones(4), np.ones(4), np.zeros(4))
    qp.solve(np.zeros(4), bad, np.ones(4), -np.ones(4), np.zeros(4))
    qp.solve(np.full(4, 5.0), np.vstack([bad[0], -bad[0]]), np.array([1.0, 1.0]), np.full(2, INF), np.zeros(4))
out["solves"], out["past_step_1"] = solves, len(past_step_1)

active = np.ones(m.n, dtype=bool)
hostile = {"outside the fence": (0, 0, 20.0), "below z_min": (1, 2, 0.2), "focal far past its limit": (2, 3, 100.0)}
for name, (a, c, value) in hostile.items():
    s = m.initial_states().copy()
    s[a, c] = value
    team = Team(m.ids, cfg, grid)
    for _ in range(5):
        s = s + cfg.dt * team.step(s, active).u
team = Team(m.ids, cfg, grid)
s = m.initial_states()
for _ in range(int(round(m.duration / m.dt))):
    s = s + cfg.dt * team.step(s, active).u
out["after"] = added(warm, overloads())
print(json.dumps(out))
'''

_FLIGHT = _SNAPSHOT + r'''
import tempfile
from pathlib import Path
from gcs import load_mission
from gcs.run import MissionRunner, RunOptions
from gcs.run.step import ControlStep

first = {}
control = ControlStep.control


def control_and_look(self, k, t, now):
    if not first:
        first.update(overloads())
    return control(self, k, t, now)


ControlStep.control = control_and_look
m = load_mission(sys.argv[1])
with tempfile.TemporaryDirectory() as d:
    s = MissionRunner(m, RunOptions(sim=True, lockstep=True, log_dir=Path(d) / "log"), say=lambda text: None).run()
print(json.dumps({"exit": s.exit_code, "steps": s.steps, "after": added(first, overloads())}))
'''


def _probe(script: str, *args: str):
    done = subprocess.run([sys.executable, "-c", script, *args], capture_output=True, text=True, cwd=ROOT,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-4000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_after_the_warm_up_no_step_of_the_filter_or_the_team_loads_a_kernel():
    out = _probe(_CORE, str(ROOT / "missions" / "paper.toml"))
    # The probe sees the filter's kernels: the warm-up itself loaded the relaxed steps' (in this fresh
    # interpreter they had no overload before it).
    assert {"gcs.core.qp._relaxed", "gcs.core.qp._prepare", "gcs.core.qp._refine",
            "gcs.core.qp._misses_requests"} <= set(out["loaded_by_warm_up"]), out["loaded_by_warm_up"]
    assert out["solves"] == 480 and out["past_step_1"] >= 20, out  # the relaxed steps were reached
    assert out["after"] == {}, out["after"]


def test_a_flight_loads_no_kernel_after_its_first_step():
    out = _probe(_FLIGHT, str(ROOT / "missions" / "paper.toml"))
    assert out["exit"] == 0 and out["steps"] == 1201, out
    assert out["after"] == {}, out["after"]


def _gcs(*args: str, env: dict[str, str]) -> subprocess.CompletedProcess:
    import os

    return subprocess.run([sys.executable, "-m", "gcs.cli", *args], capture_output=True, text=True, cwd=ROOT,
                          timeout=120, env=dict(os.environ, COLUMNS="300", **env))


def test_a_cold_kernel_cache_is_said_before_the_command_starts(tmp_path):
    """With numba's cache empty (NUMBA_CACHE_DIR pointing at a new directory) every entry kernel is cold
    and the computing commands say so first (here before refusing a mission file that does not exist, so
    nothing compiles); with the cache the warm-up has filled, nothing is cold and nothing is said."""
    from gcs.kernel_cache import COLD_NOTE, ENTRY_KERNELS

    empty = {"NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    warmed = _probe("import json, sys\nfrom gcs import load_mission\nfrom gcs.run.agent import warm_up\n"
                    "from gcs.kernel_cache import cold_kernels\nm = load_mission(sys.argv[1])\n"
                    "warm_up(m, m.controller_config(cbf=None), m.grid())\nfrom gcs.evaluate import evaluate\n"
                    "evaluate(m)\nprint(json.dumps(cold_kernels()))",  # (gcs run's preflight and warm-up)
                    str(ROOT / "missions" / "paper.toml"))
    assert warmed == [], warmed
    done = subprocess.run([sys.executable, "-c", "from gcs.kernel_cache import cold_kernels; import json; "
                           "print(json.dumps(cold_kernels()))"], capture_output=True, text=True, cwd=ROOT,
                          timeout=120, env={**__import__("os").environ, **empty})
    assert json.loads(done.stdout) == [f"{m}.{k}" for m, k in ENTRY_KERNELS]
    for command in ("simulate", "run"):
        said = _gcs(command, str(tmp_path / "nowhere.toml"), env=empty)
        assert said.returncode == 2 and f"note: {COLD_NOTE}" in said.stderr, said.stderr
        assert "nowhere.toml" in said.stderr
        warm = _gcs(command, str(tmp_path / "nowhere.toml"), env={})
        assert warm.returncode == 2 and "note:" not in warm.stderr, warm.stderr
    plot = _gcs("plot", str(tmp_path / "nowhere"), env=empty)  # draws figures: no kernel, no note
    assert "note:" not in plot.stderr


def test_a_run_that_compiles_logs_what_a_run_from_the_cache_logs(tmp_path):
    """The first run after an install compiles the kernels; the next loads them from numba's cache. Both
    must log the same steps to the last bit (reproducibility within one build). With fastmath on the cell
    kernels they did not: a caller compiled in the process and one loaded from the cache summed the cells
    in different orders (the first step's numbers differed)."""
    import os

    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba-cache"))  # cold: nothing compiled yet
    logs = []
    for name in ("compiled", "cached"):
        log = tmp_path / name
        proc = subprocess.run([sys.executable, "-m", "gcs.cli", "simulate", str(root / "missions" / "paper.toml"),
                               "--duration", "0.5", "--log", str(log), "--quiet"], capture_output=True, text=True,
                              timeout=600, cwd=root, env=env)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        logs.append([ln for ln in (log / "mission.jsonl").read_text().splitlines() if '"type":"step"' in ln
                     or '"type": "step"' in ln])
    assert len(logs[0]) == 11 and logs[0] == logs[1]
