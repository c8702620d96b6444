"""Reading a run log back (`read_log`), whole or cut short: a file that a kill, a power loss or a full
disk left without its summary is recovered from its complete chunks; damage is named, never a traceback."""

from __future__ import annotations

import gc
import io
import mmap
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import orjson
import zstandard
from google.protobuf.message import DecodeError
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message, Metadata, Schema, Statistics
from mcap.stream_reader import CRCValidationError, get_chunk_data_stream

from hilctl.cycle_codec import (
    TRUTH_FIELDS,
    CycleLayout,
    decode_generic,
    message_class,
)
from hilctl.errors import LogError
from hilctl.log_format import (
    CYCLE_TOPIC,
    EVENT_TOPIC,
    FRAMES_TOPIC,
    METADATA_CRC,
    METADATA_NAME,
    TIMING_FIELDS,
    TIMING_TOPIC,
    metadata_crc,
    os_reason,
)
from hilctl.safeio import open_regular

_MAGIC = b"\x89MCAP0\r\n"


@dataclass
class LogData:
    path: Path
    metadata: dict[str, str]
    k: np.ndarray  # (N,) int64
    t: np.ndarray  # (N,) float64
    fields: dict[str, np.ndarray]  # name -> (N, n_joints) float64, every array field in the log
    events: list[dict]  # each {"t", "kind", "reason", "detail"}
    complete: bool  # False when the file was cut short and recovered
    timing: dict[str, np.ndarray] = field(default_factory=dict)  # /hil/timing field -> (M,) array
    frames: int = 0  # /can/frames messages
    damage: list[str] = field(default_factory=list)  # what was wrong with the file, beyond being cut short
    records: dict[str, dict[str, str]] = field(default_factory=dict)  # other metadata records, e.g. `motors`

    @property
    def warnings(self) -> list[str]:
        """What a reader of the figures must be told: the log is not whole, or not as it was written."""
        out = list(self.damage)
        if not self.complete and not self.damage:
            out.append(f"{self.path} was cut short; recovered {len(self.k)} cycles from its complete chunks")
        return out

    def has_truth(self) -> bool:
        return all(name in self.fields for name in TRUTH_FIELDS)


# What a torn or damaged file raises from inside the mcap reader. Narrow on purpose: bad message content
# (ValueError, KeyError, TypeError from decoding) must be reported, not taken for a torn tail. Absurd
# lengths in a damaged record ask for memory that is not there.
_TORN = (McapError, struct.error, EOFError, CRCValidationError, UnicodeDecodeError, zstandard.ZstdError,
         MemoryError, OverflowError)
MAX_CHUNK_BYTES = 128 * 1024 * 1024  # RunLog's chunks are 256 KB; a length past this is damage
_RECORD, _CHANNEL_ID = struct.Struct("<BQ"), struct.Struct("<H")


def _chunk_records(chunk: Chunk) -> list:
    """A chunk's records, messages as (channel id, payload); all or nothing. Not mcap's
    breakup_chunk: it builds Python objects per message (~12 µs each), too slow for 600k."""
    if not 0 <= chunk.uncompressed_size <= MAX_CHUNK_BYTES:
        raise McapError(f"a chunk claims {chunk.uncompressed_size} bytes")
    stream, size = get_chunk_data_stream(chunk, validate_crc=True)
    data, records, end = stream.read(size), [], 0
    while end < size:
        opcode, length = _RECORD.unpack_from(data, end)
        start, end = end + 9, end + 9 + length
        if opcode == Opcode.MESSAGE:
            records.append((_CHANNEL_ID.unpack_from(data, start)[0], data[start + 22 : end]))
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            cls = Schema if opcode == Opcode.SCHEMA else Channel
            records.append(cls.read(ReadDataStream(io.BytesIO(data[start:end]))))
    if end != size:
        raise McapError("chunk records overrun the chunk")
    return records


