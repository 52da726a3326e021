"""Drone-to-drone collision detection inside one world: spheres of each airframe's radius.

Explicit pairwise JAX (D x D per world, D <= 64 in every task), not MJX contacts.

The differences are taken one coordinate at a time rather than as ``(D, D, 3)`` arrays summed
over their last axis, which XLA's CPU backend ran about 20x slower here than the three terms
written out (benchmarks/README.md, "Notes from the measurements").
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def pairwise_distance_sq(pos: jax.Array) -> jax.Array:
    """(D, D) squared centre distances of the points ``pos`` (D, k), k the coordinates."""
    d2 = jnp.zeros((pos.shape[0], pos.shape[0]), pos.dtype)
    for c in range(pos.shape[1]):
        diff = pos[:, None, c] - pos[None, :, c]
        d2 = d2 + diff * diff
    return d2


def pairwise_distance(pos: jax.Array) -> jax.Array:
    """(D, D) centre distances, with +inf on the diagonal."""
    d = jnp.sqrt(pairwise_distance_sq(pos))
    return jnp.where(jnp.eye(pos.shape[0], dtype=bool), jnp.inf, d)


def collisions(pos: jax.Array, radius: jax.Array, active: jax.Array) -> jax.Array:
    """(D,) bool: this drone's sphere overlaps another active drone's sphere."""
    reach = radius[:, None] + radius[None, :]
    overlap = pairwise_distance_sq(pos) < reach * reach
    overlap = overlap & ~jnp.eye(pos.shape[0], dtype=bool) & active[:, None] & active[None, :]
    return jnp.any(overlap, axis=-1)
