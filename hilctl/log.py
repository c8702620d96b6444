"""Run log: one MCAP file per run, readable in Foxglove and by `read_log`.

Channels (JSON messages, JSON Schema 2020-12): `/hil/cycle` (`hilctl.Cycle`, one message per
control cycle) and `/hil/events` (`hilctl.Event`); the metadata record `hilctl` holds the caller's
strings. log_time = publish_time = start_ns + round(t * 1e9), start_ns being the wall clock when
the log was opened. JSON has no NaN/inf: non-finite values are written as null, read back as NaN.
"""

from __future__ import annotations

import gc
import io
import itertools
import math
import operator
import queue
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import orjson
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, get_chunk_data_stream
from mcap.writer import CompressionType, Writer

from hilctl import __version__
from hilctl.errors import LogError

CYCLE_TOPIC, EVENT_TOPIC, METADATA_NAME = "/hil/cycle", "/hil/events", "hilctl"
EVENT_KINDS = ("start", "stop", "fault", "info")
CYCLE_FIELDS: tuple[str, ...] = tuple(
    "q_des qd_des qdd_des q_meas q_hat qd_hat a_hat d_hat e s tau_ctrl tau_applied".split()
)
TRUTH_FIELDS: tuple[str, ...] = ("q_true", "qd_true", "d_true")

CHUNK_SIZE = 256 * 1024  # small chunks bound what a killed run loses (the chunk being filled)
MAX_QUEUED = 60_000  # ~1 min at 1 kHz; past this the disk is not keeping up: drop rather than grow
_MAGIC = b"\x89MCAP0\r\n"

_DESCRIPTIONS = {
    "k": "cycle index, 0 at the first control cycle",
    "t": "time since start of the run [s]",
    "q_des": "desired joint position [rad]",
    "qd_des": "desired joint velocity [rad/s]",
    "qdd_des": "desired joint acceleration [rad/s²]",
    "q_meas": "measured joint position [rad]",
    "q_hat": "estimated joint position (observer) [rad]",
    "qd_hat": "estimated joint velocity (observer) [rad/s]",
    "a_hat": "estimated lumped disturbance in acceleration units [rad/s²]",
    "d_hat": "estimated disturbance torque [N·m]",
    "e": "tracking error e = q_des − q [rad]",
    "s": "sliding variable [rad]",
    "tau_ctrl": "controller output torque, before safety shaping [N·m]",
    "tau_applied": "torque applied after safety shaping [N·m]",
    "q_true": "true joint position, simulation ground truth [rad]",
    "qd_true": "true joint velocity, simulation ground truth [rad/s]",
    "d_true": "true disturbance torque, simulation ground truth [N·m]",
}


def _schema(title: str, description: str, props: dict) -> bytes:
    head = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "description": description}
    return orjson.dumps({**head, "type": "object", "properties": props, "required": list(props)})


def cycle_schema(fields: tuple[str, ...], n_joints: int) -> bytes:
    props: dict = {
        "k": {"type": "integer", "minimum": 0, "description": _DESCRIPTIONS["k"]},
        "t": {"type": "number", "description": _DESCRIPTIONS["t"]},
    }
    for name in fields:
        desc = f"{_DESCRIPTIONS[name]}; one entry per joint, null if not finite"
        items = {"type": "array", "items": {"type": "number"}, "minItems": n_joints, "maxItems": n_joints}
        props[name] = {**items, "description": desc}
    return _schema("hilctl.Cycle", "One control cycle of a hilctl run.", props)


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


