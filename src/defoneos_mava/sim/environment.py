"""Disturbances as traced parameters: wind (mean plus Ornstein-Uhlenbeck gusts), IMU bias
random walk, GPS spoofing drift, air density; and the sensor noise and GPS denial that turn
true state into measurements. All per world, passed as data so changing them never recompiles.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..struct import pytree_dataclass, replace
from . import math3d as m3
from .math3d import Vec
from .state import DroneState

# Vertical gusts are weaker than horizontal ones near the ground.
GUST_AXIS_SCALE = (1.0, 1.0, 0.5)


@pytree_dataclass
class EnvironmentParams:
    wind_mean: jax.Array  # (3,) world NED, m/s (the air's velocity)
    gust_std: jax.Array  # () m/s, stationary standard deviation of each horizontal gust axis
    gust_tau: jax.Array  # () s, gust correlation time
    air_density: jax.Array  # () kg/m^3
    gyro_bias_walk: jax.Array  # () rad/s per sqrt(s)
    accel_bias_walk: jax.Array  # () m/s^2 per sqrt(s)
    gps_spoof_rate: jax.Array  # (3,) m/s: how fast the spoofed offset grows


@pytree_dataclass
class SensorParams:
    pos_std: jax.Array  # () m
    vel_std: jax.Array  # () m/s
    att_std: jax.Array  # () rad
    gyro_std: jax.Array  # () rad/s
    accel_std: jax.Array  # () m/s^2
    gps_denied: jax.Array  # () bool: no position fix at all


def calm_environment(**overrides) -> EnvironmentParams:
    values = dict(
        wind_mean=jnp.zeros(3, jnp.float32),
        gust_std=jnp.float32(0.0),
        gust_tau=jnp.float32(2.0),
        air_density=jnp.float32(1.225),
        gyro_bias_walk=jnp.float32(0.0),
        accel_bias_walk=jnp.float32(0.0),
        gps_spoof_rate=jnp.zeros(3, jnp.float32),
    )
    values.update({k: jnp.asarray(v, jnp.float32) for k, v in overrides.items()})
    return EnvironmentParams(**values)


def perfect_sensors(**overrides) -> SensorParams:
    values = dict(
        pos_std=jnp.float32(0.0),
        vel_std=jnp.float32(0.0),
        att_std=jnp.float32(0.0),
        gyro_std=jnp.float32(0.0),
        accel_std=jnp.float32(0.0),
        gps_denied=jnp.asarray(False),
    )
    values.update({k: jnp.asarray(v) for k, v in overrides.items()})
    return SensorParams(**values)


@pytree_dataclass
class DisturbanceNoise:
    """One tick's standard normal draws for the slow processes, each shaped like the gust."""

    gust: jax.Array
    gyro: jax.Array
    accel: jax.Array


def disturbance_noise(key: jax.Array, shape: tuple[int, ...]) -> DisturbanceNoise:
    k_gust, k_gyro, k_acc = jax.random.split(key, 3)
    return DisturbanceNoise(*(jax.random.normal(k, shape) for k in (k_gust, k_gyro, k_acc)))


def apply_disturbances(env: EnvironmentParams, s: DroneState, noise: DisturbanceNoise, dt: jax.Array) -> DroneState:
    """One control tick of the slow processes from its draws (exact OU discretisation for
    gusts). Fields are arrays with a trailing axis, or ``Vec``s (the native kernel)."""
    decay = jnp.exp(-dt / env.gust_tau)
    axis_scale = Vec(*GUST_AXIS_SCALE) if isinstance(s.gust, Vec) else jnp.asarray(GUST_AXIS_SCALE)
    spread = env.gust_std * jnp.sqrt(1.0 - decay**2) * axis_scale
    gust = s.gust * decay + spread * noise.gust
    sq = jnp.sqrt(dt)
    gyro_bias = s.gyro_bias + env.gyro_bias_walk * sq * noise.gyro
    accel_bias = s.accel_bias + env.accel_bias_walk * sq * noise.accel
    gps_spoof = s.gps_spoof + env.gps_spoof_rate * dt
    return replace(s, gust=gust, gyro_bias=gyro_bias, accel_bias=accel_bias, gps_spoof=gps_spoof)


def advance_disturbances(env: EnvironmentParams, s: DroneState, key: jax.Array, dt: jax.Array) -> DroneState:
    """One control tick of the slow processes."""
    return apply_disturbances(env, s, disturbance_noise(key, s.gust.shape), dt)


def wind_at(env: EnvironmentParams, s: DroneState) -> jax.Array:
    """(D, 3) air velocity at each drone, world NED."""
    return env.wind_mean + s.gust


@pytree_dataclass
class Measurement:
    pos: jax.Array  # (D, 3) GPS position (spoofed, noisy), zero when denied
    pos_valid: jax.Array  # (D,) bool
    vel: jax.Array  # (D, 3) world NED
    quat: jax.Array  # (D, 4) attitude estimate
    gyro: jax.Array  # (D, 3) body rates + bias + noise
    accel: jax.Array  # (D, 3) specific force in the body frame + bias + noise
    voltage: jax.Array  # (D,)
    soc: jax.Array  # (D,)


def sense(sp: SensorParams, s: DroneState, key: jax.Array, gravity: float = 9.80665) -> Measurement:
    """What the drone's own sensors report about ``s`` (array layout, once per tick)."""
    kp, kv, ka, kg, kacc = jax.random.split(key, 5)
    shape = s.pos.shape
    valid = jnp.broadcast_to(~sp.gps_denied, shape[:-1])
    pos = s.pos + s.gps_spoof + sp.pos_std * jax.random.normal(kp, shape)
    pos = jnp.where(valid[..., None], pos, 0.0)
    vel = s.vel + sp.vel_std * jax.random.normal(kv, shape)
    q = Vec.of(s.quat)
    tilt = Vec.of(sp.att_std * jax.random.normal(ka, shape))
    quat = m3.quat_normalize(m3.quat_mul(q, m3.quat_from_rotation_vector(tilt))).stack()
    gyro = s.omega + s.gyro_bias + sp.gyro_std * jax.random.normal(kg, shape)
    specific_force = m3.rotate_inv(q, Vec.of(s.accel - jnp.asarray([0.0, 0.0, gravity]))).stack()
    accel = specific_force + s.accel_bias + sp.accel_std * jax.random.normal(kacc, shape)
    # Materialised once: left to itself XLA fuses the noise (threefry and its inverse error
    # function) into every consumer of a measured value and draws it again there (each quaternion
    # component, the observation's concatenation): on a GPU the largest kernels of an env step.
    return jax.lax.optimization_barrier(Measurement(pos=pos, pos_valid=valid, vel=vel, quat=quat, gyro=gyro, accel=accel, voltage=s.voltage, soc=s.soc))
