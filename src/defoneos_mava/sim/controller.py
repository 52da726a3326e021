"""A PX4-style multicopter controller cascade, with PX4's parameter names and default gains.

velocity setpoint -> velocity PID (mc_pos_control) -> acceleration -> thrust vector and
attitude setpoint -> attitude P with reduced-attitude yaw weighting (mc_att_control) ->
body-rate PID (mc_rate_control) -> control allocation with PX4's saturation priorities
(thrust is only ever reduced, roll/pitch next, yaw last).

The whole cascade runs every physics substep with the policy's setpoint held over the tick,
and reads the true state (a converged estimator); sensor noise reaches only observations.
Torques are normalised: 1 means the largest torque the airframe's rotors can make about that
axis, so PX4's normalised rate gains carry their meaning from airframe to airframe.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import ClassVar

import jax
import jax.numpy as jnp

from ..struct import pytree_dataclass
from . import math3d as m3
from . import trig
from .math3d import Vec, where, zip_map

G = 9.80665  # PX4 CONSTANTS_ONE_G

# PX4 parameter defaults (v1.14/1.15 multicopter). Angles in degrees and rates in deg/s, as
# PX4 stores them; ``controller_params`` converts. MPC_THR_HOVER = 0 means "use the airframe's
# true hover thrust" (PX4's hover-thrust estimator, converged).
PX4_DEFAULTS: dict[str, float] = {
    "MPC_XY_VEL_P_ACC": 1.8,
    "MPC_XY_VEL_I_ACC": 0.4,
    "MPC_XY_VEL_D_ACC": 0.2,
    "MPC_Z_VEL_P_ACC": 4.0,
    "MPC_Z_VEL_I_ACC": 2.0,
    "MPC_Z_VEL_D_ACC": 0.0,
    "MPC_TILTMAX_AIR": 45.0,
    "MPC_THR_MIN": 0.12,
    "MPC_THR_MAX": 1.0,
    "MPC_THR_XY_MARG": 0.3,
    "MPC_THR_HOVER": 0.0,
    "MC_ROLL_P": 6.5,
    "MC_PITCH_P": 6.5,
    "MC_YAW_P": 2.8,
    "MC_YAW_WEIGHT": 0.4,
    "MC_ROLLRATE_MAX": 220.0,
    "MC_PITCHRATE_MAX": 220.0,
    "MC_YAWRATE_MAX": 200.0,
    "MC_ROLLRATE_P": 0.15,
    "MC_ROLLRATE_I": 0.2,
    "MC_ROLLRATE_D": 0.003,
    "MC_ROLLRATE_FF": 0.0,
    "MC_ROLLRATE_K": 1.0,
    "MC_RR_INT_LIM": 0.3,
    "MC_PITCHRATE_P": 0.15,
    "MC_PITCHRATE_I": 0.2,
    "MC_PITCHRATE_D": 0.003,
    "MC_PITCHRATE_FF": 0.0,
    "MC_PITCHRATE_K": 1.0,
    "MC_PR_INT_LIM": 0.3,
    "MC_YAWRATE_P": 0.2,
    "MC_YAWRATE_I": 0.1,
    "MC_YAWRATE_D": 0.0,
    "MC_YAWRATE_FF": 0.0,
    "MC_YAWRATE_K": 1.0,
    "MC_YR_INT_LIM": 0.3,
}

# The offboard velocity action's bounds (vx, vy, vz in m/s NED, yaw rate in rad/s).
VELOCITY_BOUNDS = (15.0, 15.0, 10.0, 1.5)


@pytree_dataclass
class ControllerParams:
    """Per-drone (D,) gains in SI units (radians), derived from PX4 parameters."""

    vel_p: jax.Array  # (D, 3)
    vel_i: jax.Array  # (D, 3)
    vel_d: jax.Array  # (D, 3)
    cos_tilt_max: jax.Array  # (D,) cos(MPC_TILTMAX_AIR)
    sin_tilt_max: jax.Array
    thr_min: jax.Array
    thr_max: jax.Array
    thr_xy_margin: jax.Array
    thr_hover: jax.Array  # (D,) <= 0 means derive from the airframe
    att_p: jax.Array  # (D, 3)
    yaw_weight: jax.Array
    rate_max: jax.Array  # (D, 3) rad/s
    rate_p: jax.Array  # (D, 3), already multiplied by the K gain
    rate_i: jax.Array
    rate_d: jax.Array
    rate_ff: jax.Array
    rate_int_lim: jax.Array  # (D, 3)

    VECTOR_FIELDS: ClassVar[tuple[str, ...]] = (
        "vel_p", "vel_i", "vel_d", "att_p", "rate_max", "rate_p", "rate_i", "rate_d", "rate_ff", "rate_int_lim",
    )


def controller_params(overrides_per_drone: list[dict[str, float]]) -> ControllerParams:
    """Build gains for each drone from PX4 defaults plus that drone's overrides."""
    rows = [{**PX4_DEFAULTS, **o} for o in overrides_per_drone]

    def col(*names: str) -> jax.Array:
        vals = [[r[n] for n in names] for r in rows]
        arr = jnp.asarray(vals, jnp.float32)
        return arr[:, 0] if len(names) == 1 else arr

    deg = math.pi / 180.0
    k = col("MC_ROLLRATE_K", "MC_PITCHRATE_K", "MC_YAWRATE_K")
    return ControllerParams(
        vel_p=col("MPC_XY_VEL_P_ACC", "MPC_XY_VEL_P_ACC", "MPC_Z_VEL_P_ACC"),
        vel_i=col("MPC_XY_VEL_I_ACC", "MPC_XY_VEL_I_ACC", "MPC_Z_VEL_I_ACC"),
        vel_d=col("MPC_XY_VEL_D_ACC", "MPC_XY_VEL_D_ACC", "MPC_Z_VEL_D_ACC"),
        cos_tilt_max=jnp.cos(col("MPC_TILTMAX_AIR") * deg),
        sin_tilt_max=jnp.sin(col("MPC_TILTMAX_AIR") * deg),
        thr_min=col("MPC_THR_MIN"),
        thr_max=col("MPC_THR_MAX"),
        thr_xy_margin=col("MPC_THR_XY_MARG"),
        thr_hover=col("MPC_THR_HOVER"),
        att_p=col("MC_ROLL_P", "MC_PITCH_P", "MC_YAW_P"),
        yaw_weight=col("MC_YAW_WEIGHT"),
        rate_max=col("MC_ROLLRATE_MAX", "MC_PITCHRATE_MAX", "MC_YAWRATE_MAX") * deg,
        rate_p=k * col("MC_ROLLRATE_P", "MC_PITCHRATE_P", "MC_YAWRATE_P"),
        rate_i=k * col("MC_ROLLRATE_I", "MC_PITCHRATE_I", "MC_YAWRATE_I"),
        rate_d=k * col("MC_ROLLRATE_D", "MC_PITCHRATE_D", "MC_YAWRATE_D"),
        rate_ff=col("MC_ROLLRATE_FF", "MC_PITCHRATE_FF", "MC_YAWRATE_FF"),
        rate_int_lim=col("MC_RR_INT_LIM", "MC_PR_INT_LIM", "MC_YR_INT_LIM"),
    )


