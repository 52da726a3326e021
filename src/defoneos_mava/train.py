"""``python -m defoneos_mava.train``: train a shared MAPPO policy through a YAML curriculum.

The command line below is the trainer's interface. The learner and the curriculum runner
arrive with the MAPPO/curriculum issue (#4); until then a run stops with a clear message
instead of pretending to train.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .errors import UserError, exit_on_user_error


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m defoneos_mava.train",
        description="Train a shared MAPPO policy through a curriculum, stage by stage, gated on evaluation.",
    )
    p.add_argument("--curriculum", type=Path, default=Path("curricula/counter-drone-v1.yaml"), help="curriculum YAML file")
    p.add_argument("--stages", default=None, help="comma-separated stage ids to run (default: all)")
    p.add_argument("--output", type=Path, default=Path("runs/latest"), help="run directory")
    p.add_argument("--resume", action="store_true", help="continue a killed run from its last checkpoint")
    p.add_argument("--preset", choices=["smoke", "full"], default="smoke", help="budget preset")
    p.add_argument("--seed", type=int, default=0)
    return p


@exit_on_user_error
def main(argv: list[str] | None = None) -> None:
    parser().parse_args(argv)
    raise UserError(
        "the trainer is not implemented in this build (it lands with issue #4, MAPPO and the curriculum runner)",
        fix="for now, the physics core can be exercised with `scripts/bench physics` and `python -m defoneos_mava.sim airframe strix`",
    )


if __name__ == "__main__":
    main(sys.argv[1:])
