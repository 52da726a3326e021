"""Counting verdicts and verifying an approval: pure functions that return a typed result.

The rules, each a line below: a verdict counts only if its key is on the roster (by key id,
computed here from the key bytes), the entry is neither revoked nor expired, the signature
verifies over *this* statement's digest (computed here, not read from the verdict), and the
verdict is one of approve / reject / abstain. Each key counts once however many copies of its
verdict are presented; a key that signed two different verdicts on the same statement counts
for neither. Approval needs ``threshold`` approvals, an unexpired roster and an unexpired
statement; ``verify_approval`` also needs the statement to name the exact checkpoint.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from pathlib import Path

from ..errors import UserError
from .fields import in_file, need, need_format, need_object, only_keys
from .files import parse_json_bytes, read_json
from .roster import Roster, key_id
from .statement import Statement, parse_statement
from .verdict import VERDICTS, SignedVerdict, parse_signed_verdict, signature_valid

BUNDLE_FORMAT = "defoneos-mava-approval/1"
BUNDLE_FIX = "write it with python -m defoneos_mava.council tally --bundle FILE (see docs/council.md)"


def utc(seconds: int) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(seconds))


@dataclasses.dataclass(frozen=True)
class Tally:
    statement_sha256: str
    approve: int
    reject: int
    abstain: int
    threshold: int
    counted: tuple[str, ...]  # key ids whose verdict counted, sorted
    ignored: tuple[str, ...]  # one line per verdict that did not count, and why
    refusals: tuple[str, ...]  # why approval is refused regardless of the counts

    @property
    def approved(self) -> bool:
        return not self.refusals and self.approve >= self.threshold

    @property
    def counts(self) -> str:
        return f"{self.approve}-{self.reject}-{self.abstain}"

    def summary(self) -> str:
        """``APPROVED 28-3-2`` or ``NOT APPROVED 22-0-0 (quorum 23)`` (approve-reject-abstain)."""
        if self.approved:
            return f"APPROVED {self.counts}"
        why = "; ".join(self.refusals) if self.refusals else f"quorum {self.threshold}"
        return f"NOT APPROVED {self.counts} ({why})"


@dataclasses.dataclass(frozen=True)
class ApprovalBundle:
    """What travels with a release: the statement, the verdicts, and the roster they were
    tallied against (a record only: a verifier brings its own trusted roster)."""

    statement: Statement
    verdicts: tuple[SignedVerdict, ...]
    roster: dict | None = None
    malformed: tuple[str, ...] = ()  # verdict entries that could not be read, and why

    def to_json(self) -> dict:
        return {"format": BUNDLE_FORMAT, "statement": self.statement.to_json(), "verdicts": [v.to_json() for v in self.verdicts], "roster": self.roster}


def _why_not_counted(v: SignedVerdict, kid: str, roster_entry, statement_sha256: str, now: int) -> str | None:
    if roster_entry is None:
        return "key is not on the roster"
    if v.statement_sha256 != statement_sha256:
        return f"signed another statement ({v.statement_sha256[:12]}…), not this one"
    if v.verdict not in VERDICTS:
        return f"verdict {v.verdict!r} is not one of {', '.join(VERDICTS)}"
    if not signature_valid(v, statement_sha256):
        return "signature does not verify"
    if roster_entry.revoked:
        return f"key of {roster_entry.name} is revoked"
    if roster_entry.expires is not None and now >= roster_entry.expires:
        return f"roster entry {roster_entry.name} expired at {utc(roster_entry.expires)}"
    return None


def tally(statement: Statement, roster: Roster, verdicts: Sequence[SignedVerdict], now: int) -> Tally:
    digest = statement.digest
    entries = roster.by_key_id()
    votes: dict[str, set[str]] = {}
    ignored: list[str] = []
    for i, v in enumerate(verdicts):
        kid = key_id(v.public_key)
        why = _why_not_counted(v, kid, entries.get(kid), digest, now)
        if why is not None:
            ignored.append(f"verdict {i} (key {kid[:12]}…): {why}")
            continue
        if kid in votes:
            ignored.append(f"verdict {i} (key {kid[:12]}…): another verdict of this key; each key counts once")
        votes.setdefault(kid, set()).add(v.verdict)
    counts = dict.fromkeys(VERDICTS, 0)
    counted = []
    for kid, cast in sorted(votes.items()):
        if len(cast) > 1:
            ignored.append(f"key {kid[:12]}… ({entries[kid].name}) signed {' and '.join(sorted(cast))} on the same statement; counted for neither")
            continue
        counts[next(iter(cast))] += 1
        counted.append(kid)
    refusals = []
    if now >= roster.expires:
        refusals.append(f"roster version {roster.version} expired at {utc(roster.expires)}")
    if statement.expired_at(now):
        refusals.append(f"statement expired at {utc(statement.expires)}")
    return Tally(digest, counts["approve"], counts["reject"], counts["abstain"], roster.threshold, tuple(counted), tuple(ignored), tuple(refusals))


def verify_approval(bundle: ApprovalBundle, roster: Roster, checkpoint_sha256: str, now: int, stage: str | None = None) -> Tally:
    """The bundle's tally against a trusted ``roster``, refused unless its statement names the
    checkpoint whose file digest is ``checkpoint_sha256`` (and ``stage``, when given)."""
    result = tally(bundle.statement, roster, bundle.verdicts, now)
    refusals = list(result.refusals)
    if bundle.statement.checkpoint_sha256 != checkpoint_sha256:
        refusals.insert(0, f"the approval is for checkpoint {bundle.statement.checkpoint_sha256[:12]}…, not this one ({checkpoint_sha256[:12]}…)")
    if stage is not None and bundle.statement.stage != stage:
        refusals.insert(0, f"the approval is for stage {bundle.statement.stage!r}, this checkpoint is stage {stage!r}")
    ignored = tuple(f"bundle {m}" for m in bundle.malformed) + result.ignored
    return dataclasses.replace(result, refusals=tuple(refusals), ignored=ignored)


def parse_bundle(data: object) -> ApprovalBundle:
    """A bundle from parsed JSON. A malformed statement is an error; a malformed verdict entry
    is set aside with its reason (junk added to a bundle must not stop the honest votes)."""
    obj = need_object(data, "(approval)")
    need_format(obj, BUNDLE_FORMAT, BUNDLE_FIX)
    only_keys(obj, {"format", "statement", "verdicts", "roster"}, "(approval)")
    try:
        statement = parse_statement(need(obj, "statement", ""))
    except UserError as err:
        raise UserError(err.message, field=f"statement.{err.field}" if err.field else "statement", fix=err.fix) from None
    entries = need(obj, "verdicts", "")
    if not isinstance(entries, list):
        raise UserError("must be a list", field="verdicts")
    verdicts, malformed = [], []
    for i, entry in enumerate(entries):
        try:
            verdicts.append(parse_signed_verdict(entry, f"verdicts[{i}]"))
        except UserError as err:
            malformed.append(f"{err.field}: {err.message}")
    roster = obj.get("roster")
    return ApprovalBundle(statement, tuple(verdicts), roster if isinstance(roster, dict) else None, tuple(malformed))


def load_bundle(path: str | Path, data: bytes | None = None) -> ApprovalBundle:
    """The bundle in ``path`` (or in ``data``, its bytes already read, named by ``path``)."""
    try:
        raw = read_json(path, "approval bundle", BUNDLE_FIX) if data is None else parse_json_bytes(data, path, "approval bundle", BUNDLE_FIX)
        return parse_bundle(raw)
    except UserError as err:
        raise (err if err.file else in_file(err, path)) from None
