"""The audit room: canonical JSON, the RFC 9162 tree, the signed MCAP log and everything that
must break it visibly (tamper suite, byte fuzz), crash safety, the command line, and the
on-device trajectory digest."""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
import random
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from defoneos_mava.audit import (
    AuditLog,
    AuditRecord,
    CanonicalJSONError,
    SignedCheckpoint,
    VerificationError,
    canonical_json,
    generate_key_files,
    key_id,
    load_public_key,
    load_signing_key,
    parse_canonical,
    verify_log,
)
from defoneos_mava.audit import __main__ as cli_main
from defoneos_mava.audit import merkle
from defoneos_mava.audit.canonical import format_number
from defoneos_mava.audit.digest import digest_hex, init_digest, mix
from defoneos_mava.audit.fields import (
    episode_batch_record,
    episode_key,
    episode_key_from_field,
    episode_keys_field,
    environment_field,
)
from defoneos_mava.audit.segment import (
    CHECKPOINT_TOPIC,
    RECORD_TOPIC,
    SegmentReader,
    SegmentWriter,
    segment_name,
)
from defoneos_mava.errors import UserError

ROOT = Path(__file__).resolve().parents[1]
ORIGIN = "test-run"

# ------------------------------------------------------------------------------------------------
# Canonical JSON (RFC 8785)

# RFC 8785 Appendix B: IEEE-754 bit patterns and their canonical text.
JCS_NUMBERS = [
    ("0000000000000000", "0"), ("8000000000000000", "0"), ("0000000000000001", "5e-324"),
    ("8000000000000001", "-5e-324"), ("7fefffffffffffff", "1.7976931348623157e+308"),
    ("ffefffffffffffff", "-1.7976931348623157e+308"), ("4340000000000000", "9007199254740992"),
    ("c340000000000000", "-9007199254740992"), ("4430000000000000", "295147905179352830000"),
    ("44b52d02c7e14af5", "9.999999999999997e+22"), ("44b52d02c7e14af6", "1e+23"),
    ("44b52d02c7e14af7", "1.0000000000000001e+23"), ("444b1ae4d6e2ef4e", "999999999999999700000"),
    ("444b1ae4d6e2ef4f", "999999999999999900000"), ("444b1ae4d6e2ef50", "1e+21"),
    ("3eb0c6f7a0b5ed8c", "9.999999999999997e-7"), ("3eb0c6f7a0b5ed8d", "0.000001"),
    ("41b3de4355555553", "333333333.3333332"), ("41b3de4355555554", "333333333.33333325"),
    ("41b3de4355555555", "333333333.3333333"), ("41b3de4355555556", "333333333.3333334"),
    ("41b3de4355555557", "333333333.33333343"), ("becbf647612f3696", "-0.0000033333333333333333"),
    ("43143ff3c1cb0959", "1424953923781206.2"),
]


@pytest.mark.parametrize(("bits", "text"), JCS_NUMBERS)
def test_jcs_numbers_match_rfc8785_appendix_b(bits, text):
    value = struct.unpack(">d", bytes.fromhex(bits))[0]
    assert format_number(value) == text
    assert canonical_json([value]) == f"[{text}]".encode()


def test_jcs_example_and_utf16_key_order():
    # RFC 8785 section 3.2.3: keys sort by UTF-16 code units, so the emoji (a surrogate pair
    # starting 0xD83D) comes before U+FB33 although its code point is larger.
    keys = ["\u20ac", "\r", "\ufb33", "1", "\U0001F600", "\u0080", "\u00f6"]
    encoded = canonical_json({k: 0 for k in keys}).decode()
    order = [json.loads(f'"{part.split(":")[0][1:-1]}"') for part in encoded[1:-1].split(",")]
    assert order == ["\r", "1", "\u0080", "\u00f6", "\u20ac", "\U0001F600", "\ufb33"]
    # RFC 8785 section 3.2.4, the whole transformation.
    source = ('{"numbers": [333333333.33333329, 1E30, 4.50, 2e-3, 0.000000000000000000000000001], '
              '"string": "\\u20ac$\\u000F\\u000aA\'\\u0042\\u0022\\u005c\\\\\\"\\/", "literals": [null, true, false]}')
    assert canonical_json(json.loads(source)) == (
        '{"literals":[null,true,false],"numbers":[333333333.3333333,1e+30,4.5,0.002,1e-27],'
        '"string":"€$\\u000f\\nA\'B\\"\\\\\\\\\\"/"}').encode()


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, 2**53, -(2**53), np.float32(1.0), b"x",
                                   {1: "a"}, "\ud800", {"\udc00": 1}, {1.5}])
def test_jcs_refuses_values_without_a_canonical_form(value):
    with pytest.raises(CanonicalJSONError):
        canonical_json({"field": value})


@pytest.mark.parametrize("text", [b'{"a": 1}', b'{"b":1,"a":2}', b'{"a":1,"a":1}', b'{"a":1.0}', b'{"a":NaN}',
                                  b'{"a":"\\u0041"}', b"\xff", b'{"a":1e400}', b'[1,]'])
def test_parse_canonical_refuses_non_canonical_bytes(text):
    with pytest.raises(CanonicalJSONError):
        parse_canonical(text)


json_values = st.recursive(
    st.none() | st.booleans() | st.floats(allow_nan=False, allow_infinity=False)
    | st.integers(-(2**53 - 1), 2**53 - 1) | st.text(),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=6), children, max_size=4),
    max_leaves=12,
)


@settings(max_examples=150, deadline=None)
@given(json_values)
def test_canonical_bytes_round_trip(value):
    data = canonical_json(value)
    assert canonical_json(parse_canonical(data)) == data


@settings(max_examples=300, deadline=None)
@given(st.floats(allow_nan=False, allow_infinity=False))
def test_jcs_numbers_round_trip_exactly(x):
    assert float(format_number(x)) == x or (x == 0 and format_number(x) == "0")


# ------------------------------------------------------------------------------------------------
# RFC 9162 Merkle tree (vectors: the RFC 6962 test data of transparency-dev/merkle)

LEAVES = [bytes.fromhex(h) for h in ["", "00", "10", "2021", "3031", "40414243", "5051525354555657",
                                     "606162636465666768696a6b6c6d6e6f"]]