class _Collector:
    """Takes records in file order; decodes /hil/cycle payloads BLOCK at a time, so that memory
    holds numpy blocks rather than millions of small Python lists."""

    BLOCK = 8192

    def __init__(self) -> None:
        self.metadata: dict[str, str] = {}
        self.records: dict[str, dict[str, str]] = {}
        self.events: list[dict] = []
        self.timing: list[dict] = []
        self.frames = 0
        self.schemas: dict[int, bytes] = {}
        self.topics: dict[int, str] = {}
        self.cycle_id: int | None = None
        self.fields: tuple[str, ...] = ()
        self.n, self.pending, self.blocks = 0, [], []
        self.expected: int | None = None  # /hil/cycle message count in the summary's statistics
        self.damage: list[str] = []
        self.skipped = 0  # damaged chunks left out

    def count(self) -> int:
        return len(self.pending) + sum(len(b[0]) for b in self.blocks)

    def record(self, rec) -> None:
        if isinstance(rec, tuple):  # a message from a chunk
            if rec[0] == self.cycle_id:
                self.pending.append(rec[1])
            else:
                topic = self.topics.get(rec[0])
                if topic == EVENT_TOPIC:
                    self.events.append(orjson.loads(rec[1]))
                elif topic == TIMING_TOPIC:
                    self.timing.append(orjson.loads(rec[1]))
                elif topic == FRAMES_TOPIC:
                    self.frames += 1
        elif isinstance(rec, Chunk):
            cycle_id, pending = self.cycle_id, self.pending
            for r in _chunk_records(rec):
                if type(r) is tuple and r[0] == cycle_id:  # the hot path, inlined
                    pending.append(r[1])
                else:
                    self.record(r)
                    cycle_id = self.cycle_id
            if len(self.pending) >= self.BLOCK:
                self.flush()
        elif isinstance(rec, Message):  # outside any chunk: not what RunLog writes, but valid MCAP
            self.record((rec.channel_id, rec.data))
        elif isinstance(rec, Schema):
            self.schemas[rec.id] = rec.data
        elif isinstance(rec, Channel):
            self.topics[rec.id] = rec.topic
            if rec.topic == CYCLE_TOPIC and self.cycle_id is None:
                self.fields = tuple(rec.metadata["fields"].split(","))
                self.n, self.cycle_id = int(rec.metadata["joints"]), rec.id
                self.layout = CycleLayout(self.fields, self.n)
                self.schema = self.schemas[rec.schema_id]
        elif isinstance(rec, Metadata) and rec.name == METADATA_NAME:
            self.metadata.update(rec.metadata)
            crc = self.metadata.pop(METADATA_CRC, None)
            if crc is not None and crc != metadata_crc(self.metadata):
                self.damage.append("its metadata fails its checksum: the profile and settings it records may "
                                   "not be the run's")
        elif isinstance(rec, Metadata):
            self.records[rec.name] = dict(rec.metadata)
        elif isinstance(rec, Statistics):
            self.expected = rec.channel_message_counts.get(self.cycle_id, 0)

    def flush(self) -> None:
        data, self.pending = self.pending, []
        if not data:
            if not self.blocks:  # a run with no cycles still reads as arrays of length 0
                self.blocks.append((np.zeros(0, np.int64), np.zeros(0), np.zeros((0, len(self.fields), self.n))))
            return
        block = self.layout.decode(data)
        if block is None:  # not hilctl's own layout (rewritten by another tool?): decode generically
            block = decode_generic(message_class(self.schema), data, self.fields, self.n)
        self.blocks.append(block)


def _read_indexed(f, c: _Collector, size: int) -> None:
    """The normal reader: the summary's chunk index, skipping message indexes (~3 µs a message). A chunk
    that fails its CRC is left out and counted; the chunks after it are read all the same."""
    f.seek(0)  # make_reader checks the magic where the stream is
    reader = make_reader(f)
    summary = reader.get_summary()
    if summary is None or summary.statistics is None:
        raise McapError("no summary")
    for rec in [*summary.schemas.values(), *summary.channels.values(), *reader.iter_metadata()]:
        c.record(rec)
    for index in sorted(summary.chunk_indexes, key=lambda i: i.chunk_start_offset):
        start, length = index.chunk_start_offset, index.chunk_length
        if not (0 < start and 9 < length <= MAX_CHUNK_BYTES and start + length <= size):
            raise McapError("a chunk index points outside the file")
        f.seek(start + 9)  # past opcode and length, as mcap's SeekingReader does
        body = f.read(length - 9)
        try:
            c.record(Chunk.read(ReadDataStream(io.BytesIO(body))))
        except _TORN:
            c.skipped += 1
    c.record(summary.statistics)
    if c.expected != c.count() and not c.skipped:
        raise McapError(f"read {c.count()} cycles, the summary says {c.expected}")
    if not c.skipped and not _data_crc_matches(f, size):
        # Every chunk passed its own CRC: the damage is in a record outside them (a channel's description,
        # a schema, a message index), which nothing else checks.
        c.damage.append("its data section fails its checksum: a record outside the chunks (a channel or schema "
                        "description) may be damaged")


def _data_crc_matches(f, size: int) -> bool:
    """The DataEnd record's CRC of everything before it (0: not computed by the writer)."""
    f.seek(size - len(_MAGIC) - 29)  # the footer: opcode, length, summary start and offset, CRC
    footer = f.read(29)
    start = int.from_bytes(footer[9:17], "little") if len(footer) == 29 and footer[0] == Opcode.FOOTER else 0
    if not 13 <= start <= size:
        return True
    f.seek(start - 13)
    head = f.read(13)
    if len(head) != 13 or head[0] != Opcode.DATA_END:
        return True  # another layout: nothing to check against
    expected = int.from_bytes(head[9:13], "little")
    if expected == 0:
        return True
    f.seek(0)
    crc, left = 0, start - 13
    while left > 0:
        block = f.read(min(left, 1 << 24))
        if not block:
            return False
        crc, left = zlib.crc32(block, crc), left - len(block)
    return crc == expected


def _summary_channels(f, size: int) -> list:
    """The summary's schemas and channels, if the file has a readable summary: the scan below reads the
    data section's copies too, but one of those may be the damaged record."""
    if size < 64:
        return []
    try:
        f.seek(0)
        summary = make_reader(f).get_summary()
    except (*_TORN, ValueError, KeyError, TypeError, IndexError):
        return []
    return [] if summary is None else [*summary.schemas.values(), *summary.channels.values()]


