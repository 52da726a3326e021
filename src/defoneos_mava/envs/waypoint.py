"""waypoint: GPS-denied navigation through a sequence of waypoints by landmark bearings (S2).

Every waypoint carries a visual landmark. With GPS denied (``EnvParams.sensors.gps_denied``),
the drone does not know its position; each tick it sees the bearing to the current and the next
landmark (a unit vector in the world frame: the attitude estimate resolves the camera's body
frame) with angular noise, and a range from the landmark's apparent size with relative noise.

Success predicate: every drone reaches every waypoint in order (within ``reach_radius``) before
the time limit, and none crashes. The episode terminates on success or on a crash.

Per-step signals: ``distance`` (N,) m to the current waypoint; ``progress`` (N,) m closed this
tick; ``reached`` (N,) 1 on the tick a waypoint is reached; ``crashed`` (N,).

Mission slots (90-99): bearing to the current landmark (3); its range / 100 m; bearing to the
next landmark (3); its range / 100 m; fraction of waypoints done; 1 when finished.
"""

from __future__ import annotations

from typing import ClassVar

import dataclasses

import jax
import jax.numpy as jnp

from ..struct import pytree_dataclass
from . import observations as obs
from .core import EnvParams, EnvState, TaskStep, velocity_action

RANGE_SCALE = 100.0


@pytree_dataclass
class WaypointParams:
    area: jax.Array  # m: waypoints lie within +- area north and east of the origin
    altitude_min: jax.Array  # m
    altitude_max: jax.Array  # m
    reach_radius: jax.Array  # m
    bearing_noise: jax.Array  # rad (standard deviation of each axis)
    range_noise: jax.Array  # relative standard deviation


@pytree_dataclass
class WaypointState:
    waypoints: jax.Array  # (K, 3) NED
    index: jax.Array  # (N,) int32: current waypoint per drone (K when finished)
    distance: jax.Array  # (N,) true distance to the current waypoint
    seen: jax.Array  # (N, 8): noisy bearing + range of current and next landmarks
    crashed_any: jax.Array


@dataclasses.dataclass(frozen=True)
class Waypoint:
    n_agents: int = 1
    n_waypoints: int = 4
    name: str = "waypoint"
    signals: ClassVar[dict[str, str]] = {
        "distance": "m to the current waypoint",
        "progress": "m closed on the waypoint this tick",
        "reached": "1 on the tick a waypoint is reached",
        "crashed": "1 on the tick this drone crashed",
    }
    layout: str = "obs_v1"
    hard_stop_signals: tuple[str, ...] = ()

    def default_params(self) -> WaypointParams:
        f = jnp.float32
        return WaypointParams(area=f(40.0), altitude_min=f(8.0), altitude_max=f(20.0), reach_radius=f(1.5), bearing_noise=f(0.02), range_noise=f(0.05))

    def spawn(self, key, params: EnvParams):
        tp = params.task
        k_wp, k_alt = jax.random.split(key)
        k = self.n_waypoints
        ne = jax.random.uniform(k_wp, (k, 2), minval=-tp.area, maxval=tp.area)
        alt = jax.random.uniform(k_alt, (k, 1), minval=tp.altitude_min, maxval=tp.altitude_max)
        waypoints = jnp.concatenate([ne, -alt], axis=-1)
        n = self.n_agents
        start = jnp.stack([jnp.zeros(n), jnp.arange(n) * 4.0, jnp.full((n,), -10.0)], -1)
        state = WaypointState(
            waypoints=waypoints,
            index=jnp.zeros(n, jnp.int32),
            distance=jnp.linalg.norm(waypoints[0] - start, axis=-1),
            seen=jnp.zeros((n, 8)),
            crashed_any=jnp.asarray(False),
        )
        return state, start, jnp.zeros(n)

    def _landmark(self, waypoints: jax.Array, idx: jax.Array, pos: jax.Array, params: EnvParams, key) -> jax.Array:
        """(N, 4): noisy bearing (3) and range / 100 m (1) to waypoint ``idx`` (zeros past the end)."""
        k = self.n_waypoints
        valid = idx < k
        target = waypoints[jnp.minimum(idx, k - 1)]
        rel = target - pos
        rng = jnp.linalg.norm(rel, axis=-1, keepdims=True)
        k_b, k_r = jax.random.split(key)
        bearing = rel / jnp.maximum(rng, 1e-6) + params.task.bearing_noise * jax.random.normal(k_b, rel.shape)
        bearing = bearing / jnp.linalg.norm(bearing, axis=-1, keepdims=True)
        seen_range = rng * (1.0 + params.task.range_noise * jax.random.normal(k_r, rng.shape))
        return jnp.where(valid[:, None], jnp.concatenate([bearing, seen_range / RANGE_SCALE], -1), 0.0)

    def update(self, params: EnvParams, task: WaypointState, drones, meas, step, key) -> TaskStep:
        k = self.n_waypoints
        target = task.waypoints[jnp.minimum(task.index, k - 1)]
        dist = jnp.linalg.norm(drones.pos - target, axis=-1)
        active = params.team_mask & (task.index < k)
        reached = active & (dist < params.task.reach_radius)
        index = task.index + reached.astype(jnp.int32)
        new_target = task.waypoints[jnp.minimum(index, k - 1)]
        new_dist = jnp.where(index < k, jnp.linalg.norm(drones.pos - new_target, axis=-1), 0.0)
        progress = jnp.where(reached | ~active, 0.0, task.distance - dist)
        crashed = drones.crashed & params.team_mask
        crashed_any = task.crashed_any | jnp.any(crashed)
        finished = jnp.all(jnp.where(params.team_mask, index >= k, True))
        k1, k2 = jax.random.split(key)
        seen = jnp.concatenate(
            [self._landmark(task.waypoints, index, drones.pos, params, k1), self._landmark(task.waypoints, index + 1, drones.pos, params, k2)], -1
        )
        new = WaypointState(waypoints=task.waypoints, index=index, distance=new_dist, seen=seen, crashed_any=crashed_any)
        signals = {
            "distance": new_dist,
            "progress": progress,
            "reached": reached.astype(jnp.float32),
            "crashed": crashed.astype(jnp.float32),
        }
        return TaskStep(task=new, signals=signals, terminated=crashed_any | finished, success=finished & ~crashed_any)

    def mission(self, params: EnvParams, task: WaypointState, drones, meas, comms) -> jax.Array:
        n = task.index.shape[0]
        done_frac = (task.index / self.n_waypoints)[:, None]
        finished = (task.index >= self.n_waypoints)[:, None].astype(jnp.float32)
        return jnp.concatenate([task.seen, done_frac, finished], -1).reshape(n, obs.MISSION_WIDTH)

    def mission_global(self, params: EnvParams, task: WaypointState, drones) -> jax.Array:
        rel = (task.waypoints[:4] - drones.pos[0]) / RANGE_SCALE
        flat = jnp.zeros(16).at[:12].set(jnp.pad(rel, ((0, 4 - min(4, self.n_waypoints)), (0, 0))).reshape(-1)[:12])
        return flat.at[12].set(jnp.mean(task.index / self.n_waypoints))


    def scripted_policy(self, state: EnvState) -> jax.Array:
        """Fly along the seen bearing at a speed that falls off with the seen range (no GPS used)."""
        m = state.obs.agents_view[:, obs.OBS_MISSION : obs.OBS_MISSION + 4]
        bearing, rng = m[:, :3], m[:, 3:4] * RANGE_SCALE
        vel = bearing * jnp.clip(0.8 * rng, 0.0, 6.0)
        return velocity_action(vel)
