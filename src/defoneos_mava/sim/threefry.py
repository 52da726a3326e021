"""JAX's default random numbers one element at a time, in plain uint32 arithmetic.

``jax.random`` with its default (partitionable) Threefry keys computes element ``j`` of any
draw from the key and the counter ``j`` alone: the Threefry-2x32 hash (Salmon et al., 2011;
20 rounds) of the counter pair ``(0, j)`` under the key. So a kernel that handles one drone can
draw that drone's own elements of an array that ``jax.random`` would draw for the whole world,
without the array: ``split_key`` is ``jax.random.split(key, n)[i]``, ``bits_at`` is
``jax.random.bits(key, shape).ravel()[j]`` and ``normal_from_bits`` is what
``jax.random.normal`` makes of those bits (``tests/test_threefry.py`` checks all three bit for
bit). The native backend traces these with the physics (``sim/native.py``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
_PARITY = np.uint32(0x1BD11BDA)  # Threefry's key-schedule constant


def _rotate_left(x: jax.Array, d: int) -> jax.Array:
    return (x << np.uint32(d)) | (x >> np.uint32(32 - d))


def threefry2x32(k1: jax.Array, k2: jax.Array, x1: jax.Array, x2: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The Threefry-2x32 hash of the counter pair ``(x1, x2)`` under the key ``(k1, k2)``:
    five groups of four rounds, a key injection after each."""
    ks = (k1, k2, k1 ^ k2 ^ _PARITY)
    x1, x2 = x1 + ks[0], x2 + ks[1]
    for group in range(5):
        for r in _ROTATIONS[group % 2]:
            x1 = x1 + x2
            x2 = _rotate_left(x2, r) ^ x1
        x1 = x1 + ks[(group + 1) % 3]
        x2 = x2 + ks[(group + 2) % 3] + np.uint32(group + 1)
    return x1, x2


def check_partitionable() -> None:
    """The element-wise draws equal ``jax.random``'s only with partitionable Threefry (JAX's
    default); the other layout numbers the counters differently."""
    if not jax.config.jax_threefry_partitionable:
        raise ValueError("per-element random draws need jax_threefry_partitionable=True (JAX's default)")


def split_key(key: tuple[jax.Array, jax.Array], i: int) -> tuple[jax.Array, jax.Array]:
    """``jax.random.split(key, n)[i]`` for any ``n``, as a pair of words."""
    zero = jnp.zeros_like(key[0])
    return threefry2x32(key[0], key[1], zero, zero + np.uint32(i))


def bits_at(key: tuple[jax.Array, jax.Array], j: jax.Array) -> jax.Array:
    """Element ``j`` (row-major) of ``jax.random.bits(key, shape)`` for any shape of more
    than ``j`` elements."""
    j = jnp.asarray(j, jnp.uint32)
    t1, t2 = threefry2x32(key[0], key[1], jnp.zeros_like(j), j)
    return t1 ^ t2


def normal_from_bits(bits: jax.Array) -> jax.Array:
    """A float32 standard normal from 32 random bits, as ``jax.random.normal`` makes it: 23 of
    them as a uniform on [-1, 1) (the lower bound nudged towards zero), then the inverse error
    function."""
    lo = np.nextafter(np.float32(-1.0), np.float32(0.0), dtype=np.float32)
    hi = np.float32(1.0)
    mantissa = (bits >> np.uint32(9)) | np.array(1.0, np.float32).view(np.uint32)
    floats = jax.lax.bitcast_convert_type(mantissa, jnp.float32) - np.float32(1.0)
    uniform = jnp.maximum(lo, floats * (hi - lo) + lo)
    return np.float32(np.sqrt(2)) * jax.lax.erf_inv(uniform)
