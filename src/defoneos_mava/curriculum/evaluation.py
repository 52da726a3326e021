"""Evaluating a policy on a scenario: seeded episodes, each success criterion judged per
episode, the reward broken down per registry term, hard stops, and the spread of returns;
written as JSON, markdown and a PNG.

Episode i runs from ``fold_in(PRNGKey(seed), i)`` (reset and policy keys split from it as
``run_episode`` documents), so the report's seed list is enough to replay any one alone.
"""

from __future__ import annotations

import hashlib
import json
import operator
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..envs.core import SAFETY_METRICS, TICK_S, EnvParams, EnvState, SwarmEnv
from ..envs.rollout import run_batch
from ..errors import UserError
from ..learn import checkpoint as ckpt
from ..learn import networks as nets
from ..learn.mappo import policy_mode
from ..scenario.build import LoadedScenario
from ..scenario.schema import Criterion
from ..struct import replace
from .gate import wilson_bounds

COMPARE = {">=": operator.ge, "<=": operator.le, ">": operator.gt, "<": operator.lt, "==": operator.eq}
BATCH = 64  # episodes per jitted call (bounds memory on long, large scenarios)


def load_actor(path: Path, obs_size: int) -> tuple[dict, str]:
    """The actor of a stage file (``stages/<id>.npz``) or of a run folder's last finished stage,
    widened with zero weights if the scenario's observation is larger; and its file digest."""
    from .runner import stage_file_template

    if path.is_dir():
        stages = sorted((path / "stages").glob("*.npz"), key=lambda p: p.stat().st_mtime)
        if not stages:
            raise UserError("the run folder has no finished stage", file=path, fix="pass a stage file (RUN/stages/<id>.npz) or a run that finished a stage")
        path = stages[-1]
    try:
        tree, _ = ckpt.load(path, stage_file_template(path))
    except UserError:
        raise
    except Exception as err:  # a file that is not a stage checkpoint at all
        raise UserError(f"not a readable stage checkpoint ({type(err).__name__})", file=path, fix="pass RUN/stages/<id>.npz written by train") from None
    actor = tree["actor"]
    needed, size = obs_size + nets.ID_FEATURES, nets.input_size(actor)
    if size > needed:
        raise UserError(f"the policy takes {size} inputs but this scenario's observation gives {needed}", file=path, fix="use a checkpoint of a stage with the same observation layout")
    if size < needed:  # an obs_v1 policy on an obs_v2 scenario: the adversary slots start unused
        actor = nets.widen_inputs(actor, needed)
    return jax.tree_util.tree_map(jnp.asarray, actor), hashlib.sha256(path.read_bytes()).hexdigest()


def _criterion_value(c: Criterion, final: Any, i: int) -> float:
    m = c.metric
    if m == "success":
        return float(final["success"][i])
    if m in ("hard_stops", "crashes", "return"):
        return float(final[m][i])
    if m == "episode_seconds":
        return float(final["seconds"][i])
    kind, name = m.split(".", 1)
    table = final["totals"] if kind == "total" else final["finals"]
    return float(table[name][i])


def check_metrics(criteria: list[Criterion], env: SwarmEnv, signal_names: set[str], file: Path, lines: dict | None = None) -> None:
    for k, c in enumerate(criteria):
        if "." in c.metric and c.metric.split(".", 1)[1] not in signal_names:
            raise UserError(
                f"criterion metric {c.metric!r} reads a signal the {env.task.name} family does not have",
                file=file, line=(lines or {}).get(("success_criteria", k, "metric")), field=f"success_criteria.{k}.metric", fix=f"use total.<signal> or final.<signal> with one of {sorted(signal_names)}",
            )


_LAST_BATCH: list = []  # (env, policy, ticks, compiled): the last one, held by identity


def _batch_fn(env: SwarmEnv, policy, ticks: int):
    """The jitted batch of episodes for this env and policy, reused while they stay the same
    objects (the shield comparison flies the same policy twice with different params)."""
    if _LAST_BATCH and _LAST_BATCH[0] is env and _LAST_BATCH[1] is policy and _LAST_BATCH[2] == ticks:
        return _LAST_BATCH[3]
    fn = jax.jit(lambda params, keys: run_batch(env, params, policy, keys, ticks))
    _LAST_BATCH[:] = [env, policy, ticks, fn]
    return fn


def safety_summary(results: dict) -> dict:
    """Safety costs apart from the reward: the share of episodes with any violation and its
    one-sided 95 % Wilson upper bound (zero violations in n episodes still bounds the rate by
    about 2.7 / n), violation ticks, the intervention rate (drone-ticks the shield changed a
    setpoint over drone-ticks flown), the mean correction and the fail-closed fallbacks."""
    n = len(results["violations"])
    bad = int((results["violations"] > 0).sum())
    _, upper = wilson_bounds(bad, n)
    flown = max(int(results["drone_ticks"].sum()), 1)
    interventions = int(results["interventions"].sum())
    return {
        "violation_episodes": bad, "violation_rate": bad / max(n, 1), "violation_rate_upper_95": upper,
        "violation_ticks": int(results["violations"].sum()),
        "interventions": interventions, "intervention_rate": interventions / flown,
        "mean_intervention_size_ms": float(results["intervention_size"].sum()) / max(interventions, 1),
        "intervention_size_per_episode_ms": float(results["intervention_size"].mean()) if n else 0.0,
        "shield_fallbacks": int(results["shield_fallbacks"].sum()),
    }


