"""The curriculum runner: stage by stage, train in jitted chunks, gate, transfer, checkpoint.

``run`` reads top to bottom: load and check the curriculum, open (or resume) the run folder,
then for each stage: build its env and learner, start from scratch or from ``init_from``, and
loop over chunks (train, check for NaN, log, self-play bookkeeping, gate, checkpoint) until the
gate passes or the budget and the extra budget are spent. A stage that fails stops the run with
a non-zero exit; it never silently moves on.

Keys: the run key is ``PRNGKey(seed)``; stage s (its position in the curriculum) uses
``fold_in(run, s)``; its learner starts from ``fold_in(stage, 0)`` (every training episode key
descends from there) and gate attempt a evaluates episode i with
``fold_in(fold_in(fold_in(stage, 1), a), i)``, so evaluation never reuses a training key.

Run folder: ``run.json`` (what was run), ``checkpoints/latest.npz`` (full learner state, host
progress and the opponent pool, atomically replaced), ``stages/<id>.npz`` (each passed stage's
networks), ``metrics.jsonl``, ``tensorboard/``, ``results.json``, ``report.md``, ``plots/``,
``audit/`` (the signed audit log: one record per chunk, per gate attempt and per change of reward
weights; ``audit/keys/`` holds the run-local key when no ``--audit-key`` is given).

Several processes (``--distributed``, ``distributed.py``): every process runs this same loop in
step; only process 0 (``ctx.writer``) touches the run folder, and what the others need from it
(a checkpoint, an earlier stage's networks, re-read reward weights) it reads and broadcasts.

Reward weights: the stage's env is built over ``--rewards`` (default the project registry);
between chunks a changed file's new weights go into the running state without a recompile
(``reweight``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import pydantic
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

from .. import distributed
from ..envs.core import TICK_S
from ..audit import AuditLog
from ..errors import UserError
from ..learn import checkpoint as ckpt
from ..learn import networks as nets
from ..audit import digest as trajectory
from ..learn.mappo import Learner, LearnerState, PPOConfig, ValueNorm, make_evaluator, make_learner
from ..learn.selfplay import SnapshotPool
from ..rewards.registry import default_registry_path
from ..struct import replace
from .audit_trail import StageAudit, open_log, plain
from .gate import GateResult, judge
from .report import MetricsLog, write_report
from .schema import Curriculum, Stage, load_curriculum
from .reweight import RegistryWatcher, Reweight
from .stage_env import StageEnv, build_stage_env

# Learner sizes per preset: ``smoke`` fits a laptop CPU, ``full`` one H100/H200. A stage's
# ``overrides.learner`` goes on top.
PRESETS: dict[str, dict[str, Any]] = {
    "smoke": dict(num_worlds=64, rollout_len=64, updates_per_chunk=4, epochs=4, minibatches=4, learning_rate=1e-3),
    "full": dict(num_worlds=2048, rollout_len=64, updates_per_chunk=4, epochs=4, minibatches=16, learning_rate=1e-3),
}
CHECKPOINT_EVERY = {"smoke": 10, "full": 5}  # chunks
SNAPSHOT_EVERY = 5  # chunks between frozen self-play snapshots


class StageFailed(Exception):
    exit_code = 3


class TrainingDiverged(Exception):
    exit_code = 4


@dataclasses.dataclass(frozen=True)
class RunOptions:
    curriculum: Path
    output: Path
    stages: str | None = None
    resume: bool = False
    preset: str = "smoke"
    seed: int | None = None
    checkpoint_every: int | None = None
    progress: bool = True
    from_run: Path | None = None  # another run folder whose stages/ may serve init_from
    audit_key: Path | None = None  # Ed25519 private key; default a run-local one under audit/keys/
    rewards: Path | None = None  # reward registry file; default the project's
    # PPOConfig fields set for every stage on top of the preset and the stage's overrides
    # (``--learner KEY=VALUE``): the operator's last word, so a GPU run can size the learner.
    learner: dict[str, Any] = dataclasses.field(default_factory=dict)
    # Seconds of stage wall time after which a stage stops training and takes its gate one
    # last time (pass or fail, as at the end of its budget): a cap for lent machines.
    stage_time_limit_s: float | None = None
    # Called after every chunk with (stage id, chunk, learner): tests use it to change files mid-run.
    between_chunks: Callable[[str, int, Learner], None] | None = None


@dataclasses.dataclass
class StageProgress:
    """Host-side counters of the stage in flight (saved in every checkpoint)."""

    chunk: int = 0
    episodes: int = 0
    budget: int = 0
    phase: str = "train"  # "train", then "extra" after a failed gate at the end of the budget
    attempts: int = 0
    window_episodes: int = 0  # training episodes since the last gate attempt
    window_successes: int = 0
    wall_s: float = 0.0
    stopped_by: str = ""  # what ended training: "gate", "budget" or "time limit"
    world_steps: int = 0
    opponents: list[int] = dataclasses.field(default_factory=list)
    last_gate: dict | None = None  # the latest attempt's GateResult, and the chunk whose actor it judged
    last_gate_chunk: int = -1


@dataclasses.dataclass
class RunContext:
    curriculum: Curriculum
    options: RunOptions
    seed: int
    run: dict
    log: MetricsLog
    results: list[dict]
    tb_step: int = 0
    audit: AuditLog | None = None  # None on processes other than the writer
    writer: bool = True  # this process owns the run folder (process 0)

    @property
    def registry_path(self) -> Path:
        return self.options.rewards or default_registry_path()


# -- the run ----------------------------------------------------------------------------------


def run(options: RunOptions) -> list[dict]:
    curriculum = load_curriculum(options.curriculum)
    stages = curriculum.select(options.stages, file=options.curriculum)
    if options.preset not in PRESETS:
        raise UserError(f"unknown preset {options.preset!r}", field="--preset", fix=f"use one of {sorted(PRESETS)}")
    seed = curriculum.seed if options.seed is None else options.seed
    for stage in stages:  # every stage's learner settings are checked before the run folder exists
        _learner_config(options.preset, stage, options.curriculum, options.learner)
    if options.rewards is not None and not Path(options.rewards).is_file():
        raise UserError("reward registry file not found", file=options.rewards, field="--rewards", fix="pass a registry YAML file (see rewards/registry.yaml), or leave --rewards out for the project's")
    out = options.output
    run_info = _run_identity(options, curriculum, stages, seed)
    writer = distributed.is_writer()
    doc = distributed.from_writer(lambda: _open_run_folder(options, run_info))
    ctx = RunContext(
        curriculum=curriculum, options=options, seed=seed, run=run_info,
        log=MetricsLog(out, offset=doc["jsonl_offset"] if doc else None, purge_step=doc["tb_step"] if doc else None) if writer else NoMetricsLog(),
        results=list(doc["results"]) if doc else [], tb_step=doc["tb_step"] if doc else 0, writer=writer,
    )
    try:
        if writer:
            ctx.audit = open_log(out, run_info, options.audit_key, resume=options.resume)
        if options.resume and ctx.audit is not None:
            ctx.audit.append({"kind": "resume", "stage_index": doc["stage_index"] if doc else 0, "chunk": doc["progress"]["chunk"] if doc and doc.get("in_stage") else 0})
            ctx.audit.checkpoint()
        first = doc["stage_index"] if doc else 0
        for index in range(first, len(stages)):
            resume_doc = doc if (doc and index == doc["stage_index"] and doc.get("in_stage")) else None
            result = run_stage(ctx, stages, index, resume_doc)
            ctx.results.append(result)
            if writer:
                ckpt.atomic_write_bytes(out / "results.json", json.dumps({"run": run_info, "results": ctx.results}, indent=2).encode())
            if not result["passed"]:
                if writer:
                    _close_log_and_report(ctx)
                why = "its --stage-time-limit" if result["stopped_by"] == "time limit" else "budget plus extra budget"
                raise StageFailed(
                    f"stage {result['id']} did not pass its gate after {result['episodes']:,} episodes ({why}): "
                    f"{result['gate_summary']}. The run stops here; report: {out / 'report.md'}"
                )
            _save_between_stages(ctx, index + 1)
        if writer:
            _close_log_and_report(ctx)
        return ctx.results
    finally:
        if ctx.audit is not None:
            ctx.audit.close()
        ctx.log.close()


def _close_log_and_report(ctx: RunContext) -> None:
    """The run's last words: close the audit log (its final signed checkpoint), then write the
    report, whose audit section verifies the closed log."""
    if ctx.audit is not None:
        ctx.audit.close()
        ctx.audit = None
    write_report(ctx.options.output, ctx.run, ctx.results)


def _open_run_folder(options: RunOptions, run_info: dict) -> dict | None:
    """The writer's side of opening the run folder: check a resume (returns the latest
    checkpoint's document, if any) or start a fresh folder with its run.json (returns None)."""
    out = options.output
    latest = out / "checkpoints" / "latest.npz"
    if options.resume:
        _check_resumable(out, run_info)
        return ckpt.read_document(latest) if latest.exists() else None
    if (out / "run.json").exists():
        raise UserError("the output folder already holds a run", file=out, fix="pass --resume to continue it, or choose another --output")
    out.mkdir(parents=True, exist_ok=True)
    ckpt.atomic_write_bytes(out / "run.json", json.dumps(run_info, indent=2).encode())
    return None


