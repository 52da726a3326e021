"""The fused backend: a whole control tick of many drones in one Pallas kernel.

The XLA path runs each substep as several kernels, so the state and every intermediate go
through device memory ten times a tick. Here each kernel program reads a block of drones' state,
command and parameters once, builds the substeps' inputs, runs every substep in registers with
the very same Python functions as the XLA path (``simulator.substep_inputs`` and
``simulator.substep`` on ``Vec`` fields), and writes the state once. The slow disturbances
before the substeps (they draw random numbers) and collisions after them stay in XLA.

The kernel reads every array where it lies, in its natural layout: component ``c`` of drone
``n`` of a ``(worlds, drones, k)`` leaf is element ``n * k + c``, and a parameter shared by
every world (``params_batched=False``) is read at the drone's index within its world. Packing
the operands into one array of rows first took as long as the kernel itself (an H100 trace,
``bench physics --trace``).

On a GPU the kernel compiles through Pallas' Triton backend; elsewhere it runs in Pallas'
interpreter, which is slow and exists so the CPU test suite checks the same code path.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pl_triton

from . import controller as ctl
from .airframe import AirframeParams
from .environment import advance_disturbances
from .kernels import Operand, check_splittable, finish_batch, moving_state, operand, soa, substeps_of, vehicle_operands
from .math3d import Vec
from .simulator import SimConfig, SimParams, jax_integrator, part
from .state import DroneState

BLOCK = 128  # drones per kernel program (one per thread at 4 warps)


def _operands(
    moving: dict[str, jax.Array], params: SimParams, gust: jax.Array, commands: jax.Array, params_batched: bool
) -> dict[tuple[str, str], tuple[jax.Array, Operand]]:
    """Every array the kernel reads, with where it finds each drone's values: (group, field) ->
    (array, layout). The moving state comes first, in the order the kernel writes it back."""
    operands = {("state", name): (array, operand(array, per_drone=True, batched=True)) for name, array in moving.items()}
    operands |= vehicle_operands(params, params_batched)
    operands["tick", "command"] = commands, operand(commands, per_drone=True, batched=True)
    operands["tick", "gust"] = gust, operand(gust, per_drone=True, batched=True)
    env = params.environment
    for name, array in (("wind_mean", env.wind_mean), ("air_density", env.air_density), ("dt", params.dt)):
        operands["tick", name] = array, operand(array, per_drone=False, batched=params_batched)
    return operands


def make_fused_step(config: SimConfig, *, params_batched: bool = False, block: int = BLOCK):
    integrate = jax_integrator(config)
    interpret = jax.default_backend() != "gpu"
    compiler_params = None if interpret else pl_triton.CompilerParams(num_warps=config.fused_warps)
    drones = config.n_drones
    in_params = 0 if params_batched else None

    def step(params: SimParams, states: DroneState, commands: jax.Array, keys: jax.Array) -> DroneState:
        worlds = commands.shape[0]
        n_total = worlds * drones
        with part("inputs"):
            states = jax.vmap(lambda p, s, k: advance_disturbances(p.environment, s, k, p.dt), in_axes=(in_params, 0, 0))(params, states, keys)
        check_splittable(params.airframe, AirframeParams.VECTOR_FIELDS, params_batched)
        check_splittable(params.controller, ctl.ControllerParams.VECTOR_FIELDS, params_batched)

        moving = moving_state(states)
        operands = _operands(moving, params, states.gust, commands, params_batched)
        keys_in = list(operands)
        state_names = list(moving)

        def kernel(*refs):
            in_refs, out_refs = refs[: len(keys_in)], refs[len(keys_in) :]
            n = pl.program_id(0) * block + jnp.arange(block, dtype=jnp.int32)
            valid = n < n_total
            world, drone = n // drones, n % drones
            v = {}
            for key, ref in zip(keys_in, in_refs, strict=True):
                op = operands[key][1]
                base = op.offsets(world, drone, n)
                v[key] = soa(op.shape, [pl_triton.load(ref.at[base + c], mask=valid, other=0.0) for c in range(op.size)])
            out = substeps_of(config, integrate, v)
            for ref, name in zip(out_refs, state_names, strict=True):
                value = out[name]
                base = operands["state", name][1].offsets(world, drone, n)
                for c, component in enumerate(value if isinstance(value, Vec) else [value]):
                    pl_triton.store(ref.at[base + c], component, mask=valid)

        with part("substeps"):
            out = pl.pallas_call(
                kernel,
                out_shape=[jax.ShapeDtypeStruct((n_total * operands["state", k][1].size,), jnp.float32) for k in state_names],
                grid=(pl.cdiv(n_total, block),),
                # Each program reads its drones' state before it writes them, so the new state can
                # go where the old one was: no buffers to allocate and copy into a scan's carry.
                input_output_aliases={i: i for i in range(len(state_names))},
                interpret=interpret,
                compiler_params=compiler_params,
            )(*(jnp.asarray(operands[k][0], jnp.float32).reshape(-1) for k in keys_in))
        return finish_batch(config, params, states, moving, out, params_batched)

    return step