def compare_shield(env: SwarmEnv, params: EnvParams, policy, episodes: int, seed: int) -> dict:
    """The same seeded episodes with the shield on and off: reward and safety side by side."""
    out = {}
    for label, on in (("shield_on", True), ("shield_off", False)):
        flipped = replace(params, shield=replace(params.shield, enabled=jnp.asarray(on)))
        r = run_evaluation(env, flipped, policy, episodes, seed)
        out[label] = {"return_mean": float(r["return"].mean()), "return_std": float(r["return"].std()), "success_rate": float(r["success"].mean()), **safety_summary(r)}
    return out


def run_evaluation(env: SwarmEnv, params: EnvParams, policy, episodes: int, seed: int) -> dict[str, np.ndarray]:
    """Per-episode results of ``episodes`` seeded episodes, in batches."""
    ticks = int(params.episode_ticks)

    # params is an argument, not a constant: a second evaluation that differs only in data (the
    # shield on or off, for --compare-shield) reuses the compiled batch.
    batch = _batch_fn(env, policy, ticks)

    root = jax.random.PRNGKey(seed)
    parts = []
    for start in range(0, episodes, BATCH):
        idx = jnp.arange(start, start + BATCH)
        final = jax.device_get(batch(params, jax.vmap(lambda i: jax.random.fold_in(root, i))(idx)))
        parts.append({
            "success": np.asarray(final.success), "return": np.asarray(final.metrics["return"]),
            "hard_stops": np.asarray(final.metrics["hard_stops"]), "crashes": np.asarray(final.metrics["crashes"]),
            "seconds": np.asarray(final.step) * TICK_S, "terms": np.asarray(final.metrics["reward_terms"]),
            **{k: np.asarray(final.metrics[k]) for k in SAFETY_METRICS},
            "totals": {k: np.asarray(v) for k, v in final.metrics["signal_totals"].items()},
            "finals": {k: np.asarray(v).reshape(v.shape[0], -1).mean(axis=1) for k, v in final.signals.items()},
        })
    cat = lambda xs: np.concatenate(xs)[:episodes]
    return {
        **{k: cat([p[k] for p in parts]) for k in ("success", "return", "hard_stops", "crashes", "seconds", "terms", *SAFETY_METRICS)},
        "totals": {k: cat([p["totals"][k] for p in parts]) for k in parts[0]["totals"]},
        "finals": {k: cat([p["finals"][k] for p in parts]) for k in parts[0]["finals"]},
    }


def summarise(loaded: LoadedScenario, env: SwarmEnv, results: dict, *, seed: int, policy_name: str, checkpoint_digest: str, shield_enabled: bool = False) -> dict:
    s = loaded.scenario
    n = len(results["success"])
    criteria = []
    all_met = np.ones(n, bool)
    for c in s.success_criteria:
        met = np.array([COMPARE[c.comparator](_criterion_value(c, results, i), c.value) for i in range(n)])
        all_met &= met
        lo, hi = wilson_bounds(int(met.sum()), n)
        criteria.append({"text": c.text, "predicate": f"{c.metric} {c.comparator} {c.value:g}", "met": int(met.sum()), "rate": float(met.mean()), "wilson_95": [lo, hi]})
    lo, hi = wilson_bounds(int(all_met.sum()), n)
    program = env.reward_program
    terms = [
        {"term": name, "mean_per_episode": float(results["terms"][:, i].mean()), "std": float(results["terms"][:, i].std())}
        for i, name in enumerate(program.names) if np.any(results["terms"][:, i] != 0)
    ]
    returns = results["return"]
    return {
        "scenario": {"id": s.id, "name": s.name, "version": str(s.version), "file": str(loaded.path), "sha256": loaded.digest, "family": s.task.family},
        "policy": policy_name, "checkpoint_sha256": checkpoint_digest, "registry_sha256": program.registry_digest,
        "episodes": n, "seed": seed, "episode_key_rule": "episode i: jax.random.fold_in(jax.random.PRNGKey(seed), i)",
        "all_criteria": {"met": int(all_met.sum()), "rate": float(all_met.mean()), "wilson_95": [lo, hi]},
        "criteria": criteria,
        "family_success": {"rate": float(results["success"].mean())},
        "hard_stop_episodes": int((results["hard_stops"] > 0).sum()), "hard_stop_events": int(results["hard_stops"].sum()),
        "crashes": int(results["crashes"].sum()),
        "shield_enabled": bool(shield_enabled),
        "safety": safety_summary(results),
        "returns": {"mean": float(returns.mean()), "std": float(returns.std()), "min": float(returns.min()), "p50": float(np.median(returns)), "max": float(returns.max())},
        "reward_terms": terms,
        "episode_results": [
            {"episode": i, "return": float(returns[i]), "success": bool(results["success"][i]), "all_criteria": bool(all_met[i]), "hard_stops": int(results["hard_stops"][i]), "seconds": float(results["seconds"][i])}
            for i in range(n)
        ],
    }