class NoMetricsLog:
    """What processes other than the writer log to: nothing (``MetricsLog``'s interface)."""

    offset = 0

    def write(self, record: dict, step: int, scalars: dict | None = None) -> None:
        pass

    def close(self) -> None:
        pass


def run_stage(ctx: RunContext, stages: list[Stage], index: int, resume_doc: dict | None) -> dict:
    stage = stages[index]
    opts = ctx.options
    file = opts.curriculum
    setup_started = time.perf_counter()
    built = build_stage_env(stage.env, stage.overrides.env, file, registry_path=ctx.registry_path, rewards=stage.rewards)
    env, env_params = built.env, built.params
    config = _learner_config(opts.preset, stage, file, opts.learner)
    learner = make_learner(config, env, env_params, devices=_devices(config, file, stage.id))
    stage_key = jax.random.fold_in(jax.random.PRNGKey(ctx.seed), [s.id for s in ctx.curriculum.stages].index(stage.id))
    evaluate = make_evaluator(env, env_params, stage.eval_episodes, digests=True)
    audit = _stage_audit(ctx, stage, built, config)
    watcher = RegistryWatcher.start(ctx.registry_path, env.task, env.reward_program, stage.rewards, np.asarray(env_params.reward_weights))
    agents = int(np.sum(np.asarray(env_params.team_mask)))
    pool = SnapshotPool.empty() if learner.selfplay else None

    if resume_doc is not None:
        state, pool, prog = _restore(ctx, learner, resume_doc)
        state = learner.place(_weights_from_file(stage, state, env_params))
        note = resume_doc["note"]
    else:
        state = learner.init(jax.random.fold_in(stage_key, 0))
        state, note = _start_from(ctx, learner, state, stage)
        prog = StageProgress(budget=stage.episodes)
        if pool is not None:
            pool.add(state.actor, "start")
            prog.opponents = pool.draw(config.opponent_pool, (ctx.seed, index, 0), config.scripted_opponents)
        state = learner.place(replace(state, opponents=pool.stacked(prog.opponents)) if pool is not None else state)

    prog.wall_s += time.perf_counter() - setup_started  # building, compiling init, transfer
    every = opts.checkpoint_every or CHECKPOINT_EVERY[opts.preset]
    gate: GateResult | None = None
    with _progress_bar(opts.progress and ctx.writer) as bar:
        task = bar.add_task(stage.id, total=prog.budget, completed=prog.episodes, stage=stage.id, updates=0, rate="-", success="-")
        while True:
            if _out_of_time(prog, opts):
                gate = _gate_now(ctx, stage, prog, evaluate, env_params, state, stage_key, agents, audit)
                prog.stopped_by = "gate" if gate.passed else "time limit"
                break
            if prog.episodes >= prog.budget:
                gate = _gate_now(ctx, stage, prog, evaluate, env_params, state, stage_key, agents, audit)
                if gate.passed or prog.phase == "extra":
                    prog.stopped_by = "gate" if gate.passed else "budget"
                    break
                prog.phase, prog.budget = "extra", prog.budget + stage.extra_budget
                bar.update(task, total=prog.budget)
                if stage.extra_budget == 0:
                    prog.stopped_by = "budget"
                    break
            t0 = time.perf_counter()
            state, metrics = learner.update_chunk(state)
            metrics = jax.device_get(metrics)
            seconds = time.perf_counter() - t0
            if not bool(metrics["finite"]):
                raise TrainingDiverged(f"stage {stage.id}, chunk {prog.chunk + 1}: NaN or Inf in the loss or the parameters; training stopped. {_last_good(opts.output)}")
            prog.chunk += 1
            first_episode = prog.episodes
            prog.episodes += int(metrics["episodes"])
            prog.window_episodes += int(metrics["episodes"])
            prog.window_successes += int(metrics["sum_success"])
            prog.wall_s += seconds
            prog.world_steps += config.updates_per_chunk * config.rollout_len * config.num_worlds
            success = _log_chunk(ctx, stage, prog, metrics, seconds, learner, agents)
            _audit(ctx, audit, audit.chunk_body(chunk=prog.chunk, first_episode=first_episode, metrics=metrics, parameters=ckpt.tree_digest(distributed.to_host(state.actor))))
            for body in audit.episode_batches(chunk=prog.chunk, first_episode=first_episode, log=metrics["episode_log"]):
                _audit(ctx, audit, body)
            if opts.between_chunks is not None:
                opts.between_chunks(stage.id, prog.chunk, learner)
            change = distributed.from_writer(lambda: _shareable(watcher.poll()))
            if change is not None:
                state, env_params = _apply_reweight(ctx, stage, prog, change, state, env_params, audit)
            if pool is not None:
                _selfplay_bookkeeping(ctx, index, prog, pool, metrics, state, config)
                state = learner.place(replace(state, opponents=pool.stacked(prog.opponents)))
            bar.update(task, completed=min(prog.episodes, prog.budget), updates=int(state.updates), rate=f"{learner.agent_steps_per_chunk() / seconds:.3g}", success=f"{success:.2f}")
            due = _gate_due(prog, stage, config)
            if due:
                gate = _attempt_gate(ctx, stage, prog, evaluate, env_params, state, stage_key, agents, audit)
                if gate.passed:
                    prog.stopped_by = "gate"
                    break
            elif due is None:  # a full round below the trigger: the next round is judged on its own
                prog.window_episodes = prog.window_successes = 0
            if prog.chunk % every == 0:
                _save_in_stage(ctx, index, learner, state, pool, prog, note)

    assert gate is not None
    networks = _networks(state)
    if ctx.writer:
        ckpt.save(opts.output / "stages" / f"{stage.id}.npz", networks, {"stage": stage.id, "gate": dataclasses.asdict(gate), "bft_council": stage.bft_council})
    steps = prog.world_steps * agents
    return {
        "id": stage.id, "env": stage.env, "passed": gate.passed, "episodes": prog.episodes, "world_steps": prog.world_steps,
        "agent_steps": steps, "wall_s": prog.wall_s, "agent_steps_per_s": steps / max(prog.wall_s, 1e-9),
        "threshold": stage.success_threshold, "gate": dataclasses.asdict(gate), "gate_summary": gate.summary(),
        "attempts": prog.attempts, "stopped_by": prog.stopped_by, "note": note, "audit_records": audit.records,
        "learner": config.model_dump(mode="json"), "elo": pool.document() if pool is not None else None,
        "peak_device_memory_bytes": distributed.peak_device_memory_bytes(),
    }


