"""Quadrotor dynamics: rotor forces and torques, drag, battery, motor lag, rigid-body
integration (semi-implicit Euler or RK4) and ground contact.

Newton-Euler in world NED / body FRD. Thrust is kf * omega^2 per rotor along body -z; yaw
reaction torque is km per newton of thrust, its sign set by the spin direction; drag is rotor
drag (proportional to the rotor-speed sum and the air-relative velocity, in the body frame) plus
quadratic parasitic drag; gravity is +z. Motors follow a first-order lag in rotor speed with
separate rise and fall time constants, discretised exactly.

These functions run inside the physics loop on the structure-of-arrays form (``Vec`` fields,
see ``math3d``), except the battery and voltage helpers, which are layout-agnostic.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from ..struct import pytree_dataclass, replace
from . import math3d as m3
from .airframe import GRAVITY, AirframeParams
from .math3d import Vec, where
from .state import DroneState, rotor_thrust


@pytree_dataclass
class Forces:
    rotor_thrust: Vec  # per rotor, N
    drag_world: Vec  # N, world frame
    force_world: Vec  # N, total including gravity
    torque_body: Vec  # N m, rotor torques (FRD)


def rotor_torques(af: AirframeParams, f: Vec) -> Vec:
    """r x F for thrusts along -z at (x, y), plus each rotor's reaction torque about z."""
    return Vec((-af.rotor_y * f).sum(), (af.rotor_x * f).sum(), (af.rotor_dir * f).sum() * af.km)


def forces(af: AirframeParams, air_density: jax.Array, s: DroneState, wind: Vec) -> Forces:
    f = rotor_thrust(af.kf, s.rotor_speed)
    thrust = f.sum()
    v_air_b = m3.rotate_inv(s.quat, s.vel - wind)
    speed_sum = s.rotor_speed.sum()
    drag_b = -(af.drag_rotor * speed_sum) * v_air_b - (0.5 * air_density) * af.drag_quadratic * v_air_b.map(jnp.abs) * v_air_b
    drag_w = m3.rotate(s.quat, drag_b)
    zero = jnp.zeros_like(thrust)
    thrust_w = m3.rotate(s.quat, Vec(zero, zero, -thrust))
    weight = Vec(zero, zero, af.mass * GRAVITY)
    return Forces(rotor_thrust=f, drag_world=drag_w, force_world=thrust_w + drag_w + weight, torque_body=rotor_torques(af, f))


def angular_acceleration(af: AirframeParams, omega: Vec, torque: Vec) -> Vec:
    """Euler's equations for a principal-axis body: I w' = tau - w x (I w)."""
    return (torque - m3.cross(omega, af.inertia * omega)) / af.inertia


def integrate_quat(q: Vec, omega: Vec, h: jax.Array, materialise: Callable = lambda v: v) -> Vec:
    """Body-rate exponential map: q <- q * exp(omega h / 2). ``materialise`` (the CPU stage
    barrier) keeps XLA from computing the rotation's quaternion, and the product it normalises,
    again for each of the four components that read them."""
    turn = materialise(m3.quat_from_rotation_vector(omega * h))
    return m3.quat_normalize(materialise(m3.quat_mul(q, turn)))


def integrate_euler(af: AirframeParams, s: DroneState, fr: Forces, h: jax.Array, materialise: Callable = lambda v: v) -> DroneState:
    """Semi-implicit (symplectic) Euler: velocities first, positions with the new velocities
    (``materialise``: see ``integrate_quat``)."""
    accel = fr.force_world * (1.0 / af.mass)
    ang_accel = angular_acceleration(af, s.omega, fr.torque_body)
    vel = s.vel + accel * h
    omega = s.omega + ang_accel * h
    return replace(
        s, pos=s.pos + vel * h, vel=vel, quat=integrate_quat(s.quat, omega, h, materialise), omega=omega, accel=accel, ang_accel=ang_accel
    )


