"""The env interface: ``reset(key, params) -> EnvState`` and ``step(state, actions) -> EnvState``.

One env instance is one task family bound to a team size and airframe (static); everything that
varies by stage (wind, noise, dropout, team size through a mask, task difficulty) is data in an
``EnvParams`` pytree, carried in the state, so changing it never recompiles. ``truncated`` (the
time limit) and ``done`` (termination) are distinct so learners can bootstrap at time limits.

Actions are normalised to [-1, 1] per component and scaled to PX4's offboard velocity bounds
(vx, vy, vz in NED, yaw rate). Each step is one 50 ms control tick of the simulator.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Protocol

import jax
import jax.numpy as jnp

from ..sim import airframe as afm
from ..sim import simulator as sim
from ..sim.controller import VELOCITY_BOUNDS
from ..sim.environment import EnvironmentParams, Measurement, SensorParams, calm_environment, perfect_sensors, sense
from ..sim.state import DroneState
from ..struct import pytree_dataclass, replace
from . import observations as obs

TICK_S = 0.05
EPISODE_S = 60.0


def velocity_action(vel: jax.Array) -> jax.Array:
    """(N, 4) normalised actions for velocity setpoints ``vel`` (N, 3) in m/s, zero yaw rate:
    the inverse of the scaling ``SwarmEnv.step`` applies (scripted baselines use it)."""
    return jnp.concatenate([vel, jnp.zeros((vel.shape[0], 1), vel.dtype)], axis=-1) / jnp.asarray(VELOCITY_BOUNDS)


@pytree_dataclass
class EnvParams:
    """Stage-dependent quantities, all traced."""

    wind_max: jax.Array  # () m/s: mean wind speed drawn in [0, wind_max], direction uniform
    gust_std: jax.Array  # () m/s
    sensors: SensorParams
    gyro_bias_walk: jax.Array  # () rad/s/sqrt(s)
    accel_bias_walk: jax.Array  # () m/s^2/sqrt(s)
    comms_dropout: jax.Array  # () probability a neighbour's report is lost in a tick
    randomization: jax.Array  # () scale of the airframes' randomisation ranges (0 = nominal)
    team_mask: jax.Array  # (N,) bool: which agent slots fly this stage
    episode_ticks: jax.Array  # () int32
    task: Any  # the family's own parameters


@pytree_dataclass
class Observation:
    agents_view: jax.Array  # (N, 120 or 200)
    global_state: jax.Array  # (G,) for the centralised critic
    action_mask: jax.Array  # (N,) bool: the agent is flying (active and not crashed)
    step_count: jax.Array  # () int32


@pytree_dataclass
class Comms:
    """What each drone last heard from each other drone (positions, velocities as reported)."""

    pos: jax.Array  # (N, N, 3)
    vel: jax.Array  # (N, N, 3)
    age: jax.Array  # (N, N) s since the last report
    link: jax.Array  # (N, N) bool: heard this tick


@pytree_dataclass
class EnvState:
    sim: DroneState
    sim_params: sim.SimParams  # this episode's draw (airframes, wind)
    task: Any
    comms: Comms
    obs: Observation
    reward: jax.Array  # (N,)
    done: jax.Array  # () bool: terminated (success, failure or hard stop)
    truncated: jax.Array  # () bool: time limit
    success: jax.Array  # () bool: the family's success predicate, final when done | truncated
    signals: dict  # per-step signals, name -> (N,) or (); rewards and metrics are made from these
    metrics: dict  # episode accumulators, name -> ()
    step: jax.Array  # () int32
    key: jax.Array
    params: EnvParams
    info: dict  # AutoReset: the finished episode's last observation and results, else zeros


@pytree_dataclass
class TaskStep:
    """What a task family reports after each tick."""

    task: Any  # new task state
    signals: dict
    terminated: jax.Array  # () bool
    success: jax.Array  # () bool


class Task(Protocol):
    """A task family. Each lives in its own module under ``envs/`` and documents its success
    predicate, its per-step signals and its ten mission slots."""

    name: str
    layout: str  # "obs_v1" or "obs_v2"

    def default_params(self) -> Any: ...

    def spawn(self, key: jax.Array, params: EnvParams) -> tuple[Any, jax.Array, jax.Array]:
        """(task state, start positions (N, 3), start yaws (N,))."""

    def update(self, params: EnvParams, task: Any, drones: DroneState, meas: Measurement, step: jax.Array, key: jax.Array) -> TaskStep:
        """Advance the task after a tick; ``key`` is for the task's own sensing noise."""

    def mission(self, params: EnvParams, task: Any, drones: DroneState, meas: Measurement, comms: "Comms") -> jax.Array:
        """(N, 10) mission slots, from what each drone knows (its own estimate, what it heard)."""

    def mission_global(self, params: EnvParams, task: Any, drones: DroneState) -> jax.Array:
        """(16,) mission summary for the centralised critic (true state)."""

    def reward(self, params: EnvParams, signals: dict) -> jax.Array:
        """(N,) default shaping until the reward registry (issue #5) compiles it from YAML."""

    def scripted_policy(self, state: EnvState) -> jax.Array:
        """(N, 4) normalised actions of a hand-written baseline."""


