"""hover: hold a point in wind, with sensor noise and IMU drift (stage S1).

Each drone spawns within ``spawn_radius`` of its hold point, at rest and hovering, and must hold
it for the episode. Wind (mean up to ``EnvParams.wind_max`` plus gusts), GPS and IMU noise and
bias drift come from ``EnvParams``.

Success predicate (per episode): no drone crashed, and over the last ``window`` fraction of the
episode every drone's RMS distance to its hold point is below ``success_rms`` metres.

Per-step signals: ``distance`` (N,) m to the hold point; ``crashed`` (N,) this tick's crash;
``in_window`` () whether the tick counts for the predicate.

Mission slots (90-99): hold point minus estimated position / 10 m (3); that distance / 10 m;
fraction of the hold window elapsed; five zeros.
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
class HoverParams:
    spawn_radius: jax.Array  # m
    altitude: jax.Array  # m above ground of the hold points
    spacing: jax.Array  # m between drones' hold points
    success_rms: jax.Array  # m
    window: jax.Array  # fraction of the episode at its end that the predicate looks at


@pytree_dataclass
class HoverState:
    target: jax.Array  # (N, 3) NED
    err_sq: jax.Array  # (N,) sum of squared distance over the window
    ticks: jax.Array  # () ticks counted in the window
    crashed_any: jax.Array  # () bool


@dataclasses.dataclass(frozen=True)
class Hover:
    n_agents: int = 1
    name: str = "hover"
    signals: ClassVar[dict[str, str]] = {
        "distance": "m to the hold point",
        "crashed": "1 on the tick this drone crashed",
        "in_window": "1 while the tick counts for the predicate (team)",
    }
    layout: str = "obs_v1"
    hard_stop_signals: tuple[str, ...] = ()

    def default_params(self) -> HoverParams:
        f = jnp.float32
        return HoverParams(spawn_radius=f(2.0), altitude=f(10.0), spacing=f(6.0), success_rms=f(1.0), window=f(0.25))

    def spawn(self, key, params: EnvParams):
        tp = params.task
        n = self.n_agents
        k_dir, k_radius = jax.random.split(key)
        target = jnp.stack([jnp.zeros(n), jnp.arange(n) * tp.spacing, jnp.full((n,), -tp.altitude)], -1)
        direction = jax.random.normal(k_dir, (n, 3))
        direction = direction / jnp.linalg.norm(direction, axis=-1, keepdims=True)
        # Uniform in the ball: radius ~ U^(1/3).
        radius = tp.spawn_radius * jax.random.uniform(k_radius, (n, 1)) ** (1 / 3)
        start = target + direction * radius
        state = HoverState(target=target, err_sq=jnp.zeros(n), ticks=jnp.int32(0), crashed_any=jnp.asarray(False))
        return state, start, jnp.zeros(n)

    def update(self, params: EnvParams, task: HoverState, drones, meas, step, key) -> TaskStep:
        tp = params.task
        dist = jnp.linalg.norm(drones.pos - task.target, axis=-1)
        in_window = step > (1.0 - tp.window) * params.episode_ticks
        err_sq = task.err_sq + jnp.where(in_window, dist**2, 0.0)
        ticks = task.ticks + in_window.astype(jnp.int32)
        crashed = drones.crashed & params.team_mask
        crashed_any = task.crashed_any | jnp.any(crashed)
        rms = jnp.sqrt(err_sq / jnp.maximum(ticks, 1))
        held = jnp.all(jnp.where(params.team_mask, rms < tp.success_rms, True))
        success = ~crashed_any & held & (ticks > 0)
        new = HoverState(target=task.target, err_sq=err_sq, ticks=ticks, crashed_any=crashed_any)
        signals = {"distance": dist, "crashed": crashed.astype(jnp.float32), "in_window": in_window.astype(jnp.float32)}
        return TaskStep(task=new, signals=signals, terminated=crashed_any, success=success)

    def mission(self, params: EnvParams, task: HoverState, drones, meas, comms) -> jax.Array:
        rel = (task.target - meas.pos) / MISSION_SCALE
        dist = jnp.linalg.norm(rel, axis=-1, keepdims=True)
        n = rel.shape[0]
        window = jnp.broadcast_to(task.ticks / jnp.maximum(params.task.window * params.episode_ticks, 1.0), (n, 1))
        return jnp.concatenate([rel, dist, window, jnp.zeros((n, 5))], axis=-1)

    def mission_global(self, params: EnvParams, task: HoverState, drones) -> jax.Array:
        err = (drones.pos - task.target) / MISSION_SCALE
        flat = jnp.zeros(16).at[: min(5, self.n_agents) * 3].set(err[:5].reshape(-1))
        return flat


    def scripted_policy(self, state: EnvState) -> jax.Array:
        """Proportional position hold from the observation alone: v = 1.0/s * (hold - estimate)."""
        rel = state.obs.agents_view[:, obs.OBS_MISSION : obs.OBS_MISSION + 3] * MISSION_SCALE
        vel = jnp.clip(1.0 * rel, -3.0, 3.0)
        return velocity_action(vel)
