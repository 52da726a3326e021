"""ONNX export: the graph matches the JAX actor to 1e-5 over 10,000 observations, and a stage
marked ``bft_council: required`` leaves only with a quorum approval of that exact checkpoint,
or stamped not for deployment; refusals write nothing."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import onnx
import onnxruntime as ort
import pytest
from conftest import tiny_hover_curriculum

from defoneos_mava.council import ApprovalBundle, AuditCheckpoint, Reviewer, Roster, Statement, sign_verdict
from defoneos_mava.council.files import write_json
from defoneos_mava.council.keys import new_private_key, public_bytes
from defoneos_mava.envs.registry import make
from defoneos_mava.export_onnx import main
from defoneos_mava.learn import checkpoint as ckpt
from defoneos_mava.learn import networks as nets
from defoneos_mava.learn.mappo import ValueNorm, policy_mode
from defoneos_mava.sim.controller import VELOCITY_BOUNDS

ROOT = Path(__file__).resolve().parents[1]
NOW = 1_800_000_000
DAY = 86_400

CURRICULUM = """
name: tiny-release
stages:
  - {id: s1_hover, env: hover-v0, episodes: 8, success_threshold: 0.1, eval_episodes: 10}
  - {id: s7_bvr, env: hover-v0, episodes: 8, success_threshold: 0.1, eval_episodes: 10, init_from: s1_hover, bft_council: required}
"""


def trained_like_actor(seed: int, obs_dim: int, hidden=(128, 128)) -> dict:
    """The learner's own actor initialiser, with the output layer's gain raised from 0.01 to
    about 1 so the means spread over the tanh's curved and saturated parts, as a trained one does."""
    actor = nets.init_actor(jax.random.PRNGKey(seed), nets.ID_FEATURES + obs_dim, hidden, -0.5)
    actor["layers"][-1]["w"] = actor["layers"][-1]["w"] * 150.0
    actor["layers"][0]["b"] = jax.random.normal(jax.random.PRNGKey(seed + 1), actor["layers"][0]["b"].shape) * 0.1
    return actor


def save_stage(path: Path, actor: dict, stage: str) -> Path:
    """A stage file in the runner's layout (see curriculum/runner.py: run_stage)."""
    critic = nets.init_critic(jax.random.PRNGKey(9), 40, (16,))
    zero = np.float32(0.0)
    ckpt.save(path, {"actor": actor, "critic": critic, "value_norm": ValueNorm(mean=zero, var=zero, count=zero)}, {"stage": stage, "gate": {"passed": True}})
    return path


def make_run(folder: Path, stages_done=("s1_hover", "s7_bvr"), seed: int = 0) -> Path:
    """A run folder as the runner leaves it: run.json naming its curriculum (and its sha256)."""
    folder.mkdir(parents=True)
    curriculum = folder / "tiny-release.yaml"
    curriculum.write_text(textwrap.dedent(CURRICULUM).lstrip())
    run = {"curriculum": str(curriculum), "curriculum_sha256": hashlib.sha256(curriculum.read_bytes()).hexdigest(), "stages": ["s1_hover", "s7_bvr"]}
    (folder / "run.json").write_text(json.dumps(run))
    (folder / "stages").mkdir()
    for i, stage in enumerate(stages_done):
        save_stage(folder / "stages" / f"{stage}.npz", trained_like_actor(seed + i, 120), stage)
    return folder


def make_approval(folder: Path, checkpoint: Path, plan=(28, 3, 2), stage: str = "s7_bvr", council=None) -> tuple[Path, Path]:
    """(bundle, roster): a 33-reviewer council's verdicts on a statement naming ``checkpoint``."""
    keys, roster = council or new_council()
    statement = Statement(
        checkpoint_sha256=hashlib.sha256(checkpoint.read_bytes()).hexdigest(), report_sha256="cc" * 32,
        audit=AuditCheckpoint(size=64, root="dd" * 32), stage=stage, expires=NOW + 14 * DAY, issued=NOW,
    )
    kinds = ["approve"] * plan[0] + ["reject"] * plan[1] + ["abstain"] * plan[2]
    verdicts = tuple(sign_verdict(k, statement.digest, v) for k, v in zip(keys, kinds))
    folder.mkdir(parents=True, exist_ok=True)
    write_json(folder / "approval.json", ApprovalBundle(statement, verdicts, roster.to_json()).to_json())
    write_json(folder / "roster.json", roster.to_json())
    return folder / "approval.json", folder / "roster.json"


