"""The env's view of vehicles flown over MAVLink: the same observation the policy was trained
on, built by the env itself (``SwarmEnv.advance``) from drones rebuilt out of telemetry.

The episode is the scenario's seeded episode ``episode`` (keys as ``envs.rollout.run_episode``
splits them), so the mission (waypoints, formation slots, targets), the sensing noise and the
comms dropout are the ones the JAX episode with that seed draws. Only the physics is replaced:
each decision the drones' state comes from the vehicles instead of the simulator.

Approximations (docs/px4-sitl.md lists them too): the acceleration a drone "feels" is the
finite difference of its reported velocity over the decision period (PX4's estimator would
give the filtered specific force); gyro and accelerometer biases are zero (telemetry reports
estimates, not raw sensors); ``crashed`` comes from the simulator's own rules applied to the
reported drones (``with_crashes``: overlapping spheres, or reaching the ground while the last
two reports descend faster than the crash speed); rotor speeds and controller integrators are not reported and are left as reset made them (no
observation slot reads them).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..envs.core import TICK_S, EnvParams, EnvState, SwarmEnv
from ..sim import simulator as sim
from ..sim.collision import collisions
from ..sim.state import DroneState
from ..struct import replace


@dataclasses.dataclass(frozen=True)
class TelemetryDrones:
    """(N, k) arrays of what the vehicles report, in the mission's NED frame."""

    pos: np.ndarray  # (N, 3) m
    vel: np.ndarray  # (N, 3) m/s
    quat: np.ndarray  # (N, 4) w, x, y, z
    omega: np.ndarray  # (N, 3) rad/s body
    voltage: np.ndarray  # (N,) V
    soc: np.ndarray  # (N,) 0..1


def episode_keys(seed: int, episode: int) -> tuple[jax.Array, jax.Array]:
    """(reset key, policy key) of episode ``episode`` from ``seed``: the evaluation's rule."""
    k_reset, k_policy = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), episode))
    return k_reset, k_policy


GROUND_CONTACT_M = 0.1  # a reported height this close to the ground counts as touching it


@functools.lru_cache(maxsize=8)
def episode_functions(env: SwarmEnv) -> "EpisodeFunctions":
    """The jitted pieces of an episode, compiled once per env (the env's step is heavy to
    compile on a CPU, and the mirror and the JAX reference share every piece)."""
    return EpisodeFunctions(env)


def with_crashes(state: EnvState, drones: DroneState) -> DroneState:
    """The simulator's crash rules applied to reported drones (the sticky flag the env ends an
    episode on): spheres of two drones overlapping, or meeting the ground faster than the
    airframe's crash speed."""
    af = state.sim_params.airframe
    hit = collisions(drones.pos, af.collision_radius, jnp.ones_like(drones.crashed))
    # The ground stops a drone between two reports, so the descent rate that counts is the
    # larger of this report's and the previous one's (``state.sim`` holds the previous report).
    sink = jnp.maximum(drones.vel[:, 2], state.sim.vel[:, 2])
    impact = (drones.pos[:, 2] > -GROUND_CONTACT_M) & (sink > af.crash_speed)
    return replace(drones, crashed=state.sim.crashed | hit | impact)


class EpisodeFunctions:
    """``SwarmEnv.step`` is the physics tick followed by ``SwarmEnv.advance``; here the two
    halves are separate, so the mirror can run the second alone on telemetry while the JAX
    reference runs both (the same computation as ``env.step``, keys included)."""

    def __init__(self, env: SwarmEnv) -> None:
        self.env = env
        self.reset = jax.jit(env.reset)
        # The safety filter runs on the policy's setpoints before they fly (the env's step does
        # the same), and what it did goes into the state's safety costs.
        self.shield = jax.jit(env.shield)
        self.advance = jax.jit(lambda state, drones, shielded: env.advance(state, drones, None, shielded))
        self.advance_reported = jax.jit(lambda state, drones, shielded: env.advance(state, with_crashes(state, drones), None, shielded))
        sim_step = sim.make_step(env.sim_config)

        def physics(state: EnvState, command: jax.Array) -> DroneState:
            k_sim = jax.random.split(state.key, 6)[1]  # the key env.step gives the simulator
            return sim_step(state.sim_params, state.sim, command, k_sim)

        self.physics = jax.jit(physics)


class Mirror:
    """Holds the env state of the episode being flown and advances it from telemetry."""

    def __init__(self, env: SwarmEnv, params: EnvParams, seed: int = 0, episode: int = 0) -> None:
        if env.n_adversaries:
            raise NotImplementedError("families with adversaries need red's state from somewhere other than telemetry")
        self.env = env
        self.fns = episode_functions(env)
        k_reset, _ = episode_keys(seed, episode)
        self.state: EnvState = self.fns.reset(k_reset, params)
        self._last_vel: np.ndarray | None = None
        idle = self.fns.shield(self.state, jnp.zeros((env.n_agents, 4), jnp.float32))
        self.warm = self.fns.advance_reported(self.state, self.state.sim, idle)  # a later state, for warm-ups
        # Compile now, for the reset state and for the later ones (their types can differ in
        # weak typing), rather than at the first decisions of a flight.
        jax.block_until_ready(self.fns.advance_reported(self.warm, self.warm.sim, idle))

    def start_positions(self) -> np.ndarray:
        """(N, 3) where the episode starts each drone, mission NED."""
        return np.asarray(self.state.sim.pos[: self.env.n_agents], np.float64)

    def prime(self, t: TelemetryDrones) -> None:
        """The drones as the episode starts (the first acceleration is measured from here)."""
        self._last_vel = t.vel

    def advance(self, t: TelemetryDrones, shielded) -> EnvState:
        """One decision period (the env's 50 ms tick) later, with the drones as reported."""
        accel = np.zeros_like(t.vel) if self._last_vel is None else (t.vel - self._last_vel) / TICK_S
        self._last_vel = t.vel
        f = lambda a: jnp.asarray(a, jnp.float32)
        drones = replace(self.state.sim, pos=f(t.pos), vel=f(t.vel), quat=f(t.quat), omega=f(t.omega), accel=f(accel), voltage=f(t.voltage), soc=f(t.soc))
        self.state = self.fns.advance_reported(self.state, drones, shielded)
        return self.state

    @property
    def over(self) -> bool:
        return bool(self.state.done | self.state.truncated)
