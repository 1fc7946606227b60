"""The hole guarantee (docs/design.md, "The hole guarantee"): which triangles and pockets are guarded,
the sampled-data barrier condition, the shared budget of a triangle, the ascent property of the filter,
the w_lambda unit, and the calls the distributed agents make without memory."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from gcs.core import controller as C
from gcs.core.barrier import shared_barrier
from gcs.core.controller import Gains, GuardMemory, Perception, decide, perceive
from gcs.core.holes import exact_holes
from gcs.core.sensing import fov_radius
from gcs.core.team import Team
from gcs.mission import load_mission

PAPER = Path(__file__).resolve().parents[1] / "missions" / "paper.toml"
R = 4.0

# Four agents around a rhombus whose long diagonal 0-2 is a power-diagram edge with overlapping fields of
# view, but whose conic Voronoi cells do not touch on the grid: (0, 2) is not in G, so the paper's rule
# (triangles with three edges in G) guards neither triangle of the quadrilateral (found by a search).
QUAD = np.array([[-2.658, 0.111, 3.808, 4.758],
                 [-0.013, -0.991, 2.528, 4.592],
                 [2.597, 0.166, 3.561, 4.008],
                 [-0.329, 0.822, 2.502, 4.312]])


@pytest.fixture(scope="module")
def mission():
    return load_mission(PAPER).with_section("domain", resolution=0.05)


@pytest.fixture(scope="module")
def grid(mission):
    return mission.grid()


def _perceive_all(ids, states, grid, cfg):
    return {int(i): perceive(int(i), states[a], ids[ids != i], states[ids != i], grid, cfg)
            for a, i in enumerate(ids)}


def _holes(states, mission):
    s = np.asarray(states)
    return exact_holes(s[:, :2], fov_radius(s[:, 2], s[:, 3], R), mission.polygon).count


def test_w_lambda_is_in_the_papers_unit_and_the_nominal_is_in_the_qp_metric(mission):
    cfg = mission.controller_config()
    assert mission.cbf.w_lambda == 1e5
    assert cfg.cbf.w_lens == pytest.approx(0.1)  # 1e5 per (m/s)^2 is 0.1 per (mm/s)^2
    g = np.array([100.0, -50.0, 30.0, 7.0])
    k = mission.controller
    np.testing.assert_allclose(cfg.nominal(g), [k.gain * 100, -k.gain * 50, k.gain * 30, k.zoom_gain / 0.1 * 7])
    # W K^-1 u_nom is the gradient (up to the metric's scale): the filter projects in that metric.
    np.testing.assert_allclose(cfg.metric * cfg.nominal(g) / k.gain, g)


def test_quadrilateral_without_its_diagonal_in_G_is_guarded(mission, grid):
    cfg = mission.controller_config()
    ids = np.arange(4)
    per = _perceive_all(ids, QUAD, grid, cfg)
    assert 2 not in per[0].edges and 0 not in per[2].edges  # the diagonal is missing from G
    team = Team(ids, cfg, grid)
    ts = team.step(QUAD, np.ones(4, dtype=bool))
    guarded = {frozenset((i, j, k)) for i, bs in ts.barriers.items() for j, k, _ in bs}
    assert guarded == {frozenset((0, 1, 2)), frozenset((0, 2, 3))}
    for t in guarded:  # every member guards it
        for i in t:
            assert any(frozenset((i, j, k)) == t for j, k, _ in ts.barriers[i])


def test_guards_come_from_the_states_not_from_published_edges(mission, grid):
    # decide does not need the neighbours' G-edges: an empty map gives the same guards and input.
    cfg = mission.controller_config()
    ids = np.arange(4)
    per = _perceive_all(ids, QUAD, grid, cfg)
    o = ids != 0
    d1 = decide(0, QUAD[0], per[0], ids[o], QUAD[o], {int(i): per[int(i)].edges for i in ids}, cfg, cfg.make_qp())
    d2 = decide(0, QUAD[0], per[0], ids[o], QUAD[o], {}, cfg, cfg.make_qp())
    assert d1.barriers == d2.barriers and len(d1.barriers) == 2
    np.testing.assert_array_equal(d1.u, d2.u)


def _shared_terms(cfg, states, tri, level=0.0):
    """B_T, the members' gradients of B_T, and the budget alpha(B_T - level)."""
    i, j, k = tri
    sb = {m: shared_barrier(states[m], states[a], states[b], cfg.model.r, cfg.cbf.M)
          for m, (a, b) in ((i, (j, k)), (j, (i, k)), (k, (i, j)))}
    B = sb[i].B
    for m in tri:
        assert sb[m].B == pytest.approx(B, abs=1e-9)  # the same function for the three members
    return B, {m: sb[m].grad for m in tri}, cfg.alpha(B - level)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_triangles_budget_holds_jointly(mission, grid, seed):
    # The members' rows together keep sum_m grad_m B_T . u_m >= -alpha(B_T - level) (first order over the
    # step) whenever no guard had to give way; with the shared allocation a member asked for more than
    # its third may decline at the request's price, which costs at most TRADE_CAP (B_T - level) per step.
    rng = np.random.default_rng(seed)
    states = mission.initial_states()
    states[:, :2] += rng.uniform(-0.2, 0.2, (4, 2))
    states[:, 3] *= rng.uniform(1.0, 1.06, 4)
    cfg = mission.controller_config()
    team = Team(mission.ids, cfg, grid)
    ts = team.step(states, np.ones(4, dtype=bool))
    assert ts.slack <= 1e-9
    tris = {frozenset((i, j, k)) for i, bs in ts.barriers.items() for j, k, _ in bs}
    assert tris
    for t in tris:
        tri = tuple(sorted(t))
        level = team.memory[tri[0]].triangles[t]
        B, grads, budget = _shared_terms(cfg, states, tri, level)
        total = sum(grads[m] @ ts.u[m] for m in tri)
        assert total >= -budget - C.TRADE_CAP * max(B - level, 0.0) / cfg.dt - 1e-8 * (1 + budget)
    # Without the neighbours' gradients (thirds), exactly the budget.
    per = _perceive_all(mission.ids, states, grid, cfg)
    out = {}
    for a, i in enumerate(mission.ids):
        o = mission.ids != i
        out[int(i)] = decide(int(i), states[a], per[int(i)], mission.ids[o], states[o], {}, cfg, cfg.make_qp(),
                             GuardMemory())
    for t in tris:
        tri = tuple(sorted(t))
        level = out[tri[0]].memory.triangles[t]
        B, grads, budget = _shared_terms(cfg, states, tri, level)
        assert sum(grads[m] @ out[m].u for m in tri) >= -budget - 1e-8 * (1 + budget)