def hover_thrust(cp: ControllerParams, mass: jax.Array, max_total_thrust: jax.Array) -> jax.Array:
    """Normalised collective thrust that holds the drone's weight (MPC_THR_HOVER)."""
    true_hover = mass * G / max_total_thrust
    return jnp.where(cp.thr_hover > 0, cp.thr_hover, true_hover)


def limit_tilt(body_unit: Vec, cos_max: jax.Array, sin_max: jax.Array) -> Vec:
    """ControlMath::limitTilt about the world z axis. Within the limit the vector is unchanged;
    beyond it, it is laid on the cone at the limit angle (no trigonometry per call)."""
    c = body_unit.z
    zero = jnp.zeros_like(c)
    rej = Vec(body_unit.x, body_unit.y, zero)
    rej_n = rej.norm()
    degenerate = rej_n < 1e-9
    rej = where(degenerate, Vec(jnp.ones_like(c), zero, zero), rej * (1.0 / jnp.where(degenerate, 1.0, rej_n)))
    on_cone = Vec(sin_max * rej.x, sin_max * rej.y, cos_max + zero)
    return where(c >= cos_max, body_unit, on_cone)


def velocity_control(
    cp: ControllerParams,
    vel_sp: Vec,
    vel: Vec,
    accel: Vec,
    vel_int: Vec,
    thr_hover: jax.Array,
    airborne: jax.Array,
    h: jax.Array,
) -> tuple[Vec, Vec]:
    """PX4 PositionControl::_velocityControl + _accelerationControl.

    Returns the normalised thrust vector in NED (pointing up, so z < 0) and the new integrator.
    """
    vel_err = vel_sp - vel
    acc_sp = vel_err * cp.vel_p + vel_int - accel * cp.vel_d

    # _accelerationControl: tilt from the horizontal demand, collective from the vertical.
    body_z = m3.normalize(Vec(-acc_sp.x, -acc_sp.y, jnp.full_like(acc_sp.x, G)))
    body_z = limit_tilt(body_z, cp.cos_tilt_max, cp.sin_tilt_max)
    collective = acc_sp.z * (thr_hover * (1.0 / G)) - thr_hover
    collective = jnp.minimum(collective / body_z.z, -cp.thr_min)
    thr_sp = body_z * collective

    # Anti-windup in z when the thrust is at a limit and the error pushes further into it.
    stuck = ((thr_sp.z >= -cp.thr_min) & (vel_err.z >= 0)) | ((thr_sp.z <= -cp.thr_max) & (vel_err.z <= 0))
    err_z = jnp.where(stuck, 0.0, vel_err.z)

    # Vertical first, keeping a horizontal margin.
    txy_norm = jnp.sqrt(thr_sp.x**2 + thr_sp.y**2)
    thr_max2 = cp.thr_max**2
    margin = jnp.minimum(txy_norm, cp.thr_xy_margin)
    tz = jnp.maximum(thr_sp.z, -jnp.sqrt(thr_max2 - margin**2))
    txy_max = jnp.sqrt(jnp.maximum(thr_max2 - tz**2, 0.0))
    scale = jnp.where(txy_norm > txy_max, txy_max / jnp.maximum(txy_norm, 1e-9), 1.0)
    thr_sp = Vec(thr_sp.x * scale, thr_sp.y * scale, tz)

    # Tracking anti-reset-windup in xy (Rundqwist 1990), as PX4 does.
    to_acc = G / thr_hover
    prod_x, prod_y = thr_sp.x * to_acc, thr_sp.y * to_acc
    saturated = acc_sp.x**2 + acc_sp.y**2 > prod_x**2 + prod_y**2
    lim_x = jnp.where(saturated, prod_x, acc_sp.x)
    lim_y = jnp.where(saturated, prod_y, acc_sp.y)
    arw_gain = 2.0 / cp.vel_p.x
    err = Vec(vel_err.x - arw_gain * (acc_sp.x - lim_x), vel_err.y - arw_gain * (acc_sp.y - lim_y), err_z)
    vel_int = where(airborne, vel_int + err * cp.vel_i * h, vel_int)
    return thr_sp, vel_int


