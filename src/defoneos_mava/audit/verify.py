"""Verification of an audit log: every check, in file order, stopping at the first failure.

Per segment (``segment-0000.mcap``, ``segment-0001.mcap``, ... with no gaps): the MCAP structure
and CRCs (``segment.SegmentReader``); the segment-start message (right index, same origin and key
as the rest of the log, continues the chain at the next seq and last hash, restates the log's last
checkpoint verbatim). Per record: canonical bytes, ``seq`` contiguous, ``prev`` equal to the
previous record's hash. Per checkpoint: same origin, key and segment, ``tree_size`` equal to the
records so far, ``root_hash`` equal to the RFC 9162 root recomputed from them, an Ed25519
signature valid under the log's key, and nothing after a closing checkpoint.

The key is the one pinned by the caller, or else the one the log itself declares. A self-declared
key proves only that the log is self-consistent: whoever rewrote it could have signed it anew.

A log that checks only itself cannot see that its newest part was cut off, or that it was swapped
for an older honest copy. A trusted checkpoint, kept outside the log, closes that gap: a trusted
tree larger than the log means rollback; a trusted root that disagrees with the log's first
``tree_size`` records means a fork. The consistency proof from the trusted checkpoint to the log's
latest one is checked as an RFC 9162 verifier would, from the two roots alone.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

from ..errors import UserError
from .keys import key_id, public_key_from_raw, raw_public_key
from .merkle import MerkleAccumulator, consistency_proof, root_hash, verify_consistency
from .messages import (
    GENESIS_HASH,
    AuditRecord,
    MalformedMessage,
    SegmentStart,
    SignedCheckpoint,
)
from .segment import (
    CHECKPOINT_TOPIC,
    RECORD_TOPIC,
    SEGMENT_TOPIC,
    SegmentCorrupt,
    SegmentMessage,
    SegmentReader,
    list_segments,
    segment_name,
)

AUDIT_DIR = "audit"
ALTERED = "the audit log was altered or damaged after it was written; restore the run's audit folder from a trusted copy"


class VerificationError(UserError):
    """The log fails a check. ``file`` is the segment, ``field`` the record or checkpoint."""

    def __init__(self, message: str, *, file: Path | str | None = None, field: str | None = None,
                 fix: str = ALTERED) -> None:
        super().__init__(message, file=file, field=field, fix=fix)


class NothingDurable(VerificationError):
    """No segment got as far as its first chunk: the writer died inside its first ``open``."""


@dataclasses.dataclass(frozen=True)
class SegmentSummary:
    index: int
    path: Path
    started: bool  # holds its segment-start message (false: the writer died while creating it)
    records: int
    checkpoints: int
    closed: bool  # ends with its signed closing checkpoint
    has_footer: bool  # the MCAP summary and footer were written
    torn_bytes: int  # bytes at the end that were never durable


@dataclasses.dataclass(frozen=True)
class VerifiedLog:
    audit_dir: Path
    origin: str
    public_key: Ed25519PublicKey
    key_pinned: bool
    size: int  # records
    last_hash: bytes  # what the next record's prev must be
    leaf_hashes: tuple[bytes, ...]
    latest_checkpoint: SignedCheckpoint | None
    segments: tuple[SegmentSummary, ...]
    trusted: SignedCheckpoint | None
    notes: tuple[str, ...]

    @property
    def key_id(self) -> str:
        return key_id(self.public_key)

    @property
    def root(self) -> bytes:
        return root_hash(self.leaf_hashes)

    @property
    def closed(self) -> bool:
        return self.segments[-1].closed

    @property
    def unsigned_records(self) -> int:
        signed = self.latest_checkpoint.checkpoint.tree_size if self.latest_checkpoint else 0
        return self.size - signed

    def summary_line(self) -> str:
        key = "(pinned)" if self.key_pinned else "(signature self-consistent, key not pinned)"
        return (f"OK: {_plural(self.size, 'record')} in {_plural(len(self.segments), 'segment')}, root {self.root.hex()}, "
                f"signed by key {self.key_id} {key}")


def find_audit_dir(path: str | Path) -> Path:
    """The audit folder of a run folder, or ``path`` itself when it holds segments."""
    path = Path(path)
    if not path.exists():
        raise UserError("run folder not found", file=path, fix="pass the run folder (it holds audit/segment-0000.mcap)")
    if not path.is_dir():
        raise UserError("is not a folder", file=path, fix="pass the run folder, not a file in it")
    for candidate in (path / AUDIT_DIR, path):
        if candidate.is_dir() and list_segments(candidate):
            return candidate
    raise UserError("holds no audit log (no audit/segment-*.mcap)", file=path,
                    fix="pass the folder of a run that wrote an audit log")


def verify_log(
    path: str | Path,
    *,
    public_key: Ed25519PublicKey | None = None,
    trusted: SignedCheckpoint | None = None,
    require_closed: bool = False,
    on_record: Callable[[AuditRecord], None] | None = None,
) -> VerifiedLog:
    """Check the whole log at ``path`` (a run folder or its audit folder); raise at the first failure."""
    walk = _Walk(find_audit_dir(path), public_key, on_record)
    for index, segment_path in list_segments(walk.audit_dir):
        walk.segment(index, segment_path)
    log = walk.result()
    if trusted is not None:
        log = _check_trusted(log, trusted)
    if require_closed and not log.closed:
        last = log.segments[-1]
        raise VerificationError(
            "the log is not closed: its last segment ends without a closing checkpoint (a writer that "
            "stopped, was killed, or is still running; or the end of the log was cut off)",
            file=last.path, fix="if the run is over, compare against a trusted checkpoint (--trusted) to rule out truncation",
        )
    return log


class _Walk:
    """The verifier's state while reading segments in order."""

    def __init__(self, audit_dir: Path, pinned: Ed25519PublicKey | None,
                 on_record: Callable[[AuditRecord], None] | None) -> None:
        self.audit_dir = audit_dir
        self.pinned = pinned
        self.on_record = on_record
        self.origin: str | None = None
        self.public_key_raw: bytes | None = None
        self.public_key: Ed25519PublicKey | None = None
        self.accumulator = MerkleAccumulator()
        self.leaf_hashes: list[bytes] = []
        self.last_hash = GENESIS_HASH
        self.latest: SignedCheckpoint | None = None
        self.segments: list[SegmentSummary] = []
        self.notes: list[str] = []

    @property
    def size(self) -> int:
        return len(self.leaf_hashes)

    def segment(self, index: int, path: Path) -> None:
        if index != len(self.segments):
            raise VerificationError(f"{segment_name(len(self.segments))} is missing (the next file is {path.name})",
                                    file=self.audit_dir)
        reader = SegmentReader(path)
        started = closed = False
        records = checkpoints = 0
        try:
            for message in reader.messages():
                if closed:
                    raise VerificationError("message after the segment's closing checkpoint", file=path,
                                            field=f"byte {message.chunk_offset}")
                if not started:
                    if message.topic != SEGMENT_TOPIC:
                        raise VerificationError("segment does not begin with its segment-start message", file=path)
                    self._start(index, path, message)
                    started = True
                elif message.topic == RECORD_TOPIC:
                    self._record(path, message)
                    records += 1
                elif message.topic == CHECKPOINT_TOPIC:
                    closed = self._checkpoint(index, path, message)
                    checkpoints += 1
                else:
                    raise VerificationError("a second segment-start message", file=path,
                                            field=f"byte {message.chunk_offset}")
        except SegmentCorrupt as err:
            raise VerificationError(f"corrupt MCAP at byte {err.offset}: {err.reason}", file=path) from None
        except OSError as err:
            raise UserError(f"cannot read ({err.strerror})", file=path, fix="check the file's permissions") from None
        if reader.has_footer and not closed:
            raise VerificationError("segment has an MCAP footer but no closing checkpoint: it was rewritten", file=path)
        summary = SegmentSummary(index, path, started, records, checkpoints, closed, reader.has_footer, reader.torn_bytes)
        self.segments.append(summary)
        self._note(summary)

    def _start(self, index: int, path: Path, message: SegmentMessage) -> None:
        field = "segment start"
        start = _decode(SegmentStart.decode, message, path, field)
        if start.segment != index:
            raise VerificationError(f"says it is segment {start.segment}, but the file is segment {index}", file=path, field=field)
        if self.origin is None:
            self._adopt_key(start, path)
            self.origin = start.origin
        else:
            if start.origin != self.origin:
                raise VerificationError(f"origin {start.origin!r} differs from the log's {self.origin!r}", file=path, field=field)
            if start.public_key != self.public_key_raw:
                raise VerificationError(f"signing key changes mid-log (to {start.key_id})", file=path, field=field)
        if start.first_seq != self.size:
            raise VerificationError(
                f"continues the chain at seq {start.first_seq}, but {self.size} records precede it "
                "(records were removed from, or added to, an earlier segment)", file=path, field=field)
        if start.prev != self.last_hash:
            raise VerificationError("does not continue from the hash of the last record before it", file=path, field=field)
        restated = None if start.restated is None else start.restated.to_bytes()
        latest = None if self.latest is None else self.latest.to_bytes()
        if restated != latest:
            raise VerificationError("does not restate the log's last checkpoint before this segment", file=path, field=field)

    def _adopt_key(self, start: SegmentStart, path: Path) -> None:
        if self.pinned is not None and start.public_key != raw_public_key(self.pinned):
            raise VerificationError(
                f"the log is signed by key {start.key_id}, not by the pinned key {key_id(self.pinned)}",
                file=path, field="segment start",
                fix="verify with the public key of the run that wrote this log; if it is the right key, the log was forged",
            )
        try:
            self.public_key = public_key_from_raw(start.public_key)
        except ValueError:
            raise VerificationError("segment.public_key is not an Ed25519 public key", file=path, field="segment start") from None
        self.public_key_raw = start.public_key

    def _record(self, path: Path, message: SegmentMessage) -> None:
        field = f"record {self.size}"
        record = _decode(AuditRecord.decode, message, path, field)
        if record.seq != self.size:
            raise VerificationError(
                f"has seq {record.seq} where seq {self.size} belongs (records reordered, removed or repeated)",
                file=path, field=field)
        if record.prev != self.last_hash:
            raise VerificationError(
                f"prev {record.prev.hex()} is not the hash of the record before it ({self.last_hash.hex()})",
                file=path, field=field)
        if message.sequence != record.seq & 0xFFFFFFFF:
            raise VerificationError("MCAP sequence number disagrees with the record's seq", file=path, field=field)
        self.leaf_hashes.append(record.leaf_hash)
        self.accumulator.append(record.leaf_hash)
        self.last_hash = record.hash
        if self.on_record is not None:
            self.on_record(record)

    def _checkpoint(self, index: int, path: Path, message: SegmentMessage) -> bool:
        field = f"checkpoint after record {self.size - 1}" if self.size else "checkpoint before record 0"
        signed = _decode(SignedCheckpoint.decode, message, path, field)
        cp = signed.checkpoint
        if cp.origin != self.origin:
            raise VerificationError(f"origin {cp.origin!r} differs from the log's {self.origin!r}", file=path, field=field)
        if cp.key_id != key_id(self.public_key_raw):
            raise VerificationError(f"names key {cp.key_id}, but the log is signed by key {key_id(self.public_key_raw)}",
                                    file=path, field=field)
        if cp.segment != index:
            raise VerificationError(f"belongs to segment {cp.segment}, but sits in segment {index}", file=path, field=field)
        if cp.tree_size != self.size:
            raise VerificationError(f"covers {cp.tree_size} records, but {self.size} precede it", file=path, field=field)
        if cp.root_hash != self.accumulator.root():
            raise VerificationError(
                f"Merkle root {cp.root_hash.hex()} does not match the {self.size} records before it "
                f"({self.accumulator.root().hex()}): a record was altered", file=path, field=field)
        if not signed.signature_valid(self.public_key):
            raise VerificationError("signature is not valid under the log's key: the checkpoint was altered or forged",
                                    file=path, field=field)
        self.latest = signed
        return cp.closes_segment

    def _note(self, s: SegmentSummary) -> None:
        if not s.started:
            self.notes.append(f"{s.path.name} holds nothing durable (the writer stopped while creating it)")
        elif not s.closed:
            self.notes.append(f"{s.path.name} ends without a closing checkpoint (the writer stopped, was killed, "
                              "or is still running)")
        elif not s.has_footer:
            self.notes.append(f"{s.path.name} is closed but its MCAP index was never written (the writer stopped while finishing)")
        if s.torn_bytes:
            self.notes.append(f"{s.path.name}: {s.torn_bytes} bytes of an unfinished write at its end ignored")

    def result(self) -> VerifiedLog:
        if self.origin is None:
            raise NothingDurable(
                "no segment holds a segment-start message: nothing of this log was ever durable "
                "(the writer stopped while creating it)",
                file=self.audit_dir, fix="resuming the run starts the log afresh; there is nothing to verify")
        if len(self.segments) > 1:
            for s in self.segments[:-1]:
                if s.started and not s.closed:
                    self.notes.append(f"{s.path.name} was resumed in a later segment, which continues its chain")
        log = VerifiedLog(
            audit_dir=self.audit_dir,
            origin=self.origin,
            public_key=self.public_key,
            key_pinned=self.pinned is not None,
            size=self.size,
            last_hash=self.last_hash,
            leaf_hashes=tuple(self.leaf_hashes),
            latest_checkpoint=self.latest,
            segments=tuple(self.segments),
            trusted=None,
            notes=tuple(self.notes),
        )
        if log.unsigned_records:
            log = dataclasses.replace(log, notes=log.notes + (
                f"the last {_plural(log.unsigned_records, 'record')} are hash-linked but not yet covered by a signed checkpoint",))
        return log


