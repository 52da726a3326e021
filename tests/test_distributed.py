"""Several processes, one run: the environment that describes the process group, and a real
two-process run on localhost (two CPU devices each, gloo collectives) that must train the same
parameters as one process with four devices, with only process 0 writing its run folder."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from defoneos_mava import distributed
from defoneos_mava.errors import UserError

ROOT = Path(__file__).resolve().parents[1]

GOOD = {"DEFONEOS_COORDINATOR": "trainer-0.trainer:1234", "DEFONEOS_NUM_PROCESSES": "2", "DEFONEOS_PROCESS_ID": "1"}


def test_the_process_group_comes_from_the_environment():
    group = distributed.group_from_env(GOOD)
    assert group == distributed.ProcessGroup("trainer-0.trainer:1234", 2, 1) and not group.is_writer
    # JAX's own names serve when ours are unset.
    jax_names = {"JAX_COORDINATOR_ADDRESS": "10.0.0.1:99", "JAX_NUM_PROCESSES": "4", "JAX_PROCESS_ID": "0"}
    assert distributed.group_from_env(jax_names) == distributed.ProcessGroup("10.0.0.1:99", 4, 0)


@pytest.mark.parametrize(
    "change, field, words",
    [
        ({"DEFONEOS_COORDINATOR": None}, "DEFONEOS_COORDINATOR", "HOST:PORT"),
        ({"DEFONEOS_COORDINATOR": "trainer-0"}, "DEFONEOS_COORDINATOR", "not HOST:PORT"),
        ({"DEFONEOS_NUM_PROCESSES": None}, "DEFONEOS_NUM_PROCESSES", "needs this environment variable"),
        ({"DEFONEOS_NUM_PROCESSES": "two"}, "DEFONEOS_NUM_PROCESSES", "not an integer"),
        ({"DEFONEOS_PROCESS_ID": "2"}, "DEFONEOS_PROCESS_ID", "out of range"),
        ({"DEFONEOS_PROCESS_ID": "-1"}, "DEFONEOS_PROCESS_ID", "out of range"),
    ],
)
def test_a_bad_process_group_names_the_variable_and_the_fix(change, field, words):
    environ = {k: v for k, v in {**GOOD, **change}.items() if v is not None}
    with pytest.raises(UserError) as err:
        distributed.group_from_env(environ)
    assert err.value.field == field and words in str(err.value) and err.value.fix


def test_distributed_without_a_coordinator_is_a_user_error_at_the_command_line():
    env = {k: v for k, v in os.environ.items() if not k.startswith(("DEFONEOS_", "JAX_COORDINATOR", "JAX_NUM_PROC", "JAX_PROCESS"))}
    out = subprocess.run([sys.executable, "-m", "defoneos_mava.train", "--distributed", "--no-progress"], capture_output=True, text=True, env=env, cwd=ROOT, timeout=120)
    assert out.returncode == 2 and "DEFONEOS_COORDINATOR" in out.stderr and "Traceback" not in out.stderr


# -- a real two-process run -----------------------------------------------------------------------

# Threshold 1.0 is never met by a Wilson lower bound, so every stage ends by budget (exit 3)
# after the same number of chunks in every run: s1 two chunks, s2 four.
CURRICULUM = """
name: dist
seed: 0
stages:
  - id: s1
    env: hover-v0
    episodes: 16
    extra_episodes: 0
    success_threshold: 1.0
    eval_episodes: 10
    overrides:
      learner: {num_worlds: 8, rollout_len: 10, updates_per_chunk: 2, epochs: 1, minibatches: 2, actor_hidden: [32, 32], critic_hidden: [32, 32]}
      env: {episode_ticks: 20}
  - id: s2
    env: hover-v0
    episodes: 32
    extra_episodes: 0
    success_threshold: 1.0
    eval_episodes: 10
    init_from: s1
    overrides:
      learner: {num_worlds: 8, rollout_len: 10, updates_per_chunk: 2, epochs: 1, minibatches: 2, actor_hidden: [32, 32], critic_hidden: [32, 32]}
      env: {episode_ticks: 20}
