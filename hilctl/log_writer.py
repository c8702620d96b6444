"""What writes a run's log file: the MCAP layout of a run (LogFile) and the loop that feeds it, on a
thread of the run's own process or in a process of its own (`python -m hilctl.log_writer`).

A run on the wall clock writes from a process of its own: a thread would share the interpreter with
the control loop, and at 1 kHz the writer's bursts (encoding, compressing, 14 messages a cycle on CAN
FD) delayed the loop's wake-ups into missed deadlines. The run's process then only frames its items
into a pipe, once a cycle; this process groups, encodes and writes them. It ends when the pipe does:
after the run's END frame it finishes the file; on an end without one (the run was killed) it writes
out the chunk being filled and leaves the summary off, as the log of a killed run is.

Items, as both writers take them: (k: int, t, rows) a cycle; (k array, t array, values) a block of
cycles; (topic: str, t, JSON bytes) a message on an extra topic; (None, t, JSON bytes) an event.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import struct
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import BinaryIO

import numpy as np
import orjson

from hilctl import __version__
from hilctl.cycle_codec import MESSAGE_NAME, CycleLayout, file_descriptor_set
from hilctl.log_format import (
    CYCLE_TOPIC,
    EVENT_SCHEMA,
    EVENT_TOPIC,
    EXTRA_CHANNELS,
    FRAMES_TOPIC,
    METADATA_CRC,
    METADATA_NAME,
    frame_record,
    log_time,
    metadata_crc,
    os_reason,
)
from hilctl.mcap_writer import BlockWriter

# fmt: off
CHUNK_SIZE = 256 * 1024  # small chunks bound what a killed run loses: the chunk being filled
BLOCK = 1024  # most cycles encoded in one block
# Fewer cycles than this go message by message: an array block's set-up (≈ 0.15 ms) is more than ten
# cycles encoded one at a time, and a real-time writer at 1 kHz takes a cycle or two per wake-up.
SMALL_BLOCK = 16
# The writer process reads the pipe this often: its wake-ups cost the run nothing but CPU time, and a
# few cycles a read go in fewer, larger writes.
PROCESS_POLL_S = 0.005
NICENESS = 19
# A pipe frame: kind, extra topic's index, payload length, k (END: the run's dropped count), t.
FRAME = struct.Struct("<BBIqd")
SPEC, CYCLE, RECORD, EVENT, END, CAN_FRAME = range(6)
# A CAN_FRAME's payload: arbitration ID, flags (CAN_FLAGS' bits), DLC, the receive timestamp; the data.
# The run's process packs the frame as it is; this one makes its JSON record (12,000 a second at 1 kHz).
CAN_HEAD = struct.Struct("<IBBd")
CAN_RX, CAN_EXTENDED, CAN_FD, CAN_BRS = 1, 2, 4, 8
# fmt: on


@dataclass(frozen=True)
class LogSpec:
    """What a run's log is, before its first cycle: enough for a writer in another process to start it."""

    fields: tuple[str, ...]
    n_joints: int
    metadata: dict[str, str]
    records: dict[str, dict[str, str]]  # metadata records besides `hilctl`
    extra_topics: tuple[str, ...]
    start_ns: int

    def to_json(self) -> bytes:
        return json.dumps(asdict(self)).encode()

    @classmethod
    def from_json(cls, data: bytes) -> LogSpec:
        spec = json.loads(data)
        return cls(**{**spec, "fields": tuple(spec["fields"]), "extra_topics": tuple(spec["extra_topics"])})