def markdown(summary: dict) -> str:
    s = summary["scenario"]
    a = summary["all_criteria"]
    lines = [
        f"# Evaluation: {s['id']} {s['name']}", "",
        f"Policy: {summary['policy']}; {summary['episodes']} episodes from seed {summary['seed']} ({summary['episode_key_rule']}).",
        f"Scenario file `{s['file']}` (sha256 {s['sha256'][:16]}…), reward registry sha256 {summary['registry_sha256'][:16]}….", "",
        f"**All criteria met in {a['met']}/{summary['episodes']} episodes ({a['rate']:.1%}; Wilson 95 % {a['wilson_95'][0]:.3f}–{a['wilson_95'][1]:.3f}).**", "",
        "| criterion | predicate | met | rate | Wilson 95 % |", "| --- | --- | ---: | ---: | --- |",
    ]
    for c in summary["criteria"]:
        lines.append(f"| {c['text']} | `{c['predicate']}` | {c['met']} | {c['rate']:.1%} | {c['wilson_95'][0]:.3f}–{c['wilson_95'][1]:.3f} |")
    r = summary["returns"]
    lines += [
        "", f"Family success predicate: {summary['family_success']['rate']:.1%}. Hard stops: {summary['hard_stop_events']} events in {summary['hard_stop_episodes']} episodes. Crashes: {summary['crashes']}.",
        "", f"Episode return (team total): mean {r['mean']:.2f}, std {r['std']:.2f}, min {r['min']:.2f}, median {r['p50']:.2f}, max {r['max']:.2f}.",
    ]
    safe = summary.get("safety")
    if safe:
        lines += [
            "", f"Safety (shield {'on' if summary.get('shield_enabled') else 'off'}; costs apart from the reward): violations in {safe['violation_episodes']}/{summary['episodes']} episodes "
            f"({safe['violation_rate']:.1%}, one-sided 95 % upper bound {safe['violation_rate_upper_95']:.3f}); {safe['violation_ticks']} violation ticks; "
            f"interventions on {safe['intervention_rate']:.1%} of drone-ticks (mean correction {safe['mean_intervention_size_ms']:.2f} m/s); fallbacks {safe['shield_fallbacks']}.",
        ]
    if "shield_comparison" in summary:
        lines += ["", "| shield | return mean | success | violation episodes | upper 95 % | intervention rate |", "| --- | ---: | ---: | ---: | ---: | ---: |"]
        for label, c in summary["shield_comparison"].items():
            lines.append(f"| {label.removeprefix('shield_')} | {c['return_mean']:.2f} | {c['success_rate']:.1%} | {c['violation_episodes']} | {c['violation_rate_upper_95']:.3f} | {c['intervention_rate']:.1%} |")
    lines += [
        "", "| reward term | mean per episode | std |", "| --- | ---: | ---: |",
    ]
    lines += [f"| `{t['term']}` | {t['mean_per_episode']:.3f} | {t['std']:.3f} |" for t in summary["reward_terms"]]
    lines += ["", "Every episode's result is in the JSON report (`episode_results`); replay one with its index and the seed above."]
    return "\n".join(lines) + "\n"


def plot(summary: dict, results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    left.hist(results["return"], bins=30, color="#2b6cb0")
    left.set_xlabel("episode return (team total)"); left.set_ylabel("episodes"); left.set_title("returns")
    terms = summary["reward_terms"]
    right.barh([t["term"] for t in terms], [t["mean_per_episode"] for t in terms], color="#c05621")
    right.set_xlabel("mean per episode"); right.set_title("reward by term")
    fig.suptitle(f"{summary['scenario']['id']}: all criteria {summary['all_criteria']['rate']:.1%} over {summary['episodes']} episodes")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_reports(summary: dict, results: dict, out: Path) -> list[Path]:
    """JSON, markdown and PNG under ``out``, each written whole (temp file, then rename)."""
    out.mkdir(parents=True, exist_ok=True)
    doc = summary
    paths = []
    for name, data in (("evaluation.json", json.dumps(doc, indent=2).encode()), ("evaluation.md", markdown(doc).encode())):
        ckpt.atomic_write_bytes(out / name, data)
        paths.append(out / name)
    tmp = out / "evaluation.tmp.png"
    plot(doc, results, tmp)
    tmp.replace(out / "evaluation.png")
    return paths + [out / "evaluation.png"]
