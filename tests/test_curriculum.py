"""The curriculum runner end to end on tiny CPU runs: the file schema and its errors, the gate's
statistics, failure and divergence exits, transfer between stages, and a SIGKILLed run that
resumes to bit-identical parameters."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from defoneos_mava.curriculum.gate import Z_ONE_SIDED_95, judge, wilson_bounds
from defoneos_mava.curriculum.runner import stage_file_template
from defoneos_mava.curriculum.schema import load_curriculum
from defoneos_mava.errors import UserError
from defoneos_mava.learn import checkpoint as ckpt

ROOT = Path(__file__).resolve().parents[1]

TINY_LEARNER = "{num_worlds: 8, rollout_len: 10, updates_per_chunk: 2, epochs: 1, minibatches: 2, actor_hidden: [32, 32], critic_hidden: [32, 32]}"


def tiny_curriculum(tmp_path: Path, stages: str, name: str = "tiny.yaml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(stages).lstrip())
    return path


def hover_stage(stage_id: str = "s1", *, episodes: int = 40, threshold: float = 0.01, extra: int = 0, learner: str = TINY_LEARNER, init_from: str = "null", env: str = "hover-v0") -> str:
    return f"""
  - id: {stage_id}
    env: {env}
    episodes: {episodes}
    extra_episodes: {extra}
    success_threshold: {threshold}
    eval_episodes: 10
    init_from: {init_from}
    overrides:
      learner: {learner}
      env: {{episode_ticks: 100}}
