"""The council: a 33-reviewer roster with quorum 23 approving 28-3-2, and the attacks a quorum
must survive (copies of one vote, one key under two ids, outsiders, votes on another checkpoint
or mixed statements, expiry, revocation, one short), plus the command line's exit codes and its
one-line errors."""

from __future__ import annotations

import dataclasses
import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from defoneos_mava.council import (
    ApprovalBundle, AuditCheckpoint, Reviewer, Roster, Statement, canonical_json, key_id, parse_bundle, parse_roster,
    sign_verdict, tally, verify_approval,
)
from defoneos_mava.council.__main__ import main
from defoneos_mava.council.keys import new_private_key, public_bytes
from defoneos_mava.errors import UserError

ROOT = Path(__file__).resolve().parents[1]
NOW = 1_800_000_000
DAY = 86_400
CKPT_A = "aa" * 32
CKPT_B = "bb" * 32


def make_council(n: int = 33, threshold: int = 23, **entry_changes):
    keys = [new_private_key() for _ in range(n)]
    reviewers = tuple(Reviewer(name=f"r{i:02d}", public_key=public_bytes(k)) for i, k in enumerate(keys))
    for i, changes in entry_changes.get("entries", {}).items():
        reviewers = reviewers[:i] + (dataclasses.replace(reviewers[i], **changes),) + reviewers[i + 1:]
    return Roster(version=1, expires=NOW + 365 * DAY, threshold=threshold, reviewers=reviewers), keys


def statement_for(checkpoint: str = CKPT_A, **changes) -> Statement:
    base = Statement(checkpoint_sha256=checkpoint, report_sha256="cc" * 32, audit=AuditCheckpoint(size=1200, root="dd" * 32), stage="s7_bvr", expires=NOW + 14 * DAY, issued=NOW)
    return dataclasses.replace(base, **changes)


def votes(keys, statement: Statement, approve: int, reject: int = 0, abstain: int = 0):
    plan = ["approve"] * approve + ["reject"] * reject + ["abstain"] * abstain
    return [sign_verdict(k, statement.digest, v) for k, v in zip(keys, plan)]


@pytest.fixture(scope="module")
def council():
    return make_council()


# -- canonical JSON ---------------------------------------------------------------------------------


def test_canonical_json_is_sorted_compact_utf8_and_integers_only():
    assert canonical_json({"b": 1, "a": [True, None, "é"]}) == '{"a":[true,null,"é"],"b":1}'.encode()
    assert canonical_json({"z": {"y": 2, "x": 1}}) == b'{"z":{"x":1,"y":2}}'
    for bad in ({"t": 1.0}, [float("nan")], {1: "a"}, {"s": {1, 2}}):
        with pytest.raises(TypeError):
            canonical_json(bad)


# -- the happy path -----------------------------------------------------------------------------------


def test_33_reviewers_approve_28_3_2(council):
    roster, keys = council
    s = statement_for()
    result = tally(s, roster, votes(keys, s, 28, 3, 2), NOW)
    assert result.approved and result.summary() == "APPROVED 28-3-2"
    assert (result.approve, result.reject, result.abstain, result.threshold) == (28, 3, 2, 23)
    assert len(result.counted) == 33 and not result.ignored
    bundle = parse_bundle(json.loads(json.dumps(ApprovalBundle(s, tuple(votes(keys, s, 28, 3, 2)), roster.to_json()).to_json())))
    assert verify_approval(bundle, roster, CKPT_A, NOW).summary() == "APPROVED 28-3-2"


def test_exactly_the_quorum_approves_and_one_short_does_not(council):
    roster, keys = council
    s = statement_for()
    assert tally(s, roster, votes(keys, s, 23, 10), NOW).summary() == "APPROVED 23-10-0"
    short = tally(s, roster, votes(keys, s, 22, 11), NOW)
    assert not short.approved and short.summary() == "NOT APPROVED 22-11-0 (quorum 23)"


# -- attacks ------------------------------------------------------------------------------------------


