"""Task environments: every family's success predicate can be met by a scripted baseline and
is not met by chance; the interface keeps time limits apart from terminations; stage
parameters are data; observations follow their documented layout."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from defoneos_mava.envs import observations as obs
from defoneos_mava.envs.core import AutoReset
from defoneos_mava.envs.registry import REGISTRY, make
from defoneos_mava.envs.rollout import run_batch, run_episodes, scripted, uniform_random
from defoneos_mava.errors import UserError
from defoneos_mava.struct import replace

from conftest import record

ROOT = Path(__file__).resolve().parents[1]
EPISODES = 50  # seeded: the same 50 episodes every run (the scenario benchmarks fly 100 a family)


# The heaviest families' baselines run with -m slow; benchmarks/scenarios/ flies every family's
# baseline through its scenarios too.
HEAVY_BASELINES = {"selfplay-v0", "payload-v0", "patrol-v0", "search-v0", "bvr-v0"}


@pytest.mark.parametrize("env_id", [pytest.param(i, marks=pytest.mark.slow) if i in HEAVY_BASELINES else i for i in sorted(REGISTRY)])
def test_scripted_baseline_succeeds_and_random_does_not(env_id):
    env, params = make(env_id)
    # Both policies in one program, the choice passed as data: compiling the whole episode is most
    # of this test's time, and this compiles it once. Episode i of a run is keyed as run_episodes
    # keys it (fold_in(key, i)), so these are the same episodes it flies.
    ticks = int(params.episode_ticks)
    fly = jax.jit(lambda p, keys, use_scripted: run_batch(env, p, lambda s, k: jnp.where(use_scripted, scripted(env)(s, k), uniform_random(env)(s, k)), keys, ticks))
    keyed = lambda seed: jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(seed), i))(jnp.arange(EPISODES))
    good, bad = fly(params, keyed(1), True), fly(params, keyed(2), False)
    good_rate, bad_rate = float(good.success.mean()), float(bad.success.mean())
    assert good_rate >= 0.9, (env_id, good_rate)
    assert bad_rate <= 0.1, (env_id, bad_rate)
    # Every episode really ended, one way or the other.
    assert bool(jnp.all(good.done | good.truncated)) and bool(jnp.all(bad.done | bad.truncated))


@pytest.mark.parametrize("env_id", sorted(REGISTRY))
def test_signals_keep_their_structure_from_reset_to_step(env_id):
    env, params = make(env_id)
    # Shapes and dtypes are all that is compared, so tracing (eval_shape) is enough: no compile.
    first = jax.eval_shape(env.reset, jax.random.PRNGKey(0), params)
    later = jax.eval_shape(lambda s: env.step(s, env.task.scripted_policy(s)), first)
    shapes = lambda tree: jax.tree_util.tree_map(lambda a: (a.shape, a.dtype), tree)
    assert jax.tree_util.tree_structure(first.signals) == jax.tree_util.tree_structure(later.signals)
    assert shapes(first.signals) == shapes(later.signals) and shapes(first.task) == shapes(later.task)
    for name, value in later.signals.items():
        assert value.shape in ((), (env.n_agents,)), (name, value.shape)


def test_time_limit_is_truncation_not_termination():
    env, params = make("hover-v0")
    params = replace(params, episode_ticks=jnp.int32(40))
    final = run_episodes(env, params, scripted(env), jax.random.PRNGKey(0), 4)
    assert bool(jnp.all(final.truncated)) and not bool(jnp.any(final.done))
    assert int(final.step[0]) == 40


def test_a_crash_terminates():
    env, params = make("hover-v0")
    dive = lambda state, key: jnp.tile(jnp.array([[0.0, 0.0, 1.0, 0.0]]), (env.n_agents, 1))
    final = run_episodes(env, params, dive, jax.random.PRNGKey(0), 2)
    assert bool(jnp.all(final.done)) and not bool(jnp.any(final.truncated)) and not bool(jnp.any(final.success))
    assert int(final.metrics["crashes"][0]) == 1


def test_stage_parameters_are_data_and_do_not_recompile():
    env, params = make("hover-v0")
    step = jax.jit(env.step)
    state = env.reset(jax.random.PRNGKey(0), params)
    step(state, jnp.zeros((1, 4)))
    calm = replace(params, wind_max=jnp.float32(0.0), comms_dropout=jnp.float32(0.5))
    state = env.reset(jax.random.PRNGKey(0), calm)
    step(state, jnp.zeros((1, 4)))
    assert step._cache_size() == 1


def test_observation_sizes_and_masked_team_slots():
    env, params = make("formation-v0")
    assert env.obs_size == 120
    params = replace(params, team_mask=jnp.array([True, False]))
    state = env.reset(jax.random.PRNGKey(0), params)
    state = env.step(state, jnp.ones((2, 4)) * 0.1)
    view = np.asarray(state.obs.agents_view)
    assert view.shape == (2, 120)
    assert np.all(view[1] == 0.0) and float(state.reward[1]) == 0.0
    assert not bool(state.obs.action_mask[1])
    # The leader sees no teammate: every neighbour slot is empty; the masked drone is parked away.
    assert np.all(view[0, 30:90] == 0.0)
    assert float(jnp.linalg.norm(state.sim.pos[1] - state.sim.pos[0])) > 1000.0
    assert state.obs.global_state.shape == (env.global_size,)


def test_neighbour_slots_are_nearest_first():
    rel = jnp.array([[[10.0, 0, 0], [2.0, 0, 0], [5.0, 0, 0]]])
    present = jnp.array([[True, True, True]])
    block = np.asarray(obs.nearest_block(rel, jnp.zeros_like(rel), present, jnp.ones((1, 3)), jnp.zeros((1, 3)), 6))
    dists = block.reshape(6, 10)[:, 6] * obs.POS_SCALE
    np.testing.assert_allclose(dists[:3], [2.0, 5.0, 10.0], rtol=1e-5)
    assert np.all(block.reshape(6, 10)[3:] == 0.0)


def _nearest_by_top_k(rel, relv, present, flag_a, flag_b, k):
    """The selection as it was first written (``lax.top_k`` and gathers): the reference the
    rank-and-select form must equal, order and ties included."""
    m = rel.shape[1]
    if m < k:
        pad = ((0, 0), (0, k - m))
        rel, relv = (jnp.pad(a, pad + ((0, 0),)) for a in (rel, relv))
        present, flag_a, flag_b = (jnp.pad(a, pad) for a in (present, flag_a, flag_b))
    dist = jnp.sqrt(jnp.sum(rel * rel, axis=-1) + 1e-12)
    _, idx = jax.lax.top_k(jnp.where(present, -dist, -jnp.inf), k)
    take = lambda a: jnp.take_along_axis(a, idx if a.ndim == 2 else idx[..., None], axis=1)
    ok = take(present)
    parts = [take(rel) / obs.POS_SCALE, take(relv) / obs.VEL_SCALE, take(dist)[..., None] / obs.POS_SCALE, take(flag_a)[..., None], take(flag_b)[..., None], ok[..., None].astype(jnp.float32)]
    return jnp.where(ok[..., None], jnp.concatenate(parts, axis=-1), 0.0).reshape(rel.shape[0], k * obs.NEIGHBOUR_WIDTH)


@pytest.mark.parametrize("n, m, k", [(16, 16, 6), (16, 16, 8), (4, 2, 6), (1, 3, 8)])
def test_the_nearest_slots_equal_top_k_order_ties_and_empty_slots_included(n, m, k):
    for seed in range(4):
        keys = jax.random.split(jax.random.PRNGKey(seed), 5)
        rel = jax.random.normal(keys[0], (n, m, 3)) * 100.0
        if seed % 2:
            rel = jnp.round(rel / 50.0) * 50.0  # many equal distances
        relv = jax.random.normal(keys[1], (n, m, 3))
        present = jax.random.uniform(keys[2], (n, m)) > 0.3
        flag_a, flag_b = jax.random.uniform(keys[3], (n, m)), jax.random.uniform(keys[4], (n, m))
        got = obs.nearest_block(rel, relv, present, flag_a, flag_b, k)
        want = _nearest_by_top_k(rel, relv, present, flag_a, flag_b, k)
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_gps_denied_hides_position():
    env, params = make("waypoint-v0")
    state = env.reset(jax.random.PRNGKey(0), params)
    assert np.all(np.asarray(state.obs.agents_view[:, 0:3]) == 0.0)
    assert float(state.obs.agents_view[0, 23]) == 0.0  # gps_valid


def test_auto_reset_starts_a_new_episode_and_keeps_the_final_observation():
    env, params = make("hover-v0")
    params = replace(params, episode_ticks=jnp.int32(5))
    wrapped = AutoReset(env)
    state = wrapped.reset(jax.random.PRNGKey(0), params)
    step = jax.jit(wrapped.step)
    for t in range(5):
        state = step(state, jnp.zeros((1, 4)))
    assert bool(state.truncated) and bool(state.info["episode_finished"])
    assert int(state.step) == 0 and int(state.info["episode_length"]) == 5
    assert float(jnp.abs(state.info["final_agents_view"]).sum()) > 0
    state = step(state, jnp.zeros((1, 4)))
    assert not bool(state.truncated) and int(state.step) == 1 and not bool(state.info["episode_finished"])


@pytest.mark.parametrize(
    "env_id, shield_on",
    [("hover-v0", False), ("formation-v0", True), pytest.param("selfplay-v0", False, marks=pytest.mark.slow)],  # selfplay: red's actions given
)
def test_batched_step_equals_vmapped_step_bit_for_bit(env_id, shield_on):
    # step_batch skips the resets on ticks where no episode ended, and the shield's projection
    # on ticks where no setpoint needs it; neither may change a bit, on ticks where none, some or
    # all of the worlds' episodes end (staggered time limits) and, with the shield on, where it
    # does and does not intervene.
    env, params = make(env_id)
    if shield_on:
        params = replace(params, shield=replace(params.shield, enabled=jnp.asarray(True), min_separation=jnp.float32(4.0)))
    worlds = 6
    keys = jax.random.split(jax.random.PRNGKey(5), worlds)
    limits = jnp.array([3, 4, 4, 6, 50, 50], jnp.int32)
    states = jax.vmap(lambda k, n: AutoReset(env).reset(k, replace(params, episode_ticks=n)))(keys, limits)
    wrapped = AutoReset(env)
    red = (lambda k: jax.random.uniform(k, (worlds, env.n_adversaries, 4), minval=-1.0, maxval=1.0)) if env.has_opponent_view else None
    if red is None:
        vmapped, batched = jax.jit(jax.vmap(lambda s, a: wrapped.step(s, a))), jax.jit(wrapped.step_batch)
    else:
        vmapped, batched = jax.jit(jax.vmap(wrapped.step)), jax.jit(wrapped.step_batch)
    a, b = states, states
    ended, intervened = [], []
    for t in range(7):
        k1, k2 = jax.random.split(jax.random.PRNGKey(100 + t))
        scale = 1.0 if t % 2 else 0.0  # still ticks, on which the shield has nothing to do, and lively ones
        acts = scale * jax.random.uniform(k1, (worlds, env.n_agents, 4), minval=-1.0, maxval=1.0)
        extra = () if red is None else (red(k2),)
        a, b = vmapped(a, acts, *extra), batched(b, acts, *extra)
        ended.append(int(jnp.sum(a.info["episode_finished"])))
        intervened.append(int(jnp.sum(a.signals["shield_intervened"])) if "shield_intervened" in a.signals else 0)
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
            assert np.array_equal(np.asarray(x), np.asarray(y)), (env_id, t)
    assert 0 in ended and max(ended) >= 2, ended  # ticks with no reset and with several
    if shield_on:
        assert 0 in intervened and max(intervened) > 0, intervened  # ticks with and without a projection


@pytest.mark.slow  # heavy; its lighter siblings stay in the default run
def test_one_world_equals_the_same_world_in_a_batch():
    env, params = make("formation-v0")
    keys = jax.random.split(jax.random.PRNGKey(3), 64)
    batch = jax.jit(jax.vmap(lambda k: env.reset(k, params)))(keys)
    one = jax.jit(lambda k: env.reset(k, params))(keys[9])
    bstep = jax.jit(jax.vmap(env.step))
    sstep = jax.jit(env.step)
    acts = jax.random.uniform(jax.random.PRNGKey(4), (64, 2, 4), minval=-0.3, maxval=0.3)
    for _ in range(5):
        batch = bstep(batch, acts)
        one = sstep(one, acts[9])
    for a, b in zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda x: x[9], batch))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_unknown_env_id_is_a_user_error():
    with pytest.raises(UserError, match="hover-v0"):
        make("hover-v9")


def test_observation_docs_are_generated_from_the_slot_table():
    assert (ROOT / "docs" / "observations.md").read_text() == obs.markdown_table()


def test_task_docs_are_generated_from_the_registry_and_the_families():
    from defoneos_mava.envs.docs import tasks_markdown

    text = tasks_markdown()
    assert (ROOT / "docs" / "tasks.md").read_text() == text, "run python -m defoneos_mava.envs.docs"
    for env_id in REGISTRY:
        assert f"`{env_id}`" in text
    assert text.count("Success predicate") >= 9  # every family states its predicate


ENV_SCRIPT = r"""
import hashlib, sys
import jax, jax.numpy as jnp, numpy as np
from defoneos_mava.envs.registry import make
env, params = make(sys.argv[1])
step = jax.jit(env.step)
for seed in sys.argv[2:]:
    state = env.reset(jax.random.PRNGKey(int(seed)), params)
    digest = hashlib.sha256()
    for t in range(30):
        state = step(state, jnp.full((env.n_agents, 4), 0.2) * jnp.sin(t / 5.0))
        for leaf in jax.tree_util.tree_leaves(state):
            digest.update(np.asarray(leaf).tobytes())
    print(digest.hexdigest())
