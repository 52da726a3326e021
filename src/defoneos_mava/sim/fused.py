"""The fused backend: a whole control tick of many drones in one Pallas kernel.

The XLA path runs each substep as several kernels, so the state and every intermediate go
through device memory ten times a tick. Here each kernel program loads a block of drones'
state and substep inputs once, runs every substep in registers with the very same Python
functions as the XLA path (``simulator.substep`` on ``Vec`` fields), and writes the state
once. The slow disturbances before the substeps and collisions after them stay in XLA.

On a GPU the kernel compiles through Pallas' Triton backend; elsewhere it runs in Pallas'
interpreter, which is slow and exists so the CPU test suite checks the same code path.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pl_triton

from ..struct import replace
from .simulator import (
    SimConfig,
    SimParams,
    finish_tick,
    jax_integrator,
    part,
    state_from_soa,
    state_to_soa,
    substep,
    tick_inputs,
)
from .state import DroneState

BLOCK = 128  # drones per kernel program (one per thread at 4 warps)


def _to_rows(tree) -> tuple[jax.Array, jax.tree_util.PyTreeDef, list]:
    """Stack every (worlds, drones) leaf of ``tree`` into one (rows, worlds * drones) float32 array."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    dtypes = [leaf.dtype for leaf in leaves]
    rows = jnp.stack([leaf.reshape(-1).astype(jnp.float32) for leaf in leaves])
    return rows, treedef, dtypes


def make_fused_step(config: SimConfig, *, params_batched: bool = False, block: int = BLOCK):
    integrate = jax_integrator(config)
    interpret = jax.default_backend() != "gpu"
    compiler_params = None if interpret else pl_triton.CompilerParams(num_warps=config.fused_warps)

    def step(params: SimParams, states: DroneState, commands: jax.Array, keys: jax.Array) -> DroneState:
        worlds = commands.shape[0]
        n = worlds * config.n_drones
        with part("inputs"):
            states, inputs = jax.vmap(
                lambda p, s, c, k: tick_inputs(config, p, s, c, k), in_axes=(0 if params_batched else None, 0, 0, 0)
            )(params, states, commands, keys)
        with part("pack"):
            soa = state_to_soa(states)
            state_rows, state_def, state_dtypes = _to_rows(soa)
            input_rows, input_def, _ = _to_rows(inputs)
            padded = -(-n // block) * block
            pad = ((0, 0), (0, padded - n))
            state_rows = jnp.pad(state_rows, pad, mode="edge")
            input_rows = jnp.pad(input_rows, pad, mode="edge")
        n_state = state_rows.shape[0]

        def kernel(state_ref, input_ref, out_ref):
            s = jax.tree_util.tree_unflatten(state_def, [state_ref[i, :] for i in range(n_state)])
            s = replace(s, crashed=s.crashed > 0.5)
            q = jax.tree_util.tree_unflatten(input_def, [input_ref[i, :] for i in range(input_ref.shape[0])])
            s = jax.lax.fori_loop(0, config.substeps, lambda _, x: substep(config, integrate, q, x), s)
            s = replace(s, crashed=s.crashed.astype(jnp.float32))
            for i, leaf in enumerate(jax.tree_util.tree_leaves(s)):
                out_ref[i, :] = leaf

        with part("substeps"):
            out = pl.pallas_call(
                kernel,
                out_shape=jax.ShapeDtypeStruct(state_rows.shape, jnp.float32),
                grid=(padded // block,),
                in_specs=[
                    pl.BlockSpec((n_state, block), lambda i: (0, i)),
                    pl.BlockSpec((input_rows.shape[0], block), lambda i: (0, i)),
                ],
                out_specs=pl.BlockSpec((n_state, block), lambda i: (0, i)),
                interpret=interpret,
                compiler_params=compiler_params,
            )(state_rows, input_rows)
        with part("unpack"):
            leaves = [out[i, :n].reshape(worlds, config.n_drones).astype(dt) for i, dt in enumerate(state_dtypes)]
            states = state_from_soa(jax.tree_util.tree_unflatten(state_def, leaves))
        with part("collisions"):
            return jax.vmap(lambda p, s: finish_tick(config, p, s), in_axes=(0 if params_batched else None, 0))(params, states)

    return step

