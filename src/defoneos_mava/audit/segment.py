"""MCAP segment files: writing so each commit is durable, and reading back what is durable.

MCAP cannot be appended to, so the log is a series of files ``segment-0000.mcap``,
``segment-0001.mcap``, ... each written start to finish by one writer. Inside a file:

    magic, Header, then per commit one Chunk (CRC-32 over its records) + its MessageIndex,
    and, once the segment is closed, DataEnd (CRC-32 over the data section), summary, Footer, magic.

``SegmentWriter.commit`` ends the chunk in progress, flushes it and fsyncs the file, so every
message added before a commit is on disk when it returns. Chunks are never cut anywhere else (the
chunk size limit is effectively infinite), so a chunk is the unit of durability.

Reading (``SegmentReader``) walks the top-level records in file order itself and hands each one,
bounded to its declared length, to mcap's record parsers with CRC validation on. We do not feed
the whole file to ``mcap.stream_reader.StreamReader``: on a file cut short it yields the complete
chunks and then raises whatever the cut happens to provoke (``struct.error``, ``EndOfFile``, a CRC
error), and it never says where the cut was; a verifier must tell a torn tail from corruption.
The rule:

- A segment without a Footer may end in a torn tail: the last top-level record cut short by the
  end of the file, trailing bytes that are all zero (space the file system allocated but never
  wrote, after a power loss), or a final chunk that fails to parse with no valid chunk after it
  (a write the power loss left half on disk). That tail was never durable; it is ignored and its
  size reported.
- Anything else that fails to parse, fails a CRC, or is not what our writer writes (an unknown
  record, a message outside a chunk, a foreign channel or schema, bytes after the Footer) is
  corruption, reported with its byte offset.
"""

from __future__ import annotations

import dataclasses
import io
import os
import re
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, MessageIndex, Schema
from mcap.stream_reader import breakup_chunk
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, IndexType, Writer

from .. import __version__
from .canonical import canonical_json
from ..fileio import fsync_dir

MAGIC = b"\x89MCAP0\r\n"
RECORD_HEADER = 9  # opcode (1 byte) + length (8 bytes)
FOOTER_BODY = 20  # summary_start (8) + summary_offset_start (8) + summary_crc (4)
SEGMENT_NAME = re.compile(r"^segment-(\d{4,})\.mcap$")
MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
# Chunks end only at commit(): a limit no commit reaches means mcap never cuts one on its own.
NEVER_CUT = 1 << 62

RECORD_TOPIC = "/audit/records"
CHECKPOINT_TOPIC = "/audit/checkpoints"
SEGMENT_TOPIC = "/audit/segment"

_HEX64 = {"type": "string", "pattern": "^[0-9a-f]{64}$"}
_COUNT = {"type": "integer", "minimum": 0}
_CHECKPOINT = {
    "type": "object",
    "additionalProperties": False,
    "required": ["format", "origin", "tree_size", "root_hash", "timestamp_ms", "key_id", "segment", "closes_segment"],
    "properties": {
        "format": {"const": "defoneos-mava/audit-checkpoint/1"},
        "origin": {"type": "string"},
        "tree_size": _COUNT,
        "root_hash": _HEX64,
        "timestamp_ms": _COUNT,
        "key_id": _HEX64,
        "segment": _COUNT,
        "closes_segment": {"type": "boolean"},
    },
}
_SIGNED_CHECKPOINT = {
    "type": "object",
    "additionalProperties": False,
    "required": ["checkpoint", "signature"],
    "properties": {"checkpoint": _CHECKPOINT, "signature": {"type": "string", "pattern": "^[0-9a-f]{128}$"}},
}
_DRAFT = "https://json-schema.org/draft/2020-12/schema"
SCHEMAS: dict[str, tuple[str, dict]] = {
    # topic: (schema name, JSON Schema)
    SEGMENT_TOPIC: ("defoneos_mava.audit.SegmentStart", {
        "$schema": _DRAFT,
        "type": "object",
        "additionalProperties": False,
        "required": ["format", "origin", "segment", "public_key", "key_id", "first_seq", "prev",
                     "restated_checkpoint", "writer"],
        "properties": {
            "format": {"const": "defoneos-mava/audit-segment/1"},
            "origin": {"type": "string"},
            "segment": _COUNT,
            "public_key": _HEX64,
            "key_id": _HEX64,
            "first_seq": _COUNT,
            "prev": _HEX64,
            "restated_checkpoint": {"oneOf": [{"type": "null"}, _SIGNED_CHECKPOINT]},
            "writer": {"type": "object", "additionalProperties": {"type": "string"}},
        },
    }),
    RECORD_TOPIC: ("defoneos_mava.audit.Record", {
        "$schema": _DRAFT,
        "type": "object",
        "additionalProperties": False,
        "required": ["seq", "prev", "body"],
        "properties": {"seq": _COUNT, "prev": _HEX64, "body": {"type": "object"}},
    }),
    CHECKPOINT_TOPIC: ("defoneos_mava.audit.SignedCheckpoint", {"$schema": _DRAFT, **_SIGNED_CHECKPOINT}),
}


