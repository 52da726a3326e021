"""One vehicle's autopilot logic, as PX4 behaves towards an offboard client: arming, modes,
takeoff and land, the offboard setpoint stream with its proof-of-life rule and the
``COM_OF_LOSS_T`` failsafe, and the velocity command each mode flies.

No sockets and no clock here: every method takes the vehicle time ``now`` (seconds), the
messages are pymavlink objects already parsed, and the answers come back as values. The
endpoint owns the I/O; this owns the rules, so the tests can check the rules without a network.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..sim.controller import VELOCITY_BOUNDS
from . import px4
from .px4 import FlightMode, mavlink

LANDED_ALTITUDE_M = 0.15  # below this height above home, and slow, the vehicle is on the ground
LANDED_SPEED_MS = 0.3


@dataclasses.dataclass(frozen=True)
class Kinematics:
    """What the autopilot's estimator knows of one vehicle, in its world NED frame."""

    pos: np.ndarray  # (3,) m
    vel: np.ndarray  # (3,) m/s
    yaw: float  # rad


@dataclasses.dataclass(frozen=True)
class VelocitySetpoint:
    """An accepted SET_POSITION_TARGET_LOCAL_NED: world-frame velocity and what to do with yaw."""

    vel: np.ndarray  # (3,) m/s, world NED (a BODY_NED setpoint is rotated when it arrives)
    yaw_rate: float | None  # rad/s, or None when an absolute yaw (or nothing) is commanded
    yaw: float | None  # rad, or None


@dataclasses.dataclass(frozen=True)
class Ack:
    """A COMMAND_ACK for the client whose ids are (target_system, target_component)."""

    command: int
    result: int
    target_system: int
    target_component: int
    text: str = ""  # a STATUSTEXT sent with it (why a command was refused)


def parse_setpoint(frame: int, type_mask: int, vx: float, vy: float, vz: float, yaw: float, yaw_rate: float, current_yaw: float) -> VelocitySetpoint | None:
    """The velocity setpoint a SET_POSITION_TARGET_LOCAL_NED asks for, or None when the endpoint
    does not fly that kind (other frames, position or acceleration targets, non-finite values).

    BODY_NED velocities are in the heading-aligned frame (forward, right, down), as PX4 reads
    them: rotated by the current yaw only, not by roll and pitch."""
    if frame not in px4.SETPOINT_FRAMES or type_mask not in px4.VELOCITY_MASKS:
        return None
    values = np.array([vx, vy, vz], np.float64)
    if not np.all(np.isfinite(values)):
        return None
    if frame == px4.FRAME_BODY_NED:
        c, s = math.cos(current_yaw), math.sin(current_yaw)
        values = np.array([c * values[0] - s * values[1], s * values[0] + c * values[1], values[2]])
    if type_mask == px4.MASK_VELOCITY_YAW_RATE:
        if not math.isfinite(yaw_rate):
            return None
        return VelocitySetpoint(values, yaw_rate=float(yaw_rate), yaw=None)
    if type_mask == px4.MASK_VELOCITY_YAW:
        if not math.isfinite(yaw):
            return None
        return VelocitySetpoint(values, yaw_rate=None, yaw=float(yaw))
    return VelocitySetpoint(values, yaw_rate=0.0, yaw=None)


