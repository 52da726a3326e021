"""The audit log writer: one hash-chained record per batch of episodes, signed Merkle checkpoints.

    log = AuditLog.open(run_dir, signing_key, origin="run-2025-06-01-a")   # or resume=True
    log.append({"kind": "episode_batch", ...})   # durable when it returns
    log.checkpoint()                             # signed root over all records; durable when it returns
    log.close()                                  # closing checkpoint + MCAP footer

What is durable when (each step is its own MCAP chunk, flushed and fsynced before returning):

- ``open`` returns after the new segment's first chunk (segment-start message + a signed
  checkpoint of the log as it stands) is on disk, so a resumed log re-signs any records its
  predecessor wrote after its last checkpoint.
- ``append`` returns after the record is on disk. Until the next ``checkpoint`` it is hash-linked
  but unsigned: verify reports how many such records end the log.
- ``checkpoint`` returns after the signed checkpoint is on disk.
- ``close`` writes a closing checkpoint (durable first), then the MCAP summary and footer.

A process killed at any moment leaves a prefix of these writes; verification passes on it and
``open(resume=True)`` continues the chain from its last durable record. One writer at a time:
``open`` takes an exclusive lock on the audit folder (released by the kernel if the process dies).
"""

from __future__ import annotations

import fcntl
import os
import platform
import time
from collections.abc import Mapping
from importlib.metadata import version
from pathlib import Path
from types import TracebackType
from typing import Any

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from .. import __version__
from ..errors import UserError
from .keys import key_id
from .merkle import MerkleAccumulator
from .messages import GENESIS_HASH, AuditRecord, Checkpoint, SegmentStart, SignedCheckpoint, public_key_bytes
from .segment import CHECKPOINT_TOPIC, RECORD_TOPIC, SEGMENT_TOPIC, SegmentWriter, list_segments, segment_name
from .verify import AUDIT_DIR, NothingDurable, VerificationError, verify_log

LOCK_FILE = ".writer.lock"