# -- pieces of the stage loop -------------------------------------------------------------------


def _out_of_time(prog: StageProgress, opts: RunOptions) -> bool:
    return opts.stage_time_limit_s is not None and prog.chunk > 0 and prog.wall_s >= opts.stage_time_limit_s


# The deterministic policy the gate flies usually does better than the stochastic one that
# trains, so the gate is tried once the training success rate reaches half the threshold over a
# round of episodes (one per world; each failed attempt doubles the round, up to 8, so
# evaluation stays a small share of the time). Rounds are judged one by one, not cumulatively.
GATE_TRIGGER = 0.5


def _gate_due(prog: StageProgress, stage: Stage, config: PPOConfig) -> bool | None:
    """True when the round of training episodes since the last attempt (or the last round) is
    full and met the trigger; None when it is full and did not, so that the next round is
    judged on its own episodes (a stage that learns late is not held back by its early
    failures); False while the round is filling."""
    window = config.num_worlds * 2 ** min(prog.attempts, 3)
    if prog.window_episodes < window:
        return False
    return True if prog.window_successes >= GATE_TRIGGER * stage.success_threshold * prog.window_episodes else None


def gate_key(seed: int, stage_index: int, attempt: int) -> jax.Array:
    """Gate attempt ``attempt`` (0-based) of the curriculum's stage ``stage_index``: its episode
    i starts from ``fold_in(gate_key(...), i)``. Replay rebuilds episodes from these inputs."""
    stage_key = jax.random.fold_in(jax.random.PRNGKey(seed), stage_index)
    return jax.random.fold_in(jax.random.fold_in(stage_key, 1), attempt)


