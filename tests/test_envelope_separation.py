"""The envelope's separation (issue 18), closed form: `clamp_command(..., others=...)` limits the velocity
closing on another vehicle to SEPARATION_GAIN x (distance - separation) and reports the cut;
`separation_breach` finds a vehicle closer than the separation distance. Pure functions, no I/O."""

from __future__ import annotations

import numpy as np
import pytest

from gcs.core.controller import Limits
from gcs.run.envelope import SEPARATION_GAIN, Envelope, clamp_command, separation_breach

LIMITS = Limits(speed=1.0, climb=0.5, zoom_rate=2.0, z_min=1.5, z_max=8.0, focal_min=2.8, focal_max=12.0)
SQUARE = np.array([[-6.0, -6.0], [6.0, -6.0], [6.0, 6.0], [-6.0, 6.0]])
ENV = Envelope.of(LIMITS, SQUARE, margin=0.5, dt=0.05, separation=1.0)
P = np.array([0.0, 0.0, 3.0])


def _other(x, y=0.0, z=3.0):
    return np.array([[x, y, z]])


def test_far_away_nothing_changes():
    # band = separation + |v| / gain = 1 + 1 = 2 m < 3 m: the command is left alone
    out = clamp_command([1.0, 0.0, 0.0, 0.0], 4.0, ENV, P, _other(3.0))
    assert out is not None and out.separation is None and out.velocity.tolist() == [1.0, 0.0, 0.0]


def test_closing_within_the_band_is_cut_to_what_the_distance_left_allows():
    # 1.5 m away: allowed closing = SEPARATION_GAIN * (1.5 - 1.0) = 0.5 m/s; commanded 1.0 m/s
    out = clamp_command([1.0, 0.0, 0.0, 0.0], 4.0, ENV, P, _other(1.5))
    assert out is not None and out.velocity == pytest.approx([SEPARATION_GAIN * 0.5, 0.0, 0.0])
    assert out.separation is not None and out.separation.other == 0
    assert out.separation.distance == pytest.approx(1.5) and out.separation.closing == pytest.approx(1.0)
    assert any("separation" in n for n in out.braked)


def test_sideways_and_away_are_free_even_within_the_separation():
    out = clamp_command([0.0, 1.0, 0.0, 0.0], 4.0, ENV, P, _other(1.5))  # closing speed 0
    assert out is not None and out.separation is None and out.velocity.tolist() == [0.0, 1.0, 0.0]
    out = clamp_command([-1.0, 0.0, 0.0, 0.0], 4.0, ENV, P, _other(0.8))  # moving away from one 0.8 m off
    assert out is not None and out.separation is None and out.velocity.tolist() == [-1.0, 0.0, 0.0]


def test_within_the_separation_no_closing_at_all():
    # 0.8 m away (inside 1.0): allowed closing 0; the diagonal command keeps only its sideways part
    out = clamp_command([0.6, 0.6, 0.0, 0.0], 4.0, ENV, P, _other(0.8))
    assert out is not None and out.velocity == pytest.approx([0.0, 0.6, 0.0]) and out.separation is not None


def test_three_d_distance_and_the_nearest_cut_is_reported():
    # one above (0.8 m up: 3-D distance 0.8), one 1.2 m east; climbing and flying east closes on both
    others = np.array([[0.0, 0.0, 3.8], [1.2, 0.0, 3.0]])
    out = clamp_command([1.0, 0.0, 0.5, 0.0], 4.0, ENV, P, others)
    assert out is not None and out.velocity[2] == pytest.approx(0.0)  # no climb toward the one above
    assert out.velocity[0] == pytest.approx(SEPARATION_GAIN * 0.2)  # 1.2 - 1.0 m left east
    assert out.separation is not None and out.separation.other == 0 and out.separation.distance == pytest.approx(0.8)


def test_breach_and_off():
    assert separation_breach(P, np.array([[0.5, 0.0, 3.5], [3.0, 0.0, 3.0]]), ENV) == (0, pytest.approx(0.5**0.5))
    assert separation_breach(P, _other(1.0), ENV) is None  # at the distance: not closer
    assert separation_breach(P, np.zeros((0, 3)), ENV) is None
    off = Envelope.of(LIMITS, SQUARE, margin=0.5, dt=0.05)
    assert off.separation == 0.0 and separation_breach(P, _other(0.1), off) is None
    out = clamp_command([1.0, 0.0, 0.0, 0.0], 4.0, off, P, _other(0.1))
    assert out is not None and out.separation is None and out.velocity.tolist() == [1.0, 0.0, 0.0]
    # non-finite positions of others are ignored, not a crash
    out = clamp_command([1.0, 0.0, 0.0, 0.0], 4.0, ENV, P, np.array([[np.nan, 0.0, 3.0]]))
    assert out is not None and out.separation is None


# --- the mission key ---------------------------------------------------------------------------------------
def _settings(tmp_path, vehicles: str = "", limits: str = ""):
    from pathlib import Path

    from gcs import load_mission
    from gcs.run.settings import run_settings

    text = (Path(__file__).resolve().parents[1] / "missions" / "paper.toml").read_text()
    if limits:
        text = text.replace("focal_max = 12.0", "focal_max = 12.0\n" + limits, 1)
    path = tmp_path / "m.toml"
    path.write_text(text + ("\n[vehicles]\n" + vehicles if vehicles else ""))
    return run_settings(load_mission(path))


def test_the_separation_key_defaults_on_and_is_checked(tmp_path):
    from gcs.mission import MissionError

    assert _settings(tmp_path).separation == 1.0  # on by default
    assert _settings(tmp_path, "separation = 0\n").separation == 0.0  # off when asked
    assert _settings(tmp_path, "separation = 2.5\n").separation == 2.5
    # the controllers' own barrier on at 0.6 m: the default follows it down; a larger value is refused
    assert _settings(tmp_path, limits="min_separation = 0.6").separation == 0.6
    with pytest.raises(MissionError, match=r"vehicles.separation.*limits.min_separation"):
        _settings(tmp_path, "separation = 0.8\n", limits="min_separation = 0.6")
    with pytest.raises(MissionError, match=r"vehicles.separation"):
        _settings(tmp_path, "separation = -1\n")
    with pytest.raises(MissionError, match=r"vehicles.separation"):
        _settings(tmp_path, "separation = \"far\"\n")
    # the paper's nearest agents start 3.80 m apart: a separation of 4 m is refused, naming them
    with pytest.raises(MissionError, match=r"agents \d and \d start 3.8 m apart"):
        _settings(tmp_path, "separation = 4.0\n")


def test_the_cut_names_the_other_by_its_index_among_all_others():
    # a row with a non-finite position before the near one: the index still points into `others` as given
    others = np.array([[np.nan, 0.0, 3.0], [9.0, 9.0, 3.0], [1.5, 0.0, 3.0]])
    out = clamp_command([1.0, 0.0, 0.0, 0.0], 4.0, ENV, P, others)
    assert out is not None and out.separation is not None and out.separation.other == 2
    assert separation_breach(P, np.array([[np.nan, 0.0, 3.0], [0.5, 0.0, 3.0]]), ENV) == (1, pytest.approx(0.5))
