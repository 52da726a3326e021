"""Registered env ids: each is a task family, a team size and the stage's parameters.

A registered id is a built-in scenario: later, scenario files (issue #5) build the same
``(SwarmEnv, EnvParams)`` pair from YAML.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from ..errors import UserError
from ..sim.environment import perfect_sensors
from .core import PHYSICS_BACKENDS, EnvParams, SwarmEnv
from .contest import Contest
from .escort import Escort
from .formation import Formation
from .hover import Hover
from .intercept import Intercept
from .patrol import Patrol
from .payload import Payload
from .search import Search
from .waypoint import Waypoint

# GPS, velocity, attitude, gyro and accelerometer noise of a small PX4 vehicle's estimator.
FIELD_SENSORS = dict(pos_std=0.3, vel_std=0.1, att_std=0.01, gyro_std=0.01, accel_std=0.05)


def _hover() -> tuple[SwarmEnv, EnvParams]:
    env = SwarmEnv(Hover(1), 1)
    return env, env.default_params(
        wind_max=8.0, gust_std=1.0, sensors=perfect_sensors(**FIELD_SENSORS), gyro_bias_walk=0.001, accel_bias_walk=0.01, randomization=1.0
    )


def _waypoint() -> tuple[SwarmEnv, EnvParams]:
    env = SwarmEnv(Waypoint(1), 1)
    return env, env.default_params(
        wind_max=4.0, gust_std=0.5, sensors=perfect_sensors(**FIELD_SENSORS, gps_denied=True), gyro_bias_walk=0.001, randomization=1.0
    )


def _formation() -> tuple[SwarmEnv, EnvParams]:
    env = SwarmEnv(Formation(2), 2)
    return env, env.default_params(wind_max=5.0, gust_std=0.5, sensors=perfect_sensors(**FIELD_SENSORS), comms_dropout=0.3, randomization=1.0)


def _search() -> tuple[SwarmEnv, EnvParams]:
    env = SwarmEnv(Search(4), 4, airframe="crazyflie")
    return env, env.default_params(wind_max=4.0, gust_std=0.5, sensors=perfect_sensors(**FIELD_SENSORS), comms_dropout=0.1, randomization=1.0)


def _patrol() -> tuple[SwarmEnv, EnvParams]:
    env = SwarmEnv(Patrol(4), 4)
    return env, env.default_params(wind_max=4.0, gust_std=0.5, sensors=perfect_sensors(**FIELD_SENSORS), comms_dropout=0.1, randomization=1.0)


def _escort() -> tuple[SwarmEnv, EnvParams]:
    env = SwarmEnv(Escort(4, n_threats=1, n_ieds=0), 4)
    return env, env.default_params(wind_max=4.0, gust_std=0.5, sensors=perfect_sensors(**FIELD_SENSORS), comms_dropout=0.1, randomization=1.0)


def _contest(n: int, bvr: bool) -> tuple[SwarmEnv, EnvParams]:
    env = SwarmEnv(Contest(n, n, bvr=bvr), n, n_adversaries=n)
    return env, env.default_params(wind_max=3.0, gust_std=0.5, sensors=perfect_sensors(**FIELD_SENSORS), comms_dropout=0.1, randomization=1.0)


def _selfplay() -> tuple[SwarmEnv, EnvParams]:
    return _contest(8, bvr=False)


def _bvr() -> tuple[SwarmEnv, EnvParams]:
    return _contest(16, bvr=True)


def _intercept() -> tuple[SwarmEnv, EnvParams]:
    env = SwarmEnv(Intercept(4, 2), 4, n_adversaries=2)
    return env, env.default_params(wind_max=4.0, gust_std=0.5, sensors=perfect_sensors(**FIELD_SENSORS), comms_dropout=0.1, randomization=1.0)


def _payload() -> tuple[SwarmEnv, EnvParams]:
    env = SwarmEnv(Payload(8, 4), 8, n_adversaries=4)
    return env, env.default_params(wind_max=4.0, gust_std=0.5, sensors=perfect_sensors(**FIELD_SENSORS), comms_dropout=0.1, randomization=1.0)


REGISTRY: dict[str, Callable[[], tuple[SwarmEnv, EnvParams]]] = {
    "hover-v0": _hover,
    "waypoint-v0": _waypoint,
    "formation-v0": _formation,
    "search-v0": _search,
    "patrol-v0": _patrol,
    "escort-v0": _escort,
    "selfplay-v0": _selfplay,
    "bvr-v0": _bvr,
    "intercept-v0": _intercept,
    "payload-v0": _payload,
}


def make(env_id: str, physics: str = "jax") -> tuple[SwarmEnv, EnvParams]:
    """The env and its stage parameters for a registered id, its physics on the ``physics``
    backend ("jax", "native" or "fused", ``SwarmEnv.physics``)."""
    if physics not in PHYSICS_BACKENDS:
        raise UserError(f"unknown physics backend {physics!r}", field="physics", fix=f"use one of {list(PHYSICS_BACKENDS)}")
    try:
        env, params = REGISTRY[env_id]()
    except KeyError:
        raise UserError(f"unknown env id {env_id!r}", field="env", fix=f"use one of {sorted(REGISTRY)}") from None
    return (env if physics == "jax" else dataclasses.replace(env, physics=physics)), params
