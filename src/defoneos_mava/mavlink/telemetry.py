"""The messages a PX4 vehicle streams, built from one simulated drone's state: pure functions
from a ``Snapshot`` (and the autopilot's ``Vehicle``) to pymavlink message objects.

Units follow the MAVLink definitions: lat/lon in degE7, altitudes in mm, GLOBAL_POSITION_INT
speeds in cm/s, angles in rad (ATTITUDE) or cdeg (headings). LOCAL_POSITION_NED is relative to
the vehicle's own home, as PX4's EKF origin is (each PX4 SITL instance has its own local frame,
so multi-vehicle clients should use GLOBAL_POSITION_INT for relative geometry).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..sim.geo import GeoOrigin
from . import px4
from .px4 import mavlink
from .vehicle import Vehicle

# Columns of the (N, SNAPSHOT_WIDTH) array the simulation loop fetches each tick.
POS, VEL, QUAT, OMEGA, ACCEL, VOLTAGE, SOC = slice(0, 3), slice(3, 6), slice(6, 10), slice(10, 13), slice(13, 16), 16, 17
SNAPSHOT_WIDTH = 18

UINT16_MAX = 0xFFFF
INT16_MAX = 0x7FFF
FLIGHT_SW_VERSION = (1 << 24) | (14 << 16) | (0 << 8) | 255  # reads as PX4 v1.14.0 (release)
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)


@dataclasses.dataclass(frozen=True)
class Snapshot:
    """One drone's state at vehicle time ``now`` (s), world NED about the endpoint's origin."""

    now: float
    pos: np.ndarray
    vel: np.ndarray
    quat: np.ndarray  # (w, x, y, z) body FRD -> world NED
    omega: np.ndarray  # body rates, rad/s
    accel: np.ndarray
    voltage: float
    soc: float

    @classmethod
    def from_row(cls, now: float, row: np.ndarray) -> "Snapshot":
        return cls(now, row[POS], row[VEL], row[QUAT], row[OMEGA], row[ACCEL], float(row[VOLTAGE]), float(row[SOC]))

    @property
    def time_boot_ms(self) -> int:
        return int(self.now * 1000) & 0xFFFFFFFF

    @property
    def time_usec(self) -> int:
        return int(self.now * 1e6)


def euler_from_quat(q: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) rad, ZYX, of a (w, x, y, z) quaternion."""
    w, x, y, z = (float(v) for v in q)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def geodetic(origin: GeoOrigin, pos: np.ndarray) -> tuple[int, int, int]:
    """(lat degE7, lon degE7, alt mm) of a world NED point (alt: the origin's alt minus down)."""
    lat, lon, alt = origin.to_geodetic(float(pos[0]), float(pos[1]), float(pos[2]))
    return int(round(float(lat) * 1e7)), int(round(float(lon) * 1e7)), int(round(float(alt) * 1000))


def _cm(v: float) -> int:
    return int(max(-32767, min(32767, round(v * 100))))


def _cdeg(yaw: float) -> int:
    return int(round(math.degrees(yaw) % 360.0 * 100)) % 36000


def heartbeat(v: Vehicle):
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, px4.base_mode(v.armed), v.custom_mode,
        mavlink.MAV_STATE_ACTIVE if v.armed else mavlink.MAV_STATE_STANDBY, 3,
    )


def attitude(s: Snapshot):
    roll, pitch, yaw = euler_from_quat(s.quat)
    return mavlink.MAVLink_attitude_message(s.time_boot_ms, roll, pitch, yaw, *(float(x) for x in s.omega))


def attitude_quaternion(s: Snapshot):
    return mavlink.MAVLink_attitude_quaternion_message(s.time_boot_ms, *(float(x) for x in s.quat), *(float(x) for x in s.omega), [0.0, 0.0, 0.0, 0.0])


def local_position_ned(s: Snapshot, v: Vehicle):
    rel = s.pos - v.home
    return mavlink.MAVLink_local_position_ned_message(s.time_boot_ms, *(float(x) for x in rel), *(float(x) for x in s.vel))


