"""The reward registry: loading, the safe expression compiler, bad registry files, adding a
term with no code change, and re-weighting without a recompile."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from defoneos_mava.envs import reward_binding
from defoneos_mava.envs.core import TICK_S, SwarmEnv
from defoneos_mava.envs.hover import Hover
from defoneos_mava.envs.registry import REGISTRY
from defoneos_mava.envs.signals import COMMON_SIGNALS
from defoneos_mava.errors import UserError
from defoneos_mava.rewards.expr import ExpressionError, compile_expression
from defoneos_mava.rewards.registry import BROCHURE_CATEGORIES, BUILTIN_SIGNALS
from defoneos_mava.struct import replace

ROOT = Path(__file__).resolve().parents[1]
REWARDS = ROOT / "rewards"


@pytest.fixture(scope="module")
def default():
    return reward_binding.load(REWARDS / "registry.yaml")


# -- 1. the default registry ---------------------------------------------------------------


def test_default_registry_has_34_brochure_terms(default):
    registry, _ = default
    brochure = [t for t in registry.terms if t.category != "shaping"]
    assert len(brochure) == 34
    assert {t.category for t in brochure} == set(BROCHURE_CATEGORIES)
    assert set(registry.expressions) == set(registry.names)  # every term compiled
    assert len(set(registry.names)) == len(registry.names)


def test_every_family_gets_a_program(default):
    registry, custom = default
    for cls in reward_binding.family_classes():
        program = reward_binding.compile_program(registry, cls.name, reward_binding.family_signals(cls), custom)
        assert program.names, cls.name
        assert len(program.default_weights) == len(program.names)
        assert "operator" not in program.applies
        for name in registry.profiles.get(cls.name, {}):
            assert name in program.names


@pytest.mark.parametrize("env_id", sorted(REGISTRY))
def test_declared_signals_match_emitted(env_id):
    """Trace (no compile) one reset and one step: the signals the env carries are exactly the
    family's declared ones, the common ones and the custom ones."""
    env, params = REGISTRY[env_id]()

    def one(key):
        state = env.reset(key, params)
        return state, env.step(state, jnp.zeros((env.n_agents, 4)))

    reset, stepped = jax.eval_shape(one, jax.random.PRNGKey(0))
    expected = set(type(env.task).signals) | set(COMMON_SIGNALS) | {c.name for c in env.reward_program.custom}
    assert set(stepped.signals) == expected, env_id
    assert set(reset.signals) == expected, env_id
    assert not set(stepped.signals) & set(BUILTIN_SIGNALS)


# -- 2. the expression compiler ------------------------------------------------------------

SIGNALS = {"distance", "capture", "speed"}


@pytest.mark.parametrize(
    ("source", "words"),
    [
        ("distance.real", "Attribute"),
        ("distance[0]", "Subscript"),
        ("__import__('os')", "__import__"),
        ("eval('1')", "eval"),
        ("(lambda: 1)()", "allowed"),
        ("lambda x: x", "Lambda"),
        ("'hello'", "only numbers"),
        ("True", "only numbers"),
        ("altitude * 2", "unknown signal 'altitude'"),
        ("min(distance)", "takes 2"),
        ("abs(x=distance)", "keyword"),
        ("distance +", "not a valid expression"),
        ("", "non-empty"),
        ("distance is capture", "not allowed"),
        ("[distance]", "List"),
    ],
)
def test_expression_rejected(source, words):
    with pytest.raises(ExpressionError) as err:
        compile_expression(source, SIGNALS)
    assert words in str(err.value)


def test_expression_error_has_column():
    with pytest.raises(ExpressionError) as err:
        compile_expression("1 + distance.real", SIGNALS)
    assert err.value.column == 5