"""

# One process of the pair (DEFONEOS_* set) or the single-process reference (not set), each
# writing into its own folders, as on hosts with their own disks:
# 1. s1 through the command line into run-NAME;
# 2. a bare learner for two chunks, its state saved beside (not inside) the run folders;
# 3. s2 into s2-NAME, starting from run-NAME's s1 (--from-run: only process 0 has that file);
#    the pair's run is cut after chunk 3 (the checkpoint holds chunk 2) and resumed.
WORKER = r"""
import dataclasses, os, sys
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=" + sys.argv[2]
from pathlib import Path
import numpy as np
from defoneos_mava import train
distributed = "DEFONEOS_COORDINATOR" in os.environ
tmp, name = Path(sys.argv[1]), sys.argv[3]
argv = ["--curriculum", str(tmp / "dist.yaml"), "--stages", "s1", "--output", str(tmp / ("run-" + name)), "--no-progress", "--checkpoint-every", "1"]
try:
    train.main(argv + (["--distributed"] if distributed else []))
    code = 0
except SystemExit as stop:
    code = stop.code
import jax
from defoneos_mava import distributed as dist
from defoneos_mava.envs.registry import make
from defoneos_mava.errors import UserError
from defoneos_mava.learn.mappo import PPOConfig, make_learner
assert jax.device_count() == 4, jax.devices()
env, params = make("formation-v0")
cfg = PPOConfig(num_worlds=8, rollout_len=16, updates_per_chunk=2, epochs=2, minibatches=2, actor_hidden=(32, 32), critic_hidden=(32, 32))
learner = make_learner(cfg, env, params, devices=jax.devices())
state = learner.init(jax.random.PRNGKey(0))
assert len(state.env.sim.pos.sharding.device_set) == 4
for _ in range(2):
    state, metrics = learner.update_chunk(state)
host = dist.to_host({"actor": state.actor, "critic": state.critic, "pos": state.env.sim.pos})
# Host arrays (as a restored checkpoint gives) go back into the layout: each process cuts its shards.
placed = learner.place(dist.to_host(state))
assert placed.env.sim.pos.sharding == state.env.sim.pos.sharding
assert all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(dist.to_host(placed)), jax.tree_util.tree_leaves(dist.to_host(state))))
np.savez(tmp / ("params-" + name + ".npz"), loss=float(metrics["loss"]), run_exit=code, **{str(i): x for i, x in enumerate(jax.tree_util.tree_leaves(host))})
# What process 0 reads reaches the others; an error there is raised everywhere.
assert dist.from_writer(lambda: {"who": jax.process_index()}) == {"who": 0}
try:
    dist.from_writer(lambda: (_ for _ in ()).throw(UserError("bad file", file="x.yaml")))
    raise AssertionError("no error")
except UserError as err:
    assert err.file == "x.yaml"

from defoneos_mava.curriculum.runner import RunOptions, StageFailed, run
class Cut(Exception):
    pass
def cut(stage, chunk, learner):
    if chunk == 3:
        raise Cut()
options = RunOptions(curriculum=tmp / "dist.yaml", output=tmp / ("s2-" + name), stages="s2", from_run=tmp / ("run-" + name), checkpoint_every=1, progress=False, between_chunks=cut if distributed else None)
try:
    run(options)
except Cut:
    try:
        run(dataclasses.replace(options, resume=True, between_chunks=None))
    except StageFailed:
        pass
except StageFailed:
    pass
else:
    raise AssertionError("s2 should end by budget")
print("worker done", name, code)
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _start(tmp: Path, devices: int, name: str, group: dict[str, str]) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("DEFONEOS_", "XLA_FLAGS"))}
    env.update(JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT / "src"), **group)
    log = open(tmp / f"{name}.log", "w")
    return subprocess.Popen([sys.executable, "-c", WORKER, str(tmp), str(devices), name], stdout=log, stderr=subprocess.STDOUT, env=env, cwd=ROOT)