def new_council(n: int = 33, threshold: int = 23):
    keys = [new_private_key() for _ in range(n)]
    return keys, Roster(1, NOW + 365 * DAY, threshold, tuple(Reviewer(f"r{i}", public_bytes(k)) for i, k in enumerate(keys)))


def export(capsys, *argv) -> tuple[int, str, str]:
    try:
        code = main(["--now", str(NOW), *map(str, argv)])
    except SystemExit as exit_:
        code = exit_.code
    out = capsys.readouterr()
    return code, out.out, out.err


def props(path: Path) -> dict[str, str]:
    return {p.key: p.value for p in onnx.load(str(path)).metadata_props}


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    return make_run(tmp_path_factory.mktemp("export") / "run")


# -- parity ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id, schema", [("hover-v0", "obs_v1"), ("selfplay-v0", "obs_v2")])
def test_onnx_matches_the_jax_actor_over_10000_observations(tmp_path, capsys, env_id, schema):
    env, _ = make(env_id)
    actor = trained_like_actor(3, env.obs_size)
    stage_file = save_stage(tmp_path / "stage.npz", actor, "s_parity")
    code, out, err = export(capsys, "--checkpoint", stage_file, "--output", tmp_path / "policy.onnx", "--not-for-deployment")
    assert code == 0, err
    # 10,000 observations as 625 worlds of 16 agent slots, through the evaluator's own policy_mode.
    rng = np.random.default_rng(7)
    obs = rng.uniform(-2.0, 2.0, (625, nets.MAX_AGENTS, env.obs_size)).astype(np.float32)
    reference = np.asarray(jax.jit(jax.vmap(policy_mode, in_axes=(None, 0)))(actor, jnp.asarray(obs)) * jnp.asarray(VELOCITY_BOUNDS))
    session = ort.InferenceSession(str(tmp_path / "policy.onnx"), providers=["CPUExecutionProvider"])
    assert [(i.name, i.shape) for i in session.get_inputs()] == [("obs", ["batch", env.obs_size]), ("agent_index", ["batch"])]
    assert [(o.name, o.shape) for o in session.get_outputs()] == [("action", ["batch", 4])]
    slots = np.tile(np.arange(nets.MAX_AGENTS, dtype=np.int64), 625)
    got = session.run(["action"], {"obs": obs.reshape(-1, env.obs_size), "agent_index": slots})[0].reshape(reference.shape)
    bounds = np.asarray(VELOCITY_BOUNDS, np.float64)
    # In the actor's own units (the action in [-1, 1]); in m/s float32 cannot promise 1e-5 on a
    # 15 m/s setpoint (export/parity.py), so there the bound is the same error times the bounds.
    assert np.max(np.abs(got - reference) / bounds) <= 1e-5
    assert np.max(np.abs(got - reference)) <= 1e-5 * bounds.max()
    assert np.mean(np.abs(reference) > 0.9 * np.asarray(VELOCITY_BOUNDS)) > 0.05  # the test reaches saturation
    meta = props(tmp_path / "policy.onnx")
    assert meta["defoneos.observation_schema"] == schema and meta["defoneos.stage"] == "s_parity"
    assert json.loads(meta["defoneos.action_bounds"]) == list(VELOCITY_BOUNDS)
    assert meta["defoneos.checkpoint_sha256"] == hashlib.sha256(stage_file.read_bytes()).hexdigest()


# -- the council gate ---------------------------------------------------------------------------------


def test_a_required_stage_is_refused_without_approval_and_nothing_is_written(run, capsys, tmp_path):
    out_file = tmp_path / "policy.onnx"
    code, _, err = export(capsys, "--checkpoint", run / "stages" / "s7_bvr.npz", "--output", out_file)
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert "s7_bvr.npz:" in err and "bft_council: required" in err and "Fix: pass --approval" in err
    assert not out_file.exists() and not list(tmp_path.iterdir())