ROOTS = [bytes.fromhex(h) for h in [
    "6e340b9cffb37a989ca544e6bb780a2c78901d3fb33738768511a30617afa01d",
    "fac54203e7cc696cf0dfcb42c92a1d9dbaf70ad9e621f4bd8d98662f00e3c125",
    "aeb6bcfe274b70a14fb067a5e5578264db0fa9b51af5e0ba159158f329e06e77",
    "d37ee418976dd95753c1c73862b9398fa2a2cf9b4ff0fdfe8b30cd95209614b7",
    "4e3bbb1f7b478dcfe71fb631631519a3bca12c9aefca1612bfce4c13a86264d4",
    "76e67dadbcdf1e10e1b74ddc608abd2f98dfb16fbce75277b5232a127f2087ef",
    "ddb89be403809e325750d3d263cd78929c2942b7942a34b77e122c9594a74c8c",
    "5dc9da79a70659a9ad559cb701ded9a2ab9d823aad2f4960cfe370eff4604328",
]]
H = {k: bytes.fromhex(v) for k, v in {
    "96a2": "96a296d224f285c67bee93c30f8a309157f0daa35dc5b87e410b78630a09cfc7",
    "5f08": "5f083f0a1a33ca076a95279832580db3e0ef4584bdff1f54c8a360f50de3031e",
    "6b47": "6b47aaf29ee3c2af9af889bc1fb9254dabd31177f16232dd6aab035ca39bf6e4",
    "bc1a": "bc1a0643b12e4d2d7c77918f44e0f4f79a838b6cf9ec5b5c283e1f4d88599e6b",
    "ca85": "ca854ea128ed050b41b35ffc1b87b8eb2bde461e9e3b5596ece6b9d5975a0ae0",
    "d37e": "d37ee418976dd95753c1c73862b9398fa2a2cf9b4ff0fdfe8b30cd95209614b7",
    "fac5": "fac54203e7cc696cf0dfcb42c92a1d9dbaf70ad9e621f4bd8d98662f00e3c125",
    "6e34": "6e340b9cffb37a989ca544e6bb780a2c78901d3fb33738768511a30617afa01d",
    "0ebc": "0ebc5d3437fbe2db158b9f126a1d118e308181031d0a949f8dededebc558ef6a",
    "b086": "b08693ec2e721597130641e8211e7eedccb4c26413963eee6c1e2ed16ffb1a5f",
}.items()}
INCLUSION = [(0, 8, ["96a2", "5f08", "6b47"]), (5, 8, ["bc1a", "ca85", "d37e"]), (2, 3, ["fac5"]),
             (1, 5, ["6e34", "5f08", "bc1a"]), (0, 1, [])]  # (leaf index, tree size, proof)
CONSISTENCY = [(1, 1, []), (1, 8, ["96a2", "5f08", "6b47"]), (6, 8, ["0ebc", "ca85", "d37e"]),
               (2, 5, ["5f08", "bc1a"]), (6, 7, ["0ebc", "b086", "d37e"])]
LEAF_HASHES = [merkle.leaf_hash(e) for e in LEAVES]


def test_merkle_roots_match_known_vectors():
    assert merkle.root_hash([]) == bytes.fromhex("e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855")
    accumulator = merkle.MerkleAccumulator()
    for n in range(1, 9):
        accumulator.append(LEAF_HASHES[n - 1])
        assert merkle.tree_hash(LEAVES[:n]) == ROOTS[n - 1]
        assert accumulator.root() == ROOTS[n - 1]


@pytest.mark.parametrize(("index", "size", "proof"), INCLUSION)
def test_inclusion_proofs_match_known_vectors(index, size, proof):
    expected = [H[p] for p in proof]
    assert merkle.inclusion_proof(LEAF_HASHES[:size], index) == expected
    assert merkle.verify_inclusion(index, size, LEAF_HASHES[index], expected, ROOTS[size - 1])
    for probe in _inclusion_probes(index, size, expected, ROOTS[size - 1], LEAF_HASHES[index]):
        assert not merkle.verify_inclusion(*probe)


@pytest.mark.parametrize(("old", "new", "proof"), CONSISTENCY)
def test_consistency_proofs_match_known_vectors(old, new, proof):
    expected = [H[p] for p in proof]
    assert merkle.consistency_proof(LEAF_HASHES[:new], old) == expected
    assert merkle.verify_consistency(old, new, ROOTS[old - 1], ROOTS[new - 1], expected)
    if expected:
        for probe in _consistency_probes(old, new, ROOTS[old - 1], ROOTS[new - 1], expected):
            assert not merkle.verify_consistency(*probe)


