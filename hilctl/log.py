"""Run log: one MCAP file per run, readable in Foxglove and by `read_log`.

Channels: `/hil/cycle` (protobuf `hilctl.Cycle`, one message per control cycle, see cycle_codec)
and `/hil/events` (JSON, JSON Schema `hilctl.Event`); the metadata record `hilctl` holds the
caller's strings. log_time = publish_time = start_ns + round(t * 1e9), start_ns being the wall
clock when the log was opened.
"""

from __future__ import annotations

import queue
import threading
import time
from pathlib import Path

import numpy as np
import orjson

from hilctl import __version__
from hilctl.cycle_codec import (
    CYCLE_FIELDS,
    EXTRA_FIELDS,
    MESSAGE_NAME,
    TRUTH_FIELDS,
    CycleLayout,
    file_descriptor_set,
)
from hilctl.errors import LogError
from hilctl.log_format import (
    CYCLE_TOPIC,
    EVENT_KINDS,
    EVENT_SCHEMA,
    EVENT_TOPIC,
    EXTRA_CHANNELS,
    METADATA_CRC,
    METADATA_NAME,
    log_time,
    metadata_crc,
    os_reason,
)
from hilctl.mcap_writer import BlockWriter
from hilctl.safeio import create_exclusive

# fmt: off
CHUNK_SIZE = 256 * 1024  # small chunks bound what a killed run loses: the chunk being filled
MAX_QUEUED = 60_000  # ~1 min at 1 kHz of backlog (~60 MB); past this a real-time run drops and counts
# The writer thread's idle poll, which adds at most this to close(). A stepped simulation polls
# seldom, for big blocks (fewer hand-overs of the interpreter); a real-time run often, so that the
# writer's bursts stay short beside a loop with a deadline: the writer holds the interpreter for a whole
# burst, and the loop, woken by its replies, waits behind it. At 1 kHz on CAN FD (14 records a cycle),
# a 2 ms poll delayed that wake-up by p90 310-460 µs and 20-25 % of periods were missed; at 0.5 ms,
# p90 50-220 µs and 1-3 % (a busy 2-core machine; bench/README.md).
POLL_S, POLL_LOSSLESS_S = 0.0005, 0.02
BLOCK = 1024  # most cycles encoded in one block
# Fewer cycles than this go message by message: an array block's set-up (≈ 0.15 ms) is more than ten
# cycles encoded one at a time, and a real-time writer at 1 kHz takes a cycle or two per wake-up.
SMALL_BLOCK = 16


class LogExists(LogError):
    """The log's name is taken (by another run, or by anything planted there): pick another."""


