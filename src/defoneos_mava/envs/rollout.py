"""Whole episodes in one jitted call, for tests, baselines and evaluation: every world runs
its episode to the end, then holds its final state."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from .core import EnvParams, EnvState, SwarmEnv

Policy = Callable[[EnvState, jax.Array], jax.Array]


def scripted(env: SwarmEnv) -> Policy:
    return lambda state, key: env.task.scripted_policy(state)


def uniform_random(env: SwarmEnv) -> Policy:
    return lambda state, key: jax.random.uniform(key, (env.n_agents, 4), minval=-1.0, maxval=1.0)


def run_episode(env: SwarmEnv, params: EnvParams, policy: Policy, key: jax.Array, ticks: int) -> EnvState:
    """One episode of at most ``ticks`` steps (pass ``int(params.episode_ticks)``). Step t's
    policy key is ``fold_in(policy_key, t)``. The loop stops when the episode ends (under vmap,
    when every world's has; a finished world holds its final state meanwhile)."""
    return run_episode_traced(env, params, policy, key, ticks, lambda acc, s: acc, ())[0]


def run_episode_traced(env: SwarmEnv, params: EnvParams, policy: Policy, key: jax.Array, ticks: int, fold: Callable[[Any, EnvState], Any], init: Any) -> tuple[EnvState, Any]:
    """``run_episode``, also folding every state of the episode (the first one included) into
    an accumulator: ``acc = fold(acc, state)`` (a trajectory digest, say). A finished world's
    accumulator stops changing with its state."""
    k_reset, k_policy = jax.random.split(key)
    state = env.reset(k_reset, params)

    def running(carry: tuple[EnvState, Any]) -> jax.Array:
        s = carry[0]
        return ~(s.done | s.truncated) & (s.step < ticks)

    def body(carry: tuple[EnvState, Any]) -> tuple[EnvState, Any]:
        s, acc = carry
        nxt = env.step(s, policy(s, jax.random.fold_in(k_policy, s.step)))
        return nxt, fold(acc, nxt)

    return jax.lax.while_loop(running, body, (state, fold(init, state)))


def run_episodes(env: SwarmEnv, params: EnvParams, policy: Policy, key: jax.Array, episodes: int) -> EnvState:
    """Final states of ``episodes`` seeded episodes; episode i uses ``fold_in(key, i)``."""
    ticks = int(params.episode_ticks)
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(episodes))
    # params goes in as an argument, not a constant: runs that differ only in parameter values
    # (a stage's, a test's variant) compile one program (and the persistent cache keeps it).
    batch = jax.jit(lambda p, ks: jax.vmap(lambda k: run_episode(env, p, policy, k, ticks))(ks))
    return batch(params, keys)
