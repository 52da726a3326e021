"""A scenario file becomes the same ``(SwarmEnv, EnvParams)`` pair a registered id gives: the
family at the scenario's team sizes and airframes, its environment as ``EnvParams`` (wind,
sensors, comms, airspace, fixed spawns), its reward weights over the registry, and the
family's own parameters from ``task.params`` and the red behaviour.

Geodetic coordinates become local NED about ``origin`` (sim.geo, WGS-84); an altitude is metres
above the origin's ground, so NED down is ``-alt_m``.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from ..envs import shield as safety
from ..envs import signals as common
from ..envs.contest import Contest
from ..envs.core import TICK_S, EnvParams, SwarmEnv
from ..envs.escort import Escort
from ..envs.formation import Formation
from ..envs.hover import Hover
from ..envs.intercept import Intercept
from ..envs.patrol import Patrol
from ..envs.payload import Payload
from ..envs.registry import FIELD_SENSORS
from ..envs.reward_binding import program_for
from ..envs.search import Search
from ..envs.waypoint import Waypoint
from ..errors import UserError
from ..sim import geo
from ..sim.environment import perfect_sensors
from ..struct import replace
from .schema import GeoPoint, LoadedScenario, Scenario, load_scenario, parse_composition  # noqa: F401 (load_scenario: re-exported)

# Red behaviours as the families' own parameters (docs/scenarios.md).
BEHAVIOUR_PARAMS: dict[str, dict[str, float]] = {
    "script_waypoint": {"weave_amp": 0.0},  # straight for the site at its speed
    "evasive": {"weave_amp": 0.6, "weave_period": 6.0},  # heading weaves +-0.6 rad
    "swarm_rush": {"weave_amp": 0.0, "hostile_speed": 14.0, "hostile_alt_min": 15.0, "hostile_alt_max": 25.0},
    "interceptor": {},
    "ground_threat": {},
    "self_play": {},
}


def to_ned(points: list[GeoPoint] | list[Any], origin: GeoPoint) -> np.ndarray:
    """(P, 3) NED metres of geodetic points about the origin (altitudes above its ground)."""
    if not points:
        return np.zeros((0, 3), np.float32)
    lat = np.array([p.lat for p in points]); lon = np.array([p.lon for p in points])
    alt = np.array([getattr(p, "alt_m", 0.0) for p in points])
    n, e, _ = geo.geodetic_to_ned(lat, lon, np.full_like(lat, origin.alt_m), origin.lat, origin.lon, origin.alt_m)
    return np.stack([np.asarray(n), np.asarray(e), -alt], -1).astype(np.float32)


def formation_points(spawn: Any, count: int, origin: GeoPoint) -> np.ndarray:
    """NED points of a generated formation (line abreast, wedge, grid or ring) about its centre."""
    centre = to_ned([spawn.centre], origin)[0]
    s, k = spawn.spacing_m, np.arange(count)
    if spawn.formation == "line":
        local = np.stack([np.zeros(count), (k - (count - 1) / 2) * s], -1)
    elif spawn.formation == "wedge":
        side = np.where(k % 2 == 1, 1.0, -1.0) * ((k + 1) // 2)
        local = np.stack([-np.abs(side) * s, side * s], -1)
    elif spawn.formation == "grid":
        cols = int(math.ceil(math.sqrt(count)))
        local = np.stack([-(k // cols) * s, (k % cols - (cols - 1) / 2) * s], -1)
    else:
        radius = s * count / (2 * math.pi) if count > 1 else 0.0
        angle = 2 * math.pi * k / max(count, 1)
        local = np.stack([radius * np.cos(angle), radius * np.sin(angle)], -1)
    h = math.radians(spawn.heading_deg)
    rot = np.array([[math.cos(h), -math.sin(h)], [math.sin(h), math.cos(h)]])
    ne = local @ rot.T + centre[:2]
    return np.concatenate([ne, np.full((count, 1), centre[2])], -1).astype(np.float32)


def spawn_points(force: Any, origin: GeoPoint) -> np.ndarray | None:
    if force is None or force.spawn is None or force.count == 0:
        return None
    if isinstance(force.spawn, list):
        return to_ned(force.spawn, origin)
    return formation_points(force.spawn, force.count, origin)


def _task(s: Scenario) -> Any:
    n = s.blue_force.count
    m = s.red_force.count if s.red_force else 0
    family = s.task.family
    if family == "hover":
        return Hover(n)
    if family == "waypoint":
        return Waypoint(n)
    if family == "formation":
        return Formation(n)
    if family == "search":
        return Search(n)
    if family == "patrol":
        return Patrol(n)
    if family == "escort":
        parts = parse_composition(s.red_force.composition) if s.red_force else []
        return Escort(n, n_threats=sum(c for c, k in parts if k == "rpg_team"), n_ieds=sum(c for c, k in parts if k == "ied"))
    if family == "intercept":
        return Intercept(n, m, n_zones=max(1, len(s.environment.civilian_zones)))
    if family == "payload":
        return Payload(n, m)
    return Contest(n, m, bvr=s.task.bvr)


def _set_fields(obj: Any, values: dict[str, Any], file: Path, field: str, lines: dict | None = None) -> Any:
    known = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    lines = lines or {}
    for name, value in values.items():
        line = lines.get(name)
        if name not in known:
            raise UserError(f"unknown parameter {name!r} of this family", file=file, line=line, field=f"{field}.{name}", fix=f"use some of {sorted(known)}")
        try:
            new = jnp.asarray(np.asarray(value), known[name].dtype)
        except (TypeError, ValueError):
            raise UserError(f"{name} must be a number or a list of numbers (got {value!r})", file=file, line=line, field=f"{field}.{name}") from None
        if new.shape != known[name].shape:
            raise UserError(f"{name} must have shape {list(known[name].shape)} (got {list(new.shape)})", file=file, line=line, field=f"{field}.{name}")
        obj = replace(obj, **{name: new})
    return obj


def _airspace(s: Scenario) -> common.Airspace:
    space = common.open_airspace()
    env = s.environment
    if env.notam_ceiling_m is not None:
        space = replace(space, ceiling_m=jnp.float32(env.notam_ceiling_m))
    if env.geofence:
        ne = to_ned(env.geofence, s.origin)[:, :2]
        verts = np.zeros((common.GEOFENCE_VERTICES, 2), np.float32); verts[: len(ne)] = ne
        space = replace(space, geofence=jnp.asarray(verts), geofence_valid=jnp.arange(common.GEOFENCE_VERTICES) < len(ne))
    if env.no_fly_zones:
        ne = to_ned(env.no_fly_zones, s.origin)[:, :2]
        zones = np.zeros((common.NO_FLY_ZONES, 3), np.float32)
        zones[: len(ne), :2] = ne
        zones[: len(ne), 2] = [z.radius_m for z in env.no_fly_zones]
        space = replace(space, no_fly=jnp.asarray(zones))
    return space


def shield_params(s: Scenario) -> safety.ShieldParams:
    """The scenario's ``safety`` section as the env's ShieldParams."""
    c = s.safety
    return safety.default_shield(
        enabled=c.enabled, min_separation=c.min_separation_m, margin=c.margin_m, max_decel=c.max_decel_ms2,
        response_s=c.response_s, velocity_feedback=c.velocity_feedback, civilian_keep_out=c.civilian_keep_out, fallback_hover=c.fallback == "hover",
    )


def _family_params(s: Scenario, task_params: Any, file: Path, lines: dict | None = None) -> Any:
    """The family's own parameters: what the environment and red behaviour imply, then the
    operator's ``task.params`` on top."""
    implied: dict[str, Any] = {}
    env = s.environment
    if s.red_force is not None:
        implied.update(BEHAVIOUR_PARAMS[s.red_force.behavior])
        implied.update(s.red_force.params)
    if s.task.family == "intercept" and env.civilian_zones:
        ne = to_ned(env.civilian_zones, s.origin)[:, :2]
        zones = np.concatenate([ne, np.array([[z.radius_m] for z in env.civilian_zones], np.float32)], -1)
        implied.update(fixed_zones=zones, zones_fixed=True)
    if s.task.family == "payload":
        if not env.ew_jamming:
            implied.update(jam_radius_min=0.0, jam_radius_max=0.0)
        if not env.gps_spoofing:
            implied.update(spoof_radius_min=0.0, spoof_radius_max=0.0)
    lines = lines or {}
    where = {k: lines.get(("task", "params", k)) for k in s.task.params}
    if s.red_force is not None:  # red_force.params feed the same family parameters
        where.update({k: lines.get(("red_force", "params", k)) for k in s.red_force.params if k not in s.task.params})
    return _set_fields(task_params, {**implied, **s.task.params}, file, "task.params", where)