@pytest.mark.slow
def test_two_processes_train_as_one_process_with_four_devices_and_only_process_0_writes(tmp_path):
    (tmp_path / "dist.yaml").write_text(textwrap.dedent(CURRICULUM).lstrip())
    port = _free_port()
    started = time.perf_counter()
    group = lambda i: {"DEFONEOS_COORDINATOR": f"localhost:{port}", "DEFONEOS_NUM_PROCESSES": "2", "DEFONEOS_PROCESS_ID": str(i)}
    # The pair first, then the reference: a third process on these two cores would slow one of
    # the pair more than the other.
    procs = {}
    for batch in ({"p0": (2, group(0)), "p1": (2, group(1))}, {"one": (4, {})}):
        started_batch = {name: _start(tmp_path, devices, name, env) for name, (devices, env) in batch.items()}
        procs.update(started_batch)
        try:
            for proc in started_batch.values():
                proc.wait(timeout=900)
        finally:
            for proc in started_batch.values():
                if proc.poll() is None:
                    proc.kill()
        print(f"{' and '.join(batch)} done after {time.perf_counter() - started:.0f} s")
    logs = {name: (tmp_path / f"{name}.log").read_text() for name in procs}
    for name, proc in procs.items():
        assert proc.returncode == 0, "\n".join(f"--- {n}:\n{logs[n][-3000:]}" for n in procs)

    got = {name: np.load(tmp_path / f"params-{name}.npz") for name in procs}
    # The pair is one computation: both processes hold the same (gathered) state, bit for bit.
    assert all(np.array_equal(got["p0"][k], got["p1"][k]) for k in got["p0"].files)
    # And it is the four-device computation, up to float reassociation in the all-reduce.
    leaves = [k for k in got["one"].files if k.isdigit()]
    diff = max(float(np.max(np.abs(got["p0"][k] - got["one"][k]))) for k in leaves)
    assert diff < 1e-4, diff
    assert abs(float(got["p0"]["loss"]) - float(got["one"]["loss"])) < 1e-4
    assert int(got["p0"]["run_exit"]) == int(got["p1"]["run_exit"]) == int(got["one"]["run_exit"]) == 3  # s1 ended by budget

    # Only process 0 wrote: its folder is a whole run, process 1's does not exist.
    run0, run1 = tmp_path / "run-p0", tmp_path / "run-p1"
    assert not run1.exists()
    for part in ("run.json", "checkpoints/latest.npz", "stages/s1.npz", "gates/s1/attempt-1.npz", "metrics.jsonl", "results.json", "report.md", "audit/segment-0000.mcap"):
        assert (run0 / part).exists(), part
    assert json.loads((run0 / "run.json").read_text())["processes"] == 2
    # The runs' trained networks match the single-process four-device runs': s1, and s2, which
    # started from s1's file that only process 0 could read, and was cut and resumed.
    assert _largest_difference(run0 / "stages" / "s1.npz", tmp_path / "run-one" / "stages" / "s1.npz") < 1e-4
    s2 = tmp_path / "s2-p0"
    assert not (tmp_path / "s2-p1").exists()
    assert _largest_difference(s2 / "stages" / "s2.npz", tmp_path / "s2-one" / "stages" / "s2.npz") < 1e-4
    # The resume continued from the checkpoint of chunk 2: each chunk logged once, in order.
    chunks = [json.loads(line)["chunk"] for line in (s2 / "metrics.jsonl").read_text().splitlines() if '"kind": "chunk"' in line]
    assert chunks == [1, 2, 3, 4]
    # The audit logs process 0 wrote verify (raises at the first failure), the resume recorded.
    from defoneos_mava.audit import verify_log

    verify_log(run0, require_closed=True)
    records = []
    verify_log(s2, require_closed=True, on_record=records.append)
    assert [r.body["kind"] for r in records].count("resume") == 1


def _largest_difference(a: Path, b: Path) -> float:
    import jax

    from defoneos_mava.curriculum.runner import stage_file_template
    from defoneos_mava.learn import checkpoint as ckpt

    (x, _), (y, _) = ckpt.load(a, stage_file_template(a)), ckpt.load(b, stage_file_template(b))
    return max(float(np.max(np.abs(np.asarray(p) - np.asarray(q)))) for p, q in zip(jax.tree_util.tree_leaves(x), jax.tree_util.tree_leaves(y)))
