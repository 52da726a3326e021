"""``python -m defoneos_mava.council init|keygen|statement|sign|tally|verify``.

Exit status: 0 done (for ``tally`` and ``verify``: approved); 1 ``tally`` / ``verify`` ran and
the release is NOT approved; 2 a user error (missing or corrupt file, wrong key, bad flag).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from ..errors import UserError, exit_on_user_error
from .files import read_json, write_json
from .keys import load_private_key, new_private_key, public_bytes, write_private_key
from .roster import DEFAULT_REVIEWERS, DEFAULT_THRESHOLD, Reviewer, Roster, check_threshold, key_id, load_roster
from .statement import Statement, audit_checkpoint_from, file_sha256, load_statement
from .tally import ApprovalBundle, Tally, load_bundle, tally, utc, verify_approval
from .verdict import VERDICTS, parse_signed_verdict, sign_verdict

NOT_APPROVED = 1
DAY = 86_400


def _now(args: argparse.Namespace) -> int:
    return int(time.time()) if args.now is None else args.now


def _checkpoint_stage(path: Path) -> str | None:
    """The stage a checkpoint's document names (stage files have one; latest.npz does not)."""
    from ..learn import checkpoint as ckpt  # loads JAX: only the commands that read a checkpoint pay for it

    try:
        document = ckpt.read_document(path)
    except UserError as err:
        raise UserError(err.message, file=path, fix="give a checkpoint file written by the trainer (RUN/stages/<stage>.npz)") from None
    stage = document.get("stage") if isinstance(document, dict) else None
    return stage if isinstance(stage, str) else None


def _print_tally(result: Tally) -> None:
    print(result.summary())
    for line in result.ignored:
        print(f"note: {line}", file=sys.stderr)


# -- commands ---------------------------------------------------------------------------------------


def cmd_init(args: argparse.Namespace) -> int:
    """A roster of n fresh reviewers and their private keys: for tests, demos and drills."""
    check_threshold(args.threshold, args.reviewers)
    roster_path = args.dir / "roster.json"
    if roster_path.exists():
        raise UserError("a roster is already there", file=roster_path, fix="choose another --dir")
    width = len(str(args.reviewers))
    reviewers = []
    for i in range(1, args.reviewers + 1):
        name = f"reviewer-{i:0{width}d}"
        key = new_private_key()
        write_private_key(args.dir / "keys" / f"{name}.pem", key)
        reviewers.append(Reviewer(name=name, public_key=public_bytes(key)))
    roster = Roster(version=args.version, expires=_now(args) + args.valid_days * DAY, threshold=args.threshold, reviewers=tuple(reviewers))
    write_json(roster_path, roster.to_json())
    print(f"wrote {roster_path} ({args.reviewers} reviewers, quorum {args.threshold}, expires {utc(roster.expires)}) and {args.reviewers} private keys in {args.dir / 'keys'}")
    return 0


def cmd_keygen(args: argparse.Namespace) -> int:
    key = new_private_key()
    write_private_key(args.output, key)
    pub = public_bytes(key)
    entry = {"id": args.id or args.output.stem, "key_id": key_id(pub), "public_key": pub.hex(), "revoked": False, "expires": None}
    print(f"wrote {args.output} (0600). Roster entry to send to the roster keeper:", file=sys.stderr)
    print(json.dumps(entry, sort_keys=True))
    return 0


def cmd_statement(args: argparse.Namespace) -> int:
    checkpoint_sha = file_sha256(args.checkpoint, "checkpoint")
    found = _checkpoint_stage(args.checkpoint)
    stage = args.stage or found
    if stage is None:
        raise UserError("this checkpoint names no stage", file=args.checkpoint, fix="pass --stage ID, or use a stage file (RUN/stages/<id>.npz)")
    if found is not None and args.stage is not None and args.stage != found:
        raise UserError(f"--stage {args.stage} does not match the checkpoint's stage {found!r}", file=args.checkpoint, field="--stage", fix=f"use --stage {found} or leave it out")
    now = _now(args)
    statement = Statement(
        checkpoint_sha256=checkpoint_sha,
        report_sha256=file_sha256(args.report, "evaluation report"),
        audit=audit_checkpoint_from(args.audit_size, args.audit_root, args.audit),
        stage=stage,
        expires=now + args.valid_days * DAY,
        issued=now,
    )
    write_json(args.output, statement.to_json())
    print(f"wrote {args.output}: stage {stage}, checkpoint {checkpoint_sha[:12]}…, expires {utc(statement.expires)}; statement sha256 {statement.digest}")
    return 0


def cmd_sign(args: argparse.Namespace) -> int:
    statement = load_statement(args.statement)
    if statement.expired_at(_now(args)):
        raise UserError(f"the statement expired at {utc(statement.expires)}; a verdict on it would never count", file=args.statement, fix="ask for a fresh statement")
    if args.checkpoint is not None and file_sha256(args.checkpoint, "checkpoint") != statement.checkpoint_sha256:
        raise UserError("this checkpoint is not the one the statement names", file=args.checkpoint, fix="review the checkpoint the statement was written for, or ask for a new statement")
    key = load_private_key(args.key)
    signed = sign_verdict(key, statement.digest, args.verdict, reviewer=args.reviewer)
    write_json(args.output, signed.to_json())
    print(f"wrote {args.output}: {args.verdict} on statement {statement.digest[:12]}… (stage {statement.stage}, checkpoint {statement.checkpoint_sha256[:12]}…) by key {key_id(signed.public_key)[:12]}…")
    return 0


