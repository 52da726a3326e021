"""Scenario files: all twelve load, build and evaluate; bad input fails with one UserError that
names the file, line and field; a fuzz test never sees any other exception; the evaluate CLI."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from defoneos_mava import evaluate
from defoneos_mava.curriculum import evaluation
from defoneos_mava.envs.reward_binding import family_signals
from defoneos_mava.errors import UserError
from defoneos_mava.scenario.build import build_env, load_scenario

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = sorted((ROOT / "scenarios").glob("scn-*.yaml"))
IDS = [p.name[:7] for p in SCENARIOS]
# Each short evaluation is one compile of the scenario's episode loop (~15-35 s on 2 CPU cores
# from a cold cache). The default suite evaluates one scenario of each family and traces a step
# of every scenario (test_every_scenario_steps); the rest evaluate with -m slow.
SHORT_SLOW = {"scn-002", "scn-004", "scn-006", "scn-007", "scn-008", "scn-010", "scn-012"}


def _marked(ids_slow: set[str]) -> list:
    return [pytest.param(p, id=i, marks=pytest.mark.slow) if i in ids_slow else pytest.param(p, id=i) for p, i in zip(SCENARIOS, IDS)]


def test_twelve_scenarios():
    assert len(SCENARIOS) == 12
    assert IDS == [f"scn-{i:03d}" for i in range(1, 13)]


@pytest.mark.parametrize("path", SCENARIOS, ids=IDS)
def test_scenario_loads_and_builds(path):
    loaded = load_scenario(path)
    env, params = build_env(loaded)
    s = loaded.scenario
    assert s.id == path.name[:7]
    assert env.task.name == s.task.family and env.n_agents == s.blue_force.count
    assert int(params.episode_ticks) == round(s.episode.duration_s / 0.05)
    assert params.reward_weights.shape == (len(env.reward_program.names),)
    for name, w in s.rewards.items():
        i = env.reward_program.names.index(name)
        expected = env.reward_program.registry_defaults[i] if w is None else w
        assert float(params.reward_weights[i]) == pytest.approx(expected)
    evaluation.check_metrics(s.success_criteria, env, set(family_signals(env.task)) | {c.name for c in env.reward_program.custom}, loaded.path)


# -- evaluation of each scenario --------------------------------------------------------------


def _evaluate(path: Path, out: Path, episodes: int = 2, seed: int = 7) -> dict:
    loaded = load_scenario(path)
    env, params = build_env(loaded)
    policy = lambda s, k: env.task.scripted_policy(s)
    results = evaluation.run_evaluation(env, params, policy, episodes, seed)
    summary = evaluation.summarise(loaded, env, results, seed=seed, policy_name="scripted", checkpoint_digest="")
    paths = evaluation.write_reports(summary, results, out)
    assert sorted(p.name for p in paths) == ["evaluation.json", "evaluation.md", "evaluation.png"]
    for p in paths:
        assert p.exists() and p.stat().st_size > 0
    doc = json.loads((out / "evaluation.json").read_text())
    assert doc["episodes"] == episodes and doc["seed"] == seed
    assert doc["episode_key_rule"] == "episode i: jax.random.fold_in(jax.random.PRNGKey(seed), i)"
    assert len(doc["criteria"]) == len(loaded.scenario.success_criteria)
    for c in doc["criteria"]:
        lo, hi = c["wilson_95"]
        assert 0.0 <= lo <= c["rate"] <= hi <= 1.0 and 0 <= c["met"] <= episodes
    assert [e["episode"] for e in doc["episode_results"]] == list(range(episodes))
    assert all(0 < e["seconds"] <= loaded.scenario.episode.duration_s + 1e-6 for e in doc["episode_results"])
    assert "Wilson" in (out / "evaluation.md").read_text()
    return doc


def _shortened(path: Path, tmp_path: Path, duration_s: float) -> Path:
    data = yaml.safe_load(path.read_text())
    data["episode"] = {**data.get("episode", {}), "duration_s": duration_s}
    out = tmp_path / path.name
    out.write_text(yaml.safe_dump(data, sort_keys=False))
    return out


@pytest.fixture
def small_batches(monkeypatch):
    monkeypatch.setattr(evaluation, "BATCH", 2)  # 2 worlds per jitted call, not 64


@pytest.mark.parametrize("path", _marked(SHORT_SLOW))
def test_scenario_evaluates_short(path, tmp_path, small_batches):
    """Every scenario, with episodes cut to 3 s so the default suite stays fast."""
    _evaluate(_shortened(path, tmp_path, 3.0), tmp_path / "report")


@pytest.mark.slow
@pytest.mark.parametrize("path", SCENARIOS, ids=IDS)
def test_scenario_evaluates_full(path, tmp_path, small_batches):
    """Every scenario at its own episode length (scn-012's are 900 s)."""
    _evaluate(path, tmp_path / "report")


@pytest.mark.parametrize("path", SCENARIOS, ids=IDS)
def test_every_scenario_steps(path):
    """Reset and one step of every scenario, traced (shapes and dtypes checked, no compile)."""
    env, params = build_env(load_scenario(path))
    state = jax.eval_shape(lambda k: env.reset(k, params), jax.random.PRNGKey(0))
    nxt = jax.eval_shape(lambda s: env.step(s, jnp.zeros((env.n_agents, 4))), state)
    assert nxt.reward.shape == (env.n_agents,) and nxt.obs.agents_view.shape == (env.n_agents, env.obs_size)
    assert nxt.metrics["reward_terms"].shape == (len(env.reward_program.names),)


@pytest.mark.slow
def test_scn012_runs_30s(tmp_path, small_batches):
    doc = _evaluate(_shortened(SCENARIOS[11], tmp_path, 30.0), tmp_path / "report")
    assert doc["scenario"]["id"] == "scn-012"


# -- bad input ---------------------------------------------------------------------------------

BASE = ROOT / "scenarios" / "scn-006-heathrow-swarm.yaml"


def _bad(tmp_path: Path, old: str, new: str) -> Path:
    text = BASE.read_text()
    assert text.count(old) == 1, old
    path = tmp_path / "bad.yaml"
    path.write_text(text.replace(old, new))
    return path


def _load_and_build(path: Path):
    loaded = load_scenario(path)
    env, params = build_env(loaded)
    evaluation.check_metrics(loaded.scenario.success_criteria, env, set(family_signals(env.task)) | {c.name for c in env.reward_program.custom}, loaded.path, loaded.lines)
    return env, params


CASES = {
    "unknown-key": ("episode: {duration_s: 60}", "episode: {duration_s: 60, replay_speed: 2}", "episode.replay_speed", "unknown", "replay_speed"),
    "wrong-type": ("comms_dropout: 0.1", "comms_dropout: often", "environment.comms_dropout", "number", "comms_dropout"),
    "out-of-range": ("wind: {speed_ms: 6", "wind: {speed_ms: 100", "environment.wind.speed_ms", "30", "speed_ms: 100"),
    "off-the-globe": ("origin: {lat: 51.4700", "origin: {lat: 95", "origin.lat", "90", "lat: 95"),
    "spawn-count": (
        "  spawn: {formation: line, centre: {lat: 51.4700, lon: -0.4555, alt_m: 30}, spacing_m: 12, heading_deg: 0}",
        "  spawn: [{lat: 51.47, lon: -0.4555, alt_m: 30}, {lat: 51.47, lon: -0.4556, alt_m: 30}]",
        "blue_force", "spawn lists 2 points for a composition of 8", "blue_force",
    ),
    "unknown-airframe": ("composition: 8x_Strix_interceptor", "composition: 8x_Boeing_747", "blue_force", "unknown airframe 'boeing_747'", "blue_force"),
    "behaviour-not-modelled": ("behavior: evasive", "behavior: ground_threat", "red_force", "modelled by the escort family", "red_force"),
    "reward-unknown-term": ("rewards: {intercept_rogue: 100,", "rewards: {no_such_reward: 1, intercept_rogue: 100,", "rewards.no_such_reward", "cannot apply", "no_such_reward"),
    "reward-wrong-family": ("rewards: {intercept_rogue: 100,", "rewards: {hover_hold: 5, intercept_rogue: 100,", "rewards.hover_hold", "cannot apply to the intercept family", "hover_hold"),
    "criterion-signal": ("metric: total.leak,", "metric: total.coverage,", "success_criteria.2.metric", "does not have", "total.coverage"),
    "task-param": ("params: {success_fraction: 0.8}", "params: {success_fraction: 0.8, warp_drive: 1}", "task.params.warp_drive", "unknown parameter", "warp_drive"),
}


@pytest.mark.parametrize("case", list(CASES), ids=list(CASES))
def test_bad_scenario(tmp_path, case):
    old, new, field, words, at = CASES[case]
    path = _bad(tmp_path, old, new)
    with pytest.raises(UserError) as err:
        _load_and_build(path)
    e = err.value
    assert e.file == str(path), case
    assert e.field == field, (case, e.field)
    assert e.line is not None, case
    assert f"{path}:{e.line}: {field}: " in str(e)
    assert words in str(e), str(e)
    assert at in path.read_text().splitlines()[e.line - 1], (case, e.line)


# -- fuzz --------------------------------------------------------------------------------------

FUZZ_BASES = [yaml.safe_load((ROOT / "scenarios" / name).read_text()) for name in ("scn-001-raf-lossiemouth.yaml", "scn-006-heathrow-swarm.yaml")]


def _paths(node, prefix=()):
    """Every key path (dict keys and list indices) in a parsed YAML tree."""
    out = []
    if isinstance(node, dict):
        for k, v in node.items():
            out.append(prefix + (k,))
            out += _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out.append(prefix + (i,))
            out += _paths(v, prefix + (i,))
    return out


def _parent(tree, path):
    for p in path[:-1]:
        tree = tree[p]
    return tree


VALUES = st.one_of(
    st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12), st.lists(st.integers(-5, 5), max_size=3), st.dictionaries(st.text(max_size=5), st.integers(), max_size=2),
)


