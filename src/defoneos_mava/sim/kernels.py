"""What the two kernel backends share: how a kernel finds each drone's operands, the state the
substeps move, and one block of drones' substeps.

The fused (Pallas, ``sim/fused.py``) and native (compiled CPU loop, ``sim/native.py``) backends
both hold a drone's operands as its components (``soa``), read each array in its own layout
(``Operand``), and run the physics through ``substeps_of``: the same Python functions as the
XLA path (``simulator.substep_inputs`` and ``simulator.substep``) on those components.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from ..struct import replace
from . import controller as ctl
from .airframe import AirframeParams
from .math3d import Vec
from .simulator import SimConfig, SimParams, finish_tick, part, substep, substep_inputs
from .state import ControllerState, DroneState

# State the substeps never read or write: advanced once a tick, before them.
DISTURBANCES = ("gyro_bias", "accel_bias", "gust", "gps_spoof")


@dataclasses.dataclass(frozen=True)
class Operand:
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


def operand(array: jax.Array, per_drone: bool, batched: bool) -> Operand:
    return Operand(per_drone, batched, tuple(array.shape[int(batched) + int(per_drone):]))


def soa(shape: tuple[int, ...], components: list[jax.Array]):
    """The components of one leaf as the physics loop holds it: an array for a scalar, a Vec for
    a vector, and for a matrix a Vec of its columns, each a Vec over rows (``airframe_to_soa``'s
    mixer)."""
    if shape == ():
        return components[0]
    if len(shape) == 1:
        return Vec(*components)
    rows, cols = shape
    return Vec(*(Vec(*(components[r * cols + j] for r in range(rows))) for j in range(cols)))


def check_splittable(obj, vector_fields: tuple[str, ...], batched: bool) -> None:
    """The kernel builds SoA parameters from each field's shape, so every field with a trailing
    axis must be one the XLA path splits too (or the mixer, the one matrix)."""
    for f in dataclasses.fields(obj):
        if jnp.ndim(getattr(obj, f.name)) >= 2 + int(batched) and f.name not in vector_fields and f.name != "mixer":
            raise AssertionError(f"{type(obj).__name__}.{f.name} has a trailing axis but is not in VECTOR_FIELDS")


def moving_state(s: DroneState) -> dict[str, jax.Array]:
    """The state the substeps read and write, by name, crash flags as floats."""
    moving = {f.name: getattr(s, f.name) for f in dataclasses.fields(s) if f.name not in (*DISTURBANCES, "ctrl")}
    moving["crashed"] = moving["crashed"].astype(jnp.float32)
    return {**moving, "vel_int": s.ctrl.vel_int, "rate_int": s.ctrl.rate_int}


def state_fields(moving: dict) -> dict:
    """The inverse of ``moving_state``: DroneState fields (crash flags as bools, the controller
    state whole) from the moving state by name."""
    fields = {k: v for k, v in moving.items() if k not in ("vel_int", "rate_int")}
    fields["crashed"] = fields["crashed"] > 0.5
    return {**fields, "ctrl": ControllerState(vel_int=moving["vel_int"], rate_int=moving["rate_int"])}


def vehicle_operands(params: SimParams, params_batched: bool) -> dict[tuple[str, str], tuple[jax.Array, Operand]]:
    """The airframe's and the controller's fields, one row per drone of a world (and per world
    if ``params_batched``)."""
    operands = {}
    for group, obj in (("airframe", params.airframe), ("controller", params.controller)):
        for f in dataclasses.fields(obj):
            array = getattr(obj, f.name)
            operands[group, f.name] = array, operand(array, per_drone=True, batched=params_batched)
    return operands


def substeps_of(config: SimConfig, integrate, v: dict) -> dict:
    """One tick's substeps for the drones whose operands are ``v`` ((group, field) -> a leaf's
    components as the physics loop holds them, ``soa``): the new moving state by name. The
    fused and native kernels both run the physics through here."""
    af = AirframeParams(**{f.name: v["airframe", f.name] for f in dataclasses.fields(AirframeParams)})
    controller = ctl.ControllerParams(**{f.name: v["controller", f.name] for f in dataclasses.fields(ctl.ControllerParams)})
    wind = v["tick", "wind_mean"] + v["tick", "gust"]
    q = substep_inputs(config, af, controller, v["tick", "command"], wind, v["tick", "dt"], v["tick", "air_density"])
    # The disturbances are not carried through the substeps (None).
    names = [name for group, name in v if group == "state"]
    s = DroneState(**state_fields({name: v["state", name] for name in names}), **dict.fromkeys(DISTURBANCES))
    s = jax.lax.fori_loop(0, config.substeps, lambda _, x: substep(config, integrate, q, x), s)
    return moving_state(s)


def finish_batch(config: SimConfig, params: SimParams, states: DroneState, before: dict[str, jax.Array], flat: list[jax.Array], params_batched: bool) -> DroneState:
    """A kernel's results (``flat``: each field of ``before``, the state by name it was given,
    flattened, in that order) written back into ``states``, then every world's collisions."""
    with part("unpack"):
        new = {name: out.reshape(array.shape) for (name, array), out in zip(before.items(), flat, strict=True)}
        states = replace(states, **state_fields(new))
    with part("collisions"):
        return jax.vmap(lambda p, s: finish_tick(config, p, s), in_axes=(0 if params_batched else None, 0))(params, states)
