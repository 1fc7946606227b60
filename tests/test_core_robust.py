"""The robust margin of a triangle's barrier under a bounded position error (`gcs.core.barrier.robust_margin`,
[cbf] state_error, docs/design.md "Bounded state error"): a bound of |B_T(p_hat) - B_T(p)| over the eps-box of
the three members' positions, checked against a brute-force search of the box; the guard rows with and
without it; the mission key and the preflight."""

from __future__ import annotations

import itertools
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from gcs.core.barrier import _trio_gradients, robust_margin, shared_barrier
from gcs.core.controller import _triangle_guards, class_k
from gcs.mission import MissionError, load_mission
from gcs.run.runner import PreflightError, preflight

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "missions" / "paper.toml"
R_IMG, M = 4.0, 0.2  # the paper mission's image-plane radius [mm] and margin [m]
CORNERS = np.array(list(itertools.product((-1.0, 1.0), repeat=9))).reshape(-1, 3, 3)  # the box's 512 corners


def _filled_triangle(rng: np.random.Generator) -> np.ndarray:
    """(3, 4) states of a well-conditioned triangle whose three fields of view share their radical centre:
    centres 1.5-3.5 m from the origin at angles 120 degrees +- 30 apart, altitudes 2.5-5 m, focal lengths
    3-6 mm (fields of view 1.7-6.7 m wide), as the paper's team flies."""
    while True:
        ang = rng.uniform(0, 2 * np.pi) + np.arange(3) * 2 * np.pi / 3 + rng.uniform(-0.5, 0.5, 3)
        rad = rng.uniform(1.5, 3.5, 3)
        p = np.column_stack([rad * np.cos(ang), rad * np.sin(ang), rng.uniform(2.5, 5.0, 3), rng.uniform(3, 6, 3)])
        try:
            if shared_barrier(p[0], p[1], p[2], R_IMG, M).power < 0:
                return p
        except ValueError:
            continue


def _largest_change(p: np.ndarray, eps: float, rng: np.random.Generator, samples: int) -> float:
    """max |B_T(p + d) - B_T(p)| over the box's corners and `samples` random points of it (the positions
    only; the focal lengths exact)."""
    b0 = shared_barrier(p[0], p[1], p[2], R_IMG, M).B
    ds = np.concatenate([CORNERS, rng.uniform(-1, 1, (samples, 3, 3))])
    worst = 0.0
    for d in ds:
        q = p.copy()
        q[:, :3] += eps * d
        worst = max(worst, abs(shared_barrier(q[0], q[1], q[2], R_IMG, M).B - b0))
    return worst


def test_margin_is_zero_without_error():
    p = _filled_triangle(np.random.default_rng(0))
    assert robust_margin(p[0], p[1], p[2], R_IMG, M, 0.0) == 0.0


@pytest.mark.parametrize("eps", [0.01, 0.05, 0.1])
def test_margin_bounds_the_brute_force_change(eps):
    """On random triangles, no point of the eps-box (its 512 corners and 2000 random points) changes B_T
    by more than the margin; and the margin is not loose by more than a factor 2 (the first-order term is
    reached at a corner of the box)."""
    rng = np.random.default_rng(int(eps * 1000))
    for _ in range(12):
        p = _filled_triangle(rng)
        m = robust_margin(p[0], p[1], p[2], R_IMG, M, eps)
        worst = _largest_change(p, eps, rng, 2000)
        assert worst <= m, (p.tolist(), eps, worst, m)
        assert worst >= 0.5 * m


def test_first_order_term_from_finite_differences():
    """The margin's first-order term is eps sum |dB_T/dpos|_1 over the three members: the analytic
    gradients `robust_margin` uses agree with central differences of B_T, and the margin exceeds the
    first-order term by a second-order amount only (O(eps^2): a tenth of eps gives a hundredth of it)."""
    rng = np.random.default_rng(5)
    for _ in range(10):
        p = _filled_triangle(rng)
        _, g, ok = _trio_gradients(p, R_IMG, M)
        assert ok
        fd = np.zeros((3, 4))
        for m, c in itertools.product(range(3), range(4)):
            up, down = p.copy(), p.copy()
            up[m, c] += 1e-6
            down[m, c] -= 1e-6
            fd[m, c] = (shared_barrier(*up, R_IMG, M).B - shared_barrier(*down, R_IMG, M).B) / 2e-6
        np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-7)
        first = np.abs(g[:, :3]).sum()
        extra = [robust_margin(p[0], p[1], p[2], R_IMG, M, e) - e * first for e in (0.1, 0.01)]
        assert extra[0] >= 0 and extra[1] >= 0
        assert extra[1] <= 0.02 * extra[0] + 1e-12