def _inclusion_probes(index, size, proof, root, leaf):
    """Corruptions of a valid inclusion proof, the same families transparency-dev tries."""
    other = bytes(range(32))
    yield from [(index - 1, size, leaf, proof, root), (index + 1, size, leaf, proof, root),
                (index ^ 2, size, leaf, proof, root), (index, size * 2, leaf, proof, root),
                (index, size // 2, leaf, proof, root), (index, size, other, proof, root),
                (index, size, leaf, proof, merkle.EMPTY_ROOT), (index, size, leaf, proof + [root], root),
                (index, size, leaf, [root] + proof, root), (index, size, leaf, proof + [b""], root)]
    for i in range(len(proof)):
        flipped = list(proof)
        flipped[i] = bytes([flipped[i][0] ^ 8]) + flipped[i][1:]
        yield index, size, leaf, flipped, root
    if proof:
        yield index, size, leaf, proof[:-1], root


def _consistency_probes(old, new, old_root, new_root, proof):
    yield from [(old - 1, new, old_root, new_root, proof), (old + 1, new, old_root, new_root, proof),
                (old ^ 2, new, old_root, new_root, proof), (old, new * 2, old_root, new_root, proof),
                (old, new // 2, old_root, new_root, proof), (old, new, new_root, old_root, proof),
                (old, new, merkle.EMPTY_ROOT, new_root, proof), (old, new, old_root, new_root, []),
                (old, new, old_root, new_root, proof + [old_root]), (old, new, old_root, new_root, [new_root] + proof),
                (old, new, old_root, new_root, [proof[0]] + proof), (old, new, old_root, new_root, proof[:-1])]
    for i in range(len(proof)):
        flipped = list(proof)
        flipped[i] = bytes([flipped[i][0] ^ 16]) + flipped[i][1:]
        yield old, new, old_root, new_root, flipped


def _reference_root(entries: list[bytes]) -> bytes:
    """RFC 9162's MTH written as plainly as possible, to check the fast paths against."""
    if not entries:
        return merkle.EMPTY_ROOT
    if len(entries) == 1:
        return merkle.leaf_hash(entries[0])
    k = 1
    while k * 2 < len(entries):
        k *= 2
    return merkle.node_hash(_reference_root(entries[:k]), _reference_root(entries[k:]))


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 70), st.data())
def test_merkle_proofs_against_brute_force(n, data):
    entries = [i.to_bytes(2, "big") for i in range(n)]
    leaves = [merkle.leaf_hash(e) for e in entries]
    accumulator = merkle.MerkleAccumulator()
    for leaf in leaves:
        accumulator.append(leaf)
    root = _reference_root(entries)
    assert merkle.root_hash(leaves) == accumulator.root() == root
    index = data.draw(st.integers(0, n - 1))
    assert merkle.verify_inclusion(index, n, leaves[index], merkle.inclusion_proof(leaves, index), root)
    old = data.draw(st.integers(0, n))
    proof = merkle.consistency_proof(leaves, old)
    old_root = _reference_root(entries[:old])
    assert merkle.verify_consistency(old, n, old_root, root, proof)
    if 0 < old < n:  # a different history of the old size must not pass
        forged = _reference_root(entries[: old - 1] + [b"forged"])
        assert not merkle.verify_consistency(old, n, forged, root, proof)


def test_consistency_edge_cases():
    r1, r2 = merkle.leaf_hash(b"1"), merkle.leaf_hash(b"2")
    assert merkle.verify_consistency(0, 0, r1, r1, [])
    assert merkle.verify_consistency(0, 5, r1, r2, [])  # every tree extends the empty one
    assert not merkle.verify_consistency(1, 1, r1, r2, [])
    assert not merkle.verify_consistency(2, 1, r1, r2, [])  # time travel
    assert not merkle.verify_consistency(1, 2, r1, r2, [])
    assert not merkle.verify_consistency(1, 1, r1, r1, [merkle.EMPTY_ROOT])


# ------------------------------------------------------------------------------------------------
# The log: helpers


@pytest.fixture(scope="module")
def key() -> Ed25519PrivateKey:
    return Ed25519PrivateKey.generate()


@pytest.fixture(scope="module")
def other_key() -> Ed25519PrivateKey:
    return Ed25519PrivateKey.generate()


def body(i: int, tag: str = "") -> dict:
    return {"kind": "episode_batch", "chunk": i, "mean_return": 0.25 * i, "tag": tag}


def write_log(run_dir: Path, key, n: int, *, close: bool = True, checkpoint_every: int = 1, tag: str = "") -> AuditLog:
    log = AuditLog.open(run_dir, key, origin=ORIGIN)
    for i in range(n):
        log.append(body(i, tag))
        if (i + 1) % checkpoint_every == 0:
            log.checkpoint()
    if close:
        log.close()
    return log


def extend_log(run_dir: Path, key, n: int, *, close: bool = True, tag: str = "") -> AuditLog:
    log = AuditLog.open(run_dir, key, resume=True)
    start = log.size
    for i in range(start, start + n):
        log.append(body(i, tag))
        log.checkpoint()
    if close:
        log.close()
    return log


def kill(log: AuditLog) -> None:
    """What the kernel does to a killed writer: closes its file and lock, writes nothing more."""
    log._writer.abandon()
    log._release()


def seg(run_dir: Path, index: int = 0) -> Path:
    return run_dir / "audit" / segment_name(index)


def records_of(run_dir: Path, **kwargs) -> list[bytes]:
    seen: list[bytes] = []
    verify_log(run_dir, on_record=lambda r: seen.append(r.canonical), **kwargs)
    return seen


def messages(path: Path) -> list:
    return list(SegmentReader(path).messages())


def rewrite(path: Path, msgs: list, *, close: bool = True) -> None:
    """Rewrite a segment as an attacker with write access (but without the key) could: valid MCAP, valid CRCs."""
    path.unlink()
    writer = SegmentWriter(path)
    for m in msgs:
        writer.add(m.topic, m.data, log_time_ns=m.log_time_ns, sequence=m.sequence)
        writer.commit()
    if close:
        writer.finish()


def fails(run_dir: Path, match: str, **kwargs) -> VerificationError:
    with pytest.raises(VerificationError, match=match) as err:
        verify_log(run_dir, **kwargs)
    return err.value


# ------------------------------------------------------------------------------------------------
# The log: writing, verifying, resuming


def test_log_chains_records_and_verifies(tmp_path, key):
    log = AuditLog.open(tmp_path, key, origin=ORIGIN)
    first = log.append(body(0))
    second = log.append(body(1))
    cp = log.checkpoint()
    closing = log.close()
    assert (first.seq, second.seq) == (0, 1)
    assert first.prev == bytes(32) and second.prev == first.hash
    assert cp.checkpoint.tree_size == 2 and cp.checkpoint.root_hash == merkle.root_hash([first.leaf_hash, second.leaf_hash])
    assert closing.checkpoint.closes_segment and closing.signature_valid(key.public_key())
    result = verify_log(tmp_path, public_key=key.public_key(), require_closed=True)
    assert result.size == 2 and result.closed and result.key_pinned and result.unsigned_records == 0
    assert result.summary_line().startswith("OK: 2 records in 1 segment, root ")
    assert result.latest_checkpoint == closing


def test_records_need_a_canonical_form(tmp_path, key):
    with AuditLog.open(tmp_path, key, origin=ORIGIN) as log:
        for bad in ({"x": math.nan}, {"x": np.float32(1.0)}, {"x": 2**60}, ["not", "a", "dict"]):
            with pytest.raises((CanonicalJSONError, TypeError)):
                log.append(bad)
        assert log.size == 0
    assert verify_log(tmp_path).size == 0


