"""The runner's audit records and live re-weighting, on tiny in-process CPU runs; scenario files
as curriculum stages."""

from __future__ import annotations

import json
import shutil
import textwrap
from pathlib import Path

import numpy as np
import pytest
from conftest import tiny_hover_curriculum

from defoneos_mava.audit import verify_log
from defoneos_mava.audit.segment import list_segments
from defoneos_mava.curriculum.reweight import RegistryWatcher
from defoneos_mava.curriculum.runner import RunOptions, StageFailed, run
from defoneos_mava.curriculum.stage_env import build_stage_env
from defoneos_mava.errors import UserError
from defoneos_mava.learn import checkpoint as ckpt

ROOT = Path(__file__).resolve().parents[1]
HOVER_PROFILE = "hover: {hover_hold: 20, crash: -10}"


def registry_copy(tmp_path: Path) -> Path:
    folder = tmp_path / "rewards"
    folder.mkdir()
    for name in ("registry.yaml", "custom.py"):
        shutil.copy(ROOT / "rewards" / name, folder / name)
    path = folder / "registry.yaml"
    assert HOVER_PROFILE in path.read_text()
    return path


def edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new))


def audit_bodies(run_dir: Path) -> list[dict]:
    from defoneos_mava.audit.messages import AuditRecord
    from defoneos_mava.audit.segment import RECORD_TOPIC, SegmentReader

    bodies = []
    for _, path in list_segments(run_dir / "audit"):
        bodies += [dict(AuditRecord.decode(m.data).body) for m in SegmentReader(path).messages() if m.topic == RECORD_TOPIC]
    return bodies


def test_watcher_applies_weights_rejects_bad_files_and_defers_structure(tmp_path):
    path = registry_copy(tmp_path)
    built = build_stage_env("hover-v0", {}, tmp_path / "c.yaml", registry_path=path)
    watcher = RegistryWatcher.start(path, built.env.task, built.env.reward_program, {}, np.asarray(built.params.reward_weights))
    assert watcher.poll() is None  # unchanged file
    edit(path, HOVER_PROFILE, "hover: {hover_hold: 35, crash: -10}")
    change = watcher.poll()
    assert change.kind == "weights" and change.changes == {"hover_hold": [20.0, 35.0]}
    path.write_text(path.read_text() + "\n  oops: [\n")
    assert watcher.poll().kind == "invalid"
    edit(path, "\n  oops: [\n", "")
    text = path.read_text()
    name = "hover_hold"
    i = text.index(f"name: {name}")
    j = text.index("expression:", i)
    k = text.index("\n", j)
    path.write_text(text[:j] + "expression: '0.0'" + text[k:])  # same term, new expression: a recompile
    assert watcher.poll().kind == "structure"


def test_stage_rewards_override_the_profile_and_unknown_terms_fail(tmp_path):
    built = build_stage_env("hover-v0", {}, tmp_path / "c.yaml", rewards={"hover_hold": 5.0})
    names = built.env.reward_program.names
    assert float(built.params.reward_weights[names.index("hover_hold")]) == 5.0
    with pytest.raises(UserError, match="nope"):
        build_stage_env("hover-v0", {}, tmp_path / "c.yaml", rewards={"nope": 1.0})


def test_stage_may_name_a_scenario_file(tmp_path, monkeypatch):
    from defoneos_mava.curriculum.schema import load_curriculum
    from defoneos_mava.learn.mappo import PPOConfig, make_learner

    monkeypatch.chdir(ROOT)  # the scenario path is relative to the working directory here
    cur = tmp_path / "c.yaml"
    cur.write_text(textwrap.dedent("""
        name: scn
        stages:
          - id: heathrow
            env: scenarios/scn-006-heathrow-swarm.yaml
            episodes: 10
            success_threshold: 0.5
            rewards: {crash: -3}
            overrides: {env: {episode_ticks: 50}}
          - id: heathrow_own_rules
            env: scenarios/scn-006-heathrow-swarm.yaml
            episodes: 10
            success_threshold: 0.5
            bft_council: none
            sigil_per_episode: 50
    """).lstrip())
    stage, own = load_curriculum(cur).stages
    # The scenario's council and audit rules apply where the stage sets none; a stage's own win.
    assert (stage.bft_council, stage.audit_every) == ("required", 1)
    assert (own.bft_council, own.audit_every) == ("none", 50)
    built = build_stage_env(stage.env, stage.overrides.env, cur, rewards=stage.rewards)
    assert built.scenario_digest and built.scenario_path.name == "scn-006-heathrow-swarm.yaml"
    assert int(built.params.episode_ticks) == 50
    assert float(built.params.reward_weights[built.env.reward_program.names.index("crash")]) == -3.0
    make_learner(PPOConfig(num_worlds=8, rollout_len=8, minibatches=2), built.env, built.params)  # builds (compiles lazily)
    with pytest.raises(UserError, match="not found"):
        build_stage_env("scenarios/nope.yaml", {}, cur)