def segment_name(index: int) -> str:
    return f"segment-{index:04d}.mcap"


def list_segments(audit_dir: Path) -> list[tuple[int, Path]]:
    """Segment files in ``audit_dir`` by index (gaps are the verifier's business, not ours)."""
    found = []
    for path in audit_dir.iterdir():
        match = SEGMENT_NAME.match(path.name)
        if match:
            found.append((int(match.group(1)), path))
    return sorted(found)


class SegmentWriter:
    """One segment file, created exclusively (never over an existing one)."""

    def __init__(self, path: Path) -> None:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        self.path = path
        self._file: BinaryIO = os.fdopen(fd, "wb")
        self._mcap = Writer(
            self._file,
            chunk_size=NEVER_CUT,
            compression=CompressionType.NONE,  # records are small; compression would only blur the CRC story
            index_types=IndexType.ALL,  # so ordinary MCAP tools can seek in a closed segment
            enable_crcs=True,
            enable_data_crcs=True,
        )
        self._mcap.start(profile="", library=f"defoneos-mava {__version__}; {LIBRARY_IDENTIFIER}")
        self._channels: dict[str, int] = {}
        for topic, (name, schema) in SCHEMAS.items():
            schema_id = self._mcap.register_schema(name, SCHEMA_ENCODING, canonical_json(schema))
            self._channels[topic] = self._mcap.register_channel(topic, MESSAGE_ENCODING, schema_id)
        fsync_dir(path.parent)  # the new file's name must survive a crash as surely as its contents

    def add(self, topic: str, data: bytes, *, log_time_ns: int, sequence: int = 0) -> None:
        """Queue a message in the chunk in progress; nothing is durable until ``commit``."""
        self._mcap.add_message(self._channels[topic], log_time_ns, data, log_time_ns, sequence=sequence & 0xFFFFFFFF)

    def commit(self) -> None:
        """End the chunk, write it and fsync: everything added so far is durable when this returns."""
        self._mcap.flush()
        os.fsync(self._file.fileno())

    def finish(self) -> None:
        """Write the MCAP summary and footer, fsync and close the file."""
        self._mcap.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()

    def abandon(self) -> None:
        """Close the file as it stands (after an I/O error): the durable prefix is what it is."""
        try:
            self._file.close()
        except OSError:
            pass


@dataclasses.dataclass(frozen=True)
class SegmentMessage:
    topic: str
    data: bytes
    sequence: int
    log_time_ns: int
    chunk_offset: int  # where the chunk holding it starts in the file, for error messages


class SegmentCorrupt(Exception):
    def __init__(self, path: Path, offset: int, reason: str) -> None:
        self.path = path
        self.offset = offset
        self.reason = reason
        super().__init__(f"{path}: byte {offset}: {reason}")


class _RecordError(Exception):
    """One top-level record failed to parse or check; the reader decides: torn tail or corruption."""


