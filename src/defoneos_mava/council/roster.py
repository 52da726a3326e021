"""The roster: who may vote on a release, and how many approvals make a quorum.

A reviewer is known by the SHA-256 of their raw 32-byte Ed25519 public key (the key id). The
verifier computes key ids itself from the key bytes; a label in a file is never trusted as an
identity. A roster is refused outright when it could let fewer than a majority decide
(threshold <= n/2), could never decide (threshold > n), or lists the same key material twice
(one person would hold two votes).
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

from ..errors import UserError
from .canonical import digest_of
from .fields import in_file, need, need_bool, need_format, need_hex, need_int, need_object, need_str, only_keys, optional_int
from .files import read_json

FORMAT = "defoneos-mava-roster/1"
DEFAULT_REVIEWERS = 33
DEFAULT_THRESHOLD = 23
ROSTER_FIX = "see docs/council.md for the roster format (python -m defoneos_mava.council init writes one)"


def key_id(public_key: bytes) -> str:
    """A reviewer's identity: SHA-256 (hex) of the raw public key bytes."""
    return hashlib.sha256(public_key).hexdigest()


@dataclasses.dataclass(frozen=True)
class Reviewer:
    name: str  # the roster's label for a person; informational only
    public_key: bytes  # raw 32-byte Ed25519 key
    revoked: bool = False
    expires: int | None = None  # unix seconds; this entry's votes stop counting then

    @property
    def key_id(self) -> str:
        return key_id(self.public_key)


@dataclasses.dataclass(frozen=True)
class Roster:
    version: int
    expires: int  # unix seconds; after this the roster approves nothing
    threshold: int  # approvals from distinct usable keys needed
    reviewers: tuple[Reviewer, ...]

    @property
    def size(self) -> int:
        return len(self.reviewers)

    def by_key_id(self) -> dict[str, Reviewer]:
        return {r.key_id: r for r in self.reviewers}

    def to_json(self) -> dict:
        return {
            "format": FORMAT,
            "version": self.version,
            "expires": self.expires,
            "threshold": self.threshold,
            "reviewers": [
                {"id": r.name, "key_id": r.key_id, "public_key": r.public_key.hex(), "revoked": r.revoked, "expires": r.expires}
                for r in self.reviewers
            ],
        }

    @property
    def digest(self) -> str:
        return digest_of(self.to_json())


def check_threshold(threshold: int, size: int) -> None:
    """A quorum must be a strict majority that can be reached: n/2 < threshold <= n."""
    if 2 * threshold <= size:
        raise UserError(
            f"roster refused: threshold {threshold} of {size} reviewers is not more than half, so two disjoint groups could each approve",
            field="threshold", fix=f"use a threshold of at least {size // 2 + 1}",
        )
    if threshold > size:
        raise UserError(f"roster refused: threshold {threshold} is more than the {size} reviewers listed, so nothing could be approved", field="threshold", fix=f"use at most {size}")


def _reviewer(entry: object, field: str) -> Reviewer:
    obj = need_object(entry, field)
    only_keys(obj, {"id", "key_id", "public_key", "revoked", "expires"}, field)
    public_key = need_hex(obj, "public_key", field, 32)
    try:
        Ed25519PublicKey.from_public_bytes(public_key)
    except ValueError:
        raise UserError("is not an Ed25519 public key", field=f"{field}.public_key") from None
    reviewer = Reviewer(name=need_str(obj, "id", field), public_key=public_key, revoked=need_bool(obj, "revoked", field, False), expires=optional_int(obj, "expires", field))
    claimed = obj.get("key_id")
    if claimed is not None and claimed != reviewer.key_id:
        # The id is recomputed anyway; a mismatch means the entry was edited by hand or mixed up.
        raise UserError(f"roster refused: key_id does not match the public key (it is {reviewer.key_id})", field=f"{field}.key_id", fix="drop key_id or correct it; it is always recomputed from public_key")
    return reviewer


def parse_roster(data: object) -> Roster:
    """A checked ``Roster`` from parsed JSON, or a ``UserError`` saying why it is refused."""
    obj = need_object(data, "(roster)")
    need_format(obj, FORMAT, ROSTER_FIX)
    only_keys(obj, {"format", "version", "expires", "threshold", "reviewers"}, "(roster)")
    entries = need(obj, "reviewers", "")
    if not isinstance(entries, list) or not entries:
        raise UserError("must be a non-empty list", field="reviewers")
    reviewers = tuple(_reviewer(e, f"reviewers[{i}]") for i, e in enumerate(entries))
    names: dict[str, int] = {}
    keys: dict[bytes, int] = {}
    for i, r in enumerate(reviewers):
        if r.name in names:
            raise UserError(f"roster refused: reviewer id {r.name!r} is listed twice (entries {names[r.name]} and {i})", field=f"reviewers[{i}].id", fix="give every reviewer one entry")
        if r.public_key in keys:
            raise UserError(
                f"roster refused: the same public key is listed under two ids ({reviewers[keys[r.public_key]].name!r} and {r.name!r}), which would give one key two votes",
                field=f"reviewers[{i}].public_key", fix="every reviewer needs their own key; remove the duplicate entry",
            )
        names[r.name] = i
        keys[r.public_key] = i
    threshold = need_int(obj, "threshold", "", minimum=1)
    check_threshold(threshold, len(reviewers))
    return Roster(version=need_int(obj, "version", "", minimum=1), expires=need_int(obj, "expires", ""), threshold=threshold, reviewers=reviewers)


def load_roster(path: str | Path) -> Roster:
    try:
        return parse_roster(read_json(path, "roster", ROSTER_FIX))
    except UserError as err:
        raise (err if err.file else in_file(err, path)) from None