def test_duplicate_signatures_count_once(council):
    roster, keys = council
    s = statement_for()
    honest = votes(keys, s, 22)
    result = tally(s, roster, honest + honest + honest[:1] * 10, NOW)
    assert result.summary() == "NOT APPROVED 22-0-0 (quorum 23)"
    assert sum("counts once" in line for line in result.ignored) == 32


def test_a_key_signing_two_verdicts_counts_for_neither(council):
    roster, keys = council
    s = statement_for()
    two_faced = [sign_verdict(keys[0], s.digest, "reject")]
    result = tally(s, roster, votes(keys, s, 23) + two_faced, NOW)
    assert result.summary() == "NOT APPROVED 22-0-0 (quorum 23)"
    assert any("approve and reject" in line for line in result.ignored)


def test_one_key_under_two_ids_refuses_the_roster(council):
    roster, _ = council
    doc = roster.to_json()
    twin = dict(doc["reviewers"][0], id="r00-again")
    doc["reviewers"].append(twin)
    doc["threshold"] = 23
    with pytest.raises(UserError, match="same public key is listed under two ids"):
        parse_roster(doc)
    doc["reviewers"][-1].pop("key_id")  # the verifier recomputes ids: dropping the label changes nothing
    with pytest.raises(UserError, match="two ids"):
        parse_roster(doc)


def test_keys_not_on_the_roster_are_ignored(council):
    roster, keys = council
    s = statement_for()
    outsiders = [new_private_key() for _ in range(10)]
    result = tally(s, roster, votes(keys, s, 22) + votes(outsiders, s, 10), NOW)
    assert result.summary() == "NOT APPROVED 22-0-0 (quorum 23)"
    assert sum("not on the roster" in line for line in result.ignored) == 10


def test_a_roster_label_is_not_an_identity(council):
    """An outsider's verdict naming a roster reviewer is still an outsider's."""
    roster, keys = council
    s = statement_for()
    impostor = sign_verdict(new_private_key(), s.digest, "approve", reviewer=roster.reviewers[30].name)
    assert tally(s, roster, votes(keys, s, 22) + [impostor], NOW).approve == 22


def test_signatures_over_another_checkpoint_do_not_count(council):
    roster, keys = council
    a, b = statement_for(CKPT_A), statement_for(CKPT_B)
    on_b = votes(keys, b, 33)
    # Presented as they are: they name statement B, so they do not count for A.
    assert tally(a, roster, on_b, NOW).approve == 0
    # Relabelled to claim A: the signature is over B's digest, so it fails.
    relabelled = [dataclasses.replace(v, statement_sha256=a.digest) for v in on_b]
    result = tally(a, roster, relabelled, NOW)
    assert result.approve == 0 and all("signature does not verify" in line for line in result.ignored)
    # A genuine approval of B does not release checkpoint A.
    bundle_b = ApprovalBundle(b, tuple(on_b))
    refused = verify_approval(bundle_b, roster, CKPT_A, NOW)
    assert not refused.approved and refused.approve == 33 and "not this one" in refused.summary()
    assert verify_approval(bundle_b, roster, CKPT_B, NOW).approved


def test_signatures_over_mixed_statements_count_only_for_their_own(council):
    roster, keys = council
    a = statement_for()
    b = statement_for(report_sha256="ee" * 32)  # same checkpoint, another report: another statement
    c = statement_for(expires=NOW + 30 * DAY)
    mixed = votes(keys[:12], a, 12) + votes(keys[12:24], b, 12) + votes(keys[24:], c, 9)
    for s, approvals in ((a, 12), (b, 12), (c, 9)):
        result = tally(s, roster, mixed, NOW)
        assert result.approve == approvals and not result.approved
        assert sum("another statement" in line for line in result.ignored) == 33 - approvals


def test_a_relabelled_verdict_fails_its_signature(council):
    roster, keys = council
    s = statement_for()
    rejects = votes(keys, s, 0, reject=33)
    flipped = [dataclasses.replace(v, verdict="approve") for v in rejects]
    assert tally(s, roster, flipped, NOW).summary() == "NOT APPROVED 0-0-0 (quorum 23)"