def _guards(cfg, p: np.ndarray):
    par = cfg.kernel_params
    one = np.zeros(1, dtype=np.int64)
    return _triangle_guards(p[0], p[1:2].copy(), p[2:3].copy(), one, np.zeros(1), np.zeros((1, 3, 3, 4))[0:1, 0],
                            np.zeros(1, dtype=np.bool_), par)


def test_guard_row_with_and_without_the_margin():
    """Without the neighbours' gradients a member's share is a third of the budget: the row's bound is
    -alpha(B_T) / 3 at state_error 0 (today's row, bit for bit) and -alpha(B_T - m) / 3 with the margin."""
    mission = load_mission(PAPER)
    cfg0 = mission.controller_config()
    cfg1 = replace(cfg0, cbf=replace(cfg0.cbf, state_error=0.02))
    p = mission.initial_states()[[0, 1, 2]]
    b = shared_barrier(p[0], p[1], p[2], cfg0.model.r, cfg0.cbf.M).B
    par = cfg0.kernel_params
    lo0 = _guards(cfg0, p)[3][0, 0]
    assert lo0 == -class_k(b - 0.0, par[16], par[15]) / 3.0
    m = robust_margin(p[0], p[1], p[2], cfg0.model.r, cfg0.cbf.M, 0.02)
    assert m > 0
    lo1 = _guards(cfg1, p)[3][0, 0]
    assert lo1 == pytest.approx(-class_k(b - m, par[16], par[15]) / 3.0, rel=1e-12)
    assert lo1 > lo0  # less decrease allowed


def _paper_with(tmp_path: Path, line: str) -> Path:
    text = PAPER.read_text().replace("limits_gain = 1.0", f"limits_gain = 1.0\n{line}", 1)
    path = tmp_path / "m.toml"
    path.write_text(text)
    return path


def test_mission_key(tmp_path):
    assert load_mission(PAPER).cbf.state_error == 0.0
    assert load_mission(_paper_with(tmp_path, "state_error = 0.03")).cbf.state_error == 0.03
    for bad in ("-0.1", "1e9", '"x"'):
        with pytest.raises(MissionError, match="cbf.state_error"):
            load_mission(_paper_with(tmp_path, f"state_error = {bad}"))


def test_preflight_against_the_margin(tmp_path):
    """The paper's start: B_T = 0.784 m^2 on its two regular triangles; the margin reaches it at
    eps = 0.047 m (0.04 accepted, 0.06 refused)."""
    ok = load_mission(_paper_with(tmp_path, "state_error = 0.04"))
    assert preflight(ok, ok.controller_config())["holes"] == 0
    bad = load_mission(_paper_with(tmp_path, "state_error = 0.06"))
    with pytest.raises(PreflightError, match="state_error"):
        preflight(bad, bad.controller_config())


def test_collinear_within_the_box_asks_the_barrier_not_to_fall():
    """Three centres eps from collinear (the third's y = eps): the margin's differences reach a collinear
    configuration, no bound (the margin is infinite); the guard's rows stay finite, and a guarded one asks
    for B_T not to fall (its bound is >= 0 when B_T is above its level)."""
    p = np.array([[-2.0, 0.0, 3.0, 4.0], [2.0, 0.0, 3.0, 4.0], [0.0, 0.05, 3.0, 4.0]])
    assert robust_margin(p[0], p[1], p[2], R_IMG, M, 0.05) == np.inf
    mission = load_mission(PAPER)
    cfg = mission.controller_config()
    cfg = replace(cfg, cbf=replace(cfg.cbf, state_error=0.05))
    levels, _, rows, cols, _ = _guards(cfg, p)
    if not np.isnan(levels[0]):
        assert np.all(np.isfinite(rows)) and np.all(np.isfinite(cols[:, 0]))
        assert cols[0, 0] >= 0.0 or cols[0, 1] < 0.0