def test_run_audits_every_chunk_reweights_without_recompile_and_resumes_the_chain(tmp_path):
    registry = registry_copy(tmp_path)
    cur = tiny_hover_curriculum(tmp_path / "tiny.yaml", episodes=40, threshold=1.0, extra={"bft_council": "required", "audit_every": 25})
    out = tmp_path / "run"
    cache_sizes: list[int] = []

    def between_chunks(stage: str, chunk: int, learner) -> None:
        cache_sizes.append(learner.update_chunk._cache_size())
        if chunk == 1:
            edit(registry, HOVER_PROFILE, "hover: {hover_hold: 35, crash: -10}")

    options = RunOptions(curriculum=cur, output=out, rewards=registry, progress=False, checkpoint_every=1, between_chunks=between_chunks)
    with pytest.raises(StageFailed):  # threshold 1.0: ends by budget
        run(options)
    assert len(cache_sizes) >= 2 and cache_sizes[-1] == cache_sizes[0] == 1, cache_sizes  # no recompile

    metrics = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines()]
    reweights = [m for m in metrics if m["kind"] == "reward_weights"]
    assert reweights and reweights[0]["changes"] == {"hover_hold": [20.0, 35.0]} and reweights[0]["chunk"] == 1

    log = verify_log(out, require_closed=True)
    assert (out / "audit" / "keys" / "audit_ed25519").stat().st_mode & 0o077 == 0
    bodies = audit_bodies(out)
    chunks = [b for b in bodies if b["kind"] == "training_chunk"]
    assert [b["chunk"] for b in chunks] == list(range(1, len(chunks) + 1))
    first = chunks[0]
    assert first["audit_every"] == 25 and first["stage_episodes"] == [0, first["episodes"]]
    assert set(first["digests"]) == {"parameters", "curriculum", "reward_registry", "env_params"}
    assert first["environment"]["platform"] == "cpu" and first["learner"]["num_worlds"] == 8
    assert chunks[1]["digests"]["env_params"] != first["digests"]["env_params"]  # the new weights
    assert chunks[1]["digests"]["reward_registry"] != first["digests"]["reward_registry"]
    audited = [b for b in bodies if b["kind"] == "reward_weights"]
    assert audited[0]["changes"] == {"hover_hold": [20.0, 35.0]} and len(audited[0]["registry_sha256"]) == 64
    assert any(b["kind"] == "gate" for b in bodies)
    batches = [b for b in bodies if b["kind"] == "episode_batch"]
    assert sum(b["episodes"]["count"] for b in batches) == sum(c["episodes"] for c in chunks)
    assert all(b["episodes"]["count"] <= 25 for b in batches)  # audit_every
    digests = [d for b in batches for d in b["episodes"]["trajectory_digest"]]
    assert len(set(digests)) == len(digests) and all(len(d) == 16 for d in digests)

    results = json.loads((out / "results.json").read_text())["results"]
    assert results[0]["audit_records"] == log.size == len(bodies)
    assert ckpt.read_document(out / "stages" / "s1.npz")["bft_council"] == "required"

    before = log.size
    with pytest.raises(StageFailed):
        run(RunOptions(curriculum=cur, output=out, rewards=registry, progress=False, checkpoint_every=1, resume=True))
    resumed = verify_log(out, require_closed=True)
    assert resumed.size > before and len(list_segments(out / "audit")) == 2
    assert resumed.key_id == log.key_id


def test_audit_key_choice(tmp_path, capsys):
    from defoneos_mava.audit import generate_key_files, key_id
    from defoneos_mava.curriculum.audit_trail import signing_key

    given = generate_key_files(tmp_path / "mine")
    run_dir = tmp_path / "run"
    assert key_id(signing_key(run_dir, given.private_key, resume=False).public_key()) == given.key_id
    assert not (run_dir / "audit" / "keys").exists()  # a given key leaves no run-local one
    local = signing_key(run_dir, None, resume=False)
    assert key_id(local.public_key()) in capsys.readouterr().out  # the key id, printed once
    again = signing_key(run_dir, None, resume=True)
    assert key_id(again.public_key()) == key_id(local.public_key()) and capsys.readouterr().out == ""
    other = tmp_path / "other"
    (other / "audit").mkdir(parents=True)
    (other / "audit" / "segment-0000.mcap").write_bytes(b"")
    with pytest.raises(UserError, match="--audit-key"):
        signing_key(other, None, resume=True)
