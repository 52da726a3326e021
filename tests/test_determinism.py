"""Determinism: the same key gives bit-identical trajectories in fresh processes, and a world
stepped alone equals the same world inside a batch of 1,024."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import needs_compiler

from defoneos_mava.sim import airframe as afm
from defoneos_mava.sim import simulator as sim
from defoneos_mava.sim.environment import calm_environment, perfect_sensors
from defoneos_mava.struct import replace

ROOT = Path(__file__).resolve().parents[1]

# Everything stochastic is switched on: randomised airframes, gusts, IMU drift, spoofing.
TRAJECTORY_SCRIPT = r"""
import hashlib, sys
import jax, jax.numpy as jnp, numpy as np
from defoneos_mava.sim import airframe as afm, simulator as sim
from defoneos_mava.sim.environment import calm_environment, perfect_sensors
from defoneos_mava.struct import replace

config = sim.SimConfig(n_drones=4, backend=sys.argv[2])
env = calm_environment(wind_mean=[3.0, -2.0, 0.0], gust_std=1.5, gyro_bias_walk=0.01, accel_bias_walk=0.05, gps_spoof_rate=[0.2, 0.0, 0.0])
params = sim.make_params(config, "strix", environment=env)
spec = afm.load_airframe("strix")
params = replace(params, airframe=afm.randomize(params.airframe, afm.randomization_ranges([spec] * 4), jax.random.PRNGKey(7)))
step = jax.jit(sim.make_batched_step(config))
pos = jnp.array([[0, 0, -10.0], [5, 0, -10.0], [0, 5, -10.0], [5, 5, -10.0]])
state = jax.vmap(lambda _: sim.init_state(params, pos))(jnp.arange(8))
key = jax.random.PRNGKey(int(sys.argv[1]))
digest = hashlib.sha256()
for t in range(40):
    key, k_cmd, k_step = jax.random.split(key, 3)
    cmd = jax.random.uniform(k_cmd, (8, 4, 4), minval=-1.0, maxval=1.0) * jnp.array([4.0, 4.0, 2.0, 1.0])
    state = step(params, state, cmd, jax.random.split(k_step, 8))
    for leaf in jax.tree_util.tree_leaves(state):
        digest.update(np.asarray(leaf).tobytes())
print(digest.hexdigest())
"""


def run_fresh(seed: int, backend: str = "jax") -> str:
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    out = subprocess.run([sys.executable, "-c", TRAJECTORY_SCRIPT, str(seed), backend], capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip().splitlines()[-1]


@pytest.mark.parametrize("backend", ["jax", pytest.param("native", marks=needs_compiler)])
def test_same_key_bit_identical_in_two_fresh_processes(backend):
    first, second = run_fresh(11, backend), run_fresh(11, backend)
    assert first == second
    assert run_fresh(12, backend) != first


def test_one_world_alone_equals_the_same_world_in_a_batch_of_1024():
    config = sim.SimConfig(n_drones=2)
    env = calm_environment(wind_mean=[2.0, 1.0, 0.0], gust_std=1.0, gyro_bias_walk=0.01)
    params = sim.make_params(config, "crazyflie", environment=env, sensors=perfect_sensors())
    spec = afm.load_airframe("crazyflie")
    ranges = afm.randomization_ranges([spec] * 2)
    worlds = 1024
    world_params = jax.vmap(lambda k: replace(params, airframe=afm.randomize(params.airframe, ranges, k)))(jax.random.split(jax.random.PRNGKey(3), worlds))
    pos = jnp.array([[0.0, 0.0, -5.0], [3.0, 0.0, -5.0]])
    states = jax.vmap(lambda p: sim.init_state(p, pos))(world_params)
    cmds = jax.random.uniform(jax.random.PRNGKey(4), (worlds, 2, 4), minval=-2.0, maxval=2.0)
    step = sim.make_step(config)
    batched = jax.jit(jax.vmap(step))
    single = jax.jit(step)
    pick = 517
    one = jax.tree_util.tree_map(lambda x: x[pick], states)
    one_params = jax.tree_util.tree_map(lambda x: x[pick], world_params)
    keys = jax.random.split(jax.random.PRNGKey(5), 30)
    for k in keys:
        world_keys = jax.random.split(k, worlds)
        states = batched(world_params, states, cmds, world_keys)
        one = single(one_params, one, cmds[pick], world_keys[pick])
    for a, b in zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda x: x[pick], states))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert float(jnp.abs(one.pos - pos).max()) > 0.1


def test_shared_params_under_nested_vmaps_fly_each_world_as_it_flies_alone():
    """The substeps run every world's drones as one column (``simulator.per_drone_column``). With
    the parameters shared by all worlds (not batched) and under two nested vmaps, each world
    still flies bit for bit as it does alone."""
    config = sim.SimConfig(n_drones=3)
    env = calm_environment(wind_mean=[2.0, 0.0, 0.0], gust_std=1.0, gyro_bias_walk=0.01)
    params = sim.make_params(config, ["strix", "crazyflie", "strix"], environment=env)
    step = sim.make_step(config)
    over_worlds = lambda f: jax.vmap(f, in_axes=(None, 0, 0, 0))
    nested, single = jax.jit(over_worlds(over_worlds(step))), jax.jit(step)
    pos = jnp.array([[0.0, 0.0, -5.0], [3.0, 0.0, -5.0], [0.0, 3.0, -5.0]])
    states = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (2, 4, *x.shape)), sim.init_state(params, pos))
    cmds = jax.random.uniform(jax.random.PRNGKey(4), (2, 4, 3, 4), minval=-3.0, maxval=3.0)
    alone = {(i, j): jax.tree_util.tree_map(lambda x: x[i, j], states) for i in range(2) for j in range(4)}
    for k in jax.random.split(jax.random.PRNGKey(5), 8):
        keys = jax.random.split(k, 8).reshape(2, 4, -1)
        states = nested(params, states, cmds, keys)
        alone = {(i, j): single(params, s, cmds[i, j], keys[i, j]) for (i, j), s in alone.items()}
    for (i, j), s in alone.items():
        for a, b in zip(jax.tree_util.tree_leaves(s), jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda x: x[i, j], states))):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert float(jnp.abs(states.pos - pos).max()) > 0.1


def test_a_substep_leaf_that_is_not_one_value_a_drone_is_refused():
    with np.testing.assert_raises_regex(ValueError, r"shape \(2, 3\) is not one value for each of 3 drones"):
        sim.as_drone_column({"gains": jnp.zeros((2, 3))}, 3, (3, 1))
