"""Physics throughput in drone-ticks/s: one drone advanced one 50 ms control tick, the
controller cascade and every substep included, over worlds x drones and both backends.

Drones hover in a grid (no collisions) and track random velocity setpoints, so the whole
cascade is exercised. Each timed call runs ``ticks`` ticks inside one ``lax.scan``.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..distributed import peak_device_memory_bytes
from ..errors import UserError
from ..sim import simulator as sim


@dataclasses.dataclass(frozen=True)
class Row:
    """One configuration the physics benchmark measures."""

    backend: str
    airframe: str
    drones: int  # per world
    worlds: int
    ticks: int  # per timed call
    substeps: int = 10
    unroll: bool = False
    block: int = 128  # fused: drones per kernel program
    stage_barriers: bool | None = None  # jax and mjx (SimConfig.stage_barriers)
    warps: int | None = None  # fused: warps per kernel program
    devices: int = 1  # devices the worlds are split over (on the CPU, forced host devices)

    def config(self) -> sim.SimConfig:
        return sim.SimConfig(
            n_drones=self.drones,
            substeps=self.substeps,
            backend=self.backend,
            unroll=self.unroll,
            fused_block=self.block,
            fused_warps=self.warps,
            stage_barriers=self.stage_barriers,
        )


def build_run(row: Row):
    """The timed call, ``run(state, key)``, and the state it starts from."""
    ticks, state0, cmd = problem(row)
    if row.devices == 1:
        return jax.jit(lambda state, key: ticks(state, cmd, key)), state0
    return _split_over_devices(row, ticks, state0, cmd)


def problem(row: Row):
    """What a row flies: ``ticks(state, commands, key)`` (``row.ticks`` ticks of any number of
    worlds), the starting state and the commands, each with a leading worlds axis."""
    config = row.config()
    drones, worlds = row.drones, row.worlds
    params = sim.make_params(config, row.airframe, dt=0.05)
    side = int(jnp.ceil(jnp.sqrt(drones)))
    idx = jnp.arange(drones)
    pos = jnp.stack([(idx % side) * 5.0, (idx // side) * 5.0, jnp.full((drones,), -20.0)], axis=-1)
    state0 = jax.vmap(lambda _: sim.init_state(params, pos))(jnp.arange(worlds))
    key = jax.random.PRNGKey(0)
    cmd = jax.random.uniform(key, (worlds, drones, 4), minval=-1.0, maxval=1.0) * jnp.array([3.0, 3.0, 1.0, 0.5])
    step = sim.make_batched_step(config, row.airframe)

    def ticks(state, cmd, key):
        n = cmd.shape[0]

        def body(s, k):
            return step(params, s, cmd, jax.random.split(k, n)), None

        return jax.lax.scan(body, state, jax.random.split(key, row.ticks))[0]

    return ticks, state0, cmd


def _split_over_devices(row: Row, ticks, state0, cmd):
    """``ticks`` with the worlds split evenly over ``row.devices`` devices, each running its share
    as its own program (``shard_map``) with its own random stream (the key folded with the
    device's index). On the CPU this is how both cores get used: XLA's threads within one
    program gained 1.07x over one core here (benchmarks/README.md)."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    check_split(row.worlds, row.devices)
    mesh = Mesh(np.array(jax.devices()[: row.devices]), ("worlds",))
    split = PartitionSpec("worlds")

    def local(state, cmd, key):
        return ticks(state, cmd, jax.random.fold_in(key, jax.lax.axis_index("worlds")))

    sharded = jax.shard_map(local, mesh=mesh, in_specs=(split, split, PartitionSpec()), out_specs=split)
    state0, cmd = jax.device_put((state0, cmd), NamedSharding(mesh, split))
    return jax.jit(lambda state, key: sharded(state, cmd, key)), state0


def check_split(worlds: int, devices: int, context: str = "") -> None:
    """A clear error unless ``worlds`` split evenly over ``devices`` devices this machine has
    (``context`` says where the worlds came from)."""
    present = len(jax.devices())
    if devices > present:
        raise UserError(f"{devices} devices asked for, {present} present ({jax.default_backend()})", field="--devices", fix="ask for at most the devices this machine has")
    if worlds % devices:
        raise UserError(
            f"{worlds} worlds{context} do not split evenly over {devices} devices",
            field="--devices",
            fix="use drones in flight that give a multiple of the device count in worlds",
        )


def measure(row: Row, repeats: int, trace: bool = False) -> dict[str, Any]:
    """One row of the physics benchmark; ``trace`` adds each kernel's time and its part of the
    tick (``sim.<part>`` labels: inputs, substeps, collisions, and unpack after the fused
    kernel)."""
    from .common import time_call

    run, state0 = build_run(row)
    t0 = time.perf_counter()
    compiled = run.lower(state0, jax.random.PRNGKey(1)).compile()
    compile_s = time.perf_counter() - t0
    keys = iter(jax.random.split(jax.random.PRNGKey(2), repeats + 1))
    median, times = time_call(lambda: compiled(state0, next(keys)), repeats)
    out = compiled(state0, jax.random.PRNGKey(3))
    finite = bool(jnp.all(jnp.isfinite(out.pos)))
    crashed = int(jnp.sum(out.crashed))
    fused = row.backend == "fused"
    result = {
        "backend": row.backend,
        "airframe": row.airframe,
        "drones_per_world": row.drones,
        "worlds": row.worlds,
        "drones_in_flight": row.drones * row.worlds,
        "ticks": row.ticks,
        "substeps": row.substeps,
        "unroll": row.unroll,
        "devices": row.devices,
        "stage_barriers": None if row.backend in sim.KERNEL_BACKENDS else sim.stage_barriers_on(row.config()),
        "fused_block": row.block if fused else None,
        "fused_warps": (row.warps or 4) if fused else None,  # 4: Pallas' default
        "compile_s": round(compile_s, 3),
        "median_s": median,
        "times_s": times,
        "drone_ticks_per_s": row.drones * row.worlds * row.ticks / median,
        "finite": finite,
        "crashed": crashed,
        "process_peak_memory_bytes": peak_device_memory_bytes(),
    }
    if trace:
        from .trace import trace_call

        result["trace"] = trace_call(compiled, (state0, jax.random.PRNGKey(4)), calls=min(repeats, 3))
    return result
