"""``python -m defoneos_mava.replay RUN_DIR --episode N``: fly an audited gate episode again and
compare its trajectory digest with the signed record (exit 0 equal, 1 different)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .errors import exit_on_user_error


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m defoneos_mava.replay", description=__doc__)
    p.add_argument("run_dir", type=Path)
    p.add_argument("--episode", type=int, required=True, help="evaluation episode index within the gate attempt")
    p.add_argument("--stage", default=None, help="stage id (default: the last stage with a gate record)")
    p.add_argument("--attempt", type=int, default=None, help="gate attempt, 1-based (default: the stage's last)")
    p.add_argument("--key", type=Path, default=None, help="the audit public key to pin (default: the key the log names)")
    p.add_argument("--alone", action="store_true", help="also re-simulate the episode by itself and report whether it matches")
    return p


@exit_on_user_error
def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    from .audit import load_public_key
    from .curriculum.replay import replay_episode

    key = load_public_key(args.key) if args.key else None
    r = replay_episode(args.run_dir, args.episode, stage=args.stage, attempt=args.attempt, alone=args.alone, public_key=key)
    verdict = "MATCH" if r.matches else "MISMATCH"
    print(f"{verdict}: {r.stage} gate attempt {r.attempt} episode {r.episode}: recorded {r.recorded}, replayed {r.replayed} "
          f"(return {r.recorded_return:.4f} recorded, {r.replayed_return:.4f} replayed)")
    if r.alone is not None:
        print(f"alone: {r.alone} ({'bit-identical' if r.alone == r.recorded else 'differs from the batched run in the last bits, see docs/audit.md'})")
    sys.exit(0 if r.matches else 1)


if __name__ == "__main__":
    main(sys.argv[1:])
