"""The audit room: a signed, hash-chained, crash-safe log of every batch of episodes (docs/audit.md).

Writer: ``AuditLog.open(run_dir, key, origin=...)`` -> ``append`` / ``checkpoint`` / ``close``.
Reader: ``verify_log(run_dir, public_key=..., trusted=...)``. Keys: ``generate_key_files``,
``load_signing_key``, ``load_public_key``. Record fields for the runner: ``fields``. The on-device
trajectory digest lives in ``digest`` (it imports JAX, so it is not imported here).
"""

from .canonical import CanonicalJSONError, canonical_json, parse_canonical
from .keys import KeyFiles, generate_key_files, key_id, load_public_key, load_signing_key
from .log import AuditLog
from .messages import GENESIS_HASH, AuditRecord, Checkpoint, SignedCheckpoint
from .verify import VerificationError, VerifiedLog, find_audit_dir, verify_log

__all__ = [
    "GENESIS_HASH",
    "AuditLog",
    "AuditRecord",
    "CanonicalJSONError",
    "Checkpoint",
    "KeyFiles",
    "SignedCheckpoint",
    "VerificationError",
    "VerifiedLog",
    "canonical_json",
    "find_audit_dir",
    "generate_key_files",
    "key_id",
    "load_public_key",
    "load_signing_key",
    "parse_canonical",
    "verify_log",
]