_PARSED = {Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel, Opcode.MESSAGE: Message, Opcode.CHUNK: Chunk,
           Opcode.METADATA: Metadata}
_KNOWN = set(range(Opcode.HEADER, Opcode.DATA_END + 1))


def _scan(data, c: _Collector) -> bool:
    """Record by record from the start, for a file without a usable summary (cut short, or damaged). A
    chunk is parsed whole before any of its messages is kept; past a damaged record the scan resumes
    at the next chunk that parses and passes its CRC, so one bad byte loses one chunk, not the rest.
    Returns whether the records ran to the end of the data section."""
    size, pos = len(data), len(_MAGIC)
    while pos + 9 <= size:
        opcode, length = _RECORD.unpack_from(data, pos)
        end = pos + 9 + length
        if opcode in (Opcode.DATA_END, Opcode.FOOTER):
            return True
        if opcode in _KNOWN and end <= size and (opcode != Opcode.CHUNK or length <= MAX_CHUNK_BYTES):
            cls = _PARSED.get(opcode)
            try:
                if cls is not None:
                    c.record(cls.read(ReadDataStream(io.BytesIO(data[pos + 9:end]))))
                pos = end
                continue
            except _TORN:
                pass
        found = _next_chunk(data, pos + 1)
        if found is None:
            return False  # a torn tail (or damage with no intact chunk after it)
        c.skipped += 1
        pos = found
    return False


def _next_chunk(data, pos: int) -> int | None:
    """The offset of the next chunk record that parses and passes its CRC, or None."""
    size = len(data)
    while (pos := data.find(bytes([Opcode.CHUNK]), pos)) >= 0 and pos + 9 <= size:
        length = _RECORD.unpack_from(data, pos)[1]
        if length <= min(MAX_CHUNK_BYTES, size - pos - 9):
            try:
                _chunk_records(Chunk.read(ReadDataStream(io.BytesIO(data[pos + 9:pos + 9 + length]))))
                return pos
            except _TORN:
                pass
        pos += 1
    return None


def read_log(path) -> LogData:
    """Read a run log; a file cut short or damaged is recovered from its intact chunks (complete=False,
    and LogData.warnings says what happened)."""
    path, gc_was_enabled, complete = Path(path), gc.isenabled(), False
    what = f"cannot read log {path}"
    gc.disable()  # millions of short-lived lists and floats would set off useless full collections
    try:
        with open_regular(path) as f:
            if f.read(len(_MAGIC)) != _MAGIC:
                raise LogError(f"{what}: {'not an MCAP file' if f.tell() else 'file is empty'}")
            size = f.seek(0, 2)
            f.seek(size - len(_MAGIC))
            ended = False
            if size >= 64 and f.read() == _MAGIC:  # a finished file ends with the magic too
                try:
                    _read_indexed(f, c := _Collector(), size)
                    complete, ended = not c.skipped, True
                except _TORN:
                    pass
            if not ended:
                c = _Collector()
                for rec in _summary_channels(f, size):  # a damaged channel record need not lose the file
                    c.record(rec)
                with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
                    ended = _scan(data, c)
            if c.cycle_id is None:
                raise LogError(f"{what}: no {CYCLE_TOPIC} channel (not a hilctl log, or cut short early)")
            c.flush()
    except OSError as exc:
        raise LogError(f"{what}: {os_reason(exc)}") from exc
    except (ValueError, KeyError, TypeError, IndexError, AttributeError, DecodeError, RecursionError) as exc:
        raise LogError(f"{what}: malformed hilctl data ({type(exc).__name__}: {str(exc)[:200]})") from exc
    finally:
        if gc_was_enabled:
            gc.enable()
    k, t = (np.concatenate([b[i] for b in c.blocks]) for i in (0, 1))  # flush() made at least one
    fields = {f: np.concatenate([b[2][:, i] for b in c.blocks]) for i, f in enumerate(c.fields)}
    if np.any(np.diff(k) < 0):  # written in order, so only a hand-made file gets here
        order = np.argsort(k, kind="stable")
        k, t, fields = k[order], t[order], {f: a[order] for f, a in fields.items()}
    timing = {name: np.array([row.get(name, np.nan) for row in c.timing], float) for name in TIMING_FIELDS}
    damage = list(c.damage)
    if ended and not complete and not c.skipped:  # the records ran to the end: only the summary was bad
        damage.append(f"{path}: its summary (the index at its end) is damaged; its {len(k)} cycles were read "
                      "record by record")
    if c.skipped:
        damage.append(f"{path} is damaged: {c.skipped} chunk{'s' if c.skipped > 1 else ''} failed to read and "
                      f"{'were' if c.skipped > 1 else 'was'} left out; {len(k)} cycles recovered"
                      + ("" if ended else ", and it was cut short"))
    return LogData(path, c.metadata, k, t, fields, c.events, complete and not damage, timing if c.timing else {},
                   c.frames, damage, records=c.records)