def test_allocation_shares_sum_to_the_budget(mission):
    cfg = mission.controller_config()
    rng = np.random.default_rng(4)
    s = mission.initial_states()
    for _ in range(30):
        trio = s[[0, 1, 2]] + np.c_[rng.normal(0, 0.2, (3, 2)), np.zeros((3, 2))]
        grads = rng.normal(0, 3000, (3, 4))
        row = shared_barrier(trio[0], trio[1], trio[2], R, cfg.cbf.M).grad
        budget = float(rng.uniform(0, 2))
        b, lam = C._allocation(cfg, trio, grads, row, budget)
        assert np.all(lam >= 0)
        assert b.sum() == pytest.approx(-budget, abs=1e-9 * (1 + np.abs(b).max()))


def test_pocket_is_guarded_before_two_fields_of_view_meet(mission, grid):
    # Agent 0 overlaps agents 1 and 2, which are 0.3 m apart below it: closing that gap would seal the
    # uncovered pocket between the three (a new hole). A nominal input drives 1 and 2 into each other;
    # with the guard they stop short of contact, without it they meet and the exact detector finds it.
    cfg = mission.controller_config()
    s0 = np.array([[0.0, 3.0, 3.0, 4.0], [-2.15, -0.6, 3.0, 6.0], [2.15, -0.6, 3.0, 6.0]])  # Delta 3, 2, 2
    ids = np.arange(3)
    assert _holes(s0, mission) == 0
    assert 2 in perceive(1, s0[1], ids[ids != 1], s0[ids != 1], grid, cfg).pockets  # a critical edge

    def fly(enabled: bool) -> tuple[np.ndarray, float, int]:
        c = dataclasses.replace(cfg, cbf=dataclasses.replace(cfg.cbf, enabled=enabled))
        qps = {i: c.make_qp() for i in ids}
        mem = {i: GuardMemory() for i in ids}
        s = s0.copy()
        least_gap, holes = np.inf, 0
        for _ in range(60):
            u = np.zeros((3, 4))
            for a in ids:
                o = ids != a
                per = perceive(int(a), s[a], ids[o], s[o], grid, c)
                push = np.zeros(4)
                if a in (1, 2):  # towards the other one, at 0.5 m/s, in gradient units
                    push[0] = (0.5 if a == 1 else -0.5) / c.gains.gain
                per = per._replace(grad=push)
                d = decide(int(a), s[a], per, ids[o], s[o], {}, c, qps[a], mem[a])
                mem[a] = d.memory
                u[a] = d.u
            s = s + u * c.dt
            least_gap = min(least_gap, float(C.gaps(s[1], s[2:3], R)[0]))
            holes += _holes(s, mission) > 0
        return s, least_gap, holes

    _, gap_on, holes_on = fly(True)
    assert gap_on >= -1e-6 and holes_on == 0
    _, gap_off, holes_off = fly(False)
    assert gap_off < 0 and holes_off > 0


