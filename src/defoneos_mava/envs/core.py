"""The env interface: ``reset(key, params) -> EnvState`` and ``step(state, actions) -> EnvState``.

One env instance is one task family bound to a team size and airframe (static); everything that
varies by stage (wind, noise, dropout, team size through a mask, task difficulty) is data in an
``EnvParams`` pytree, carried in the state, so changing it never recompiles. ``truncated`` (the
time limit) and ``done`` (termination) are distinct so learners can bootstrap at time limits.

Actions are normalised to [-1, 1] per component and scaled to PX4's offboard velocity bounds
(vx, vy, vz in NED, yaw rate). Each step is one 50 ms control tick of the simulator.

Adversaries (the red team of the contested families) are drones in the same simulation: the
simulator flies ``n_agents + n_adversaries`` drones, blue first, so every array over drones that
a task sees (``drones``, ``meas``) has the red team at indices ``n_agents:``. Red is flown by the
task's scripted ``adversary_policy`` unless ``step`` is given ``adversary_actions`` (self-play:
a frozen snapshot acting on ``EnvState.opponent_obs``, red's own view in the same layout).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, ClassVar, Literal, Protocol, get_args

import jax
import jax.numpy as jnp

from ..sim import airframe as afm
from ..sim import simulator as sim
from ..sim.controller import VELOCITY_BOUNDS
from ..sim.environment import Measurement, SensorParams, calm_environment, perfect_sensors, sense
from ..sim.state import DroneState
from ..rewards.custom_api import SignalContext
from ..rewards.registry import BUILTIN_SIGNALS, RewardProgram
from ..struct import pytree_dataclass, replace
from . import observations as obs
from . import shield as safety
from . import signals as common

TICK_S = 0.05
EPISODE_S = 60.0
# Per-episode safety accumulators beside the return (docs/safety.md), and their dtypes.
SAFETY_METRICS = {
    "violations": jnp.int32, "interventions": jnp.int32, "intervention_size": jnp.float32,
    "shield_fallbacks": jnp.int32, "drone_ticks": jnp.int32,
}


def stage(name: str):
    """Label the operations of one part of a step (``env.<name>`` in XLA's op names), so a
    kernel trace (``bench profile --trace``) can say which part each kernel belongs to. A name
    changes no computation."""
    return jax.named_scope(f"env.{name}")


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
    adversary_mask: jax.Array  # (M,) bool: which red slots fly this stage
    episode_ticks: jax.Array  # () int32
    airspace: common.Airspace  # NOTAM ceiling, geofence, no-fly zones
    spawn_pos: jax.Array  # (N + M, 3) NED start positions a scenario fixes (blue first)
    spawn_fixed: jax.Array  # (N + M,) bool: use spawn_pos for this drone instead of the family's draw
    reward_weights: jax.Array  # (T,) one weight per term of the env's RewardProgram
    shield: safety.ShieldParams  # the safety filter (off for bare registered ids, docs/safety.md)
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
    opponent_obs: jax.Array  # (M, D) red's own view (tasks with opponent hooks), else (0, D)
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
    predicate, its per-step signals and its ten mission slots.

    Families with adversaries also define ``adversaries(params, task, drones, meas) -> (N, 80)``
    (blue's eight adversary slots, see ``adversary_block``) and
    ``adversary_policy(state) -> (M, 4)`` (red's scripted actions). Self-play families add
    ``opponent_mission`` and ``opponent_adversaries`` (the same two blocks from red's side), which
    makes the env fill ``EnvState.opponent_obs``; ``mirror_view``/``mirror_actions`` (turning
    red's view into the one blue would have, and actions back, so a blue snapshot can fly red);
    and ``outcome(params, task) -> () int`` (1 blue win, 0 draw, -1 loss) for the Elo records.
    A family with civilian zones defines ``keep_out_zones(params, task) -> (Z, 3)`` (centre N,
    E, radius m) for the safety shield and the ``in_civilian_zone`` cost.
    A family whose radios or GPS can be jammed defines
    ``interference(params, task, drones, meas, key) -> (meas, radio_ok (N,))``; one that carries
    a payload fills slots 100-119 with ``payload(params, task, drones) -> (N, 20)``.
    """

    name: str
    layout: str  # "obs_v1" or "obs_v2"
    # The per-step signals ``update`` returns, name -> meaning and unit: the names the reward
    # registry's expressions may read for this family (with the core's common signals).
    signals: ClassVar[dict[str, str]]
    # Signals that are hard-stop events (a rules-of-engagement breach): any tick on which one is
    # non-zero counts in the episode's ``hard_stops`` metric, and the gate fails a stage on it.
    hard_stop_signals: tuple[str, ...]

    def default_params(self) -> Any: ...

    def spawn(self, key: jax.Array, params: EnvParams) -> tuple[Any, jax.Array, jax.Array]:
        """(task state, start positions (N + M, 3), start yaws (N + M,)), blue first."""

    def update(self, params: EnvParams, task: Any, drones: DroneState, meas: Measurement, step: jax.Array, key: jax.Array) -> TaskStep:
        """Advance the task after a tick; ``key`` is for the task's own sensing noise."""

    def mission(self, params: EnvParams, task: Any, drones: DroneState, meas: Measurement, comms: "Comms") -> jax.Array:
        """(N, 10) mission slots, from what each drone knows (its own estimate, what it heard)."""

    def mission_global(self, params: EnvParams, task: Any, drones: DroneState) -> jax.Array:
        """(16,) mission summary for the centralised critic (true state)."""

    def scripted_policy(self, state: EnvState) -> jax.Array:
        """(N, 4) normalised actions of a hand-written baseline."""


PhysicsBackend = Literal["jax", "native", "fused"]
PHYSICS_BACKENDS: tuple[str, ...] = get_args(PhysicsBackend)  # the env's tick: simulator backends that step a batch of worlds


@dataclasses.dataclass(frozen=True)
class SwarmEnv:
    """A task family bound to a team and an airframe."""

    task: Task
    n_agents: int
    airframe: str = "strix"
    substeps: int = 10
    n_adversaries: int = 0
    adversary_airframe: str | None = None  # default: the blue airframe
    rewards: RewardProgram | None = None  # default: the project registry's program for the family
    # The physics backend of the tick: "jax" (XLA, per world), "native" (one compiled CPU vector
    # loop over the whole batch) or "fused" (one Pallas kernel per block of drones, for a GPU).
    # The kernels are tolerance-equal to "jax", not bit-equal, so a run and its replay must use
    # the same one. ``step`` on one world runs a kernel backend as a batch of one.
    physics: PhysicsBackend = "jax"

    @functools.cached_property
    def reward_program(self) -> RewardProgram:
        if self.rewards is not None:
            return self.rewards
        from .reward_binding import program_for

        return program_for(self.task)

    @property
    def n_drones(self) -> int:
        return self.n_agents + self.n_adversaries

    @property
    def sim_config(self) -> sim.SimConfig:
        return sim.SimConfig(n_drones=self.n_drones, substeps=self.substeps, backend=self.physics)

    @property
    def has_opponent_view(self) -> bool:
        return hasattr(self.task, "opponent_mission")

    @functools.cached_property
    def _nominal(self) -> tuple[sim.SimParams, afm.RandomizationRanges]:
        """The airframes' nominal parameters and randomisation ranges, read once per env (computed
        eagerly even when first asked for inside a trace, so no tracer is cached)."""
        blue = afm.load_airframe(self.airframe)
        red = afm.load_airframe(self.adversary_airframe or self.airframe)
        specs = [blue] * self.n_agents + [red] * self.n_adversaries
        with jax.ensure_compile_time_eval():
            return sim.make_params(self.sim_config, specs, dt=TICK_S), afm.randomization_ranges(specs)

    @property
    def obs_size(self) -> int:
        return obs.SIZES[self.task.layout]

    @property
    def global_size(self) -> int:
        return 16 * self.n_drones + 16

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
            adversary_mask=jnp.ones((self.n_adversaries,), bool),
            episode_ticks=jnp.int32(round(EPISODE_S / TICK_S)),
            airspace=common.open_airspace(),
            spawn_pos=jnp.zeros((self.n_drones, 3), jnp.float32),
            spawn_fixed=jnp.zeros((self.n_drones,), bool),
            reward_weights=jnp.asarray(self.reward_program.default_weights, jnp.float32),
            shield=safety.default_shield(enabled=False),
            task=self.task.default_params(),
        )
        for k, v in overrides.items():
            values[k] = v if k in ("sensors", "task", "airspace", "shield") else jnp.asarray(v, values[k].dtype)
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
        pos = jnp.where(params.spawn_fixed[:, None], params.spawn_pos, pos)
        # Drones outside this stage's teams wait far from the mission, 50 m apart (blue to the
        # east, red to the west), so they are never seen, never collide and never count; their
        # actions are forced to zero.
        lane = jnp.concatenate([jnp.arange(self.n_agents), -1.0 - jnp.arange(self.n_adversaries)])
        parked = jnp.stack([jnp.full((self.n_drones,), 1e4), 50.0 * lane, jnp.full((self.n_drones,), -20.0)], -1)
        pos = jnp.where(self._fly_mask(params)[:, None], pos, parked)
        drones = sim.init_state(sim_params, pos, yaw)
        meas = sense(sim_params.sensors, drones, k_sense)
        first = self.task.update(params, task, drones, meas, jnp.int32(0), jax.random.fold_in(k_sense, 1))
        meas, _ = self._interfere(params, first.task, drones, meas, jax.random.fold_in(k_sense, 2))
        meas_blue = self._blue(meas)
        comms = Comms(
            pos=jnp.broadcast_to(meas_blue.pos[None], (self.n_agents, self.n_agents, 3)),
            vel=jnp.broadcast_to(meas_blue.vel[None], (self.n_agents, self.n_agents, 3)),
            age=jnp.zeros((self.n_agents, self.n_agents)),
            link=jnp.ones((self.n_agents, self.n_agents), bool),
        )
        zero_n = jnp.zeros((self.n_agents,), jnp.float32)
        # The signals' structure must not change between reset and step (scan carries it).
        task = first.task
        signals = {**jax.tree_util.tree_map(jnp.zeros_like, first.signals), **common.zero_signals(self.n_agents)}
        signals.update({c.name: jnp.zeros_like(c.fn(self._signal_context(drones, self._blue(meas), task, params, jnp.int32(0)))) for c in self.reward_program.custom})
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
            opponent_obs=jnp.zeros((self.n_adversaries if self.has_opponent_view else 0, self.obs_size)),
            reward=zero_n,
            done=jnp.asarray(False),
            truncated=jnp.asarray(False),
            success=jnp.asarray(False),
            signals=signals,
            metrics={
                "return": jnp.float32(0.0), "crashes": jnp.int32(0), "hard_stops": jnp.int32(0), "outcome": jnp.int32(0),
                **{k: jnp.zeros((), v) for k, v in SAFETY_METRICS.items()},
                "reward_terms": jnp.zeros((len(self.reward_program.names),), jnp.float32),
                "signal_totals": {k: jnp.float32(0.0) for k in signals},
            },
            step=jnp.int32(0),
            key=k_next,
            params=params,
            info={},
        )
        state = self._observe_all(state, meas)
        return replace(state, info=episode_info(state, jnp.asarray(False)))

    def step(self, state: EnvState, actions: jax.Array, adversary_actions: jax.Array | None = None) -> EnvState:
        """One tick. ``actions`` (N, 4) fly blue; red flies ``adversary_actions`` (M, 4) when
        given, else the task's scripted adversary policy."""
        command = self.commands(state, actions, adversary_actions)
        return self._fly(state, command, self.shield(state, command[: self.n_agents]))

    def step_batch(self, states: EnvState, actions: jax.Array, adversary_actions: jax.Array | None = None) -> EnvState:
        """``step`` over a batch of worlds (the leading axis), equal to ``vmap(step)`` bit for
        bit. Under ``vmap`` the safety filter's projection (sequential sweeps over every
        constraint) runs for every drone on every tick, even where the shield is off or every
        setpoint already meets its constraints; here it runs only on ticks where some drone of
        some world needs it."""
        with stage("commands"):
            command = jax.vmap(self.commands)(states, actions, adversary_actions)
        blue = command[:, : self.n_agents]
        with stage("shield"):
            # The check alone costs as much as a task's update; where no world has the shield on
            # its answer is all False, so it runs only when some world does.
            needed = jax.lax.cond(
                jnp.any(states.params.shield.enabled),
                lambda: jax.vmap(lambda s, c: self._shield_call(safety.needs_projection, s, c))(states, blue),
                lambda: jnp.zeros(blue.shape[:-1], bool),
            )
            shielded = jax.lax.cond(jnp.any(needed), lambda c: jax.vmap(self.shield)(states, c), safety.unfiltered, blue)
        with stage("keys"):
            keys = jax.vmap(lambda k: jax.random.split(k, 6))(states.key)
        command = command.at[:, : self.n_agents].set(shielded.setpoint)
        with stage("physics"):
            drones = self._physics_batch(states.sim_params, states.sim, command, keys[:, 1])
        return jax.vmap(lambda s, d, k, sh: self.advance(s, d, self._after_keys(k), sh))(states, drones, keys, shielded)

    def commands(self, state: EnvState, actions: jax.Array, adversary_actions: jax.Array | None = None) -> jax.Array:
        """(N + M, 4) this tick's velocity setpoints in m/s, red's included (its scripted policy's
        unless ``adversary_actions`` are given), before the shield."""
        if self.n_adversaries:
            red = self.task.adversary_policy(state) if adversary_actions is None else adversary_actions
            actions = jnp.concatenate([actions, red], axis=0)
        flying = self._fly_mask(state.params) & ~state.sim.crashed
        actions = jnp.where(flying[:, None], jnp.clip(actions, -1.0, 1.0), 0.0)
        return actions * jnp.asarray(VELOCITY_BOUNDS)

    def _fly(self, state: EnvState, command: jax.Array, shielded: safety.ShieldResult) -> EnvState:
        """The physics tick on the shielded setpoints, then everything after it (``advance``)."""
        keys = jax.random.split(state.key, 6)
        command = command.at[: self.n_agents].set(shielded.setpoint)
        if self.physics == "jax":
            drones = sim.make_step(self.sim_config)(state.sim_params, state.sim, command, keys[1])
        else:  # the kernels step batches: this world as a batch of one
            one = lambda tree: jax.tree_util.tree_map(lambda x: x[None], tree)
            batch = self._physics_batch(one(state.sim_params), one(state.sim), one(command), one(keys[1]))
            drones = jax.tree_util.tree_map(lambda x: x[0], batch)
        return self.advance(state, drones, self._after_keys(keys), shielded)

    def _physics_batch(self, sim_params: sim.SimParams, drones: DroneState, command: jax.Array, keys: jax.Array) -> DroneState:
        """The physics tick of a batch of worlds (leading axis), each with its own parameters:
        ``vmap`` of the one-world tick for "jax", whole-batch kernels for "native" and "fused"."""
        return sim.make_batched_step(self.sim_config, params_batched=True)(sim_params, drones, command, keys)

    @staticmethod
    def _after_keys(keys: jax.Array) -> tuple[jax.Array, ...]:
        """``advance``'s keys from the tick's six: (next, sense, comms, task, jamming); the second
        is the physics'."""
        return keys[0], keys[2], keys[3], keys[4], keys[5]

    def advance(self, state: EnvState, drones: DroneState, keys: tuple[jax.Array, ...] | None = None, shielded: safety.ShieldResult | None = None) -> EnvState:
        """Everything a step does after the physics tick, given the drones that tick produced:
        sensing, the task, comms, signals, reward and observations. ``step`` calls it with the
        simulator's drones; the MAVLink adapter calls it with drones rebuilt from telemetry, so
        a policy flying a real vehicle sees the observation it was trained on. ``keys`` are
        (next key, sense, comms, task, jamming); by default split from ``state.key`` as ``step``
        does (the first of its six, the physics key, unused). ``shielded`` is what the safety
        filter did to this tick's setpoints (None: it did nothing, as when the adapter filtered
        them itself before sending)."""
        params = state.params
        if shielded is None:
            n = self.n_agents
            shielded = safety.ShieldResult(
                setpoint=jnp.zeros((n, 4)), intervened=jnp.zeros((n,), bool), correction=jnp.zeros((n,)), fallback=jnp.zeros((n,), bool),
            )
        if keys is None:
            key, _, k_sense, k_comms, k_task, k_jam = jax.random.split(state.key, 6)
        else:
            key, k_sense, k_comms, k_task, k_jam = keys
        with stage("sense"):
            meas = sense(state.sim_params.sensors, drones, k_sense)
        t = state.step + 1
        with stage("task"):
            out = self.task.update(params, state.task, drones, meas, t, k_task)
        with stage("interference"):
            meas, radio_ok = self._interfere(params, out.task, drones, meas, k_jam)
        with stage("comms"):
            comms = self._exchange(state.comms, self._blue(meas), radio_ok, params, k_comms)
        truncated = (t >= params.episode_ticks) & ~out.terminated
        done = out.terminated
        with stage("signals"):
            signals = self._all_signals(state, drones, meas, comms, out, t, done | truncated)
            signals.update(self._safety_signals(params, drones, out, signals, shielded))
        with stage("reward"):
            terms = self.reward_program.contributions(params.reward_weights, signals, params.team_mask, TICK_S)
            terms = jnp.where(params.team_mask[:, None], terms, 0.0)
            reward = jnp.sum(terms, axis=-1)
        with stage("metrics"):
            metrics = self._metrics(state, drones, out, signals, terms, reward, shielded)
        new = replace(
            state,
            sim=drones,
            task=out.task,
            comms=comms,
            reward=reward,
            done=done,
            truncated=truncated,
            success=out.success,
            signals={k: v for k, v in signals.items() if k not in BUILTIN_SIGNALS},
            metrics=metrics,
            step=t,
            key=key,
        )
        with stage("observe"):
            return self._observe_all(new, meas)

    def _metrics(self, state: EnvState, drones: DroneState, out: TaskStep, signals: dict, terms: jax.Array, reward: jax.Array, shielded: safety.ShieldResult) -> dict:
        """The episode's running totals after this tick (returned in ``info`` when it ends)."""
        params = state.params
        blue_crashed, was_crashed = drones.crashed[: self.n_agents], state.sim.crashed[: self.n_agents]
        new_crashes = jnp.sum((blue_crashed & ~was_crashed & params.team_mask).astype(jnp.int32))
        hard_stop = jnp.zeros((), bool)
        for name in getattr(self.task, "hard_stop_signals", ()):
            hard_stop = hard_stop | jnp.any(out.signals[name] > 0)
        flying_blue = (self._fly_mask(params) & ~state.sim.crashed)[: self.n_agents]  # the drones this tick flew
        return {
            "return": state.metrics["return"] + jnp.sum(reward),
            "crashes": state.metrics["crashes"] + new_crashes,
            "hard_stops": state.metrics["hard_stops"] + hard_stop.astype(jnp.int32),
            "outcome": self._outcome(params, out),
            # Safety costs, apart from the reward (Safety-Gymnasium): ticks with a violation by
            # any blue drone; drone-ticks the shield changed a setpoint, and by how much in all.
            "violations": state.metrics["violations"] + jnp.any(signals["cost"] > 0).astype(jnp.int32),
            "interventions": state.metrics["interventions"] + jnp.sum(shielded.intervened).astype(jnp.int32),
            "intervention_size": state.metrics["intervention_size"] + jnp.sum(shielded.correction),
            "shield_fallbacks": state.metrics["shield_fallbacks"] + jnp.sum(shielded.fallback).astype(jnp.int32),
            "drone_ticks": state.metrics["drone_ticks"] + jnp.sum(flying_blue).astype(jnp.int32),
            "reward_terms": state.metrics["reward_terms"] + jnp.sum(terms, axis=0),
            # Each signal summed over the episode (and over the team's drones): what scenario
            # success criteria such as ``total.capture`` read.
            "signal_totals": {k: state.metrics["signal_totals"][k] + jnp.sum(jnp.where(params.team_mask, signals[k], 0.0) if jnp.ndim(signals[k]) else signals[k]) for k in state.metrics["signal_totals"]},
        }

    # -- signals -----------------------------------------------------------------------------

    def _signal_context(self, drones: DroneState, meas_blue: Measurement, task: Any, params: EnvParams, step: jax.Array) -> SignalContext:
        return SignalContext(drones=drones, meas=meas_blue, task=task, params=params, step=step, n_agents=self.n_agents)

    def _all_signals(self, state: EnvState, drones: DroneState, meas: Measurement, comms: "Comms", out: TaskStep, t: jax.Array, ended: jax.Array) -> dict:
        """The family's signals, the core's common ones, the custom ones and the built-ins."""
        params, n = state.params, self.n_agents
        blue = self._blue(meas)
        signals = dict(out.signals)
        signals.update(common.common_signals(
            state.sim, drones, state.sim_params.airframe, params.airspace, blue.pos_valid,
            state.comms.age, comms.link, params.team_mask, state.signals,
        ))
        ctx = self._signal_context(drones, blue, out.task, params, t)
        signals.update({c.name: c.fn(ctx) for c in self.reward_program.custom})
        signals.update({
            "elapsed_seconds": t.astype(jnp.float32) * TICK_S,
            "max_seconds": params.episode_ticks.astype(jnp.float32) * TICK_S,
            "episode_end": ended.astype(jnp.float32),
            "success": out.success.astype(jnp.float32),
        })
        return signals

    def shield(self, state: EnvState, setpoints: jax.Array) -> safety.ShieldResult:
        """Blue's velocity setpoints (N, 4) in m/s through the safety filter, from ``state``. It
        sits where PX4 receives the setpoint (red is the opponent, not ours to filter); ``step``
        calls it, and so does the MAVLink adapter before it sends a setpoint."""
        return self._shield_call(safety.filter_setpoints, state, setpoints)

    def _shield_call(self, fn, state: EnvState, setpoints: jax.Array):
        """``fn`` (the filter, or its check) on blue's state and ``setpoints``."""
        n = self.n_agents
        flying = (self._fly_mask(state.params) & ~state.sim.crashed)[:n]
        return fn(state.params.shield, state.params.airspace, self.keep_out(state.params, state.task), state.sim.pos[:n], state.sim.vel[:n], flying, setpoints)

    def keep_out(self, params: EnvParams, task: Any) -> jax.Array:
        """(Z, 3) the family's civilian zones (centre N, E, radius), (0, 3) when it has none."""
        if hasattr(self.task, "keep_out_zones"):
            return self.task.keep_out_zones(params, task)
        return jnp.zeros((0, 3), jnp.float32)

    def _safety_signals(self, params: EnvParams, drones: DroneState, out: TaskStep, signals: dict, shielded: safety.ShieldResult) -> dict:
        """The cost signals (breaches, whether the shield was on or not) and what the shield did.
        The breaches are never masked by the shield: a hard-stop term still fires on one."""
        n, mask = self.n_agents, params.team_mask
        pos = drones.pos[:n]
        flying = mask & ~drones.crashed[:n]
        f32 = lambda x: jnp.where(mask, x, False).astype(jnp.float32)
        separation = f32(safety.separation_breach(pos, flying, params.shield.min_separation))
        civilian = f32(safety.in_circles(pos, self.keep_out(params, out.task)))
        cost = separation + civilian
        for name in ("above_ceiling", "outside_geofence", "in_no_fly", "friendly_collision", "terrain_collision"):
            cost = cost + signals[name]
        for name in getattr(self.task, "hard_stop_signals", ()):
            if jnp.ndim(signals[name]) == 1:
                cost = cost + jnp.where(mask, signals[name], 0.0)
        return {
            "separation_breach": separation,
            "in_civilian_zone": civilian,
            "cost": cost,
            "shield_intervened": f32(shielded.intervened),
            "shield_correction": jnp.where(mask, shielded.correction, 0.0),
            "shield_fallback": f32(shielded.fallback),
        }

    # -- teams -------------------------------------------------------------------------------

    def _fly_mask(self, params: EnvParams) -> jax.Array:
        """(N + M,) the drones that take part this stage."""
        return jnp.concatenate([params.team_mask, params.adversary_mask])

    def _blue(self, tree: Any) -> Any:
        return jax.tree_util.tree_map(lambda a: a[: self.n_agents], tree)

    def _red(self, tree: Any) -> Any:
        return jax.tree_util.tree_map(lambda a: a[self.n_agents :], tree)

    def _outcome(self, params: EnvParams, out: TaskStep) -> jax.Array:
        """() int32 for self-play records: 1 win, 0 draw, -1 loss as the task scores the game so
        far (its ``outcome`` hook); families without one count success as a win, else a draw."""
        if hasattr(self.task, "outcome"):
            return jnp.asarray(self.task.outcome(params, out.task), jnp.int32)
        return out.success.astype(jnp.int32)

    def _interfere(self, params: EnvParams, task: Any, drones: DroneState, meas: Measurement, key: jax.Array) -> tuple[Measurement, jax.Array]:
        """The task's jamming and spoofing of what blue senses and hears (if it models any)."""
        if hasattr(self.task, "interference"):
            return self.task.interference(params, task, drones, meas, key)
        return meas, jnp.ones((self.n_agents,), bool)

    # -- observations ------------------------------------------------------------------------

    def _exchange(self, comms: Comms, meas: Measurement, radio_ok: jax.Array, params: EnvParams, key: jax.Array) -> Comms:
        """Blue's reports: a link works when neither end is jammed and the packet is not lost."""
        n = self.n_agents
        heard = (jax.random.uniform(key, (n, n)) >= params.comms_dropout) & radio_ok[:, None] & radio_ok[None, :]
        heard = heard | jnp.eye(n, dtype=bool)
        link = heard & params.team_mask[None, :]
        pos = jnp.where(link[..., None], meas.pos[None], comms.pos)
        vel = jnp.where(link[..., None], meas.vel[None], comms.vel)
        age = jnp.where(link, 0.0, comms.age + TICK_S)
        return Comms(pos=pos, vel=vel, age=age, link=link)

    def _observe_all(self, state: EnvState, meas: Measurement) -> EnvState:
        state = replace(state, obs=self._observe(state, meas))
        if self.has_opponent_view:
            state = replace(state, opponent_obs=self._observe_opponent(state, meas))
        return state

    def _own(self, state: EnvState, meas: Measurement, team: slice, comms_health: jax.Array) -> jax.Array:
        drones, af = state.sim, state.sim_params.airframe
        time_left = 1.0 - state.step / state.params.episode_ticks
        v_full = (af.cells * af.cell_v_full)[team]
        return obs.own_block(meas, -drones.pos[team, 2], time_left, drones.crashed[team], comms_health, v_full)

    def _observe(self, state: EnvState, meas: Measurement) -> Observation:
        params, drones = state.params, state.sim
        n = self.n_agents
        blue = self._blue(meas)
        others = params.team_mask[None, :] & ~jnp.eye(n, dtype=bool)
        teammates = jnp.maximum(jnp.sum(others, axis=1), 1)
        comms_health = jnp.sum(state.comms.link & others, axis=1) / teammates
        own = self._own(state, blue, slice(0, n), comms_health)
        # Each drone sees its teammates as last heard over comms (its own row of the table).
        rel_pos = state.comms.pos - blue.pos[:, None, :]
        rel_vel = state.comms.vel - blue.vel[:, None, :]
        if n == 1:  # no teammates: every slot is empty, as nearest_block would find
            neighbours = jnp.zeros((1, obs.NEIGHBOURS * obs.NEIGHBOUR_WIDTH), jnp.float32)
        else:
            neighbours = obs.nearest_block(
                rel_pos, rel_vel, others, state.comms.link.astype(jnp.float32), jnp.minimum(state.comms.age, 10.0), obs.NEIGHBOURS
            )
        # Every computed block materialised (obs.materialised); the constant ones stay zeros.
        mission = obs.materialised(self.task.mission(params, state.task, drones, meas, state.comms))
        payload = obs.materialised(self.task.payload(params, state.task, drones)) if hasattr(self.task, "payload") else jnp.zeros((n, obs.PAYLOAD_WIDTH))
        parts = [own, neighbours, mission, payload]
        if self.task.layout == "obs_v2":
            parts.append(self.task.adversaries(params, state.task, drones, meas))
        view = jnp.concatenate(parts, axis=-1)
        view = jnp.where(params.team_mask[:, None], view, 0.0)
        return Observation(
            agents_view=view,
            global_state=self._global_state(state),
            action_mask=params.team_mask & ~drones.crashed[:n],
            step_count=state.step,
        )

    def _observe_opponent(self, state: EnvState, meas: Measurement) -> jax.Array:
        """(M, D) red's view in blue's layout: red hears its own team perfectly (the contest is
        symmetric in everything but who learns)."""
        params, drones = state.params, state.sim
        n, m = self.n_agents, self.n_adversaries
        red = self._red(meas)
        others = params.adversary_mask[None, :] & ~jnp.eye(m, dtype=bool)
        own = self._own(state, red, slice(n, n + m), jnp.ones((m,)))
        rel_pos = red.pos[None, :, :] - red.pos[:, None, :]
        rel_vel = red.vel[None, :, :] - red.vel[:, None, :]
        neighbours = obs.nearest_block(rel_pos, rel_vel, others, jnp.ones((m, m)), jnp.zeros((m, m)), obs.NEIGHBOURS)
        mission = obs.materialised(self.task.opponent_mission(params, state.task, drones, meas))
        adversaries = self.task.opponent_adversaries(params, state.task, drones, meas)
        view = jnp.concatenate([own, neighbours, mission, jnp.zeros((m, obs.PAYLOAD_WIDTH)), adversaries], axis=-1)
        return jnp.where(params.adversary_mask[:, None], view, 0.0)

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
                self._fly_mask(state.params)[:, None].astype(jnp.float32),
            ],
            axis=-1,
        )
        per_agent = jnp.where(self._fly_mask(state.params)[:, None], per_agent, 0.0)
        return jnp.concatenate([per_agent.reshape(-1), self.task.mission_global(state.params, state.task, d)])


