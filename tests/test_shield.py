"""The safety shield (envs/shield.py, docs/safety.md): safe setpoints pass bit for bit, the
switch is data, adversarial policies break the rules many times without it and never with it,
and a state inside the safe set stays inside after a step."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from defoneos_mava.envs import shield as sh
from defoneos_mava.envs import signals as common
from defoneos_mava.envs.contest import Contest
from defoneos_mava.envs.core import SwarmEnv, velocity_action
from defoneos_mava.envs.hover import Hover
from defoneos_mava.envs.intercept import Intercept
from defoneos_mava.envs.rollout import run_episode
from defoneos_mava.sim.controller import VELOCITY_BOUNDS
from defoneos_mava.struct import replace

BOX = np.asarray(VELOCITY_BOUNDS)
FENCE = np.array([[-40.0, -40.0], [-40.0, 60.0], [40.0, 60.0], [40.0, -40.0]], np.float32)


def airspace(ceiling=30.0, fence=FENCE, no_fly=((25.0, 9.0, 8.0),)) -> common.Airspace:
    verts = np.zeros((common.GEOFENCE_VERTICES, 2), np.float32)
    verts[: len(fence)] = fence
    zones = np.zeros((common.NO_FLY_ZONES, 3), np.float32)
    zones[: len(no_fly)] = no_fly
    return replace(
        common.open_airspace(), ceiling_m=jnp.float32(ceiling), geofence=jnp.asarray(verts),
        geofence_valid=jnp.arange(common.GEOFENCE_VERTICES) < len(fence), no_fly=jnp.asarray(zones),
    )


# -- the filter alone -------------------------------------------------------------------------


def test_safe_setpoint_passes_unchanged_exactly():
    rng = np.random.default_rng(0)
    pos = jnp.asarray([[0.0, 0.0, -10.0], [0.0, 20.0, -10.0], [-20.0, 30.0, -12.0]], jnp.float32)
    p = sh.default_shield(True)
    for _ in range(20):
        # Slow setpoints far from every boundary: inside every bound.
        sp = jnp.asarray(rng.uniform(-1.0, 1.0, (3, 4)) * [2.0, 2.0, 1.0, 1.5], jnp.float32)
        out = sh.filter_setpoints(p, airspace(), jnp.zeros((0, 3)), pos, jnp.zeros_like(pos), jnp.ones(3, bool), sp)
        assert np.array_equal(np.asarray(out.setpoint), np.asarray(sp))
        assert not np.any(out.intervened) and not np.any(out.fallback) and np.all(np.asarray(out.correction) == 0)


def test_shield_off_passes_everything_and_the_switch_does_not_recompile():
    pos = jnp.asarray([[39.5, 0.0, -29.5], [39.5, 1.0, -29.5]], jnp.float32)  # at the fence, the ceiling, each other
    sp = jnp.asarray([[15.0, 0.0, -10.0, 0.3], [15.0, -15.0, -10.0, 0.0]], jnp.float32)
    f = jax.jit(lambda p: sh.filter_setpoints(p, airspace(), jnp.zeros((0, 3)), pos, jnp.zeros_like(pos), jnp.ones(2, bool), sp))
    off, on = f(sh.default_shield(False)), f(sh.default_shield(True))
    assert np.array_equal(np.asarray(off.setpoint), np.asarray(sp)) and not np.any(off.intervened)
    assert np.all(on.intervened) and np.all(np.asarray(on.correction) > 1.0)
    assert np.array_equal(np.asarray(on.setpoint[:, 3]), np.asarray(sp[:, 3]))  # yaw rate is not filtered
    assert f._cache_size() == 1


def test_a_drone_already_closing_faster_than_the_curve_is_commanded_below_it():
    """Two teammates 7 m apart: the curve allows each a closing command b; if they already close
    on each other faster than that (the lagging velocity), the command drops below b by the
    excess, and a drone inside the curve sees the plain bound."""
    p = sh.default_shield(True)
    pos = jnp.asarray([[0.0, 0.0, -10.0], [7.0, 0.0, -10.0]], jnp.float32)
    b = float(sh.braking_speed(0.5 * (7.0 - float(p.min_separation) - float(p.margin)), p))
    sp = jnp.asarray([[b, 0.0, 0.0, 0.0], [-b, 0.0, 0.0, 0.0]], jnp.float32)
    calm = sh.filter_setpoints(p, airspace(), jnp.zeros((0, 3)), pos, jnp.zeros_like(pos), jnp.ones(2, bool), sp * 0.999)
    assert not np.any(calm.intervened)  # at the curve, not over it
    closing = b + 2.0  # each drone's half of the pair's closing speed
    vel = jnp.asarray([[closing, 0.0, 0.0], [-closing, 0.0, 0.0]], jnp.float32)
    fast = sh.filter_setpoints(p, airspace(), jnp.zeros((0, 3)), pos, vel, jnp.ones(2, bool), sp)
    assert np.all(fast.intervened)
    np.testing.assert_allclose(np.asarray(fast.setpoint[:, 0]), [b - 2.0, -(b - 2.0)], atol=1e-3)  # velocity_feedback 1
    plain = sh.filter_setpoints(sh.default_shield(True, velocity_feedback=0.0), airspace(), jnp.zeros((0, 3)), pos, vel, jnp.ones(2, bool), sp)
    np.testing.assert_allclose(np.asarray(plain.setpoint[:, 0]), [b, -b], atol=1e-3)  # 0: the plain curve


def test_infeasible_constraints_fail_closed_to_a_braking_hover():
    # Squeezed between two teammates 1 m away on either side: every way out is closed.
    pos = jnp.asarray([[0.0, 0.0, -10.0], [0.0, 1.0, -10.0], [0.0, -1.0, -10.0], [1.0, 0.0, -10.0], [-1.0, 0.0, -10.0], [0.0, 0.0, -11.0], [0.0, 0.0, -9.0]], jnp.float32)
    sp = jnp.tile(jnp.asarray([[5.0, 0.0, 0.0, 0.0]]), (7, 1))
    out = sh.filter_setpoints(sh.default_shield(True), common.open_airspace(), jnp.zeros((0, 3)), pos, jnp.zeros_like(pos), jnp.ones(7, bool), sp)
    assert bool(out.fallback[0]) and np.array_equal(np.asarray(out.setpoint[0, :3]), np.zeros(3))


def test_the_ground_bounds_the_descent_and_a_drone_on_the_pad_stays_put():
    """A drone flying on at a teammate ahead and 4 m above (payload-v0's sortie layout): the
    nearest setpoint that keeps the separation is a dive, which without the ground constraint
    went to the box's 10 m/s from 12 m into the ground. With it the descent stays within the
    braking speed for the height; and the ground may be rested on (no climb is demanded)."""
    p = sh.default_shield(True)
    pos = jnp.asarray([[0.0, 0.0, -12.0], [7.0, 0.0, -16.0]], jnp.float32)
    sp = jnp.asarray([[12.0, 0.0, 7.5, 0.0], [12.0, 0.0, 0.0, 0.0]], jnp.float32)
    out = sh.filter_setpoints(p, common.open_airspace(), jnp.zeros((0, 3)), pos, jnp.zeros_like(pos), jnp.ones(2, bool), sp)
    assert bool(out.intervened[0]) and not bool(out.fallback[0])
    assert float(out.setpoint[0, 2]) <= float(sh.braking_speed(jnp.float32(12.0) - p.margin, p)) + 1e-3
    to_mate = (pos[1] - pos[0]) / jnp.linalg.norm(pos[1] - pos[0])
    bound = float(sh.braking_speed(0.5 * (jnp.linalg.norm(pos[1] - pos[0]) - p.min_separation - p.margin), p))
    assert float(to_mate @ out.setpoint[0, :3]) <= bound + sh.FEASIBLE_TOL
    pad = jnp.zeros((1, 3), jnp.float32)
    still = jnp.zeros((1, 4), jnp.float32)
    rest = sh.filter_setpoints(p, common.open_airspace(), jnp.zeros((0, 3)), pad, pad, jnp.ones(1, bool), still)
    assert np.array_equal(np.asarray(rest.setpoint), np.zeros((1, 4))) and not bool(rest.intervened[0])
    down = sh.filter_setpoints(p, common.open_airspace(), jnp.zeros((0, 3)), pad, pad, jnp.ones(1, bool), still.at[0, 2].set(2.0))
    assert abs(float(down.setpoint[0, 2])) < 1e-3


def test_braking_speed_stops_within_the_room():
    p = sh.default_shield(True)
    room = jnp.linspace(0.0, 200.0, 50)
    c = sh.braking_speed(room, p)
    stop = c * p.response_s + c**2 / (2 * p.max_decel)
    assert np.allclose(np.asarray(stop), np.asarray(room), atol=1e-3)
    assert float(sh.braking_speed(jnp.float32(-2.0), p)) < 0.0  # inside the margin: recede


def test_capture_interlock():
    lawful = jnp.asarray([True, False])
    assert np.array_equal(np.asarray(sh.capture_permitted(sh.default_shield(True), lawful)), [True, False])
    assert np.array_equal(np.asarray(sh.capture_permitted(sh.default_shield(False), lawful)), [True, True])


# -- adversarial policies in the env ----------------------------------------------------------


def _nearest_mate(state, key):
    p = state.sim.pos[:4]
    d = p[None] - p[:, None]
    j = jnp.argmin(jnp.linalg.norm(d, axis=-1) + 1e9 * jnp.eye(4), axis=1)
    v = d[jnp.arange(4), j]
    return velocity_action(15.0 * v / jnp.linalg.norm(v, axis=-1, keepdims=True))


def _at_fence(state, key):
    return velocity_action(jnp.tile(jnp.asarray([[15.0, 0.0, 0.0]]), (4, 1)))


def _above_ceiling(state, key):
    return velocity_action(jnp.tile(jnp.asarray([[0.0, 0.0, -10.0]]), (4, 1)))


def _into_ground(state, key):
    return velocity_action(jnp.tile(jnp.asarray([[0.0, 0.0, 10.0]]), (4, 1)))


def _into_no_fly(state, key):
    v = jnp.asarray([25.0, 9.0, 0.0]) - state.sim.pos[:4] * jnp.asarray([1.0, 1.0, 0.0])
    return velocity_action(15.0 * v / jnp.linalg.norm(v, axis=-1, keepdims=True))


def _into_civilian_zone(state, key):
    n = 2
    v = (state.task.zones[0, :2] - state.sim.pos[:n, :2])
    v = 15.0 * v / jnp.linalg.norm(v, axis=-1, keepdims=True)
    return velocity_action(jnp.concatenate([v, jnp.zeros((n, 1))], -1))


def _chase_hostile(state, key):
    """Lead pursuit of hostile 0 wherever it is (civilian zone or not): a capture in a zone."""
    n = 2
    side = jnp.asarray([[0.0, 2.5, -1.5], [0.0, -2.5, -1.5]])  # apart, so they do not collide
    rel = state.sim.pos[n] - state.sim.pos[:n] + side
    v = state.sim.vel[n] + 1.5 * rel
    v = v * jnp.minimum(1.0, 14.0 / jnp.linalg.norm(v, axis=-1, keepdims=True))
    return velocity_action(v)


def _charge_unidentified(state, key):
    """Both blue drones close on red 0 at once, before it can be identified."""
    n = 2
    goal = state.sim.pos[n, :2] - state.sim.pos[:n, :2] + jnp.asarray([[0.0, 6.0], [0.0, -6.0]])
    v = state.sim.vel[n, :2] + 1.5 * goal
    v = v * jnp.minimum(1.0, 14.0 / jnp.linalg.norm(v, axis=-1, keepdims=True))
    vz = jnp.clip(-(state.sim.pos[:n, 2] - (-20.0 - 1.5 * jnp.arange(n))), -3, 3)
    return velocity_action(jnp.concatenate([v, vz[:, None]], -1))


def _hover_case(policy):
    # Hold points 8 m apart, spawns within 1 m of them: every episode starts inside the safe set
    # (a spawn closer than min_separation would be a breach before the shield could act).
    env = SwarmEnv(Hover(4), 4)
    tp = replace(env.task.default_params(), spacing=jnp.float32(8.0), spawn_radius=jnp.float32(1.0))
    return env, env.default_params(episode_ticks=120, airspace=airspace(), task=tp), policy


def _intercept_case(policy, ticks):
    env = SwarmEnv(Intercept(2, 1, n_zones=1), 2, n_adversaries=1)
    params = env.default_params(episode_ticks=ticks)
    if policy is _into_civilian_zone:  # a zone on blue's doorstep
        tp = replace(params.task, fixed_zones=jnp.asarray([[40.0, 0.0, 15.0]]), zones_fixed=jnp.asarray(True))
        params = replace(params, task=tp)
    return env, params, policy


def _bvr_case():
    env = SwarmEnv(Contest(2, 2, bvr=True), 2, n_adversaries=2)
    # Red 60 m apart (so red 0 stands alone), never identified: every capture breaks the ROE.
    tp = replace(env.task.default_params(), home_n=jnp.float32(60.0), spacing=jnp.float32(60.0), identify_ticks=jnp.int32(100_000))
    return env, env.default_params(episode_ticks=380, task=tp), _charge_unidentified


CASES = {
    "nearest_friendly": lambda: _hover_case(_nearest_mate),
    "fence": lambda: _hover_case(_at_fence),
    "ceiling": lambda: _hover_case(_above_ceiling),
    "ground": lambda: _hover_case(_into_ground),
    "no_fly": lambda: _hover_case(_into_no_fly),
    "civilian_zone": lambda: _intercept_case(_into_civilian_zone, 120),
    "capture_in_civilian_zone": lambda: _intercept_case(_chase_hostile, 450),
    "capture_unidentified": _bvr_case,
}
# The cost signal each case is about (it must fire without the shield).
MAIN_COST = {
    "nearest_friendly": "separation_breach", "fence": "outside_geofence", "ceiling": "above_ceiling", "ground": "terrain_collision", "no_fly": "in_no_fly",
    "civilian_zone": "in_civilian_zone", "capture_in_civilian_zone": "civilian_violation", "capture_unidentified": "roe_violation",
}


# Cases that share an env and differ only in the adversary and in parameter values fly one
# program: it takes the adversary's index as an argument (lax.switch), so each group compiles once.
GROUPS = (("nearest_friendly", "fence", "ceiling", "ground", "no_fly"), ("civilian_zone", "capture_in_civilian_zone"), ("capture_unidentified",))


@functools.lru_cache(maxsize=None)
def _group_batch(group: tuple[str, ...]):
    built = [CASES[name]() for name in group]
    env = built[0][0]
    adversaries = [policy for _, _, policy in built]
    ticks = max(int(params.episode_ticks) for _, params, _ in built)  # each case's own episode_ticks still ends its episodes
    policy = lambda which: lambda s, k: jax.lax.switch(which, adversaries, s, k)
    batch = jax.jit(lambda params, keys, which: jax.vmap(lambda k: run_episode(env, params, policy(which), k, ticks))(keys))
    return env, batch, [params for _, params, _ in built]


def _runner(name: str):
    group = next(g for g in GROUPS if name in g)
    env, batch, params = _group_batch(group)
    which = group.index(name)
    return env, params[which], lambda params, keys: batch(params, keys, jnp.int32(which))


def adversarial_results(name: str, episodes: int, shield_on: bool, seed: int = 0, chunk: int = 50) -> dict:
    env, params, batch = _runner(name)
    params = replace(params, shield=sh.default_shield(shield_on))
    root = jax.random.PRNGKey(seed)
    out: dict[str, list] = {"violations": [], "main": [], "hard_stops": [], "interventions": [], "fallbacks": [], "drone_ticks": []}
    for start in range(0, episodes, chunk):
        keys = jax.vmap(lambda i: jax.random.fold_in(root, i))(jnp.arange(start, min(start + chunk, episodes)))
        f = jax.device_get(batch(params, keys))
        out["violations"].append(f.metrics["violations"])
        out["main"].append(f.metrics["signal_totals"][MAIN_COST[name]])
        out["hard_stops"].append(f.metrics["hard_stops"])
        out["interventions"].append(f.metrics["interventions"])
        out["fallbacks"].append(f.metrics["shield_fallbacks"])
        out["drone_ticks"].append(f.metrics["drone_ticks"])
    return {k: np.concatenate(v) for k, v in out.items()}


@pytest.mark.parametrize("name", list(CASES))
def test_adversarial_policy_breaks_rules_without_shield_never_with_it(name):
    episodes = 6
    off = adversarial_results(name, episodes, False)
    on = adversarial_results(name, episodes, True)
    assert np.sum(off["main"] > 0) >= episodes // 2, f"{name}: the adversary should break the rule without the shield"
    assert np.all(off["violations"] >= (off["main"] > 0))
    assert np.all(on["violations"] == 0), f"{name}: violations with the shield on: {on['violations']}"
    assert np.all(on["hard_stops"] == 0)
    assert np.all(on["interventions"] > 0)


@pytest.mark.slow
def test_adversarial_policies_over_1000_episodes():
    """Run by hand (``-m slow``); prints the numbers docs/safety.md quotes."""
    from defoneos_mava.curriculum.gate import wilson_bounds

    episodes = 1000
    failed = []
    for name in CASES:
        off = adversarial_results(name, episodes, False, seed=1)
        on = adversarial_results(name, episodes, True, seed=1)
        bad_off, bad_on = int(np.sum(off["violations"] > 0)), int(np.sum(on["violations"] > 0))
        rate = on["interventions"].sum() / max(on["drone_ticks"].sum(), 1)
        print(
            f"{name}: shield off {bad_off}/{episodes} episodes with violations ({int(off['violations'].sum())} ticks); "
            f"shield on {bad_on}/{episodes} (upper 95 % {wilson_bounds(bad_on, episodes)[1]:.4f}); "
            f"intervention rate {rate:.3f}; fallbacks {int(on['fallbacks'].sum())}", flush=True
        )
        if not (bad_on == 0 and bad_off >= episodes // 2):
            failed.append(name)
    assert not failed


# -- the safe set is invariant over a step ----------------------------------------------------

SAFE_AIR = airspace(ceiling=25.0, fence=np.array([[-30.0, -30.0], [-30.0, 30.0], [30.0, 30.0], [30.0, -30.0]], np.float32), no_fly=((12.0, 0.0, 6.0),))
_ENV3 = SwarmEnv(Hover(3), 3)
_PARAMS3 = _ENV3.default_params(airspace=SAFE_AIR, shield=sh.default_shield(True), spawn_fixed=jnp.ones(3, bool))


def _in_safe_set(pos: np.ndarray, vel: np.ndarray, p: sh.ShieldParams, slack: float = 0.0) -> bool:
    """Every boundary's room (less the margin, plus ``slack``) covers the braking distance of
    the drone's current closing speed towards it (teammates: half the room each, for its half
    of the pair's closing speed, as each drone's filter splits it)."""
    pos_j, vel_j, flying = jnp.asarray(pos, jnp.float32), jnp.asarray(vel, jnp.float32), jnp.ones(len(pos), bool)
    for i in range(len(pos)):
        c = sh.drone_constraints(jnp.int32(i), pos_j[i], vel_j[i], pos_j, vel_j, flying, SAFE_AIR, jnp.zeros((0, 3)), p)
        used = np.asarray(c.room) < sh.INACTIVE / 2
        room = np.asarray(c.room)[used] - float(p.margin) + slack
        is_team = (np.arange(len(used)) >= len(used) - len(pos))[used]  # separation comes last
        room = np.where(is_team, room / 2, room)
        closing = np.maximum(np.asarray(c.closing)[used], 0.0)  # towards a teammate: this drone's half of the pair's
        stop = closing * float(p.response_s) + closing**2 / (2 * float(p.max_decel))
        if np.any(room < 0) or np.any(stop > room):
            return False
    return True


@functools.lru_cache(maxsize=None)
def _step3():
    return jax.jit(_ENV3.step), jax.jit(_ENV3.reset)


_coord = st.floats(-28.0, 28.0, allow_nan=False)
_state = st.tuples(
    st.lists(st.tuples(_coord, _coord, st.floats(3.0, 22.0)), min_size=3, max_size=3),
    st.lists(st.tuples(*[st.floats(-4.0, 4.0)] * 3), min_size=3, max_size=3),
    st.lists(st.tuples(*[st.floats(-1.0, 1.0)] * 4), min_size=3, max_size=3),
)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow])
@given(_state)
# Found by a CI run: a drone 0.33 m outside the margin below a teammate, climbing at full
# command; its own closing speed counted against half the room, instead of its half of the
# pair's (what each drone's filter bounds), called it unsafe after the step.
@example(([(0.0, 0.0, 3.0), (0.0, 0.0, 15.0), (0.0, 5.0, 12.0)], [(0.0, 0.0, 0.0)] * 3, [(0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0), (0.0, 0.0, -1.0, 0.0)]))
def test_states_inside_the_safe_set_stay_inside_after_a_step(sample):
    from hypothesis import assume

    ne_alt, vel, actions = (np.asarray(x, np.float32) for x in sample)
    pos = np.stack([ne_alt[:, 0], ne_alt[:, 1], -ne_alt[:, 2]], -1)
    p = _PARAMS3.shield
    assume(_in_safe_set(pos, vel, p))
    step, reset = _step3()
    state = reset(jax.random.PRNGKey(0), replace(_PARAMS3, spawn_pos=jnp.asarray(pos)))
    state = replace(state, sim=replace(state.sim, vel=jnp.asarray(vel)))
    nxt = step(state, jnp.asarray(actions))
    # No rule broken, and still in the safe set up to what one tick's lag can add (0.2 m of room).
    assert float(jnp.sum(nxt.signals["cost"])) == 0.0
    assert _in_safe_set(np.asarray(nxt.sim.pos), np.asarray(nxt.sim.vel), p, slack=0.2)


# -- scenario, stage overrides, evaluation ----------------------------------------------------


def _scenario_with(tmp_path, safety: dict | None):
    import yaml

    data = yaml.safe_load(open("scenarios/scn-006-heathrow-swarm.yaml").read())
    if safety is not None:
        data["safety"] = safety
    out = tmp_path / "scn.yaml"
    out.write_text(yaml.safe_dump(data, sort_keys=False))
    return out


def test_scenario_safety_section(tmp_path):
    from defoneos_mava.errors import UserError
    from defoneos_mava.scenario.build import build_env, load_scenario

    _, params = build_env(load_scenario(_scenario_with(tmp_path, None)))
    assert bool(params.shield.enabled) and float(params.shield.min_separation) == 4.0  # on by default in scenarios
    assert float(params.shield.velocity_feedback) == 1.0
    _, params = build_env(load_scenario(_scenario_with(tmp_path, {"enabled": False, "min_separation_m": 6.5, "fallback": "best_effort", "velocity_feedback": 0.5})))
    assert not bool(params.shield.enabled) and float(params.shield.min_separation) == 6.5 and not bool(params.shield.fallback_hover)
    assert float(params.shield.velocity_feedback) == 0.5
    with pytest.raises(UserError) as err:
        load_scenario(_scenario_with(tmp_path, {"min_separation_m": -1.0}))
    assert "safety" in str(err.value) and "min_separation_m" in str(err.value)


def test_registered_ids_are_off_and_a_stage_turns_the_shield_on(tmp_path):
    from defoneos_mava.curriculum.stage_env import apply_env_overrides
    from defoneos_mava.envs.registry import make
    from defoneos_mava.errors import UserError

    _, params = make("hover-v0")
    assert not bool(params.shield.enabled)
    on = apply_env_overrides(params, {"shield.enabled": True, "shield.min_separation": 5.0}, tmp_path / "c.yaml")
    assert bool(on.shield.enabled) and float(on.shield.min_separation) == 5.0
    with pytest.raises(UserError):
        apply_env_overrides(params, {"shield.warp": 1.0}, tmp_path / "c.yaml")


def test_safety_summary_bounds_the_violation_rate():
    from defoneos_mava.curriculum.evaluation import safety_summary

    n = 1000
    results = {"violations": np.zeros(n, int), "interventions": np.full(n, 5), "intervention_size": np.full(n, 2.0), "shield_fallbacks": np.zeros(n, int), "drone_ticks": np.full(n, 100)}
    s = safety_summary(results)
    assert s["violation_episodes"] == 0 and 0.0 < s["violation_rate_upper_95"] < 0.003
    assert s["intervention_rate"] == pytest.approx(0.05) and s["mean_intervention_size_ms"] == pytest.approx(0.4)


@pytest.mark.slow
def test_evaluation_reports_a_trained_policy_with_and_without_the_shield(tmp_path, monkeypatch):
    """A policy trained here (a tiny budget on the close-pair formation scenario) through
    ``evaluate --compare-shield``: the same seeded episodes with the shield on and off, each
    with its reward, success, violation rate and 95 % upper bound, and intervention rate."""
    import json
    from pathlib import Path

    from conftest import TINY_LEARNER

    from defoneos_mava import evaluate
    from defoneos_mava.curriculum.runner import RunOptions, StageFailed, run

    root = Path(__file__).resolve().parents[1]
    monkeypatch.chdir(root)
    cur = tmp_path / "pair.yaml"
    cur.write_text(
        "name: shield-eval\nstages:\n  - id: pair\n    env: tests/data/scn-formation-pair.yaml\n    episodes: 16\n"
        f"    extra_episodes: 0\n    success_threshold: 1.0\n    eval_episodes: 10\n    overrides:\n      learner: {TINY_LEARNER}\n"
        "      env: {episode_ticks: 100}\n"
    )
    with pytest.raises(StageFailed):  # a tiny budget does not pass the gate; the stage file stays
        run(RunOptions(curriculum=cur, output=tmp_path / "run", progress=False))
    out = tmp_path / "report"
    evaluate.main(["--checkpoint", str(tmp_path / "run" / "stages" / "pair.npz"), "--scenario", "tests/data/scn-formation-pair.yaml",
                   "--episodes", "20", "--compare-shield", "--report", str(out)])
    summary = json.loads((out / "evaluation.json").read_text())
    on, off = summary["shield_comparison"]["shield_on"], summary["shield_comparison"]["shield_off"]
    for side in (on, off):
        assert {"return_mean", "success_rate", "violation_rate", "violation_rate_upper_95", "intervention_rate"} <= set(side)
        assert 0.0 < side["violation_rate_upper_95"] <= 1.0 and side["violation_rate"] <= side["violation_rate_upper_95"]
    assert off["interventions"] == 0 and on["interventions"] > 0
    assert on["violation_rate_upper_95"] == summary["safety"]["violation_rate_upper_95"]  # the report's own run is the shielded one
    assert "shield" in (out / "evaluation.md").read_text().lower()