def test_one_writer_at_a_time_and_no_silent_restart(tmp_path, key):
    log = AuditLog.open(tmp_path, key, origin=ORIGIN)
    with pytest.raises(UserError, match="another process is writing"):
        AuditLog.open(tmp_path, key, resume=True)
    log.close()
    with pytest.raises(UserError, match="already holds an audit log"):
        AuditLog.open(tmp_path, key, origin=ORIGIN)
    with pytest.raises(UserError, match="no audit log to resume"):
        AuditLog.open(tmp_path / "elsewhere", key, resume=True)


def test_resume_continues_the_chain(tmp_path, key, other_key):
    write_log(tmp_path, key, 3)
    with pytest.raises(UserError, match="not by the pinned key"):
        AuditLog.open(tmp_path, other_key, resume=True)
    with pytest.raises(UserError, match="belongs to 'test-run'"):
        AuditLog.open(tmp_path, key, origin="another-run", resume=True)
    log = AuditLog.open(tmp_path, key, resume=True)
    assert (log.size, log.segment) == (3, 1)
    record = log.append(body(3))
    kill(log)  # a crash: record 3 is durable but no checkpoint covers it
    result = verify_log(tmp_path)
    assert (result.size, result.unsigned_records, result.closed) == (4, 1, False)
    log = AuditLog.open(tmp_path, key, resume=True)
    # The new segment's opening checkpoint signs the record the crashed segment left unsigned.
    assert log.latest_checkpoint.checkpoint.tree_size == 4 and log.last_record_hash == record.hash
    assert log.append(body(4)).prev == record.hash
    log.close()
    result = verify_log(tmp_path, public_key=key.public_key(), require_closed=True)
    assert result.size == 5 and len(result.segments) == 3 and result.unsigned_records == 0
    assert any("was resumed in a later segment" in n for n in result.notes)


def test_closed_segments_are_ordinary_mcap(tmp_path, key):
    from mcap.reader import make_reader

    write_log(tmp_path, key, 3)
    with open(seg(tmp_path), "rb") as f:
        topics = [channel.topic for _, channel, _ in make_reader(f).iter_messages()]
    assert topics.count(RECORD_TOPIC) == 3 and topics[0] == "/audit/segment"


