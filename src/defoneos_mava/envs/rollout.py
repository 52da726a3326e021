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
    accumulator stops changing with its state. It is ``run_batch_traced`` with a batch of one,
    so a lone episode flies the evaluation's own loop."""
    return jax.tree_util.tree_map(lambda x: x[0], run_batch_traced(env, params, policy, key[None], ticks, fold, init))


def run_batch_traced(env: SwarmEnv, params: EnvParams, policy: Policy, keys: jax.Array, ticks: int, fold: Callable[[Any, EnvState], Any], init: Any) -> tuple[EnvState, Any]:
    """``run_episode_traced`` for a batch of episodes, ``keys`` (B, 2), flown together: the same
    key rule per episode, every state folded into that episode's accumulator, and a finished
    episode holding its final state (and accumulator) until the last one ends. Each tick is one
    ``env.step_batch``, so the safety filter's projection runs only on ticks where some drone
    needs it; ``vmap(run_episode_traced)`` would run it for every drone on every tick. This is
    what evaluation flies; a lone replay is a batch of one."""
    k_reset, k_policy = jnp.moveaxis(jax.vmap(jax.random.split)(keys), 1, 0)
    states = jax.vmap(lambda k: env.reset(k, params))(k_reset)

    def running(s: EnvState) -> jax.Array:
        return ~(s.done | s.truncated) & (s.step < ticks)

    def body(carry: tuple[EnvState, Any]) -> tuple[EnvState, Any]:
        s, acc = carry
        live = running(s)
        actions = jax.vmap(lambda st, k: policy(st, jax.random.fold_in(k, st.step)))(s, k_policy)
        nxt = env.step_batch(s, actions)
        folded = jax.vmap(fold)(acc, nxt)
        hold = lambda new, old: jnp.where(live.reshape(live.shape + (1,) * (new.ndim - 1)), new, old)
        return jax.tree_util.tree_map(hold, nxt, s), jax.tree_util.tree_map(hold, folded, acc)

    return jax.lax.while_loop(lambda c: jnp.any(running(c[0])), body, (states, jax.vmap(lambda s: fold(init, s))(states)))


def run_batch(env: SwarmEnv, params: EnvParams, policy: Policy, keys: jax.Array, ticks: int) -> EnvState:
    """Final states of the episodes ``keys`` (B, 2), flown as ``run_batch_traced`` flies them."""
    return run_batch_traced(env, params, policy, keys, ticks, lambda acc, s: acc, jnp.zeros((), jnp.int32))[0]


def run_episodes(env: SwarmEnv, params: EnvParams, policy: Policy, key: jax.Array, episodes: int) -> EnvState:
    """Final states of ``episodes`` seeded episodes; episode i uses ``fold_in(key, i)``."""
    ticks = int(params.episode_ticks)
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(episodes))
    # params goes in as an argument, not a constant: runs that differ only in parameter values
    # (a stage's, a test's variant) compile one program (and the persistent cache keeps it).
    batch = jax.jit(lambda p, ks: run_batch(env, p, policy, ks, ticks))
    return batch(params, keys)
