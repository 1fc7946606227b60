"""System test: a small fixed set of the random-mission campaign (tools/campaign.py), the product's promise.

Ten random missions (fixed seed, short, coarse grid) flown offline with and without the barrier. Under
the barrier no mission may open a real hole (the exact, grid-free count from the fields of view), the QP
may never fall back, and the least barrier value stays above -0.01 m^2; without the barrier at least one
mission opens a real hole, so that the barrier is what prevents them. The full campaign (300 missions)
runs in `make bench`.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

TOOL = Path(__file__).resolve().parents[1] / "tools" / "campaign.py"
SEED, MISSIONS, DURATION, RESOLUTION = 1, 10, 6.0, 0.2


def _load_tool():
    spec = importlib.util.spec_from_file_location("campaign", TOOL)
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("campaign", module)
    spec.loader.exec_module(module)
    return module


campaign = _load_tool()


@pytest.fixture(scope="module")
def flown():
    records = campaign.run_campaign(MISSIONS, seed=SEED, duration=DURATION, resolution=RESOLUTION, jobs=1)
    return records, campaign.summarize(records)


def _table(records, key, field):
    return {r["index"]: r[key][field] for r in records}


def test_every_mission_is_drawn_and_flown(flown):
    records, summary = flown
    assert [r["index"] for r in records] == list(range(MISSIONS))
    assert summary["errors"] == 0, [r["error"] for r in records if "error" in r]
    for r in records:
        assert 3 <= r["n"] <= 12 and 0.1 <= r["M"] <= 0.4 and 1e-2 <= r["w_lambda"] <= 1e5
        assert r["cbf"]["steps"] == r["no_cbf"]["steps"] == round(DURATION / 0.05) + 1


def test_the_campaign_uses_the_exact_detector():
    # A hole smaller than a cell of the campaign's 0.2 m grid: three fields of view (Delta = 1.99 m) 2 m from
    # a cell corner. Only the exact detector sees it, with its closed-form area.
    import math

    import numpy as np

    from gcs import load_mission

    m = load_mission(Path(__file__).resolve().parents[1] / "missions" / "paper.toml").with_section(
        "domain", resolution=RESOLUTION)
    assert campaign.detector_name() == "exact"
    centre = np.array([0.0, 0.0])  # a cell corner of the 0.2 m grid (Q = [-6, 6]^2: centres at +-0.1, ...)
    a, rad = 2.0, 1.99
    t = np.pi / 2 + 2 * np.pi * np.arange(3) / 3
    xy = centre + a * np.column_stack([np.cos(t), np.sin(t)])
    states = np.column_stack([xy, np.full(3, 3.0), np.full(3, m.sensing.r * 3.0 / rad)])
    count, area = campaign.hole_check(m)(states)
    # Closed form (tests/test_core_holes.py's ring): the triangle on the gap's corners, t0 from the middle,
    # minus the three circular segments its sides cut off the disks.
    t0 = a * math.cos(math.pi / 3) - math.sqrt(rad**2 - (a * math.sin(math.pi / 3)) ** 2)
    beta = math.asin(t0 * math.sin(math.pi / 3) / rad)
    expected = 1.5 * t0**2 * math.sin(2 * math.pi / 3) - 1.5 * rad**2 * (2 * beta - math.sin(2 * beta))
    assert 0 < t0 < RESOLUTION / 2  # within half a cell of the corner: no cell centre in it, no grid sees it
    assert count == 1 and area == pytest.approx(expected, rel=1e-6)


def test_no_real_hole_under_the_barrier(flown):
    records, summary = flown
    assert summary["cbf_missions_with_hole"] == 0, _table(records, "cbf", "hole_steps")


def test_no_qp_fallback(flown):
    records, summary = flown
    assert summary["cbf_fallbacks"] == 0, (summary["cbf_fallback_reasons"], _table(records, "cbf", "fallbacks"))


def test_least_h_within_tolerance(flown):
    records, summary = flown
    assert summary["cbf_h_min"] >= campaign.H_TOLERANCE, _table(records, "cbf", "h_min")


def test_without_the_barrier_holes_open(flown):
    records, summary = flown
    assert summary["no_cbf_missions_with_hole"] >= 1, _table(records, "no_cbf", "hole_steps")
