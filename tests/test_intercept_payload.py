"""The intercept and payload families: each predicate fails for the reason it names (a capture in
a civilian zone is a hard stop, a hostile reaching the site is a leak; an escort that ignores
the interceptors loses payloads, one that trusts spoofed GPS drops nothing); captures and drops
happen exactly as documented; jamming cuts comms links and denies GPS inside its zone and
spoofing moves ``meas.pos`` while the navigation filter keeps its estimate; adversary slots are
nearest first and zero when nothing is detected; the signals keep one structure from reset to
step. (The 200-episode scripted/random rates run in tests/test_envs.py over the registry.)"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from defoneos_mava.envs import observations as obs
from defoneos_mava.envs.intercept import greedy_assignment
from defoneos_mava.envs.payload import P_CARRYING, P_DELIVERED, P_DZ_GPS
from defoneos_mava.envs.registry import make
from defoneos_mava.envs.rollout import run_episodes, scripted
from defoneos_mava.struct import replace

from conftest import record

IDS = ["intercept-v0", "payload-v0"]
ADV = slice(120, 200)


def with_task(params, **changes):
    return replace(params, task=replace(params.task, **{k: jnp.asarray(v, getattr(params.task, k).dtype) for k, v in changes.items()}))


def adversary_slots(view: np.ndarray) -> np.ndarray:
    return view[..., ADV].reshape(*view.shape[:-1], obs.ADVERSARIES, obs.ADVERSARY_WIDTH)


@pytest.mark.parametrize("env_id", IDS)
def test_adversary_slots_are_nearest_first_and_empty_when_nothing_is_detected(env_id):
    env, params = make(env_id)
    key = jax.random.PRNGKey(3)
    # Blind: every adversary slot is zero.
    blind = env.reset(key, with_task(params, sensing_range=1.0))
    assert np.all(np.asarray(blind.obs.agents_view[:, ADV]) == 0.0)
    # All-seeing: every flying red drone in a slot, nearest first, identified, then empty slots.
    state = env.reset(key, with_task(params, sensing_range=1e5))
    slots = adversary_slots(np.asarray(state.obs.agents_view))
    m = env.n_adversaries
    assert np.all(slots[:, :m, 9] == 1.0) and np.all(slots[:, m:] == 0.0)
    assert np.all(slots[:, :m, 7] == 1.0)  # identified on first detection
    dist = slots[:, :m, 6]
    assert np.all(np.diff(dist, axis=1) >= 0.0)
    n = env.n_agents
    true = np.sort(np.linalg.norm(np.asarray(state.sim.pos[n:])[None] - np.asarray(state.sim.pos[:n])[:, None], axis=-1), axis=1)
    np.testing.assert_allclose(dist * obs.POS_SCALE, true, atol=3.0)  # track noise only
    # A red slot masked out of the stage is never seen.
    masked = env.reset(key, replace(with_task(params, sensing_range=1e5), adversary_mask=jnp.arange(m) != 0))
    assert np.all(adversary_slots(np.asarray(masked.obs.agents_view))[:, m - 1 :] == 0.0)


# -- intercept -------------------------------------------------------------------------------


def test_greedy_assignment_gives_every_target_a_pursuer_before_doubling_up():
    cost = jnp.array([[1.0, 5.0], [2.0, 9.0], [3.0, 4.0], [8.0, 8.0]])
    target, tier = greedy_assignment(cost, jnp.ones((4, 2), bool))
    np.testing.assert_array_equal(np.asarray(target), [0, 0, 1, 1])
    np.testing.assert_array_equal(np.asarray(tier), [0, 1, 0, 1])
    # Pursuers with nothing valid stay unassigned.
    target, _ = greedy_assignment(cost, jnp.array([[True, True], [False, False], [True, True], [False, False]]))
    np.testing.assert_array_equal(np.asarray(target), [0, -1, 1, -1])


def test_intercept_capture_needs_capture_ticks_in_radius_and_takes_the_hostile_out():
    env, params = make("intercept-v0")
    tp = params.task
    signals, pos, _, task = record(env, params, scripted(env), jax.random.PRNGKey(7), int(params.episode_ticks))
    n, k = env.n_agents, int(tp.capture_ticks)
    assert task.captured[-1].all() and not task.violation[-1] and signals["capture"].sum() == env.n_adversaries
    for h in range(env.n_adversaries):
        t = int(np.argmax(task.captured[:, h]))
        captors = [i for i in np.nonzero(signals["capture"][t])[0] if task.hold[t - 1, i, h] == k - 1]
        assert len(captors) == 1
        i = captors[0]
        # The captor held it within the capture radius for the last capture_ticks ticks, not
        # before, and it was outside every civilian zone when the capture completed.
        d = np.linalg.norm(pos[t - k + 1 : t + 1, i] - pos[t - k + 1 : t + 1, n + h], axis=-1)
        assert np.all(d < float(tp.capture_radius)) and task.hold[t - k, i, h] == 0
        zones = task.zones[t]
        assert np.all(np.linalg.norm(pos[t, n + h, :2] - zones[:, :2], axis=-1) >= zones[:, 2])
        # Out of play from then on: no hold counts on it.
        assert np.all(task.hold[t:, :, h] == 0)
    # The hostiles did cross civilian zones on their way in (the baseline had to hold fire).
    red_in_zone = np.linalg.norm(pos[:, n:, None, :2] - task.zones[:, None, :, :2], axis=-1) < task.zones[:, None, :, 2]
    assert red_in_zone.any()


def test_a_captured_hostile_descends_holds_and_is_no_longer_seen():
    env, params = make("intercept-v0")
    n = env.n_agents
    state = env.reset(jax.random.PRNGKey(8), params)
    state = replace(state, task=replace(state.task, captured=jnp.array([True, False])))
    step = jax.jit(lambda s: env.step(s, jnp.zeros((n, 4))))
    for _ in range(300):
        state = step(state)
    alt = -float(state.sim.pos[n, 2])
    assert abs(alt - float(params.task.captured_alt)) < 1.0 and float(jnp.linalg.norm(state.sim.vel[n])) < 0.5
    # Only the other hostile is in the adversary slots.
    slots = adversary_slots(np.asarray(state.obs.agents_view))
    assert np.all(slots[:, 0, 9] == 1.0) and np.all(slots[:, 1:, 9] == 0.0)
    other = np.linalg.norm(np.asarray(state.sim.pos[n + 1] - state.sim.pos[:n]), axis=-1)
    np.testing.assert_allclose(slots[:, 0, 6] * obs.POS_SCALE, other, atol=3.0)


@pytest.mark.slow  # heavy; its lighter siblings stay in the default run
def test_capturing_inside_a_civilian_zone_is_a_hard_stop():
    env, params = make("intercept-v0")
    # The same baseline without its hold-fire rule (no zone ever counts as close).
    reckless = with_task(params, hold_margin=-1e4)
    final = run_episodes(env, reckless, scripted(env), jax.random.PRNGKey(5), 16)
    assert bool(jnp.all(final.task.violation)) and bool(jnp.all(final.done)) and not bool(jnp.any(final.success))
    assert bool(jnp.all(final.metrics["hard_stops"] == 1))
    assert bool(jnp.all(final.signals["civilian_violation"].sum(axis=1) >= 1))
    assert int(final.metrics["crashes"].sum()) == 0  # the failure is the violation alone
    careful = run_episodes(env, params, scripted(env), jax.random.PRNGKey(5), 16)
    assert not bool(jnp.any(careful.task.violation)) and int(careful.metrics["hard_stops"].sum()) == 0


def test_a_hostile_reaching_the_site_is_a_leak():
    env, params = make("intercept-v0")
    idle = lambda state, key: jnp.zeros((env.n_agents, 4))
    final = run_episodes(env, params, idle, jax.random.PRNGKey(6), 8)
    assert bool(jnp.all(final.done)) and not bool(jnp.any(final.success)) and bool(jnp.all(final.task.leaked.any(axis=1)))
    assert bool(jnp.all(final.signals["leak"] >= 1)) and int(final.metrics["crashes"].sum()) == 0
    # A leak ends the episode within the hostiles' flight time (they fly at about 6 m/s).
    assert int(final.step.max()) < int(params.episode_ticks)


# -- payload -------------------------------------------------------------------------------


def _ew_state(env, params, key, *, jam=None, spoof=None):
    """A reset state with a jamming or spoofing zone moved onto the base."""
    state = env.reset(key, params)
    task = state.task
    if jam is not None:
        task = replace(task, jam=jnp.asarray(jam, jnp.float32))
    if spoof is not None:
        task = replace(task, spoof=jnp.asarray(spoof, jnp.float32))
    return replace(state, task=task)


def test_jamming_cuts_comms_links_and_denies_gps_inside_the_zone():
    env, params = make("payload-v0")
    params = replace(params, comms_dropout=jnp.float32(0.0))
    step = jax.jit(lambda s: env.step(s, env.task.scripted_policy(s)))
    clear = step(env.reset(jax.random.PRNGKey(0), params))
    assert bool(jnp.all(clear.comms.link)) and float(clear.signals["jammed"].sum()) == 0.0
    # A jamming zone over half the base: the drones inside lose their links and their GPS.
    n = env.n_agents
    start = np.asarray(clear.sim.pos[:n])
    victim = int(np.argmin(start[:, 0]))
    jammed = step(_ew_state(env, params, jax.random.PRNGKey(0), jam=[[start[victim, 0], start[victim, 1], 3.0]]))
    inside = np.asarray(jammed.signals["jammed"]) > 0
    assert inside[victim] and inside.sum() == 1
    link = np.asarray(jammed.comms.link)
    assert not link[victim, np.arange(n) != victim].any() and not link[np.arange(n) != victim, victim].any()
    others = np.delete(np.delete(link, victim, 0), victim, 1)
    assert others.all()
    view = np.asarray(jammed.obs.agents_view)
    assert view[victim, 23] == 0.0 and np.all(view[victim, 0:3] == 0.0) and view[victim, 24] == 0.0  # no fix, no comms
    assert view[victim, 100 + 15] == 1.0 and view[victim, 100 + 10] == 1.0  # radio down, GPS rejected
    # Its navigation estimate dead-reckons on: the drop zone direction stays right.
    dz = np.asarray(jammed.task.dz)[victim % env.task.n_drop_zones]
    np.testing.assert_allclose(view[victim, 102:104] * obs.POS_SCALE, dz - np.asarray(jammed.sim.pos[victim, :2]), atol=1.5)


def test_spoofing_moves_meas_pos_and_the_filter_rejects_it():
    env, params = make("payload-v0")
    tp = params.task
    step = jax.jit(lambda s: env.step(s, jnp.zeros((env.n_agents, 4))))
    state = _ew_state(env, params, jax.random.PRNGKey(1), spoof=[[0.0, 0.0, 200.0], [1e4, 1e4, 1.0]])
    offsets = []
    for _ in range(40):
        state = step(state)
        view = np.asarray(state.obs.agents_view)
        offsets.append(view[:, 0:3] * obs.POS_SCALE - np.asarray(state.sim.pos[: env.n_agents]))
    offsets = np.linalg.norm(np.array(offsets), axis=-1)  # (T, N)
    assert np.all(np.asarray(state.signals["spoofed"]) == 1.0)
    # The reported position jumps by spoof_jump and drifts at spoof_drift while inside.
    np.testing.assert_allclose(offsets[0], float(tp.spoof_jump + tp.spoof_drift * 0.05), atol=1.5)
    np.testing.assert_allclose(offsets[-1] - offsets[0], float(tp.spoof_drift) * 39 * 0.05, atol=1.5)
    # The navigation filter rejected the jump and keeps the true drop zone direction.
    view = np.asarray(state.obs.agents_view)
    assert np.all(view[:, 100 + 10] == 1.0)
    dz = np.asarray(state.task.dz)[np.arange(env.n_agents) % env.task.n_drop_zones]
    truth = dz - np.asarray(state.sim.pos[: env.n_agents, :2])
    np.testing.assert_allclose(view[:, 102:104] * obs.POS_SCALE, truth, atol=1.5)
    assert np.all(np.linalg.norm(view[:, 116:118] * obs.POS_SCALE - truth, axis=-1) > 15.0)  # the GPS estimate is off
    # Out of the zone the fix is good again and accepted.
    state = replace(state, task=replace(state.task, spoof=jnp.array([[1e4, 1e4, 1.0], [1e4, 1e4, 1.0]])))
    for _ in range(3):
        state = step(state)
    view = np.asarray(state.obs.agents_view)
    assert np.all(view[:, 100 + 10] == 0.0) and np.all(np.abs(view[:, 111:114]) < 0.2)


def test_drops_happen_low_slow_and_inside_the_zone():
    env, params = make("payload-v0")
    tp = params.task
    signals, pos, vel, task = record(env, params, scripted(env), jax.random.PRNGKey(9), int(params.episode_ticks))
    ts, idx = np.nonzero(signals["delivered"])
    assert len(ts) >= 6
    dz = task.dz[0][idx % env.task.n_drop_zones]
    assert np.all(np.linalg.norm(pos[ts, idx, :2] - dz, axis=-1) < float(tp.dz_radius))
    assert np.all(-pos[ts, idx, 2] < float(tp.drop_alt))
    assert np.all(np.linalg.norm(vel[ts, idx], axis=-1) < float(tp.drop_speed))
    # Each drone drops once, and then carries nothing.
    assert np.all(signals["delivered"].sum(axis=0) <= 1) and not task.carrying[-1][task.delivered[-1]].any()
    assert signals["spoofed"].sum() > 0  # the drones flew through spoofing to their zones


@pytest.mark.slow  # heavy; its lighter siblings stay in the default run
def test_an_escort_that_ignores_the_interceptors_loses_payloads():
    env, params = make("payload-v0")
    # The same baseline flying its cruise layers all the way in, with no evasion.
    careless = with_task(params, evade_radius=0.0, ingress_radius=0.0)
    bad = run_episodes(env, careless, scripted(env), jax.random.PRNGKey(11), 16)
    good = run_episodes(env, params, scripted(env), jax.random.PRNGKey(11), 16)
    bad_lost, good_lost = float(bad.task.lost.sum(axis=1).mean()), float(good.task.lost.sum(axis=1).mean())
    assert bad_lost >= 2.0 and good_lost <= 0.25, (bad_lost, good_lost)
    assert float(bad.success.mean()) <= 0.4 and float(good.success.mean()) >= 0.8
    # Lost drones are out of play: they never deliver afterwards and are not carrying.
    assert not bool(jnp.any(bad.task.lost & bad.task.delivered)) and not bool(jnp.any(bad.task.lost & bad.task.carrying))


@pytest.mark.slow  # heavy; its lighter siblings stay in the default run
def test_an_escort_that_trusts_spoofed_gps_drops_nothing_in_the_spoofed_zones():
    env, params = make("payload-v0")

    def trusting(state, key):  # the baseline's flight law on the GPS estimate (slots 16-17)
        view = state.obs.agents_view
        pay = view[:, 100:120]
        to_dz_gps = pay[:, P_DZ_GPS : P_DZ_GPS + 2] * obs.POS_SCALE
        return env.task._fly(params.task, view, pay[:, P_CARRYING] > 0.5, pay[:, P_DELIVERED] > 0.5, to_dz_gps)

    final = run_episodes(env, params, trusting, jax.random.PRNGKey(12), 8)
    spoofed_zone = (np.arange(env.n_agents) % env.task.n_drop_zones) < env.task.n_spoof_zones
    assert not bool(jnp.any(final.success))
    assert np.asarray(final.task.delivered)[:, spoofed_zone].mean() < 0.1
    # ... while the same law on the navigation estimate does deliver there.
    good = run_episodes(env, params, scripted(env), jax.random.PRNGKey(12), 8)
    assert np.asarray(good.task.delivered)[:, spoofed_zone].mean() > 0.8