def test_mcap_stream_reader_on_a_cut_file(tmp_path, key):
    """Why the reader frames records itself: mcap's StreamReader yields the complete chunks of a
    cut file, then raises whatever the cut provokes, without saying where the cut is."""
    from mcap.stream_reader import StreamReader

    write_log(tmp_path, key, 3)
    data = seg(tmp_path).read_bytes()
    total = len(messages(seg(tmp_path)))
    errors = set()
    for cut in range(len(data) // 3, len(data) - 1, 97):
        got = 0
        with pytest.raises(Exception) as err:  # noqa: PT011 - the point is that the type varies
            for record in StreamReader(io.BytesIO(data[:cut]), validate_crcs=True).records:
                got += type(record).__name__ == "Message"
        errors.add(type(err.value).__name__)
        assert got <= total
    assert len(errors) > 1, errors


# ------------------------------------------------------------------------------------------------
# Tamper suite: every alteration must be detected


def test_payload_bit_flip_is_caught_by_the_chunk_crc(tmp_path, key):
    write_log(tmp_path, key, 3)
    path = seg(tmp_path)
    data = bytearray(path.read_bytes())
    where = data.index(b'"tag":""')  # inside record 0's JSON
    data[where + 2] ^= 0x01
    path.write_bytes(bytes(data))
    fails(tmp_path, "CRC")


def _altered_records(path: Path, *, seq: int, recompute: str, resign_with=None) -> list:
    """Change record ``seq``'s body and rebuild the chain after it, as a forger would.

    recompute: "crc" (only the MCAP CRCs), "chain" (seq/prev links too), "roots" (and the
    checkpoints' Merkle roots, keeping their old signatures), "resign" (and sign with ``resign_with``).
    """
    out = []
    accumulator = merkle.MerkleAccumulator()
    prev = bytes(32)
    for m in messages(path):
        if m.topic == RECORD_TOPIC:
            record = AuditRecord.decode(m.data)
            payload = dict(record.body)
            if record.seq == seq:
                payload["mean_return"] = 1e6
            if recompute == "crc":
                data = AuditRecord.build(record.seq, record.prev, payload).canonical
            else:
                data = AuditRecord.build(record.seq, prev, payload).canonical
            rebuilt = AuditRecord.decode(data)
            prev = rebuilt.hash
            accumulator.append(rebuilt.leaf_hash)
            m = dataclasses.replace(m, data=data)
        elif m.topic == CHECKPOINT_TOPIC and recompute in ("roots", "resign"):
            signed = SignedCheckpoint.decode(m.data)
            cp = dataclasses.replace(signed.checkpoint, root_hash=accumulator.root())
            if recompute == "resign":
                cp = dataclasses.replace(cp, key_id=key_id(resign_with.public_key()))
                signed = SignedCheckpoint.sign(cp, resign_with)
            else:
                signed = SignedCheckpoint(cp, signed.signature)
            m = dataclasses.replace(m, data=signed.to_bytes())
        out.append(m)
    return out


@pytest.mark.parametrize(("recompute", "match"), [
    ("crc", "Merkle root .* does not match"),  # the checkpoint right after it sees the change first
    ("chain", "Merkle root .* does not match"),
    ("roots", "signature is not valid"),
    ("resign", "names key"),
])
def test_altered_record_with_the_chain_recomputed(tmp_path, key, other_key, recompute, match):
    write_log(tmp_path, key, 4)
    path = seg(tmp_path)
    rewrite(path, _altered_records(path, seq=1, recompute=recompute, resign_with=other_key))
    fails(tmp_path, match)


def test_altered_record_without_checkpoints_breaks_the_next_link(tmp_path, key):
    write_log(tmp_path, key, 4, checkpoint_every=10)
    path = seg(tmp_path)
    rewrite(path, _altered_records(path, seq=1, recompute="crc"))
    err = fails(tmp_path, "is not the hash of the record before it")
    assert err.field == "record 2"


def test_truncation_is_detected(tmp_path, key):
    write_log(tmp_path, key, 4)
    full = verify_log(tmp_path)
    trusted = full.latest_checkpoint
    path = seg(tmp_path)
    data = path.read_bytes()
    chunks = sorted({m.chunk_offset for m in messages(path)})
    for cut in (chunks[-1] + 30, chunks[-2] + 1, chunks[3] - 1, chunks[1] + 100):
        path.write_bytes(data[:cut])
        # Alone, a cut log looks like a crashed one: it verifies, but says it was not closed...
        result = verify_log(tmp_path)
        assert not result.closed and result.size <= full.size
        # ...so a finished run is checked as closed, and against a checkpoint kept elsewhere.
        fails(tmp_path, "not closed", require_closed=True)
        if result.size < full.size:
            fails(tmp_path, "rollback detected", trusted=trusted)
    # A cut after the closing checkpoint (in the MCAP index) loses nothing that was signed.
    path.write_bytes(data[:-1])
    result = verify_log(tmp_path, require_closed=True, trusted=trusted)
    assert result.size == full.size and any("index was never written" in n for n in result.notes)


def test_cutting_an_earlier_segment_is_detected(tmp_path, key):
    write_log(tmp_path, key, 3)
    extend_log(tmp_path, key, 2)
    path = seg(tmp_path, 0)
    cut = messages(path)[:-3]  # drop the last record, its checkpoint and the closing checkpoint
    rewrite(path, cut, close=False)
    fails(tmp_path, "continues the chain at seq 3, but 2 records precede it")


def test_deleted_segment_files_are_detected(tmp_path, key):
    write_log(tmp_path, key, 2)
    extend_log(tmp_path, key, 2)
    extend_log(tmp_path, key, 2)
    trusted = verify_log(tmp_path).latest_checkpoint
    seg(tmp_path, 2).unlink()  # the newest segment: the rest is an honest, older log
    fails(tmp_path, "rollback detected", trusted=trusted)
    seg(tmp_path, 0).unlink()
    fails(tmp_path, "segment-0000.mcap is missing")


@pytest.mark.parametrize(("edit", "match"), [
    ("reorder", "has seq 2 where seq 1 belongs"),
    ("delete", "has seq 2 where seq 1 belongs"),
    ("duplicate", "has seq 1 where seq 2 belongs"),
])
def test_reordered_deleted_and_duplicated_records(tmp_path, key, edit, match):
    write_log(tmp_path, key, 4, checkpoint_every=10)  # no checkpoint in between: the chain alone must catch it
    path = seg(tmp_path)
    msgs = messages(path)
    at = [i for i, m in enumerate(msgs) if m.topic == RECORD_TOPIC]
    one, two = at[1], at[2]
    if edit == "reorder":
        msgs[one], msgs[two] = msgs[two], msgs[one]
    elif edit == "delete":
        del msgs[one]
    else:
        msgs.insert(two, msgs[one])
    rewrite(path, msgs)
    fails(tmp_path, match)


def test_checkpoint_signed_with_another_key(tmp_path, key, other_key):
    write_log(tmp_path, key, 3)
    path = seg(tmp_path)
    msgs = messages(path)
    i = next(i for i, m in enumerate(msgs) if m.topic == CHECKPOINT_TOPIC and i > 2)
    cp = SignedCheckpoint.decode(msgs[i].data).checkpoint
    # Signed by another key but still naming ours: the signature fails...
    forged = SignedCheckpoint(cp, other_key.sign(cp.signed_message()))
    rewrite(path, msgs[:i] + [dataclasses.replace(msgs[i], data=forged.to_bytes())] + msgs[i + 1:])
    fails(tmp_path, "signature is not valid")
    # ...and naming the other key, it is not the log's key.
    honest = SignedCheckpoint.sign(dataclasses.replace(cp, key_id=key_id(other_key.public_key())), other_key)
    rewrite(path, msgs[:i] + [dataclasses.replace(msgs[i], data=honest.to_bytes())] + msgs[i + 1:])
    fails(tmp_path, "names key")


def test_log_forged_with_another_key_fails_only_against_the_pinned_key(tmp_path, key, other_key):
    write_log(tmp_path, other_key, 3)  # a whole log signed, self-consistently, by someone else
    assert not verify_log(tmp_path).key_pinned
    assert "key not pinned" in verify_log(tmp_path).summary_line()
    fails(tmp_path, "not by the pinned key", public_key=key.public_key())


def test_forked_history_is_detected(tmp_path, key):
    honest, fork = tmp_path / "honest", tmp_path / "fork"
    write_log(honest, key, 5)
    log = AuditLog.open(fork, key, origin=ORIGIN)
    for i in range(5):
        log.append(body(i, tag="rewritten" if i >= 3 else ""))
        log.checkpoint()
    log.close()
    trusted = verify_log(honest).latest_checkpoint
    fails(fork, "fork detected: same size, different root", trusted=trusted)
    extend_log(fork, key, 2)
    fails(fork, "fork detected: the log's first 5 records differ", trusted=trusted)


def test_rollback_to_an_older_honest_log_is_detected(tmp_path, key):
    run = tmp_path / "run"
    write_log(run, key, 3)
    shutil.copytree(run, tmp_path / "old")
    extend_log(run, key, 3)
    trusted = verify_log(run).latest_checkpoint
    assert verify_log(tmp_path / "old").size == 3  # the old copy is honest on its own...
    fails(tmp_path / "old", "rollback detected: the log holds 3 records, but .* vouches for 6", trusted=trusted)
    # ...while the current log is consistent with the same trusted checkpoint, and with an older one.
    older = verify_log(tmp_path / "old").latest_checkpoint
    assert "consistency proof" in verify_log(run, trusted=older).notes[-1]
    verify_log(run, trusted=trusted, require_closed=True)


def test_trusted_checkpoint_must_belong_to_the_log(tmp_path, key, other_key):
    write_log(tmp_path / "a", key, 2)
    write_log(tmp_path / "b", other_key, 2)
    trusted = verify_log(tmp_path / "a").latest_checkpoint
    fails(tmp_path / "b", "is signed by key", trusted=trusted)
    forged = SignedCheckpoint(dataclasses.replace(trusted.checkpoint, tree_size=1), trusted.signature)
    fails(tmp_path / "a", "signature is not valid under the log's key", trusted=forged)


def test_segment_start_and_closing_rules(tmp_path, key):
    write_log(tmp_path, key, 2)
    extend_log(tmp_path, key, 1)
    path = seg(tmp_path, 1)
    msgs = messages(path)
    # a record appended after the closing checkpoint
    extra = AuditRecord.build(3, AuditRecord.decode(msgs[-3].data).hash, body(3)).canonical
    rewrite(path, msgs + [dataclasses.replace(msgs[-3], data=extra, sequence=3)])
    fails(tmp_path, "message after the segment's closing checkpoint")
    # a segment start that does not restate the previous checkpoint
    start = json.loads(msgs[0].data)
    start["restated_checkpoint"] = None
    rewrite(path, [dataclasses.replace(msgs[0], data=canonical_json(start))] + msgs[1:])
    fails(tmp_path, "does not restate the log's last checkpoint")


# ------------------------------------------------------------------------------------------------
# Byte-level fuzz: any mutation of the files is detected, or changes nothing the log says


def _mutate(data: bytes, edits) -> bytes:
    out = bytearray(data)
    for kind, position, value in edits:
        if not out:
            break
        at = position % len(out)
        if kind == "flip":
            out[at] ^= 1 << (value % 8)
        elif kind == "set":
            out[at] = value % 256
        elif kind == "delete":
            del out[at: at + 1 + value % 16]
        elif kind == "insert":
            out[at:at] = bytes([value % 256]) * (1 + value % 5)
        elif kind == "truncate":
            del out[at:]
    return bytes(out)


edits_strategy = st.lists(st.tuples(st.sampled_from(["flip", "set", "delete", "insert", "truncate"]),
                                    st.integers(0, 1 << 20), st.integers(0, 255)), min_size=1, max_size=3)


@pytest.fixture(scope="module")
def fuzz_logs(tmp_path_factory, key):
    """A closed two-segment log and a crashed one, with what verify says about them unaltered."""
    base = tmp_path_factory.mktemp("fuzz")
    closed, crashed = base / "closed", base / "crashed"
    write_log(closed, key, 2)
    extend_log(closed, key, 1)
    kill(write_log(crashed, key, 3, close=False))
    return {name: (run, records_of(run), verify_log(run).latest_checkpoint) for name, run in
            (("closed", closed), ("crashed", crashed))}


def _fuzz_once(run: Path, original: list[bytes], trusted, key, segment: int, edits, require_closed: bool):
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / "run"
        shutil.copytree(run, copy)
        path = seg(copy, segment)
        path.write_bytes(_mutate(path.read_bytes(), edits))
        try:
            got = records_of(copy, public_key=key.public_key(), trusted=trusted, require_closed=require_closed)
        except VerificationError:
            return  # detected
        # Not detected: then it changed nothing the log says (e.g. a byte of the MCAP index).
        assert got == original


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(edits=edits_strategy, segment=st.integers(0, 1))
def test_fuzz_closed_log(fuzz_logs, key, edits, segment):
    run, original, trusted = fuzz_logs["closed"]
    _fuzz_once(run, original, trusted, key, segment, edits, require_closed=True)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(edits=edits_strategy)
def test_fuzz_crashed_log(fuzz_logs, key, edits):
    run, original, trusted = fuzz_logs["crashed"]
    _fuzz_once(run, original, trusted, key, 0, edits, require_closed=False)


# ------------------------------------------------------------------------------------------------
# Crash safety


def _cut_points(size: int, every: int) -> list[int]:
    return sorted(set(range(0, size + 1, every)) | set(range(max(0, size - 40), size + 1)))


def _check_every_cut(tmp_path: Path, key, every: int) -> None:
    run = tmp_path / "run"
    kill(write_log(run, key, 3, close=False, checkpoint_every=2))
    path = seg(run)
    data = path.read_bytes()
    last = -1
    for cut in _cut_points(len(data), every):
        path.write_bytes(data[:cut])
        try:
            result = verify_log(run, public_key=key.public_key())
        except VerificationError as err:
            # Only a cut inside the very first chunk (segment start + opening checkpoint) leaves
            # nothing durable at all.
            assert "nothing of this log was ever durable" in str(err), (cut, err)
            size = 0
        else:
            size = result.size
            assert 0 <= result.segments[0].torn_bytes <= cut
        assert size >= last, cut  # a longer prefix never holds fewer records
        last = size
    assert last == 3


def test_every_cut_of_an_open_segment_verifies(tmp_path, key):
    _check_every_cut(tmp_path, key, every=41)


@pytest.mark.slow
def test_every_byte_cut_of_an_open_segment_verifies(tmp_path, key):
    _check_every_cut(tmp_path, key, every=1)


def test_resume_after_a_cut_continues_the_chain(tmp_path, key):
    run = tmp_path / "run"
    kill(write_log(run, key, 4, close=False, checkpoint_every=3))
    data = seg(run).read_bytes()
    chunks = sorted({m.chunk_offset for m in messages(seg(run))})
    for cut in (len(data), len(data) - 5, chunks[-3] + 7, chunks[1], chunks[0] + 10):
        case = tmp_path / f"cut-{cut}"
        shutil.copytree(run, case)
        seg(case).write_bytes(data[:cut])
        if cut > chunks[0] + 10:
            before = verify_log(case).size
            extend_log(case, key, 2)
        else:
            before = 0
            _restart(case, key)
        assert verify_log(case, public_key=key.public_key(), require_closed=True).size == before + 2


def _restart(run: Path, key) -> None:
    """A cut inside the first chunk: nothing was durable, so resuming starts the chain afresh."""
    with pytest.raises(VerificationError, match="nothing of this log was ever durable"):
        verify_log(run)
    log = AuditLog.open(run, key, origin=ORIGIN, resume=True)
    assert (log.size, log.segment) == (0, 1)
    for i in range(2):
        log.append(body(i))
    log.close()


def test_power_loss_tails(tmp_path, key):
    run = tmp_path / "run"
    kill(write_log(run, key, 2, close=False))
    path = seg(run)
    data = path.read_bytes()
    path.write_bytes(data + bytes(5000))  # space allocated, never written
    result = verify_log(run)
    assert result.size == 2 and result.segments[0].torn_bytes == 5000
    # The last chunk half on disk (zeros where its end should be): a torn tail, not corruption.
    last_chunk = messages(path)[-1].chunk_offset
    path.write_bytes(data[: last_chunk + 40] + bytes(len(data) - last_chunk - 40))
    assert verify_log(run).size == 2
    # A segment file the writer had just created, never written.
    extra = seg(run, 1)
    extra.write_bytes(bytes(4096))
    assert verify_log(run).segments[1].torn_bytes == 4096
    extra.unlink()
    # But damage followed by an intact chunk is corruption, wherever it sits.
    first_chunk = messages(path)[0].chunk_offset
    damaged = bytearray(data)
    damaged[first_chunk + 60] ^= 0xFF
    path.write_bytes(bytes(damaged))
    fails(run, "corrupt MCAP")


CHILD = """
import itertools, sys
from defoneos_mava.audit import AuditLog, load_signing_key
log = AuditLog.open(sys.argv[1], load_signing_key(sys.argv[2]), origin="sigkill", resume=sys.argv[3] == "resume")
print("ready", flush=True)
for i in itertools.count():
    log.append({"i": i, "pad": "x" * (i % 300)})
    if i % 2:
        log.checkpoint()
"""


def test_sigkill_at_a_random_moment(tmp_path):
    files = generate_key_files(tmp_path / "keys")
    key = load_signing_key(files.private_key)
    run = tmp_path / "run"
    seed = int.from_bytes(os.urandom(4), "big")
    rng = random.Random(seed)
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    sizes = []
    for mode in ("new", "resume"):
        child = subprocess.Popen([sys.executable, "-c", CHILD, str(run), str(files.private_key), mode],
                                 stdout=subprocess.PIPE, env=env)
        try:
            assert child.stdout.readline() == b"ready\n"
            time.sleep(rng.uniform(0.0, 0.4))
        finally:
            child.send_signal(signal.SIGKILL)
            child.wait()
            child.stdout.close()
        result = verify_log(run, public_key=key.public_key())
        sizes.append(result.size)
    assert sizes[1] >= sizes[0], seed
    log = AuditLog.open(run, key, resume=True)
    assert log.size == sizes[1]
    log.append({"after": "the crash"})
    log.close()
    seqs = []
    verify_log(run, public_key=key.public_key(), require_closed=True, on_record=lambda r: seqs.append(r.seq))
    assert seqs == list(range(sizes[1] + 1)), seed


# ------------------------------------------------------------------------------------------------
# Command line


def cli(capsys, *argv) -> tuple[int, str, str]:
    try:
        code = cli_main.main([str(a) for a in argv])
    except SystemExit as stop:
        code = stop.code
    out = capsys.readouterr()
    return code, out.out, out.err


def test_keygen_writes_a_private_key_only_its_owner_reads(tmp_path, capsys):
    code, out, _ = cli(capsys, "keygen", "--out", tmp_path / "keys")
    assert code == 0
    private, public = tmp_path / "keys" / "audit_ed25519", tmp_path / "keys" / "audit_ed25519.pub"
    assert private.stat().st_mode & 0o777 == 0o600
    assert f"key id: {key_id(load_public_key(public))}" in out
    assert key_id(load_signing_key(private).public_key()) == key_id(load_public_key(public))
    code, _, err = cli(capsys, "keygen", "--out", tmp_path / "keys")
    assert code == 2 and "already exists" in err


def test_verify_show_and_checkpoint_commands(tmp_path, capsys):
    cli(capsys, "keygen", "--out", tmp_path / "keys")
    key = load_signing_key(tmp_path / "keys" / "audit_ed25519")
    pub = tmp_path / "keys" / "audit_ed25519.pub"
    run = tmp_path / "run"
    write_log(run, key, 3)
    code, out, _ = cli(capsys, "verify", run, "--key", pub, "--require-closed")
    assert code == 0 and out.startswith("OK: 3 records in 1 segment, root ") and "(pinned)" in out
    code, out, _ = cli(capsys, "verify", run / "audit")
    assert code == 0 and "signature self-consistent, key not pinned" in out
    code, out, _ = cli(capsys, "checkpoint", run, "--out", tmp_path / "trusted.json")
    assert code == 0 and "3 records" in out
    extend_log(run, key, 1)
    code, out, _ = cli(capsys, "verify", run, "--trusted", tmp_path / "trusted.json")
    assert code == 0 and "consistent with the trusted checkpoint of size 3" in out
    code, out, _ = cli(capsys, "show", run, "--seq", "1:3")
    assert "record 1 " in out and "record 2 " in out and "record 0 " not in out and "record 3 " not in out
    assert '"chunk": 1' in out
    # a failing log: exit 1, the failing record named
    path = seg(run, 1)
    data = bytearray(path.read_bytes())
    data[data.index(b'"chunk":3') + 8] ^= 0x01
    path.write_bytes(bytes(data))
    code, out, _ = cli(capsys, "verify", run)
    assert code == 1 and out.startswith("FAIL: ") and "segment-0001.mcap" in out


@pytest.mark.parametrize("case", ["missing run", "empty folder", "private as --key", "garbage key",
                                  "missing key", "bad trusted", "bad seq"])
def test_user_errors_are_one_line_and_exit_2(tmp_path, capsys, key, case):
    write_log(tmp_path / "run", key, 1)
    (tmp_path / "empty").mkdir()
    (tmp_path / "garbage.pub").write_text("not a key")
    (tmp_path / "bad.json").write_text('{"checkpoint": 1}')
    files = generate_key_files(tmp_path / "keys")
    argv = {
        "missing run": ["verify", tmp_path / "nope"],
        "empty folder": ["verify", tmp_path / "empty"],
        "private as --key": ["verify", tmp_path / "run", "--key", files.private_key],
        "garbage key": ["verify", tmp_path / "run", "--key", tmp_path / "garbage.pub"],
        "missing key": ["verify", tmp_path / "run", "--key", tmp_path / "none.pub"],
        "bad trusted": ["verify", tmp_path / "run", "--trusted", tmp_path / "bad.json"],
        "bad seq": ["show", tmp_path / "run", "--seq", "3:1"],
    }[case]
    code, out, err = cli(capsys, *argv)
    assert code == 2 and out == ""
    assert err.startswith("error: ") and err.count("\n") == 1 and "Fix: " in err and "Traceback" not in err


def test_signing_key_readable_by_others_is_refused(tmp_path):
    files = generate_key_files(tmp_path)
    os.chmod(files.private_key, 0o644)
    with pytest.raises(UserError, match="chmod 600"):
        load_signing_key(files.private_key)


def test_entry_point_runs_as_a_module(tmp_path, key):
    write_log(tmp_path, key, 1)
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    done = subprocess.run([sys.executable, "-m", "defoneos_mava.audit", "verify", str(tmp_path)],
                          capture_output=True, text=True, env=env, check=False)
    assert done.returncode == 0 and done.stdout.startswith("OK: 1 record in 1 segment")


# ------------------------------------------------------------------------------------------------
# On-device trajectory digest


def _tree(worlds: int = 3):
    rng = np.random.default_rng(0)
    return {
        "pos": jnp.asarray(rng.normal(size=(worlds, 5)), jnp.float32),
        "step": jnp.arange(worlds, dtype=jnp.int32),
        "quat": jnp.asarray(rng.normal(size=(worlds, 2, 2)), jnp.float32),
        "done": jnp.asarray([True, False, True][:worlds]),
    }


def test_any_single_bit_flip_changes_that_world_digest_only():
    tree = _tree()
    base = np.asarray(jax.jit(mix)(init_digest(3), tree))
    flipped_trees, flipped_world = [], []
    for name in ("pos", "step", "quat"):
        leaf = np.asarray(tree[name])
        bits = leaf.view(np.uint32)
        for flat in range(bits.size):
            world = np.unravel_index(flat, bits.shape)[0]
            for b in range(32):
                changed = bits.copy().reshape(-1)
                changed[flat] ^= np.uint32(1 << b)
                flipped_trees.append({**tree, name: changed.reshape(bits.shape).view(leaf.dtype)})
                flipped_world.append(world)
    for world in range(3):
        done = np.asarray(tree["done"]).copy()
        done[world] = ~done[world]
        flipped_trees.append({**tree, "done": done})
        flipped_world.append(world)
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.asarray(np.stack(xs)), *flipped_trees)
    digests = np.asarray(jax.jit(jax.vmap(mix, in_axes=(None, 0)))(init_digest(3), stacked))
    assert len(flipped_world) == 3 * (5 + 1 + 4) * 32 + 3
    for digest, world in zip(digests, flipped_world):
        assert np.all(digest[world] != base[world])  # both lanes change
        others = [w for w in range(3) if w != world]
        assert np.array_equal(digest[others], base[others])