class AuditLog:
    """An open audit log. Build it with ``AuditLog.open``; use it as a context manager or ``close`` it."""

    def __init__(self, *, audit_dir: Path, key: Ed25519PrivateKey, origin: str, segment: int,
                 leaf_hashes: tuple[bytes, ...], last_hash: bytes, latest: SignedCheckpoint | None,
                 lock_fd: int) -> None:
        self.audit_dir = audit_dir
        self.origin = origin
        self.segment = segment
        self.key_id = key_id(key.public_key())
        self._key = key
        self._lock_fd: int | None = lock_fd
        self._accumulator = MerkleAccumulator()
        for leaf in leaf_hashes:
            self._accumulator.append(leaf)
        self._last_hash = last_hash
        self._latest = latest
        self._writer: SegmentWriter | None = None
        self._closing: SignedCheckpoint | None = None
        self._broken = False

    # -- opening ---------------------------------------------------------------------------------

    @classmethod
    def open(cls, run_dir: str | Path, signing_key: Ed25519PrivateKey, *, origin: str | None = None,
             resume: bool = False) -> AuditLog:
        """Start a log in ``run_dir/audit`` (``origin`` names it), or with ``resume`` continue the one
        there in a new segment (it must verify under ``signing_key``; ``origin``, if given, must match)."""
        audit_dir = Path(run_dir) / AUDIT_DIR
        existing = audit_dir.is_dir() and bool(list_segments(audit_dir))
        if not resume and existing:
            raise UserError("already holds an audit log", file=audit_dir,
                            fix="resume the run (which continues the log), or start the run in a fresh folder")
        if resume and not existing:
            raise UserError("holds no audit log to resume", file=audit_dir,
                            fix="check the run folder; a run resumed without its audit log cannot prove its history")
        if not resume and not origin:
            raise ValueError("a new audit log needs an origin (the run's id)")
        audit_dir.mkdir(parents=True, exist_ok=True)
        lock_fd = _lock(audit_dir)
        try:
            if resume:
                log = cls._resumed(audit_dir, signing_key, origin, lock_fd)
            else:
                log = cls(audit_dir=audit_dir, key=signing_key, origin=origin, segment=0, leaf_hashes=(),
                          last_hash=GENESIS_HASH, latest=None, lock_fd=lock_fd)
            log._start_segment()
        except BaseException:
            _unlock(lock_fd)
            raise
        return log

    @classmethod
    def _resumed(cls, audit_dir: Path, key: Ed25519PrivateKey, origin: str | None, lock_fd: int) -> AuditLog:
        next_segment = list_segments(audit_dir)[-1][0] + 1
        try:
            state = verify_log(audit_dir, public_key=key.public_key())
        except NothingDurable:
            # The writer died inside its first open(): no record, no checkpoint ever existed, so no
            # history is lost by starting the chain again (in the next segment file, never over one).
            if not origin:
                raise UserError("the audit log here never got its first segment on disk", file=audit_dir,
                                fix="resume with the run's origin, so a fresh log can be started") from None
            return cls(audit_dir=audit_dir, key=key, origin=origin, segment=next_segment, leaf_hashes=(),
                       last_hash=GENESIS_HASH, latest=None, lock_fd=lock_fd)
        except VerificationError as err:
            raise UserError(f"cannot resume the audit log: {err.message}", file=err.file, field=err.field,
                            fix=f"{err.fix}; a log that fails verification cannot be continued") from None
        if origin is not None and origin != state.origin:
            raise UserError(f"the audit log here belongs to {state.origin!r}, not {origin!r}", file=audit_dir,
                            fix="resume with the run's own id, or start a fresh run folder")
        return cls(audit_dir=audit_dir, key=key, origin=state.origin, segment=next_segment,
                   leaf_hashes=state.leaf_hashes, last_hash=state.last_hash, latest=state.latest_checkpoint,
                   lock_fd=lock_fd)

    def _start_segment(self) -> None:
        path = self.audit_dir / segment_name(self.segment)
        start = SegmentStart(
            origin=self.origin,
            segment=self.segment,
            public_key=public_key_bytes(self._key),
            first_seq=self.size,
            prev=self._last_hash,
            restated=self._latest,
            writer={"defoneos_mava": __version__, "mcap": version("mcap"), "python": platform.python_version()},
        )
        with self._io(path):
            self._writer = SegmentWriter(path)
            self._writer.add(SEGMENT_TOPIC, start.to_bytes(), log_time_ns=time.time_ns())
        self._signed_checkpoint(closes_segment=False)  # commits the segment start with it

    # -- writing ---------------------------------------------------------------------------------

    @property
    def size(self) -> int:
        """Records in the log (all segments)."""
        return self._accumulator.size

    @property
    def last_record_hash(self) -> bytes:
        return self._last_hash

    @property
    def latest_checkpoint(self) -> SignedCheckpoint | None:
        return self._latest

    @property
    def segment_path(self) -> Path:
        return self.audit_dir / segment_name(self.segment)

    def append(self, body: Mapping[str, Any]) -> AuditRecord:
        """Add one record (``body`` must have a canonical JSON form); durable when this returns."""
        writer = self._writable()
        record = AuditRecord.build(self.size, self._last_hash, body)
        with self._io(self.segment_path):
            writer.add(RECORD_TOPIC, record.canonical, log_time_ns=time.time_ns(), sequence=record.seq)
            writer.commit()
        self._accumulator.append(record.leaf_hash)
        self._last_hash = record.hash
        return record

    def checkpoint(self) -> SignedCheckpoint:
        """Sign the Merkle root over every record so far; durable when this returns."""
        self._writable()
        return self._signed_checkpoint(closes_segment=False)

    def close(self) -> SignedCheckpoint:
        """Write the closing checkpoint and the MCAP footer, release the lock. Safe to call twice."""
        if self._closing is not None:
            return self._closing
        writer = self._writable()
        closing = self._signed_checkpoint(closes_segment=True)
        with self._io(self.segment_path):
            writer.finish()
        self._closing = closing
        self._writer = None
        self._release()
        return closing

    def __enter__(self) -> AuditLog:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self._broken:
            self._release()
        elif self._closing is None:
            self.close()

    def _signed_checkpoint(self, *, closes_segment: bool) -> SignedCheckpoint:
        checkpoint = Checkpoint(
            origin=self.origin,
            tree_size=self.size,
            root_hash=self._accumulator.root(),
            timestamp_ms=time.time_ns() // 1_000_000,
            key_id=self.key_id,
            segment=self.segment,
            closes_segment=closes_segment,
        )
        signed = SignedCheckpoint.sign(checkpoint, self._key)
        with self._io(self.segment_path):
            self._writer.add(CHECKPOINT_TOPIC, signed.to_bytes(), log_time_ns=time.time_ns())
            self._writer.commit()
        self._latest = signed
        return signed

    def _writable(self) -> SegmentWriter:
        if self._broken:
            raise RuntimeError("the audit log hit an I/O error; resume it with AuditLog.open(..., resume=True)")
        if self._writer is None:
            raise RuntimeError("the audit log is closed")
        return self._writer

    def _io(self, path: Path) -> _IOGuard:
        return _IOGuard(self, path)

    def _release(self) -> None:
        if self._lock_fd is not None:
            _unlock(self._lock_fd)
            self._lock_fd = None


class _IOGuard:
    """Turns an OS error while writing into a UserError and marks the log unusable: after a failed
    write nobody knows what reached the disk, so only a resume (which reads it back) may continue."""

    def __init__(self, log: AuditLog, path: Path) -> None:
        self.log, self.path = log, path

    def __enter__(self) -> None:
        return None

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc is None or not isinstance(exc, OSError):
            return False
        self.log._broken = True
        if self.log._writer is not None:
            self.log._writer.abandon()
        self.log._release()
        raise UserError(f"could not write the audit log ({exc.strerror or exc})", file=self.path,
                        fix="free disk space or fix the folder's permissions, then resume the run; "
                            "the log continues from what reached the disk") from exc


def _lock(audit_dir: Path) -> int:
    fd = os.open(audit_dir / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise UserError("another process is writing this audit log", file=audit_dir,
                        fix="stop the other run first: two writers would fork the log") from None
    return fd


def _unlock(fd: int) -> None:
    fcntl.flock(fd, fcntl.LOCK_UN)
    os.close(fd)