"""


def test_reset_and_step_bit_identical_in_two_fresh_processes():
    import os
    import subprocess
    import sys

    def run(env_id: str, *seeds: int) -> list[str]:
        """One digest per seed, from a fresh process."""
        out = subprocess.run([sys.executable, "-c", ENV_SCRIPT, env_id, *map(str, seeds)], capture_output=True, text=True, env={**os.environ, "JAX_PLATFORMS": "cpu"}, timeout=300)
        assert out.returncode == 0, out.stderr
        return out.stdout.strip().splitlines()[-len(seeds):]

    first, other_seed = run("formation-v0", 5, 6)
    (again,) = run("formation-v0", 5)
    assert first == again and first != other_seed


def test_reward_docs_are_generated_from_the_registry_and_the_signals():
    from defoneos_mava.envs.docs import rewards_markdown

    assert (ROOT / "docs" / "rewards.md").read_text() == rewards_markdown(), "run python -m defoneos_mava.envs.docs"


def test_search_pays_for_closing_on_the_plan_and_flags_sensing_from_too_high():
    env, params = make("search-v0")
    signals, _, _, task = record(env, params, scripted(env), jax.random.PRNGKey(0), 400)  # before the re-tasking at 30 s
    # Each sweep point reached is one event, matching how far the plan advanced.
    np.testing.assert_array_equal(signals["reached"].sum(0), task.sweep_index[-1])
    assert int(task.sweep_index[-1].min()) >= 1
    # The lawnmower closes on its points all the way: tens of metres of progress per drone.
    assert float(signals["progress"].sum(0).min()) > 30.0
    # At the planner's 10 m the sensor identifies decoys: never flagged.
    assert float(signals["misidentifying"].sum()) == 0.0

    def too_high(state, key):  # the same sweep, but climbing to 16 m (above identify_alt, 12 m)
        alt = params.task.search_alt - state.obs.agents_view[:, obs.OBS_MISSION + 9] * 10.0
        action = env.task.scripted_policy(state)
        return action.at[:, 2].set(jnp.clip(alt - 16.0, -2.0, 2.0) / 10.0)

    high = record(env, params, too_high, jax.random.PRNGKey(0), 400)[0]
    assert float(high["misidentifying"][100:].min()) == 1.0  # climbed past 12 m by 5 s, and stays


def test_formation_flags_a_leader_that_outruns_the_cruise_speed():
    env, params = make("formation-v0")
    sprint = lambda state, key: jnp.zeros((env.n_agents, 4)).at[0, 0].set(0.8)  # leader 12 m/s north, follower holds
    overspeed = record(env, params, sprint, jax.random.PRNGKey(0), 80)[0]["overspeed"]
    assert overspeed[-20:, 0].min() > 5.0  # 12 m/s against a 5 m/s cruise speed
    assert float(overspeed[:, 1:].max()) == 0.0  # followers are never charged


def test_payload_pays_for_closing_on_the_drop_gap_descent_included():
    env, params = make("payload-v0")
    signals, pos, _, task = record(env, params, scripted(env), jax.random.PRNGKey(0), 700)  # its drops end by tick 655
    delivered = task.delivered[-1]
    assert delivered.sum() >= 4  # the scripted baseline delivers most of the team's payloads
    # A delivering drone is paid for all of its gap: the start's distance and height above the
    # drop altitude, less what is left at the drop (inside the zone, below the drop altitude).
    start_gap = task.drop_gap[0] + signals["progress"][0]
    paid = signals["progress"].sum(0)
    zone = np.asarray(task.dz[0])[np.arange(env.n_agents) % env.task.n_drop_zones]
    assert np.all(np.abs(paid - start_gap)[delivered] < float(params.task.dz_radius))
    assert float(np.linalg.norm(pos[0, : env.n_agents, :2] - zone, axis=-1).min()) > 150.0
    # Not carrying (delivered, lost or never flying), nothing is paid.
    after = np.cumsum(signals["delivered"], 0) - signals["delivered"] > 0  # the ticks after the drop
    assert float(np.abs(np.where(after, signals["progress"], 0.0)).max()) == 0.0