def gate_actor_file(run_dir: Path, stage_id: str, attempt: int) -> Path:
    """Where the actor a gate attempt flew is kept (1-based attempt), so replay can fly it again."""
    return run_dir / "gates" / stage_id / f"attempt-{attempt}.npz"


def _gate_now(ctx: RunContext, stage: Stage, prog: StageProgress, evaluate, env_params, state: LearnerState, stage_key: jax.Array, agents: int, audit: StageAudit) -> GateResult:
    """The gate's verdict on the actor as it stands at the end of the budget or the time limit:
    the last attempt's when no chunk has trained since it. Flying the same actor again on new
    seeds would only cost the evaluation's time and give it a second draw at passing."""
    if prog.last_gate is not None and prog.last_gate_chunk == prog.chunk:
        return GateResult(**prog.last_gate)
    return _attempt_gate(ctx, stage, prog, evaluate, env_params, state, stage_key, agents, audit)


def _attempt_gate(ctx: RunContext, stage: Stage, prog: StageProgress, evaluate, env_params, state: LearnerState, stage_key: jax.Array, agents: int, audit: StageAudit) -> GateResult:
    t0 = time.perf_counter()
    stage_index = [s.id for s in ctx.curriculum.stages].index(stage.id)
    key = gate_key(ctx.seed, stage_index, prog.attempts)
    # The actor as host arrays: each process evaluates on its own first device (across processes
    # the same episodes, so every process reaches the same verdict without a broadcast).
    actor = distributed.to_host(state.actor)
    ev = jax.device_get(evaluate(actor, key, env_params))  # env_params: with any re-read reward weights
    final = ev.final
    gate = judge(
        final.success, final.metrics["return"], np.asarray(final.step) * TICK_S, final.metrics["hard_stops"], final.metrics["crashes"],
        threshold=stage.success_threshold, agents=agents,
    )
    attempt_key = prog.attempts
    prog.attempts += 1
    prog.window_episodes = prog.window_successes = 0
    prog.last_gate, prog.last_gate_chunk = dataclasses.asdict(gate), prog.chunk
    networks = _networks(state)
    if ctx.writer:
        _record_gate(ctx, stage, prog, audit, gate, ev, networks, env_params, stage_index, attempt_key)
    prog.wall_s += time.perf_counter() - t0
    print(f"[{stage.id}] gate attempt {prog.attempts} after {prog.episodes:,} episodes: {gate.summary()}", flush=True)
    return gate