class LogFile:
    """One run's MCAP file over `stream` (closed by finish or cut): its header at construction, then items."""

    def __init__(self, stream: BinaryIO, spec: LogSpec):
        self.stream, self.start_ns = stream, spec.start_ns
        self.written = self._events = 0
        w = self._writer = BlockWriter(stream, chunk_size=CHUNK_SIZE)
        # The file object buffers this, so a full disk usually shows up later, with the first chunks.
        w.start(profile="", library=f"hilctl/{__version__}")
        self._layout = CycleLayout(spec.fields, spec.n_joints)
        schema = w.register_schema(MESSAGE_NAME, "protobuf", file_descriptor_set())
        # The channel says which fields this run has, so a reader knows the layout before a message.
        layout = {"fields": ",".join(spec.fields), "joints": str(spec.n_joints)}
        self._cycle_ch = w.register_channel(CYCLE_TOPIC, "protobuf", schema, layout)
        schema = w.register_schema("hilctl.Event", "jsonschema", EVENT_SCHEMA)
        self._event_ch = w.register_channel(EVENT_TOPIC, "json", schema)
        self._extra = {}  # topic -> [channel id, sequence]: timing and raw frames of CAN runs
        for topic in spec.extra_topics:
            name, data = EXTRA_CHANNELS[topic]
            self._extra[topic] = [w.register_channel(topic, "json", w.register_schema(name, "jsonschema", data)), 0]
        w.add_metadata(METADATA_NAME, {**spec.metadata, METADATA_CRC: metadata_crc(spec.metadata)})
        for name, record in spec.records.items():
            w.add_metadata(name, record)
        try:
            stream.flush()  # what the log is, on disk before the first cycle
        except OSError:
            pass  # a full disk: the writes that follow meet the same error and report it

    def write_items(self, get: Callable[[], tuple | None], get_nowait: Callable[[], tuple | None]) -> float:
        """Items from get() (blocking) until it gives None; what is queued in a row (get_nowait, which
        raises queue.Empty) goes in one call. Returns the last item's t."""
        t = 0.0
        cycles: list = []  # consecutive cycles, written as one block
        records: list = []  # consecutive messages of one extra topic, `topic`'s
        topic = None

        def flush() -> None:
            nonlocal cycles, records
            if cycles:
                self._write_cycles(cycles)
                cycles = []
            if records:
                self._write_records(topic, records)
                records = []

        while (item := get()) is not None:
            while item is not None:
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
                        self.add_event(t, payload)
                if len(cycles) >= BLOCK or len(records) >= BLOCK:
                    break
                try:
                    item = get_nowait()
                except queue.Empty:
                    break
            flush()
            if item is None:
                break
        return t

    def add_event(self, t: float, data: bytes) -> None:
        self._events += 1
        ns = log_time(self.start_ns, t)
        self._writer.add_message(self._event_ch, ns, data, ns, self._events)

    def finish(self, dropped: int, t: float) -> None:
        """The summary and the file's end; first, if anything was dropped, an event that says so."""
        if dropped:  # said in the log itself, where the analysis will look
            detail = f"{dropped} cycles/events dropped: the log writer could not keep up"
            self.add_event(t, orjson.dumps({"t": t, "kind": "info", "reason": "dropped", "detail": detail}))
        self._writer.finish()
        self.stream.close()

    def cut(self) -> None:
        """The file as a killed run leaves it, less the loss: the chunk being filled written, no summary."""
        self._writer.close_chunk()
        self.stream.close()

    def _write_cycles(self, cycles: list) -> None:
        """Consecutive cycles as one block: encoding and records in a few array operations; a few of them
        one by one (the same bytes: CycleLayout.encode_one)."""
        if len(cycles) < SMALL_BLOCK:
            start, encode = self.start_ns, self._layout.encode_one
            self._writer.add_messages(self._cycle_ch, [log_time(start, t) for _, t, _ in cycles],
                                      [encode(k, t, values) for k, t, values in cycles],
                                      [k & 0xFFFFFFFF for k, _, _ in cycles])
            self.written += len(cycles)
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
        self.written += len(k)

    def _write_records(self, topic: str, records: list) -> None:
        """Consecutive messages of one extra topic: (t, JSON bytes) each."""
        channel, start = self._extra[topic], self.start_ns
        first = channel[1] + 1
        channel[1] += len(records)
        self._writer.add_messages(channel[0], [log_time(start, t) for t, _ in records], [data for _, data in records],
                                  [s & 0xFFFFFFFF for s in range(first, first + len(records))])


def frame(kind: int, k: int, t: float, payload: bytes, topic: int = 0) -> bytes:
    """One item as the run's process puts it in the writer process's pipe."""
    return FRAME.pack(kind, topic, len(payload), k, t) + payload


