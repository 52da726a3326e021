"""The faces of the functional env pass their ecosystems' own checkers and step correctly."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test

from defoneos_mava.envs.registry import REGISTRY, make
from defoneos_mava.struct import replace
from defoneos_mava.envs.wrappers import DmSwarmEnv, GymSwarmEnv, MavaAdapter, StepType, SwarmParallelEnv, SwarmVectorEnv


def test_gymnasium_check_env_passes_on_hover():
    check_env(GymSwarmEnv("hover-v0"), skip_render_check=True)


def test_gymnasium_vector_face_steps_and_autoresets():
    venv = SwarmVectorEnv("hover-v0", num_envs=4)
    venv.params = replace(venv.params, episode_ticks=jnp.int32(3))
    obs, _ = venv.reset(seed=1)
    assert obs.shape == (4, 120) and obs.dtype == np.float32
    for t in range(3):
        obs, reward, term, trunc, info = venv.step(np.zeros((4, 4), np.float32))
    assert trunc.all() and info["_final_obs"].all() and np.abs(info["final_obs"]).sum() > 0
    assert reward.shape == (4,)


# The face is one class over every id; the default run checks a one-team id and a two-team one
# (red slots, masked views), and the rest run with -m slow (each id is one compile of its step).
PETTINGZOO_DEFAULT = {"formation-v0", "bvr-v0"}


@pytest.mark.parametrize("env_id", [i if i in PETTINGZOO_DEFAULT else pytest.param(i, marks=pytest.mark.slow) for i in sorted(REGISTRY)])
def test_pettingzoo_parallel_api_test_passes(env_id):
    parallel_api_test(SwarmParallelEnv(env_id), num_cycles=200)


def test_pettingzoo_state_is_the_global_state():
    env = SwarmParallelEnv("formation-v0")
    env.reset(seed=0)
    assert env.state().shape == env.state_space.shape


def test_mava_adapter_jits_vmaps_and_marks_episode_ends():
    env, params = make("formation-v0")
    params = replace(params, episode_ticks=jnp.int32(4))
    adapter = MavaAdapter(env, params)
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    state, ts = jax.jit(jax.vmap(adapter.reset))(keys)
    assert (ts.step_type == StepType.FIRST).all()
    assert ts.observation.agents_view.shape == (3, *adapter.observation_spec()["agents_view"].shape)
    step = jax.jit(jax.vmap(adapter.step))
    for t in range(4):
        state, ts = step(state, jnp.zeros((3, 2, 4)))
    assert (ts.step_type == StepType.LAST).all()
    assert (ts.discount == 1.0).all()  # a time limit, not a termination: bootstrap
    assert ts.reward.shape == (3, *adapter.reward_spec().shape)


def test_dm_env_face_follows_its_specs_and_ends_episodes():
    env = DmSwarmEnv("hover-v0")
    env.params = replace(env.params, episode_ticks=jnp.int32(5))
    ts = env.reset()
    assert ts.first()
    for name, spec in env.observation_spec().items():
        spec.validate(ts.observation[name])
    action = np.zeros(env.action_spec().shape, np.float32)
    env.action_spec().validate(action)
    steps = 0
    while not ts.last():
        ts = env.step(action)
        env.reward_spec().validate(ts.reward)
        steps += 1
    assert steps == 5 and ts.discount == 1.0
    assert env.step(action).first()