def test_a_quorum_approval_of_the_exact_checkpoint_is_accepted_and_stamped(run, capsys, tmp_path):
    stage_file = run / "stages" / "s7_bvr.npz"
    bundle, roster = make_approval(tmp_path / "council", stage_file)
    code, out, err = export(capsys, "--checkpoint", stage_file, "--output", tmp_path / "policy.onnx", "--approval", bundle, "--roster", roster)
    assert code == 0, err
    assert "APPROVED 28-3-2" in out
    meta = props(tmp_path / "policy.onnx")
    assert meta["defoneos.approval"] == hashlib.sha256(bundle.read_bytes()).hexdigest()
    assert meta["defoneos.approval_tally"] == "APPROVED 28-3-2"
    assert meta["defoneos.checkpoint_sha256"] == hashlib.sha256(stage_file.read_bytes()).hexdigest()
    assert meta["defoneos.stage"] == "s7_bvr" and meta["defoneos.observation_schema"] == "obs_v1"
    assert meta["defoneos.council"].startswith("required")


def test_a_run_folder_exports_its_final_stage(run, capsys, tmp_path):
    bundle, roster = make_approval(tmp_path / "council", run / "stages" / "s7_bvr.npz")
    code, _, err = export(capsys, "--checkpoint", run, "--output", tmp_path / "policy.onnx", "--approval", bundle, "--roster", roster)
    assert code == 0, err and props(tmp_path / "policy.onnx")["defoneos.stage"] == "s7_bvr"
    unfinished = make_run(tmp_path / "unfinished", stages_done=("s1_hover",))
    code, _, err = export(capsys, "--checkpoint", unfinished, "--output", tmp_path / "other.onnx", "--not-for-deployment")
    assert code == 2 and "final stage 's7_bvr' has not finished" in err and not (tmp_path / "other.onnx").exists()


def test_a_stage_that_needs_no_council_exports_without_approval(run, capsys, tmp_path):
    code, _, err = export(capsys, "--checkpoint", run / "stages" / "s1_hover.npz", "--output", tmp_path / "s1.onnx")
    assert code == 0, err
    assert props(tmp_path / "s1.onnx")["defoneos.approval"] == "not-required"


def test_an_unreadable_rule_requires_approval(run, capsys, tmp_path):
    """A copy without its run folder, or a curriculum edited since the run, fails closed."""
    alone = tmp_path / "s1_hover.npz"
    alone.write_bytes((run / "stages" / "s1_hover.npz").read_bytes())
    code, _, err = export(capsys, "--checkpoint", alone, "--output", tmp_path / "a.onnx")
    assert code == 2 and "cannot be read (no run.json beside the checkpoint)" in err
    edited = make_run(tmp_path / "edited")
    (edited / "tiny-release.yaml").write_text((edited / "tiny-release.yaml").read_text().replace("bft_council: required", "bft_council: none"))
    code, _, err = export(capsys, "--checkpoint", edited / "stages" / "s7_bvr.npz", "--output", tmp_path / "b.onnx")
    assert code == 2 and "has changed since the run" in err
    assert not (tmp_path / "a.onnx").exists() and not (tmp_path / "b.onnx").exists()


def test_not_for_deployment_bypasses_and_is_stamped(run, capsys, tmp_path):
    code, _, err = export(capsys, "--checkpoint", run / "stages" / "s7_bvr.npz", "--output", tmp_path / "drill.onnx", "--not-for-deployment")
    assert code == 0, err
    assert props(tmp_path / "drill.onnx")["defoneos.approval"] == "not-for-deployment"
    bundle, roster = make_approval(tmp_path / "council", run / "stages" / "s7_bvr.npz")
    code, _, err = export(capsys, "--checkpoint", run / "stages" / "s7_bvr.npz", "--output", tmp_path / "both.onnx", "--not-for-deployment", "--approval", bundle, "--roster", roster)
    assert code == 2 and "exclude each other" in err and not (tmp_path / "both.onnx").exists()


def test_an_approval_of_another_checkpoint_is_refused(run, capsys, tmp_path):
    stage_file = run / "stages" / "s7_bvr.npz"
    other = make_run(tmp_path / "other-run", seed=50) / "stages" / "s7_bvr.npz"  # same stage id, other weights
    council = new_council()
    bundle, roster = make_approval(tmp_path / "council", other, council=council)
    out_file = tmp_path / "policy.onnx"
    out_file.write_bytes(b"the previous export")
    code, _, err = export(capsys, "--checkpoint", stage_file, "--output", out_file, "--approval", bundle, "--roster", roster)
    assert code == 2 and err.count("\n") == 1 and "approval.json:" in err and "NOT APPROVED 28-3-2 (the approval is for checkpoint" in err
    assert out_file.read_bytes() == b"the previous export"  # a refusal leaves the old file alone
    # An approval of the right file by a council the verifier does not trust counts nothing.
    bundle, _ = make_approval(tmp_path / "rogue", stage_file)
    code, _, err = export(capsys, "--checkpoint", stage_file, "--output", out_file, "--approval", bundle, "--roster", roster)
    assert code == 2 and "NOT APPROVED 0-0-0 (quorum 23)" in err
    # One approval short of the quorum.
    bundle, roster = make_approval(tmp_path / "short", stage_file, plan=(22, 11, 0))
    code, _, err = export(capsys, "--checkpoint", stage_file, "--output", out_file, "--approval", bundle, "--roster", roster)
    assert code == 2 and "NOT APPROVED 22-11-0 (quorum 23)" in err
    code, _, err = export(capsys, "--checkpoint", stage_file, "--output", out_file, "--approval", bundle)
    assert code == 2 and "--roster" in err


