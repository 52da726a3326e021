"""End-to-end training throughput: agent-steps/s of whole MAPPO updates (rollout with the
policy, GAE, every epoch and minibatch), timed over jitted ``update_chunk`` calls after the
compile, for a registered id and a number of worlds."""

from __future__ import annotations

import time
from typing import Any

import jax

from ..distributed import peak_device_memory_bytes
from ..envs.registry import make
from ..learn.mappo import PPOConfig, make_learner


def measure(env_id: str, worlds: int, rollout_len: int, minibatches: int, repeats: int, epochs: int = 4, physics: str = "jax") -> dict[str, Any]:
    from .common import time_call

    env, params = make(env_id, physics=physics)
    config = PPOConfig(num_worlds=worlds, rollout_len=rollout_len, updates_per_chunk=1, epochs=epochs, minibatches=minibatches)
    learner = make_learner(config, env, params)
    state = learner.init(jax.random.PRNGKey(0))
    t0 = time.perf_counter()
    state, metrics = learner.update_chunk(state)
    jax.block_until_ready(metrics)
    compile_s = time.perf_counter() - t0
    box = [state]

    def one_chunk():
        box[0], m = learner.update_chunk(box[0])
        return m

    median, times = time_call(one_chunk, repeats)
    metrics = jax.device_get(one_chunk())
    steps = learner.agent_steps_per_chunk()
    return {
        "env_id": env_id,
        "physics": physics,
        "agents": env.n_agents,
        "adversaries": env.n_adversaries,
        "worlds": worlds,
        "rollout_len": rollout_len,
        "epochs": config.epochs,
        "minibatches": minibatches,
        "agent_steps_per_chunk": steps,
        "compile_s": round(compile_s, 3),
        "median_s": median,
        "times_s": times,
        "agent_steps_per_s": steps / median,
        "drone_ticks_per_s": steps / env.n_agents * env.n_drones / median,
        "finite": bool(metrics["finite"]),
        "process_peak_memory_bytes": peak_device_memory_bytes(),
    }
