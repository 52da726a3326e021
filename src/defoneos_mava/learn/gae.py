"""Truncation-aware generalised advantage estimation.

At a time limit the episode did not end in the MDP, so the return bootstraps from the value of
the final observation (which auto-reset has already replaced by the next episode's first one,
hence ``final_values``); at a termination the future is worth zero. Either way the
advantage recursion does not run across the episode boundary.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def gae(
    rewards: jax.Array,
    values: jax.Array,
    next_values: jax.Array,
    final_values: jax.Array,
    terminated: jax.Array,
    truncated: jax.Array,
    gamma: float,
    lam: float,
) -> tuple[jax.Array, jax.Array]:
    """(advantages, returns), each shaped like ``rewards`` with time as the leading axis.

    ``values[t]`` is V(s_t); ``next_values[t]`` is V(s_{t+1}) of the rollout (the next episode's
    first state after an episode ended); ``final_values[t]`` is V of the final observation of an
    episode that ended at step t (ignored where none ended). ``terminated``/``truncated`` mark
    the step on which an episode ended, for either reason (broadcast against ``rewards``).
    """
    terminated = jnp.broadcast_to(terminated, rewards.shape)
    truncated = jnp.broadcast_to(truncated, rewards.shape)
    ended = terminated | truncated
    bootstrap = jnp.where(ended, final_values, next_values)
    bootstrap = jnp.where(terminated, 0.0, bootstrap)
    deltas = rewards + gamma * bootstrap - values
    carry_on = gamma * lam * (1.0 - ended.astype(rewards.dtype))

    def backward(next_adv, x):
        delta, c = x
        adv = delta + c * next_adv
        return adv, adv

    _, adv = jax.lax.scan(backward, jnp.zeros_like(rewards[0]), (deltas, carry_on), reverse=True)
    return adv, adv + values
