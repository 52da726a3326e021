"""The physics benchmark measures something real and its errors are clear."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from defoneos_mava.bench.__main__ import main
from defoneos_mava.bench.table import BEGIN, END, update_readme


def test_physics_benchmark_writes_rows_that_measured_flight(tmp_path):
    main(["physics", "--backends", "jax,mjx", "--drones", "2", "--total", "8", "--ticks", "2", "--repeats", "1", "--output", str(tmp_path), "--machine", "test"])
    result = json.loads((tmp_path / "physics-test.json").read_text())
    rows = result["rows"]
    assert {r["backend"] for r in rows} == {"jax", "mjx"}
    for r in rows:
        assert r["drone_ticks_per_s"] > 0 and r["finite"] and r["worlds"] == 4
    assert result["over_mjx"][0]["over_mjx"] > 0
    readme = update_readme(tmp_path)
    text = readme.read_text()
    assert BEGIN in text and END in text and "| jax |" in text


@pytest.mark.parametrize("command, flag", [("physics", "--backends"), ("env", "--physics"), ("train", "--physics")])
def test_unknown_backend_is_one_clear_error(tmp_path, command, flag):
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    out = subprocess.run([sys.executable, "-m", "defoneos_mava.bench", command, flag, "warp", "--output", str(tmp_path)], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 2
    assert "Traceback" not in out.stderr and flag in out.stderr and "warp" in out.stderr
    assert not any(tmp_path.iterdir())


def test_env_benchmark_reports_every_id(tmp_path):
    main(["env", "--ids", "hover-v0", "--worlds", "4", "--ticks", "3", "--repeats", "1", "--output", str(tmp_path), "--machine", "test"])
    result = json.loads((tmp_path / "env-test.json").read_text())
    (row,) = result["rows"]
    assert row["env_id"] == "hover-v0" and row["agent_steps_per_s"] > 0 and row["finite"]
    assert "| hover-v0 |" in update_readme(tmp_path).read_text()


def test_a_physics_run_cut_off_keeps_the_rows_it_measured(tmp_path, monkeypatch):
    # A device call's time limit kills the benchmark mid-run; what it measured must be on disk.
    from defoneos_mava.bench import physics

    measured = physics.measure
    calls = []

    def measure_then_get_killed(*args, **kwargs):
        if calls:
            raise KeyboardInterrupt  # stands in for the limit's signal arriving during the second row
        calls.append(args)
        return measured(*args, **kwargs)

    monkeypatch.setattr(physics, "measure", measure_then_get_killed)
    try:
        main(["physics", "--backends", "jax", "--drones", "1,2", "--total", "4", "--ticks", "2", "--repeats", "1", "--output", str(tmp_path), "--machine", "test"])
    except KeyboardInterrupt:
        pass
    (row,) = json.loads((tmp_path / "physics-test.json").read_text())["rows"]
    assert row["drones_per_world"] == 1 and row["drone_ticks_per_s"] > 0


def test_the_kernel_trace_puts_each_kernel_in_its_part_of_the_step():
    # Two labelled parts, the second ten times the work of the first: both are found in the
    # trace, the heavier one takes more time, and each kernel is named from the HLO.
    import jax
    import jax.numpy as jnp

    from defoneos_mava.bench.trace import trace_call
    from defoneos_mava.envs.core import stage

    def two_parts(x):
        with stage("light"):
            y = jnp.sin(x) * 2.0
        with stage("heavy"):
            z = y
            for _ in range(10):
                z = jnp.cos(z @ x) / 64.0
        return z

    x = jnp.ones((256, 256)) / 256.0
    compiled = jax.jit(two_parts).lower(x).compile()
    summary = trace_call(compiled, (x,), calls=2)
    stages = summary["stages"]
    assert {"light", "heavy"} <= set(stages), stages
    assert stages["heavy"]["us_per_call"] > stages["light"]["us_per_call"] > 0
    assert all(k["launches_per_call"] > 0 for k in summary["kernels"])


def test_the_physics_benchmark_records_the_stage_barriers(tmp_path):
    main(["physics", "--backends", "jax", "--drones", "2", "--total", "4", "--ticks", "2", "--repeats", "1", "--stage-barriers", "both", "--output", str(tmp_path), "--machine", "test"])
    rows = json.loads((tmp_path / "physics-test.json").read_text())["rows"]
    assert [r["stage_barriers"] for r in rows] == [True, False]
    assert "| stage barriers |" in update_readme(tmp_path).read_text()


def test_the_update_floors_count_the_networks_and_scale_with_the_worlds(tmp_path):
    # The training rows' FLOPs come from two lowerings of the update; they must match what the
    # networks' shapes say a forward and backward pass costs, and every count must be per world.
    main(["train", "--floors", "--ids", "formation-v0", "--worlds", "8,16", "--rollout-len", "4", "--minibatches", "2", "--epochs", "2", "--output", str(tmp_path)])
    small, large = json.loads((tmp_path / next(p.name for p in tmp_path.iterdir() if p.name.startswith("floors-train-"))).read_text())["rows"]
    # Per world, but for the optimiser's steps on the parameters, which cost the same whatever
    # the worlds: 4 % of these tiny updates.
    assert large["flops"] == pytest.approx(2 * small["flops"], rel=0.05)
    assert large["bytes"] == 2 * small["bytes"]
    # formation-v0: two agents a row; actor 137-128-128-4, critic 65-256-256-1. A pass forward
    # and back is about three forward passes (less the first layer's input gradient).
    forward = 2 * (137 * 128 + 128 * 128 + 128 * 4) + 2 * (65 * 256 + 256 * 256 + 256 * 1)
    assert 2 * 2 * forward < small["flops_per_training_row"] < 2 * 3 * forward * 1.1
    assert small["flops"] == pytest.approx(4 * small["flops_per_rollout_step"] + 2 * 8 * 4 * small["flops_per_training_row"], rel=1e-6)


_SPLIT_CHECK = r"""
import json, sys
import jax, numpy as np
jax.config.update("jax_num_cpu_devices", 2)
from defoneos_mava.bench import physics
row = physics.Row("jax", "strix", drones=2, worlds=4, ticks=3, devices=2)
run, state0 = physics.build_run(row)
key = jax.random.PRNGKey(7)
split = run(state0, key)
# Each device must fly its two worlds as one program on one device flies them with its folded key.
ticks, state1, cmd = physics.problem(row)
one = jax.jit(ticks)
halves = [one(jax.tree.map(lambda a: a[2 * d : 2 * d + 2], state1), cmd[2 * d : 2 * d + 2], jax.random.fold_in(key, d)) for d in range(2)]
worst = max(float(np.max(np.abs(np.asarray(split.pos)[2 * d : 2 * d + 2] - np.asarray(h.pos)))) for d, h in enumerate(halves))
print(json.dumps({"shards": len(split.pos.sharding.device_set), "worst": worst}))
"""


def test_split_over_host_devices_each_device_flies_its_worlds_as_one_device_would():
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    out = subprocess.run([sys.executable, "-c", _SPLIT_CHECK], capture_output=True, text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["shards"] == 2
    assert result["worst"] < 1e-5  # the same arithmetic in two programs of different sizes


def test_a_split_that_does_not_divide_the_worlds_is_one_clear_error_and_writes_nothing(tmp_path):
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    cmd = [sys.executable, "-m", "defoneos_mava.bench", "physics", "--backends", "jax", "--drones", "2", "--total", "8,6", "--devices", "1,2", "--output", str(tmp_path)]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode != 0
    assert "Traceback" not in out.stderr and "--devices" in out.stderr and "3 worlds" in out.stderr
    assert not any(tmp_path.iterdir())
