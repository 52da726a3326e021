"""Env throughput in agent-steps/s: one agent advanced one 50 ms step with its observation,
reward and auto-reset included, for each registered id. Random actions in [-1, 1]."""

from __future__ import annotations

import time
from typing import Any

import jax
import jax.numpy as jnp

from ..distributed import peak_device_memory_bytes
from ..envs.core import AutoReset
from ..envs.registry import make


def world_counts(env_id: str, worlds: list[int], total: list[int] | None) -> list[int]:
    """World counts to time: as given, or enough worlds to keep `total` drones in flight."""
    if total is None:
        return worlds
    env, _ = make(env_id)
    return [max(1, t // env.n_drones) for t in total]


def measure(env_id: str, worlds: int, ticks: int, repeats: int, physics: str = "jax", trace: bool = False) -> dict[str, Any]:
    """One row: ``ticks`` auto-reset steps of ``worlds`` worlds in one ``lax.scan``, timed whole.
    ``trace`` adds each kernel's time and its part of the step (``env.<part>`` labels), per
    call of ``ticks`` steps."""
    from .common import time_call

    env, params = make(env_id, physics=physics)
    wrapped = AutoReset(env)
    state0 = jax.jit(jax.vmap(lambda k: wrapped.reset(k, params)))(jax.random.split(jax.random.PRNGKey(0), worlds))
    step = wrapped.step_batch  # as training steps its worlds

    @jax.jit
    def run(state, key):
        def body(s, k):
            a = jax.random.uniform(k, (worlds, env.n_agents, 4), minval=-1.0, maxval=1.0)
            s = step(s, a)
            return s, jnp.sum(s.info["episode_finished"])

        return jax.lax.scan(body, state, jax.random.split(key, ticks))

    t0 = time.perf_counter()
    compiled = run.lower(state0, jax.random.PRNGKey(1)).compile()
    compile_s = time.perf_counter() - t0
    keys = iter(jax.random.split(jax.random.PRNGKey(2), repeats + 1))
    median, times = time_call(lambda: compiled(state0, next(keys)), repeats)
    final, finished = compiled(state0, jax.random.PRNGKey(3))
    row = {
        "env_id": env_id,
        "physics": physics,
        "agents": env.n_agents,
        "worlds": worlds,
        "ticks": ticks,
        "compile_s": round(compile_s, 3),
        "median_s": median,
        "times_s": times,
        "agent_steps_per_s": worlds * env.n_agents * ticks / median,
        "drones": env.n_drones,
        "drone_ticks_per_s": worlds * env.n_drones * ticks / median,  # red drones fly in the same physics
        "episodes_finished": int(finished.sum()),
        "finite": bool(jnp.all(jnp.isfinite(final.obs.agents_view))),
        "process_peak_memory_bytes": peak_device_memory_bytes(),
    }
    if trace:
        from .trace import trace_call

        row["trace"] = trace_call(compiled, (state0, jax.random.PRNGKey(4)), calls=min(repeats, 3))
    return row
