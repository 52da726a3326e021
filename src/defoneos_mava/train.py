"""``python -m defoneos_mava.train``: train a shared MAPPO policy through a YAML curriculum,
stage by stage, gated on evaluation. Exit status: 0 every stage passed; 2 a user error (bad
file, bad flag, nothing to resume); 3 a stage failed its gate; 4 training diverged (NaN/Inf).

``--distributed``: one process per host, joined through ``jax.distributed.initialize`` from
DEFONEOS_COORDINATOR, DEFONEOS_NUM_PROCESSES and DEFONEOS_PROCESS_ID (``distributed.py``)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from .errors import exit_on_user_error


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m defoneos_mava.train",
        description="Train a shared MAPPO policy through a curriculum, stage by stage, gated on evaluation.",
    )
    p.add_argument("--curriculum", type=Path, default=Path("curricula/counter-drone-v1.yaml"), help="curriculum YAML file")
    p.add_argument("--stages", default=None, help="comma-separated stage ids to run (default: all)")
    p.add_argument("--output", type=Path, default=None, help="run folder (default: runs/<curriculum name>)")
    p.add_argument("--resume", action="store_true", help="continue a killed run from its last checkpoint")
    p.add_argument("--preset", choices=["smoke", "full"], default="smoke", help="learner sizes: smoke fits a CPU, full one H100/H200")
    p.add_argument("--seed", type=int, default=None, help="run seed (default: the curriculum's)")
    p.add_argument("--checkpoint-every", type=int, default=None, help="chunks between checkpoints (default: by preset)")
    p.add_argument("--from-run", type=Path, default=None, help="a finished run folder whose stages can serve init_from")
    p.add_argument("--audit-key", type=Path, default=None, help="Ed25519 private key that signs the audit log (python -m defoneos_mava.audit keygen); default: a run-local key in RUN/audit/keys/, which proves integrity, not authorship")
    p.add_argument("--rewards", type=Path, default=None, help="reward registry file (default: rewards/registry.yaml); re-read between chunks when it changes")
    p.add_argument(
        "--learner", action="append", default=[], metavar="KEY=VALUE",
        help="set a learner hyperparameter (a PPOConfig field, e.g. num_worlds=8192) for every stage, over the preset and the stages' overrides; repeatable",
    )
    p.add_argument("--stage-time-limit", type=float, default=None, metavar="SECONDS", help="stop a stage's training after this much wall time and take its gate one last time")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (log lines only)")
    p.add_argument(
        "--distributed", action="store_true",
        help="one of several processes (one per host): join through jax.distributed.initialize from DEFONEOS_COORDINATOR (host:port of process 0), "
        "DEFONEOS_NUM_PROCESSES and DEFONEOS_PROCESS_ID; the learner spans every process's devices and only process 0 writes --output",
    )
    return p


@exit_on_user_error
def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    if args.distributed:
        # Before anything touches a JAX device: the device list is fixed at first use.
        from .distributed import group_from_env, initialize

        initialize(group_from_env())
    # Compiled executables are kept between runs (a re-run of a stage skips most of the compile).
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(Path.home() / ".cache" / "defoneos-mava" / "xla"))
    # Imported here so that --help answers without loading JAX.
    from .curriculum.runner import RunOptions, StageFailed, TrainingDiverged, run
    from .curriculum.schema import load_curriculum

    output = args.output or Path("runs") / load_curriculum(args.curriculum).name
    options = RunOptions(
        curriculum=args.curriculum, output=output, stages=args.stages, resume=args.resume, preset=args.preset,
        seed=args.seed, checkpoint_every=args.checkpoint_every, from_run=args.from_run, audit_key=args.audit_key, rewards=args.rewards, progress=not args.no_progress and sys.stderr.isatty(),
        learner=parse_learner_settings(args.learner), stage_time_limit_s=_positive_seconds(args.stage_time_limit),
    )
    try:
        results = run(options)
    except (StageFailed, TrainingDiverged) as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(err.exit_code)
    for r in results:
        print(f"{r['id']}: {r['gate_summary']} ({r['episodes']:,} episodes, {r['wall_s']:.0f} s, {r['agent_steps_per_s']:.3g} agent-steps/s)")
    print(f"report: {output / 'report.md'}")


def parse_learner_settings(items: list[str]) -> dict:
    """``--learner KEY=VALUE`` items as a dict; each VALUE is read as YAML (8192, 1e-3, [64, 64]).
    The fields and ranges are checked with the stage's whole PPOConfig."""
    import yaml

    from .errors import UserError

    settings = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise UserError(f"{item!r} is not KEY=VALUE", field="--learner", fix="write e.g. --learner num_worlds=8192")
        try:
            settings[key.strip()] = yaml.safe_load(text)
        except yaml.YAMLError:
            raise UserError(f"the value {text!r} does not read as YAML", field=f"--learner {key.strip()}", fix="write a number, a word or a list such as [128, 128]") from None
    return settings


def _positive_seconds(value: float | None) -> float | None:
    from .errors import UserError

    if value is not None and not value > 0:
        raise UserError(f"{value} is not a positive number of seconds", field="--stage-time-limit", fix="pass e.g. --stage-time-limit 300, or leave it out")
    return value


if __name__ == "__main__":
    main(sys.argv[1:])