@dataclasses.dataclass(frozen=True)
class SwarmEnv:
    """A task family bound to a team and an airframe."""

    task: Task
    n_agents: int
    airframe: str = "strix"
    substeps: int = 10

    @property
    def sim_config(self) -> sim.SimConfig:
        return sim.SimConfig(n_drones=self.n_agents, substeps=self.substeps)

    @functools.cached_property
    def _nominal(self) -> tuple[sim.SimParams, afm.RandomizationRanges]:
        """The airframes' nominal parameters and randomisation ranges, read once per env (computed
        eagerly even when first asked for inside a trace, so no tracer is cached)."""
        spec = afm.load_airframe(self.airframe)
        with jax.ensure_compile_time_eval():
            return sim.make_params(self.sim_config, [spec] * self.n_agents, dt=TICK_S), afm.randomization_ranges([spec] * self.n_agents)

    @property
    def obs_size(self) -> int:
        return obs.SIZES[self.task.layout]

    @property
    def global_size(self) -> int:
        return 16 * self.n_agents + 16

    def default_params(self, **overrides: Any) -> EnvParams:
        values = dict(
            wind_max=jnp.float32(0.0),
            gust_std=jnp.float32(0.0),
            sensors=perfect_sensors(),
            gyro_bias_walk=jnp.float32(0.0),
            accel_bias_walk=jnp.float32(0.0),
            comms_dropout=jnp.float32(0.0),
            randomization=jnp.float32(0.0),
            team_mask=jnp.ones((self.n_agents,), bool),
            episode_ticks=jnp.int32(round(EPISODE_S / TICK_S)),
            task=self.task.default_params(),
        )
        for k, v in overrides.items():
            values[k] = v if k in ("sensors", "task") else jnp.asarray(v, values[k].dtype)
        return EnvParams(**values)

    # -- the functional API ----------------------------------------------------------------

    def reset(self, key: jax.Array, params: EnvParams | None = None) -> EnvState:
        params = self.default_params() if params is None else params
        k_air, k_wind, k_dir, k_task, k_sense, k_next = jax.random.split(key, 6)
        nominal, ranges = self._nominal
        scaled = jax.tree_util.tree_map(lambda r: r * params.randomization, ranges)
        speed = jax.random.uniform(k_wind, (), maxval=1.0) * params.wind_max
        heading = jax.random.uniform(k_dir, (), maxval=2 * jnp.pi)
        environment = calm_environment(
            wind_mean=jnp.stack([speed * jnp.cos(heading), speed * jnp.sin(heading), 0.0]),
            gust_std=params.gust_std,
            gyro_bias_walk=params.gyro_bias_walk,
            accel_bias_walk=params.accel_bias_walk,
        )
        sim_params = replace(
            nominal,
            airframe=afm.randomize(nominal.airframe, scaled, k_air),
            environment=environment,
            sensors=params.sensors,
        )
        task, pos, yaw = self.task.spawn(k_task, params)
        # Drones outside this stage's team wait far from the mission, 50 m apart, so they are
        # never seen, never collide and never count; their actions are forced to zero.
        parked = jnp.stack([jnp.full((self.n_agents,), 1e4), 50.0 * jnp.arange(self.n_agents), jnp.full((self.n_agents,), -20.0)], -1)
        pos = jnp.where(params.team_mask[:, None], pos, parked)
        drones = sim.init_state(sim_params, pos, yaw)
        meas = sense(sim_params.sensors, drones, k_sense)
        comms = Comms(
            pos=jnp.broadcast_to(meas.pos[None], (self.n_agents, self.n_agents, 3)),
            vel=jnp.broadcast_to(meas.vel[None], (self.n_agents, self.n_agents, 3)),
            age=jnp.zeros((self.n_agents, self.n_agents)),
            link=jnp.ones((self.n_agents, self.n_agents), bool),
        )
        zero_n = jnp.zeros((self.n_agents,), jnp.float32)
        # The signals' structure must not change between reset and step (scan carries it).
        first = self.task.update(params, task, drones, meas, jnp.int32(0), jax.random.fold_in(k_sense, 1))
        task = first.task
        signals = jax.tree_util.tree_map(jnp.zeros_like, first.signals)
        state = EnvState(
            sim=drones,
            sim_params=sim_params,
            task=task,
            comms=comms,
            obs=Observation(
                agents_view=jnp.zeros((self.n_agents, self.obs_size)),
                global_state=jnp.zeros((self.global_size,)),
                action_mask=params.team_mask,
                step_count=jnp.int32(0),
            ),
            reward=zero_n,
            done=jnp.asarray(False),
            truncated=jnp.asarray(False),
            success=jnp.asarray(False),
            signals=signals,
            metrics={"return": jnp.float32(0.0), "crashes": jnp.int32(0)},
            step=jnp.int32(0),
            key=k_next,
            params=params,
            info={},
        )
        state = replace(state, obs=self._observe(state, meas))
        return replace(state, info=episode_info(state, jnp.asarray(False)))

    def step(self, state: EnvState, actions: jax.Array) -> EnvState:
        params = state.params
        key, k_sim, k_sense, k_comms, k_task = jax.random.split(state.key, 5)
        flying = params.team_mask & ~state.sim.crashed
        actions = jnp.where(flying[:, None], jnp.clip(actions, -1.0, 1.0), 0.0)
        command = actions * jnp.asarray(VELOCITY_BOUNDS)
        step_fn = sim.make_step(self.sim_config)
        drones = step_fn(state.sim_params, state.sim, command, k_sim)
        meas = sense(state.sim_params.sensors, drones, k_sense)
        comms = self._exchange(state.comms, meas, params, k_comms)
        t = state.step + 1
        out = self.task.update(params, state.task, drones, meas, t, k_task)
        truncated = (t >= params.episode_ticks) & ~out.terminated
        done = out.terminated
        reward = jnp.where(params.team_mask, self.task.reward(params, out.signals), 0.0)
        new_crashes = jnp.sum((drones.crashed & ~state.sim.crashed & params.team_mask).astype(jnp.int32))
        metrics = {"return": state.metrics["return"] + jnp.sum(reward), "crashes": state.metrics["crashes"] + new_crashes}
        new = replace(
            state,
            sim=drones,
            task=out.task,
            comms=comms,
            reward=reward,
            done=done,
            truncated=truncated,
            success=out.success,
            signals=out.signals,
            metrics=metrics,
            step=t,
            key=key,
        )
        return replace(new, obs=self._observe(new, meas))

    # -- observations ------------------------------------------------------------------------

    def _exchange(self, comms: Comms, meas: Measurement, params: EnvParams, key: jax.Array) -> Comms:
        n = self.n_agents
        heard = jax.random.uniform(key, (n, n)) >= params.comms_dropout
        heard = heard | jnp.eye(n, dtype=bool)
        link = heard & params.team_mask[None, :]
        pos = jnp.where(link[..., None], meas.pos[None], comms.pos)
        vel = jnp.where(link[..., None], meas.vel[None], comms.vel)
        age = jnp.where(link, 0.0, comms.age + TICK_S)
        return Comms(pos=pos, vel=vel, age=age, link=link)

    def _observe(self, state: EnvState, meas: Measurement) -> jax.Array:
        params, drones = state.params, state.sim
        n = self.n_agents
        af = state.sim_params.airframe
        others = params.team_mask[None, :] & ~jnp.eye(n, dtype=bool)
        teammates = jnp.maximum(jnp.sum(others, axis=1), 1)
        comms_health = jnp.sum(state.comms.link & others, axis=1) / teammates
        time_left = 1.0 - state.step / params.episode_ticks
        own = obs.own_block(meas, -drones.pos[:, 2], time_left, drones.crashed, comms_health, af.cells * af.cell_v_full)
        # Each drone sees its teammates as last heard over comms (its own row of the table).
        rel_pos = state.comms.pos - meas.pos[:, None, :]
        rel_vel = state.comms.vel - meas.vel[:, None, :]
        neighbours = obs.nearest_block(
            rel_pos, rel_vel, others, state.comms.link.astype(jnp.float32), jnp.minimum(state.comms.age, 10.0), obs.NEIGHBOURS
        )
        mission = self.task.mission(params, state.task, drones, meas, state.comms)
        payload = jnp.zeros((n, obs.PAYLOAD_WIDTH))
        parts = [own, neighbours, mission, payload]
        if self.task.layout == "obs_v2":
            parts.append(self.task.adversaries(params, state.task, drones, meas))
        view = jnp.concatenate(parts, axis=-1)
        view = jnp.where(params.team_mask[:, None], view, 0.0)
        return Observation(
            agents_view=view,
            global_state=self._global_state(state),
            action_mask=params.team_mask & ~drones.crashed,
            step_count=state.step,
        )

    def _global_state(self, state: EnvState) -> jax.Array:
        d = state.sim
        per_agent = jnp.concatenate(
            [
                d.pos / obs.POS_SCALE,
                d.vel / obs.VEL_SCALE,
                d.quat,
                d.omega / obs.RATE_SCALE,
                d.soc[:, None],
                d.crashed[:, None].astype(jnp.float32),
                state.params.team_mask[:, None].astype(jnp.float32),
            ],
            axis=-1,
        )
        per_agent = jnp.where(state.params.team_mask[:, None], per_agent, 0.0)
        return jnp.concatenate([per_agent.reshape(-1), self.task.mission_global(state.params, state.task, d)])


