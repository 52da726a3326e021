"""Drone-to-drone collision detection inside one world: spheres of each airframe's radius.

Explicit pairwise JAX (D x D per world, D <= 64 in every task), not MJX contacts.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def pairwise_distance(pos: jax.Array) -> jax.Array:
    """(D, D) centre distances, with +inf on the diagonal."""
    diff = pos[:, None, :] - pos[None, :, :]
    d = jnp.sqrt(jnp.sum(diff * diff, axis=-1))
    return jnp.where(jnp.eye(pos.shape[0], dtype=bool), jnp.inf, d)


def collisions(pos: jax.Array, radius: jax.Array, active: jax.Array) -> jax.Array:
    """(D,) bool: this drone's sphere overlaps another active drone's sphere."""
    d = pairwise_distance(pos)
    overlap = d < radius[:, None] + radius[None, :]
    overlap = overlap & active[:, None] & active[None, :]
    return jnp.any(overlap, axis=-1)
