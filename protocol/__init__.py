"""What the supervisor (`gcs`) and the simulator (`agent_sim`) agree on: frames, MAVLink mapping, zenoh keys.

Public API (import from `protocol`):

- frames:   `enu_to_ned`, `ned_to_enu` (positions and velocities, shape (..., 3)), `yaw_enu_to_ned`,
            `yaw_ned_to_enu`
- geodesy:  `GeoOrigin`, `enu_to_geodetic`, `geodetic_to_enu`
- PX4:      `Px4Mode` (.custom_mode, .from_custom_mode), `encode_custom_mode`, `decode_custom_mode`
- MAVLink:  ids and ports (`AUTOPILOT_COMPID`, `CAMERA_COMPID`, `DEFAULT_BASE_PORT`, `DEFAULT_GCS_PORT`,
            `sysid_for_index`, `client_port`), `MavCmd`, `MavResult`, `TypeMask`, `TYPE_MASK_VELOCITY`
            (3527), `TYPE_MASK_VELOCITY_YAW` (2503), `velocity_setpoint`, `interval_us`
- camera:   `ZoomType`, `encode_zoom`, `decode_zoom`, `LensRange`, `sensor_size_mm`, `hfov_rad`, `vfov_rad`
- zenoh:    keys (`agent_state_key`, `camera_zoom_key`, `alive_key`, `camera_alive_key`, `id_from_key`),
            payloads (`AgentState`, `ZoomState`, `encode`, `decode_agent_state`, `decode_zoom_state`,
            `PayloadError`), the controllers' exchange (`AgentEdges`, `AgentCommand`, `encode_exchange`,
            `decode_agent_edges`, `decode_agent_command`, keys `agent_edges_key`, `agent_command_key`),
            config (`loopback_config`, `config_dict`, `endpoint`)
- sim control: `SimControlClient`, `SimControlError` (wire format in `protocol.simctl`)
"""

from .camera import LensRange, ZoomType, decode_zoom, encode_zoom, hfov_rad, sensor_size_mm, vfov_rad
from .exchange import (
    AgentCommand,
    AgentEdges,
    decode_agent_command,
    decode_agent_edges,
    encode_exchange,
)
from .frames import enu_to_ned, ned_to_enu, yaw_enu_to_ned, yaw_ned_to_enu
from .geodesy import GeoOrigin, enu_to_geodetic, geodetic_to_enu
from .mavlink import (
    AUTOPILOT_COMPID,
    CAMERA_COMPID,
    DEFAULT_BASE_PORT,
    DEFAULT_GCS_PORT,
    TYPE_MASK_VELOCITY,
    TYPE_MASK_VELOCITY_YAW,
    MavCmd,
    MavResult,
    TypeMask,
    client_port,
    interval_us,
    sysid_for_index,
    velocity_setpoint,
)
from .payloads import AgentState, PayloadError, ZoomState, decode_agent_state, decode_zoom_state, encode
from .px4 import Px4Mode, decode_custom_mode, encode_custom_mode
from .simctl import SimControlClient, SimControlError
from .zenoh_config import config_dict, endpoint, loopback_config
from .zenoh_keys import (
    agent_command_key,
    agent_edges_key,
    agent_state_key,
    alive_key,
    camera_alive_key,
    camera_zoom_key,
    id_from_key,
)

__all__ = [
    "AUTOPILOT_COMPID", "CAMERA_COMPID", "DEFAULT_BASE_PORT", "DEFAULT_GCS_PORT", "TYPE_MASK_VELOCITY",
    "TYPE_MASK_VELOCITY_YAW", "AgentCommand", "AgentEdges", "AgentState", "agent_command_key", "agent_edges_key",
    "decode_agent_command", "decode_agent_edges", "encode_exchange", "GeoOrigin", "LensRange", "MavCmd",
    "MavResult", "PayloadError",
    "Px4Mode", "SimControlClient", "SimControlError", "TypeMask", "ZoomState", "ZoomType", "agent_state_key",
    "alive_key", "camera_alive_key", "camera_zoom_key", "client_port", "config_dict", "decode_agent_state",
    "decode_custom_mode", "decode_zoom", "decode_zoom_state", "encode", "encode_custom_mode", "encode_zoom",
    "endpoint", "enu_to_geodetic", "enu_to_ned", "geodetic_to_enu", "hfov_rad", "id_from_key", "interval_us",
    "loopback_config", "ned_to_enu", "sensor_size_mm", "sysid_for_index", "velocity_setpoint", "vfov_rad",
    "yaw_enu_to_ned", "yaw_ned_to_enu",
]
