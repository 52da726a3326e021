"""Shared helpers for the tests: build a simulator or an env, fly it, and read results as numpy."""

from __future__ import annotations

import os
import shutil
import sys
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# One persistent XLA compilation cache for the session and the training subprocesses it starts:
# most of a tiny CPU training run is compiling the env step, and every run compiles the same one.
# The pytest-xdist workers (CI runs -n 2) share it: with a size limit set, JAX takes a file lock
# (filelock) around every read and write, so no worker sees another's half-written entry.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(ROOT / ".pytest_cache" / "jax"))
os.environ.setdefault("JAX_COMPILATION_CACHE_MAX_SIZE", str(8 * 2**30))
# Compiling is most of this suite's time, and LLVM's optimiser is most of a CPU compile: at -O1
# instead of XLA's default -O2 the same HLO programs compile in about 60 % of the time (an env
# step 13.9 s against 8.4 s here) and run 0-25 % slower. The tests check the programs' semantics
# and determinism under one setting; float results differ from -O2's in the last bits (XLA's math
# routines are vectorised differently). Training, benchmarks and replays outside the tests keep
# XLA's defaults; `XLA_FLAGS= scripts/test` runs the suite with them too (README, "scripts/test").
os.environ.setdefault("XLA_FLAGS", "--xla_backend_optimization_level=1")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
sys.path.insert(0, str(ROOT / "tests"))

from defoneos_mava.envs.core import EnvState, SwarmEnv  # noqa: E402
from defoneos_mava.sim import simulator as sim  # noqa: E402

AIRFRAMES = ["crazyflie", "strix"]

# The native backend compiles C++: without a compiler only its error path can be tested.
needs_compiler = pytest.mark.skipif(shutil.which(os.environ.get("CXX", "g++")) is None, reason="no C++ compiler (g++ or $CXX)")


class Flight:
    """A jitted simulator for one world, flown tick by tick with a command schedule."""

    def __init__(self, airframe: str = "strix", n_drones: int = 1, *, environment=None, sensors=None, **config) -> None:
        self.config = sim.SimConfig(n_drones=n_drones, **config)
        self.params = sim.make_params(self.config, airframe, environment=environment, sensors=sensors)
        self.airframe = airframe
        self._step = jax.jit(sim.make_step(self.config, airframe))

    def start(self, pos=None, *, airborne: bool = True, yaw=None):
        n = self.config.n_drones
        if pos is None:
            pos = [[0.0, 5.0 * i, -20.0] for i in range(n)]
        return sim.init_state(self.params, jnp.asarray(pos, jnp.float32), yaw, airborne=airborne)

    def fly(self, state, command: Callable[[int], np.ndarray] | np.ndarray, ticks: int, key: int = 0, record=None):
        """Run ``ticks`` ticks; ``record(state)`` is collected after each tick."""
        keys = jax.random.split(jax.random.PRNGKey(key), ticks)
        out = []
        for t in range(ticks):
            cmd = command(t) if callable(command) else command
            cmd = jnp.broadcast_to(jnp.asarray(cmd, jnp.float32), (self.config.n_drones, 4))
            state = self._step(self.params, state, cmd, keys[t])
            if record is not None:
                out.append(np.asarray(record(state)))
        return state, np.array(out)


@pytest.fixture(params=AIRFRAMES)
def airframe(request) -> str:
    return request.param


# -- tiny curriculum runs -------------------------------------------------------------------------

# The smallest learner a stage can train with on CPU in seconds: the runner, audit, export and
# report tests all train with it.
TINY_LEARNER = "{num_worlds: 8, rollout_len: 10, updates_per_chunk: 2, epochs: 1, minibatches: 2, actor_hidden: [32, 32], critic_hidden: [32, 32]}"


def tiny_hover_curriculum(path: Path, name: str = "t", stage: str = "s1", *, episodes: int, threshold: float,
                          eval_episodes: int = 10, extra: dict[str, object] | None = None) -> Path:
    """Write a one-stage hover-v0 curriculum with the tiny learner and 100-tick episodes;
    ``extra`` adds stage keys (``{"bft_council": "required"}``)."""
    keys = {"episodes": episodes, "extra_episodes": 0, "success_threshold": threshold, "eval_episodes": eval_episodes, **(extra or {})}
    lines = [f"name: {name}", "stages:", f"  - id: {stage}", "    env: hover-v0"]
    lines += [f"    {k}: {v}" for k, v in keys.items()]
    lines += ["    overrides:", f"      learner: {TINY_LEARNER}", "      env: {episode_ticks: 100}", ""]
    path.write_text("\n".join(lines))
    return path


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory) -> Path:
    """One real run folder of the tiny curriculum (stage s1_hover, gate failed by design at
    threshold 1.0: the runner still writes results, reports, the audit log and the gate's
    replay records), shared by every module that only reads it."""
    from defoneos_mava.curriculum.runner import RunOptions, StageFailed, run

    tmp = tmp_path_factory.mktemp("tiny-run")
    cur = tiny_hover_curriculum(tmp / "tiny.yaml", "tiny-run", "s1_hover", episodes=8, threshold=1.0)
    with pytest.raises(StageFailed):
        run(RunOptions(curriculum=cur, output=tmp / "run", progress=False))
    return tmp / "run"


def record(env: SwarmEnv, params, policy, key, ticks: int):
    """One episode tick by tick: (signals, blue and red positions and velocities, task state)
    after each tick, stacked over time; ticks after the end repeat the final state, with their
    signals zero."""
    state = env.reset(key, params)

    def body(s: EnvState, k):
        over = s.done | s.truncated
        nxt = env.step(s, policy(s, k))
        nxt = jax.tree_util.tree_map(lambda new, old: jnp.where(over, old, new), nxt, s)
        signals = jax.tree_util.tree_map(lambda x: jnp.where(over, jnp.zeros_like(x), x), nxt.signals)
        return nxt, (signals, nxt.sim.pos, nxt.sim.vel, nxt.task)

    _, out = jax.jit(lambda s, ks: jax.lax.scan(body, s, ks))(state, jax.random.split(key, ticks))
    return jax.tree_util.tree_map(np.asarray, out)