@pytest.mark.parametrize(
    ("source", "expected"),
    [
        ("distance * 2 - 1", [1.0, 3.0, -1.0]),
        ("-distance / 2 + capture ** 2", [-0.5, 0.0, 1.0]),
        ("distance > 1", [0.0, 1.0, 0.0]),
        ("0 <= distance <= 1", [1.0, 0.0, 1.0]),
        ("distance == 1 or capture", [1.0, 1.0, 1.0]),
        ("distance >= 1 and not capture", [1.0, 0.0, 0.0]),
        ("min(distance, 1.5)", [1.0, 1.5, 0.0]),
        ("max(distance, speed)", [1.0, 2.0, 3.0]),
        ("clip(speed, -1, 2)", [-1.0, 0.5, 2.0]),
        ("where(capture, speed, distance)", [1.0, 0.5, 3.0]),
        ("abs(speed)", [2.0, 0.5, 3.0]),
        ("sqrt(distance * 2)", [np.sqrt(2), 2.0, 0.0]),
        ("sqrt(speed)", [0.0, np.sqrt(0.5), np.sqrt(3)]),  # negative clamps to 0
        ("3", [3.0, 3.0, 3.0]),
    ],
)
def test_expression_values(source, expected):
    signals = {"distance": jnp.array([1.0, 2.0, 0.0]), "capture": jnp.array([0.0, 1.0, 1.0]), "speed": jnp.array([-2.0, 0.5, 3.0])}
    e = compile_expression(source, SIGNALS)
    value = np.broadcast_to(np.asarray(e(signals)), (3,))
    np.testing.assert_allclose(value, expected, rtol=1e-6)
    assert e.signals <= SIGNALS


def test_expression_records_signals_used():
    assert compile_expression("capture * (max(distance, 1))", SIGNALS).signals == {"capture", "distance"}


# -- 3. bad registry files -----------------------------------------------------------------


def _copy(tmp_path: Path) -> Path:
    out = tmp_path / "rewards"
    shutil.copytree(REWARDS, out)
    return out / "registry.yaml"


FIRST_TERM = "  - name: intercept_rogue\n    category: mission_outcome\n    expression: capture\n    when: event\n    weight: 100\n"


@pytest.mark.parametrize(
    ("old", "new", "field", "words"),
    [
        (FIRST_TERM, FIRST_TERM + "    colour: red\n", "terms.0.colour", "xtra"),
        ("    weight: 100\n", "    weight: heavy\n", "terms.0.weight", "number"),
        ("    expression: capture\n    when: event\n    weight: 100\n", "    expression: capture * warp_factor\n    when: event\n    weight: 100\n", "terms.0.expression", "unknown signal 'warp_factor'"),
        ("  - name: time_bonus\n", "  - name: intercept_rogue\n", "terms.1.name", "appears twice"),
        ("hover: {hover_hold: 20, crash: -10}", "hover: {hover_hold: 20, crash: -10, no_such_term: 1}", "profiles.hover.no_such_term", "unknown term"),
        ("hover: {hover_hold: 20, crash: -10}", "hover: {hover_hold: 20, crash: -10, bft_council_override_violated: 1}", "profiles.hover.bft_council_override_violated", "operator-only"),
    ],
    ids=["unknown-key", "weight-type", "unknown-signal", "duplicate-name", "profile-unknown-term", "profile-operator-term"],
)
def test_bad_registry(tmp_path, old, new, field, words):
    path = _copy(tmp_path)
    text = path.read_text()
    assert text.count(old) == 1
    path.write_text(text.replace(old, new))
    with pytest.raises(UserError) as err:
        reward_binding.load(path)
    e = err.value
    assert e.file == str(path) and e.line is not None and e.field.startswith(field)
    assert f"{path}:{e.line}: {field}" in str(e)
    assert words in str(e)
    # the line points at the offending text
    at = {"terms.0.colour": "colour", "terms.0.weight": "heavy", "terms.0.expression": "warp_factor", "terms.1.name": "name: intercept_rogue"}.get(field, field.split(".")[-1])
    assert at in path.read_text().splitlines()[e.line - 1]


# -- 4 and 5: hover env with fixed actions --------------------------------------------------

TICKS = 5
ACTIONS = jnp.array([[0.2, -0.1, 0.3, 0.0]])  # climbing and drifting: altitude changes every tick


def _fly(env, params, ticks=TICKS):
    step = jax.jit(lambda s: env.step(s, ACTIONS))
    state = env.reset(jax.random.PRNGKey(3), params)
    rewards, alts = [], []
    for _ in range(ticks):
        state = step(state)
        rewards.append(np.asarray(state.reward))
        alts.append(-np.asarray(state.sim.pos[:1, 2]))
    return state, np.array(rewards), np.array(alts)