"""


def train(curriculum: Path, out: Path, *extra: str, timeout: int = 600) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "defoneos_mava.train", "--curriculum", str(curriculum), "--output", str(out), "--no-progress", *extra]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env={**os.environ, "JAX_PLATFORMS": "cpu"}, cwd=ROOT)


# -- schema and statistics ------------------------------------------------------------------------


def test_shipped_curricula_load():
    for path in sorted((ROOT / "curricula").glob("*.yaml")):
        cur = load_curriculum(path)
        assert cur.stages, path
    counter = load_curriculum(ROOT / "curricula" / "counter-drone-v1.yaml")
    assert [s.env for s in counter.stages] == ["hover-v0", "waypoint-v0", "formation-v0", "search-v0", "payload-v0", "selfplay-v0", "bvr-v0"]
    assert counter.stage("s7_bvr").audit_every == 100  # the brochure's sigil_per_episode alias
    assert counter.stage("s7_bvr").bft_council == "required"


@pytest.mark.parametrize(
    "body, where, words",
    [
        ("name: x\nstages:\n  - id: a\n    env: hover-v0\n    episodes: 10\n    success_threshold: 1.5\n", ":6", "success_threshold"),
        ("name: x\nstages:\n  - id: a\n    env: hover-v0\n    episodes: 10\n    success_threshold: 0.5\n    init_from: b\n", ":7", "not an earlier stage"),
        ("name: x\nstages:\n  - id: a\n    env: hover-v0\n    episodes: 10\n    success_treshold: 0.5\n", ":6", "success_treshold"),
        ("name: x\nstages: [\n", ":", "not valid YAML"),
    ],
)
def test_bad_curriculum_files_name_file_line_and_field(tmp_path, body, where, words):
    path = tmp_path / "bad.yaml"
    path.write_text(body)
    with pytest.raises(UserError) as err:
        load_curriculum(path)
    assert str(path) + where in str(err.value) and words in str(err.value)


def test_wilson_lower_bound_solves_its_defining_equation():
    for k, n in [(85, 100), (10, 10), (0, 50), (450, 500)]:
        lower, upper = wilson_bounds(k, n)
        p = k / n
        for bound in (lower, upper):
            if 0.0 < bound < 1.0:
                assert math.isclose((p - bound) ** 2, Z_ONE_SIDED_95**2 * bound * (1 - bound) / n, rel_tol=1e-9)
        assert lower <= p <= upper
    assert wilson_bounds(500, 500)[0] > 0.99 and wilson_bounds(425, 500)[0] < 0.85  # 85 % observed does not pass 0.85


def test_gate_fails_on_a_hard_stop_even_at_full_success():
    n = 100
    ok = judge(np.ones(n, bool), np.ones(n), np.full(n, 60.0), np.zeros(n), np.zeros(n), threshold=0.8, agents=2)
    assert ok.passed and ok.lower_bound > 0.95
    stopped = judge(np.ones(n, bool), np.ones(n), np.full(n, 60.0), np.eye(1, n, 5)[0], np.zeros(n), threshold=0.8, agents=2)
    assert not stopped.passed and stopped.hard_stop_episodes == 1
    worst = judge(np.ones(n, bool), np.arange(n, dtype=float), np.ones(n), np.zeros(n), np.zeros(n), threshold=0.5, agents=1)
    assert worst.worst_decile_reward == pytest.approx(4.5)


def test_gate_rounds_are_judged_one_by_one():
    from defoneos_mava.curriculum.runner import StageProgress, _gate_due
    from defoneos_mava.learn.mappo import PPOConfig

    stage = load_curriculum(ROOT / "curricula" / "counter-drone-v1.yaml").stage("s3_formation")  # threshold 0.8: trigger at 0.4
    config = PPOConfig(num_worlds=64)
    assert _gate_due(StageProgress(window_episodes=63, window_successes=63), stage, config) is False  # the round is filling
    assert _gate_due(StageProgress(window_episodes=64, window_successes=26), stage, config) is True
    # A full round below the trigger: None, so the runner starts the next round afresh instead of
    # letting early failures outweigh a policy that now succeeds.
    assert _gate_due(StageProgress(window_episodes=9000, window_successes=900), stage, config) is None
    assert _gate_due(StageProgress(window_episodes=100, window_successes=50, attempts=1), stage, config) is False  # rounds double


def test_the_end_of_the_budget_reuses_an_attempt_on_the_same_actor(monkeypatch):
    # Seen on an H200: a round's attempt on the chunk that also ended the budget was followed by a
    # second attempt on the same actor (new seeds, a second draw at passing, and the time again).
    from defoneos_mava.curriculum import runner

    flown = []

    def attempt(ctx, stage, prog, *rest):
        flown.append(prog.chunk)
        gate = judge(np.ones(10, bool), np.ones(10), np.full(10, 60.0), np.zeros(10), np.zeros(10), threshold=0.99, agents=1)
        prog.attempts += 1
        prog.last_gate, prog.last_gate_chunk = dataclasses.asdict(gate), prog.chunk
        return gate

    monkeypatch.setattr(runner, "_attempt_gate", attempt)
    prog = runner.StageProgress(chunk=7)
    first = runner._gate_now(None, None, prog, *([None] * 6))
    assert flown == [7] and not first.passed
    again = runner._gate_now(None, None, prog, *([None] * 6))  # no chunk since: the same verdict, not a new flight
    assert flown == [7] and again == first and prog.attempts == 1
    prog.chunk += 1
    runner._gate_now(None, None, prog, *([None] * 6))  # trained since: a new attempt
    assert flown == [7, 8] and prog.attempts == 2
    # The verdict survives a checkpoint: a run resumed at that chunk reuses it as well.
    restored = runner.StageProgress(**json.loads(json.dumps(dataclasses.asdict(prog))))
    assert runner._gate_now(None, None, restored, *([None] * 6)) == first and flown == [7, 8]


# -- runs -------------------------------------------------------------------------------------------


def test_unknown_env_override_and_bad_learner_override_fail_clearly(tmp_path):
    bad_env = tiny_curriculum(tmp_path, "name: t\nstages:\n" + hover_stage().replace("{episode_ticks: 100}", "{wind_maxx: 3}"), "env.yaml")
    out = train(bad_env, tmp_path / "a")
    assert out.returncode == 2 and "wind_maxx" in out.stderr and "env.yaml" in out.stderr and "Traceback" not in out.stderr
    bad_learner = tiny_curriculum(tmp_path, "name: t\nstages:\n" + hover_stage(learner="{num_worlds: 8, minibatches: 3, rollout_len: 10}"), "learner.yaml")
    out = train(bad_learner, tmp_path / "b")
    assert out.returncode == 2 and "minibatches" in out.stderr and "Traceback" not in out.stderr
    assert not (tmp_path / "b" / "stages").exists()


def test_bad_learner_flags_fail_before_the_run_folder_exists(tmp_path):
    cur = tiny_curriculum(tmp_path, "name: t\nstages:\n" + hover_stage("s1", episodes=8))
    for flags, words in [
        (["--learner", "num_wrlds=8"], "--learner num_wrlds"),
        (["--learner", "minibatches=3"], "--learner minibatches"),  # 8 x 10 rows do not split in 3
        (["--learner", "num_worlds"], "KEY=VALUE"),
        (["--stage-time-limit", "0"], "--stage-time-limit"),
    ]:
        out = train(cur, tmp_path / "run", *flags)
        assert out.returncode == 2 and words in out.stderr and "Traceback" not in out.stderr, (flags, out.stderr)
        assert not (tmp_path / "run").exists(), flags


@pytest.mark.slow  # its learner sizes compile programs no other test shares (154 s of a CI run)
def test_stage_time_limit_takes_the_gate_and_stops_clearly(tmp_path):
    # A budget no test could train through: the time limit ends the stage after its first chunk.
    cur = tiny_curriculum(tmp_path, "name: t\nstages:\n" + hover_stage("s1", episodes=10**9, threshold=1.0) + hover_stage("s2", init_from="s1"))
    run = tmp_path / "run"
    out = train(cur, run, "--stage-time-limit", "0.001", "--learner", "num_worlds=4", "--learner", "actor_hidden=[16, 16]")
    assert out.returncode == 3, out.stderr
    assert "stage s1 did not pass its gate" in out.stderr and "--stage-time-limit" in out.stderr
    doc = json.loads((run / "results.json").read_text())
    (s1,) = doc["results"]
    assert s1["stopped_by"] == "time limit" and s1["attempts"] == 1 and s1["learner"]["num_worlds"] == 4 and s1["learner"]["actor_hidden"] == [16, 16]
    assert doc["run"]["learner"] == {"num_worlds": 4, "actor_hidden": [16, 16]} and doc["run"]["stage_time_limit_s"] == 0.001
    assert not (run / "stages" / "s2.npz").exists()
    # A resume must size the learner the same way.
    other = train(cur, run, "--resume", "--learner", "num_worlds=8")
    assert other.returncode == 2 and "learner" in other.stderr


def test_failed_gate_stops_the_run_with_a_report_and_exit_3(tmp_path):
    cur = tiny_curriculum(tmp_path, "name: t\nstages:\n" + hover_stage("s1", episodes=8, threshold=1.0) + hover_stage("s2", init_from="s1"))
    out = train(cur, tmp_path / "run")
    assert out.returncode == 3, out.stderr
    assert "stage s1 did not pass its gate" in out.stderr and "lower bound" in out.stderr
    run = tmp_path / "run"
    assert (run / "report.md").exists() and (run / "plots" / "curve_s1.png").exists()
    assert "**not passed**" in (run / "report.md").read_text()
    assert not (run / "stages" / "s2.npz").exists()  # it never silently moved on


def test_divergence_stops_with_exit_4_and_keeps_the_last_good_checkpoint(tmp_path):
    blowup = TINY_LEARNER.replace("}", ", reward_scale: 1.0e+38}")
    cur = tiny_curriculum(tmp_path, "name: t\nstages:\n" + hover_stage("s1", episodes=8) + hover_stage("s2", init_from="s1", learner=blowup))
    run = tmp_path / "run"
    out = train(cur, run)
    assert out.returncode == 4, out.stderr
    assert "NaN or Inf" in out.stderr and "s2" in out.stderr and "last good checkpoint is intact" in out.stderr
    doc = ckpt.read_document(run / "checkpoints" / "latest.npz")
    assert doc["stage_index"] == 1 and doc["results"][0]["passed"]
    assert (run / "stages" / "s1.npz").exists()


def test_resume_refuses_a_different_run_and_a_corrupt_checkpoint(tmp_path):
    cur = tiny_curriculum(tmp_path, "name: t\nstages:\n" + hover_stage("s1", episodes=8))
    run = tmp_path / "run"
    assert train(cur, run).returncode == 0
    again = train(cur, run)
    assert again.returncode == 2 and "--resume" in again.stderr
    other_seed = train(cur, run, "--resume", "--seed", "5")
    assert other_seed.returncode == 2 and "seed" in other_seed.stderr
    latest = run / "checkpoints" / "latest.npz"
    data = bytearray(latest.read_bytes())
    data[len(data) // 2] ^= 0xFF
    latest.write_bytes(bytes(data))
    corrupt = train(cur, run, "--resume")
    assert corrupt.returncode == 2 and "latest.npz" in corrupt.stderr and "corrupt" in corrupt.stderr and "Traceback" not in corrupt.stderr


def test_sigkilled_run_resumes_to_bit_identical_parameters(tmp_path):
    # Ends by budget (threshold 1.0 is never met by a lower bound), so both runs take the
    # same number of chunks; a checkpoint after every chunk.
    cur = tiny_curriculum(tmp_path, "name: t\nstages:\n" + hover_stage("s1", episodes=64, threshold=1.0))
    whole = train(cur, tmp_path / "whole", "--checkpoint-every", "1")
    assert whole.returncode == 3, whole.stderr

    run = tmp_path / "killed"
    cmd = [sys.executable, "-m", "defoneos_mava.train", "--curriculum", str(cur), "--output", str(run), "--no-progress", "--checkpoint-every", "1"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env={**os.environ, "JAX_PLATFORMS": "cpu"}, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    latest = run / "checkpoints" / "latest.npz"
    deadline = time.time() + 300
    while not latest.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    time.sleep(random.Random().uniform(0.0, 1.0))
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed; raise the budget"
    chunk_at_kill = ckpt.read_document(latest)["progress"]["chunk"]
    from defoneos_mava.audit import verify_log

    verify_log(run)  # the durable prefix of the killed run's audit log verifies
    resumed = train(cur, run, "--resume", "--checkpoint-every", "1")
    assert resumed.returncode == 3, resumed.stderr
    a = ckpt.load(tmp_path / "whole" / "stages" / "s1.npz", stage_file_template(tmp_path / "whole" / "stages" / "s1.npz"))[0]
    b = ckpt.load(run / "stages" / "s1.npz", stage_file_template(run / "stages" / "s1.npz"))[0]
    assert ckpt.tree_digest(a) == ckpt.tree_digest(b), f"killed after chunk {chunk_at_kill}"
    # Every chunk logged exactly once despite the kill.
    import json

    chunks = [json.loads(l)["chunk"] for l in (run / "metrics.jsonl").read_text().splitlines() if '"kind": "chunk"' in l]
    assert chunks == list(range(1, len(chunks) + 1))
    # The resumed run continued the same signed chain, and every chunk's parameter digest in it
    # equals the uninterrupted run's: training replays from the seed, chunk by chunk.
    log = verify_log(run, require_closed=True)
    assert len(log.segments) >= 2

    def parameter_digests(run_dir):
        found = {}
        verify_log(run_dir, on_record=lambda r: found.__setitem__(r.body["chunk"], r.body["digests"]["parameters"]) if r.body.get("kind") == "training_chunk" else None)
        return found

    assert parameter_digests(run) == parameter_digests(tmp_path / "whole")


@pytest.mark.slow  # heavy; its lighter siblings stay in the default run
def test_s2_starts_above_a_fresh_policy_after_s1_transfer(tmp_path):
    import jax

    from defoneos_mava.curriculum.runner import RunContext, RunOptions, _start_from
    from defoneos_mava.curriculum.schema import Stage
    from defoneos_mava.envs.registry import make
    from defoneos_mava.learn.mappo import PPOConfig, make_evaluator, make_learner

    learner = "{num_worlds: 32, rollout_len: 32, updates_per_chunk: 4, epochs: 4, minibatches: 4, learning_rate: 1.0e-3}"
    cur = tiny_curriculum(tmp_path, "name: t\nstages:\n" + hover_stage("s1", episodes=3000, threshold=0.6, learner=learner).replace("episode_ticks: 100", "episode_ticks: 400"))
    run = tmp_path / "run"
    out = train(cur, run, timeout=900)
    assert out.returncode == 0, out.stderr

    env, params = make("waypoint-v0")
    s2 = make_learner(PPOConfig(num_worlds=8, rollout_len=8), env, params)
    fresh = s2.init(jax.random.PRNGKey(0))
    ctx = RunContext(curriculum=None, options=RunOptions(curriculum=cur, output=run), seed=0, run={}, log=None, results=[])
    moved, note = _start_from(ctx, s2, fresh, Stage(id="s2", env="waypoint-v0", episodes=1, success_threshold=0.5, init_from="s1"))
    assert "s1's actor" in note
    evaluate = make_evaluator(env, params, 50)
    key = jax.random.PRNGKey(77)
    transferred_rate = float(evaluate(moved.actor, key).success.mean())
    fresh_rate = float(evaluate(fresh.actor, key).success.mean())
    assert transferred_rate > fresh_rate, (transferred_rate, fresh_rate)
