"""formation: leader-follower slots under comms dropout (S3, CTDE).

Agent 0 leads: it flies a route of ``n_waypoints`` points. Every other agent k holds its slot,
the leader's position plus ``slot_offsets[k]`` (world NED, metres), knowing the leader only
through comms: with ``EnvParams.comms_dropout`` a report is lost and the last one is held, with
its age in the neighbour slots.

Success predicate: the leader reaches every route point (within ``reach_radius``) before the
time limit; every follower's RMS slot error, from ``settle_s`` seconds on, is below
``success_rms`` metres; nobody crashes or collides. The episode terminates when the leader
finishes the route or on a crash.

Per-step signals: ``distance`` (N,) m: the leader to its route point, a follower to its slot;
``progress`` (N,) m the leader closed this tick (0 for followers); ``reached`` (N,);
``slot_error`` (N,) m (0 for the leader); ``crashed`` (N,); ``overspeed`` (N,) m/s the leader flies
above ``cruise_speed`` (0 for followers): a leader that outruns its followers fails the formation,
so its training reward charges for it.

Mission slots (90-99): for the leader, route point minus estimated position / 10 m (3) and that
distance / 10 m; for a follower, slot (from the last heard leader position) minus estimated
position / 10 m (3) and that distance / 10 m; then the heard leader velocity / 15 m/s (3);
the role (1 leader, 0 follower); the fraction of the route done; the report age / 1 s.
"""

from __future__ import annotations

from typing import ClassVar

import dataclasses

import jax
import jax.numpy as jnp

from ..struct import pytree_dataclass
from . import observations as obs
from .core import EnvParams, EnvState, TaskStep, velocity_action

MISSION_SCALE = 10.0


@pytree_dataclass
class FormationParams:
    slot_offsets: jax.Array  # (N, 3) m, world NED, relative to the leader (row 0 unused)
    area: jax.Array  # m
    reach_radius: jax.Array  # m
    success_rms: jax.Array  # m
    settle_s: jax.Array  # s before slot errors count
    cruise_speed: jax.Array  # m/s the leader should not exceed: a pace its followers can hold


@pytree_dataclass
class FormationState:
    route: jax.Array  # (K, 3)
    index: jax.Array  # () int32 the leader's current route point
    distance: jax.Array  # () leader's distance to it
    err_sq: jax.Array  # (N,)
    ticks: jax.Array  # ()
    crashed_any: jax.Array


