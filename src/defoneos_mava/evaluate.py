"""``python -m defoneos_mava.evaluate``: fly a trained policy (or the family's scripted baseline)
through a scenario's seeded episodes and report its success criteria, rewards and hard stops."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .errors import UserError, exit_on_user_error
from .fileio import unwritable_folder_reason


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m defoneos_mava.evaluate", description=__doc__)
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--checkpoint", type=Path, help="a stage file (RUN/stages/<id>.npz) or a run folder (its last finished stage)")
    who.add_argument("--scripted", action="store_true", help="fly the family's scripted baseline instead")
    p.add_argument("--scenario", type=Path, required=True, help="scenarios/scn-*.yaml")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--report", type=Path, default=None, help="folder for evaluation.json, .md and .png (default: reports/<scenario id>)")
    p.add_argument("--rewards", type=Path, default=None, help="reward registry (default: rewards/registry.yaml)")
    p.add_argument("--record", type=Path, default=None, metavar="DIR", help="also write the first episodes' telemetry as Foxglove MCAP files, DIR/episode-<i>.mcap (see docs/views.md)")
    p.add_argument("--record-episodes", type=int, default=None, metavar="K", help="how many episodes --record writes, from episode 0 (default 1)")
    p.add_argument("--compare-shield", action="store_true", help="also fly the same episodes with the safety shield on and off and report the reward and safety of each")
    return p


@exit_on_user_error
def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    if args.episodes < 1:
        raise UserError("must be at least 1", field="--episodes")
    record_episodes = _check_record(args)
    from .curriculum.evaluation import check_metrics, compare_shield, load_actor, run_evaluation, summarise, write_reports
    from .envs.reward_binding import family_signals
    from .learn.mappo import policy_mode
    from .scenario.build import build_env, load_scenario

    loaded = load_scenario(args.scenario)
    env, params = build_env(loaded, args.rewards)
    check_metrics(loaded.scenario.success_criteria, env, set(family_signals(env.task)) | {c.name for c in env.reward_program.custom}, loaded.path, loaded.lines)
    if args.scripted:
        policy, name, digest = (lambda s, k: env.task.scripted_policy(s)), f"scripted baseline ({env.task.name})", ""
    else:
        actor, digest = load_actor(args.checkpoint, env.obs_size)
        policy, name = (lambda s, k: policy_mode(actor, s.obs.agents_view)), f"checkpoint {args.checkpoint}"
    results = run_evaluation(env, params, policy, args.episodes, args.seed)
    summary = summarise(loaded, env, results, seed=args.seed, policy_name=name, checkpoint_digest=digest, shield_enabled=bool(params.shield.enabled))
    if args.compare_shield:
        summary["shield_comparison"] = compare_shield(env, params, policy, args.episodes, args.seed)
    out = args.report or Path("reports") / loaded.scenario.id
    paths = write_reports(summary, results, out)
    recorded = _record(env, params, policy, loaded, args.seed, record_episodes, args.record) if record_episodes else []
    a = summary["all_criteria"]
    print(f"{loaded.scenario.id}: all criteria met in {a['met']}/{summary['episodes']} episodes ({a['rate']:.1%}, Wilson 95 % {a['wilson_95'][0]:.3f}-{a['wilson_95'][1]:.3f}); "
          f"hard stops {summary['hard_stop_events']}; violations in {summary['safety']['violation_episodes']} episodes "
          f"(upper 95 % {summary['safety']['violation_rate_upper_95']:.3f}); report {paths[1]}")
    if recorded:
        print(f"telemetry of {len(recorded)} episode(s) for Foxglove: {', '.join(str(p) for p in recorded)}")


def _check_record(args) -> int:
    """How many episodes to record (0 without --record); checked before anything is flown, so a
    bad folder fails at once and leaves no reports behind."""
    if args.record is None:
        if args.record_episodes is not None:
            raise UserError("needs --record DIR to say where the episodes go", field="--record-episodes")
        return 0
    k = 1 if args.record_episodes is None else args.record_episodes
    if k < 1:
        raise UserError(f"must be at least 1, not {k}", field="--record-episodes", fix="leave it out to record episode 0 only")
    if k > args.episodes:
        raise UserError(f"{k} episodes to record but only {args.episodes} evaluated", field="--record-episodes", fix=f"pass at most --record-episodes {args.episodes}")
    reason = unwritable_folder_reason(args.record)
    if reason:
        raise UserError(reason, file=args.record, field="--record", fix="pick a folder you can write to")
    return k


def _record(env, params, policy, loaded, seed: int, episodes: int, folder: Path) -> list[Path]:
    """Fly episodes 0..K-1 again with the evaluation's keys (episode i: fold_in(PRNGKey(seed), i))
    and write each as Foxglove MCAP."""
    import jax

    from .views import record_episode
    from .views.foxglove import write_mcap

    o = loaded.scenario.origin
    root = jax.random.PRNGKey(seed)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(episodes):
        track = record_episode(env, params, policy, jax.random.fold_in(root, i), title=f"{loaded.scenario.id} seed {seed} episode {i}", origin=(o.lat, o.lon, o.alt_m))
        paths.append(write_mcap(track, folder / f"episode-{i}.mcap"))
    return paths


if __name__ == "__main__":
    main(sys.argv[1:])