class SegmentReader:
    """Reads one segment's messages in file order. After ``messages()`` is exhausted, ``has_footer``,
    ``durable_bytes`` and ``torn_bytes`` say how the file ended."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.has_footer = False
        self.durable_bytes = 0
        self.torn_bytes = 0
        self.torn_reason: str | None = None
        self.summary_torn = False

    def messages(self) -> Iterator[SegmentMessage]:
        with open(self.path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            yield from self._read(f, size)

    def _read(self, f: BinaryIO, size: int) -> Iterator[SegmentMessage]:
        head = f.read(len(MAGIC))
        if head != MAGIC:
            if len(head) < len(MAGIC) and MAGIC.startswith(head):
                self._torn(0, size, "the file ends inside the MCAP magic")
                return
            if _all_zero(f, 0):
                self._torn(0, size, "the file was allocated but never written")
                return
            raise SegmentCorrupt(self.path, 0, "not an MCAP file (bad magic)")
        crc = zlib.crc32(MAGIC)
        offset = len(MAGIC)
        state = _ChunkState()
        in_summary = False
        summary_start = 0
        while True:
            if size - offset < RECORD_HEADER:
                self._torn(offset, size, "the file ends inside a record header")
                return
            header = f.read(RECORD_HEADER)
            opcode, length = struct.unpack("<BQ", header)
            if length > size - offset - RECORD_HEADER:
                self._torn(offset, size, f"a record of {length} bytes runs past the end of the file")
                return
            body = f.read(length)
            record_end = offset + RECORD_HEADER + length
            if in_summary:
                # The summary repeats what the data section said, for seeking readers; we read nothing
                # from it, but its CRC (checked at the Footer) must hold.
                if opcode == Opcode.FOOTER:
                    self._finish(f, size, offset, body, summary_start)
                    return
                offset = record_end
                continue
            try:
                if offset == len(MAGIC):
                    if opcode != Opcode.HEADER:
                        raise _RecordError("the first record is not an MCAP Header")
                    _parse_exactly(Header.read, body)
                elif opcode == Opcode.CHUNK:
                    messages = state.read_chunk(body, offset)
                elif opcode == Opcode.MESSAGE_INDEX:
                    _parse_exactly(MessageIndex.read, body)
                elif opcode == Opcode.DATA_END:
                    data_end = _parse_exactly(DataEnd.read, body)
                    if data_end.data_section_crc not in (0, crc):
                        raise SegmentCorrupt(self.path, offset, "data section CRC does not match: bytes before it were altered")
                    in_summary = True
                    summary_start = record_end
                else:
                    raise _RecordError(f"unexpected {_opcode_name(opcode)} record in the data section")
            except _RecordError as err:
                if self._tail_is_torn(f, size, record_end):
                    self._torn(offset, size, f"the last chunk is damaged ({err})")
                    return
                raise SegmentCorrupt(self.path, offset, str(err)) from None
            if opcode == Opcode.CHUNK:
                self.durable_bytes = record_end
                yield from messages
            crc = zlib.crc32(header + body, crc)
            offset = record_end

    def _finish(self, f: BinaryIO, size: int, offset: int, body: bytes, summary_start: int) -> None:
        try:
            footer = _parse_exactly(Footer.read, body)
        except _RecordError as err:
            raise SegmentCorrupt(self.path, offset, str(err)) from None
        expected_start = summary_start if offset > summary_start else 0
        if footer.summary_start != expected_start:
            raise SegmentCorrupt(self.path, offset, "footer points at the wrong summary start")
        if footer.summary_crc:
            f.seek(footer.summary_start or offset)
            covered = f.read(offset + RECORD_HEADER + FOOTER_BODY - 4 - (footer.summary_start or offset))
            if zlib.crc32(covered) != footer.summary_crc:
                raise SegmentCorrupt(self.path, offset, "summary CRC does not match: the summary or footer was altered")
        end = offset + RECORD_HEADER + len(body)
        f.seek(end)
        tail = f.read()
        if tail == MAGIC:
            self.has_footer = True
            self.durable_bytes = size
        elif len(tail) < len(MAGIC) and MAGIC.startswith(tail):
            self._torn(end, size, "the file ends inside the closing MCAP magic")
        else:
            raise SegmentCorrupt(self.path, end, "bytes after the MCAP footer")

    def _torn(self, offset: int, size: int, reason: str) -> None:
        self.torn_bytes = size - offset
        self.torn_reason = reason if self.torn_bytes else None

    def _tail_is_torn(self, f: BinaryIO, size: int, after: int) -> bool:
        """After a record that failed: is everything that follows unwritten or unusable?

        A valid chunk (or the DataEnd/Footer of a finished file) after the failure means the damage
        is in the middle of written data: corruption. Nothing usable after it is what a power loss
        leaves of the last commit: a torn tail.
        """
        offset = after
        while size - offset >= RECORD_HEADER:
            f.seek(offset)
            opcode, length = struct.unpack("<BQ", f.read(RECORD_HEADER))
            if length > size - offset - RECORD_HEADER:
                break
            if opcode in (Opcode.DATA_END, Opcode.FOOTER):
                return False
            if opcode == Opcode.CHUNK and _chunk_is_intact(f.read(length)):
                return False
            offset += RECORD_HEADER + length
        return True


def _all_zero(f: BinaryIO, start: int) -> bool:
    f.seek(start)
    while block := f.read(1 << 16):
        if any(block):
            return False
    return True


def _chunk_is_intact(body: bytes) -> bool:
    try:
        breakup_chunk(_parse_exactly(Chunk.read, body), validate_crc=True)
    except Exception:  # noqa: BLE001 - we only ask whether it parses
        return False
    return True


class _ChunkState:
    """Schemas and channels defined so far in one segment, and the check that they are ours."""

    def __init__(self) -> None:
        self.schemas: dict[int, str] = {}  # schema id -> topic it describes
        self.topics: dict[int, str] = {}  # channel id -> topic

    def read_chunk(self, body: bytes, offset: int) -> list[SegmentMessage]:
        chunk = _parse_exactly(Chunk.read, body)
        if chunk.compression != "":
            raise _RecordError(f"chunk compression {chunk.compression!r} (this writer never compresses)")
        if len(chunk.data) != chunk.uncompressed_size:
            raise _RecordError("chunk size fields disagree")
        try:
            inner = breakup_chunk(chunk, validate_crc=True)
        except Exception as err:  # noqa: BLE001 - untrusted bytes through mcap's parser: any failure is damage
            raise _RecordError(f"chunk does not parse ({type(err).__name__}: {err})") from None
        out = []
        for record in inner:
            if isinstance(record, Schema):
                self._define_schema(record)
            elif isinstance(record, Channel):
                self._define_channel(record)
            elif isinstance(record, Message):
                if record.channel_id not in self.topics:
                    raise _RecordError(f"message on undefined channel {record.channel_id}")
                out.append(SegmentMessage(self.topics[record.channel_id], record.data, record.sequence,
                                          record.log_time, offset))
            else:
                raise _RecordError(f"unexpected {type(record).__name__} inside a chunk")
        return out

    def _define_schema(self, schema: Schema) -> None:
        for topic, (name, definition) in SCHEMAS.items():
            if schema.name == name:
                if schema.encoding != SCHEMA_ENCODING or schema.data != canonical_json(definition):
                    raise _RecordError(f"schema {name} differs from this version's definition")
                if self.schemas.get(schema.id, topic) != topic:
                    raise _RecordError(f"schema id {schema.id} is defined twice")
                self.schemas[schema.id] = topic
                return
        raise _RecordError(f"foreign schema {schema.name!r}")

    def _define_channel(self, channel: Channel) -> None:
        topic = self.schemas.get(channel.schema_id)
        if topic is None or channel.topic != topic or channel.message_encoding != MESSAGE_ENCODING or channel.metadata:
            raise _RecordError(f"channel {channel.topic!r} is not one of the audit channels")
        if self.topics.get(channel.id, topic) != topic:
            raise _RecordError(f"channel id {channel.id} is defined twice")
        self.topics[channel.id] = topic


def _parse_exactly(read, body: bytes):
    """Parse one record body with mcap's reader for it, insisting it uses exactly the bytes it has."""
    stream = ReadDataStream(io.BytesIO(body))
    try:
        record = read(stream)
    except Exception as err:  # noqa: BLE001 - see read_chunk: a parse failure of untrusted bytes is damage
        raise _RecordError(f"record does not parse ({type(err).__name__}: {err})") from None
    if stream.count != len(body):
        raise _RecordError("record length does not match its contents")
    return record


def _opcode_name(opcode: int) -> str:
    try:
        return Opcode(opcode).name
    except ValueError:
        return f"unknown (opcode {opcode:#04x})"