def test_digest_is_deterministic_and_pinned():
    tree = _tree()
    eager = digest_hex(mix(init_digest(3), tree))
    assert digest_hex(jax.jit(mix)(init_digest(3), tree)) == eager
    assert digest_hex(jax.jit(mix)(init_digest(3), tree)) == eager
    # Pinned: the digest is part of the record format; changing the mix changes old records' meaning.
    assert eager == ["58169ffeeeac9244", "7faee7614fa8505a", "d89cb275dd439617"]


def test_a_change_at_any_step_survives_the_rest_of_the_rollout():
    steps = jnp.asarray(np.random.default_rng(1).normal(size=(6, 2, 3)), jnp.float32)  # (time, worlds, k)

    @jax.jit
    def rollout(xs):
        return jax.lax.scan(lambda d, x: (mix(d, {"x": x}), None), init_digest(2), xs)[0]

    base = np.asarray(rollout(steps))
    for t in range(6):
        bits = np.asarray(steps).view(np.uint32).copy()
        bits[t, 1, 2] ^= np.uint32(1)
        changed = np.asarray(rollout(jnp.asarray(bits.view(np.float32))))
        assert np.all(changed[1] != base[1]) and np.array_equal(changed[0], base[0]), t


def test_digest_wants_a_worlds_axis():
    with pytest.raises(ValueError, match="leading axis of 3 worlds"):
        mix(init_digest(3), {"x": jnp.zeros((2, 4))})