@st.composite
def mutated(draw):
    tree = copy.deepcopy(draw(st.sampled_from(FUZZ_BASES)))
    for _ in range(draw(st.integers(1, 3))):
        paths = _paths(tree)
        kind = draw(st.sampled_from(["delete", "replace", "insert"]))
        if kind == "insert" or not paths:
            dicts = [p for p in paths if isinstance(_parent(tree, p + ("x",)), dict)] + [()]
            where = draw(st.sampled_from(dicts))
            target = tree
            for p in where:
                target = target[p]
            target[draw(st.text("abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=10))] = draw(VALUES)
            continue
        path = draw(st.sampled_from(paths))
        parent = _parent(tree, path)
        if kind == "delete":
            del parent[path[-1]]
        else:
            old = parent[path[-1]]
            parent[path[-1]] = draw(VALUES.filter(lambda v, old=old: type(v) is not type(old)))
    return tree


def _without(base, key):
    tree = copy.deepcopy(base)
    del tree[key]
    return tree


# derandomize: CI keeps no example database, so the same 60 mutants run everywhere. The explicit
# examples guarantee both outcomes: dropping optional sections builds, dropping a required one fails.
@settings(max_examples=60, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(tree=mutated())
@example(tree=_without(FUZZ_BASES[0], "metadata"))
@example(tree=_without(FUZZ_BASES[1], "council"))
@example(tree=_without(FUZZ_BASES[0], "briefing"))
def test_fuzz_scenario_never_crashes(tmp_path_factory, tree):
    path = tmp_path_factory.mktemp("fuzz") / "scn.yaml"
    path.write_text(yaml.safe_dump(tree, sort_keys=False, allow_unicode=True))
    try:
        _load_and_build(path)
        OUTCOMES.append("ok")
    except UserError as err:
        assert str(path) in str(err)
        OUTCOMES.append("error")


OUTCOMES: list[str] = []


def test_fuzz_saw_both_outcomes():
    """The fuzz above (run first, in file order) built some mutants and rejected others."""
    if not OUTCOMES:
        pytest.skip("run with the fuzz test")
    assert set(OUTCOMES) == {"ok", "error"}, OUTCOMES


# -- the evaluate CLI ----------------------------------------------------------------------------


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


def test_cli_missing_scenario(tmp_path, capsys):
    missing = tmp_path / "nope.yaml"
    with pytest.raises(SystemExit) as ex:
        evaluate.main(["--scripted", "--scenario", str(missing), "--episodes", "2", "--report", str(tmp_path / "r")])
    assert ex.value.code == 2
    line = _one_error_line(capsys)
    assert str(missing) in line and "not found" in line


def test_cli_corrupt_checkpoint(tmp_path, capsys):
    bad = tmp_path / "stage.npz"
    bad.write_bytes(np.random.default_rng(0).bytes(300))
    with pytest.raises(SystemExit) as ex:
        evaluate.main(["--checkpoint", str(bad), "--scenario", str(BASE), "--episodes", "2", "--report", str(tmp_path / "r")])
    assert ex.value.code == 2
    assert str(bad) in _one_error_line(capsys)
    assert not (tmp_path / "r").exists()


def test_cli_scripted_happy_path(tmp_path, capsys, small_batches):
    out = tmp_path / "report"
    evaluate.main(["--scripted", "--scenario", "scenarios/scn-005-hyde-park.yaml", "--episodes", "2", "--report", str(out)])
    assert {p.name for p in out.iterdir()} == {"evaluation.json", "evaluation.md", "evaluation.png"}
    doc = json.loads((out / "evaluation.json").read_text())
    assert doc["episodes"] == 2 and doc["scenario"]["id"] == "scn-005"
    assert "scn-005: all criteria met in" in capsys.readouterr().out
