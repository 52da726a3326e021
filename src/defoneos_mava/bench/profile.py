"""Where an env step's time goes: the step timed whole (vmapped, and as ``step_batch``, which
training uses) and in its parts (the physics tick alone, the safety filter, everything after
physics, the reset that auto-reset runs), each part as its own jitted, vmapped call on the same
worlds, with XLA's count of its kernels, FLOPs and bytes.

A part timed alone is not exactly its share of the fused step (XLA fuses across the seams), but
the parts say which piece to work on, and the kernel count says whether a piece is bound by
launches (many small kernels at a few microseconds each) rather than by FLOPs or bytes."""

from __future__ import annotations

import dataclasses
import re
import time
from typing import Any

import jax

from ..distributed import peak_device_memory_bytes
from ..sim import simulator as sim
from ..envs.registry import make

# Opcodes in an optimised HLO module that launch no kernel of their own.
_NO_KERNEL = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "after-all", "partition-id", "replica-id"}
_INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%?[\w.\-]+\s*=\s*[^=]*?\s([a-z][a-z0-9\-]*)\(")


def kernel_count(hlo_text: str) -> int:
    """Instructions of the entry computation of an optimised HLO module that launch work: each
    fusion, custom call (a library kernel), copy or other op outside a fusion. A proxy for the
    kernels one call launches (a while loop's body would count once; the parts have none)."""
    count, inside = 0, False
    for line in hlo_text.splitlines():
        if line.startswith("ENTRY"):
            inside = True
            continue
        if inside:
            if line.startswith("}"):
                break
            m = _INSTRUCTION.match(line)
            if m and m.group(1) not in _NO_KERNEL:
                count += 1
    return count


def _timed(fn, args: tuple, repeats: int, trace: bool = False) -> dict[str, Any]:
    """Compile ``fn`` on ``args``, time it, and count its kernels; ``trace`` adds the kernel trace."""
    from .common import time_call

    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    median, _ = time_call(lambda: compiled(*args), repeats)
    cost = compiled.cost_analysis() or {}
    if isinstance(cost, list):  # older jax returned one dict per computation
        cost = cost[0] if cost else {}
    row = {
        "median_ms": median * 1e3,
        "compile_s": round(compile_s, 3),
        "kernels": kernel_count(compiled.as_text()),
        "flops": float(cost.get("flops", 0.0)),
        "bytes_accessed": float(cost.get("bytes accessed", 0.0)),
    }
    if trace:
        from .trace import trace_call

        try:
            row["trace"] = trace_call(compiled, args, calls=min(repeats, 5))
        except Exception as err:  # a profiler that cannot run here (no CUPTI, say) leaves the timings standing
            row["trace_error"] = f"{type(err).__name__}: {str(err)[:500]}"
            print(f"kernel trace failed: {row['trace_error']}", flush=True)
    return row


TRACED_PARTS = ("step_batch", "step_batch_fused")  # the parts ``trace`` follows kernel by kernel


def measure(
    env_id: str, worlds: int, repeats: int, include_fused: bool = False, include_vmapped: bool = True, trace: bool = False
) -> dict[str, Any]:
    """``include_fused`` adds the step and the tick on the fused physics; ``include_vmapped``
    (on by default) times ``vmap(step)`` and the shield's sweeps, slow to compile and run;
    ``trace`` records, for the whole ``step_batch``, each kernel's time and its part of the step."""
    env, params = make(env_id)
    state = jax.jit(jax.vmap(lambda k: env.reset(k, params)))(jax.random.split(jax.random.PRNGKey(0), worlds))
    actions = jax.random.uniform(jax.random.PRNGKey(1), (worlds, env.n_agents, 4), minval=-1.0, maxval=1.0)
    n = env.n_agents
    physics = sim.make_step(env.sim_config)

    cmd = jax.jit(jax.vmap(env.commands))(state, actions)  # what ``step`` hands the shield and the physics
    keys = jax.random.split(jax.random.PRNGKey(2), worlds)
    drones = jax.jit(jax.vmap(physics))(state.sim_params, state.sim, cmd, keys)
    parts = {
        "step": (lambda s, a: jax.vmap(env.step)(s, a), (state, actions)),
        "step_batch": (env.step_batch, (state, actions)),  # what training runs: the shield's sweeps only where needed
        "physics": (jax.vmap(physics), (state.sim_params, state.sim, cmd, keys)),
        "shield": (lambda s, c: jax.vmap(env.shield)(s, c[:, :n]), (state, cmd)),
        "after_physics": (lambda s, d: jax.vmap(lambda st, dr: env.advance(st, dr))(s, d), (state, drones)),
        "reset": (lambda s: jax.vmap(lambda st: env.reset(st.key, st.params))(s), (state,)),
    }
    if include_fused:  # the same step and tick with the physics in the fused kernel (SwarmEnv.physics)
        fused = dataclasses.replace(env, physics="fused")
        parts["step_batch_fused"] = (fused.step_batch, (state, actions))
        parts["physics_fused"] = (sim.make_batched_step(fused.sim_config, params_batched=True), (state.sim_params, state.sim, cmd, keys))
    if not include_vmapped:
        del parts["step"], parts["shield"]
    rows = {name: _timed(fn, args, repeats, trace and name in TRACED_PARTS) for name, (fn, args) in parts.items()}
    whole = "step" if include_vmapped else "step_batch"
    step_ms = rows[whole]["median_ms"]
    return {
        "env_id": env_id,
        "worlds": worlds,
        "agents": env.n_agents,
        "drones": env.n_drones,
        "parts": rows,
        "share_of": whole,
        "share_of_step": {k: v["median_ms"] / step_ms for k, v in rows.items() if k != whole},
        "drone_ticks_per_s": worlds * env.n_drones / (step_ms * 1e-3),
        "process_peak_memory_bytes": peak_device_memory_bytes(),
    }