def _record_gate(ctx: RunContext, stage: Stage, prog: StageProgress, audit: StageAudit, gate: GateResult, ev, networks: dict, env_params, stage_index: int, attempt_key: int) -> None:
    """The writer's part of a gate attempt: the flown actor's file, the metrics line and the
    audit record with everything replay needs."""
    final = ev.final
    actor_file = gate_actor_file(ctx.options.output, stage.id, prog.attempts)
    # Saved like a stage file (networks and document), so the same loaders read it.
    networks_digest = ckpt.save(actor_file, networks, {"stage": stage.id, "attempt": prog.attempts, "bft_council": stage.bft_council})
    record = {"kind": "gate", "stage": stage.id, "attempt": prog.attempts, "stage_episodes": prog.episodes, **dataclasses.asdict(gate)}
    ctx.log.write(record, ctx.tb_step, {f"{stage.id}/gate_lower_bound": gate.lower_bound, f"{stage.id}/gate_success": gate.success_rate})
    replay = {
        "key": {"seed": ctx.seed, "stage_index": stage_index, "attempt": attempt_key},
        "rule": "episode i: fold_in(fold_in(fold_in(fold_in(PRNGKey(seed), stage_index), 1), attempt), i)",
        "actor_file": str(actor_file.relative_to(ctx.options.output)), "actor_file_sha256": _file_sha256(actor_file),
        "networks_digest": networks_digest, "reward_weights": np.asarray(env_params.reward_weights).tolist(),
        "episodes": [
            {"i": i, "return": float(final.metrics["return"][i]), "success": bool(final.success[i]), "ticks": int(final.step[i]), "digest": d}
            for i, d in enumerate(trajectory.digest_hex(ev.digests))
        ],
    }
    _audit(ctx, audit, audit.gate_body(attempt=prog.attempts, stage_episodes=prog.episodes, gate=dataclasses.asdict(gate), parameters=ckpt.tree_digest(networks["actor"]), replay=replay))


def _networks(state: LearnerState) -> dict:
    """What a stage file (and a gate attempt's file) holds: the networks, not the optimiser
    (host arrays; a collective across processes, so every process calls it)."""
    return distributed.to_host({"actor": state.actor, "critic": state.critic, "value_norm": state.value_norm})


def _file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _log_chunk(ctx: RunContext, stage: Stage, prog: StageProgress, m: dict, seconds: float, learner: Learner, agents: int) -> float:
    episodes = float(m["episodes"])
    per = lambda k: float(m[k]) / episodes if episodes else 0.0
    success = per("sum_success")
    mean_len_s = per("sum_length") * TICK_S
    record = {
        "kind": "chunk", "stage": stage.id, "chunk": prog.chunk, "stage_episodes": prog.episodes, "episodes": int(episodes),
        "world_steps": prog.world_steps, "agent_steps_per_s": learner.agent_steps_per_chunk() / seconds, "seconds": seconds,
        "success_rate": success, "mean_return": per("sum_return"),
        "mean_reward": per("sum_return") / (max(agents, 1) * mean_len_s) if mean_len_s else 0.0,
        "hard_stop_episodes": int(m["sum_hard_stops"]), "crashes": int(m["sum_crashes"]),
        **{k: float(m[k]) for k in ("loss", "policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction", "teacher_loss", "teacher_weight")},
    }
    ctx.tb_step += 1
    scalars = {f"{stage.id}/{k}": record[k] for k in ("success_rate", "mean_return", "mean_reward", "loss", "value_loss", "entropy", "approx_kl", "teacher_loss", "agent_steps_per_s")}
    ctx.log.write(record, ctx.tb_step, scalars)
    return success


def _selfplay_bookkeeping(ctx: RunContext, index: int, prog: StageProgress, pool: SnapshotPool, m: dict, state: LearnerState, config: PPOConfig) -> None:
    pool.score(prog.opponents, np.asarray(m["outcomes"]))
    if prog.chunk % SNAPSHOT_EVERY == 0:
        pool.add(state.actor, f"chunk{prog.chunk}")
    prog.opponents = pool.draw(config.opponent_pool, (ctx.seed, index, prog.chunk), config.scripted_opponents)
    ctx.log.write({"kind": "elo", "chunk": prog.chunk, **pool.document()}, ctx.tb_step, {"selfplay/learner_elo": pool.ratings["learner"]})


