"""``python -m defoneos_mava.audit keygen|verify|show|checkpoint``: keys, verification and reading.

    keygen --out DIR                 an Ed25519 key pair for signing audit logs; prints the key id
    verify RUN_DIR [--key PUB] [--trusted FILE] [--require-closed]
                                     every check (docs/audit.md); OK line, or the first failure
    show RUN_DIR [--seq A:B]         the records, readably (a listing: it checks nothing)
    checkpoint RUN_DIR --out FILE    verify, then save the latest signed checkpoint to keep elsewhere
                                     and pass to a later `verify --trusted`

Exit status: 0 OK, 1 the log fails verification, 2 a usage error (missing folder, bad key file).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

from ..errors import UserError, exit_on_user_error
from .keys import generate_key_files, load_public_key
from .messages import AuditRecord, MalformedMessage, SegmentStart, SignedCheckpoint
from .segment import CHECKPOINT_TOPIC, RECORD_TOPIC, SEGMENT_TOPIC, SegmentCorrupt, SegmentReader, list_segments
from .verify import VerificationError, find_audit_dir, verify_log

EXIT_FAILED_VERIFICATION = 1


def keygen(args: argparse.Namespace) -> int:
    files = generate_key_files(args.out, overwrite=args.force)
    print(f"private key: {files.private_key} (keep it on the training machine only)")
    print(f"public key:  {files.public_key} (give it to whoever verifies: verify --key)")
    print(f"key id: {files.key_id}")
    return 0


def verify(args: argparse.Namespace) -> int:
    public_key = load_public_key(args.key) if args.key else None
    trusted = SignedCheckpoint.load(args.trusted) if args.trusted else None
    try:
        log = verify_log(args.run_dir, public_key=public_key, trusted=trusted, require_closed=args.require_closed)
    except VerificationError as err:
        print(f"FAIL: {err}")
        return EXIT_FAILED_VERIFICATION
    print(log.summary_line())
    for note in log.notes:
        print(f"  note: {note}")
    return 0


def checkpoint(args: argparse.Namespace) -> int:
    public_key = load_public_key(args.key) if args.key else None
    try:
        log = verify_log(args.run_dir, public_key=public_key)
    except VerificationError as err:
        print(f"FAIL: {err}")
        return EXIT_FAILED_VERIFICATION
    latest = log.latest_checkpoint
    latest.save(args.out)
    cp = latest.checkpoint
    print(f"wrote the checkpoint of {cp.tree_size} records (root {cp.root_hash.hex()}, {_when(cp.timestamp_ms)}) "
          f"to {args.out}")
    if log.unsigned_records:
        print(f"  note: the last {_plural(log.unsigned_records, 'record')} are not covered by it yet")
    return 0


def show(args: argparse.Namespace) -> int:
    first, stop = parse_seq_range(args.seq)
    audit_dir = find_audit_dir(args.run_dir)
    print(f"audit log {audit_dir} (a listing; `verify` checks it)")
    for line in _listing(audit_dir, first, stop):
        print(line)
    return 0


def _listing(audit_dir: Path, first: int, stop: int | None) -> Iterator[str]:
    def wanted(seq: int) -> bool:
        return seq >= first and (stop is None or seq < stop)

    for _, path in list_segments(audit_dir):
        yield path.name
        reader = SegmentReader(path)
        try:
            for message in reader.messages():
                if message.topic == RECORD_TOPIC:
                    record = AuditRecord.decode(message.data)
                    if wanted(record.seq):
                        yield f"  record {record.seq}  hash {record.hash.hex()[:16]}  prev {record.prev.hex()[:16]}"
                        for line in json.dumps(record.body, indent=2, ensure_ascii=False).splitlines():
                            yield "    " + line
                elif message.topic == CHECKPOINT_TOPIC:
                    cp = SignedCheckpoint.decode(message.data).checkpoint
                    if wanted(cp.tree_size) or (stop is not None and cp.tree_size == stop):
                        closing = ", closes the segment" if cp.closes_segment else ""
                        yield (f"  checkpoint: {_plural(cp.tree_size, 'record')}, root {cp.root_hash.hex()[:16]}, "
                               f"key {cp.key_id[:16]}, {_when(cp.timestamp_ms)}{closing}")
                elif message.topic == SEGMENT_TOPIC:
                    start = SegmentStart.decode(message.data)
                    yield (f"  start: origin {start.origin!r}, continues at seq {start.first_seq}, "
                           f"key {start.key_id[:16]}, writer {dict(start.writer)}")
        except (MalformedMessage, SegmentCorrupt) as err:
            raise UserError(f"cannot list past this point ({err})", file=path,
                            fix="run `python -m defoneos_mava.audit verify` on the run folder for the diagnosis") from None
        if reader.torn_bytes:
            yield f"  ({reader.torn_bytes} bytes of an unfinished write at the end)"


def parse_seq_range(text: str | None) -> tuple[int, int | None]:
    """``A:B`` -> records A to B-1; ``A:`` from A on; ``:B`` up to B-1; ``A`` record A alone."""
    if text is None:
        return 0, None
    bad = UserError(f"{text!r} is not a record range", field="--seq",
                    fix="write --seq 10:20 (records 10 to 19), --seq 10: , --seq :20 or --seq 7")
    start, colon, stop = text.partition(":")
    try:
        first = int(start) if start else 0
        end = (int(stop) if stop else None) if colon else first + 1
    except ValueError:
        raise bad from None
    if first < 0 or (end is not None and end < first):
        raise bad
    return first, end


def _when(timestamp_ms: int) -> str:
    return datetime.fromtimestamp(timestamp_ms / 1000, UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _plural(n: int, word: str) -> str:
    return f"{n} {word}" + ("" if n == 1 else "s")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m defoneos_mava.audit", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)

    k = sub.add_parser("keygen", help="write an Ed25519 key pair for signing audit logs")
    k.add_argument("--out", required=True, type=Path, help="folder for audit_ed25519 and audit_ed25519.pub")
    k.add_argument("--force", action="store_true", help="replace an existing key pair")
    k.set_defaults(run=keygen)

    v = sub.add_parser("verify", help="check a run's audit log")
    v.add_argument("run_dir", type=Path, help="run folder (or its audit/ folder)")
    v.add_argument("--key", type=Path, help="pin the signer: its public key file (audit_ed25519.pub)")
    v.add_argument("--trusted", type=Path, help="a checkpoint kept outside the log: detects rollback and forks")
    v.add_argument("--require-closed", action="store_true",
                   help="fail unless the log was closed (use once the run is over)")
    v.set_defaults(run=verify)

    s = sub.add_parser("show", help="print a run's audit records readably")
    s.add_argument("run_dir", type=Path, help="run folder (or its audit/ folder)")
    s.add_argument("--seq", help="records A:B (A to B-1), A:, :B or a single seq")
    s.set_defaults(run=show)

    c = sub.add_parser("checkpoint", help="verify, then save the latest signed checkpoint to a file")
    c.add_argument("run_dir", type=Path, help="run folder (or its audit/ folder)")
    c.add_argument("--out", required=True, type=Path, help="file to write (keep it outside the run folder)")
    c.add_argument("--key", type=Path, help="pin the signer: its public key file")
    c.set_defaults(run=checkpoint)
    return p


@exit_on_user_error
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