def episode_info(state: EnvState, finished: jax.Array) -> dict:
    """What AutoReset keeps of an episode that ended: its last observation (to bootstrap the
    value at a time limit), its results, and whether one ended at all this step."""
    z = lambda x: jnp.where(finished, x, jnp.zeros_like(x))
    return {
        "episode_finished": finished,
        "final_agents_view": z(state.obs.agents_view),
        "final_global_state": z(state.obs.global_state),
        "episode_return": z(state.metrics["return"]),
        "episode_crashes": z(state.metrics["crashes"]),
        "episode_success": finished & state.success,
        "episode_length": z(state.step),
    }


@dataclasses.dataclass(frozen=True)
class AutoReset:
    """Starts a new episode (same params, next key) in the step after which one ended.

    The returned state is the new episode's first state, but ``reward``, ``done``,
    ``truncated``, ``success`` and ``signals`` are the finished step's, and ``info`` holds the
    finished episode's final observation and results.
    """

    env: SwarmEnv

    def reset(self, key: jax.Array, params: EnvParams | None = None) -> EnvState:
        return self.env.reset(key, params)

    def step(self, state: EnvState, actions: jax.Array) -> EnvState:
        nxt = self.env.step(state, actions)
        over = nxt.done | nxt.truncated
        fresh = self.env.reset(nxt.key, nxt.params)
        out = jax.tree_util.tree_map(lambda a, b: jnp.where(over, a, b), fresh, nxt)
        return replace(
            out,
            reward=nxt.reward,
            done=nxt.done,
            truncated=nxt.truncated,
            success=nxt.success,
            signals=nxt.signals,
            info=episode_info(nxt, over),
        )