def _start_from(ctx: RunContext, learner: Learner, state: LearnerState, stage: Stage) -> tuple[LearnerState, str]:
    """Fresh networks, or the ``init_from`` stage's: the actor widened with zero weights if the
    observation grew; the critic (and its value normalisation) only if its input is unchanged."""
    if stage.init_from is None:
        return state, "Started from freshly initialised networks."
    path, prev, prev_passed = distributed.from_writer(lambda: _read_init_from(ctx, stage))
    actor = prev["actor"]
    old_in = nets.input_size(actor)
    if old_in > learner.actor_input_size:
        raise UserError(f"stage {stage.id}'s observation ({learner.actor_input_size} inputs) is smaller than {stage.init_from}'s ({old_in})", file=ctx.options.curriculum, field="init_from")
    if [l["w"].shape[1] for l in actor["layers"]] != [l["w"].shape[1] for l in state.actor["layers"]]:
        raise UserError(f"stage {stage.id}'s actor_hidden differs from {stage.init_from}'s, so its actor cannot start from it", file=ctx.options.curriculum, field="overrides.learner.actor_hidden")
    widened = old_in < learner.actor_input_size
    actor = jax.tree_util.tree_map(jnp.asarray, nets.widen_inputs(actor, learner.actor_input_size))
    if learner.config.restart_exploration:
        actor = {**actor, "log_std": state.actor["log_std"]}  # the fresh state's: init_log_std
    same_critic = jax.tree_util.tree_structure(prev["critic"]) == jax.tree_util.tree_structure(state.critic) and all(
        a.shape == b.shape for a, b in zip(jax.tree_util.tree_leaves(prev["critic"]), jax.tree_util.tree_leaves(state.critic))
    )
    critic, value_norm = (prev["critic"], prev["value_norm"]) if same_critic else (state.critic, state.value_norm)
    state = learner.adopt(state, actor, jax.tree_util.tree_map(jnp.asarray, critic), jax.tree_util.tree_map(jnp.asarray, value_norm))
    origin = "" if path.parent.parent == ctx.options.output else f" (from {path.parent.parent})"
    note = f"Started from {stage.init_from}'s actor{origin}" + (f" (first layer widened from {old_in} to {learner.actor_input_size} inputs with zero weights)" if widened else "")
    note += " and critic." if same_critic else "; fresh critic (its input, the global state, changed size)."
    note += " Exploration noise restarted at init_log_std." if learner.config.restart_exploration else ""
    note += "" if prev_passed else f" {stage.init_from} had not passed its gate."
    return state, note


def _read_init_from(ctx: RunContext, stage: Stage) -> tuple[Path, dict, bool]:
    """The ``init_from`` stage's file (this run's, else ``--from-run``'s), its networks, and
    whether that stage passed its gate."""
    folders = [ctx.options.output] + ([ctx.options.from_run] if ctx.options.from_run else [])
    candidates = [f / "stages" / f"{stage.init_from}.npz" for f in folders]
    path = next((p for p in candidates if p.exists()), None)
    if path is None:
        raise UserError(
            f"stage {stage.id} starts from {stage.init_from}, which has no final networks in {' or '.join(str(c.parent) for c in candidates)}",
            file=ctx.options.curriculum, field="init_from",
            fix=f"run {stage.init_from} first (add it to --stages), or name a run that finished it with --from-run",
        )
    prev, doc = ckpt.load(path, stage_file_template(path))
    return path, prev, bool((doc.get("gate") or {}).get("passed", True))


def stage_file_template(path: Path) -> dict:
    """A template shaped like a stage file's networks (their layer counts and sizes, read from
    its manifest), for ``checkpoint.load``."""
    shapes: dict[str, dict[str, list[int]]] = {"actor": {}, "critic": {}}
    for name, shape in ckpt.leaf_shapes(path).items():
        for net in shapes:
            if name.startswith(f"['{net}']"):
                shapes[net][name.removeprefix(f"['{net}']")] = shape

    def network(leaves: dict[str, list[int]]) -> dict:
        layers = sorted({int(k.split("][")[1]) for k in leaves if k.startswith("['layers']")})
        out = {"layers": [{"w": np.zeros(leaves[f"['layers'][{i}]['w']"], np.float32), "b": np.zeros(leaves[f"['layers'][{i}]['b']"], np.float32)} for i in layers]}
        if "['log_std']" in leaves:
            out["log_std"] = np.zeros(leaves["['log_std']"], np.float32)
        return out

    zero = np.float32(0.0)
    return {"actor": network(shapes["actor"]), "critic": network(shapes["critic"]), "value_norm": ValueNorm(mean=zero, var=zero, count=zero)}


def _learner_config(preset: str, stage: Stage, file: Path, command_line: dict[str, Any] | None = None) -> PPOConfig:
    """The preset's sizes, then the stage's ``overrides.learner``, then ``--learner`` values."""
    command_line = command_line or {}
    try:
        return PPOConfig(**{**PRESETS[preset], **stage.overrides.learner, **command_line})
    except pydantic.ValidationError as err:
        first = err.errors()[0]
        field = ".".join(str(p) for p in first["loc"])
        message = f"stage {stage.id}: " + first["msg"].removeprefix("Value error, ")
        if field in command_line or (not field and command_line):  # a field, or a combination, the command line set
            where = {"field": "--learner " + (field or ", ".join(f"{k}={v}" for k, v in command_line.items()))}
        else:
            where = {"file": file, "field": f"stages.{stage.id}.overrides.learner" + (f".{field}" if field else "")}
        raise UserError(message, **where, fix="see PPOConfig in learn/mappo.py for the fields and ranges") from None


