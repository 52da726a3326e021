"""Physics throughput in drone-ticks/s: one drone advanced one 50 ms control tick, the
controller cascade and every substep included, over worlds x drones and both backends.

Drones hover in a grid (no collisions) and track random velocity setpoints, so the whole
cascade is exercised. Each timed call runs ``ticks`` ticks inside one ``lax.scan``.
"""

from __future__ import annotations

import time
from typing import Any

import jax
import jax.numpy as jnp

from ..distributed import peak_device_memory_bytes
from ..sim import simulator as sim


def build_run(
    backend: str,
    airframe: str,
    drones: int,
    worlds: int,
    ticks: int,
    substeps: int,
    unroll: bool,
    block: int = 128,
    stage_barriers: bool | None = None,
    warps: int | None = None,
):
    config = sim.SimConfig(
        n_drones=drones, substeps=substeps, backend=backend, unroll=unroll, fused_block=block, fused_warps=warps, stage_barriers=stage_barriers
    )
    params = sim.make_params(config, airframe, dt=0.05)
    side = int(jnp.ceil(jnp.sqrt(drones)))
    idx = jnp.arange(drones)
    pos = jnp.stack([(idx % side) * 5.0, (idx // side) * 5.0, jnp.full((drones,), -20.0)], axis=-1)
    state0 = jax.vmap(lambda _: sim.init_state(params, pos))(jnp.arange(worlds))
    key = jax.random.PRNGKey(0)
    cmd = jax.random.uniform(key, (worlds, drones, 4), minval=-1.0, maxval=1.0) * jnp.array([3.0, 3.0, 1.0, 0.5])
    step = sim.make_batched_step(config, airframe)

    @jax.jit
    def run(state, key):
        def body(s, k):
            return step(params, s, cmd, jax.random.split(k, worlds)), None

        return jax.lax.scan(body, state, jax.random.split(key, ticks))[0]

    return run, state0


def measure(
    backend: str,
    airframe: str,
    drones: int,
    worlds: int,
    ticks: int,
    substeps: int,
    unroll: bool,
    repeats: int,
    block: int = 128,
    stage_barriers: bool | None = None,
    warps: int | None = None,
    trace: bool = False,
) -> dict[str, Any]:
    """One row of the physics benchmark; ``trace`` adds each kernel's time and its part of the
    tick (``sim.<part>`` labels: inputs, substeps, collisions, and pack/unpack around the fused
    kernel)."""
    from .common import time_call

    run, state0 = build_run(backend, airframe, drones, worlds, ticks, substeps, unroll, block, stage_barriers, warps)
    t0 = time.perf_counter()
    compiled = run.lower(state0, jax.random.PRNGKey(1)).compile()
    compile_s = time.perf_counter() - t0
    keys = iter(jax.random.split(jax.random.PRNGKey(2), repeats + 1))
    median, times = time_call(lambda: compiled(state0, next(keys)), repeats)
    out = compiled(state0, jax.random.PRNGKey(3))
    finite = bool(jnp.all(jnp.isfinite(out.pos)))
    crashed = int(jnp.sum(out.crashed))
    row = {
        "backend": backend,
        "airframe": airframe,
        "drones_per_world": drones,
        "worlds": worlds,
        "drones_in_flight": drones * worlds,
        "ticks": ticks,
        "substeps": substeps,
        "unroll": unroll,
        "stage_barriers": sim.stage_barriers_on(sim.SimConfig(n_drones=drones, backend=backend, stage_barriers=stage_barriers)) if backend != "fused" else None,
        "fused_block": block if backend == "fused" else None,
        "fused_warps": (warps or 4) if backend == "fused" else None,
        "compile_s": round(compile_s, 3),
        "median_s": median,
        "times_s": times,
        "drone_ticks_per_s": drones * worlds * ticks / median,
        "finite": finite,
        "crashed": crashed,
        "process_peak_memory_bytes": peak_device_memory_bytes(),
    }
    if trace:
        from .trace import trace_call

        row["trace"] = trace_call(compiled, (state0, jax.random.PRNGKey(4)), calls=min(repeats, 3))
    return row