def _verdict_files(paths: list[Path]) -> list[Path]:
    files: list[Path] = []
    for p in paths:
        files.extend(sorted(p.glob("*.json")) if p.is_dir() else [p])
    return files


def cmd_tally(args: argparse.Namespace) -> int:
    statement = load_statement(args.statement)
    roster = load_roster(args.roster)
    verdicts = []
    for path in _verdict_files(args.verdicts):
        try:
            verdicts.append(parse_signed_verdict(read_json(path, "verdict", "give the files written by 'council sign'")))
        except UserError as err:
            raise UserError(err.message, file=path, field=err.field, fix=err.fix or "give the files written by 'council sign'") from None
    result = tally(statement, roster, verdicts, _now(args))
    _print_tally(result)
    if args.bundle is not None:
        if result.approved:
            write_json(args.bundle, ApprovalBundle(statement, tuple(verdicts), roster.to_json()).to_json())
            print(f"wrote {args.bundle}", file=sys.stderr)
        else:
            print(f"note: not approved, so no bundle was written to {args.bundle}", file=sys.stderr)
    return 0 if result.approved else NOT_APPROVED


def cmd_verify(args: argparse.Namespace) -> int:
    roster = load_roster(args.roster)
    bundle = load_bundle(args.approval)
    checkpoint_sha = file_sha256(args.checkpoint, "checkpoint")
    result = verify_approval(bundle, roster, checkpoint_sha, _now(args), stage=_checkpoint_stage(args.checkpoint))
    _print_tally(result)
    return 0 if result.approved else NOT_APPROVED


# -- arguments --------------------------------------------------------------------------------------


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError("must be at least 1")
    return value


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m defoneos_mava.council", description="Quorum approval of a release: rosters, statements, signed verdicts, tallies.")
    p.add_argument("--now", type=int, default=None, help=argparse.SUPPRESS)  # unix seconds, for tests and drills
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("init", help="write a roster and n reviewer private keys into a folder (tests, demos)")
    s.add_argument("--dir", type=Path, required=True, help="folder for roster.json and keys/")
    s.add_argument("--reviewers", type=_positive, default=DEFAULT_REVIEWERS)
    s.add_argument("--threshold", type=_positive, default=DEFAULT_THRESHOLD, help="approvals needed (more than half of --reviewers)")
    s.add_argument("--valid-days", type=_positive, default=365, help="roster expiry, days from now")
    s.add_argument("--version", type=_positive, default=1, help="roster version")
    s.set_defaults(run=cmd_init)

    s = sub.add_parser("keygen", help="a reviewer's private key (0600) and the roster entry for it")
    s.add_argument("--output", type=Path, required=True, help="private key file to create (PEM); never overwritten")
    s.add_argument("--id", default=None, help="reviewer id for the roster entry (default: the file's name)")
    s.set_defaults(run=cmd_keygen)

    s = sub.add_parser("statement", help="write the statement reviewers vote on")
    s.add_argument("--checkpoint", type=Path, required=True, help="the stage checkpoint file (RUN/stages/<id>.npz)")
    s.add_argument("--report", type=Path, required=True, help="the evaluation report file the reviewers judged")
    s.add_argument("--audit", type=Path, default=None, help="audit checkpoint JSON with 'size' and 'root'")
    s.add_argument("--audit-size", type=int, default=None, help="audit log size (records) at the checkpoint")
    s.add_argument("--audit-root", default=None, help="audit log Merkle root, hex")
    s.add_argument("--stage", default=None, help="stage id (default: the checkpoint's)")
    s.add_argument("--valid-days", type=_positive, default=14, help="statement expiry, days from now")
    s.add_argument("--output", type=Path, required=True)
    s.set_defaults(run=cmd_statement)

    s = sub.add_parser("sign", help="sign a verdict on a statement with a reviewer key")
    s.add_argument("--statement", type=Path, required=True)
    s.add_argument("--key", type=Path, required=True, help="the reviewer's Ed25519 private key (PEM)")
    s.add_argument("--verdict", choices=VERDICTS, required=True)
    s.add_argument("--reviewer", default=None, help="a label for humans (identity is the key)")
    s.add_argument("--checkpoint", type=Path, default=None, help="check the statement names this checkpoint file before signing")
    s.add_argument("--output", type=Path, required=True, help="the signed verdict file to write")
    s.set_defaults(run=cmd_sign)

    s = sub.add_parser("tally", help="count signed verdicts; prints APPROVED a-r-x or NOT APPROVED")
    s.add_argument("--statement", type=Path, required=True)
    s.add_argument("--roster", type=Path, required=True, help="the roster you trust")
    s.add_argument("--bundle", type=Path, default=None, help="write the approval bundle here when approved")
    s.add_argument("verdicts", type=Path, nargs="+", help="signed verdict files, or folders of them (*.json)")
    s.set_defaults(run=cmd_tally)

    s = sub.add_parser("verify", help="exit 0 only if a quorum approved exactly this checkpoint")
    s.add_argument("--approval", type=Path, required=True, help="the approval bundle")
    s.add_argument("--roster", type=Path, required=True, help="the roster you trust (the bundle's copy is not trusted)")
    s.add_argument("--checkpoint", type=Path, required=True, help="the checkpoint file to be released")
    s.set_defaults(run=cmd_verify)
    return p


@exit_on_user_error
def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
