"""``python -m defoneos_mava.export_onnx --checkpoint PATH --output FILE [--approval FILE --roster FILE] [--not-for-deployment]``:
export a stage's deterministic actor to ONNX.

``--checkpoint`` is a stage file (``RUN/stages/<stage>.npz``) or a run folder (its final
stage). A stage marked ``bft_council: required`` (or one whose rule cannot be read) is exported
only with a council approval of that exact file, checked against ``--roster``; or with
``--not-for-deployment``, which is stamped into the file's metadata. Exit status: 0 written;
2 refused or a user error, with nothing written.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .errors import exit_on_user_error


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m defoneos_mava.export_onnx", description="Export a stage's actor to ONNX behind the council gate.")
    p.add_argument("--checkpoint", type=Path, required=True, help="a stage file (RUN/stages/<stage>.npz) or a run folder (its final stage)")
    p.add_argument("--output", type=Path, required=True, help="the .onnx file to write")
    p.add_argument("--approval", type=Path, default=None, help="the council's approval bundle for this checkpoint")
    p.add_argument("--roster", type=Path, default=None, help="the council roster you trust (needed with --approval)")
    p.add_argument("--not-for-deployment", action="store_true", help="export without approval; stamped into the file's metadata")
    p.add_argument("--now", type=int, default=None, help=argparse.SUPPRESS)  # unix seconds, for tests
    return p


@exit_on_user_error
def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    from .export import ExportRequest, export_policy  # after --help, which should not wait for JAX

    result = export_policy(ExportRequest(args.checkpoint, args.output, args.approval, args.roster, args.not_for_deployment, args.now))
    approval = result.tally or result.approval
    print(f"wrote {result.output}: stage {result.stage}, {result.observation_schema}, approval {approval}, parity {result.parity_error:.1e}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
