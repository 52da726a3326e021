"""The simulator state: one pytree per world with a leading ``(drones,)`` axis on every leaf.

Batches of worlds come from ``jax.vmap`` over this, never from Python loops.
"""

from __future__ import annotations

from typing import ClassVar

import jax
import jax.numpy as jnp

from ..struct import pytree_dataclass


@pytree_dataclass
class ControllerState:
    vel_int: jax.Array  # (D, 3) velocity-loop integrator, m/s^2
    rate_int: jax.Array  # (D, 3) rate-loop integrator, normalised torque

    VECTOR_FIELDS: ClassVar[tuple[str, ...]] = ("vel_int", "rate_int")


@pytree_dataclass
class DroneState:
    pos: jax.Array  # (D, 3) world NED, m
    vel: jax.Array  # (D, 3) world NED, m/s
    quat: jax.Array  # (D, 4) body FRD -> world NED, (w, x, y, z)
    omega: jax.Array  # (D, 3) body rates FRD, rad/s
    accel: jax.Array  # (D, 3) world linear acceleration over the last substep, m/s^2
    ang_accel: jax.Array  # (D, 3) body angular acceleration over the last substep, rad/s^2
    rotor_speed: jax.Array  # (D, 4) rad/s; rotor thrust is kf * rotor_speed^2
    soc: jax.Array  # (D,) battery state of charge, 0..1
    voltage: jax.Array  # (D,) battery terminal voltage under load, V
    gyro_bias: jax.Array  # (D, 3) rad/s, random walk
    accel_bias: jax.Array  # (D, 3) m/s^2, random walk
    gust: jax.Array  # (D, 3) gust wind on top of the mean wind, world NED, m/s
    gps_spoof: jax.Array  # (D, 3) spoofing offset added to reported position, m
    crashed: jax.Array  # (D,) bool: impact, collision; sticky
    ctrl: ControllerState

    VECTOR_FIELDS: ClassVar[tuple[str, ...]] = (
        "pos", "vel", "quat", "omega", "accel", "ang_accel", "rotor_speed",
        "gyro_bias", "accel_bias", "gust", "gps_spoof",
    )


def rotor_thrust(kf, rotor_speed):
    """Thrust of each rotor, N: kf * omega^2 (arrays (D, 4) with kf (D, 1), or a Vec)."""
    return rotor_speed * rotor_speed * kf


def battery_dead(soc: jax.Array, voltage: jax.Array, cells: jax.Array, cell_v_cutoff: jax.Array) -> jax.Array:
    return (soc <= 0.0) | (voltage <= cells * cell_v_cutoff)


def zeros_state(n_drones: int) -> DroneState:
    z3 = jnp.zeros((n_drones, 3), jnp.float32)
    return DroneState(
        pos=z3,
        vel=z3,
        quat=jnp.tile(jnp.array([1.0, 0.0, 0.0, 0.0], jnp.float32), (n_drones, 1)),
        omega=z3,
        accel=z3,
        ang_accel=z3,
        rotor_speed=jnp.zeros((n_drones, 4), jnp.float32),
        soc=jnp.ones((n_drones,), jnp.float32),
        voltage=jnp.zeros((n_drones,), jnp.float32),
        gyro_bias=z3,
        accel_bias=z3,
        gust=z3,
        gps_spoof=z3,
        crashed=jnp.zeros((n_drones,), bool),
        ctrl=ControllerState(vel_int=z3, rate_int=z3),
    )
