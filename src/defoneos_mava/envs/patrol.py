"""patrol: persistent perimeter patrol with no coverage gaps (brochure: perimeter patrol).

The perimeter is a closed rectangular loop, ``length`` by ``width`` metres, centred on the
mission origin and turned by a random heading each episode. ``n_checkpoints`` checkpoints lie
evenly along it. A drone visits a checkpoint when it flies within ``visit_radius`` metres of it
horizontally, below ``sensing_alt``; every checkpoint remembers when it was last visited (the
spawn time until its first visit). A checkpoint left unvisited for more than ``max_gap_s``
seconds is a *gap*; gaps only count from ``grace_s`` on, the time the team has to take up its
round. The team spawns spread along the loop at a random phase, at the patrol altitude.

Success predicate: every checkpoint was visited at least once, no gap opened after the grace
period, and no drone crashed. The episode terminates on a crash.

Per-step signals: ``visited`` (N,) checkpoints this drone visited this tick; ``refreshed`` (N,)
seconds of staleness it removed (the ages of the checkpoints it visited, over ``max_gap_s``);
``gap_opened`` () checkpoints that became gaps this tick; ``max_age`` () s, the stalest
checkpoint's age; ``coverage`` () fraction of checkpoints visited at least once;
``crashed`` (N,).

Mission slots (90-99): the drone's next checkpoint along the loop, at the patrol altitude,
minus its estimated position / 100 m (3); the checkpoint after that, likewise (3); the next
checkpoint's age over ``max_gap_s``; the stalest checkpoint's age over ``max_gap_s``; the
coverage fraction; altitude minus the patrol altitude / 10 m (true altitude: a barometer).
"""

from __future__ import annotations

from typing import ClassVar

import dataclasses

import jax
import jax.numpy as jnp

from ..struct import pytree_dataclass
from . import observations as obs
from .core import EnvParams, EnvState, TICK_S, TaskStep, velocity_action

CRUISE_SPEED = 8.0  # m/s of the scripted patrol: 4 drones revisit each point of a 400 m loop every 12.5 s