def test_memory_keeps_a_triangle_that_dipped_and_pulls_it_back(mission, grid):
    cfg = mission.controller_config()
    ids = np.arange(3)
    # An equilateral-ish triangle whose shared barrier is slightly negative (filled, inside the margin).
    a = 1.806  # h = (2 - 0.2)^2 - a^2 = -0.022
    s = np.array([[a * np.cos(t), a * np.sin(t), 3.0, 6.0] for t in (0.0, 2.1, 4.2)])  # Delta = 2
    per = perceive(0, s[0], ids[1:], s[1:], grid, cfg)
    B = shared_barrier(s[0], s[1], s[2], R, cfg.cbf.M).B
    assert -0.1 < B < 0
    key = frozenset((0, 1, 2))
    with_mem = decide(0, s[0], per, ids[1:], s[1:], {}, cfg, cfg.make_qp(), GuardMemory({key: 0.0}))
    assert with_mem.memory.triangles[key] == 0.0 and len(with_mem.barriers) == 1
    row = shared_barrier(s[0], s[1], s[2], R, cfg.cbf.M).grad
    assert row @ with_mem.u >= -cfg.alpha(B) / 3 - 1e-9 > 0  # it must raise B: a pull back
    # A triangle seen for the first time inside the margin enters below level 0 (it may not fall further).
    fresh = decide(0, s[0], per, ids[1:], s[1:], {}, cfg, cfg.make_qp(), GuardMemory())
    assert fresh.memory.triangles[key] == pytest.approx(B - C.ENTRY_BAND)
    assert fresh.h_min is None and len(fresh.entering) == 1
    # Far apart (the centre uncovered): not filled, not guarded.
    far = s.copy()
    far[:, :2] *= 1.3
    per_far = perceive(0, far[0], ids[1:], far[1:], grid, cfg)
    assert decide(0, far[0], per_far, ids[1:], far[1:], {}, cfg, cfg.make_qp(), GuardMemory()).barriers == ()


@pytest.mark.parametrize("seed", range(4))
def test_filtered_input_climbs_H_whenever_holding_is_allowed(mission, grid, seed):
    # grad . u >= 0 for every agent whose rows all admit u = 0 (docs/design.md), on random states,
    # random zoom weights and gains.
    rng = np.random.default_rng(100 + seed)
    w = 10 ** rng.uniform(-2, 6)
    m = mission.with_section("cbf", w_lambda=float(w)).with_section(
        "controller", gain=float(10 ** rng.uniform(-4.5, -3)), zoom_gain=float(10 ** rng.uniform(-4.5, -3)))
    cfg = m.controller_config()
    states = m.initial_states()
    states[:, :2] += rng.uniform(-0.4, 0.4, (4, 2))
    states[:, 2] += rng.uniform(-0.3, 0.3, 4)
    states[:, 3] *= rng.uniform(0.95, 1.2, 4)
    ids = m.ids
    per = _perceive_all(ids, states, grid, cfg)
    checked = 0
    for a, i in enumerate(ids):
        o = ids != i
        d = decide(int(i), states[a], per[int(i)], ids[o], states[o], {}, cfg, cfg.make_qp(), GuardMemory())
        if d.hold_ok:
            g = per[int(i)].grad
            assert g @ d.u >= -1e-9 * np.linalg.norm(g) * (1 + np.linalg.norm(d.u))
            checked += 1
    assert checked >= 2


def test_sampled_data_barrier_on_a_short_mission(mission, grid):
    # The paper's square flown for 6 s: every guarded triangle at the margin keeps h >= -0.01 m^2 between
    # samples, no hole opens (exact detector), no guard needs slack and the QP never falls back.
    cfg = mission.controller_config()
    team = Team(mission.ids, cfg, grid)
    s = mission.initial_states()
    act = np.ones(4, dtype=bool)
    least = np.inf
    for _ in range(120):
        ts = team.step(s, act)
        assert not ts.fallbacks
        assert ts.slack <= 1e-6
        if ts.h_min is not None:
            least = min(least, ts.h_min)
        s = s + ts.u * cfg.dt
        assert _holes(s, mission) == 0
    assert least >= -0.01