def _last_good(out: Path) -> str:
    latest = out / "checkpoints" / "latest.npz"
    if latest.exists():
        return f"The last good checkpoint is intact: {latest} (fix the cause, e.g. a smaller learning_rate or reward_scale in overrides.learner, and --resume)."
    return "No checkpoint had been written yet in this run; nothing was lost but this stage's training."


def _devices(config: PPOConfig, file: Path, stage_id: str) -> list | None:
    """The learner's devices: every process's in a multi-process run (the worlds must divide
    among them, or the processes would train apart); else the local ones when the worlds divide."""
    if jax.process_count() > 1:
        devices = jax.devices()
        if config.num_worlds % len(devices):
            raise UserError(
                f"num_worlds ({config.num_worlds}) must be a multiple of the {len(devices)} devices of the {jax.process_count()} processes",
                file=file, field=f"stages.{stage_id}.overrides.learner.num_worlds", fix=f"use a multiple of {len(devices)} (the full preset's 2048 divides by 8 GPUs x up to 256 hosts)",
            )
        return devices
    devices = jax.local_devices()
    return devices if len(devices) > 1 and config.num_worlds % len(devices) == 0 else None


# -- audit records and reward weights -------------------------------------------------------------


def _stage_audit(ctx: RunContext, stage: Stage, built: StageEnv, config: PPOConfig) -> StageAudit:
    return StageAudit(
        stage=stage.id, audit_every=stage.audit_every, curriculum_sha256=ctx.run["curriculum_sha256"],
        registry_digest=built.env.reward_program.registry_digest, scenario_digest=built.scenario_digest,
        env_params_digest=ckpt.tree_digest(built.params), learner=config.model_dump(mode="json"),
    )


def _audit(ctx: RunContext, audit: StageAudit, body: dict) -> None:
    """One record, signed at once: a checkpoint per record keeps the unsigned tail at zero (a
    chunk takes seconds; a signature, microseconds). Only the writer holds the log; the others
    count the records so every process reports the same results."""
    if ctx.audit is not None:
        ctx.audit.append(body)
        ctx.audit.checkpoint()
    audit.records += 1


def _apply_reweight(ctx: RunContext, stage: Stage, prog: StageProgress, change: Reweight, state: LearnerState, env_params, audit: StageAudit):
    """New weights into the batched env state (W, T) and the evaluator's parameters: same shapes
    and dtypes, so neither the chunk nor the evaluator recompiles."""
    where = f"[{stage.id}] chunk {prog.chunk}"
    if change.kind == "invalid":
        print(f"warning: {where}: the reward registry no longer loads; keeping the old weights: {change.message}", flush=True)
        record = {"kind": "reward_weights_rejected", "stage": stage.id, "chunk": prog.chunk, "reason": change.message}
    elif change.kind == "structure":
        print(f"{where}: {change.message}", flush=True)
        record = {"kind": "reward_structure_changed", "stage": stage.id, "chunk": prog.chunk, "registry_sha256": change.registry_digest, "note": change.message}
    else:
        old = state.env.params.reward_weights
        new = _like(jnp.broadcast_to(jnp.asarray(change.weights, old.dtype), old.shape), old)
        state = replace(state, env=replace(state.env, params=replace(state.env.params, reward_weights=new)))
        env_params = replace(env_params, reward_weights=jnp.asarray(change.weights, env_params.reward_weights.dtype))
        audit.registry_digest = change.registry_digest
        audit.env_params_digest = ckpt.tree_digest(env_params)
        record = {"kind": "reward_weights", "stage": stage.id, "chunk": prog.chunk, "changes": change.changes, "registry_sha256": change.registry_digest}
        print(f"{where}: reward weights re-read from {ctx.registry_path}: {change.changes or 'no weight changed'}", flush=True)
    ctx.log.write(record, ctx.tb_step, {})
    _audit(ctx, audit, plain(record))
    return state, env_params


def _shareable(change: Reweight | None) -> Reweight | None:
    """A poll's result without its compiled program (closures do not pickle), as the writer
    broadcasts it: the others need only the weights and the registry's digest."""
    return dataclasses.replace(change, program=None, digest=change.registry_digest) if change is not None else None


def _weights_from_file(stage: Stage, state: LearnerState, env_params) -> LearnerState:
    """A resumed stage flies the registry as it is now: if the file changed while the run was
    down, the checkpoint's weights give way to the file's (the audit records' digests say so)."""
    old = state.env.params.reward_weights
    if np.array_equal(distributed.to_host(old)[0], np.asarray(env_params.reward_weights)):
        return state
    print(f"[{stage.id}] resume: the reward registry changed since the checkpoint; training on its current weights", flush=True)
    new = _like(jnp.broadcast_to(env_params.reward_weights.astype(old.dtype), old.shape), old)
    return replace(state, env=replace(state.env, params=replace(state.env.params, reward_weights=new)))