# ------------------------------------------------------------------------------------------------
# Record fields for the runner


@pytest.mark.parametrize("typed", [False, True])
def test_episode_keys_field_rebuilds_every_episode_key(typed):
    stage_key = jax.random.key(7) if typed else jax.random.PRNGKey(7)
    worlds, episodes = [0, 3, 3, 1], [5, 0, 1, 9]
    field = episode_keys_field(stage_key, worlds=worlds, episodes=episodes)
    assert parse_canonical(canonical_json(field)) == field
    for i, (w, e) in enumerate(zip(worlds, episodes)):
        direct = jax.random.fold_in(jax.random.fold_in(stage_key, w), e)
        if typed:
            direct = jax.random.key_data(direct)
        assert np.array_equal(np.asarray(episode_key_from_field(field, i)), np.asarray(direct))
    assert not np.array_equal(np.asarray(episode_key_from_field(field, 1)), np.asarray(episode_key_from_field(field, 2)))


def test_episode_batch_record_goes_into_the_log(tmp_path, key):
    stage_key = jax.random.PRNGKey(3)
    keys_field = episode_keys_field(stage_key, worlds=[0, 1], episodes=[0, 0])
    digests = digest_hex(mix(init_digest(2), {"x": jnp.ones((2, 3))}))
    record = episode_batch_record(
        stage="hover-1", chunk=4, episode_keys=keys_field,
        returns=np.asarray([1.5, np.float32(0.1)], np.float32), lengths=np.asarray([200, 37]),
        successes=np.asarray([True, False]), trajectory_digests=digests,
        digests={"config": "ab" * 32, "parameters": "cd" * 32}, environment=environment_field(),
    )
    assert record["episodes"]["return"][1] == float(np.float32(0.1))
    assert record["return_stats"]["max"] == 1.5
    with AuditLog.open(tmp_path, key, origin=ORIGIN) as log:
        log.append(record)
    shown = []
    verify_log(tmp_path, on_record=lambda r: shown.append(r.body))
    assert shown == [record]
    with pytest.raises(ValueError, match="returns has 1 entries for 2 episodes"):
        episode_batch_record(stage="s", chunk=0, episode_keys=keys_field, returns=[1.0], lengths=[1, 2],
                             successes=[True, True], trajectory_digests=digests, digests={}, environment={})
    assert episode_key(stage_key, 1, 0).shape == (2,)