def can_frame(t: float, direction: str, msg) -> bytes:
    """A python-can Message sent or received at t, for /can/frames, as a pipe frame."""
    flags = (CAN_RX if direction == "rx" else 0) | (CAN_EXTENDED if msg.is_extended_id else 0) \
        | (CAN_FD if msg.is_fd else 0) | (CAN_BRS if msg.bitrate_switch else 0)
    head = CAN_HEAD.pack(msg.arbitration_id, flags, msg.dlc, msg.timestamp or 0.0)
    return frame(CAN_FRAME, 0, t, head + msg.data)


def can_record(t: float, payload: bytes) -> bytes:
    """A CAN_FRAME's /can/frames message."""
    arbitration_id, flags, dlc, rx_timestamp = CAN_HEAD.unpack_from(payload)
    return orjson.dumps(frame_record(t, "rx" if flags & CAN_RX else "tx", arbitration_id, bool(flags & CAN_EXTENDED),
                                     dlc, payload[CAN_HEAD.size:], bool(flags & CAN_FD), bool(flags & CAN_BRS),
                                     rx_timestamp))


class RunEnded(Exception):
    """The pipe ended without the run's END frame: the run's process is gone."""


class PipeItems:
    """The writer process's side of the pipe: frames back into items, the spec first."""

    def __init__(self, fd: int):
        self.fd, self._buffer, self._items = fd, bytearray(), deque()
        self.dropped: int | None = None  # the run's count, from its END frame
        self.spec = None
        while self.spec is None:
            self._read()

    def get(self) -> tuple | None:
        while not self._items:
            if self.dropped is not None:
                return None
            time.sleep(PROCESS_POLL_S)
            self._read()
        return self._items.popleft()

    def get_nowait(self) -> tuple | None:
        if not self._items:
            if self.dropped is not None:
                return None
            raise queue.Empty
        return self._items.popleft()

    def _read(self) -> None:
        data = os.read(self.fd, 1 << 20)  # blocks until the run writes, or ends
        if not data:
            raise RunEnded
        buffer = self._buffer
        buffer += data
        at, size, unpack = 0, FRAME.size, FRAME.unpack_from
        while len(buffer) - at >= size:
            kind, topic, length, k, t = unpack(buffer, at)
            if len(buffer) - at - size < length:
                break
            payload = bytes(buffer[at + size:at + size + length])
            at += size + length
            if kind == CYCLE:
                self._items.append((k, t, np.frombuffer(payload, np.float64).reshape(self._shape)))
            elif kind == RECORD:
                self._items.append((self.spec.extra_topics[topic], t, payload))
            elif kind == CAN_FRAME:
                self._items.append((FRAMES_TOPIC, t, can_record(t, payload)))
            elif kind == EVENT:
                self._items.append((None, t, payload))
            elif kind == END:
                self.dropped = k
            elif kind == SPEC:
                self.spec = LogSpec.from_json(payload)
                self._shape = (len(self.spec.fields), self.spec.n_joints)
        del buffer[:at]


def main(argv: list[str]) -> int:
    """`python -m hilctl.log_writer PIPE_FD FILE_FD`: the run's log from its pipe into its file. Its
    stderr is the run's to read: one line, the reason, if the log could not be written."""
    # The run ends this process by closing the pipe, after its own stop sequence and its last events: a
    # Ctrl-C, a terminal's hang-up or a service manager's SIGTERM to the whole group must not end it first.
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    # The CPU is the loop's and the arm's first: with a core or less to share, a writer at their priority
    # took slices they were waiting for. It has a backlog to catch up in, and the run's end to finish in.
    try:  # an ordinary process's policy first: one started under SCHED_FIFO (chrt) would ignore its niceness
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass
    os.nice(NICENESS)
    pipe_fd, file_fd = int(argv[0]), int(argv[1])
    stream = os.fdopen(file_fd, "wb")
    log = None
    try:
        items = PipeItems(pipe_fd)
        log = LogFile(stream, items.spec)
        os.write(sys.stdout.fileno(), b"r")  # ready: the run may start its cycles
        t = log.write_items(items.get, items.get_nowait)
        log.finish(items.dropped or 0, t)
        return 0
    except RunEnded:
        if log is not None:
            log.cut()
        return 0
    except Exception as exc:  # the run reports it, in its own words (RunLog.failed, RunLog.close)
        errno = exc.errno if isinstance(exc, OSError) and exc.errno else 0
        print(f"{errno}\t{os_reason(exc)}", file=sys.stderr, flush=True)
        return 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