def along_polyline(vertices: jax.Array, s: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Points (..., 2) at arc length ``s`` (...,) along the polyline ``vertices`` (V, 2), and the
    unit tangents there. Arcs before the start or past the end extend the first or last segment
    in a straight line, so trailing vehicles and far slots need no special case."""
    seg = vertices[1:] - vertices[:-1]
    seg_len = jnp.linalg.norm(seg, axis=-1)
    start = jnp.concatenate([jnp.zeros(1), jnp.cumsum(seg_len)[:-1]])
    idx = jnp.clip(jnp.searchsorted(start, s, side="right") - 1, 0, seg.shape[0] - 1)
    tangent = seg[idx] / jnp.maximum(seg_len[idx], 1e-6)[..., None]
    return vertices[idx] + (s - start[idx])[..., None] * tangent, tangent


def rotate(ne: jax.Array, heading: jax.Array) -> jax.Array:
    """North-east points (..., 2) turned by ``heading`` (rad, clockwise seen from above)."""
    c, s = jnp.cos(heading), jnp.sin(heading)
    return jnp.stack([c * ne[..., 0] - s * ne[..., 1], s * ne[..., 0] + c * ne[..., 1]], -1)


@pytree_dataclass
class PatrolParams:
    length: jax.Array  # m, north-south side of the perimeter before it is turned
    width: jax.Array  # m, east-west side
    altitude: jax.Array  # m, patrol altitude (spawn and scripted flight)
    visit_radius: jax.Array  # m, horizontal distance that counts as a visit
    sensing_alt: jax.Array  # m, highest altitude at which a pass counts
    max_gap_s: jax.Array  # s a checkpoint may stay unvisited
    grace_s: jax.Array  # s from the start before gaps count
    spawn_jitter: jax.Array  # m, horizontal spread of each drone's spawn point


@pytree_dataclass
class PatrolState:
    checkpoints: jax.Array  # (K, 2) N, E
    last_visit: jax.Array  # (K,) s: time of the last visit (spawn time until the first)
    ever_visited: jax.Array  # (K,) bool
    in_gap: jax.Array  # (K,) bool: counted as a gap now
    gaps: jax.Array  # () int32 gaps opened so far
    next_index: jax.Array  # (N,) int32: each drone's next checkpoint along the loop
    time: jax.Array  # () s since the spawn
    crashed_any: jax.Array  # () bool


@dataclasses.dataclass(frozen=True)
class Patrol:
    n_agents: int = 4
    n_checkpoints: int = 16
    name: str = "patrol"
    signals: ClassVar[dict[str, str]] = {
        "visited": "checkpoints this drone visited this tick",
        "refreshed": "staleness this drone removed (visited checkpoints' ages over max_gap_s)",
        "gap_opened": "checkpoints that became gaps this tick (team)",
        "max_age": "s, the stalest checkpoint's age (team)",
        "coverage": "fraction of checkpoints visited at least once (team)",
        "crashed": "1 on the tick this drone crashed",
    }
    layout: str = "obs_v1"
    hard_stop_signals: tuple[str, ...] = ()  # nothing here breaches rules of engagement

    def default_params(self) -> PatrolParams:
        f = jnp.float32
        return PatrolParams(
            length=f(120.0), width=f(80.0), altitude=f(15.0), visit_radius=f(6.0), sensing_alt=f(40.0),
            max_gap_s=f(15.0), grace_s=f(10.0), spawn_jitter=f(3.0),
        )

    def _loop(self, tp: PatrolParams, heading: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(5, 2) closed loop vertices (clockwise seen from above) and its perimeter."""
        hl, hw = tp.length / 2, tp.width / 2
        corners = jnp.stack([jnp.stack([-hl, -hw]), jnp.stack([hl, -hw]), jnp.stack([hl, hw]), jnp.stack([-hl, hw]), jnp.stack([-hl, -hw])])
        return rotate(corners, heading), 2.0 * (tp.length + tp.width)

    def spawn(self, key, params: EnvParams):
        tp = params.task
        n, k = self.n_agents, self.n_checkpoints
        k_heading, k_phase, k_jitter = jax.random.split(key, 3)
        loop, perimeter = self._loop(tp, jax.random.uniform(k_heading, (), maxval=2 * jnp.pi))
        spacing = perimeter / k
        checkpoints, _ = along_polyline(loop, jnp.arange(k) * spacing)
        # The flying drones share the loop evenly (ranked among the active ones), from a random phase.
        active = params.team_mask.astype(jnp.int32)
        rank = jnp.cumsum(active) - 1
        arc = (jax.random.uniform(k_phase, ()) + rank / jnp.maximum(jnp.sum(active), 1)) % 1.0 * perimeter
        ne, _ = along_polyline(loop, arc)
        ne = ne + jax.random.uniform(k_jitter, (n, 2), minval=-tp.spawn_jitter, maxval=tp.spawn_jitter)
        start = jnp.concatenate([ne, jnp.full((n, 1), -tp.altitude)], -1)
        state = PatrolState(
            checkpoints=checkpoints,
            last_visit=jnp.zeros(k),
            ever_visited=jnp.zeros(k, bool),
            in_gap=jnp.zeros(k, bool),
            gaps=jnp.int32(0),
            # The first checkpoint ahead of each drone's arc position (the patrol flies the loop's way round).
            next_index=jnp.ceil(arc / spacing).astype(jnp.int32) % k,
            time=jnp.float32(0.0),
            crashed_any=jnp.asarray(False),
        )
        return state, start, jnp.zeros(n)

    def update(self, params: EnvParams, task: PatrolState, drones, meas, step, key) -> TaskStep:
        tp = params.task
        k = self.n_checkpoints
        # Time from the step counter, not accumulated: reset runs one update at step 0 too.
        now = step * TICK_S
        flying = params.team_mask & ~drones.crashed
        sees = flying & (-drones.pos[:, 2] < tp.sensing_alt)
        dist = jnp.linalg.norm(drones.pos[:, None, :2] - task.checkpoints[None], axis=-1)
        at = sees[:, None] & (dist < tp.visit_radius)  # (N, K)
        visited_now = jnp.any(at, axis=0)
        age_before = now - task.last_visit
        last_visit = jnp.where(visited_now, now, task.last_visit)
        age = now - last_visit
        in_gap = (now >= tp.grace_s) & (age > tp.max_gap_s)
        gap_opened = jnp.sum((in_gap & ~task.in_gap).astype(jnp.int32))
        gaps = task.gaps + gap_opened
        ever_visited = task.ever_visited | visited_now
        reached_next = jnp.take_along_axis(at, task.next_index[:, None], axis=1)[:, 0]
        next_index = (task.next_index + reached_next.astype(jnp.int32)) % k
        crashed = drones.crashed & params.team_mask
        crashed_any = task.crashed_any | jnp.any(crashed)
        new = PatrolState(
            checkpoints=task.checkpoints, last_visit=last_visit, ever_visited=ever_visited, in_gap=in_gap, gaps=gaps,
            next_index=next_index, time=now.astype(jnp.float32), crashed_any=crashed_any,
        )
        success = jnp.all(ever_visited) & (gaps == 0) & ~crashed_any
        signals = {
            "visited": jnp.sum(at, axis=1).astype(jnp.float32),
            "refreshed": jnp.sum(jnp.where(at, age_before[None], 0.0), axis=1) / tp.max_gap_s,
            "gap_opened": gap_opened.astype(jnp.float32),
            "max_age": jnp.max(age).astype(jnp.float32),
            "coverage": jnp.mean(ever_visited.astype(jnp.float32)),
            "crashed": crashed.astype(jnp.float32),
        }
        return TaskStep(task=new, signals=signals, terminated=crashed_any, success=success)

    def _checkpoint_3d(self, tp: PatrolParams, task: PatrolState, index: jax.Array) -> jax.Array:
        """(N, 3) checkpoints ``index`` (N,) at the patrol altitude, NED."""
        ne = task.checkpoints[index % self.n_checkpoints]
        return jnp.concatenate([ne, jnp.full((ne.shape[0], 1), -tp.altitude)], -1)

    def mission(self, params: EnvParams, task: PatrolState, drones, meas, comms) -> jax.Array:
        tp = params.task
        n = self.n_agents
        age = task.time - task.last_visit
        col = lambda v: jnp.broadcast_to(v, (n,))[:, None].astype(jnp.float32)
        return jnp.concatenate(
            [
                (self._checkpoint_3d(tp, task, task.next_index) - meas.pos) / obs.POS_SCALE,
                (self._checkpoint_3d(tp, task, task.next_index + 1) - meas.pos) / obs.POS_SCALE,
                (age[task.next_index] / tp.max_gap_s)[:, None],
                col(jnp.max(age) / tp.max_gap_s),
                col(jnp.mean(task.ever_visited)),
                (tp.altitude + drones.pos[:, 2:3]) / 10.0,
            ],
            -1,
        )

    def mission_global(self, params: EnvParams, task: PatrolState, drones) -> jax.Array:
        tp = params.task
        age = (task.time - task.last_visit) / tp.max_gap_s
        summary = jnp.stack(
            [
                jnp.mean(task.ever_visited.astype(jnp.float32)),
                jnp.max(age),
                task.gaps.astype(jnp.float32),
                jnp.mean(task.in_gap.astype(jnp.float32)),
                (task.time >= tp.grace_s).astype(jnp.float32),
                # The loop's orientation: its first side's direction.
                *((task.checkpoints[1] - task.checkpoints[0]) / jnp.maximum(jnp.linalg.norm(task.checkpoints[1] - task.checkpoints[0]), 1e-6)),
                tp.length / obs.POS_SCALE,
            ]
        )
        # Staleness around the loop, sampled at eight evenly spaced checkpoints.
        stride = max(self.n_checkpoints // 8, 1)
        sampled = age[::stride][:8]
        return jnp.zeros(16).at[:8].set(summary).at[8 : 8 + sampled.shape[0]].set(sampled)


    def scripted_policy(self, state: EnvState) -> jax.Array:
        """Pure pursuit along the loop: fly at the cruise speed towards the next checkpoint, hold
        the patrol altitude; the even spawn spacing keeps the revisit time a quarter lap."""
        m = state.obs.agents_view[:, obs.OBS_MISSION : obs.OBS_MISSION + 3] * obs.POS_SCALE
        horizontal = m[:, :2]
        heading = horizontal / jnp.maximum(jnp.linalg.norm(horizontal, axis=-1, keepdims=True), 1e-6)
        climb = jnp.clip(1.0 * m[:, 2:3], -3.0, 3.0)
        return velocity_action(jnp.concatenate([CRUISE_SPEED * heading, climb], -1))