def thrust_to_attitude(thr_sp: Vec, cos_yaw: jax.Array, sin_yaw: jax.Array) -> Vec:
    """ControlMath::bodyzToAttitude: the attitude setpoint for a thrust vector and heading."""
    zero = jnp.zeros_like(cos_yaw)
    one = jnp.ones_like(cos_yaw)
    bz = -thr_sp
    bz = m3.normalize(where(bz.dot(bz) < 1e-12, Vec(zero, zero, one), bz))
    y_c = Vec(-sin_yaw, cos_yaw, zero)
    bx = m3.cross(y_c, bz)
    bx = where(bz.z < 0, -bx, bx)
    bx = m3.normalize(where(jnp.abs(bz.z) < 1e-6, Vec(zero, zero, one), bx))
    by = m3.cross(bz, bx)
    return m3.quat_from_dcm_columns(bx, by, bz)


def attitude_control(cp: ControllerParams, q: Vec, q_sp: Vec, yawspeed_ff: jax.Array, materialise: Callable = lambda v: v) -> Vec:
    """PX4 AttitudeControl::update: body-rate setpoint from the attitude error, tilt first and
    yaw weighted by MC_YAW_WEIGHT. ``materialise`` (the simulator's stage barrier on the CPU)
    keeps XLA from computing the yaw part, and the setpoint built from it, again in each of the
    components that read them."""
    qd_red = m3.quat_between(m3.body_z(q), m3.body_z(q_sp))
    degenerate = (jnp.abs(qd_red[1]) > 1 - 1e-5) | (jnp.abs(qd_red[2]) > 1 - 1e-5)
    qd_red = where(degenerate, q_sp, m3.quat_mul(qd_red, q))
    # q_mix is a pure rotation about z (both share the thrust axis); take MC_YAW_WEIGHT of it.
    # PX4 writes cos(k acos w) and sin(k asin z); with w >= 0 both angles are the half angle
    # atan2(z, w) (acos drops its sign, which cos ignores), and one atan2 costs half the two.
    q_mix = m3.quat_canonical(m3.quat_mul(m3.quat_conj(qd_red), q_sp))
    half = trig.atan2(q_mix[3], q_mix[0])
    zero = jnp.zeros_like(half)
    sin_part, cos_part = trig.sincos(cp.yaw_weight * half)
    yaw_part = materialise(Vec(cos_part, zero, zero, sin_part))
    qd = materialise(m3.quat_mul(qd_red, yaw_part))
    qe = m3.quat_canonical(m3.quat_mul(m3.quat_conj(q), qd))
    rate_sp = 2.0 * m3.quat_imag(qe) * cp.att_p
    # Yaw-rate feed-forward, expressed in the body frame.
    rate_sp = rate_sp + m3.rotate_inv(q, Vec(zero, zero, jnp.ones_like(half))) * yawspeed_ff
    return m3.clip(rate_sp, -cp.rate_max, cp.rate_max)