def _like(new: jax.Array, old: jax.Array) -> jax.Array:
    """``new`` placed as ``old`` is: jit's cache keys on sharding and on whether an argument is
    committed to its devices, so a mismatch in either would recompile the chunk. Across
    processes ``old`` is a global array; each process cuts its own shards from ``new``."""
    if not old.committed:
        return new
    if old.is_fully_addressable:
        return jax.device_put(new, old.sharding)
    host = np.asarray(new)
    return jax.make_array_from_callback(host.shape, old.sharding, lambda index: host[index])


# -- checkpoints --------------------------------------------------------------------------------


def _save_in_stage(ctx: RunContext, index: int, learner: Learner, state: LearnerState, pool: SnapshotPool | None, prog: StageProgress, note: str) -> None:
    doc = {
        "stage_index": index, "in_stage": True, "progress": dataclasses.asdict(prog), "note": note,
        "pool": pool.document() if pool is not None else None, "results": ctx.results,
        "jsonl_offset": ctx.log.offset, "tb_step": ctx.tb_step,
    }
    # Gathered on every process (a collective across processes), written by the writer alone.
    tree = distributed.to_host({"learner": state, "pool": pool.snapshots if pool is not None else []})
    if ctx.writer:
        ckpt.save(ctx.options.output / "checkpoints" / "latest.npz", tree, doc)


def _save_between_stages(ctx: RunContext, next_index: int) -> None:
    doc = {"stage_index": next_index, "in_stage": False, "results": ctx.results, "jsonl_offset": ctx.log.offset, "tb_step": ctx.tb_step}
    if ctx.writer:
        ckpt.save(ctx.options.output / "checkpoints" / "latest.npz", {}, doc)


def checkpoint_template(learner: Learner, doc: dict) -> dict:
    """The tree ``checkpoint.load`` reads a ``latest.npz`` with document ``doc`` into: the
    learner state and the opponent pool's snapshots (host zeros of their shapes)."""
    template_state = jax.eval_shape(learner.init, jax.random.PRNGKey(0))
    template_state = jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), template_state)
    pool_doc = doc.get("pool")
    return {"learner": template_state, "pool": [template_state.actor] * len(pool_doc["names"]) if pool_doc else []}


def _restore(ctx: RunContext, learner: Learner, doc: dict) -> tuple[LearnerState, SnapshotPool | None, StageProgress]:
    pool_doc = doc.get("pool")
    tree = distributed.from_writer(lambda: ckpt.load(ctx.options.output / "checkpoints" / "latest.npz", checkpoint_template(learner, doc))[0])
    state = jax.tree_util.tree_map(jnp.asarray, tree["learner"]) if jax.process_count() == 1 else learner.place(tree["learner"])
    pool = None
    if pool_doc:
        pool = SnapshotPool(snapshots=list(tree["pool"]), names=list(pool_doc["names"]), ratings=dict(pool_doc["ratings"]), record={k: list(v) for k, v in pool_doc["record"].items()}, capacity=pool_doc["capacity"])
    return state, pool, StageProgress(**doc["progress"])


# -- run identity -------------------------------------------------------------------------------


def _run_identity(options: RunOptions, curriculum: Curriculum, stages: list[Stage], seed: int) -> dict:
    device = jax.devices()[0]
    return {
        "curriculum": str(options.curriculum),
        "curriculum_name": curriculum.name,
        "curriculum_sha256": hashlib.sha256(Path(options.curriculum).read_bytes()).hexdigest(),
        "stages": [s.id for s in stages],
        "preset": options.preset,
        "learner": dict(options.learner),
        "stage_time_limit_s": options.stage_time_limit_s,
        "seed": seed,
        "from_run": str(options.from_run) if options.from_run else None,
        "rewards": str(options.rewards or default_registry_path()),
        "device": f"{jax.device_count()} x {device.device_kind} ({device.platform})",
        "processes": jax.process_count(),
        "jax": jax.__version__,
    }


def _check_resumable(out: Path, run_info: dict) -> None:
    path = out / "run.json"
    if not path.exists():
        raise UserError("no run to resume here (run.json is missing)", file=out, fix="start the run without --resume")
    before = json.loads(path.read_text())
    for key in ("curriculum_sha256", "stages", "preset", "learner", "seed"):
        if before.get(key, {} if key == "learner" else None) != run_info[key]:
            raise UserError(
                f"this run was started with {key} = {before.get(key)!r}, not {run_info[key]!r}",
                file=path, fix="resume with the same curriculum file, --stages, --preset, --learner and --seed, or start a new --output",
            )


def _progress_bar(enabled: bool) -> Progress:
    return Progress(
        TextColumn("[bold]{task.fields[stage]}"),
        BarColumn(),
        TextColumn("{task.completed:,.0f}/{task.total:,.0f} episodes"),
        TextColumn("update {task.fields[updates]}"),
        TextColumn("{task.fields[rate]} agent-steps/s"),
        TextColumn("success {task.fields[success]}"),
        TextColumn("ETA (budget)"),
        TimeRemainingColumn(),
        disable=not enabled,
        transient=False,
    )
