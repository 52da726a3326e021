"""The learner's parts: squashed-Gaussian log-probabilities, truncation-aware GAE against a hand
computation, zero-weight widening, data parallelism that matches one device, and bit-identical
training chunks."""

from __future__ import annotations

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pydantic
import pytest

from defoneos_mava.envs.registry import make
from defoneos_mava.learn import distribution as dist
from defoneos_mava.learn import networks as nets
from defoneos_mava.learn.gae import gae
from defoneos_mava.learn.mappo import PPOConfig, make_evaluator, make_learner

TINY = PPOConfig(num_worlds=8, rollout_len=16, updates_per_chunk=2, epochs=2, minibatches=2, actor_hidden=(32, 32), critic_hidden=(32, 32))


def test_squashed_log_prob_matches_change_of_variables():
    key = jax.random.PRNGKey(0)
    mean = jnp.array([[0.3, -1.2, 2.0, 0.0]])
    log_std = jnp.array([-0.5, 0.0, 0.2, -1.0])
    u, a, lp = dist.sample(key, mean, log_std)
    # Density of a = tanh(u): N(atanh a) / prod(1 - a^2), computed independently in float64.
    u64, a64 = np.asarray(u, np.float64), np.asarray(a, np.float64)
    std = np.exp(np.asarray(log_std, np.float64))
    normal = -0.5 * ((u64 - np.asarray(mean)) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
    expected = np.sum(normal - np.log(1 - a64**2), axis=-1)
    np.testing.assert_allclose(np.asarray(lp), expected, rtol=1e-5)
    assert np.all(np.abs(np.asarray(a)) < 1.0)
    # Stable where tanh saturates: no inf or nan for a huge pre-squash value.
    assert np.isfinite(float(dist.log_prob(jnp.full((1, 4), 30.0), mean, log_std)[0]))


def test_squashed_density_integrates_to_one():
    mean, log_std = jnp.array([0.7]), jnp.array([-0.3])
    a = jnp.linspace(-0.999999, 0.999999, 400001)
    u = jnp.arctanh(a)
    density = jnp.exp(dist.log_prob(u[:, None], mean, log_std))
    assert abs(float(jnp.trapezoid(density, a)) - 1.0) < 1e-3


def test_gae_bootstraps_at_time_limits_and_not_at_terminations():
    gamma, lam = 0.9, 0.8
    # One world, four steps. Step 1 ends by time limit (final obs value 5.0, next state's value
    # 7.0 belongs to the next episode); step 3 ends by termination.
    r = jnp.array([1.0, 2.0, 3.0, 4.0])
    v = jnp.array([0.5, 1.0, 7.0, 2.0])
    next_v = jnp.array([1.0, 7.0, 2.0, 9.0])
    final_v = jnp.array([0.0, 5.0, 0.0, 6.0])
    term = jnp.array([False, False, False, True])
    trunc = jnp.array([False, True, False, False])
    adv, ret = gae(r, v, next_v, final_v, term, trunc, gamma, lam)
    d3 = 4.0 - 2.0  # terminated: no bootstrap
    d2 = 3.0 + gamma * 2.0 - 7.0
    d1 = 2.0 + gamma * 5.0 - 1.0  # truncated: bootstrap from the final observation's value
    d0 = 1.0 + gamma * 1.0 - 0.5
    a3 = d3
    a2 = d2 + gamma * lam * a3
    a1 = d1  # the recursion stops at the episode boundary
    a0 = d0 + gamma * lam * a1
    np.testing.assert_allclose(np.asarray(adv), [a0, a1, a2, a3], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(ret), np.asarray(adv) + np.asarray(v), rtol=1e-6)


def test_widened_network_computes_the_old_policy_on_old_inputs():
    actor = nets.init_actor(jax.random.PRNGKey(0), nets.ID_FEATURES + 120, (64, 64), -0.5)
    x = jax.random.normal(jax.random.PRNGKey(1), (5, nets.ID_FEATURES + 120))
    wide = nets.widen_inputs(actor, nets.ID_FEATURES + 200)
    extra = jax.random.normal(jax.random.PRNGKey(2), (5, 80))
    before = nets.actor_mean(actor, x)
    after = nets.actor_mean(wide, jnp.concatenate([x, extra], axis=-1))
    assert bool(jnp.all(before == after))
    with pytest.raises(ValueError):
        nets.widen_inputs(wide, 10)


def _params_bytes(state) -> bytes:
    return b"".join(np.asarray(x).tobytes() for x in jax.tree_util.tree_leaves((state.actor, state.critic, state.opt_state)))


@pytest.mark.slow  # heavy; its lighter siblings stay in the default run
def test_two_identical_training_chunks_give_bit_identical_parameters():
    env, params = make("formation-v0")
    a = make_learner(TINY, env, params)
    b = make_learner(TINY, env, params)
    sa, sb = a.init(jax.random.PRNGKey(3)), b.init(jax.random.PRNGKey(3))
    for _ in range(2):
        sa, _ = a.update_chunk(sa)
        sb, _ = b.update_chunk(sb)
    assert _params_bytes(sa) == _params_bytes(sb)
    sc, _ = a.update_chunk(a.init(jax.random.PRNGKey(4)))
    assert _params_bytes(sc) != _params_bytes(sa)


def test_evaluation_episodes_are_bit_identical_for_the_same_seed():
    env, params = make("hover-v0")
    params = params.__class__(**{**params.__dict__, "episode_ticks": jnp.int32(60)})
    learner = make_learner(TINY, env, params)
    actor = learner.init(jax.random.PRNGKey(0)).actor
    evaluate = make_evaluator(env, params, 6)
    one, two = evaluate(actor, jax.random.PRNGKey(9)), evaluate(actor, jax.random.PRNGKey(9))
    leaves = lambda s: b"".join(np.asarray(x).tobytes() for x in jax.tree_util.tree_leaves(s))
    assert leaves(one) == leaves(two)
    # Episode 3 replayed alone from its documented key is episode 3 of the batch. Not to the
    # bit: XLA orders the policy's matmul reductions differently for another batch shape
    # (about 1e-6 m after 60 ticks); bit-identity holds for the same evaluation shape.
    from defoneos_mava.envs.rollout import run_episode
    from defoneos_mava.learn.mappo import policy_mode

    alone = jax.jit(lambda k: run_episode(env, params, lambda s, _: policy_mode(actor, s.obs.agents_view), k, 60))(jax.random.fold_in(jax.random.PRNGKey(9), 3))
    np.testing.assert_allclose(np.asarray(alone.sim.pos), np.asarray(one.sim.pos[3]), atol=1e-4)


SHARD_SCRIPT = r"""
import os
os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
import jax, jax.numpy as jnp, numpy as np
from defoneos_mava.envs.registry import make
from defoneos_mava.learn.mappo import PPOConfig, make_learner
assert jax.device_count() == 4
env, params = make("formation-v0")
cfg = PPOConfig(num_worlds=8, rollout_len=16, updates_per_chunk=2, epochs=2, minibatches=2, actor_hidden=(32, 32), critic_hidden=(32, 32))
one, four = make_learner(cfg, env, params), make_learner(cfg, env, params, devices=jax.devices())
s1, s4 = one.init(jax.random.PRNGKey(0)), four.init(jax.random.PRNGKey(0))
assert len(s4.env.sim.pos.sharding.device_set) == 4
for _ in range(2):
    s1, m1 = one.update_chunk(s1)
    s4, m4 = four.update_chunk(s4)
diff = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(jax.tree_util.tree_leaves((s1.actor, s1.critic)), jax.tree_util.tree_leaves((s4.actor, s4.critic))))
print("maxdiff", diff, float(m1["loss"]), float(m4["loss"]))
assert diff < 1e-4, diff
assert abs(float(m1["loss"]) - float(m4["loss"])) < 1e-4
"""


def test_four_host_devices_match_one_device():
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}  # the suite's XLA_FLAGS (conftest) go with it
    out = subprocess.run([sys.executable, "-c", SHARD_SCRIPT], capture_output=True, text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "maxdiff" in out.stdout


def test_ippo_critic_sees_only_the_agents_own_observation():
    env, params = make("formation-v0")
    ippo = make_learner(TINY.model_copy(update={"algorithm": "ippo"}), env, params)
    assert ippo.critic_input_size == nets.ID_FEATURES + env.obs_size
    assert make_learner(TINY, env, params).critic_input_size == nets.ID_FEATURES + env.global_size
    # Its update traces and lowers with those shapes (compiling and running it is the slow test's).
    ippo.update_chunk.lower(jax.eval_shape(ippo.init, jax.random.PRNGKey(0)))


@pytest.mark.slow  # one compile of an update; the default run lowers it
def test_ippo_trains_a_finite_chunk():
    env, params = make("formation-v0")
    ippo = make_learner(TINY.model_copy(update={"algorithm": "ippo"}), env, params)
    state, metrics = ippo.update_chunk(ippo.init(jax.random.PRNGKey(0)))
    assert bool(metrics["finite"])


def _selfplay_learner(scripted: int):
    """A small self-play learner: two opponent groups, ``scripted`` of them the scripted red team."""
    from defoneos_mava.struct import replace

    env, params = make("selfplay-v0")
    params = replace(params, episode_ticks=jnp.int32(30))
    config = TINY.model_copy(update={"num_worlds": 8, "opponent_pool": 2, "scripted_opponents": scripted, "rollout_len": 32, "updates_per_chunk": 1})
    return make_learner(config, env, params)


def _a_wild_red_changes_the_update(learner, state, actor) -> bool:
    """Whether one update trains a different actor when both opponent slots hold ``actor`` and
    when they hold a copy that flies hard north-east: it does wherever a snapshot flies red."""
    from defoneos_mava.struct import replace

    wild = jax.tree_util.tree_map(lambda a: a, actor)
    wild["layers"][-1]["b"] = jnp.full_like(wild["layers"][-1]["b"], 3.0)
    stack = lambda red: jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), red)
    trained = lambda red: jax.tree_util.tree_leaves(learner.update_chunk(replace(state, opponents=stack(red)))[0].actor)
    return not all(bool(jnp.array_equal(x, y)) for x, y in zip(trained(actor), trained(wild), strict=True))


