"""Verdicts: a reviewer's approve / reject / abstain on one statement, signed with Ed25519.

The signed bytes are the canonical JSON of ``{"domain", "statement_sha256", "verdict"}``. The
domain string keeps a council signature from ever being valid as any other message of this
project, and because the verdict is inside the signed bytes, a reject cannot be relabelled as
an approve.
"""

from __future__ import annotations

import dataclasses
import enum

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from ..errors import UserError
from .canonical import canonical_json
from .fields import need_format, need_hex, need_object, need_str, only_keys
from .keys import public_bytes

FORMAT = "defoneos-mava-verdict/1"
DOMAIN = "defoneos-mava/council-verdict/1"


class Verdict(str, enum.Enum):
    APPROVE = "approve"
    REJECT = "reject"
    ABSTAIN = "abstain"


VERDICTS = tuple(v.value for v in Verdict)


@dataclasses.dataclass(frozen=True)
class SignedVerdict:
    statement_sha256: str  # what the signer says they signed: checked, never trusted
    verdict: str  # as found; anything outside VERDICTS is not counted
    public_key: bytes
    signature: bytes
    reviewer: str | None = None  # label for humans; identity is the key

    def to_json(self) -> dict:
        return {
            "format": FORMAT,
            "statement_sha256": self.statement_sha256,
            "verdict": self.verdict,
            "public_key": self.public_key.hex(),
            "signature": self.signature.hex(),
            "reviewer": self.reviewer,
        }


def verdict_message(statement_sha256: str, verdict: str) -> bytes:
    """The exact bytes a reviewer signs."""
    return canonical_json({"domain": DOMAIN, "statement_sha256": statement_sha256, "verdict": verdict})


def sign_verdict(key: Ed25519PrivateKey, statement_sha256: str, verdict: Verdict | str, reviewer: str | None = None) -> SignedVerdict:
    value = Verdict(verdict).value
    return SignedVerdict(statement_sha256, value, public_bytes(key), key.sign(verdict_message(statement_sha256, value)), reviewer)


def signature_valid(v: SignedVerdict, statement_sha256: str) -> bool:
    """Does ``v`` sign ``v.verdict`` on ``statement_sha256`` (the digest the verifier computed)?"""
    try:
        Ed25519PublicKey.from_public_bytes(v.public_key).verify(v.signature, verdict_message(statement_sha256, v.verdict))
    except (InvalidSignature, ValueError):
        return False
    return True


def parse_signed_verdict(data: object, field: str = "(verdict)") -> SignedVerdict:
    obj = need_object(data, field)
    need_format(obj, FORMAT, "give the files written by 'python -m defoneos_mava.council sign'", f"{field}.format")
    only_keys(obj, {"format", "statement_sha256", "verdict", "public_key", "signature", "reviewer"}, field)
    reviewer = obj.get("reviewer")
    if reviewer is not None and not isinstance(reviewer, str):
        raise UserError("must be a string or null", field=f"{field}.reviewer")
    return SignedVerdict(
        statement_sha256=need_hex(obj, "statement_sha256", field, 32).hex(),
        verdict=need_str(obj, "verdict", field),
        public_key=need_hex(obj, "public_key", field, 32),
        signature=need_hex(obj, "signature", field, 64),
        reviewer=reviewer,
    )