def wrap_angle(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def yaw_rate_for(sp: VelocitySetpoint, current_yaw: float, p: px4.Px4Params = px4.PX4_PARAMS) -> float:
    """The yaw rate that flies an absolute yaw setpoint: PX4's proportional yaw loop, limited."""
    if sp.yaw_rate is not None:
        return sp.yaw_rate
    rate = p.MC_YAW_P * wrap_angle(sp.yaw - current_yaw)
    return float(np.clip(rate, -p.MPC_YAWRAUTO_MAX, p.MPC_YAWRAUTO_MAX))


def land_speed(height: float, p: px4.Px4Params = px4.PX4_PARAMS) -> float:
    """PX4's landing descent rate at ``height`` m over home: fast high up, slow near the ground."""
    if height >= p.MPC_LAND_ALT1:
        return p.MPC_Z_V_AUTO_DN
    if height <= p.MPC_LAND_ALT2:
        return p.MPC_LAND_SPEED
    f = (height - p.MPC_LAND_ALT2) / (p.MPC_LAND_ALT1 - p.MPC_LAND_ALT2)
    return p.MPC_LAND_SPEED + f * (p.MPC_Z_V_AUTO_DN - p.MPC_LAND_SPEED)


def hold_velocity(target: np.ndarray, pos: np.ndarray, p: px4.Px4Params = px4.PX4_PARAMS, vz_limit: float | None = None) -> np.ndarray:
    """The velocity that brings ``pos`` to ``target``: PX4's position loop (P gains, limits)."""
    err = target - pos
    vxy = p.MPC_XY_P * err[:2]
    speed = float(np.linalg.norm(vxy))
    if speed > p.MPC_XY_VEL_MAX:
        vxy *= p.MPC_XY_VEL_MAX / speed
    limit = p.MPC_Z_VEL_MAX if vz_limit is None else vz_limit
    vz = float(np.clip(p.MPC_Z_P * err[2], -limit, limit))
    return np.array([vxy[0], vxy[1], vz])


@dataclasses.dataclass
class Vehicle:
    """The autopilot state of vehicle ``instance`` and the rules that change it."""

    instance: int
    home: np.ndarray  # (3,) world NED of the take-off point, on the ground
    home_alt_amsl: float = 0.0  # the home point's altitude AMSL, m: NAV_TAKEOFF's param7 is AMSL
    params: px4.Px4Params = px4.PX4_PARAMS
    armed: bool = False
    mode: FlightMode = FlightMode.HOLD
    landed: bool = True
    setpoint: VelocitySetpoint | None = None
    setpoint_times: tuple[float, float] = (-math.inf, -math.inf)  # the last two arrivals
    hold_target: np.ndarray | None = None  # where Hold (and Land's xy) keeps the vehicle
    takeoff_target: np.ndarray | None = None
    armed_at: float = -math.inf
    landed_since: float = 0.0
    took_off: bool = False
    failsafe_text: str = ""  # a STATUSTEXT to send once (the endpoint clears it)

    @property
    def sysid(self) -> int:
        return px4.system_id(self.instance)

    @property
    def custom_mode(self) -> int:
        return self.mode.custom_mode

    @property
    def landed_state(self) -> int:
        if self.landed:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if self.mode is FlightMode.TAKEOFF:
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        if self.mode is FlightMode.LAND:
            return mavlink.MAV_LANDED_STATE_LANDING
        return mavlink.MAV_LANDED_STATE_IN_AIR

    # -- the offboard stream ----------------------------------------------------------------

    def stream_live(self, now: float) -> bool:
        """Proof of life: a setpoint younger than one period of the 2 Hz minimum rate. (PX4
        counts offboard as available on a recent setpoint, which is how MAVSDK can start
        offboard right after its first one; a stream slower than 2 Hz fails this check
        between its setpoints.)"""
        return now - self.setpoint_times[1] < 1.0 / self.params.OFFBOARD_MIN_RATE_HZ

    def receive_setpoint(self, sp: VelocitySetpoint, now: float) -> None:
        self.setpoint = sp
        self.setpoint_times = (self.setpoint_times[1], now)

    # -- commands ---------------------------------------------------------------------------

    def command(self, msg, kin: Kinematics, now: float) -> Ack:
        """Carry out a COMMAND_LONG (or COMMAND_INT) and say how it went."""
        cmd = int(msg.command)
        reply = lambda result, text="": Ack(cmd, result, int(msg.get_srcSystem()), int(msg.get_srcComponent()), text)
        R = mavlink
        if cmd == px4.CMD_ARM_DISARM:
            return reply(*self._arm_disarm(msg.param1, msg.param2, now))
        if cmd == px4.CMD_DO_SET_MODE:
            return reply(*self._set_mode(msg.param1, msg.param2, msg.param3, kin, now))
        if cmd == px4.CMD_NAV_TAKEOFF:
            return reply(*self._takeoff(float(getattr(msg, "param7", getattr(msg, "z", math.nan))), kin))  # COMMAND_INT: z
        if cmd == px4.CMD_NAV_LAND:
            if not self.armed or self.landed:
                return reply(R.MAV_RESULT_TEMPORARILY_REJECTED, "Land rejected: not flying")
            self._enter(FlightMode.LAND, kin)
            return reply(R.MAV_RESULT_ACCEPTED)
        return reply(R.MAV_RESULT_UNSUPPORTED)

    def _arm_disarm(self, param1: float, param2: float, now: float) -> tuple[int, str]:
        R = mavlink
        if param1 == 1.0:
            if self.armed:
                return R.MAV_RESULT_ACCEPTED, ""
            if not self.landed:
                return R.MAV_RESULT_TEMPORARILY_REJECTED, "Arming denied: not landed"
            self.armed, self.armed_at, self.took_off = True, now, False
            return R.MAV_RESULT_ACCEPTED, ""
        if param1 == 0.0:
            if not self.armed:
                return R.MAV_RESULT_ACCEPTED, ""
            if not self.landed and param2 != px4.FORCE_DISARM:
                return R.MAV_RESULT_TEMPORARILY_REJECTED, "Disarming denied: not landed"
            self._disarm()
            return R.MAV_RESULT_ACCEPTED, ""
        return R.MAV_RESULT_DENIED, "Arming: param1 must be 0 or 1"

    def _set_mode(self, base: float, main: float, sub: float, kin: Kinematics, now: float) -> tuple[int, str]:
        R = mavlink
        if not all(math.isfinite(v) for v in (base, main, sub)) or not int(base) & R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return R.MAV_RESULT_UNSUPPORTED, "Mode change: only PX4 custom modes are supported"
        mode = px4.flight_mode_of(int(main), int(sub))
        if mode is None:
            return R.MAV_RESULT_UNSUPPORTED, f"Mode change: main {int(main)} sub {int(sub)} is not flown here"
        if mode is FlightMode.OFFBOARD and not self.stream_live(now):
            # PX4: "Switching to Offboard requires an active setpoint stream" (> 2 Hz).
            return R.MAV_RESULT_TEMPORARILY_REJECTED, "Offboard rejected: no setpoint stream"
        if mode is FlightMode.TAKEOFF:
            return self._takeoff(float("nan"), kin)
        if mode is FlightMode.LAND and (self.landed or not self.armed):
            return R.MAV_RESULT_TEMPORARILY_REJECTED, "Land rejected: not flying"
        self._enter(mode, kin)
        return R.MAV_RESULT_ACCEPTED, ""

    def _takeoff(self, altitude_amsl: float, kin: Kinematics) -> tuple[int, str]:
        """NAV_TAKEOFF: climb over the current point to param7 (an altitude AMSL, as in PX4)."""
        R = mavlink
        if not self.armed:
            return R.MAV_RESULT_TEMPORARILY_REJECTED, "Takeoff denied: disarmed"
        height = self.takeoff_height(altitude_amsl)
        target = np.array([kin.pos[0], kin.pos[1], self.home[2] - height])
        self.takeoff_target = target
        self._enter(FlightMode.TAKEOFF, kin)
        return R.MAV_RESULT_ACCEPTED, ""

    def takeoff_height(self, altitude_amsl: float) -> float:
        """Metres over home for a NAV_TAKEOFF altitude; NaN (or nonsense) means MIS_TAKEOFF_ALT."""
        if not math.isfinite(altitude_amsl):
            return self.params.MIS_TAKEOFF_ALT
        height = altitude_amsl - self.home_alt_amsl
        return height if 0.5 <= height <= 500.0 else self.params.MIS_TAKEOFF_ALT

    def _enter(self, mode: FlightMode, kin: Kinematics) -> None:
        if mode in (FlightMode.HOLD, FlightMode.LAND) or self.hold_target is None:
            self.hold_target = kin.pos.copy()
        self.mode = mode

    def _disarm(self) -> None:
        self.armed = False
        self.mode = FlightMode.HOLD
        self.setpoint = None

    # -- the autopilot's tick -----------------------------------------------------------------

    def update(self, kin: Kinematics, now: float) -> None:
        """Landing detection, the offboard-loss failsafe, takeoff completion and auto-disarm."""
        height = self.home[2] - kin.pos[2]
        on_ground = height < LANDED_ALTITUDE_M and float(np.linalg.norm(kin.vel)) < LANDED_SPEED_MS
        climbing = self.mode is FlightMode.TAKEOFF or (self.mode is FlightMode.OFFBOARD and self.setpoint is not None and self.setpoint.vel[2] < -0.1)
        if self.landed and not on_ground:
            self.landed = False
            self.took_off = True
        elif not self.landed and on_ground and not climbing:
            self.landed, self.landed_since = True, now
        if self.mode is FlightMode.OFFBOARD and now - self.setpoint_times[1] > self.params.COM_OF_LOSS_T:
            self._enter(FlightMode.HOLD, kin)
            self.failsafe_text = "Failsafe: offboard signal lost, holding"
        if self.mode is FlightMode.TAKEOFF and self.takeoff_target is not None and abs(kin.pos[2] - self.takeoff_target[2]) < 0.2:
            self.hold_target = self.takeoff_target.copy()
            self.mode = FlightMode.HOLD
        if self.armed and self.landed:
            # PX4 disarms a vehicle that has flown and sat on the ground for COM_DISARM_LAND, in any mode.
            if self.took_off and now - self.landed_since > self.params.COM_DISARM_LAND:
                self._disarm()
            elif not self.took_off and self.mode is not FlightMode.TAKEOFF and now - self.armed_at > self.params.COM_DISARM_PRFLT:
                self._disarm()

    def velocity_command(self, kin: Kinematics, now: float) -> np.ndarray:
        """(4,) the velocity setpoint (NED m/s, yaw rate rad/s) the controller flies this tick."""
        p = self.params
        if not self.armed:
            # Disarmed in the air (a forced disarm) it falls: the velocity-controlled simulator
            # comes closest to stopped motors with the fastest descent it is allowed.
            return np.zeros(4) if self.landed else np.array([0.0, 0.0, VELOCITY_BOUNDS[2], 0.0])
        if self.mode is FlightMode.OFFBOARD and self.setpoint is not None:
            vel = self.setpoint.vel
            cmd = np.array([vel[0], vel[1], vel[2], yaw_rate_for(self.setpoint, kin.yaw, p)])
        elif self.mode is FlightMode.TAKEOFF and self.takeoff_target is not None:
            cmd = np.r_[hold_velocity(self.takeoff_target, kin.pos, p, vz_limit=p.MPC_TKO_SPEED), 0.0]
        elif self.mode is FlightMode.LAND:
            target = self.hold_target if self.hold_target is not None else kin.pos
            cmd = np.r_[hold_velocity(target, kin.pos, p)[:2], land_speed(self.home[2] - kin.pos[2], p), 0.0]
        elif self.landed:
            cmd = np.array([0.0, 0.0, p.MPC_LAND_SPEED, 0.0])  # idle on the ground: press down
        else:
            target = self.hold_target if self.hold_target is not None else kin.pos
            cmd = np.r_[hold_velocity(target, kin.pos, p), 0.0]
        return np.clip(cmd, -np.asarray(VELOCITY_BOUNDS), np.asarray(VELOCITY_BOUNDS))

    def held_still(self) -> bool:
        """Whether the simulator should hold this vehicle still with its rotors stopped: on the
        ground, and disarmed or idling (the ground and the landing gear would hold it)."""
        if not self.landed:
            return False
        if not self.armed:
            return True
        climbing = self.mode is FlightMode.TAKEOFF or (self.mode is FlightMode.OFFBOARD and self.setpoint is not None and self.setpoint.vel[2] < -0.1)
        return not climbing
