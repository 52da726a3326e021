"""The fused (Pallas) backend computes the same tick as the XLA path. On the CPU it runs in
Pallas' interpreter, so this checks the very kernel body the GPU compiles. The env test flies
both kernel backends (native and fused)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import needs_compiler

from defoneos_mava.sim import simulator as sim


def run(backend: str, worlds: int = 6, drones: int = 3, ticks: int = 12):
    config = sim.SimConfig(n_drones=drones, backend=backend, fused_block=8)
    params = sim.make_params(config, "strix")
    pos = jnp.stack([jnp.arange(drones) * 5.0, jnp.zeros(drones), jnp.full((drones,), -10.0)], -1)
    state = jax.vmap(lambda _: sim.init_state(params, pos))(jnp.arange(worlds))
    step = jax.jit(sim.make_batched_step(config))
    cmd = jax.random.uniform(jax.random.PRNGKey(0), (worlds, drones, 4), minval=-3.0, maxval=3.0)
    for t in range(ticks):
        state = step(params, state, cmd, jax.random.split(jax.random.PRNGKey(t), worlds))
    return jax.device_get(state)


def test_fused_matches_the_xla_path():
    a, b = run("jax"), run("fused")  # 18 drones: not a multiple of the block, so padding is exercised
    np.testing.assert_allclose(b.pos, a.pos, atol=1e-4)
    np.testing.assert_allclose(b.vel, a.vel, atol=1e-4)
    np.testing.assert_allclose(b.quat, a.quat, atol=1e-4)
    np.testing.assert_allclose(b.soc, a.soc, atol=1e-6)
    assert (a.crashed == b.crashed).all()
    assert np.abs(a.pos[:, :, :2]).max() > 0.5  # they really flew


@pytest.mark.parametrize("kernel", [pytest.param("native", marks=needs_compiler), "fused"])
def test_the_kernels_match_the_xla_path_with_parameters_per_world(kernel):
    # As the env flies it: every world its own randomised airframes, wind and density, read by the
    # kernel where they lie (params_batched); two airframes in one world; drones not a multiple
    # of the block.
    from defoneos_mava.sim.airframe import randomization_ranges, randomize
    from defoneos_mava.sim.environment import calm_environment

    worlds, drones = 5, 3
    airframes = ["strix", "crazyflie", "strix"]
    out = {}
    for backend in ("jax", kernel):
        config = sim.SimConfig(n_drones=drones, backend=backend, fused_block=4)
        base = sim.make_params(config, airframes)
        ranges = randomization_ranges([sim.load_airframe(a) for a in airframes])
        keys = jax.random.split(jax.random.PRNGKey(7), worlds)

        def world_params(k, w):
            env = calm_environment(wind_mean=jnp.array([1.0, -0.5, 0.0]) * w, gust_std=0.8, air_density=1.225 - 0.02 * w)
            return sim.SimParams(airframe=randomize(base.airframe, ranges, k), controller=base.controller, environment=env, sensors=base.sensors, dt=base.dt)

        params = jax.vmap(world_params)(keys, jnp.arange(worlds, dtype=jnp.float32))
        pos = jnp.stack([jnp.arange(drones) * 5.0, jnp.zeros(drones), jnp.full((drones,), -10.0)], -1)
        state = jax.vmap(lambda p: sim.init_state(p, pos))(params)
        step = jax.jit(sim.make_batched_step(config, airframes, params_batched=True))
        cmd = jax.random.uniform(jax.random.PRNGKey(1), (worlds, drones, 4), minval=-1.0, maxval=1.0) * jnp.array([3.0, 3.0, 1.0, 0.5])
        for t in range(10):
            state = step(params, state, cmd, jax.random.split(jax.random.PRNGKey(t), worlds))
        out[backend] = jax.device_get(state)
    a, b = out["jax"], out[kernel]
    for name in ("pos", "vel", "quat", "omega", "rotor_speed", "gust"):
        np.testing.assert_allclose(getattr(b, name), getattr(a, name), atol=2e-4, rtol=1e-4, err_msg=name)
    np.testing.assert_allclose(b.soc, a.soc, atol=1e-6)
    np.testing.assert_allclose(b.ctrl.vel_int, a.ctrl.vel_int, atol=1e-4)
    assert (a.crashed == b.crashed).all()
    spread = np.abs(a.pos[1:] - a.pos[:1]).max()
    assert spread > 0.05  # the worlds' parameters really differ


def test_fused_is_deterministic():
    a, b = run("fused"), run("fused")
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize(
    "physics",
    [
        pytest.param("native", marks=needs_compiler),
        pytest.param("fused", marks=pytest.mark.slow),  # a minute here, nearly all of it compiling the interpreted kernel inside the env
    ],
)
def test_an_env_flies_the_kernel_physics_as_it_flies_the_xla_path(physics):
    # SwarmEnv(physics=...) steps the whole batch's physics in the kernel, inside the env's
    # own step: its drones and observations track the XLA env's within float tolerance, in
    # step_batch and in the one-world step.
    import dataclasses

    from defoneos_mava.envs.core import AutoReset
    from defoneos_mava.envs.registry import make

    env, params = make("formation-v0")
    kernel = dataclasses.replace(env, physics=physics)
    worlds = 2
    states = jax.vmap(lambda k: AutoReset(env).reset(k, params))(jax.random.split(jax.random.PRNGKey(4), worlds))
    step_xla, step_kernel = jax.jit(AutoReset(env).step_batch), jax.jit(AutoReset(kernel).step_batch)
    a, b = states, states
    for t in range(4):
        acts = jax.random.uniform(jax.random.PRNGKey(t), (worlds, env.n_agents, 4), minval=-1.0, maxval=1.0)
        a, b = step_xla(a, acts), step_kernel(b, acts)
    np.testing.assert_allclose(b.sim.pos, a.sim.pos, atol=1e-4)
    np.testing.assert_allclose(b.sim.vel, a.sim.vel, atol=1e-4)
    np.testing.assert_allclose(b.obs.agents_view, a.obs.agents_view, atol=1e-3)
    assert float(jnp.abs(a.sim.vel).max()) > 0.5  # they really flew
    one = jax.jit(AutoReset(kernel).step)(jax.tree_util.tree_map(lambda x: x[0], states), acts[0] * 0)
    alone = jax.jit(AutoReset(env).step)(jax.tree_util.tree_map(lambda x: x[0], states), acts[0] * 0)
    np.testing.assert_allclose(one.sim.pos, alone.sim.pos, atol=1e-4)
