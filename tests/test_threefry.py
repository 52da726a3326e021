"""``sim/threefry.py`` draws, one element at a time, exactly the bits and normals that
``jax.random`` draws for a whole array."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from defoneos_mava.sim import threefry


@pytest.mark.parametrize("seed", [0, 1, 2**31 - 1])
def test_split_bits_and_normals_are_jax_randoms_own(seed):
    key = jax.random.fold_in(jax.random.PRNGKey(seed), 7)
    pair = (key[0], key[1])
    children = jax.random.split(key, 5)
    for i in range(5):
        a, b = threefry.split_key(pair, i)
        assert (int(a), int(b)) == (int(children[i, 0]), int(children[i, 1]))
    shape = (33, 3)  # odd, so no element pairs up with another
    index = jnp.arange(np.prod(shape), dtype=jnp.uint32)
    bits = jax.vmap(lambda j: threefry.bits_at(pair, j))(index)
    np.testing.assert_array_equal(np.asarray(bits), np.asarray(jax.random.bits(key, shape)).ravel())
    normals = jax.vmap(lambda j: threefry.normal_from_bits(threefry.bits_at(pair, j)))(index)
    np.testing.assert_array_equal(np.asarray(normals), np.asarray(jax.random.normal(key, shape)).ravel())


def test_the_other_counter_layout_is_refused():
    with jax.threefry_partitionable(False):
        with pytest.raises(ValueError, match="jax_threefry_partitionable"):
            threefry.check_partitionable()