def test_selfplay_chunk_counts_each_opponents_games_and_a_snapshot_slot_flies_red():
    from defoneos_mava.learn.selfplay import SCRIPTED, SnapshotPool
    from defoneos_mava.struct import replace

    learner = _selfplay_learner(1)  # group 0 plays a snapshot, group 1 the scripted red team
    state = learner.init(jax.random.PRNGKey(0))
    pool = SnapshotPool.empty()
    pool.add(state.actor, "start")
    pool.add(jax.tree_util.tree_map(lambda a: a + 0.01, state.actor), "later")
    slots = pool.draw(2, (0, 5, 1), scripted=1)
    assert slots == [1, SCRIPTED] and pool.draw(3, (0, 5, 1)) == pool.draw(3, (0, 5, 1))  # the latest first, the scripted team last; seeded
    assert pool.draw(2, (0, 5, 1), scripted=2) == [SCRIPTED, SCRIPTED]
    _, m = learner.update_chunk(replace(state, opponents=pool.stacked(slots)))
    outcomes = np.asarray(m["outcomes"])
    assert outcomes.shape == (2, 3) and outcomes.sum() == float(m["episodes"]) > 0
    assert _a_wild_red_changes_the_update(learner, state, pool.snapshots[0])  # group 0 flies the snapshot

    before = pool.ratings["learner"]
    pool.score(slots[:1], np.array([[4, 0, 0]]))  # the learner won everything against "later"
    assert pool.ratings["learner"] > before and pool.record["later"] == [4, 0, 0] and pool.ratings["later"] < 1000.0
    winner = pool.ratings["learner"]
    pool.score(slots[1:], np.array([[0, 0, 3]]))  # and lost everything against the scripted team
    assert pool.ratings["learner"] < winner and pool.record["scripted"] == [0, 0, 3] and pool.ratings["scripted"] > 1000.0
    with pytest.raises(pydantic.ValidationError, match="scripted_opponents"):
        PPOConfig.model_validate({**TINY.model_dump(), "opponent_pool": 2, "scripted_opponents": 3})


