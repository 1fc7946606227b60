"""agent_sim flown by the real MAVSDK library (mavsdk 4.1.0, ctypes binding, no mavsdk_server), real time."""

from __future__ import annotations

import time

import numpy as np
import pytest

# mavsdk is a pinned dev dependency, imported plainly: a broken install fails these conformance tests (a
# collection error), it does not skip them.
from mavsdk import ComponentType, Configuration, Mavsdk
from mavsdk.plugins.action import Action
from mavsdk.plugins.camera import Camera
from mavsdk.plugins.offboard import Offboard, VelocityNedYaw
from mavsdk.plugins.telemetry import Telemetry

from tests.simtools.process import SimProcess


def _until(pred, timeout: float, what: str):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.mark.timeout(90)
def test_mavsdk_flies_and_zooms():
    with SimProcess(1, zenoh=False) as sim:
        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        sdk = Mavsdk(cfg)
        try:
            sdk.add_any_connection(f"udpin://127.0.0.1:{sim.base_port}")
            system = sdk.first_autopilot(10.0)
            assert system is not None, "MAVSDK found no autopilot"
            assert system.get_system_id() == 1
            tel, action = Telemetry(system), Action(system)
            offboard, camera = Offboard(system), Camera(system)
            _until(lambda: tel.health().is_armable and tel.health().is_home_position_ok, 15, "armable")
            h = tel.health()
            assert h.is_gyrometer_calibration_ok and h.is_local_position_ok and h.is_global_position_ok
            action.arm()
            _until(tel.armed, 3, "armed")
            action.takeoff()
            _until(lambda: tel.position_velocity_ned().position.down_m < -2.3, 10, "takeoff")
            # Velocity setpoint before start, as PX4 requires; MAVSDK keeps re-sending it at 20 Hz.
            vn, ve = 1.0, -0.5
            offboard.set_velocity_ned(VelocityNedYaw(vn, ve, 0.0, 0.0))
            offboard.start()
            time.sleep(1.5)  # first-order response settles
            samples = []
            for _ in range(40):
                pv = tel.position_velocity_ned()
                samples.append((pv.position.north_m, pv.position.east_m, pv.velocity.north_m_s, pv.velocity.east_m_s))
                time.sleep(0.05)
            s = np.array(samples)
            # The reported velocity is the commanded one, and the vehicle moves along it.
            assert np.median(s[:, 2]) == pytest.approx(vn, abs=0.1)
            assert np.median(s[:, 3]) == pytest.approx(ve, abs=0.1)
            moved = s[-1, :2] - s[0, :2]
            assert np.linalg.norm(moved) > 0.5, moved
            assert np.dot(moved, (vn, ve)) / (np.linalg.norm(moved) * np.hypot(vn, ve)) > 0.99, moved
            offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
            offboard.stop()
            action.land()
            _until(lambda: not tel.in_air(), 15, "landed")
            try:
                action.disarm()
            except Exception:
                pass  # PX4 may have auto-disarmed after COM_DISARM_LAND already
            _until(lambda: not tel.armed(), 5, "disarmed")
            # The camera (component 100) is found through CAMERA_INFORMATION and zooms.
            cams = _until(lambda: camera.camera_list().cameras, 15, "camera in camera_list")
            assert cams[0].component_id == 100
            assert cams[0].horizontal_sensor_size_mm == pytest.approx(6.4)  # default r = 4 mm, 4:3
            camera.zoom_range(100, 50.0)
            truth = _until(lambda: abs(sim.ctl.truth()["vehicles"][0]["focal_length"] - 22.0) < 1e-6, 10,
                           "zoom to 50 % of 4..40 mm")
            assert truth
        finally:
            sdk.destroy()