def rate_control(
    cp: ControllerParams,
    rate_sp: Vec,
    omega: Vec,
    ang_accel: Vec,
    rate_int: Vec,
    airborne: jax.Array,
    h: jax.Array,
) -> tuple[Vec, Vec]:
    """PX4 RateControl::update: normalised torque and the new integrator."""
    err = rate_sp - omega
    torque = cp.rate_p * err + rate_int - cp.rate_d * ang_accel + cp.rate_ff * rate_sp
    # PX4 lowers the I gain as the error grows, so large manoeuvres do not wind it up.
    i_factor = err.map(lambda e: jnp.maximum(0.0, 1.0 - (e * (1.0 / math.radians(400.0))) ** 2))
    new_int = m3.clip(rate_int + i_factor * cp.rate_i * err * h, -cp.rate_int_lim, cp.rate_int_lim)
    return m3.clip(torque, -1.0, 1.0), where(airborne, new_int, rate_int)


def allocate(mixer: Vec, torque_scale: Vec, f_max: jax.Array, collective: jax.Array, torque: Vec, materialise: Callable = lambda v: v) -> Vec:
    """Rotor thrusts (a Vec over rotors, N) from normalised collective thrust and torque, with
    PX4's airmode-off priorities: reduce thrust (never raise it), then roll/pitch, then yaw.

    ``mixer[j]`` is column j of the inverse allocation (rotor thrust per unit of wrench j).
    ``materialise`` (the CPU stage barrier) keeps XLA from computing the thrust-limited rotor
    thrusts and the yaw scale, which every rotor reads, again for each rotor.
    """
    tau = torque * torque_scale
    c = (mixer[0] * (collective * 4.0 * f_max)).sum() * 0.25
    rp = mixer[1] * tau.x + mixer[2] * tau.y
    yaw = mixer[3] * tau.z

    rp_hi, rp_lo = rp.max(), rp.min()
    c = jnp.maximum(jnp.minimum(c, f_max - rp_hi), 0.0)
    k_hi = jnp.where(rp_hi > 0, (f_max - c) / jnp.maximum(rp_hi, 1e-12), 1.0)
    k_lo = jnp.where(rp_lo < 0, c / jnp.maximum(-rp_lo, 1e-12), 1.0)
    u, yaw = materialise((rp * jnp.clip(jnp.minimum(k_hi, k_lo), 0.0, 1.0) + c, yaw))

    # How much of its yaw share each rotor can take: up to full thrust or down to none (one
    # divide per rotor, not one per side).
    room = zip_map(
        lambda ui, yi: jnp.where(yi > 0, f_max - ui, jnp.where(yi < 0, ui, jnp.inf)) / jnp.maximum(jnp.abs(yi), 1e-12),
        u,
        yaw,
    )
    s = materialise(jnp.clip(room.min(), 0.0, 1.0))
    return m3.clip(u + yaw * s, 0.0, f_max)