def _check_trusted(log: VerifiedLog, trusted: SignedCheckpoint) -> VerifiedLog:
    cp = trusted.checkpoint
    field = f"trusted checkpoint of size {cp.tree_size}"
    where = log.audit_dir
    if cp.key_id != log.key_id:
        raise VerificationError(f"is signed by key {cp.key_id}, the log by key {log.key_id}", file=where, field=field,
                                fix="pass a checkpoint of this run's log (or this log was re-signed by someone else)")
    if not trusted.signature_valid(log.public_key):
        raise VerificationError("signature is not valid under the log's key", file=where, field=field,
                                fix="the trusted checkpoint file was altered; fetch it again from where you keep it")
    if cp.origin != log.origin:
        raise VerificationError(f"is for log {cp.origin!r}, this log is {log.origin!r}", file=where, field=field,
                                fix="pass a checkpoint of this run's log")
    if cp.tree_size > log.size:
        raise VerificationError(
            f"rollback detected: the log holds {log.size} records, but a checkpoint you trust vouches for "
            f"{cp.tree_size} (the log was cut short or replaced by an older copy)", file=where, field=field,
            fix="find the newer copy of this log; this one lost records")
    if root_hash(log.leaf_hashes[: cp.tree_size]) != cp.root_hash:
        kind = "same size, different root" if cp.tree_size == log.size else (
            f"the log's first {cp.tree_size} records differ from what it vouches for")
        raise VerificationError(f"fork detected: {kind}", file=where, field=field,
                                fix="this log's history was rewritten; only the one matching the trusted checkpoint is genuine")
    latest = log.latest_checkpoint
    note = f"consistent with the trusted checkpoint of size {cp.tree_size}"
    if latest is not None and cp.tree_size <= latest.checkpoint.tree_size:
        new_size = latest.checkpoint.tree_size
        proof = consistency_proof(log.leaf_hashes[:new_size], cp.tree_size)
        if not verify_consistency(cp.tree_size, new_size, cp.root_hash, latest.checkpoint.root_hash, proof):
            raise VerificationError("consistency proof to the log's latest checkpoint fails", file=where, field=field)
        note += f" (RFC 9162 consistency proof to size {new_size}: {len(proof)} hashes)"
    return dataclasses.replace(log, trusted=trusted, notes=log.notes + (note,))


def _decode(decode, message: SegmentMessage, path: Path, field: str):
    try:
        return decode(message.data)
    except MalformedMessage as err:
        raise VerificationError(f"malformed ({err})", file=path, field=field) from None


def _plural(n: int, word: str) -> str:
    return f"{n} {word}" + ("" if n == 1 else "s")
