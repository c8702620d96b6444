"""Run log: one MCAP file per run, readable in Foxglove and by `read_log`.

Channels: `/hil/cycle` (protobuf `hilctl.Cycle`, one message per control cycle, see cycle_codec)
and `/hil/events` (JSON, JSON Schema `hilctl.Event`); the metadata record `hilctl` holds the
caller's strings. log_time = publish_time = start_ns + round(t * 1e9), start_ns being the wall
clock when the log was opened.
"""

from __future__ import annotations

import gc
import io
import math
import mmap
import queue
import struct
import threading
import time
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

from hilctl import __version__
from hilctl.cycle_codec import (
    CYCLE_FIELDS,
    MESSAGE_NAME,
    TRUTH_FIELDS,
    CycleLayout,
    decode_generic,
    file_descriptor_set,
    message_class,
)
from hilctl.errors import LogError
from hilctl.mcap_writer import BlockWriter
from hilctl.safeio import create_exclusive, open_regular

CYCLE_TOPIC, EVENT_TOPIC, METADATA_NAME = "/hil/cycle", "/hil/events", "hilctl"
EVENT_KINDS = ("start", "stop", "fault", "info")
# fmt: off
CHUNK_SIZE = 256 * 1024  # small chunks bound what a killed run loses: the chunk being filled
MAX_QUEUED = 60_000  # ~1 min at 1 kHz of backlog (~60 MB); past this a real-time run drops and counts
# The writer thread's idle poll, which adds at most this to close(). A stepped simulation polls
# seldom, for big blocks (fewer hand-overs of the interpreter); a real-time run often, so that the
# writer's bursts stay short beside a loop with a deadline.
POLL_S, POLL_LOSSLESS_S = 0.002, 0.02
BLOCK = 1024  # most cycles encoded in one block
_MAGIC = b"\x89MCAP0\r\n"

def _schema(title: str, description: str, props: dict) -> bytes:
    head = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "description": description}
    return orjson.dumps({**head, "type": "object", "properties": props, "required": list(props)})


EVENT_SCHEMA = _schema(
    "hilctl.Event",
    "A run event: start, stop, fault or info.",
    {
        "t": {"type": "number", "description": "time since start of the run [s]"},
        "kind": {"type": "string", "enum": list(EVENT_KINDS), "description": "event kind"},
        "reason": {"type": "string", "description": "short reason"},
        "detail": {"type": "string", "description": "free text for people"},
    },
)


TIMING_TOPIC, FRAMES_TOPIC = "/hil/timing", "/can/frames"
_TIMING_FIELDS = {
    "k": ("integer", "cycle index"),
    "t": ("number", "scheduled time of the cycle since start [s]"),
    "lateness": ("number", "how late the cycle started after its deadline [s]"),
    "read": ("number", "time in the plant exchange (send commands, collect replies) [s]"),
    "observe": ("number", "time in the observer [s]"),
    "control": ("number", "time in the controller [s]"),
    "shape": ("number", "time in supervision and command shaping [s]"),
    "write": ("number", "time handing the cycle to the log writer [s]"),
    "missed": ("integer", "periods skipped before this cycle because a deadline was missed"),
}
TIMING_SCHEMA = _schema("hilctl.Timing", "Real-time loop timing of one control cycle.", {
    name: {"type": kind, "description": desc} for name, (kind, desc) in _TIMING_FIELDS.items()})
FRAME_SCHEMA = _schema("hilctl.CanFrame", "One raw CAN frame, as sent or received.", {
    "t": {"type": "number", "description": "time since start of the run [s]"},
    "dir": {"type": "string", "enum": ["tx", "rx"], "description": "tx: sent by hilctl; rx: received"},
    "id": {"type": "integer", "description": "arbitration ID"},
    "extended": {"type": "boolean", "description": "29-bit ID"},
    "dlc": {"type": "integer", "description": "data length code"},
    "data": {"type": "string", "description": "data bytes, hex"},
})
EXTRA_CHANNELS = {TIMING_TOPIC: ("hilctl.Timing", TIMING_SCHEMA), FRAMES_TOPIC: ("hilctl.CanFrame", FRAME_SCHEMA)}


METADATA_CRC = "metadata_crc32"  # MCAP's metadata records have no CRC: a flipped bit would change the profile


def metadata_crc(metadata: dict[str, str]) -> str:
    return f"{zlib.crc32(orjson.dumps(metadata, option=orjson.OPT_SORT_KEYS)):08x}"


class LogExists(LogError):
    """The log's name is taken (by another run, or by anything planted there): pick another."""