class RunLog:
    """Context manager. Writes from a background thread so the control thread never blocks."""

    def __init__(self, path: Path, n_joints: int, with_truth: bool, metadata: dict[str, str],
                 lossless: bool = False, extra_topics: tuple[str, ...] = (), extra_fields: tuple[str, ...] = (),
                 records: dict[str, dict[str, str]] | None = None):
        """records: metadata records besides `hilctl` (CAN runs: `motors`, key `joints`, a JSON array)."""
        # lossless: wait for the writer instead of dropping when it falls far behind. Right for a
        # stepped simulation, which has no deadline and can outrun the disk; wrong on hardware.
        self.lossless = lossless
        self._poll_s = POLL_LOSSLESS_S if lossless else POLL_S
        self.path, self.n_joints = Path(path), int(n_joints)
        # extra_fields: of EXTRA_FIELDS, after the others (a replayed hardware log's residual).
        self.fields: tuple[str, ...] = CYCLE_FIELDS + (TRUTH_FIELDS if with_truth else ()) + tuple(extra_fields)
        self._shape = (len(self.fields), self.n_joints)
        if not set(extra_fields) <= set(EXTRA_FIELDS):
            raise ValueError(f"extra log fields must be of {EXTRA_FIELDS}, got {extra_fields}")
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
            for name, record in (records or {}).items():
                w.add_metadata(name, record)
            try:
                self._file.flush()  # what the log is, on disk before the first cycle
            except OSError:
                pass  # a full disk: the writer thread meets the same error and reports it (close())
        except OSError as exc:
            if hasattr(self, "_file"):
                self._file.close()
            raise LogError(f"cannot write log {self.path}: {os_reason(exc)}") from exc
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
        """A message on one of the extra JSON topics (/hil/timing, /can/frames, /monitor/joints); never blocks."""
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

    def write_cycles(self, k: np.ndarray, t: np.ndarray, values: np.ndarray) -> None:
        """Many cycles at once (N,), (N,), (N, fields, joints): for a writer without a deadline (a replay)."""
        values = np.array(values, dtype=np.float64, order="C")
        if values.shape[1:] != self._shape or len(k) != len(values) or len(t) != len(values):
            raise ValueError(f"write_cycles expects (N, {self._shape[0]}, {self._shape[1]}) values and N k, t")
        if self.failed is not None or self._closed:
            self.dropped += len(values)
            return
        for at in range(0, len(values), BLOCK):
            self._queue.put((np.asarray(k[at:at + BLOCK], np.int64), np.asarray(t[at:at + BLOCK], np.float64),
                             values[at:at + BLOCK]))

    def _write_cycles(self, cycles: list) -> None:
        """Consecutive cycles as one block: encoding and records in a few array operations; a few of them
        one by one (the same bytes: CycleLayout.encode_one)."""
        if len(cycles) < SMALL_BLOCK:
            start, encode = self.start_ns, self._layout.encode_one
            self._writer.add_messages(self._cycle_ch, [log_time(start, t) for _, t, _ in cycles],
                                      [encode(k, t, values) for k, t, values in cycles],
                                      [k & 0xFFFFFFFF for k, _, _ in cycles])
            self._written += len(cycles)
            return
        k = np.fromiter((c[0] for c in cycles), np.int64, len(cycles))
        t = np.fromiter((c[1] for c in cycles), np.float64, len(cycles))
        self._write_block(k, t, np.stack([c[2] for c in cycles]))

    def _write_block(self, k: np.ndarray, t: np.ndarray, values: np.ndarray) -> None:
        finite = np.isfinite(t)
        ns = np.full(len(k), self.start_ns, np.int64)
        ns[finite] += np.rint(t[finite] * 1e9).astype(np.int64)
        payloads = self._layout.encode_block(k, t, values)
        self._writer.add_block(self._cycle_ch, ns.astype(np.uint64), payloads, (k & 0xFFFFFFFF).astype(np.uint32))
        self._written += len(k)

    def _write_records(self, topic: str, records: list) -> None:
        """Consecutive messages of one extra topic: (t, payload) each."""
        channel, start = self._extra[topic], self.start_ns
        first = channel[1] + 1
        channel[1] += len(records)
        times = [log_time(start, t) for t, _ in records]
        self._writer.add_messages(channel[0], times, [orjson.dumps(payload) for _, payload in records],
                                  [s & 0xFFFFFFFF for s in range(first, first + len(records))])

    def _run(self) -> None:
        w, t = self._writer, 0.0
        cycles: list = []  # consecutive cycles, written as one block
        records: list = []  # consecutive messages of one extra topic, `topic`'s
        topic = None
        item = ()

        def flush() -> None:
            nonlocal cycles, records
            if cycles:
                self._write_cycles(cycles)
                cycles = []
            if records:
                self._write_records(topic, records)
                records = []

        try:
            while (item := self._get()) is not None:
                while item is not None:  # take what is queued; what comes in a row goes in one call
                    k, t, payload = item
                    if type(k) is int:
                        if records:
                            flush()
                        cycles.append(item)
                    elif type(k) is str:
                        if cycles or (records and k != topic):
                            flush()
                        topic = k
                        records.append((t, payload))
                    else:
                        flush()
                        if isinstance(k, np.ndarray):
                            self._write_block(k, t, payload)
                            t = float(t[-1]) if len(t) else 0.0
                        else:  # None: an event
                            self._add_event(log_time(self.start_ns, t), payload)
                    if len(cycles) >= BLOCK or len(records) >= BLOCK:
                        break
                    try:
                        item = self._queue.get_nowait()
                    except queue.Empty:
                        break
                flush()
                if item is None:
                    break
            if self.dropped:  # say so in the log itself, where the analysis will look
                detail = f"{self.dropped} cycles/events dropped: the log writer could not keep up"
                payload = {"t": t, "kind": "info", "reason": "dropped", "detail": detail}
                self._add_event(log_time(self.start_ns, t), payload)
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
            raise LogError(f"cannot write log {self.path}: {os_reason(self.failed)}") from self.failed

    def __enter__(self) -> RunLog:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            self.close()
        except LogError as log_exc:
            if exc is None or not hasattr(exc, "add_note"):  # add_note: Python 3.11+
                raise
            exc.add_note(str(log_exc))  # don't mask the error that ended the run
