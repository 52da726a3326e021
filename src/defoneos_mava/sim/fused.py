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

import dataclasses
import math

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pl_triton

from ..struct import replace
from . import controller as ctl
from .airframe import AirframeParams
from .environment import advance_disturbances
from .math3d import Vec
from .simulator import SimConfig, SimParams, finish_tick, jax_integrator, part, substep, substep_inputs
from .state import ControllerState, DroneState

BLOCK = 128  # drones per kernel program (one per thread at 4 warps)

# State the substeps never read or write: advanced once a tick, outside the kernel.
_DISTURBANCES = ("gyro_bias", "accel_bias", "gust", "gps_spoof")


@dataclasses.dataclass(frozen=True)
class _Operand:
    """How the kernel finds one array's values for drone ``n``: ``per_drone`` arrays have a
    drones axis, ``batched`` ones a worlds axis; ``shape`` is what is left per drone (or per
    world)."""

    per_drone: bool
    batched: bool
    shape: tuple[int, ...]

    @property
    def size(self) -> int:
        return math.prod(self.shape)

    def offsets(self, world: jax.Array, drone: jax.Array, n: jax.Array) -> jax.Array:
        """Flat index of component 0 for each drone of the block."""
        if self.per_drone:
            return (n if self.batched else drone) * self.size
        return world * self.size if self.batched else jnp.zeros_like(n)


def _operand(array: jax.Array, per_drone: bool, batched: bool) -> _Operand:
    return _Operand(per_drone, batched, tuple(array.shape[int(batched) + int(per_drone):]))


def _soa(shape: tuple[int, ...], components: list[jax.Array]):
    """The components of one leaf as the physics loop holds it: an array for a scalar, a Vec for
    a vector, and for a matrix a Vec of its columns, each a Vec over rows (``airframe_to_soa``'s
    mixer)."""
    if shape == ():
        return components[0]
    if len(shape) == 1:
        return Vec(*components)
    rows, cols = shape
    return Vec(*(Vec(*(components[r * cols + j] for r in range(rows))) for j in range(cols)))


def _check_splittable(obj, vector_fields: tuple[str, ...], batched: bool) -> None:
    """The kernel builds SoA parameters from each field's shape, so every field with a trailing
    axis must be one the XLA path splits too (or the mixer, the one matrix)."""
    for f in dataclasses.fields(obj):
        if jnp.ndim(getattr(obj, f.name)) >= 2 + int(batched) and f.name not in vector_fields and f.name != "mixer":
            raise AssertionError(f"{type(obj).__name__}.{f.name} has a trailing axis but is not in VECTOR_FIELDS")


def _moving_state(s: DroneState) -> dict[str, jax.Array]:
    """The state the substeps read and write, by name, crash flags as floats."""
    moving = {f.name: getattr(s, f.name) for f in dataclasses.fields(s) if f.name not in (*_DISTURBANCES, "ctrl")}
    moving["crashed"] = moving["crashed"].astype(jnp.float32)
    return {**moving, "vel_int": s.ctrl.vel_int, "rate_int": s.ctrl.rate_int}


def _state_fields(moving: dict) -> dict:
    """The inverse of ``_moving_state``: DroneState fields (crash flags as bools, the controller
    state whole) from the moving state by name."""
    fields = {k: v for k, v in moving.items() if k not in ("vel_int", "rate_int")}
    fields["crashed"] = fields["crashed"] > 0.5
    return {**fields, "ctrl": ControllerState(vel_int=moving["vel_int"], rate_int=moving["rate_int"])}


def _vehicle_operands(params: SimParams, params_batched: bool) -> dict[tuple[str, str], tuple[jax.Array, _Operand]]:
    """The airframe's and the controller's fields, one row per drone of a world (and per world
    if ``params_batched``)."""
    operands = {}
    for group, obj in (("airframe", params.airframe), ("controller", params.controller)):
        for f in dataclasses.fields(obj):
            array = getattr(obj, f.name)
            operands[group, f.name] = array, _operand(array, per_drone=True, batched=params_batched)
    return operands


def _operands(
    moving: dict[str, jax.Array], params: SimParams, gust: jax.Array, commands: jax.Array, params_batched: bool
) -> dict[tuple[str, str], tuple[jax.Array, _Operand]]:
    """Every array the kernel reads, with where it finds each drone's values: (group, field) ->
    (array, layout). The moving state comes first, in the order the kernel writes it back."""
    operands = {("state", name): (array, _operand(array, per_drone=True, batched=True)) for name, array in moving.items()}
    operands |= _vehicle_operands(params, params_batched)
    operands["tick", "command"] = commands, _operand(commands, per_drone=True, batched=True)
    operands["tick", "gust"] = gust, _operand(gust, per_drone=True, batched=True)
    env = params.environment
    for name, array in (("wind_mean", env.wind_mean), ("air_density", env.air_density), ("dt", params.dt)):
        operands["tick", name] = array, _operand(array, per_drone=False, batched=params_batched)
    return operands


def substeps_of(config: SimConfig, integrate, v: dict) -> dict:
    """One tick's substeps for the drones whose operands are ``v`` ((group, field) -> a leaf's
    components as the physics loop holds them, ``_soa``): the new moving state by name. The
    fused and native kernels both run the physics through here."""
    af = AirframeParams(**{f.name: v["airframe", f.name] for f in dataclasses.fields(AirframeParams)})
    controller = ctl.ControllerParams(**{f.name: v["controller", f.name] for f in dataclasses.fields(ctl.ControllerParams)})
    wind = v["tick", "wind_mean"] + v["tick", "gust"]
    q = substep_inputs(config, af, controller, v["tick", "command"], wind, v["tick", "dt"], v["tick", "air_density"])
    # The disturbances are not carried through the substeps (None).
    names = [name for group, name in v if group == "state"]
    s = DroneState(**_state_fields({name: v["state", name] for name in names}), **dict.fromkeys(_DISTURBANCES))
    s = jax.lax.fori_loop(0, config.substeps, lambda _, x: substep(config, integrate, q, x), s)
    return _moving_state(s)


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
        _check_splittable(params.airframe, AirframeParams.VECTOR_FIELDS, params_batched)
        _check_splittable(params.controller, ctl.ControllerParams.VECTOR_FIELDS, params_batched)

        moving = _moving_state(states)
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
                v[key] = _soa(op.shape, [pl_triton.load(ref.at[base + c], mask=valid, other=0.0) for c in range(op.size)])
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
        with part("unpack"):
            new = {k: o.reshape(moving[k].shape) for k, o in zip(state_names, out, strict=True)}
            states = replace(states, **_state_fields(new))
        with part("collisions"):
            return jax.vmap(lambda p, s: finish_tick(config, p, s), in_axes=(in_params, 0))(params, states)

    return step
