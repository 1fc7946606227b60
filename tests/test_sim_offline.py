"""The offline simulator as a system: the paper's result, the mission log, determinism, the CLI, and an
independent from-scratch evaluation of logged states on missions other than the paper's."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections import deque
from pathlib import Path

import numpy as np
import pytest

from gcs import evaluate, load_mission, read_log, simulate
from gcs.log import iter_records

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "missions" / "paper.toml"


@pytest.fixture(scope="module")
def paper_runs(tmp_path_factory):
    """The paper mission flown with and without the barrier, with logs (shared by several tests)."""
    base = tmp_path_factory.mktemp("paper")
    m = load_mission(PAPER)
    return {cbf: (simulate(m, cbf=cbf, log_dir=base / f"cbf-{cbf}"), base / f"cbf-{cbf}") for cbf in (True, False)}


def test_without_barrier_a_hole_opens(paper_runs):
    run, _ = paper_runs[False]
    assert run.holes[0] == 0, "the start must be hole-free"
    assert run.holes.max() >= 1
    # ...and it is a lasting hole between the agents, not one flickering cell.
    assert np.count_nonzero(run.holes) > 0.5 * run.t.size


def test_with_barrier_no_hole_at_any_step(paper_runs):
    run, _ = paper_runs[True]
    assert run.holes.max() == 0
    assert run.fallbacks == 0
    # Assumption 1 does not hold exactly in discrete time, so h can dip below 0. The radical centre
    # leaves F_i only when h < (Delta - M)^2 - Delta^2 = -M (2 Delta - M), about -0.5 m^2 for
    # M = 0.2 m and Delta >= 1.3 m; the dip must stay well inside that.
    assert np.nanmin(run.h_min) > -0.1
    assert np.all(np.isfinite(run.h_min))


def test_cost_rises_in_both_runs(paper_runs):
    for cbf in (True, False):
        run, _ = paper_runs[cbf]
        assert run.H[-1] > 1.3 * run.H[0], f"cbf={cbf}"
        assert run.H.max() > run.H[0]
    # Without the barrier plain ascent: H never falls by more than the grid's rounding.
    h = paper_runs[False][0].H
    assert np.all(np.diff(h) > -1e-6 * h[:-1])


def test_limits_hold_at_every_step(paper_runs):
    m = load_mission(PAPER)
    for cbf in (True, False):
        run, _ = paper_runs[cbf]
        s, u = run.states, run.u
        assert np.all(np.hypot(u[..., 0], u[..., 1]) <= m.limits.speed + 1e-9)
        assert np.all(np.abs(u[..., 2]) <= m.limits.climb + 1e-9)
        assert np.all(np.abs(u[..., 3]) <= m.limits.zoom_rate + 1e-9)
        assert np.all((s[..., 2] >= m.limits.z_min - 1e-9) & (s[..., 2] <= m.limits.z_max + 1e-9))
        assert np.all((s[..., 3] >= m.limits.focal_min - 1e-9) & (s[..., 3] <= m.limits.focal_max + 1e-9))


def test_log_schema(paper_runs):
    run, path = paper_runs[True]
    records = list(iter_records(path))
    header, steps = records[0], [r for r in records if r["type"] == "step"]
    assert header["type"] == "header" and header["schema"] == 1
    file_sections = {"mission", "domain", "density", "sensing", "cbf", "limits", "agents"}
    assert file_sections <= set(header["mission"])
    assert header["mission"]["cbf"]["enabled"] is True
    assert load_mission(header["mission"]).to_dict() == header["mission"]
    assert len(steps) == run.t.size
    for s in steps[:: max(len(steps) // 20, 1)]:
        assert {"t", "agents", "grad", "u_nom", "u", "H", "H_C", "H_O", "holes", "h_min"} <= set(s)
        assert [a["id"] for a in s["agents"]] == [0, 1, 2, 3]
        assert all({"id", "x", "y", "z", "focal_length", "active"} <= set(a) for a in s["agents"])
        for key in ("grad", "u_nom", "u"):
            assert len(s[key]) == 4 and all(len(row) == 4 for row in s[key])
        assert s["H"] == pytest.approx(s["H_C"] - s["H_O"], rel=1e-12)
    log = read_log(path)
    np.testing.assert_allclose(log.states, run.states)
    np.testing.assert_allclose(log.u, run.u)
    np.testing.assert_allclose(log.H, run.H)


def test_log_reader_survives_a_truncated_last_line(paper_runs, tmp_path):
    _, path = paper_runs[True]
    lines = (path / "mission.jsonl").read_text().splitlines(keepends=True)
    cut = tmp_path / "mission.jsonl"
    cut.write_text("".join(lines[:50]) + lines[50][: len(lines[50]) // 2])
    log = read_log(cut)
    assert log.t.size == 49  # header + 49 complete steps; the half line (a crash) is dropped


def test_runs_are_deterministic(tmp_path):
    m = load_mission(PAPER).with_section("mission", duration=1.0)
    simulate(m, log_dir=tmp_path / "a")
    simulate(m, log_dir=tmp_path / "b")
    assert (tmp_path / "a" / "mission.jsonl").read_bytes() == (tmp_path / "b" / "mission.jsonl").read_bytes()


# ---- independent evaluation -------------------------------------------------------------------------
# Written from the paper, sharing nothing with gcs but the mission dict: full-grid f (eq. 2), the
# integrand 2 max f - sum f (eqs. 5-7), eq. (13) with df/dp from the appendix, and holes by flood fill.


def _grid(mission: dict):
    poly = np.array(mission["domain"]["polygon"], float)
    res = mission["domain"]["resolution"]
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    x = lo[0] + (np.arange(int(np.ceil((hi[0] - lo[0]) / res))) + 0.5) * res
    y = lo[1] + (np.arange(int(np.ceil((hi[1] - lo[1]) / res))) + 0.5) * res
    X, Y = np.meshgrid(x, y)
    inside = np.ones_like(X, dtype=bool)
    area = np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])
    ccw = poly if area > 0 else poly[::-1]
    for a, b in zip(ccw, np.roll(ccw, -1, axis=0), strict=True):
        inside &= (b[0] - a[0]) * (Y - a[1]) - (b[1] - a[1]) * (X - a[0]) >= 0
    phi = np.full_like(X, mission["density"]["base"])
    for g in mission["density"]["gaussian"]:
        d = np.stack([X - g["mean"][0], Y - g["mean"][1]], axis=-1)
        phi += g["weight"] * np.exp(-0.5 * np.einsum("...i,ij,...j->...", d, np.linalg.inv(g["cov"]), d))
    return X, Y, inside, phi * res * res * inside


def _f_and_df(p, X, Y, s):
    x, y, z, lam = p
    r, kappa, R, sigma = s["r"], s["kappa"], s["R"], s["sigma"]
    d = np.sqrt((X - x) ** 2 + (Y - y) ** 2 + z**2)
    B = lam / np.sqrt(lam**2 + r**2)
    fov = np.hypot(X - x, Y - y) <= r * z / lam
    pers = (z / d - B) / (1 - B)
    E = np.exp(-((d - R) ** 2) / (2 * sigma**2))
    res = B**kappa * E
    A = z / (1 - B) / d**3
    C = 2 * B**kappa * E * (d - R) / (2 * sigma**2 * d)
    dpers = [A * (X - x), A * (Y - y), A * (0 - z) + 1 / ((1 - B) * d),
             (z - d) / d * r**2 / (np.sqrt(lam**2 + r**2) * (np.sqrt(lam**2 + r**2) - lam) ** 2)]
    dres = [C * (X - x), C * (Y - y), C * (0 - z),
            kappa * r**2 * lam**kappa / (lam * (lam**2 + r**2) ** (kappa / 2 + 1)) * E]
    f = np.where(fov, pers * res, 0.0)
    df = np.stack([np.where(fov, dp * res + pers * dr, 0.0) for dp, dr in zip(dpers, dres, strict=True)])
    return f, df


def _holes_by_flood_fill(states, X, Y, inside, r):
    cov = np.zeros_like(inside)
    for x, y, z, lam in states:
        cov |= (X - x) ** 2 + (Y - y) ** 2 <= (r * z / lam) ** 2
    gap = inside & ~cov
    seen = np.zeros_like(gap)
    ny, nx = gap.shape
    holes = 0
    for j0, i0 in zip(*np.nonzero(gap), strict=True):
        if seen[j0, i0]:
            continue
        seen[j0, i0] = True
        queue, open_ = deque([(j0, i0)]), False
        while queue:
            j, i = queue.popleft()
            for jj, ii in ((j + 1, i), (j - 1, i), (j, i + 1), (j, i - 1)):
                if not (0 <= jj < ny and 0 <= ii < nx) or not inside[jj, ii]:
                    open_ = True
                elif gap[jj, ii] and not seen[jj, ii]:
                    seen[jj, ii] = True
                    queue.append((jj, ii))
        holes += not open_
    return holes


def _other_missions() -> list[dict]:
    """A hexagon with five agents and a lopsided density; a triangle with three agents and no bumps."""
    hexagon = [[5 * np.cos(a), 5 * np.sin(a)] for a in np.arange(6) * np.pi / 3]
    base = load_mission(PAPER).to_dict()
    a = {**base, "mission": {"name": "hexagon", "dt": 0.1, "duration": 1.5},
         "domain": {"polygon": hexagon, "resolution": 0.08},
         "density": {"base": 5.0,
                     "gaussian": [{"weight": 800.0, "mean": [1.0, -1.0], "cov": [[4.0, 1.0], [1.0, 3.0]]}]},
         "agents": [{"id": 10 + k, "position": [2.2 * np.cos(k * 1.3), 2.2 * np.sin(k * 1.3), 2.5 + 0.2 * k],
                     "focal_length": 3.5 + 0.3 * k} for k in range(5)]}
    b = {**base, "mission": {"name": "triangle", "dt": 0.05, "duration": 1.0},
         "domain": {"polygon": [[-4.0, -3.0], [5.0, -3.0], [0.0, 5.0]], "resolution": 0.06},
         "density": {"base": 50.0, "gaussian": []},
         "sensing": {"r": 3.0, "kappa": 2.0, "R": 2.5, "sigma": 0.5},
         "agents": [{"id": 0, "position": [-1.0, -1.0, 2.0], "focal_length": 3.0},
                    {"id": 1, "position": [1.5, -1.2, 2.2], "focal_length": 3.2},
                    {"id": 2, "position": [0.3, 1.4, 2.1], "focal_length": 2.9}]}
    return [a, b]


@pytest.mark.parametrize("mission_dict", _other_missions(), ids=["hexagon", "triangle"])
def test_logged_states_agree_with_an_independent_evaluation(mission_dict, tmp_path):
    m = load_mission(mission_dict)
    simulate(m, log_dir=tmp_path)
    log = read_log(tmp_path)
    md = log.mission
    X, Y, inside, w = _grid(md)
    for k in sorted({0, log.t.size // 2, log.t.size - 1}):
        states = log.states[k]
        fs, dfs = zip(*(_f_and_df(p, X, Y, md["sensing"]) for p in states), strict=True)
        F = np.stack(fs)
        best = F.max(axis=0)
        H_C = np.sum(best * w)
        H_O = np.sum((F.sum(axis=0) - best) * w)
        assert log.H_C[k] == pytest.approx(H_C, rel=1e-9)
        assert log.H_O[k] == pytest.approx(H_O, rel=1e-9, abs=1e-9)
        assert log.H[k] == pytest.approx(H_C - H_O, rel=1e-9)
        for i in range(len(states)):
            others = np.delete(F, i, axis=0).max(axis=0)
            sign = np.where(F[i] > 0, np.where(F[i] >= others, 1.0, -1.0), 0.0)
            grad = np.tensordot(dfs[i], sign * w, axes=([1, 2], [0, 1]))
            np.testing.assert_allclose(log.grad[k, i], grad, rtol=1e-8, atol=1e-8 * np.abs(grad).max())
        assert log.holes[k] == _holes_by_flood_fill(states, X, Y, inside, md["sensing"]["r"])
    # The logged counts are 0 at every step of these missions (no hole opens): not a test of the counter by
    # itself. The last states spread about their centre until the flood fill sees a hole between the agents:
    # the product's count there (the exact detector, `evaluate`) is the flood fill's.
    last = log.states[-1]
    centre = last[:, :2].mean(axis=0)
    for f in np.arange(1.05, 3.0, 0.05):
        spread = last.copy()
        spread[:, :2] = centre + f * (last[:, :2] - centre)
        seen = _holes_by_flood_fill(spread, X, Y, inside, md["sensing"]["r"])
        if seen:
            break
    assert seen >= 1
    assert evaluate(m, spread).holes == seen


def test_python_api_evaluates_any_states():
    m = load_mission(PAPER).with_section("domain", resolution=0.1)
    ev = evaluate(m)
    assert ev.holes == 0 and ev.h_min is not None and ev.h_min > 0
    # Spread the square by 25 %: neighbours still overlap (sides about 4.8 m < 2 Delta = 6 m) but the
    # middle is about 3.1 m from every centre, outside all four fields of view (Delta = 3 m).
    s = m.initial_states()
    s[:, :2] *= 1.25
    ev2 = evaluate(m, s)
    assert ev2.holes == 1 and ev2.hole_area > 0.1


def test_cli_simulate_and_plot(tmp_path):
    cmd = [sys.executable, "-m", "gcs.cli"]
    for extra, name in (([], "cbf"), (["--no-cbf"], "plain")):
        proc = subprocess.run([*cmd, "simulate", str(PAPER), "--duration", "2", "--quiet", "--log",
                               str(tmp_path / name), *extra], capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        assert "H initial -> final" in proc.stdout and "QP fallbacks" in proc.stdout
        header = json.loads((tmp_path / name / "mission.jsonl").read_text().splitlines()[0])
        assert header["mission"]["mission"]["duration"] == 2.0
        assert header["cbf"] is (name == "cbf")
    proc = subprocess.run([*cmd, "plot", str(tmp_path / "cbf"), str(tmp_path / "plain"), "--out",
                           str(tmp_path / "fig"), "--times", "0,1,2"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    pngs = sorted(p.name for p in (tmp_path / "fig").glob("*.png"))
    assert pngs == ["fig3_cost.png", "fig4_fields_paper-with-barrier.png", "fig4_fields_paper-without-barrier.png"]
    for p in (tmp_path / "fig").glob("*.png"):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000
    bad = subprocess.run([*cmd, "plot", str(tmp_path / "nothing-here")], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "nothing-here" in bad.stderr


def test_log_lines_keep_every_value_and_write_non_finite_ones_as_null(tmp_path):
    """The log writer (orjson for plain records, json after `_clean` for the rest): every float comes
    back as the same float, NaN and inf as null, numpy scalars and arrays as numbers, integer keys as
    strings, any text as written."""
    from gcs.log import LOG_FILE, MissionLogWriter

    rng = np.random.default_rng(4)
    floats = [float(x) for x in rng.normal(size=200) * 10.0 ** rng.integers(-300, 300, size=200)]
    floats += [0.0, -0.0, 1e-05, 1e16, 5e-324, 1.7976931348623157e308, 0.1, 1 / 3]
    with MissionLogWriter(tmp_path, {"name": "Δ-mission °"}) as w:
        w.event(0.0, "plain", "values", values=floats)
        w.event(0.1, "odd", "non-finite", values=[math.nan, math.inf, -math.inf, 1.5])
        w.event(0.2, "numpy", "scalars", values=[np.float64(2.5), np.int64(7)], array=np.arange(3.0),
                why={0: "int key"})
    lines = [json.loads(x) for x in (tmp_path / LOG_FILE).read_text(encoding="utf-8").splitlines()]
    assert lines[0]["mission"] == {"name": "Δ-mission °"}
    got = lines[1]["values"]
    assert all(a == b and math.copysign(1, a) == math.copysign(1, b) for a, b in zip(got, floats, strict=True))
    assert lines[2]["values"] == [None, None, None, 1.5]
    assert lines[3]["values"] == [2.5, 7] and lines[3]["array"] == [0.0, 1.0, 2.0]
    assert lines[3]["why"] == {"0": "int key"}
