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


def floors(env_id: str, worlds: int, rollout_len: int, minibatches: int, epochs: int = 4, physics: str = "jax") -> dict[str, Any]:
    """The two floors of one MAPPO update (METHOD.md), from shapes alone: nothing is compiled or run.

    FLOPs are XLA's count of the update's HLO before optimisation. That count takes each loop
    body once, so the update is lowered twice, with ``minibatches`` and twice as many. A
    minibatch step's work is proportional to its rows, so the two counts give one minibatch
    row's FLOPs and the rest (one rollout step with its policy and value passes, and GAE's
    body, counted once). One update is then ``rollout_len`` rollout steps and ``epochs`` passes
    over every row. A minibatch step's work that is the same whatever its rows (the optimiser's
    step on the parameters, about 2e6 FLOPs for ``formation-v0``'s networks) lands in the
    rollout step's share, so it is counted ``rollout_len`` times rather than ``epochs *
    minibatches`` (the same at the defaults, 64 and 4 x 16); beside an update of thousands of
    worlds it is a millionth.

    The byte floor is what a fully fused update cannot avoid moving: every rollout step reads
    and writes the env state of every world; the trajectory's training rows are written once
    and read once an epoch.
    """
    env, params = make(env_id, physics=physics)

    def lowered_flops(m: int) -> tuple[float, Any]:  # the count, and the learner state's shapes
        config = PPOConfig(num_worlds=worlds, rollout_len=rollout_len, updates_per_chunk=1, epochs=epochs, minibatches=m)
        learner = make_learner(config, env, params)
        state = jax.eval_shape(learner.init, jax.random.PRNGKey(0))
        return float(learner.update_chunk.lower(state).cost_analysis()["flops"]), state

    rows = worlds * rollout_len  # world-steps: a training row holds every agent of one world at one step
    once_m, state = lowered_flops(minibatches)
    once_2m, _ = lowered_flops(2 * minibatches)
    per_row = (once_m - once_2m) / (rows / minibatches - rows / (2 * minibatches))
    per_rollout_step = once_m - per_row * rows / minibatches
    flops = rollout_len * per_rollout_step + epochs * rows * per_row

    nbytes = lambda tree: sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(tree))
    env_state = nbytes(state.env)
    obs = state.env.obs
    a = env.n_agents
    # One training row: each agent's view, mask, pre-squash action (4), log-prob, advantage and
    # value target, and the world's global state (a kickstarted stage's pilot actions, 4 floats
    # an agent more, are not counted: the benchmark's learner does not kickstart).
    row_bytes = (obs.agents_view.size + obs.global_state.size) // worlds * 4 + a * (1 + 4 * (4 + 3))
    trajectory = rows * row_bytes
    moved = rollout_len * 2 * env_state + trajectory * (1 + epochs)
    return {
        "env_id": env_id,
        "worlds": worlds,
        "rollout_len": rollout_len,
        "epochs": epochs,
        "minibatches": minibatches,
        "agent_steps": rows * a,
        "flops": flops,
        "flops_per_rollout_step": per_rollout_step,
        "flops_per_training_row": per_row,
        "bytes": moved,
        "env_state_bytes": env_state,
        "trajectory_bytes": trajectory,
    }
