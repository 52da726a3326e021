"""Replay from the audit log: fly a gate episode again and compare its trajectory digest.

Every gate attempt's record holds, per evaluation episode, its return, success, length and
trajectory digest (``learn.mappo.trajectory_fold``: every drone's full physical state and the
rewards, bit for bit, at every step), the key rule's inputs, the reward weights in force and the
file of the actor it flew (``RUN/gates/<stage>/attempt-<k>.npz``, its SHA-256 in the record).
Replay verifies the log, rebuilds the stage's env from the run's curriculum, checks the actor
file against the record, re-runs the attempt's evaluation batch (the same compiled program) and
compares episode N's digest: equal on the same software stack and device kind, bit for bit.

``alone=True`` also re-simulates episode N by itself. XLA may fuse a batch of one differently,
so on some devices the lone run's floats differ in the last bits; it is reported, not required.
Training episodes are not replayed one by one: the stochastic policy changes at every update
inside an episode. Training replays as a whole, from the seed, to the parameter digests the
training records hold.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import jax
import jax.numpy as jnp

from ..audit import digest as trajectory
from ..audit import verify_log
from ..errors import UserError
from ..learn import checkpoint as ckpt
from ..learn.mappo import make_evaluator
from ..struct import replace
from .schema import load_curriculum
from .stage_env import build_stage_env


@dataclasses.dataclass(frozen=True)
class ReplayResult:
    stage: str
    attempt: int
    episode: int
    recorded: str
    replayed: str
    alone: str | None
    recorded_return: float
    replayed_return: float

    @property
    def matches(self) -> bool:
        return self.recorded == self.replayed


def gate_records(run_dir: Path, public_key=None) -> list[dict]:
    """The gate records of a verified audit log, in order."""
    found: list[dict] = []
    verify_log(run_dir, public_key=public_key, on_record=lambda r: found.append(r.body) if r.body.get("kind") == "gate" else None)
    return found


def pick(records: list[dict], stage: str | None, attempt: int | None, run_dir: Path) -> dict:
    if not records:
        raise UserError("the audit log holds no gate records", file=run_dir / "audit", fix="replay a run that reached a gate")
    stage = stage or records[-1]["stage"]
    mine = [r for r in records if r["stage"] == stage]
    if not mine:
        raise UserError(f"no gate records for stage {stage!r}", file=run_dir / "audit", field="--stage", fix=f"use one of {sorted({r['stage'] for r in records})}")
    if attempt is None:
        return mine[-1]
    for r in mine:
        if r["attempt"] == attempt:
            return r
    raise UserError(f"stage {stage} has no gate attempt {attempt}", field="--attempt", fix=f"use one of {[r['attempt'] for r in mine]}")


@dataclasses.dataclass(frozen=True)
class AuditedAttempt:
    """A gate attempt rebuilt from a verified log: its record, env, parameters and actor."""

    record: dict
    env: object
    params: object
    actor: object
    key: jax.Array

    def check_episode(self, episode: int) -> None:
        n = len(self.record["replay"]["episodes"])
        if not 0 <= episode < n:
            raise UserError(f"gate attempt {self.record['attempt']} of {self.record['stage']} has episodes 0 to {n - 1}", field="--episode")


def load_attempt(run_dir: Path, *, stage: str | None = None, attempt: int | None = None, public_key=None) -> AuditedAttempt:
    """Verify the log, pick the gate attempt and rebuild what it flew (curriculum, reward weights
    and actor file checked against the run and the record)."""
    record = pick(gate_records(run_dir, public_key), stage, attempt, run_dir)
    info = record["replay"]
    run = json.loads((run_dir / "run.json").read_text())
    curriculum_file = Path(run["curriculum"])
    if not curriculum_file.exists() or hashlib.sha256(curriculum_file.read_bytes()).hexdigest() != run["curriculum_sha256"]:
        raise UserError("the run's curriculum file is missing or changed since the run", file=curriculum_file, fix="restore the file the run used (its SHA-256 is in run.json)")
    curriculum = load_curriculum(curriculum_file)
    spec = curriculum.stage(record["stage"])
    built = build_stage_env(spec.env, spec.overrides.env, curriculum_file, registry_path=run.get("rewards"), rewards=spec.rewards)
    weights = jnp.asarray(info["reward_weights"], jnp.float32)
    if weights.shape != built.params.reward_weights.shape:
        raise UserError("the reward registry's terms differ from the run's", file=run.get("rewards"), fix="replay with the registry file the run used")
    params = replace(built.params, reward_weights=weights)
    actor_file = run_dir / info["actor_file"]
    if not actor_file.exists() or hashlib.sha256(actor_file.read_bytes()).hexdigest() != info["actor_file_sha256"]:
        raise UserError("the gate attempt's actor file is missing or differs from the audited one", file=actor_file, fix="restore the run folder's gates/ files")
    from .runner import gate_key, stage_file_template

    networks, _ = ckpt.load(actor_file, stage_file_template(actor_file))
    actor = jax.tree_util.tree_map(jnp.asarray, networks["actor"])
    key = gate_key(info["key"]["seed"], info["key"]["stage_index"], info["key"]["attempt"])
    return AuditedAttempt(record, built.env, params, actor, key)


def replay_episode(run_dir: Path, episode: int, *, stage: str | None = None, attempt: int | None = None, alone: bool = False, public_key=None) -> ReplayResult:
    a = load_attempt(run_dir, stage=stage, attempt=attempt, public_key=public_key)
    a.check_episode(episode)
    episodes = a.record["replay"]["episodes"]
    ev = jax.device_get(make_evaluator(a.env, a.params, len(episodes), digests=True)(a.actor, a.key))
    replayed = trajectory.digest_hex(ev.digests)[episode]
    lone = None
    if alone:
        # Episode i of the batch starts from fold_in(key, i); a batch of one from fold_in(k, 0).
        lone = trajectory.digest_hex(jax.device_get(_alone(a.env, a.params, a.actor, jax.random.fold_in(a.key, episode))))[0]
    return ReplayResult(
        stage=a.record["stage"], attempt=a.record["attempt"], episode=episode, recorded=episodes[episode]["digest"], replayed=replayed,
        alone=lone, recorded_return=episodes[episode]["return"], replayed_return=float(ev.final.metrics["return"][episode]),
    )


def replay_track(run_dir: Path, episode: int, *, stage: str | None = None, attempt: int | None = None, public_key=None):
    """Episode N of a gate attempt, flown by itself with every tick kept (``views.Track``) for
    the operator views. It is the lone run (``alone``), so on some devices its floats may differ
    from the audited batch's in the last bits; ``replay_episode`` is the audit check."""
    from ..learn.mappo import policy_mode
    from ..views import record_episode

    a = load_attempt(run_dir, stage=stage, attempt=attempt, public_key=public_key)
    a.check_episode(episode)
    title = f"{a.record['stage']} gate attempt {a.record['attempt']} episode {episode}"
    return record_episode(a.env, a.params, lambda s, k: policy_mode(a.actor, s.obs.agents_view), jax.random.fold_in(a.key, episode), title=title)


def _alone(env, params, actor, episode_key: jax.Array) -> jax.Array:
    """Episode ``episode_key`` by itself (a batch of one on the evaluation's loop), its digest as (1, 2)."""
    from ..envs.rollout import run_episode_traced
    from ..learn.mappo import policy_mode, trajectory_fold

    @jax.jit
    def run(key: jax.Array) -> jax.Array:
        _, d = run_episode_traced(env, params, lambda s, k: policy_mode(actor, s.obs.agents_view), key, int(params.episode_ticks), trajectory_fold, trajectory.init_digest(1)[0])
        return d[None]

    return run(episode_key)
