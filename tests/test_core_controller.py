"""One agent's controller on the paper mission: perceive + decide, hole guards, limits, the nominal law, alpha."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from gcs.core.barrier import shared_barrier
from gcs.core.controller import Gains, decide, perceive
from gcs.mission import load_mission
from tests.reference import h_ijk

PAPER = Path(__file__).resolve().parents[1] / "missions" / "paper.toml"


@pytest.fixture(scope="module")
def mission():
    return load_mission(PAPER).with_section("domain", resolution=0.1)


@pytest.fixture(scope="module")
def grid(mission):
    return mission.grid()


def _states(mission, case):
    s = mission.initial_states()
    if case == "zoomed":
        s[:, 3] *= 1.03  # Delta 3 -> 2.91 m: the four still meet in the middle, with less margin
    elif case == "perturbed":
        rng = np.random.default_rng(31)
        s[:, :2] += rng.uniform(-0.25, 0.25, (4, 2))
        s[:, 2] += rng.uniform(-0.2, 0.2, 4)
        s[:, 3] += rng.uniform(-0.1, 0.1, 4)
    return s


def _run_team(mission, grid, cfg, states):
    ids = mission.ids
    per = {}
    for a in range(len(ids)):
        o = np.arange(len(ids)) != a
        per[int(ids[a])] = perceive(int(ids[a]), states[a], ids[o], states[o], grid, cfg)
    edges = {k: v.edges for k, v in per.items()}
    out = {}
    for a in range(len(ids)):
        o = np.arange(len(ids)) != a
        out[int(ids[a])] = decide(int(ids[a]), states[a], per[int(ids[a])], ids[o], states[o], edges, cfg,
                                  cfg.make_qp())
    return per, out


def _limits(cfg, p):
    """vz and dlambda/dt bounds, typed from the controller's documented rule: the climb and zoom-rate
    boxes intersected with the linear altitude / focal-length barriers, gain gamma = min(limits_gain, 1/dt)."""
    gamma = min(cfg.cbf.limits_gain, 1.0 / cfg.dt)
    lz = max(-cfg.limits.climb, min(cfg.limits.climb, -gamma * (p[2] - cfg.limits.z_min)))
    hz = max(-cfg.limits.climb, min(cfg.limits.climb, gamma * (cfg.limits.z_max - p[2])))
    ll = max(-cfg.limits.zoom_rate, min(cfg.limits.zoom_rate, -gamma * (p[3] - cfg.limits.focal_min)))
    hl = max(-cfg.limits.zoom_rate, min(cfg.limits.zoom_rate, gamma * (cfg.limits.focal_max - p[3])))
    return (lz, hz), (ll, hl)


@pytest.mark.parametrize("case", ["initial", "zoomed", "perturbed"])
def test_filtered_input_meets_every_constraint(mission, grid, case):
    cfg = mission.controller_config()
    states = _states(mission, case)
    per, out = _run_team(mission, grid, cfg, states)
    by_id = {int(i): states[k] for k, i in enumerate(mission.ids)}
    tris = set()
    for i, d in out.items():
        p = by_id[i]
        assert d.status == "solved" and d.slack <= 1e-9
        u = d.u
        # Limits: horizontal speed, climb, zoom rate.
        assert math.hypot(u[0], u[1]) <= cfg.limits.speed + 1e-9
        assert abs(u[2]) <= cfg.limits.climb + 1e-9
        assert abs(u[3]) <= cfg.limits.zoom_rate + 1e-9
        (lz, hz), (ll, hl) = _limits(cfg, p)
        assert lz - 1e-9 <= u[2] <= hz + 1e-9 and ll - 1e-9 <= u[3] <= hl + 1e-9
        for j, k, h in d.barriers:
            assert h_ijk(p, by_id[j], by_id[k], cfg.model.r, cfg.cbf.M).h == pytest.approx(h, rel=1e-12)
            tris.add(tuple(sorted((i, j, k))))
        if d.barriers:
            assert d.h_min == min(h for _, _, h in d.barriers)
    # Hole guards: each triangle's members together keep the shared barrier's first-order decrease
    # within its budget, each taking a third (no neighbour gradients passed here).
    assert len(tris) == 2  # the two triangles of the square
    for tri in tris:
        B = shared_barrier(*(by_id[m] for m in tri), cfg.model.r, cfg.cbf.M).B
        for m in tri:
            others = [by_id[o] for o in tri if o != m]
            sb = shared_barrier(by_id[m], *others, cfg.model.r, cfg.cbf.M)
            assert sb.B == pytest.approx(B, abs=1e-9)
            assert sb.B <= sb.h + 1e-12  # B_T never exceeds a member's own h
            assert sb.grad @ out[m].u >= -cfg.alpha(B) / 3 - 1e-8


def test_paper_square_has_two_triangles_seen_by_all_members(mission, grid):
    cfg = mission.controller_config()
    per, _ = _run_team(mission, grid, cfg, mission.initial_states())
    tris = {}
    for i, pc in per.items():
        for j, k in pc.triangles:
            tris.setdefault(frozenset((i, j, k)), set()).add(i)
    assert len(tris) == 2
    for t, seen_by in tris.items():
        assert seen_by == set(t)  # every member of a triangle reports it
    a, b = tris
    assert len(a & b) == 2  # they share one diagonal of the square
    # Edges are symmetric: j in edges(i) iff i in edges(j).
    for i, pc in per.items():
        for j in pc.edges:
            assert i in per[j].edges


def test_a_barrier_binds_near_the_margin(mission, grid):
    # Not vacuous: zoomed in until the shared barrier is nearly 0 (B_T = 0.004), the nominal inputs would
    # drive it below 0 in one step; the filter changes them and the step keeps B_T >= 0 for both triangles.
    states = mission.initial_states()
    states[:, 3] *= 1.05
    by_id = {int(i): k for k, i in enumerate(mission.ids)}
    after = {}
    for cbf in (True, False):
        cfg = mission.controller_config(cbf=cbf)
        _, out = _run_team(mission, grid, cfg, states)
        u = np.array([out[int(i)].u for i in mission.ids])
        nxt = states + cfg.dt * u
        tris = {tuple(sorted((i, j, k))) for i, d in out.items() for j, k, _ in d.barriers}
        assert len(tris) == 2
        after[cbf] = (u, [shared_barrier(*(nxt[by_id[m]] for m in t), cfg.model.r, cfg.cbf.M).B for t in tris])
    assert np.abs(after[True][0] - after[False][0]).max() > 0.1
    assert min(after[True][1]) >= -1e-4
    assert min(after[False][1]) < -0.01


@pytest.mark.parametrize("case", ["initial", "perturbed"])
def test_without_cbf_u_is_the_clipped_nominal(mission, grid, case):
    cfg = mission.controller_config(cbf=False)
    assert not cfg.cbf.enabled
    states = _states(mission, case)
    _, out = _run_team(mission, grid, cfg, states)
    by_id = {int(i): states[k] for k, i in enumerate(mission.ids)}
    for i, d in out.items():
        p = by_id[i]
        # Preconditions for "no limit active" on the horizontal part: inside the octagon's incircle, and
        # the geofence (1 m/s at gain 1/s) more than 1 m away.
        assert math.hypot(*d.u_nom[:2]) < cfg.limits.speed * math.cos(math.pi / 8)
        assert np.all(np.abs(p[:2]) < 6.0 - 1.0)
        (lz, hz), (ll, hl) = _limits(cfg, p)
        want = np.array([d.u_nom[0], d.u_nom[1], np.clip(d.u_nom[2], lz, hz), np.clip(d.u_nom[3], ll, hl)])
        np.testing.assert_allclose(d.u, want, rtol=1e-9, atol=1e-10)
        assert d.status == "solved"


def test_nominal_is_the_gradient_in_the_qp_metric(mission, grid):
    # u_nom = W^-1 K dH/dp: gain on the position, zoom_gain / w_lambda (in mm: 1e5 * 1e-6 = 0.1) on the zoom.
    cfg = mission.controller_config(cbf=False)
    states = mission.initial_states()
    per, out = _run_team(mission, grid, cfg, states)
    for i, d in out.items():
        g = per[i].grad
        k = cfg.gains
        np.testing.assert_allclose(d.u_nom, [k.gain * g[0], k.gain * g[1], k.gain * g[2], k.zoom_gain / 0.1 * g[3]])


def test_speed_limit_binds_with_a_large_gain(mission, grid):
    # With 25x the gain the nominal horizontal speed exceeds the limit; the answer lies on the octagon
    # inscribed in the speed circle: cos(pi/8) speed <= |u_xy| <= speed.
    cfg = dataclasses.replace(mission.controller_config(cbf=False), gains=Gains(5e-3, mission.controller.zoom_gain))
    _, out = _run_team(mission, grid, cfg, mission.initial_states())
    bound = 0
    for d in out.values():
        sp = math.hypot(d.u[0], d.u[1])
        assert sp <= cfg.limits.speed + 1e-9
        if math.hypot(*d.u_nom[:2]) > cfg.limits.speed:
            bound += 1
            assert sp >= cfg.limits.speed * math.cos(math.pi / 8) - 1e-9
    assert bound >= 1


def test_alpha_is_an_extended_class_k_function(mission):
    cfg = mission.controller_config()
    assert cfg.alpha(0.0) == 0.0
    hs = np.linspace(-3.0, 3.0, 601)
    a = np.array([cfg.alpha(float(h)) for h in hs])
    assert np.all(np.diff(a) > 0)  # strictly increasing
    assert np.all(np.sign(a) == np.sign(hs))
    pos = hs > 0
    # Discrete time: one step spends at most half of a positive margin, and pulls a negative one back
    # to 0 in one step.
    assert np.all(a[pos] <= hs[pos] / (2 * cfg.dt) + 1e-12)
    np.testing.assert_allclose(a[~pos], hs[~pos] / cfg.dt)
    # alpha_gain = 1 in the paper mission: alpha(h) = h^3 while h^3 <= h / (2 dt) (h <= sqrt(10)).
    assert cfg.alpha(0.5) == pytest.approx(0.125)
    # The cap: with a large gain alpha(h) = h / (2 dt).
    big = dataclasses.replace(cfg, cbf=dataclasses.replace(cfg.cbf, alpha_gain=1e6))
    assert big.alpha(0.5) == pytest.approx(0.5 / (2 * cfg.dt))


@pytest.mark.parametrize("z", [3.0, 9.0])
def test_lone_agent(mission, grid, z):
    # No neighbours: no edges, no triangles, no barriers; u is the nominal clipped to the vz / zoom bounds.
    # At z = 9 m (z_max + 1 m) both vz bounds are -climb: the altitude barrier forces a descent at 0.5 m/s.
    cfg = mission.controller_config()
    p = np.array([0.0, 0.0, z, 4.0])
    none_i, none_s = np.zeros(0, dtype=int), np.zeros((0, 4))
    pc = perceive(0, p, none_i, none_s, grid, cfg)
    assert pc.edges == frozenset() and pc.triangles == ()
    d = decide(0, p, pc, none_i, none_s, {}, cfg, cfg.make_qp())
    assert d.barriers == () and d.h_min is None and d.status == "solved"
    (lz, hz), (ll, hl) = _limits(cfg, p)
    if z == 9.0:
        assert lz == hz == -cfg.limits.climb
    want = [d.u_nom[0], d.u_nom[1], np.clip(d.u_nom[2], lz, hz), np.clip(d.u_nom[3], ll, hl)]
    np.testing.assert_allclose(d.u, want, rtol=1e-9, atol=1e-10)

