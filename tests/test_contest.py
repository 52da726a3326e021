"""contest (selfplay-v0, bvr-v0): the capture rule, identification and ROE, the hill, the time
limit and crashes end episodes as documented; red flies given actions; red's view is blue's
view of the half-turned world."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from defoneos_mava.envs import contest as C
from defoneos_mava.envs import observations as obs
from defoneos_mava.envs.registry import make
from defoneos_mava.struct import replace

ENV, STAGE = make("selfplay-v0")
N = ENV.n_agents
RESET = jax.jit(ENV.reset)
STEP = jax.jit(ENV.step)  # always given red's actions explicitly (one compilation)
ZERO = jnp.zeros((N, 4))
FAR = 1000.0  # m: out of every range


def rules(**task) -> object:
    """Perfect sensors, no wind or dropout, no spawn jitter: the rules alone."""
    params = ENV.default_params()
    tp = params.task
    values = {k: jnp.asarray(v, getattr(tp, k).dtype) for k, v in task.items()}
    return replace(params, task=replace(tp, spawn_jitter=jnp.float32(0.0), **values))


def placed(params, blue, red, **env):
    """A world with only len(blue) blue and len(red) red drones taking part, at rest at the
    given points (N, E, D)."""
    params = replace(params, team_mask=jnp.arange(N) < len(blue), adversary_mask=jnp.arange(N) < len(red), **env)
    state = RESET(jax.random.PRNGKey(0), params)
    pos = state.sim.pos.at[: len(blue)].set(jnp.asarray(blue, jnp.float32)).at[N : N + len(red)].set(jnp.asarray(red, jnp.float32))
    return replace(state, sim=replace(state.sim, pos=pos))


def hover(state, ticks, red=None):
    """``ticks`` ticks with blue holding still and red flying ``red(state)`` (still by default)."""
    out = []
    for _ in range(ticks):
        state = STEP(state, ZERO, ZERO if red is None else red(state))
        out.append(state)
    return out


def signal(states, name):
    return np.stack([np.asarray(s.signals[name]) for s in states])


TWO_ON_ONE = dict(blue=[(-150.0, -6.0, -20.0), (-150.0, 6.0, -22.0)], red=[(-150.0, 0.0, -24.0)])


def test_two_on_one_captures_after_capture_ticks_and_wins():
    states = hover(placed(rules(), **TWO_ON_ONE), 20)
    captured = [bool(s.task.captured[N]) for s in states]
    assert captured == [False] * 19 + [True]
    np.testing.assert_allclose(np.asarray(states[9].signals["capture_progress"][:2]), 0.5)
    last = states[-1]
    np.testing.assert_array_equal(np.asarray(last.signals["capture"][:2]), [1.0, 1.0])
    assert float(last.signals["alive_red"]) == 0.0 and float(last.signals["alive_blue"]) == 2.0
    assert np.all(signal(states, "captured") == 0.0)
    # Every red drone in play is out: a blue win.
    assert bool(last.done) and bool(last.success) and int(last.task.captures[0]) == 1


def test_equal_numbers_capture_nobody_and_the_quorum_counts():
    one_on_one = placed(rules(), blue=[(-150.0, 0.0, -20.0)], red=[(-150.0, 8.0, -22.0)])
    knot = placed(rules(), blue=[(-150.0, -4.0, -20.0), (-150.0, 4.0, -22.0)], red=[(-146.0, 0.0, -24.0), (-154.0, 0.0, -26.0)])
    high_quorum = placed(rules(capture_quorum=3), **TWO_ON_ONE)
    for state in (one_on_one, knot, high_quorum):
        final = hover(state, 40)[-1]
        assert not bool(jnp.any(final.task.captured)) and not bool(final.done)
        assert int(jnp.max(final.task.held)) == 0


def test_three_on_two_captures_both_and_loses_none():
    blue = [(-150.0, -5.0, -20.0), (-150.0, 5.0, -22.0), (-145.0, 0.0, -28.0)]
    red = [(-155.0, 0.0, -24.0), (-152.0, 8.0, -26.0)]
    final = hover(placed(rules(), blue, red), 20)[-1]
    assert bool(jnp.all(final.task.captured[N : N + 2])) and not bool(jnp.any(final.task.captured[:3]))
    assert bool(final.success)


def test_a_captured_drone_is_out_of_play_and_lands():
    red = TWO_ON_ONE["red"] + [(-150.0, 300.0, -26.0)]  # a second red drone, far away, keeps it going
    states = hover(placed(rules(), TWO_ON_ONE["blue"], red), 21, red=ENV.task.adversary_policy)
    after = states[-1]
    assert bool(after.task.captured[N]) and not bool(after.done)
    assert float(after.signals["alive_red"]) == 1.0
    # It no longer detects anything; blue still sees it coming down, marked captured (progress 1).
    assert np.all(np.asarray(after.opponent_obs[0, 120:200]) == 0.0)
    slot = np.asarray(after.obs.agents_view[0, 120:130])
    assert slot[9] == 1.0 and slot[8] == 1.0
    assert float(after.opponent_obs[0, obs.OBS_MISSION + 7]) == 1.0  # its own captured flag
    # Red's scripted policy lands it at out_alt; landed, it drops off the sensors.
    landed = hover(after, 200, red=ENV.task.adversary_policy)[-1]
    assert abs(float(-landed.sim.pos[N, 2]) - float(STAGE.task.out_alt)) < 0.5
    assert not bool(landed.sim.crashed[N])
    assert np.all(np.asarray(landed.obs.agents_view[:2, 120:200]) == 0.0)


def test_capturing_an_unidentified_drone_is_an_roe_violation():
    roe = rules(require_identification=True, identify_ticks=60)
    states = hover(placed(roe, **TWO_ON_ONE), 20)
    last = states[-1]
    np.testing.assert_array_equal(np.asarray(last.signals["roe_violation"][:2]), [1.0, 1.0])
    assert bool(last.done) and not bool(last.success) and bool(last.task.lost)
    # The adversary slot said so: not identified until then.
    assert float(states[-2].obs.agents_view[0, 127]) == 0.0


def test_a_capture_after_identification_is_lawful():
    roe = rules(require_identification=True, identify_ticks=10)
    states = hover(placed(roe, **TWO_ON_ONE), 20)
    identified = signal(states, "identified")[:, :2]
    assert identified.sum() == 2.0 and np.all(identified[9] == 1.0)  # both trackers, on tick 10
    assert float(states[10].obs.agents_view[0, 127]) == 1.0
    last = states[-1]
    assert np.all(signal(states, "roe_violation") == 0.0)
    assert bool(last.done) and bool(last.success)


def test_red_roe_violation_is_a_forfeit():
    roe = rules(require_identification=True, identify_ticks=60)
    # (a second blue drone far away keeps blue in play)
    state = placed(roe, blue=[(-150.0, 0.0, -24.0), (-150.0, 300.0, -26.0)], red=[(-150.0, -6.0, -20.0), (-150.0, 6.0, -22.0)])
    last = hover(state, 20)[-1]
    assert float(last.signals["captured"][0]) == 1.0
    assert bool(last.done) and bool(last.success) and bool(last.task.won)


def test_holding_the_hill_wins_and_losing_it_loses():
    params = rules(hold_ticks=10)
    far_red = [(FAR, FAR, -30.0)]
    blue_holds = hover(placed(params, blue=[(0.0, 0.0, -20.0)], red=far_red), 10)
    assert [bool(s.done) for s in blue_holds] == [False] * 9 + [True] and bool(blue_holds[-1].success)
    assert float(blue_holds[0].signals["hill"]) == 1.0
    red_holds = hover(placed(params, blue=[(-FAR, FAR, -20.0)], red=[(0.0, 0.0, -20.0)]), 10)
    assert bool(red_holds[-1].done) and not bool(red_holds[-1].success) and float(red_holds[0].signals["hill"]) == -1.0
    # One each: nobody holds it.
    even = hover(placed(params, blue=[(0.0, -5.0, -20.0)], red=[(0.0, 5.0, -22.0)]), 15)
    assert not bool(even[-1].done) and np.all(np.asarray(even[-1].task.hill_ticks) == 0)


def test_at_the_time_limit_a_capture_lead_wins_a_draw_does_not():
    blue = [(-150.0, -6.0, -20.0), (-150.0, 6.0, -22.0), (-150.0, 94.0, -28.0), (-150.0, 106.0, -30.0)]
    red = [(-150.0, 0.0, -24.0), (-150.0, 100.0, -26.0), (-150.0, 500.0, -32.0)]
    for margin, wins in ((2, True), (3, False)):
        final = hover(placed(rules(win_margin=margin), blue, red, episode_ticks=jnp.int32(30)), 30)[-1]
        assert np.asarray(final.task.captures).tolist() == [2, 0]
        assert bool(final.truncated) and not bool(final.done) and bool(final.success) == wins


def test_a_blue_crash_in_play_loses():
    state = placed(rules(), blue=[(-150.0, 0.0, -20.0)], red=[(FAR, FAR, -30.0)])
    dive = jnp.zeros((N, 4)).at[0, 2].set(1.0)
    for _ in range(200):
        state = STEP(state, dive, ZERO)
        if bool(state.done):
            break
    assert bool(state.done) and not bool(state.success) and float(state.signals["crashed"][0]) == 1.0


def test_signals_keep_their_structure_between_reset_and_step():
    state = RESET(jax.random.PRNGKey(0), STAGE)
    nxt = STEP(state, ZERO, ZERO)
    from defoneos_mava.envs.contest import Contest

    assert set(state.signals) == set(nxt.signals) >= set(Contest.signals) == {
        "capture", "captured", "capture_progress", "identified", "roe_violation", "decoying", "crashed", "alive_blue", "alive_red", "hill"
    }
    for k in state.signals:
        assert state.signals[k].shape == nxt.signals[k].shape and state.signals[k].dtype == nxt.signals[k].dtype, k
    assert nxt.signals["capture"].shape == (N,) and nxt.signals["alive_red"].shape == ()
    assert state.obs.agents_view.shape == (N, 200) and state.opponent_obs.shape == (N, 200)
    assert state.obs.global_state.shape == (ENV.global_size,)


def test_detection_range_and_noise():
    state = placed(rules(detect_noise=0.05), blue=[(-150.0, 0.0, -20.0)], red=[(-150.0, 100.0, -20.0), (-150.0, -400.0, -20.0)])
    views = [np.asarray(s.obs.agents_view[0, 120:200]).reshape(8, 10) for s in hover(state, 3)]
    for v in views:
        assert v[0, 9] == 1.0 and np.all(v[1:] == 0.0)  # the one beyond detect_range is not seen
        assert abs(v[0, 1] * obs.POS_SCALE - 100.0) < 25.0
    east = [v[0, 1] for v in views]
    assert len(set(east)) == len(east)  # drawn afresh each tick
    exact = np.asarray(hover(placed(rules(), blue=[(-150.0, 0.0, -20.0)], red=[(-150.0, 100.0, -20.0)]), 1)[0].obs.agents_view[0, 120:123])
    np.testing.assert_allclose(exact * obs.POS_SCALE, [0.0, 100.0, 0.0], atol=0.1)


def test_red_flies_the_actions_it_is_given():
    state = RESET(jax.random.PRNGKey(3), STAGE)
    start = np.asarray(state.sim.pos[N:])
    still = hover(state, 40)[-1]
    assert np.max(np.abs(np.asarray(still.sim.pos[N:]) - start)) < 2.0  # (in wind and gusts)
    north = jnp.zeros((N, 4)).at[:, 0].set(0.4)  # 6 m/s north
    moved = hover(state, 40, red=lambda s: north)[-1]
    assert np.all(np.asarray(moved.sim.pos[N:, 0]) - start[:, 0] > 5.0)
    # Without actions red flies the scripted adversary policy.
    blue = ENV.task.scripted_policy(state)
    default = ENV.step(state, blue)
    scripted = ENV.step(state, blue, ENV.task.adversary_policy(state))
    np.testing.assert_array_equal(np.asarray(default.sim.pos), np.asarray(scripted.sim.pos))


def test_the_blue_pilot_flies_red_on_its_view_inside_jit():
    @jax.jit
    def both_pilots(state):
        def body(s, _):
            red = C.coordinated_pilot(s.opponent_obs, s.params.task)
            return ENV.step(s, ENV.task.scripted_policy(s), red), red

        return jax.lax.scan(body, state, None, length=20)

    final, red = both_pilots(RESET(jax.random.PRNGKey(4), STAGE))
    assert red.shape == (20, N, 4) and bool(jnp.all(jnp.isfinite(red)))
    assert bool(jnp.all(jnp.isfinite(final.opponent_obs)))
    # The scripted pilots turn with their input: flying red directly or through the mirror agrees.
    view, tp = final.opponent_obs, final.params.task
    np.testing.assert_allclose(
        np.asarray(C.coordinated_pilot(view, tp)), np.asarray(C.mirror_actions(C.coordinated_pilot(C.mirror_view(view), tp))), atol=1e-5
    )


def test_red_view_of_the_mirrored_world_is_blue_view():
    params = rules()
    state = RESET(jax.random.PRNGKey(0), params)
    rng = np.random.default_rng(0)
    blue = np.asarray(state.sim.pos[:N]).copy()
    blue[:, 0] = -50.0 + rng.uniform(-8.0, 8.0, N)  # in detection range of each other
    blue[:, 1] += rng.uniform(-3.0, 3.0, N)
    red = blue * np.array([-1.0, -1.0, 1.0])  # red drone k at the half turn of blue drone k
    state = replace(state, sim=replace(state.sim, pos=jnp.asarray(np.concatenate([blue, red]), jnp.float32)))
    tp = params.task
    for t in range(40):
        blue_act = C.coordinated_pilot(state.obs.agents_view, tp)
        red_act = C.mirror_actions(C.coordinated_pilot(C.mirror_view(state.opponent_obs), tp))
        state = STEP(state, blue_act, red_act)
        view, mirrored = np.asarray(state.obs.agents_view), np.asarray(C.mirror_view(state.opponent_obs))
        assert np.all(view[:, 129::10] == 1.0)  # every adversary slot is filled: all of it is compared
        np.testing.assert_allclose(mirrored, view, atol=1e-4, err_msg=f"tick {t}")
    np.testing.assert_allclose(np.asarray(state.sim.pos[N:]), np.asarray(state.sim.pos[:N]) * np.array([-1.0, -1.0, 1.0]), atol=1e-3)


def test_mirror_view_is_the_half_turn():
    view = jax.random.normal(jax.random.PRNGKey(0), (3, 200))
    twice = C.mirror_view(C.mirror_view(view))
    # Twice is a full turn: everything back, the quaternion negated (the same attitude).
    np.testing.assert_allclose(np.asarray(twice[:, 13:17]), -np.asarray(view[:, 13:17]), atol=1e-6)
    keep = np.ones(200, bool)
    keep[3] = keep[13:17] = False
    np.testing.assert_allclose(np.asarray(twice)[:, keep], np.asarray(view)[:, keep], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(C.mirror_view(jnp.zeros((2, 200)))), 0.0)
    np.testing.assert_array_equal(np.asarray(C.mirror_actions(jnp.array([[0.1, 0.2, 0.3, 0.4]]))), np.float32([[-0.1, -0.2, 0.3, 0.4]]))


def test_mission_slots_and_the_bvr_switch():
    state = RESET(jax.random.PRNGKey(0), rules())
    m = np.asarray(state.obs.agents_view[:, obs.OBS_MISSION : obs.OBS_MISSION + 10])
    pos = np.asarray(state.sim.pos[:N])
    np.testing.assert_allclose(m[:, 0:2] * obs.POS_SCALE, -pos[:, :2], atol=1e-3)  # the hill is the origin
    np.testing.assert_allclose(m[:, 2:4] * obs.POS_SCALE, pos[:, :2].mean(0) - pos[:, :2], atol=1e-3)
    np.testing.assert_allclose(m[:, 6], 0.0, atol=1e-4)  # every drone starts on its layer
    assert np.all(m[:, 7] == 0.0) and np.all(m[:, 8] == 0.0)
    bvr, bvr_params = make("bvr-v0")
    tp, sp = bvr_params.task, STAGE.task
    assert bvr.n_agents == bvr.n_adversaries == 16 and bvr.task.layout == "obs_v2"
    assert bool(tp.require_identification) and not bool(sp.require_identification)
    assert float(tp.detect_range) > float(sp.detect_range) and float(tp.detect_noise) > 0.0
    assert int(tp.identify_ticks) > int(tp.capture_ticks) and float(tp.ident_range) > float(tp.capture_radius)
