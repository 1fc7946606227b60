"""protocol: frames, geodesy, PX4 modes, type masks, zoom encoding, both ways."""

import math

import numpy as np
import pytest

import protocol as p
from protocol.px4 import Px4Mode


def test_enu_to_ned_known_vectors():
    # 1 m east, 2 m north, 3 m up -> north 2, east 1, down -3.
    assert p.enu_to_ned([1.0, 2.0, 3.0]).tolist() == [2.0, 1.0, -3.0]
    assert p.ned_to_enu([2.0, 1.0, -3.0]).tolist() == [1.0, 2.0, 3.0]


def test_frames_round_trip_vectorised():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(5, 7, 3))
    ned = p.enu_to_ned(v)
    assert ned.shape == v.shape
    np.testing.assert_array_equal(ned[..., 0], v[..., 1])
    np.testing.assert_array_equal(ned[..., 2], -v[..., 2])
    np.testing.assert_array_equal(p.ned_to_enu(ned), v)


def test_frames_reject_wrong_shape():
    with pytest.raises(ValueError, match="shape"):
        p.enu_to_ned([1.0, 2.0])


def test_yaw_conversion():
    # Facing north: ENU heading pi/2, NED yaw 0. Facing east: ENU 0, NED pi/2.
    assert abs(float(p.yaw_enu_to_ned(math.pi / 2))) < 1e-12
    assert float(p.yaw_enu_to_ned(0.0)) == pytest.approx(math.pi / 2)
    yaws = np.linspace(-3, 3, 13)
    np.testing.assert_allclose(p.yaw_ned_to_enu(p.yaw_enu_to_ned(yaws)), yaws, atol=1e-12)


def test_geodesy_round_trip_and_scale():
    o = p.GeoOrigin(47.0, 8.0, 500.0)
    enu = np.array([[0.0, 0.0, 0.0], [1000.0, -2000.0, 30.0]])
    lla = p.enu_to_geodetic(enu, o)
    # 1 degree of latitude is R*pi/180 = 111194.9 m, so -2000 m north is -0.017986 deg.
    assert lla[1, 0] == pytest.approx(47.0 - 2000.0 / (6371000.0 * math.pi / 180.0), abs=1e-9)
    assert lla[1, 2] == 530.0
    np.testing.assert_allclose(p.geodetic_to_enu(lla, o), enu, atol=1e-6)
    with pytest.raises(ValueError, match="lat_deg"):
        p.GeoOrigin(95.0, 0.0, 0.0)


@pytest.mark.parametrize("mode,main,sub", [(Px4Mode.OFFBOARD, 6, 0), (Px4Mode.AUTO_TAKEOFF, 4, 2),
                                           (Px4Mode.AUTO_LOITER, 4, 3), (Px4Mode.AUTO_LAND, 4, 6),
                                           (Px4Mode.POSCTL, 3, 0)])
def test_px4_custom_mode_both_ways(mode, main, sub):
    cm = (main << 16) | (sub << 24)
    assert mode.custom_mode == cm
    assert p.encode_custom_mode(main, sub) == cm
    assert p.decode_custom_mode(cm) == (main, sub)
    assert Px4Mode.from_custom_mode(cm) is mode


def test_px4_known_numbers_and_unknown_mode():
    assert Px4Mode.OFFBOARD.custom_mode == 393216  # 6 << 16
    assert Px4Mode.AUTO_LOITER.custom_mode == 50593792  # 4 << 16 | 3 << 24
    assert Px4Mode.AUTO_LOITER.label == "AUTO.LOITER"
    with pytest.raises(ValueError):
        Px4Mode.from_custom_mode(7 << 16)
    with pytest.raises(ValueError):
        p.encode_custom_mode(256, 0)


def test_type_masks():
    assert p.TYPE_MASK_VELOCITY == 3527 and p.TYPE_MASK_VELOCITY_YAW == 2503
    m = p.TypeMask(p.TYPE_MASK_VELOCITY)
    assert p.TypeMask.VX_IGNORE not in m and p.TypeMask.X_IGNORE in m and p.TypeMask.YAW_IGNORE in m
    assert p.TypeMask.YAW_IGNORE not in p.TypeMask(p.TYPE_MASK_VELOCITY_YAW)


def test_velocity_setpoint_converts_to_ned():
    sp = p.velocity_setpoint([1.0, 2.0, 0.5], yaw_enu=0.0)
    assert (sp.vx, sp.vy, sp.vz) == (2.0, 1.0, -0.5)
    assert sp.type_mask == 2503 and sp.coordinate_frame == 1
    assert sp.yaw == pytest.approx(math.pi / 2)
    assert p.velocity_setpoint([0, 0, 0]).type_mask == 3527
    with pytest.raises(ValueError):
        p.velocity_setpoint([math.nan, 0, 0])
    for bad in ([0, math.inf, 0], [0, 0, -math.inf], [1.0, 2.0], [[1.0, 2.0, 3.0]]):
        with pytest.raises(ValueError):
            p.velocity_setpoint(bad)
    # The setpoint's NED velocity is enu_to_ned's, bit for bit (signed zeros too), for any finite vector.
    rng = np.random.default_rng(5)
    for v in [*rng.normal(size=(200, 3)) * 10.0 ** rng.integers(-8, 3, size=(200, 1)), [0.0, -0.0, 0.0],
              [-0.0, 0.0, -0.0]]:
        sp = p.velocity_setpoint(v)
        want = p.enu_to_ned(np.asarray(v, dtype=float))
        assert np.array_equal(np.signbit([sp.vx, sp.vy, sp.vz]), np.signbit(want))
        assert (sp.vx, sp.vy, sp.vz) == tuple(want.tolist())
        assert all(type(x) is float for x in (sp.vx, sp.vy, sp.vz))
    assert p.interval_us(50) == 20000 and p.interval_us(0) == -1


def test_zoom_encoding_both_ways():
    cases = [(p.ZoomType.FOCAL_LENGTH, 8.5), (p.ZoomType.RANGE, 40.0), (p.ZoomType.CONTINUOUS, -1.0)]
    for kind, value in cases:
        p1, p2 = p.encode_zoom(kind, value)
        assert p.decode_zoom(p1, p2) == (kind, value)
    assert p.encode_zoom(p.ZoomType.FOCAL_LENGTH, 8.5) == (3.0, 8.5)
    for bad in [(3.0, math.nan), (9.0, 1.0), (2.0, 120.0), (1.0, 0.5), (3.0, -2.0)]:
        with pytest.raises(ValueError):
            p.decode_zoom(*bad)


def test_lens_and_fov():
    lens = p.LensRange(4.0, 12.0)
    assert lens.to_percent(8.0) == 50.0 and lens.from_percent(25.0) == 6.0
    assert lens.from_percent(lens.to_percent(10.0)) == pytest.approx(10.0)
    w, h = p.sensor_size_mm(5.0)
    assert (w, h) == (8.0, 6.0) and math.hypot(w, h) == 10.0  # diagonal = 2r, 4:3
    # w = 8 mm at f = 4 mm: hfov = 2 atan(1) = 90 degrees.
    assert math.degrees(p.hfov_rad(8.0, 4.0)) == pytest.approx(90.0)
    with pytest.raises(ValueError):
        p.LensRange(12.0, 4.0)
