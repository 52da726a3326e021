"""PX4's side of the MAVLink protocol as plain data: ids, ports, custom modes, parameters and
the setpoint type masks (DESIGN §8). Both the endpoint and the adapter read these, so the two
cannot drift apart; nothing here touches a socket.

Imports the MAVLink 2 ``common`` dialect from pymavlink once, for its ids and encoders.
"""

from __future__ import annotations

import dataclasses
import enum
import math

from pymavlink.dialects.v20 import common as mavlink

# -- ids and ports (PX4 SITL multi-vehicle convention) -------------------------------------

AUTOPILOT_COMPONENT = 1  # MAV_COMP_ID_AUTOPILOT1: MAVSDK only listens to heartbeats from it
VEHICLE_PORT_BASE = 14580  # vehicle i binds 14580 + i
OFFBOARD_PORT_BASE = 14540  # ... and sends to the offboard API on 14540 + i


def system_id(instance: int) -> int:
    return instance + 1


# -- PX4 custom modes: custom_mode = main << 16 | sub << 24 ----------------------------------


class MainMode(enum.IntEnum):
    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7


class AutoSubMode(enum.IntEnum):
    READY = 1
    TAKEOFF = 2
    LOITER = 3  # "Hold"
    MISSION = 4
    RTL = 5
    LAND = 6


class FlightMode(enum.Enum):
    """The modes the endpoint flies, each with its PX4 (main, sub) pair."""

    HOLD = (MainMode.AUTO, AutoSubMode.LOITER)
    TAKEOFF = (MainMode.AUTO, AutoSubMode.TAKEOFF)
    LAND = (MainMode.AUTO, AutoSubMode.LAND)
    OFFBOARD = (MainMode.OFFBOARD, 0)

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return encode_custom_mode(int(main), int(sub))


def encode_custom_mode(main: int, sub: int = 0) -> int:
    return (main & 0xFF) << 16 | (sub & 0xFF) << 24


def decode_custom_mode(custom_mode: int) -> tuple[int, int]:
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def flight_mode_of(main: int, sub: int) -> FlightMode | None:
    """The endpoint's mode for a PX4 (main, sub) pair asked for by DO_SET_MODE, or None when it
    does not fly that mode. AUTO without a sub mode means Hold, as in PX4's mode tables."""
    if main == MainMode.OFFBOARD:
        return FlightMode.OFFBOARD
    if main == MainMode.AUTO:
        return {0: FlightMode.HOLD, AutoSubMode.LOITER: FlightMode.HOLD, AutoSubMode.TAKEOFF: FlightMode.TAKEOFF, AutoSubMode.LAND: FlightMode.LAND}.get(sub)
    return None


def base_mode(armed: bool) -> int:
    flags = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    return flags | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)


# -- parameters (PX4 names and defaults) ------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Px4Params:
    COM_OF_LOSS_T: float = 1.0  # s without setpoints in offboard before the failsafe
    OFFBOARD_MIN_RATE_HZ: float = 2.0  # a stream slower than this is not proof of life
    MIS_TAKEOFF_ALT: float = 2.5  # m, when NAV_TAKEOFF gives no altitude
    MPC_TKO_SPEED: float = 1.5  # m/s climb in takeoff
    MPC_LAND_SPEED: float = 0.7  # m/s descent in land, below MPC_LAND_ALT2
    MPC_Z_V_AUTO_DN: float = 1.5  # m/s descent in land, above MPC_LAND_ALT1
    MPC_LAND_ALT1: float = 10.0  # m: between ALT1 and ALT2 the descent slows linearly
    MPC_LAND_ALT2: float = 5.0
    MPC_XY_P: float = 0.95  # position gain of Hold, 1/s
    MPC_Z_P: float = 1.0
    MPC_XY_VEL_MAX: float = 12.0  # m/s, Hold's horizontal speed limit
    MPC_Z_VEL_MAX: float = 3.0
    MC_YAW_P: float = 2.8  # 1/s, yaw setpoint -> yaw rate
    MPC_YAWRAUTO_MAX: float = math.radians(45.0)  # rad/s
    COM_DISARM_LAND: float = 2.0  # s on the ground after landing before disarming
    COM_DISARM_PRFLT: float = 10.0  # s armed on the ground without taking off before disarming


PX4_PARAMS = Px4Params()

# Force-disarm magic number in ARM_DISARM param2 (PX4 and ArduPilot agree).
FORCE_DISARM = 21196.0

# -- SET_POSITION_TARGET_LOCAL_NED --------------------------------------------------------

FRAME_LOCAL_NED = mavlink.MAV_FRAME_LOCAL_NED  # 1
FRAME_BODY_NED = mavlink.MAV_FRAME_BODY_NED  # 8
SETPOINT_FRAMES = (FRAME_LOCAL_NED, FRAME_BODY_NED)

IGNORE_POSITION = 0x007
IGNORE_VELOCITY = 0x038
IGNORE_ACCELERATION = 0x1C0
IGNORE_YAW = 0x400
IGNORE_YAW_RATE = 0x800
MASK_VELOCITY_YAW_RATE = 0x5C7  # velocity, yaw rate (the policy's action)
MASK_VELOCITY_YAW = 0x9C7  # velocity, absolute yaw
MASK_VELOCITY = 0xDC7  # velocity only: heading held
VELOCITY_MASKS = (MASK_VELOCITY_YAW_RATE, MASK_VELOCITY_YAW, MASK_VELOCITY)

# -- SYS_STATUS sensor bits that MAVSDK's health checks read ----------------------------------

S = mavlink
HEALTHY_SENSORS = (
    S.MAV_SYS_STATUS_SENSOR_3D_GYRO | S.MAV_SYS_STATUS_SENSOR_3D_ACCEL | S.MAV_SYS_STATUS_SENSOR_3D_MAG
    | S.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | S.MAV_SYS_STATUS_SENSOR_GPS
    | S.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | S.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | S.MAV_SYS_STATUS_SENSOR_YAW_POSITION | S.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | S.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | S.MAV_SYS_STATUS_AHRS | S.MAV_SYS_STATUS_SENSOR_BATTERY | S.MAV_SYS_STATUS_PREARM_CHECK
)
del S

# -- telemetry rates (Hz of vehicle time), close to PX4's "onboard" MAVLink mode ----------------

TELEMETRY_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "ATTITUDE": 50.0,
    "ATTITUDE_QUATERNION": 50.0,
    "LOCAL_POSITION_NED": 30.0,
    "GLOBAL_POSITION_INT": 50.0,
    "SYS_STATUS": 5.0,
    "EXTENDED_SYS_STATE": 5.0,
    "GPS_RAW_INT": 5.0,
    "BATTERY_STATUS": 0.5,
    "HOME_POSITION": 0.5,
}

# Commands the endpoint answers; everything else gets MAV_RESULT_UNSUPPORTED.
CMD_ARM_DISARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM  # 400
CMD_DO_SET_MODE = mavlink.MAV_CMD_DO_SET_MODE  # 176
CMD_NAV_TAKEOFF = mavlink.MAV_CMD_NAV_TAKEOFF  # 22
CMD_NAV_LAND = mavlink.MAV_CMD_NAV_LAND  # 21
CMD_REQUEST_MESSAGE = mavlink.MAV_CMD_REQUEST_MESSAGE  # 512
CMD_SET_MESSAGE_INTERVAL = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL  # 511
CMD_REQUEST_AUTOPILOT_CAPABILITIES = mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES  # 520
CMD_GET_HOME_POSITION = mavlink.MAV_CMD_GET_HOME_POSITION  # 410