def test_an_expired_statement_approves_nothing(council):
    roster, keys = council
    s = statement_for(expires=NOW + 10)
    assert tally(s, roster, votes(keys, s, 33), NOW + 9).approved
    late = tally(s, roster, votes(keys, s, 33), NOW + 10)
    assert not late.approved and late.approve == 33 and "statement expired" in late.summary()


def test_an_expired_roster_approves_nothing(council):
    roster, keys = council
    s = statement_for(expires=roster.expires + DAY)
    result = tally(s, roster, votes(keys, s, 33), roster.expires)
    assert not result.approved and "roster version 1 expired" in result.summary()


def test_revoked_and_expired_entries_do_not_count():
    roster, keys = make_council(entries={0: {"revoked": True}, 1: {"expires": NOW - 1}, 2: {"expires": NOW + DAY}})
    s = statement_for()
    result = tally(s, roster, votes(keys, s, 23), NOW)
    assert result.summary() == "NOT APPROVED 21-0-0 (quorum 23)"
    assert any("revoked" in line for line in result.ignored) and any("expired at" in line for line in result.ignored)


def test_rosters_whose_threshold_is_not_a_majority_are_refused(council):
    roster, _ = council
    doc = roster.to_json()
    for bad, words in ((16, "not more than half"), (1, "not more than half"), (34, "more than the 33 reviewers")):
        with pytest.raises(UserError, match=words):
            parse_roster({**doc, "threshold": bad})
    assert parse_roster({**doc, "threshold": 17}).threshold == 17
    four = {**doc, "reviewers": doc["reviewers"][:4]}
    with pytest.raises(UserError, match="not more than half"):
        parse_roster({**four, "threshold": 2})
    assert parse_roster({**four, "threshold": 3}).size == 4


def test_roster_fields_are_strict(council):
    roster, _ = council
    doc = roster.to_json()
    wrong_id = {**doc, "reviewers": [dict(doc["reviewers"][0], key_id="00" * 32), *doc["reviewers"][1:]]}
    cases = [
        ({**doc, "threshold": 23.0}, "must be an integer"),
        ({**doc, "threshold": "23"}, "must be an integer"),
        ({**doc, "format": "other"}, "expected 'defoneos-mava-roster/1'"),
        ({**doc, "quorum": 23}, "unknown key"),
        (wrong_id, "key_id does not match"),
        ({**doc, "reviewers": [dict(doc["reviewers"][0], public_key="AB" * 32)]}, "lowercase hex"),
        ({**doc, "reviewers": [doc["reviewers"][0], doc["reviewers"][0]]}, "listed twice"),
    ]
    for bad, words in cases:
        with pytest.raises(UserError, match=words):
            parse_roster(bad)
    assert parse_roster(json.loads(json.dumps(doc))) == roster


def test_junk_in_a_bundle_is_set_aside_and_honest_votes_still_count(council):
    roster, keys = council
    s = statement_for()
    doc = ApprovalBundle(s, tuple(votes(keys, s, 23))).to_json()
    doc["verdicts"] += [{"format": "defoneos-mava-verdict/1", "verdict": "approve"}, "junk", {"signature": 7}]
    result = verify_approval(parse_bundle(doc), roster, CKPT_A, NOW)
    assert result.summary() == "APPROVED 23-0-0" and sum(line.startswith("bundle verdicts[") for line in result.ignored) == 3


@settings(max_examples=60, deadline=None)
@given(which=st.integers(0, 22), part=st.sampled_from(["signature", "public_key", "statement_sha256"]), byte=st.integers(0, 31), bit=st.integers(0, 7))
def test_any_flipped_bit_in_a_verdict_loses_that_vote(council, which, part, byte, bit):
    roster, keys = council
    s = statement_for()
    honest = votes(keys, s, 23)
    v = honest[which]
    raw = bytearray(getattr(v, part) if part != "statement_sha256" else bytes.fromhex(v.statement_sha256))
    raw[byte] ^= 1 << bit
    value = bytes(raw) if part != "statement_sha256" else bytes(raw).hex()
    honest[which] = dataclasses.replace(v, **{part: value})
    assert tally(s, roster, honest, NOW).summary() == "NOT APPROVED 22-0-0 (quorum 23)"