def _reason(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    return f"{type(exc).__name__}: {exc}"


class RunLog:
    """Context manager. Writes from a background thread so the control thread never blocks."""

    def __init__(self, path: Path, n_joints: int, with_truth: bool, metadata: dict[str, str]):
        self.path, self.n_joints = Path(path), int(n_joints)
        self.fields: tuple[str, ...] = CYCLE_FIELDS + (TRUTH_FIELDS if with_truth else ())
        self._shape = (len(self.fields), self.n_joints)
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in metadata.items()):
            raise TypeError("run log metadata must map str to str")
        self._queue: queue.SimpleQueue = queue.SimpleQueue()  # C put, never blocks the caller
        self._failed: BaseException | None = None
        self._closed, self._close_lock = False, threading.Lock()
        self._written = self._events = 0
        self._dropped_caller = self._dropped_writer = 0  # one writing thread each, so += cannot race
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "wb")  # noqa: SIM115 - closed by the writer thread
            self.start_ns = time.time_ns()
            w = self._writer = Writer(self._file, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
            # The file object buffers this, so a full disk usually shows up later, via close().
            w.start(profile="", library=f"hilctl/{__version__}")
            schema = w.register_schema("hilctl.Cycle", "jsonschema", cycle_schema(self.fields, self.n_joints))
            self._cycle_ch = w.register_channel(CYCLE_TOPIC, "json", schema)
            schema = w.register_schema("hilctl.Event", "jsonschema", EVENT_SCHEMA)
            self._event_ch = w.register_channel(EVENT_TOPIC, "json", schema)
            w.add_metadata(METADATA_NAME, dict(metadata))
        except OSError as exc:
            if hasattr(self, "_file"):
                self._file.close()
            raise LogError(f"cannot write log {self.path}: {_reason(exc)}") from exc
        self._thread = threading.Thread(target=self._run, name=f"RunLog({self.path.name})", daemon=True)
        self._thread.start()

    @property
    def failed(self) -> BaseException | None:
        return self._failed

    @property
    def cycles_written(self) -> int:
        return self._written

    @property
    def dropped(self) -> int:
        return self._dropped_caller + self._dropped_writer

    def write_cycle(self, k: int, t: float, values: np.ndarray) -> None:
        if self._failed is not None or self._closed or self._queue.qsize() >= MAX_QUEUED:
            self._dropped_caller += 1
            return
        # A copy, since the caller reuses its buffer; C order keeps rows contiguous for orjson.
        rows = np.array(values, dtype=np.float64, order="C")
        if rows.shape != self._shape:
            raise ValueError(f"write_cycle expects shape {self._shape}, got {rows.shape}")
        self._queue.put((int(k), float(t), rows))

    def event(self, t: float, kind: str, reason: str = "", detail: str = "") -> None:
        if kind not in EVENT_KINDS:
            raise ValueError(f"event kind must be one of {EVENT_KINDS}, got {kind!r}")
        if self._failed is not None or self._closed:
            self._dropped_caller += 1
            return
        self._queue.put((None, float(t), {"t": float(t), "kind": kind, "reason": str(reason), "detail": str(detail)}))

    def _run(self) -> None:
        w, fields, opt = self._writer, self.fields, orjson.OPT_SERIALIZE_NUMPY
        try:
            while (item := self._queue.get()) is not None:
                k, t, payload = item
                # A NaN/inf time must not kill the log; such a message gets the start time.
                ns = self.start_ns + round(t * 1e9) if math.isfinite(t) else self.start_ns
                if k is None:
                    self._events += 1
                    w.add_message(self._event_ch, ns, orjson.dumps(payload), ns, self._events)
                    continue
                msg = {"k": k, "t": t}
                msg.update(zip(fields, payload, strict=True))
                w.add_message(self._cycle_ch, ns, orjson.dumps(msg, option=opt), ns, k & 0xFFFFFFFF)
                self._written += 1
            w.finish()
            self._file.close()
        except Exception as exc:  # reported by close(), never on the control thread
            self._failed = exc
            try:
                self._file.close()
            except OSError:
                pass  # the buffered tail fails the same way; the first error is the one to report
            while self._queue.get() is not None:  # keep draining so close() finds its sentinel
                self._dropped_writer += 1

    def close(self) -> None:
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
            self._queue.put(None)
            self._thread.join()
        if self._failed is not None:
            raise LogError(f"cannot write log {self.path}: {_reason(self._failed)}") from self._failed

    def __enter__(self) -> RunLog:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            self.close()
        except LogError as log_exc:
            if exc is None or not hasattr(exc, "add_note"):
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

    def has_truth(self) -> bool:
        return all(name in self.fields for name in TRUTH_FIELDS)


# What a torn or damaged file can raise from inside the mcap reader.
_TORN = (McapError, struct.error, EOFError, ValueError, KeyError, zstandard.ZstdError)
_RECORD, _CHANNEL_ID = struct.Struct("<BQ"), struct.Struct("<H")


class _Malformed(Exception):
    """Bad message content: kept apart from _TORN so that it is reported, not 'recovered'."""


def _chunk_records(chunk: Chunk) -> tuple[list, list]:
    """(channel id, payload) of each message in a chunk, and its other records; all or nothing.
    mcap's breakup_chunk makes Python objects per message (~12 µs each): too slow for 600k."""
    stream, size = get_chunk_data_stream(chunk, validate_crc=True)
    data, messages, others, end = stream.read(size), [], [], 0
    while end < size:
        opcode, length = _RECORD.unpack_from(data, end)
        start, end = end + 9, end + 9 + length
        if opcode == Opcode.MESSAGE:
            messages.append((_CHANNEL_ID.unpack_from(data, start)[0], data[start + 22 : end]))
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            cls = Schema if opcode == Opcode.SCHEMA else Channel
            others.append(cls.read(ReadDataStream(io.BytesIO(data[start:end]))))
    if end != size:
        raise McapError("chunk records overrun the chunk")
    return messages, others


class _Collector:
    """Gathers records in file order and decodes /hil/cycle payloads BLOCK at a time, so memory
    holds numpy blocks rather than millions of small Python lists."""

    BLOCK = 8192

    def __init__(self) -> None:
        self.metadata: dict[str, str] = {}
        self.events: list[dict] = []
        self.schemas: dict[int, bytes] = {}
        self.topics: dict[int, str] = {}
        self.fields: tuple[str, ...] | None = None  # None until the /hil/cycle channel is seen
        self.n = self.count = 0
        self.pending: list[bytes] = []
        self.blocks: list[tuple] = []

    def record(self, rec) -> None:
        if isinstance(rec, Chunk):
            messages, others = _chunk_records(rec)
            for r in others:
                self.record(r)
            for channel_id, data in messages:
                self.message(channel_id, data)
        elif isinstance(rec, Message):
            self.message(rec.channel_id, rec.data)
        elif isinstance(rec, Schema):
            self.schemas[rec.id] = rec.data
        elif isinstance(rec, Channel):
            self.topics[rec.id] = rec.topic
            if rec.topic == CYCLE_TOPIC and self.fields is None:
                self.set_schema(self.schemas.get(rec.schema_id, b""))
        elif isinstance(rec, Metadata) and rec.name == METADATA_NAME:
            self.metadata.update(rec.metadata)

    def set_schema(self, data: bytes) -> None:
        try:
            props = orjson.loads(data)["properties"]
            fields = tuple(name for name, p in props.items() if p.get("type") == "array")
            self.n = int(props[fields[0]]["minItems"])
        except (ValueError, KeyError, TypeError, AttributeError, IndexError) as exc:
            raise _Malformed(f"{CYCLE_TOPIC} schema is not a hilctl.Cycle JSON schema") from exc
        self.fields = fields

    def message(self, channel_id: int, data: bytes) -> None:
        topic = self.topics.get(channel_id)
        if topic == CYCLE_TOPIC:
            self.pending.append(data)
            self.count += 1
            if len(self.pending) >= self.BLOCK:
                self.flush()
        elif topic == EVENT_TOPIC:
            try:
                self.events.append(orjson.loads(data))
            except ValueError as exc:
                raise _Malformed(f"{EVENT_TOPIC} message is not JSON ({exc})") from exc

    def flush(self) -> None:
        data, self.pending = self.pending, []
        get, shape = operator.itemgetter(*self.fields), (len(data), len(self.fields), self.n)
        try:
            rows = list(map(orjson.loads, data))
            k = np.fromiter(map(operator.itemgetter("k"), rows), np.int64, len(rows))
            t = np.array(list(map(operator.itemgetter("t"), rows)), np.float64)  # null -> NaN
            flat = itertools.chain.from_iterable(itertools.chain.from_iterable(map(get, rows)))
            try:  # fromiter is ~3x faster than np.array on nested lists, but refuses null
                values = np.fromiter(flat, np.float64, math.prod(shape)).reshape(shape)
                if next(flat, None) is not None:
                    raise ValueError("an array is longer than its schema says")
            except TypeError:
                values = np.array(list(map(get, rows)), np.float64).reshape(shape)
        except (ValueError, KeyError, TypeError) as exc:
            raise _Malformed(f"{CYCLE_TOPIC} message does not match its schema ({exc})") from exc
        self.blocks.append((k, t, values))


def _read_indexed(f, c: _Collector) -> None:
    reader = make_reader(f)
    summary = reader.get_summary()
    if summary is None:
        raise McapError("no summary section")
    for rec in [*summary.schemas.values(), *summary.channels.values(), *reader.iter_metadata()]:
        c.record(rec)
    for index in sorted(summary.chunk_indexes, key=lambda i: i.chunk_start_offset):
        f.seek(index.chunk_start_offset + 9)  # past opcode and length, as mcap's SeekingReader does
        c.record(Chunk.read(ReadDataStream(f)))
    counts = summary.statistics.channel_message_counts if summary.statistics else {}
    expected = sum(n for ch, n in counts.items() if c.topics.get(ch) == CYCLE_TOPIC)
    if counts and c.count != expected:
        raise McapError(f"read {c.count} cycles, the summary says {expected}")


def _read_stream(f, c: _Collector) -> None:
    # Record by record: a chunk is parsed whole before any of its messages is kept, so stopping at
    # the first error keeps every intact chunk and nothing from the torn one.
    try:
        for rec in StreamReader(f, emit_chunks=True).records:
            c.record(rec)
    except _TORN:
        pass


def read_log(path) -> LogData:
    """Read a run log; a file cut short is recovered from its intact chunks (complete=False)."""
    path = Path(path)
    what = f"cannot read log {path}"
    gc_was_enabled = gc.isenabled()
    gc.disable()  # millions of short-lived lists and floats would trigger useless full collections
    try:
        with open(path, "rb") as f:
            if f.read(len(_MAGIC)) != _MAGIC:
                raise LogError(f"{what}: {'not an MCAP file' if f.tell() else 'file is empty'}")
            size = f.seek(0, 2)
            f.seek(size - len(_MAGIC))
            complete = size >= 64 and f.read() == _MAGIC  # a finished file ends with the magic too
            if complete:
                try:
                    f.seek(0)
                    _read_indexed(f, c := _Collector())
                except _TORN:
                    complete = False
            if not complete:
                f.seek(0)
                _read_stream(f, c := _Collector())
            if c.fields is None:
                raise LogError(f"{what}: no {CYCLE_TOPIC} channel (not a hilctl log, or cut short early)")
            c.flush()
    except OSError as exc:
        raise LogError(f"{what}: {_reason(exc)}") from exc
    except _Malformed as exc:
        raise LogError(f"{what}: {exc}") from exc
    finally:
        if gc_was_enabled:
            gc.enable()
    k, t = (np.concatenate([b[i] for b in c.blocks]) for i in (0, 1))  # flush() made at least one
    fields = {f: np.concatenate([b[2][:, i] for b in c.blocks]) for i, f in enumerate(c.fields)}
    if np.any(np.diff(k) < 0):  # written in order, so only a hand-made file gets here
        order = np.argsort(k, kind="stable")
        k, t, fields = k[order], t[order], {f: a[order] for f, a in fields.items()}
    return LogData(path, c.metadata, k, t, fields, c.events, complete)