def integrate_rk4(af: AirframeParams, s: DroneState, h: jax.Array, air_density: jax.Array, wind: Vec) -> DroneState:
    """Classical RK4 on (pos, vel, quat, omega) with rotor speeds held over the substep; drag is
    re-evaluated at every stage since it depends on velocity and attitude."""

    def deriv(x):
        pos, vel, quat, omega = x
        f = forces(af, air_density, replace(s, pos=pos, vel=vel, quat=quat, omega=omega), wind)
        zero = jnp.zeros_like(omega.x)
        qdot = 0.5 * m3.quat_mul(quat, Vec(zero, omega.x, omega.y, omega.z))
        return vel, f.force_world / af.mass, qdot, angular_acceleration(af, omega, f.torque_body)

    def axpy(x, k, a):
        return tuple(xi + ki * a for xi, ki in zip(x, k))

    x0 = (s.pos, s.vel, s.quat, s.omega)
    k1 = deriv(x0)
    k2 = deriv(axpy(x0, k1, 0.5 * h))
    k3 = deriv(axpy(x0, k2, 0.5 * h))
    k4 = deriv(axpy(x0, k3, h))
    pos, vel, quat, omega = (x + (a + 2 * b + 2 * c + d) * (h / 6.0) for x, a, b, c, d in zip(x0, k1, k2, k3, k4))
    return replace(
        s,
        pos=pos,
        vel=vel,
        quat=m3.quat_normalize(quat),
        omega=omega,
        accel=(vel - s.vel) / h,
        ang_accel=(omega - s.omega) / h,
    )


def ground_contact(af: AirframeParams, s: DroneState) -> DroneState:
    """Flat ground at z = 0 (NED, down positive). Never below it; an impact faster than the
    airframe's crash speed sets the sticky crash flag; resting on it stops motion."""
    below = s.pos.z >= 0.0
    impact = below & (s.vel.z > af.crash_speed)
    zero = jnp.zeros_like(s.vel.z)
    pos = Vec(s.pos.x, s.pos.y, jnp.minimum(s.pos.z, 0.0))
    vel = where(below, Vec(zero, zero, jnp.minimum(s.vel.z, 0.0)), s.vel)
    omega = where(below, Vec(zero, zero, zero), s.omega)
    return replace(s, pos=pos, vel=vel, omega=omega, crashed=s.crashed | impact)


def motor_step(rotor_speed: Vec, target: Vec, alpha_up: jax.Array, alpha_down: jax.Array) -> Vec:
    """Exact first-order lag over one substep; alpha = 1 - exp(-h / tau)."""
    return m3.zip_map(lambda w, t: w + (t - w) * jnp.where(t > w, alpha_up, alpha_down), rotor_speed, target)


def open_circuit_voltage(af: AirframeParams, soc: jax.Array) -> jax.Array:
    return af.cells * (af.cell_v_empty + (af.cell_v_full - af.cell_v_empty) * jnp.clip(soc, 0.0, 1.0))


def electrical_power(af: AirframeParams, f: Vec, inv_disc_speed: jax.Array) -> jax.Array:
    """Momentum-theory induced power of each rotor, T^1.5 / sqrt(2 rho A), over the propulsion
    efficiency, plus avionics. ``inv_disc_speed`` is 1 / sqrt(2 rho A)."""
    induced = f.map(lambda t: jnp.maximum(t, 0.0) * jnp.sqrt(jnp.maximum(t, 0.0))).sum()
    return induced * inv_disc_speed / af.efficiency + af.avionics_power


def battery_step(af: AirframeParams, soc: jax.Array, power: jax.Array, h: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Drain the pack; return (state of charge, loaded terminal voltage).

    The terminal voltage solves V = Voc - R P / V; with no real root the pack cannot deliver
    the power (brown-out) and the voltage collapses to Voc / 2, which flags it dead.
    """
    voc = open_circuit_voltage(af, soc)
    disc = voc**2 - 4.0 * af.internal_resistance * power
    voltage = 0.5 * (voc + jnp.sqrt(jnp.maximum(disc, 0.0)))
    current = power / jnp.maximum(voltage, 1e-3)
    soc = jnp.maximum(soc - voc * current * h / af.capacity_j, 0.0)
    return soc, voltage


def max_rotor_speed_available(af: AirframeParams, voltage: jax.Array) -> jax.Array:
    """Rotor speed scales with the motor's supply voltage (KV), so sag lowers maximum thrust."""
    return af.max_rotor_speed * jnp.clip(voltage / (af.cells * af.cell_v_full), 0.0, 1.0)
