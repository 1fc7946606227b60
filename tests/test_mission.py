"""The mission file: what loads, what is refused (naming the key and the value), and the resolved form."""

from __future__ import annotations

import copy
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from gcs.mission import MissionError, load_mission

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "missions" / "paper.toml"


def paper_dict() -> dict:
    with PAPER.open("rb") as fh:
        return tomllib.load(fh)


def minimal_dict() -> dict:
    """Only the keys the issue lists as required: every optional key takes its default."""
    d = paper_dict()
    del d["controller"]
    del d["cbf"]["alpha_gain"]
    del d["cbf"]["limits_gain"]
    return d


def test_paper_mission_is_the_papers_experiment():
    m = load_mission(PAPER)
    assert m.n == 4
    assert np.ptp(m.polygon, axis=0).tolist() == [12.0, 12.0]
    assert (m.sensing.kappa, m.sensing.R, m.sensing.sigma, m.cbf.w_lambda) == (4.0, 3.0, 0.3, 1e5)
    # Table I: K_i, mu_i, Sigma_i = s * [[1, c], [c, 1]].
    table = [(3000.0, (0.6, 2.8), 20.0, 0.3), (2500.0, (3.0, -0.8), 12.0, -0.2), (600.0, (-0.3, 4.0), 8.5, 0.3)]
    for g, (k, mu, s, c) in zip(m.gaussians, table, strict=True):
        assert g.weight == k and g.mean == mu
        np.testing.assert_allclose(g.cov, [[s, s * c], [s * c, s]])
    assert m.density_base == 10.0


def test_only_required_keys_run_with_documented_defaults():
    m = load_mission(minimal_dict())
    assert m.cbf.alpha_gain == 1.0 and m.cbf.limits_gain == 1.0
    assert m.controller.gain == 1e-3 and m.controller.zoom_gain == 1e-3
    assert m.limits.min_separation == 0.0 and m.limits.geofence is True


def test_resolved_form_round_trips():
    m = load_mission(PAPER)
    again = load_mission(copy.deepcopy(m.to_dict()))
    assert again.to_dict() == m.to_dict()
    np.testing.assert_array_equal(again.initial_states(), m.initial_states())


def test_clockwise_polygon_is_accepted_and_stored_counter_clockwise():
    d = paper_dict()
    d["domain"]["polygon"] = d["domain"]["polygon"][::-1]
    poly = load_mission(d).polygon
    area2 = np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])
    assert area2 == pytest.approx(2 * 144.0)


def _mutate(path: tuple, value=None, delete: bool = False) -> dict:
    d = paper_dict()
    node = d
    for key in path[:-1]:
        node = node[key]
    if delete:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return d


BAD = [
    # (what, mutated dict, words the message must contain)
    ("unknown key", _mutate(("sensing", "gamma"), 2.0), ["sensing.gamma", "2.0", "unknown key"]),
    ("unknown section", _mutate(("camera",), {"r": 1}), ["camera", "unknown section"]),
    ("wrong type", _mutate(("mission", "dt"), "fast"), ["mission.dt", "'fast'", "number"]),
    ("bool for a number", _mutate(("limits", "speed"), True), ["limits.speed", "True"]),
    ("negative sigma", _mutate(("sensing", "sigma"), -0.3), ["sensing.sigma", "-0.3", "positive"]),
    ("missing key", _mutate(("sensing", "R"), delete=True), ["sensing.R", "missing"]),
    ("non-convex polygon", _mutate(("domain", "polygon"), [[0, 0], [4, 0], [1, 1], [0, 4]]),
     ["domain.polygon", "not convex"]),
    ("agent above z_max", _mutate(("agents",), [{"id": 0, "position": [0.0, 0.0, 9.0], "focal_length": 4.0}]),
     ["agents[0].position", "9.0", "z_max"]),
    ("focal length out of range", _mutate(("agents",), [{"id": 0, "position": [0.0, 0.0, 3.0], "focal_length": 20.0}]),
     ["agents[0].focal_length", "20.0", "focal_max"]),
    ("agent outside the domain", _mutate(("agents",), [{"id": 0, "position": [7.0, 0.0, 3.0], "focal_length": 4.0}]),
     ["agents[0].position", "7.0", "outside domain.polygon"]),
    ("duplicate ids", _mutate(("agents",), [{"id": 1, "position": [0.0, 0.0, 3.0], "focal_length": 4.0},
                                             {"id": 1, "position": [1.0, 0.0, 3.0], "focal_length": 4.0}]),
     ["agents.id", "1", "more than once"]),
    ("NaN", _mutate(("cbf", "M"), float("nan")), ["cbf.M", "nan", "finite"]),
    ("covariance not positive definite", _mutate(("density", "gaussian"),
                                                 [{"weight": 1.0, "mean": [0, 0], "cov": [[1, 2], [2, 1]]}]),
     ["density.gaussian[0].cov", "positive definite"]),
    ("M as large as a field of view", _mutate(("cbf", "M"), 5.0), ["cbf.M", "5.0", "field-of-view radius"]),
    ("z_min above z_max", _mutate(("limits", "z_min"), 9.0), ["limits.z_min", "9.0", "z_max"]),
]


@pytest.mark.parametrize(("what", "d", "words"), BAD, ids=[b[0] for b in BAD])
def test_bad_missions_name_the_key_and_the_value(what, d, words):
    with pytest.raises(MissionError) as info:
        load_mission(d)
    for w in words:
        assert w in str(info.value), f"{what}: {w!r} not in {info.value}"


def test_cli_refuses_a_bad_file_with_status_2_and_runs_nothing(tmp_path):
    text = PAPER.read_text().replace("sigma = 0.3", "sigma = -0.3")
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    log = tmp_path / "log"
    proc = subprocess.run([sys.executable, "-m", "gcs.cli", "simulate", str(bad), "--log", str(log)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "sensing.sigma" in proc.stderr and "-0.3" in proc.stderr
    assert not log.exists()


def test_cli_refuses_invalid_toml_and_missing_file(tmp_path):
    bad = tmp_path / "broken.toml"
    bad.write_text("[mission\nname = 1\n")
    for path in (bad, tmp_path / "nope.toml"):
        proc = subprocess.run([sys.executable, "-m", "gcs.cli", "simulate", str(path)],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2, proc.stderr
        assert str(path.name) in proc.stderr
