"""The statement reviewers vote on: exactly which checkpoint, judged by which evaluation report,
at which point of the audit log, for which stage, until when.

Its digest (SHA-256 of its canonical JSON) is what every verdict signs, so a verdict counts for
this statement and nothing else: another checkpoint, another report or a later expiry is
another digest. The checkpoint digest is the SHA-256 of the checkpoint file's bytes (what
``sha256sum`` prints), so a reviewer can check it with standard tools, and it covers the
checkpoint's document (stage, gate results) as well as its weights.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from ..errors import UserError
from .canonical import digest_of, sha256_hex
from .fields import HEX64, in_file, need, need_format, need_hex, need_int, need_object, need_str, only_keys, optional_int
from .files import read_bytes, read_json

FORMAT = "defoneos-mava-statement/1"
STATEMENT_FIX = "write it with python -m defoneos_mava.council statement (see docs/council.md)"


@dataclasses.dataclass(frozen=True)
class AuditCheckpoint:
    """A point of the audit log: how many records it held and the Merkle root over them."""

    size: int
    root: str  # lowercase hex of the 32-byte root


@dataclasses.dataclass(frozen=True)
class Statement:
    checkpoint_sha256: str
    report_sha256: str
    audit: AuditCheckpoint
    stage: str
    expires: int  # unix seconds; no verdict on it counts afterwards
    issued: int | None = None  # unix seconds; informational

    def to_json(self) -> dict:
        return {
            "format": FORMAT,
            "checkpoint_sha256": self.checkpoint_sha256,
            "report_sha256": self.report_sha256,
            "audit": {"size": self.audit.size, "root": self.audit.root},
            "stage": self.stage,
            "expires": self.expires,
            "issued": self.issued,
        }

    @property
    def digest(self) -> str:
        return digest_of(self.to_json())

    def expired_at(self, now: int) -> bool:
        return now >= self.expires


def parse_audit_checkpoint(data: object, field: str = "audit") -> AuditCheckpoint:
    obj = need_object(data, field)
    return AuditCheckpoint(size=need_int(obj, "size", field, minimum=0), root=need_hex(obj, "root", field, 32).hex())


def parse_statement(data: object) -> Statement:
    obj = need_object(data, "(statement)")
    need_format(obj, FORMAT, STATEMENT_FIX)
    only_keys(obj, {"format", "checkpoint_sha256", "report_sha256", "audit", "stage", "expires", "issued"}, "(statement)")
    return Statement(
        checkpoint_sha256=need_hex(obj, "checkpoint_sha256", "", 32).hex(),
        report_sha256=need_hex(obj, "report_sha256", "", 32).hex(),
        audit=parse_audit_checkpoint(need(obj, "audit", "")),
        stage=need_str(obj, "stage", ""),
        expires=need_int(obj, "expires", ""),
        issued=optional_int(obj, "issued", ""),
    )


def load_statement(path: str | Path) -> Statement:
    try:
        return parse_statement(read_json(path, "statement", STATEMENT_FIX))
    except UserError as err:
        raise (err if err.file else in_file(err, path)) from None


def file_sha256(path: str | Path, what: str) -> str:
    return sha256_hex(read_bytes(path, what, f"check the path of the {what}"))


def audit_checkpoint_from(size: int | None, root: str | None, path: str | Path | None) -> AuditCheckpoint:
    """The audit checkpoint from ``--audit-size/--audit-root`` or from a JSON file with ``size``
    and ``root`` (other keys, such as the log's signature, are left to the audit room)."""
    if path is not None:
        if size is not None or root is not None:
            raise UserError("give the audit checkpoint once: either --audit FILE or --audit-size with --audit-root", field="--audit")
        data = read_json(path, "audit checkpoint", "give a JSON file with integer 'size' and hex 'root'")
        try:
            obj = need_object(data, "(audit checkpoint)")
            return parse_audit_checkpoint({k: obj[k] for k in ("size", "root") if k in obj}, "")
        except UserError as err:
            raise in_file(err, path) from None
    if size is None or root is None:
        raise UserError("the statement needs the audit checkpoint", field="--audit-size/--audit-root", fix="pass --audit-size N --audit-root HEX, or --audit FILE")
    root = root.lower()
    if not HEX64.match(root):
        raise UserError(f"must be 64 hex digits (a SHA-256 Merkle root), got {root!r:.80}", field="--audit-root")
    if size < 0:
        raise UserError("must not be negative", field="--audit-size")
    return AuditCheckpoint(size=size, root=root)
