"""A tanh-squashed diagonal Gaussian: actions in (-1, 1) with exact log-probabilities.

The rollout stores the pre-squash sample ``u`` as well as the action ``tanh(u)``, so the
log-probability is evaluated at ``u`` and never through ``atanh`` of a saturated action.
log pi(a) = log N(u; mean, std) - sum_i log(1 - tanh(u_i)^2), the change of variables.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

LOG_STD_MIN, LOG_STD_MAX = -5.0, 1.0
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def _std(log_std: jax.Array) -> jax.Array:
    return jnp.exp(jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX))


def log_abs_det_tanh(u: jax.Array) -> jax.Array:
    """log(1 - tanh(u)^2), summed over the last axis, in a form that is stable for large |u|."""
    return jnp.sum(2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u)), axis=-1)


def gaussian_log_prob(u: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    ls = jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)
    z = (u - mean) / jnp.exp(ls)
    return jnp.sum(-0.5 * z * z - ls - _HALF_LOG_2PI, axis=-1)


def log_prob(u: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """Log-density of the squashed action tanh(u)."""
    return gaussian_log_prob(u, mean, log_std) - log_abs_det_tanh(u)


def sample(key: jax.Array, mean: jax.Array, log_std: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(u, action, log-prob) for one draw."""
    u = mean + _std(log_std) * jax.random.normal(key, mean.shape, mean.dtype)
    return u, jnp.tanh(u), log_prob(u, mean, log_std)


def entropy(log_std: jax.Array) -> jax.Array:
    """Entropy of the Gaussian before squashing (the usual PPO regulariser; the squashed
    entropy has no closed form)."""
    ls = jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)
    return jnp.sum(ls + 0.5 + _HALF_LOG_2PI, axis=-1)


def mode(mean: jax.Array) -> jax.Array:
    """The deterministic action used in evaluation."""
    return jnp.tanh(mean)