# -- command line -------------------------------------------------------------------------------------


def run_cli(capsys, *argv: str) -> tuple[int, str, str]:
    try:
        code = main(["--now", str(NOW), *argv])
    except SystemExit as exit_:
        code = exit_.code
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture(scope="module")
def cli_council(tmp_path_factory):
    """A roster and 33 keys written by ``init``, a stage checkpoint, a report and a statement."""
    from defoneos_mava.learn import checkpoint as ckpt

    d = tmp_path_factory.mktemp("council")
    assert main(["--now", str(NOW), "init", "--dir", str(d / "council")]) == 0
    ckpt.save(d / "s7_bvr.npz", {"actor": {"w": np.arange(6, dtype=np.float32)}}, {"stage": "s7_bvr"})
    ckpt.save(d / "other.npz", {"actor": {"w": np.zeros(6, np.float32)}}, {"stage": "s7_bvr"})
    (d / "report.md").write_text("# evaluation\n")
    (d / "audit.json").write_text(json.dumps({"size": 1200, "root": "dd" * 32, "signature": "kept by the audit room"}))
    assert main(["--now", str(NOW), "statement", "--checkpoint", str(d / "s7_bvr.npz"), "--report", str(d / "report.md"), "--audit", str(d / "audit.json"), "--output", str(d / "statement.json")]) == 0
    plan = ["approve"] * 28 + ["reject"] * 3 + ["abstain"] * 2
    for i, verdict in enumerate(plan, start=1):
        assert main(["--now", str(NOW), "sign", "--statement", str(d / "statement.json"), "--key", str(d / "council" / "keys" / f"reviewer-{i:02d}.pem"), "--verdict", verdict, "--output", str(d / "verdicts" / f"{i:02d}.json")]) == 0
    return d


def test_cli_init_writes_33_keys_0600_and_a_quorum_23_roster(cli_council):
    roster = json.loads((cli_council / "council" / "roster.json").read_text())
    assert len(roster["reviewers"]) == 33 and roster["threshold"] == 23
    keys = sorted((cli_council / "council" / "keys").iterdir())
    assert len(keys) == 33 and all(stat.S_IMODE(k.stat().st_mode) == 0o600 for k in keys)
    assert all(r["key_id"] == key_id(bytes.fromhex(r["public_key"])) for r in roster["reviewers"])


def test_cli_tally_verify_and_their_exit_codes(cli_council, capsys):
    d = cli_council
    roster, statement = str(d / "council" / "roster.json"), str(d / "statement.json")
    code, out, _ = run_cli(capsys, "tally", "--statement", statement, "--roster", roster, "--bundle", str(d / "approval.json"), str(d / "verdicts"))
    assert (code, out) == (0, "APPROVED 28-3-2\n")
    code, out, _ = run_cli(capsys, "verify", "--approval", str(d / "approval.json"), "--roster", roster, "--checkpoint", str(d / "s7_bvr.npz"))
    assert (code, out) == (0, "APPROVED 28-3-2\n")
    code, out, _ = run_cli(capsys, "verify", "--approval", str(d / "approval.json"), "--roster", roster, "--checkpoint", str(d / "other.npz"))
    assert code == 1 and out.startswith("NOT APPROVED 28-3-2 (the approval is for checkpoint")
    short = [str(d / "verdicts" / f"{i:02d}.json") for i in range(1, 23)]
    code, out, err = run_cli(capsys, "tally", "--statement", statement, "--roster", roster, "--bundle", str(d / "short.json"), *short, *short[:3])
    assert (code, out) == (1, "NOT APPROVED 22-0-0 (quorum 23)\n") and "counts once" in err
    assert not (d / "short.json").exists()
    code, out, _ = run_cli(capsys, "--now", str(NOW + 15 * DAY), "verify", "--approval", str(d / "approval.json"), "--roster", roster, "--checkpoint", str(d / "s7_bvr.npz"))
    assert code == 1 and "statement expired" in out