def _reason(exc: BaseException) -> str:
    return exc.strerror if isinstance(exc, OSError) and exc.strerror else f"{type(exc).__name__}: {exc}"


class RunLog:
    """Context manager. Writes from a background thread so the control thread never blocks."""

    def __init__(self, path: Path, n_joints: int, with_truth: bool, metadata: dict[str, str],
                 lossless: bool = False, extra_topics: tuple[str, ...] = ()):
        # lossless: wait for the writer instead of dropping when it falls far behind. Right for a
        # stepped simulation, which has no deadline and can outrun the disk; wrong on hardware.
        self.lossless = lossless
        self._poll_s = POLL_LOSSLESS_S if lossless else POLL_S
        self.path, self.n_joints = Path(path), int(n_joints)
        self.fields: tuple[str, ...] = CYCLE_FIELDS + (TRUTH_FIELDS if with_truth else ())
        self._shape = (len(self.fields), self.n_joints)
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in metadata.items()):
            raise TypeError("run log metadata must map str to str")
        self._queue: queue.SimpleQueue = queue.SimpleQueue()  # put is C code and never blocks
        self.failed: BaseException | None = None  # the writer thread's exception, once it has died
        self._closed, self._close_lock = False, threading.Lock()
        self._written = self._events = 0
        self.dropped = 0  # write_cycle/event calls not logged (writer failed, closed, or far behind)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # Never over an existing file, never through a planted link: two runs in one second pick one
            # name, and in a shared folder a link could point anywhere (see hilctl.safeio).
            try:
                self._file = create_exclusive(self.path)  # closed by the writer thread
            except FileExistsError:
                raise LogExists(f"cannot write log {self.path}: something is already there") from None
            self.start_ns = time.time_ns()
            w = self._writer = BlockWriter(self._file, chunk_size=CHUNK_SIZE)
            # The file object buffers this, so a full disk usually shows up later, via close().
            w.start(profile="", library=f"hilctl/{__version__}")
            self._layout = CycleLayout(self.fields, self.n_joints)
            schema = w.register_schema(MESSAGE_NAME, "protobuf", file_descriptor_set())
            # The channel says which fields this run has, so a reader knows the layout before a message.
            layout = {"fields": ",".join(self.fields), "joints": str(self.n_joints)}
            self._cycle_ch = w.register_channel(CYCLE_TOPIC, "protobuf", schema, layout)
            schema = w.register_schema("hilctl.Event", "jsonschema", EVENT_SCHEMA)
            self._event_ch = w.register_channel(EVENT_TOPIC, "json", schema)
            self._extra = {}  # topic -> [channel id, sequence]: timing and raw frames of CAN runs
            for topic in extra_topics:
                name, data = EXTRA_CHANNELS[topic]
                self._extra[topic] = [w.register_channel(topic, "json", w.register_schema(name, "jsonschema", data)), 0]
            w.add_metadata(METADATA_NAME, {**metadata, METADATA_CRC: metadata_crc(metadata)})
            try:
                self._file.flush()  # what the log is, on disk before the first cycle
            except OSError:
                pass  # a full disk: the writer thread meets the same error and reports it (close())
        except OSError as exc:
            if hasattr(self, "_file"):
                self._file.close()
            raise LogError(f"cannot write log {self.path}: {_reason(exc)}") from exc
        self._thread = threading.Thread(target=self._run, name=f"RunLog({self.path.name})", daemon=True)
        self._thread.start()

    def writer_thread(self) -> int | None:
        """Native id of the writer thread: a real-time loop gives it its priority, since a writer descheduled
        while it holds the interpreter's lock would hold up the loop too."""
        return self._thread.native_id

    @property
    def cycles_written(self) -> int:
        return self._written

    def write_cycle(self, k: int, t: float, values: np.ndarray) -> None:
        if self._queue.qsize() >= MAX_QUEUED and self.lossless:
            while self._queue.qsize() >= MAX_QUEUED // 2 and self.failed is None:
                time.sleep(self._poll_s)
        if self.failed is not None or self._closed or self._queue.qsize() >= MAX_QUEUED:
            self.dropped += 1
            return
        # A copy, since the caller reuses its buffer.
        rows = np.array(values, dtype=np.float64, order="C")
        if rows.shape != self._shape:
            raise ValueError(f"write_cycle expects shape {self._shape}, got {rows.shape}")
        self._queue.put((int(k), float(t), rows))

    def event(self, t: float, kind: str, reason: str = "", detail: str = "") -> None:
        if kind not in EVENT_KINDS:
            raise ValueError(f"event kind must be one of {EVENT_KINDS}, got {kind!r}")
        if self.failed is not None or self._closed:
            self.dropped += 1
            return
        self._queue.put((None, float(t), {"t": float(t), "kind": kind, "reason": str(reason), "detail": str(detail)}))

    def record(self, topic: str, t: float, payload: dict) -> None:
        """A message on one of the extra JSON topics (/hil/timing, /can/frames); never blocks."""
        if self.failed is not None or self._closed:
            self.dropped += 1
            return
        self._queue.put((topic, float(t), payload))

    def _add_event(self, ns: int, payload: dict) -> None:
        self._events += 1
        self._writer.add_message(self._event_ch, ns, orjson.dumps(payload), ns, self._events)

    def _get(self):
        while True:  # poll: a put that must wake a blocked get() costs the control thread ~8 µs more
            try:
                return self._queue.get_nowait()
            except queue.Empty:
                time.sleep(self._poll_s)

    def _ns(self, t: float) -> int:
        # A NaN/inf time must not kill the log; such a message gets the start time.
        return self.start_ns + round(t * 1e9) if math.isfinite(t) else self.start_ns

    def _write_cycles(self, cycles: list) -> None:
        """Consecutive cycles as one block: encoding and records in a few array operations."""
        k = np.fromiter((c[0] for c in cycles), np.int64, len(cycles))
        t = np.fromiter((c[1] for c in cycles), np.float64, len(cycles))
        finite = np.isfinite(t)
        ns = np.full(len(cycles), self.start_ns, np.int64)
        ns[finite] += np.rint(t[finite] * 1e9).astype(np.int64)
        payloads = self._layout.encode_block(k, t, np.stack([c[2] for c in cycles]))
        self._writer.add_block(self._cycle_ch, ns.astype(np.uint64), payloads, (k & 0xFFFFFFFF).astype(np.uint32))
        self._written += len(cycles)

    def _run(self) -> None:
        w, t, cycles = self._writer, 0.0, []
        item = ()
        try:
            while (item := self._get()) is not None:
                while item is not None:  # take what is queued; consecutive cycles go as one block
                    k, t, payload = item
                    if type(k) is int:
                        cycles.append(item)
                    else:
                        if cycles:
                            self._write_cycles(cycles)
                            cycles = []
                        if k is None:
                            self._add_event(self._ns(t), payload)
                        else:
                            channel = self._extra[k]
                            channel[1] += 1
                            ns = self._ns(t)
                            w.add_message(channel[0], ns, orjson.dumps(payload), ns, channel[1] & 0xFFFFFFFF)
                    if len(cycles) >= BLOCK:
                        break
                    try:
                        item = self._queue.get_nowait()
                    except queue.Empty:
                        break
                if cycles:
                    self._write_cycles(cycles)
                    cycles = []
                if item is None:
                    break
            if self.dropped:  # say so in the log itself, where the analysis will look
                detail = f"{self.dropped} cycles/events dropped: the log writer could not keep up"
                self._add_event(self._ns(t), {"t": t, "kind": "info", "reason": "dropped", "detail": detail})
            w.finish()
            self._file.close()
        except Exception as exc:  # reported by close(), never on the control thread
            self.failed = exc
            try:
                self._file.close()
            except OSError:
                pass  # the buffered tail fails the same way; the first error is the one to report
            while item is not None:  # drain up to close()'s sentinel, unless finish() already took it
                item = self._get()

    def close(self) -> None:
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
            self._queue.put(None)
            self._thread.join()
        if self.failed is not None:
            raise LogError(f"cannot write log {self.path}: {_reason(self.failed)}") from self.failed

    def __enter__(self) -> RunLog:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            self.close()
        except LogError as log_exc:
            if exc is None or not hasattr(exc, "add_note"):  # add_note: Python 3.11+
                raise
            exc.add_note(str(log_exc))  # don't mask the error that ended the run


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
        raise LogError(f"{what}: {_reason(exc)}") from exc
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
    timing = {name: np.array([row.get(name, np.nan) for row in c.timing], float) for name in _TIMING_FIELDS}
    damage = list(c.damage)
    if ended and not complete and not c.skipped:  # the records ran to the end: only the summary was bad
        damage.append(f"{path}: its summary (the index at its end) is damaged; its {len(k)} cycles were read "
                      "record by record")
    if c.skipped:
        damage.append(f"{path} is damaged: {c.skipped} chunk{'s' if c.skipped > 1 else ''} failed to read and "
                      f"{'were' if c.skipped > 1 else 'was'} left out; {len(k)} cycles recovered"
                      + ("" if ended else ", and it was cut short"))
    return LogData(path, c.metadata, k, t, fields, c.events, complete and not damage, timing if c.timing else {},
                   c.frames, damage)
