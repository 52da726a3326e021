"""The three messages an audit segment holds, their canonical JSON forms, and checkpoint signing.

- ``AuditRecord`` (topic ``/audit/records``): ``{"seq", "prev", "body"}``. ``seq`` counts records
  from 0 across the whole log; ``prev`` is the SHA-256 of the previous record's canonical bytes
  (the genesis value, 32 zero bytes, for record 0); ``body`` is the caller's JSON object. The
  record's hash is SHA-256 of its canonical bytes; its Merkle leaf is those same bytes.
- ``SignedCheckpoint`` (topic ``/audit/checkpoints``): ``{"checkpoint": {...}, "signature"}``,
  an Ed25519 signature over a context string plus the canonical checkpoint, which names the log
  (origin), its size, the Merkle root over all records so far, the time, the key id and the segment.
- ``SegmentStart`` (topic ``/audit/segment``): the first message of every segment file: where the
  chain stands (next seq, last record hash), the signing public key, and a verbatim restatement of
  the log's last signed checkpoint before this segment.

Decoding is strict (exact field sets, lowercase hex of the right length, canonical bytes): a
message that decodes is one this code could have written.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from ..errors import UserError
from .canonical import CanonicalJSONError, canonical_json, parse_canonical
from ..fileio import atomic_write
from .keys import key_id, raw_public_key
from .merkle import HASH_SIZE, leaf_hash

GENESIS_HASH = bytes(HASH_SIZE)
CHECKPOINT_FORMAT = "defoneos-mava/audit-checkpoint/1"
SEGMENT_FORMAT = "defoneos-mava/audit-segment/1"
# Signing a context string with the checkpoint means a signature made for some other purpose
# with the same key can never be replayed as an audit checkpoint.
SIGNATURE_CONTEXT = b"defoneos-mava/audit-checkpoint/1\n"
SIGNATURE_SIZE = 64


class MalformedMessage(ValueError):
    """Bytes that are not a well-formed audit message; ``field`` names the offending part."""

    def __init__(self, field: str, reason: str) -> None:
        self.field = field
        self.reason = reason
        super().__init__(f"{field}: {reason}")


def sha256(data: bytes) -> bytes:
    return hashlib.sha256(data).digest()


@dataclasses.dataclass(frozen=True)
class AuditRecord:
    seq: int
    prev: bytes
    body: Mapping[str, Any]
    canonical: bytes  # the exact bytes stored, hashed and used as the Merkle leaf

    @classmethod
    def build(cls, seq: int, prev: bytes, body: Mapping[str, Any]) -> AuditRecord:
        if not isinstance(body, Mapping):
            raise TypeError(f"an audit record body is a dict, not {type(body).__name__}")
        canonical = canonical_json({"seq": seq, "prev": prev.hex(), "body": body})
        return cls(seq, prev, parse_canonical(canonical)["body"], canonical)

    @classmethod
    def decode(cls, data: bytes) -> AuditRecord:
        obj = _parse(data, "record")
        _exact_fields(obj, {"seq", "prev", "body"}, "record")
        body = obj["body"]
        if not isinstance(body, dict):
            raise MalformedMessage("record.body", "is not an object")
        return cls(_count(obj["seq"], "record.seq"), _hex(obj["prev"], HASH_SIZE, "record.prev"), body, data)

    @property
    def hash(self) -> bytes:
        return sha256(self.canonical)

    @property
    def leaf_hash(self) -> bytes:
        return leaf_hash(self.canonical)


@dataclasses.dataclass(frozen=True)
class Checkpoint:
    origin: str
    tree_size: int
    root_hash: bytes
    timestamp_ms: int
    key_id: str
    segment: int
    closes_segment: bool

    def to_json(self) -> dict[str, Any]:
        return {
            "format": CHECKPOINT_FORMAT,
            "origin": self.origin,
            "tree_size": self.tree_size,
            "root_hash": self.root_hash.hex(),
            "timestamp_ms": self.timestamp_ms,
            "key_id": self.key_id,
            "segment": self.segment,
            "closes_segment": self.closes_segment,
        }

    @classmethod
    def from_json(cls, obj: Any) -> Checkpoint:
        _exact_fields(obj, CHECKPOINT_FIELDS, "checkpoint")
        if obj["format"] != CHECKPOINT_FORMAT:
            raise MalformedMessage("checkpoint.format", f"is {obj['format']!r}, expected {CHECKPOINT_FORMAT!r}")
        return cls(
            origin=_text(obj["origin"], "checkpoint.origin"),
            tree_size=_count(obj["tree_size"], "checkpoint.tree_size"),
            root_hash=_hex(obj["root_hash"], HASH_SIZE, "checkpoint.root_hash"),
            timestamp_ms=_count(obj["timestamp_ms"], "checkpoint.timestamp_ms"),
            key_id=_hex(obj["key_id"], HASH_SIZE, "checkpoint.key_id").hex(),
            segment=_count(obj["segment"], "checkpoint.segment"),
            closes_segment=_flag(obj["closes_segment"], "checkpoint.closes_segment"),
        )

    def signed_message(self) -> bytes:
        return SIGNATURE_CONTEXT + canonical_json(self.to_json())


CHECKPOINT_FIELDS = {"format", "origin", "tree_size", "root_hash", "timestamp_ms", "key_id", "segment", "closes_segment"}


@dataclasses.dataclass(frozen=True)
class SignedCheckpoint:
    checkpoint: Checkpoint
    signature: bytes

    @classmethod
    def sign(cls, checkpoint: Checkpoint, key: Ed25519PrivateKey) -> SignedCheckpoint:
        if checkpoint.key_id != key_id(key.public_key()):
            raise ValueError("checkpoint names a different key than the one signing it")
        return cls(checkpoint, key.sign(checkpoint.signed_message()))

    def signature_valid(self, public_key: Ed25519PublicKey) -> bool:
        try:
            public_key.verify(self.signature, self.checkpoint.signed_message())
        except InvalidSignature:
            return False
        return True

    def to_json(self) -> dict[str, Any]:
        return {"checkpoint": self.checkpoint.to_json(), "signature": self.signature.hex()}

    def to_bytes(self) -> bytes:
        return canonical_json(self.to_json())

    @classmethod
    def from_json(cls, obj: Any) -> SignedCheckpoint:
        _exact_fields(obj, {"checkpoint", "signature"}, "signed checkpoint")
        return cls(Checkpoint.from_json(obj["checkpoint"]), _hex(obj["signature"], SIGNATURE_SIZE, "signature"))

    @classmethod
    def decode(cls, data: bytes) -> SignedCheckpoint:
        return cls.from_json(_parse(data, "signed checkpoint"))

    def save(self, path: str | Path) -> None:
        """Write this checkpoint to its own file (for ``verify --trusted`` later), atomically."""
        atomic_write(Path(path), self.to_bytes() + b"\n")

    @classmethod
    def load(cls, path: str | Path) -> SignedCheckpoint:
        path = Path(path)
        if not path.is_file():
            raise UserError("trusted checkpoint file not found", file=path,
                            fix="pass a file written by `python -m defoneos_mava.audit checkpoint RUN_DIR --out FILE`")
        try:
            return cls.decode(path.read_bytes().rstrip(b"\n"))
        except MalformedMessage as err:
            raise UserError(f"not a signed audit checkpoint ({err.reason})", file=path, field=err.field,
                            fix="pass a file written by `python -m defoneos_mava.audit checkpoint RUN_DIR --out FILE`") from None


@dataclasses.dataclass(frozen=True)
class SegmentStart:
    origin: str
    segment: int
    public_key: bytes  # raw 32 bytes: a verifier without a pinned key checks signatures against this
    first_seq: int
    prev: bytes
    restated: SignedCheckpoint | None
    writer: Mapping[str, str]

    @property
    def key_id(self) -> str:
        return key_id(self.public_key)

    def to_bytes(self) -> bytes:
        return canonical_json({
            "format": SEGMENT_FORMAT,
            "origin": self.origin,
            "segment": self.segment,
            "public_key": self.public_key.hex(),
            "key_id": self.key_id,
            "first_seq": self.first_seq,
            "prev": self.prev.hex(),
            "restated_checkpoint": None if self.restated is None else self.restated.to_json(),
            "writer": dict(self.writer),
        })

    @classmethod
    def decode(cls, data: bytes) -> SegmentStart:
        obj = _parse(data, "segment start")
        _exact_fields(obj, {"format", "origin", "segment", "public_key", "key_id", "first_seq", "prev",
                            "restated_checkpoint", "writer"}, "segment start")
        if obj["format"] != SEGMENT_FORMAT:
            raise MalformedMessage("segment.format", f"is {obj['format']!r}, expected {SEGMENT_FORMAT!r}")
        public_key = _hex(obj["public_key"], 32, "segment.public_key")
        if _hex(obj["key_id"], HASH_SIZE, "segment.key_id").hex() != key_id(public_key):
            raise MalformedMessage("segment.key_id", "is not the SHA-256 of segment.public_key")
        writer = obj["writer"]
        if not isinstance(writer, dict) or not all(isinstance(v, str) for v in writer.values()):
            raise MalformedMessage("segment.writer", "is not an object of strings")
        restated = obj["restated_checkpoint"]
        return cls(
            origin=_text(obj["origin"], "segment.origin"),
            segment=_count(obj["segment"], "segment.segment"),
            public_key=public_key,
            first_seq=_count(obj["first_seq"], "segment.first_seq"),
            prev=_hex(obj["prev"], HASH_SIZE, "segment.prev"),
            restated=None if restated is None else SignedCheckpoint.from_json(restated),
            writer=writer,
        )


def public_key_bytes(key: Ed25519PrivateKey | Ed25519PublicKey) -> bytes:
    return raw_public_key(key.public_key() if isinstance(key, Ed25519PrivateKey) else key)


def _parse(data: bytes, what: str) -> Any:
    try:
        return parse_canonical(data)
    except CanonicalJSONError as err:
        raise MalformedMessage(what, err.reason) from None


def _exact_fields(obj: Any, expected: set[str], what: str) -> None:
    if not isinstance(obj, dict):
        raise MalformedMessage(what, "is not a JSON object")
    missing, extra = expected - obj.keys(), obj.keys() - expected
    if missing or extra:
        parts = ([f"missing {sorted(missing)}"] if missing else []) + ([f"unexpected {sorted(extra)}"] if extra else [])
        raise MalformedMessage(what, "; ".join(parts))


def _hex(value: Any, size: int, field: str) -> bytes:
    if not isinstance(value, str) or len(value) != 2 * size or value != value.lower():
        raise MalformedMessage(field, f"is not {size} bytes of lowercase hex")
    try:
        return bytes.fromhex(value)
    except ValueError:
        raise MalformedMessage(field, f"is not {size} bytes of lowercase hex") from None


def _count(value: Any, field: str) -> int:
    if type(value) is not int or value < 0:
        raise MalformedMessage(field, "is not a non-negative integer")
    return value


def _text(value: Any, field: str) -> str:
    if not isinstance(value, str):
        raise MalformedMessage(field, "is not a string")
    return value


def _flag(value: Any, field: str) -> bool:
    if not isinstance(value, bool):
        raise MalformedMessage(field, "is not true or false")
    return value
