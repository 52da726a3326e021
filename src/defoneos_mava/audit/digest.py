"""On-device trajectory digests: a running 64-bit hash of each world's states, in pure JAX.

Trajectories never leave the device for auditing (DESIGN section 4). Instead each world carries a
digest, two uint32 lanes of shape ``(worlds, 2)``, updated once per step:

    digest = init_digest(worlds)
    digest = mix(digest, state)      # inside the jitted rollout, every step

``state`` is any pytree whose leaves have a leading ``(worlds,)`` axis. Every leaf is read as raw
bits (``lax.bitcast_convert_type``: -0.0 and 0.0 differ, so do NaN payloads), flattened per world,
and folded in:

    term_i  = fmix32(word_i XOR salt(lane, i))    # i counts words across all leaves, in tree order
    total   = sum of term_i (mod 2**32)           # order-free sum, so it vectorises
    digest' = fmix32((digest * M) XOR total)

fmix32 (MurmurHash3's finaliser), XOR with a constant and multiplication by an odd M are all
bijections of uint32, which gives the two promises the tests check: changing any one bit of any
one word changes that world's digest (the term changes, so the sum does, so the digest does), and
a change at any step survives every later step (each step is a bijection of the digest). Changes
to several words collide with probability about 2**-64. Integer arithmetic only, so the digest is
the same on every run, device and backend that computes the same states; it is not a
cryptographic hash, and does not need to be: the records that carry it are signed.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

LANES = 2
# Fixed, arbitrary odd constants (the hex digits of pi, golden-ratio and MurmurHash3 multipliers):
# changing any of them changes every digest, so they are part of the record format.
_LANE_SEEDS = np.array([0x243F6A88, 0x85A308D3], np.uint32)
_GOLDEN = np.uint32(0x9E3779B1)
_STEP_MULTIPLIER = np.uint32(0x2545F491)


def init_digest(worlds: int) -> jax.Array:
    """The digest of an empty trajectory: ``(worlds, 2)`` uint32."""
    return jnp.broadcast_to(jnp.asarray(_LANE_SEEDS), (worlds, LANES))


def mix(digest: jax.Array, tree) -> jax.Array:
    """Fold one step's ``tree`` (leaves with a leading worlds axis) into each world's digest."""
    worlds = digest.shape[0]
    total = jnp.zeros((worlds, LANES), jnp.uint32)
    position = 0
    for leaf in jax.tree_util.tree_leaves(tree):
        words = _words(leaf, worlds)
        count = words.shape[1]
        total = total + _sum_terms(words, position)
        position += count
    return _fmix32((digest * _STEP_MULTIPLIER) ^ total)


def digest_hex(digest: jax.Array | np.ndarray) -> list[str]:
    """Host side: each world's digest as 16 hex digits (lane 0 first), for a record."""
    lanes = np.asarray(jax.device_get(digest), np.uint32).reshape(-1, LANES)
    return [f"{int(a):08x}{int(b):08x}" for a, b in lanes]


def _sum_terms(words: jax.Array, first_position: int) -> jax.Array:
    positions = jnp.arange(words.shape[1], dtype=jnp.uint32) + jnp.uint32(first_position & 0xFFFFFFFF)
    salt = _fmix32(positions[None, :] * _GOLDEN + jnp.asarray(_LANE_SEEDS)[:, None])  # (lanes, words)
    terms = _fmix32(words[:, None, :] ^ salt[None, :, :])  # (worlds, lanes, words)
    return jnp.sum(terms, axis=-1, dtype=jnp.uint32)


def _words(leaf, worlds: int) -> jax.Array:
    """A leaf's raw bits as ``(worlds, n)`` uint32 words."""
    leaf = jnp.asarray(leaf)
    if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
        leaf = jax.random.key_data(leaf)
    if leaf.ndim == 0 or leaf.shape[0] != worlds:
        raise ValueError(f"digest leaves need a leading axis of {worlds} worlds, got shape {leaf.shape}")
    if leaf.dtype == jnp.bool_:
        bits = leaf.astype(jnp.uint32)
    elif leaf.dtype.itemsize == 4:
        bits = jax.lax.bitcast_convert_type(leaf, jnp.uint32)
    elif leaf.dtype.itemsize == 8:  # float64/int64 (x64 mode): two words each
        bits = jax.lax.bitcast_convert_type(leaf, jnp.uint32)
    elif leaf.dtype.itemsize in (1, 2):
        unsigned = jnp.uint8 if leaf.dtype.itemsize == 1 else jnp.uint16
        bits = jax.lax.bitcast_convert_type(leaf, unsigned).astype(jnp.uint32)
    else:
        raise TypeError(f"cannot digest dtype {leaf.dtype}")
    return bits.reshape(worlds, -1)


def _fmix32(h: jax.Array) -> jax.Array:
    h = h ^ (h >> 16)
    h = h * np.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * np.uint32(0xC2B2AE35)
    return h ^ (h >> 16)