def test_calls_without_memory_or_neighbour_gradients_still_work(mission, grid):
    # gcs/run's agents call perceive(...) and decide(...) with the original arguments only.
    cfg = mission.controller_config()
    ids, states = mission.ids, mission.initial_states()
    per = _perceive_all(ids, states, grid, cfg)
    for a, i in enumerate(ids):
        o = ids != i
        d = decide(int(i), states[a], per[int(i)], ids[o], states[o], {}, cfg, cfg.make_qp())
        assert d.status == "solved" and len(d.barriers) >= 1 and d.h_min is not None
        assert isinstance(d.memory, GuardMemory)
        # Without them is the same as with a fresh memory and no neighbour gradients, to the bit.
        given = decide(int(i), states[a], per[int(i)], ids[o], states[o], {}, cfg, cfg.make_qp(), GuardMemory(), {})
        np.testing.assert_array_equal(d.u, given.u)
        assert d.barriers == given.barriers and d.pockets == given.pockets and d.slack == given.slack
    assert all(isinstance(per[int(i)], Perception) and isinstance(per[int(i)].pockets, tuple) for i in ids)


def test_the_gains_scale_the_gradient_into_the_nominal_input(mission):
    # u_nom = W^-1 K dH/dp_i: gain dH/dx, dH/dy, dH/dz and zoom_gain / w_lens dH/dlambda, with the paper
    # mission's [controller] (gain = zoom_gain = 2e-4, not the dataclass's defaults) and with other gains.
    from dataclasses import replace

    cfg = mission.controller_config()
    assert cfg.gains == Gains(2e-4, 2e-4)
    grad = np.array([1000.0, -2000.0, 300.0, 5.0])
    for c, g, zg in ((cfg, 2e-4, 2e-4), (replace(cfg, gains=Gains(1e-3, 5e-3)), 1e-3, 5e-3)):
        expected = np.array([g * 1000.0, -g * 2000.0, g * 300.0, zg * 5.0 / cfg.cbf.w_lens])
        np.testing.assert_allclose(c.nominal(grad), expected, rtol=1e-14)


def test_the_simulator_logs_the_slack(tmp_path):
    import json

    from gcs import simulate

    m = load_mission(PAPER).with_section("mission", duration=0.2).with_section("domain", resolution=0.1)
    simulate(m, log_dir=tmp_path)
    steps = [json.loads(line) for line in (tmp_path / "mission.jsonl").read_text().splitlines()[1:]]
    steps = [s for s in steps if s.get("type") == "step"]
    assert len(steps) == 5
    # Each step's logged slack is the team's largest guard relaxation at the logged states: the team's
    # controllers stepped again through those states (their guard memories carried along) give it, to
    # the bit.
    team = Team(m.ids, m.controller_config(), m.grid())
    for s in steps:
        states = np.array([[a["x"], a["y"], a["z"], a["focal_length"]] for a in s["agents"]])
        active = np.array([a["active"] for a in s["agents"]])
        assert s["slack"] == team.step(states, active).slack


@pytest.mark.parametrize("where", ["outside the fence", "at a corner, too high and zoomed out", "too close"])
def test_outside_the_envelope_the_limits_stay_jointly_feasible(mission, grid, where):
    # The hard rows always admit an input (u = 0 inside the envelope; outside it a defined recovery), so
    # the QP answers; the soft rows (separation, hole guards) give way if they must.
    m = mission.with_section("limits", min_separation=1.0) if where == "too close" else mission
    cfg = m.controller_config()
    states = m.initial_states()
    if where == "outside the fence":
        states[0, :2] = [-8.0, -1.0]  # 2 m outside Q: more than the speed limit can fix in one second
    elif where == "at a corner, too high and zoomed out":
        states[0] = [-7.5, -7.0, cfg.limits.z_max + 1.0, cfg.limits.focal_min - 0.5]
    else:
        states[1, :2] = states[0, :2] + [0.3, 0.0]
    ids = m.ids
    per = _perceive_all(ids, states, grid, cfg)
    o = ids != 0
    d = decide(0, states[0], per[0], ids[o], states[o], {}, cfg, cfg.make_qp(), GuardMemory())
    assert d.status == "solved"
    u = d.u
    assert np.hypot(u[0], u[1]) <= cfg.limits.speed + 1e-9
    assert abs(u[2]) <= cfg.limits.climb + 1e-9 and abs(u[3]) <= cfg.limits.zoom_rate + 1e-9
    if where != "too close":
        assert u[0] > 0.5  # heading back into Q
    if where == "at a corner, too high and zoomed out":
        assert u[2] == pytest.approx(-cfg.limits.climb) and u[3] > 0
    else:
        assert np.hypot(u[0], u[1]) > 0