def adversary_block(rel: jax.Array, relv: jax.Array, detected: jax.Array, identified: jax.Array, progress: jax.Array) -> jax.Array:
    """(N, 80): the eight nearest detected adversaries, from relative positions and velocities
    (N, M, 3) and per-pair detection, identification and capture progress (N, M)."""
    return obs.nearest_block(rel, relv, detected, identified.astype(jnp.float32), progress.astype(jnp.float32), obs.ADVERSARIES)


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
        "episode_hard_stops": z(state.metrics["hard_stops"]),
        "episode_outcome": z(state.metrics["outcome"]),
        "episode_reward_terms": z(state.metrics["reward_terms"]),
        **{f"episode_{k}": z(state.metrics[k]) for k in SAFETY_METRICS},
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

    def step(self, state: EnvState, actions: jax.Array, adversary_actions: jax.Array | None = None) -> EnvState:
        nxt = self.env.step(state, actions, adversary_actions)
        over = nxt.done | nxt.truncated
        fresh = self.env.reset(nxt.key, nxt.params)
        return self._restarted(nxt, over, jax.tree_util.tree_map(lambda a, b: jnp.where(over, a, b), fresh, nxt))

    def step_batch(self, states: EnvState, actions: jax.Array, adversary_actions: jax.Array | None = None) -> EnvState:
        """``step`` over a batch of worlds (the leading axis), equal to ``vmap(step)`` bit for
        bit, on ``SwarmEnv.step_batch``. Under ``vmap`` the reset is computed for every world on
        every tick and then discarded where no episode ended; here it runs only on the ticks
        where some world's episode ended, which most ticks are not."""
        nxt = self.env.step_batch(states, actions, adversary_actions)
        with stage("autoreset"):  # the check, the resets where episodes ended, and the finished episodes' results
            over = nxt.done | nxt.truncated

            def with_resets(carry: tuple[jax.Array, EnvState]) -> tuple[jax.Array, EnvState]:
                _, n = carry
                fresh = jax.vmap(self.env.reset)(n.key, n.params)
                started = jax.tree_util.tree_map(lambda a, b: jnp.where(over.reshape(over.shape + (1,) * (a.ndim - 1)), a, b), fresh, n)
                return jnp.bool_(False), jax.vmap(self._restarted)(n, over, started)

            # Where no episode ended in any world, the stepped state is the result, and every
            # result in ``info`` is zero (as ``episode_info`` makes it where none ended). A
            # ``while_loop`` that runs the resets at most once, rather than a ``lax.cond``, lets
            # that case hand the stepped state's buffers through in place: a cond's branch
            # copies each array it returns unchanged, and on a GPU those copies of the
            # observations were a tenth of a ``hover-v0`` step.
            info = jax.eval_shape(lambda n: jax.vmap(self._restarted)(n, over, n).info, nxt)
            quiet = replace(nxt, info=jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), info))
            return jax.lax.while_loop(lambda carry: carry[0], with_resets, (jnp.any(over), quiet))[1]

    @staticmethod
    def _restarted(nxt: EnvState, over: jax.Array, started: EnvState) -> EnvState:
        """The new episode's state where one ended (else the stepped one), carrying the finished
        step's reward, flags and signals and the finished episode's results in ``info``."""
        return replace(
            started,
            reward=nxt.reward,
            done=nxt.done,
            truncated=nxt.truncated,
            success=nxt.success,
            signals=nxt.signals,
            info=episode_info(nxt, over),
        )