def test_corrupt_missing_and_wrong_kind_checkpoints_fail_in_one_line(run, capsys, tmp_path):
    data = bytearray((run / "stages" / "s7_bvr.npz").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (tmp_path / "corrupt.npz").write_bytes(bytes(data))
    (tmp_path / "text.npz").write_text("not a checkpoint")
    ckpt.save(tmp_path / "latest.npz", {"learner": {"actor": {"w": np.zeros(3, np.float32)}}}, {"stage_index": 1})
    for name, words in [("corrupt.npz", "corrupt"), ("text.npz", "corrupt"), ("missing.npz", "checkpoint not found"), ("latest.npz", "no actor network")]:
        code, _, err = export(capsys, "--checkpoint", tmp_path / name, "--output", tmp_path / "p.onnx", "--not-for-deployment")
        assert code == 2 and err.count("\n") == 1 and f"{name}:" in err and words in err and "Fix:" in err and "Traceback" not in err, err
        assert "defoneos-export-" not in err  # the private copy's name never leaks into messages
    assert not (tmp_path / "p.onnx").exists()


def test_export_as_a_process_exits_2_without_a_traceback(run, tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "defoneos_mava.export_onnx", "--checkpoint", str(run / "stages" / "s7_bvr.npz"), "--output", str(tmp_path / "p.onnx")],
        capture_output=True, text=True, timeout=120, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT / "src"), "JAX_PLATFORMS": "cpu"},
    )
    assert out.returncode == 2 and out.stderr.startswith("error: ") and "Traceback" not in out.stderr and not (tmp_path / "p.onnx").exists()


@pytest.mark.slow
def test_a_trained_run_goes_through_the_council_to_onnx(tmp_path):
    """The real trainer's run folder, the council's command line, then export (about a minute)."""
    from defoneos_mava.council.__main__ import main as council

    curriculum = tiny_hover_curriculum(tmp_path / "release.yaml", "release", "s7_bvr", episodes=8, threshold=0.01, extra={"bft_council": "required"})
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "defoneos_mava.train", "--curriculum", str(curriculum), "--output", str(run), "--no-progress"]
    trained = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=ROOT, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert trained.returncode == 0, trained.stderr
    c = tmp_path / "council"
    now = ["--now", str(NOW)]
    assert council([*now, "init", "--dir", str(c)]) == 0
    stage_file = run / "stages" / "s7_bvr.npz"
    assert council([*now, "statement", "--checkpoint", str(stage_file), "--report", str(run / "report.md"), "--audit-size", "1", "--audit-root", "ab" * 32, "--output", str(c / "statement.json")]) == 0
    for i in range(1, 24):
        assert council([*now, "sign", "--statement", str(c / "statement.json"), "--key", str(c / "keys" / f"reviewer-{i:02d}.pem"), "--verdict", "approve", "--checkpoint", str(stage_file), "--output", str(c / "v" / f"{i}.json")]) == 0
    assert council([*now, "tally", "--statement", str(c / "statement.json"), "--roster", str(c / "roster.json"), "--bundle", str(c / "approval.json"), str(c / "v")]) == 0
    with pytest.raises(SystemExit):
        main(["--now", str(NOW), "--checkpoint", str(run), "--output", str(tmp_path / "policy.onnx")])
    assert main(["--now", str(NOW), "--checkpoint", str(run), "--output", str(tmp_path / "policy.onnx"), "--approval", str(c / "approval.json"), "--roster", str(c / "roster.json")]) == 0
    meta = props(tmp_path / "policy.onnx")
    assert meta["defoneos.approval_tally"] == "APPROVED 23-0-0" and meta["defoneos.council"].startswith("required")
