"""The council: quorum approval of a release by a roster of reviewers with Ed25519 keys.

A *statement* binds one checkpoint file (its SHA-256), the evaluation report, the audit log's
checkpoint (size and Merkle root), the stage and an expiry. Reviewers sign a *verdict* on the
statement's digest; ``tally`` counts verdicts against a trusted *roster*; ``verify_approval``
also checks the statement names the exact checkpoint being released. See docs/council.md.
"""

from .canonical import canonical_json, digest_of, sha256_hex
from .roster import DEFAULT_REVIEWERS, DEFAULT_THRESHOLD, Reviewer, Roster, key_id, load_roster, parse_roster
from .statement import AuditCheckpoint, Statement, load_statement, parse_statement
from .tally import ApprovalBundle, Tally, load_bundle, parse_bundle, tally, verify_approval
from .verdict import SignedVerdict, Verdict, parse_signed_verdict, sign_verdict, verdict_message

__all__ = [
    "DEFAULT_REVIEWERS", "DEFAULT_THRESHOLD", "ApprovalBundle", "AuditCheckpoint", "Reviewer", "Roster", "SignedVerdict",
    "Statement", "Tally", "Verdict", "canonical_json", "digest_of", "key_id", "load_bundle", "load_roster", "load_statement",
    "parse_bundle", "parse_roster", "parse_signed_verdict", "parse_statement", "sha256_hex", "sign_verdict", "tally",
    "verdict_message", "verify_approval",
]