def global_position_int(s: Snapshot, v: Vehicle, origin: GeoOrigin):
    lat, lon, alt = geodetic(origin, s.pos)
    relative_alt = int(round((v.home[2] - s.pos[2]) * 1000))
    yaw = euler_from_quat(s.quat)[2]
    return mavlink.MAVLink_global_position_int_message(s.time_boot_ms, lat, lon, alt, relative_alt, _cm(s.vel[0]), _cm(s.vel[1]), _cm(s.vel[2]), _cdeg(yaw))


def battery_percent(s: Snapshot) -> int:
    return int(max(0, min(100, round(s.soc * 100))))


def sys_status(s: Snapshot):
    h = px4.HEALTHY_SENSORS
    return mavlink.MAVLink_sys_status_message(h, h, h, 200, int(s.voltage * 1000) & 0xFFFF, -1, battery_percent(s), 0, 0, 0, 0, 0, 0, 0, 0, 0)


def extended_sys_state(v: Vehicle):
    return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_MC, v.landed_state)


def gps_raw_int(s: Snapshot, origin: GeoOrigin):
    lat, lon, alt = geodetic(origin, s.pos)
    speed = float(np.hypot(s.vel[0], s.vel[1]))
    cog = _cdeg(math.atan2(s.vel[1], s.vel[0])) if speed > 0.2 else UINT16_MAX
    return mavlink.MAVLink_gps_raw_int_message(s.time_usec, mavlink.GPS_FIX_TYPE_3D_FIX, lat, lon, alt, 80, 120, int(speed * 100), cog, 12, alt, 500, 800, 100, 0, 0)


def battery_status(s: Snapshot):
    voltages = [int(s.voltage * 1000) & 0xFFFF] + [UINT16_MAX] * 9
    return mavlink.MAVLink_battery_status_message(
        0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, INT16_MAX, voltages, -1, -1, -1, battery_percent(s), 0, mavlink.MAV_BATTERY_CHARGE_STATE_OK, [0, 0, 0, 0], 0, 0,
    )


def home_position(s: Snapshot, v: Vehicle, origin: GeoOrigin):
    lat, lon, alt = geodetic(origin, v.home)
    return mavlink.MAVLink_home_position_message(lat, lon, alt, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, s.time_usec)


def autopilot_version(v: Vehicle):
    return mavlink.MAVLink_autopilot_version_message(
        CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x5EED0000 + v.sysid, [0] * 18,
    )


def message_for(name: str, s: Snapshot, v: Vehicle, origin: GeoOrigin):
    """The streamed message called ``name`` (a key of ``px4.TELEMETRY_RATES_HZ``) for now."""
    builders = {
        "HEARTBEAT": lambda: heartbeat(v),
        "ATTITUDE": lambda: attitude(s),
        "ATTITUDE_QUATERNION": lambda: attitude_quaternion(s),
        "LOCAL_POSITION_NED": lambda: local_position_ned(s, v),
        "GLOBAL_POSITION_INT": lambda: global_position_int(s, v, origin),
        "SYS_STATUS": lambda: sys_status(s),
        "EXTENDED_SYS_STATE": lambda: extended_sys_state(v),
        "GPS_RAW_INT": lambda: gps_raw_int(s, origin),
        "BATTERY_STATUS": lambda: battery_status(s),
        "HOME_POSITION": lambda: home_position(s, v, origin),
        "AUTOPILOT_VERSION": lambda: autopilot_version(v),
    }
    return builders[name]()


# Message ids a client may ask for by REQUEST_MESSAGE or SET_MESSAGE_INTERVAL.
MESSAGE_IDS: dict[int, str] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: "HEARTBEAT",
    mavlink.MAVLINK_MSG_ID_ATTITUDE: "ATTITUDE",
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: "ATTITUDE_QUATERNION",
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "LOCAL_POSITION_NED",
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: "GLOBAL_POSITION_INT",
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: "SYS_STATUS",
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: "EXTENDED_SYS_STATE",
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: "GPS_RAW_INT",
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: "BATTERY_STATUS",
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: "HOME_POSITION",
    mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: "AUTOPILOT_VERSION",
}