def build_env(loaded: LoadedScenario, registry_path: str | Path | None = None, reward_overrides: dict | None = None) -> tuple[SwarmEnv, EnvParams]:
    """The scenario's env and parameters; ``reward_overrides`` (a curriculum stage's) go on top
    of the scenario's own ``rewards``."""
    s, file = loaded.scenario, loaded.path
    red_airframe = s.red_force.airframe if s.red_force and s.red_force.count else None
    task = _task(s)
    base = SwarmEnv(task, s.blue_force.count, airframe=s.blue_force.airframe, n_adversaries=task.n_adversaries if hasattr(task, "n_adversaries") else 0, adversary_airframe=red_airframe)
    env = dataclasses.replace(base, rewards=program_for(task, registry_path))
    weights = env.reward_program.weights({**s.rewards, **(reward_overrides or {})}, file=file, field="rewards", lines={k: loaded.lines.get(("rewards", k)) for k in s.rewards})
    jam_denies = s.environment.ew_jamming and s.task.family != "payload"  # payload models its jamming zones itself
    sensors = perfect_sensors(**FIELD_SENSORS, gps_denied=s.environment.gps_denied or jam_denies)
    params = env.default_params(
        wind_max=s.environment.wind.speed_ms, gust_std=s.environment.wind.gust_ms, sensors=sensors,
        gyro_bias_walk=0.001, accel_bias_walk=0.01, comms_dropout=s.environment.comms_dropout, randomization=1.0,
        episode_ticks=int(round(s.episode.duration_s / TICK_S)), airspace=_airspace(s), reward_weights=weights,
        shield=shield_params(s),
    )
    params = replace(params, task=_family_params(s, params.task, file, loaded.lines))
    blue, red = spawn_points(s.blue_force, s.origin), spawn_points(s.red_force, s.origin)
    pos, fixed = np.zeros((env.n_drones, 3), np.float32), np.zeros((env.n_drones,), bool)
    if blue is not None:
        pos[: env.n_agents], fixed[: env.n_agents] = blue, True
    if red is not None and env.n_adversaries:
        pos[env.n_agents :], fixed[env.n_agents :] = red, True
    return env, replace(params, spawn_pos=jnp.asarray(pos), spawn_fixed=jnp.asarray(fixed))
