"""The patrol and escort families: their scripted baselines meet the success predicates and
random flight does not; each predicate fails for the reason it names (gaps left by a patrol
that stays put, a convoy hit when nobody scouts ahead or an IED is never marked); the signals
keep one structure from reset to step."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from defoneos_mava.envs.core import SwarmEnv
from defoneos_mava.envs.escort import Escort
from defoneos_mava.envs.patrol import along_polyline
from defoneos_mava.envs.registry import FIELD_SENSORS, make
from defoneos_mava.envs.rollout import run_episode, run_episodes, scripted
from defoneos_mava.sim.environment import perfect_sensors
from defoneos_mava.struct import replace

EPISODES = 200
IDS = ["patrol-v0", "escort-v0"]


def hover_in_place(env: SwarmEnv):
    return lambda state, key: jnp.zeros((env.n_agents, 4))


# The 200-episode scripted/random test for both ids is tests/test_envs.py's, over the registry.


def test_patrol_that_stays_put_leaves_gaps():
    env, params = make("patrol-v0")
    final = run_episodes(env, params, hover_in_place(env), jax.random.PRNGKey(3), 8)
    # Nobody crashed and every episode ran to the time limit: the failure is the gaps alone.
    assert not bool(jnp.any(final.done)) and int(final.metrics["crashes"].sum()) == 0
    assert not bool(jnp.any(final.success))
    assert bool(jnp.all(final.task.gaps > 0)) and bool(jnp.all(final.task.ever_visited.mean(axis=1) < 1.0))
    assert float(final.signals["max_age"].min()) > float(params.task.max_gap_s)


def test_patrol_one_drone_short_cannot_close_the_gaps():
    """At the baseline's cruise speed three drones revisit each checkpoint less often than
    ``max_gap_s`` asks: the team size matters."""
    env, params = make("patrol-v0")
    params = replace(params, team_mask=jnp.array([True, True, True, False]))
    final = run_episodes(env, params, scripted(env), jax.random.PRNGKey(4), 8)
    assert bool(jnp.all(final.task.ever_visited)) and int(final.metrics["crashes"].sum()) == 0
    assert bool(jnp.all(final.task.gaps > 0)) and not bool(jnp.any(final.success))


def test_escort_that_never_scouts_lets_the_convoy_be_hit():
    env, params = make("escort-v0")
    # The same escort, every slot 30 m behind the lead vehicle: a rear guard sees nothing ahead.
    rear_guard = replace(params, task=replace(params.task, slot_ahead=jnp.full((env.n_agents,), -30.0)))
    final = run_episodes(env, rear_guard, scripted(env), jax.random.PRNGKey(5), 16)
    assert int(final.metrics["crashes"].sum()) == 0
    assert bool(jnp.all(final.task.hit)) and bool(jnp.all(final.done)) and not bool(jnp.any(final.success))
    assert not bool(jnp.any(final.task.cleared))


def test_escort_with_an_ied_marks_it_and_fails_when_it_cannot():
    """The brochure's larger escort (6 drones, 2 ambush teams, 1 IED): the scripted escort marks
    the IED; with marking made impossible the convoy is hit, and the IED is what was never cleared."""
    env = SwarmEnv(Escort(6, n_threats=2, n_ieds=1), 6)
    params = env.default_params(wind_max=4.0, gust_std=0.5, sensors=perfect_sensors(**FIELD_SENSORS), comms_dropout=0.1, randomization=1.0)
    # The stage parameters are an argument of one compiled function: the two runs share it.
    keys = jax.random.split(jax.random.PRNGKey(6), 32)
    ticks = int(params.episode_ticks)
    fly = jax.jit(jax.vmap(lambda k, p: run_episode(env, p, scripted(env), k, ticks), in_axes=(0, None)))
    good = fly(keys, params)
    assert float(good.success.mean()) >= 0.9, float(good.success.mean())
    assert bool(jnp.all(good.task.cleared[good.success]))
    unmarkable = replace(params, task=replace(params.task, mark_ticks=jnp.int32(10**6)))
    bad = fly(keys, unmarkable)
    assert not bool(jnp.any(bad.success)) and bool(jnp.all(bad.task.hit))
    ied = np.asarray(bad.task.is_ied)
    assert not np.any(np.asarray(bad.task.cleared)[ied])


def test_along_polyline_interpolates_and_extends_the_end_segments():
    road = jnp.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    points, tangents = along_polyline(road, jnp.array([-5.0, 5.0, 15.0, 25.0]))
    np.testing.assert_allclose(points, [[-5.0, 0.0], [5.0, 0.0], [10.0, 5.0], [10.0, 15.0]], atol=1e-6)
    np.testing.assert_allclose(tangents, [[1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.0, 1.0]], atol=1e-6)