@pytest.fixture(scope="module")
def hover_env():
    return SwarmEnv(Hover(1), 1)


def test_append_a_term_needs_no_code(tmp_path, hover_env):
    path = _copy(tmp_path)
    text = path.read_text()
    term = (
        "  - name: stay_low\n    category: shaping\n    expression: -altitude_m\n    when: per_second\n    weight: 1\n"
        "    applies_to: agent\n    unit: points per metre-second\n    description: Stay close to the ground.\n"
    )
    text = text.replace("profiles:\n", term + "profiles:\n").replace("hover: {hover_hold: 20, crash: -10}", "hover: {hover_hold: 20, crash: -10, stay_low: 2}")
    path.write_text(text)

    base = hover_env
    new = dataclasses.replace(base, rewards=reward_binding.program_for(base.task, path))
    assert new.reward_program.names[-1] == "stay_low"
    assert new.reward_program.names[:-1] == base.reward_program.names
    s0, r0, alt0 = _fly(base, base.default_params())
    s1, r1, alt1 = _fly(new, new.default_params())
    np.testing.assert_allclose(alt0, alt1)  # rewards do not change the flight
    expected = 2.0 * -alt1[:, 0] * TICK_S
    assert np.all(np.abs(expected) > 0)
    np.testing.assert_allclose(r1[:, 0] - r0[:, 0], expected, rtol=1e-4, atol=1e-6)
    terms0, terms1 = np.asarray(s0.metrics["reward_terms"]), np.asarray(s1.metrics["reward_terms"])
    np.testing.assert_allclose(terms1[:-1], terms0, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(terms1[-1], expected.sum(), rtol=1e-4)
    np.testing.assert_allclose(float(s1.metrics["return"]) - float(s0.metrics["return"]), expected.sum(), rtol=1e-3, atol=1e-5)


def test_reweight_without_recompile(hover_env):
    env = hover_env
    traces = []

    @jax.jit
    def f(state, params):
        traces.append(1)
        return env.step(replace(state, params=params), ACTIONS)

    params = env.default_params()
    names = env.reward_program.names
    state = env.reset(jax.random.PRNGKey(1), params)
    w = np.asarray(params.reward_weights)
    assert w[names.index("hover_hold")] != 0
    a = f(state, params)
    w2 = w.copy()
    w2[names.index("hover_hold")] *= 3.0
    b = f(state, replace(params, reward_weights=jnp.asarray(w2)))
    zero = f(state, replace(params, reward_weights=jnp.zeros_like(params.reward_weights)))
    assert len(traces) == 1
    if hasattr(f, "_cache_size"):
        assert f._cache_size() == 1
    ta, tb = np.asarray(a.metrics["reward_terms"]), np.asarray(b.metrics["reward_terms"])
    np.testing.assert_allclose(tb, ta * w2 / np.where(w == 0, 1, w), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(np.asarray(b.reward).sum(), tb.sum(), rtol=1e-5)
    assert float(np.abs(np.asarray(zero.reward)).sum()) == 0.0
    assert not np.allclose(np.asarray(a.reward), np.asarray(b.reward))


def test_team_terms_share_the_team_total_and_a_team_value_once():
    import jax.numpy as jnp

    from defoneos_mava.rewards.expr import compile_expression
    from defoneos_mava.rewards.registry import RewardProgram

    exprs = (compile_expression("per_drone", {"per_drone"}), compile_expression("whole_team", {"whole_team"}))
    program = RewardProgram(
        family="t", names=("a", "b"), whens=("event", "event"), applies=("team", "team"), hard_stops=(False, False),
        expressions=exprs, default_weights=(1.0, 1.0), registry_defaults=(1.0, 1.0), registry_digest="",
    )
    signals = {"per_drone": jnp.array([1.0, 2.0, 4.0]), "whole_team": jnp.float32(5.0), "episode_end": jnp.float32(0.0)}
    out = program.contributions(jnp.ones(2), signals, jnp.array([True, True, False]), 0.05)
    assert out[:, 0].tolist() == [3.0, 3.0, 3.0]  # 1 + 2 from the flying drones, to every drone
    assert out[:, 1].tolist() == [5.0, 5.0, 5.0]  # a team-wide value is not multiplied by the team size
