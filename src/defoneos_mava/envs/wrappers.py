"""Faces of the functional env for other ecosystems: Gymnasium (single agent and vector),
PettingZoo's parallel API, a Jumanji/Mava-shaped timestep adaptor, and dm_env (for Acme).

The functional env stays the one source of truth; each face only converts keys, arrays and
episode boundaries. The Gymnasium and PettingZoo faces run one jitted call per step and hand
back numpy; the Jumanji/Mava face stays pure JAX so it can be jitted, vmapped and scanned.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import Any

import dm_env
import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from dm_env import specs
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from pettingzoo import ParallelEnv

from ..struct import pytree_dataclass
from .core import AutoReset, EnvParams, EnvState, SwarmEnv
from .registry import make


def _action_space(shape: tuple[int, ...]) -> spaces.Box:
    return spaces.Box(-1.0, 1.0, shape, np.float32)


def _obs_space(shape: tuple[int, ...]) -> spaces.Box:
    return spaces.Box(-np.inf, np.inf, shape, np.float32)


RENDER_MODES = ("telemetry", "cesium")


class _Renderer:
    """``render_mode`` for the host-stepped faces: "telemetry" gives the HUD frame (an RGB
    array) of the episode so far, "cesium" its CZML document, None or "none" nothing. The
    states the env saw since its last reset are kept on the host as a ``views.TrackRecorder``
    (only when rendering: no cost otherwise)."""

    def __init__(self, env: SwarmEnv, env_id: str, render_mode: str | None) -> None:
        if render_mode not in (*RENDER_MODES, None, "none"):
            raise ValueError(f"render_mode {render_mode!r} is not one of {', '.join(repr(m) for m in (*RENDER_MODES, None, 'none'))}")
        self.mode = None if render_mode == "none" else render_mode
        self._env, self._env_id = env, env_id
        self._recorder = None

    def reset(self, state: EnvState) -> None:
        if self.mode is None:
            return
        if self._recorder is None:
            from ..views.track import TrackRecorder

            self._recorder = TrackRecorder(self._env, title=self._env_id)
        self._recorder.clear()
        self._recorder.add(state)

    def step(self, state: EnvState) -> None:
        if self.mode is not None and self._recorder is not None:
            self._recorder.add(state)

    def render(self):
        if self.mode is None:
            return None
        if self._recorder is None or not len(self._recorder):
            raise RuntimeError("nothing to render yet: call reset() first")
        track = self._recorder.track()
        if self.mode == "telemetry":
            from ..views.hud import hud_frame

            return hud_frame(track, -1)
        from ..views.czml import track_to_czml  # "cesium"

        return track_to_czml(track)


def _seed_key(seed: int | None, fallback: np.random.Generator) -> jax.Array:
    return jax.random.PRNGKey(int(fallback.integers(2**31)) if seed is None else int(seed))


class GymSwarmEnv(gymnasium.Env):
    """A single-agent registered id (``hover-v0``, ``waypoint-v0``) as a Gymnasium env."""

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 20}

    def __init__(self, env_id: str = "hover-v0", render_mode: str | None = None) -> None:
        self.env, self.params = make(env_id)
        self._renderer = _Renderer(self.env, env_id, render_mode)
        self.render_mode = self._renderer.mode
        if self.env.n_agents != 1:
            raise ValueError(f"{env_id} has {self.env.n_agents} agents; use SwarmParallelEnv (PettingZoo)")
        self.observation_space = _obs_space((self.env.obs_size,))
        self.action_space = _action_space((4,))
        self._reset = jax.jit(self.env.reset)
        self._step = jax.jit(self.env.step)
        self._state: EnvState | None = None
        self._rng = np.random.default_rng()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._state = self._reset(_seed_key(seed, self._rng), self.params)
        self._renderer.reset(self._state)
        return np.asarray(self._state.obs.agents_view[0], np.float32), {}

    def step(self, action):
        assert self._state is not None, "call reset() first"
        self._state = self._step(self._state, jnp.asarray(action, jnp.float32)[None])
        self._renderer.step(self._state)
        s = self._state
        info = {"success": bool(s.success)}
        return np.asarray(s.obs.agents_view[0], np.float32), float(s.reward[0]), bool(s.done), bool(s.truncated), info

    def render(self):
        """The HUD frame (``render_mode="telemetry"``) or CZML (``"cesium"``) of the episode so far."""
        return self._renderer.render()


class SwarmVectorEnv(gymnasium.vector.VectorEnv):
    """``num_envs`` worlds of a single-agent id stepped in one vmapped call, auto-reset in the
    same step (the finished episode's last observation is in ``info["final_obs"]``)."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, env_id: str = "hover-v0", num_envs: int = 8) -> None:
        self.env, self.params = make(env_id)
        if self.env.n_agents != 1:
            raise ValueError(f"{env_id} has {self.env.n_agents} agents")
        self.num_envs = num_envs
        self.single_observation_space = _obs_space((self.env.obs_size,))
        self.single_action_space = _action_space((4,))
        self.observation_space = _obs_space((num_envs, self.env.obs_size))
        self.action_space = _action_space((num_envs, 4))
        wrapped = AutoReset(self.env)
        self._reset = jax.jit(jax.vmap(lambda k: wrapped.reset(k, self.params)))
        self._step = jax.jit(jax.vmap(wrapped.step))
        self._state: EnvState | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        key = jax.random.PRNGKey(0 if seed is None else int(seed))
        self._state = self._reset(jax.random.split(key, self.num_envs))
        return np.asarray(self._state.obs.agents_view[:, 0], np.float32), {}

    def step(self, actions):
        self._state = self._step(self._state, jnp.asarray(actions, jnp.float32)[:, None, :])
        s = self._state
        info = {
            "final_obs": np.asarray(s.info["final_agents_view"][:, 0], np.float32),
            "_final_obs": np.asarray(s.info["episode_finished"]),
            "episode_success": np.asarray(s.info["episode_success"]),
        }
        return (
            np.asarray(s.obs.agents_view[:, 0], np.float32),
            np.asarray(s.reward[:, 0], np.float64),
            np.asarray(s.done),
            np.asarray(s.truncated),
            info,
        )


class SwarmParallelEnv(ParallelEnv):
    """Any registered id through PettingZoo's parallel API; agents are ``drone_0`` ... and leave
    ``agents`` when they crash or the episode ends. ``state()`` is the critic's global state."""

    metadata = {"render_modes": list(RENDER_MODES), "name": "defoneos_swarm", "render_fps": 20}

    def __init__(self, env_id: str = "formation-v0", render_mode: str | None = None) -> None:
        self.env, self.params = make(env_id)
        self._renderer = _Renderer(self.env, env_id, render_mode)
        self.render_mode = self._renderer.mode
        n = self.env.n_agents
        self.possible_agents = [f"drone_{i}" for i in range(n)]
        self.agents: list[str] = []
        self.observation_spaces = {a: _obs_space((self.env.obs_size,)) for a in self.possible_agents}
        self.action_spaces = {a: _action_space((4,)) for a in self.possible_agents}
        self.state_space = _obs_space((self.env.global_size,))
        self._reset = jax.jit(self.env.reset)
        self._step = jax.jit(self.env.step)
        self._state: EnvState | None = None
        self._rng = np.random.default_rng()

    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[agent]

    def _observations(self) -> dict[str, np.ndarray]:
        view = np.asarray(self._state.obs.agents_view, np.float32)
        return {a: view[int(a.split("_")[1])] for a in self.agents}

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._state = self._reset(_seed_key(seed, self._rng), self.params)
        self._renderer.reset(self._state)
        mask = np.asarray(self._state.obs.action_mask)
        self.agents = [a for i, a in enumerate(self.possible_agents) if mask[i]]
        return self._observations(), {a: {} for a in self.agents}

    def step(self, actions: dict[str, Any]):
        n = self.env.n_agents
        act = np.zeros((n, 4), np.float32)
        for a, v in actions.items():
            act[int(a.split("_")[1])] = v
        self._state = self._step(self._state, jnp.asarray(act))
        self._renderer.step(self._state)
        s = self._state
        over_done, over_trunc = bool(s.done), bool(s.truncated)
        flying = np.asarray(s.obs.action_mask)
        rewards = np.asarray(s.reward)
        obs = self._observations()
        idx = {a: int(a.split("_")[1]) for a in self.agents}
        terminations = {a: over_done or not flying[i] for a, i in idx.items()}
        truncations = {a: over_trunc for a in self.agents}
        out_rewards = {a: float(rewards[i]) for a, i in idx.items()}
        infos = {a: {} for a in self.agents}
        self.agents = [a for a in self.agents if not (terminations[a] or truncations[a])]
        return obs, out_rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        return np.asarray(self._state.obs.global_state, np.float32)

    def render(self):
        """The HUD frame (``render_mode="telemetry"``) or CZML (``"cesium"``) of the episode so far."""
        return self._renderer.render()


# -- Jumanji / Mava shape -----------------------------------------------------------------------


class StepType(enum.IntEnum):
    FIRST = 0
    MID = 1
    LAST = 2


@pytree_dataclass
class MavaObservation:
    agents_view: jax.Array  # (N, obs)
    action_mask: jax.Array  # (N,) bool
    step_count: jax.Array  # ()
    global_state: jax.Array  # (G,)


@pytree_dataclass
class TimeStep:
    step_type: jax.Array  # () int8: StepType
    reward: jax.Array  # (N,)
    discount: jax.Array  # (N,): 0 at a termination, 1 otherwise (a time limit bootstraps)
    observation: MavaObservation
    extras: dict


@dataclasses.dataclass(frozen=True)
class Spec:
    shape: tuple[int, ...]
    dtype: Any
    minimum: float | None = None
    maximum: float | None = None


@dataclasses.dataclass(frozen=True)
class MavaAdapter:
    """``reset(key) -> (state, timestep)`` and ``step(state, action) -> (state, timestep)``, pure
    JAX, shaped like Jumanji's multi-agent envs as Mava's systems consume them."""

    env: SwarmEnv
    params: EnvParams

    @property
    def num_agents(self) -> int:
        return self.env.n_agents

    def observation_spec(self) -> dict[str, Spec]:
        n = self.env.n_agents
        return {
            "agents_view": Spec((n, self.env.obs_size), jnp.float32),
            "action_mask": Spec((n,), jnp.bool_),
            "step_count": Spec((), jnp.int32),
            "global_state": Spec((self.env.global_size,), jnp.float32),
        }

    def action_spec(self) -> Spec:
        return Spec((self.env.n_agents, 4), jnp.float32, -1.0, 1.0)

    def reward_spec(self) -> Spec:
        return Spec((self.env.n_agents,), jnp.float32)

    def discount_spec(self) -> Spec:
        return Spec((self.env.n_agents,), jnp.float32, 0.0, 1.0)

    def _timestep(self, s: EnvState, step_type: jax.Array) -> TimeStep:
        n = self.env.n_agents
        obs = MavaObservation(s.obs.agents_view, s.obs.action_mask, s.obs.step_count, s.obs.global_state)
        discount = jnp.where(s.done, 0.0, 1.0) * jnp.ones((n,), jnp.float32)
        extras = {"success": s.success, "truncated": s.truncated, "episode_return": s.metrics["return"]}
        return TimeStep(step_type=step_type, reward=s.reward, discount=discount, observation=obs, extras=extras)

    def reset(self, key: jax.Array) -> tuple[EnvState, TimeStep]:
        s = self.env.reset(key, self.params)
        return s, self._timestep(s, jnp.int8(StepType.FIRST))

    def step(self, state: EnvState, action: jax.Array) -> tuple[EnvState, TimeStep]:
        s = self.env.step(state, action)
        step_type = jnp.where(s.done | s.truncated, jnp.int8(StepType.LAST), jnp.int8(StepType.MID))
        return s, self._timestep(s, step_type)


# -- dm_env (Acme) ------------------------------------------------------------------------------


class DmSwarmEnv(dm_env.Environment):
    """A registered id as a dm_env.Environment: observations are a dict of the agents' views and
    the global state, rewards are per agent; a time limit ends with discount 1, a termination
    with discount 0, as dm_env specifies."""

    def __init__(self, env_id: str = "formation-v0", seed: int = 0) -> None:
        self.env, self.params = make(env_id)
        self._reset = jax.jit(self.env.reset)
        self._step = jax.jit(self.env.step)
        self._key = jax.random.PRNGKey(seed)
        self._state: EnvState | None = None
        self._needs_reset = True

    def _observation(self) -> dict[str, np.ndarray]:
        return {
            "agents_view": np.asarray(self._state.obs.agents_view, np.float32),
            "global_state": np.asarray(self._state.obs.global_state, np.float32),
            "action_mask": np.asarray(self._state.obs.action_mask),
        }

    def reset(self) -> dm_env.TimeStep:
        self._key, k = jax.random.split(self._key)
        self._state = self._reset(k, self.params)
        self._needs_reset = False
        return dm_env.restart(self._observation())

    def step(self, action) -> dm_env.TimeStep:
        if self._needs_reset:
            return self.reset()
        self._state = self._step(self._state, jnp.asarray(action, jnp.float32))
        s = self._state
        reward = np.asarray(s.reward, np.float32)
        if bool(s.done):
            self._needs_reset = True
            return dm_env.termination(reward, self._observation())
        if bool(s.truncated):
            self._needs_reset = True
            return dm_env.truncation(reward, self._observation())
        return dm_env.transition(reward, self._observation())

    def observation_spec(self):
        n = self.env.n_agents
        return {
            "agents_view": specs.Array((n, self.env.obs_size), np.float32, "agents_view"),
            "global_state": specs.Array((self.env.global_size,), np.float32, "global_state"),
            "action_mask": specs.Array((n,), np.bool_, "action_mask"),
        }

    def action_spec(self):
        return specs.BoundedArray((self.env.n_agents, 4), np.float32, -1.0, 1.0, "action")

    def reward_spec(self):
        return specs.Array((self.env.n_agents,), np.float32, "reward")
