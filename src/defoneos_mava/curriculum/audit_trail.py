"""The runner's side of the audit room (docs/audit.md): which key signs, and what one record
says about one training chunk, one gate attempt or one change of reward weights.

The key is ``--audit-key`` (made by ``python -m defoneos_mava.audit keygen``), else a run-local
key generated under ``RUN/audit/keys/`` (0600). A run-local key lives beside the log it signs,
so it proves the log's integrity (nothing changed, dropped, reordered or added since it was
signed), not its authorship: whoever holds the run folder holds the key. Pin a key kept
elsewhere for that.

A resumed run continues the same chain in a new segment (``AuditLog`` verifies it first). The
runner restarts from its last learner checkpoint, so the chunks after it are trained, and
recorded, again; a ``resume`` record marks where.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from ..audit import AuditLog, generate_key_files, load_signing_key
from ..audit import digest as trajectory
from ..audit.fields import environment_field, episode_batch_record
from ..audit.keys import PRIVATE_KEY_FILE
from ..errors import UserError

RUN_LOCAL_KEYS = Path("audit") / "keys"


def run_origin(run_info: dict) -> str:
    """The log's name: stable across resumes (it does not depend on the folder's name)."""
    return f"{run_info['curriculum_name']}-seed{run_info['seed']}-{run_info['curriculum_sha256'][:12]}"


def signing_key(run_dir: Path, audit_key: Path | None, *, resume: bool) -> Ed25519PrivateKey:
    if audit_key is not None:
        return load_signing_key(audit_key)
    local = run_dir / RUN_LOCAL_KEYS / PRIVATE_KEY_FILE
    if local.exists():
        return load_signing_key(local)
    if resume and (run_dir / "audit").is_dir() and any((run_dir / "audit").glob("segment-*.mcap")):
        raise UserError("this run's audit log was signed with a key given by --audit-key", file=run_dir / "audit",
                        fix="resume with the same --audit-key")
    files = generate_key_files(run_dir / RUN_LOCAL_KEYS)
    print(f"audit: no --audit-key; generated a run-local key {files.key_id} in {files.private_key.parent} "
          "(it proves the log's integrity, not who wrote it)", flush=True)
    return load_signing_key(files.private_key)


def open_log(run_dir: Path, run_info: dict, audit_key: Path | None, *, resume: bool) -> AuditLog:
    key = signing_key(run_dir, audit_key, resume=resume)
    # A run killed before its audit log existed (or one from before audit logs) starts one now.
    has_log = (run_dir / "audit").is_dir() and any((run_dir / "audit").glob("segment-*.mcap"))
    return AuditLog.open(run_dir, key, origin=run_origin(run_info), resume=resume and has_log)


def plain(value: Any) -> Any:
    """A JSON value the canonical encoder accepts: numpy scalars and arrays as Python numbers and
    lists, non-finite floats as strings (canonical JSON refuses them)."""
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return plain(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        f = float(value)
        return f if math.isfinite(f) else repr(f)
    return value


@dataclasses.dataclass
class StageAudit:
    """What every record of one stage repeats: the digests and software that shaped it.
    ``env_params`` changes when reward weights are re-read."""

    stage: str
    audit_every: int
    curriculum_sha256: str
    registry_digest: str
    scenario_digest: str | None
    env_params_digest: str
    learner: dict
    environment: dict = dataclasses.field(default_factory=environment_field)
    records: int = 0

    def digests(self, parameters: str) -> dict[str, str]:
        d = {"parameters": parameters, "curriculum": self.curriculum_sha256, "reward_registry": self.registry_digest, "env_params": self.env_params_digest}
        if self.scenario_digest is not None:
            d["scenario"] = self.scenario_digest
        return d

    def chunk_body(self, *, chunk: int, first_episode: int, metrics: dict, parameters: str) -> dict:
        episodes = int(metrics["episodes"])
        return plain({
            "kind": "training_chunk", "stage": self.stage, "chunk": chunk,
            "stage_episodes": [first_episode, first_episode + episodes],  # [first, end) of the stage's training episodes
            "episodes": episodes, "successes": int(metrics["sum_success"]), "return_sum": float(metrics["sum_return"]),
            "hard_stops": int(metrics["sum_hard_stops"]), "crashes": int(metrics["sum_crashes"]),
            # Each finished episode's trajectory digest follows in episode_batch records, audit_every
            # episodes to a record (the chunk's last one may hold fewer).
            "audit_every": self.audit_every,
            "digests": self.digests(parameters), "environment": self.environment, "learner": self.learner,
        })

    def episode_batches(self, *, chunk: int, first_episode: int, log: dict) -> list[dict]:
        """The chunk's finished training episodes, ``audit_every`` to a record, in the order they
        ended (rollout step, then world): world, result and trajectory digest of each."""
        finished = np.asarray(log["finished"])  # (K * T, W)
        steps, worlds = np.nonzero(finished)
        digests = trajectory.digest_hex(np.asarray(log["digest"])[steps, worlds])
        bodies = []
        for start in range(0, len(steps), self.audit_every):
            part = slice(start, start + self.audit_every)
            keys = {
                "rule": "training episodes start from each world's AutoReset key chain (from the stage key); they replay "
                "with the stage, from its seed, not one by one (the policy changes at every update)",
                "stage_episode": list(range(first_episode + start, first_episode + min(start + self.audit_every, len(steps)))),
                "world": worlds[part].tolist(), "chunk_step": steps[part].tolist(),
            }
            body = episode_batch_record(
                stage=self.stage, chunk=chunk, episode_keys=keys, returns=np.asarray(log["return"])[steps[part], worlds[part]],
                lengths=np.asarray(log["length"])[steps[part], worlds[part]], successes=np.asarray(log["success"])[steps[part], worlds[part]],
                trajectory_digests=digests[part], digests={"curriculum": self.curriculum_sha256, "reward_registry": self.registry_digest, "env_params": self.env_params_digest},
                environment=self.environment,
            )
            bodies.append(plain(body))
        return bodies

    def gate_body(self, *, attempt: int, stage_episodes: int, gate: dict, parameters: str, replay: dict) -> dict:
        """A gate attempt: its verdict, and per evaluation episode its return, success, length and
        trajectory digest, with what ``python -m defoneos_mava.replay`` needs to fly it again."""
        return plain({"kind": "gate", "stage": self.stage, "attempt": attempt, "stage_episodes": stage_episodes, "gate": gate, "digests": self.digests(parameters), "replay": replay})