@dataclasses.dataclass(frozen=True)
class Formation:
    n_agents: int = 2
    n_waypoints: int = 3
    name: str = "formation"
    signals: ClassVar[dict[str, str]] = {
        "distance": "m: the leader to its route point, a follower to its slot",
        "progress": "m the leader closed this tick (0 for followers)",
        "reached": "1 on the tick the leader reaches a route point",
        "slot_error": "m from a follower to its slot (0 for the leader)",
        "is_leader": "1 for the leader, 0 for followers",
        "in_slot": "1 while a follower is within success_rms of its slot",
        "overspeed": "m/s by which the leader's ground speed exceeds the formation's cruise_speed (0 for followers)",
        "crashed": "1 on the tick this drone crashed",
    }
    layout: str = "obs_v1"
    hard_stop_signals: tuple[str, ...] = ()

    def default_params(self) -> FormationParams:
        f = jnp.float32
        offsets = jnp.array([[0.0, 0.0, 0.0]] + [[-5.0 * k, (-1) ** k * 5.0 * ((k + 1) // 2), 0.0] for k in range(1, self.n_agents)], jnp.float32)
        return FormationParams(slot_offsets=offsets, area=f(40.0), reach_radius=f(2.0), success_rms=f(2.0), settle_s=f(5.0), cruise_speed=f(5.0))

    def spawn(self, key, params: EnvParams):
        tp = params.task
        k = self.n_waypoints
        ne = jax.random.uniform(key, (k, 2), minval=-tp.area, maxval=tp.area)
        route = jnp.concatenate([ne, jnp.full((k, 1), -12.0)], -1)
        leader = jnp.array([0.0, 0.0, -12.0])
        start = leader + tp.slot_offsets
        state = FormationState(
            route=route,
            index=jnp.int32(0),
            distance=jnp.linalg.norm(route[0] - leader),
            err_sq=jnp.zeros(self.n_agents),
            ticks=jnp.int32(0),
            crashed_any=jnp.asarray(False),
        )
        return state, start, jnp.zeros(self.n_agents)

    def update(self, params: EnvParams, task: FormationState, drones, meas, step, key) -> TaskStep:
        tp, k = params.task, self.n_waypoints
        leader = drones.pos[0]
        dist = jnp.linalg.norm(leader - task.route[jnp.minimum(task.index, k - 1)])
        reached = (task.index < k) & (dist < tp.reach_radius)
        index = task.index + reached.astype(jnp.int32)
        new_dist = jnp.where(index < k, jnp.linalg.norm(leader - task.route[jnp.minimum(index, k - 1)]), 0.0)
        progress = jnp.where(reached | (task.index >= k), 0.0, task.distance - dist)
        slot_err = jnp.linalg.norm(drones.pos - (leader + tp.slot_offsets), axis=-1).at[0].set(0.0)
        counting = step * 0.05 >= tp.settle_s
        err_sq = task.err_sq + jnp.where(counting, slot_err**2, 0.0)
        ticks = task.ticks + counting.astype(jnp.int32)
        crashed = drones.crashed & params.team_mask
        crashed_any = task.crashed_any | jnp.any(crashed)
        finished = index >= k
        rms = jnp.sqrt(err_sq / jnp.maximum(ticks, 1))
        followers_ok = jnp.all(jnp.where(params.team_mask.at[0].set(False), rms < tp.success_rms, True))
        new = FormationState(route=task.route, index=index, distance=new_dist, err_sq=err_sq, ticks=ticks, crashed_any=crashed_any)
        n = self.n_agents
        is_leader = jnp.arange(n) == 0
        signals = {
            "distance": jnp.where(is_leader, new_dist, slot_err),
            "progress": jnp.where(is_leader, progress, 0.0),
            "reached": jnp.where(is_leader, reached.astype(jnp.float32), 0.0),
            "slot_error": slot_err,
            "is_leader": is_leader.astype(jnp.float32),
            "in_slot": (~is_leader & (slot_err < tp.success_rms)).astype(jnp.float32),
            "overspeed": jnp.where(is_leader, jnp.maximum(jnp.linalg.norm(drones.vel[:n], axis=-1) - tp.cruise_speed, 0.0), 0.0),
            "crashed": crashed.astype(jnp.float32),
        }
        return TaskStep(task=new, signals=signals, terminated=crashed_any | finished, success=finished & followers_ok & ~crashed_any)

    def mission(self, params: EnvParams, task: FormationState, drones, meas, comms) -> jax.Array:
        tp, k, n = params.task, self.n_waypoints, self.n_agents
        heard_leader_pos = comms.pos[:, 0]
        heard_leader_vel = comms.vel[:, 0]
        age = comms.age[:, 0]
        goal = jnp.where((jnp.arange(n) == 0)[:, None], task.route[jnp.minimum(task.index, k - 1)][None], heard_leader_pos + tp.slot_offsets)
        rel = (goal - meas.pos) / MISSION_SCALE
        rel = jnp.where(((jnp.arange(n) == 0) & (task.index >= k))[:, None], 0.0, rel)
        dist = jnp.linalg.norm(rel, axis=-1, keepdims=True)
        role = (jnp.arange(n) == 0).astype(jnp.float32)[:, None]
        done = jnp.broadcast_to(task.index / k, (n,))[:, None]
        return jnp.concatenate([rel, dist, heard_leader_vel / obs.VEL_SCALE, role, done, jnp.minimum(age, 10.0)[:, None]], -1)

    def mission_global(self, params: EnvParams, task: FormationState, drones) -> jax.Array:
        k = self.n_waypoints
        rel = (task.route[jnp.minimum(task.index, k - 1)] - drones.pos[0]) / MISSION_SCALE
        slot = (drones.pos - (drones.pos[0] + params.task.slot_offsets)) / MISSION_SCALE
        out = jnp.zeros(16).at[:3].set(rel).at[3].set(task.index / k)
        m = min(4, self.n_agents - 1)
        return out.at[4 : 4 + 3 * m].set(slot[1 : 1 + m].reshape(-1))


    def scripted_policy(self, state: EnvState) -> jax.Array:
        """Leader: proportional flight to its route point (up to 5 m/s). Followers: the heard
        leader velocity plus a proportional correction towards the slot."""
        m = state.obs.agents_view[:, obs.OBS_MISSION : obs.OBS_MISSION + 10]
        rel = m[:, :3] * MISSION_SCALE
        leader_vel = m[:, 4:7] * obs.VEL_SCALE
        is_leader = m[:, 7:8] > 0.5
        lead = rel / jnp.maximum(jnp.linalg.norm(rel, axis=-1, keepdims=True), 1e-6) * jnp.clip(jnp.linalg.norm(rel, axis=-1, keepdims=True), 0.0, 5.0)
        follow = leader_vel + 1.2 * rel
        vel = jnp.clip(jnp.where(is_leader, lead, follow), -8.0, 8.0)
        return velocity_action(vel)