def test_cli_errors_are_one_line_naming_the_file(cli_council, capsys, tmp_path):
    d = cli_council
    roster, statement = str(d / "council" / "roster.json"), str(d / "statement.json")
    (tmp_path / "corrupt.json").write_text('{"format": "defoneos-mava-roster/1", ')
    (tmp_path / "rsa.pem").write_bytes(_rsa_pem())
    (tmp_path / "weak.json").write_text(json.dumps({**json.loads((d / "council" / "roster.json").read_text()), "threshold": 16}))
    sign = ["sign", "--statement", statement, "--verdict", "approve", "--output", str(tmp_path / "v.json"), "--key"]
    cases = [
        (["tally", "--statement", str(tmp_path / "missing.json"), "--roster", roster, str(d / "verdicts")], "missing.json: statement not found"),
        (["tally", "--statement", statement, "--roster", str(tmp_path / "corrupt.json"), str(d / "verdicts")], "corrupt.json:1: roster is not valid JSON"),
        (["tally", "--statement", statement, "--roster", str(tmp_path / "weak.json"), str(d / "verdicts")], "weak.json: threshold: roster refused"),
        ([*sign, roster], "roster.json: not a PEM private key"),
        ([*sign, str(tmp_path / "rsa.pem")], "rsa.pem: this is a RSAPrivateKey key, not Ed25519"),
        ([*sign, str(tmp_path / "nokey.pem")], "nokey.pem: private key not found"),
        (["verify", "--approval", statement, "--roster", roster, "--checkpoint", str(d / "s7_bvr.npz")], "statement.json: format: is 'defoneos-mava-statement/1', expected 'defoneos-mava-approval/1'"),
        (["sign", "--statement", statement, "--key", str(d / "council" / "keys" / "reviewer-01.pem"), "--verdict", "approve", "--checkpoint", str(d / "other.npz"), "--output", str(tmp_path / "v.json")], "other.npz: this checkpoint is not the one the statement names"),
        (["init", "--dir", str(tmp_path / "c"), "--reviewers", "33", "--threshold", "16"], "threshold: roster refused"),
        (["init", "--dir", str(d / "council")], "roster.json: a roster is already there"),
        (["keygen", "--output", str(d / "council" / "keys" / "reviewer-01.pem")], "reviewer-01.pem: a key file is already there"),
    ]
    for argv, words in cases:
        code, out, err = run_cli(capsys, *argv)
        assert code == 2, (argv, out, err)
        assert err.count("\n") == 1 and err.startswith("error: ") and words in err and "Fix:" in err, (words, err)
    assert not (tmp_path / "v.json").exists() and not (tmp_path / "c").exists()


def test_cli_keygen_prints_a_roster_entry_and_writes_0600(capsys, tmp_path):
    code, out, _ = run_cli(capsys, "keygen", "--output", str(tmp_path / "alice.pem"))
    entry = json.loads(out)
    assert code == 0 and entry["id"] == "alice" and entry["key_id"] == key_id(bytes.fromhex(entry["public_key"]))
    assert stat.S_IMODE((tmp_path / "alice.pem").stat().st_mode) == 0o600
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left behind


def test_cli_as_a_process_exits_2_without_a_traceback(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "defoneos_mava.council", "verify", "--approval", str(tmp_path / "a.json"), "--roster", str(tmp_path / "r.json"), "--checkpoint", str(tmp_path / "c.npz")],
        capture_output=True, text=True, timeout=60, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT / "src")},
    )
    assert out.returncode == 2 and out.stderr.startswith("error: ") and "r.json: roster not found" in out.stderr and "Traceback" not in out.stderr


def _rsa_pem() -> bytes:
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import rsa

    key = rsa.generate_private_key(public_exponent=65537, key_size=1024)
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