@pytest.mark.slow  # a second learner's compile; the default run counts the scripted slot's games
def test_with_every_slot_scripted_no_snapshot_flies_red():
    from defoneos_mava.learn.selfplay import SnapshotPool

    learner = _selfplay_learner(2)
    state = learner.init(jax.random.PRNGKey(0))
    pool = SnapshotPool.empty()
    pool.add(state.actor, "start")
    assert not _a_wild_red_changes_the_update(learner, state, pool.snapshots[0])


def test_kickstarting_pulls_the_policy_towards_the_scripted_pilot_and_then_lets_go():
    from defoneos_mava.learn.mappo import policy_mode

    env, params = make("waypoint-v0")
    config = TINY.model_copy(update={"learning_rate": 3e-3, "updates_per_chunk": 4, "teacher_coef": 5.0, "teacher_updates": 8})
    states = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(7), 64), params)
    pilot = jnp.clip(jax.vmap(env.task.scripted_policy)(states), -1.0, 1.0)

    def gap(actor: dict) -> float:  # mean squared distance of the deterministic action from the pilot's
        return float(jnp.mean(jnp.sum((jax.vmap(lambda s: policy_mode(actor, s.obs.agents_view))(states) - pilot) ** 2, axis=-1)))

    learner = make_learner(config, env, params)
    state = learner.init(jax.random.PRNGKey(0))
    start = gap(state.actor)
    weights = []
    for chunk in range(3):
        state, metrics = learner.update_chunk(state)
        weights.append(float(metrics["teacher_weight"]))
        if chunk == 0:
            taught = gap(state.actor)
            assert np.isfinite(float(metrics["teacher_loss"]))
    # (PPO alone moves the same start away from the pilot: 0.17 to 0.30, measured with this config.)
    assert taught < 0.75 * start, (start, taught)
    # The weight falls linearly from teacher_coef: updates 0-3 average 5 x (1 - 1.5 / 8), and
    # from update 8 on the learner is on its own.
    np.testing.assert_allclose(weights, [5.0 * (1 - 1.5 / 8), 5.0 * (1 - 5.5 / 8), 0.0], rtol=1e-6)
