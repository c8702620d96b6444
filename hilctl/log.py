"""Run log: one MCAP file per run, readable in Foxglove and by `read_log`.

Channels: `/hil/cycle` (protobuf `hilctl.Cycle`, one message per control cycle, see cycle_codec)
and `/hil/events` (JSON, JSON Schema `hilctl.Event`); the metadata record `hilctl` holds the
caller's strings. log_time = publish_time = start_ns + round(t * 1e9), start_ns being the wall
clock when the log was opened. What writes the file is hilctl.log_writer's, on a thread of this
process or in a process of its own.
"""

from __future__ import annotations

import errno
import fcntl
import os
import queue
import re
import select
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import orjson

from hilctl.cycle_codec import CYCLE_FIELDS, EXTRA_FIELDS, TRUTH_FIELDS
from hilctl.errors import LogError
from hilctl.log_format import EVENT_KINDS, FRAMES_TOPIC, message_record, os_reason
from hilctl.log_writer import BLOCK, CYCLE, END, EVENT, RECORD, SPEC, LogFile, LogSpec, can_frame, frame
from hilctl.safeio import create_exclusive

# fmt: off
MAX_QUEUED = 60_000  # ~1 min at 1 kHz of backlog (~60 MB); past this a real-time run drops and counts
# The writer thread's idle poll, which adds at most this to close(). A stepped simulation polls
# seldom, for big blocks (fewer hand-overs of the interpreter); a real-time run often, so that the
# writer's bursts stay short beside a loop with a deadline: the writer holds the interpreter for a whole
# burst, and the loop, woken by its replies, waits behind it. At 1 kHz on CAN FD (14 records a cycle),
# a 2 ms poll delayed that wake-up by p90 310-460 µs and 20-25 % of periods were missed; at 0.5 ms,
# p90 50-220 µs and 1-3 % (a busy 2-core machine; bench/README.md). A run on the wall clock writes
# from a process of its own instead (own_process), which shares no interpreter with the loop.
POLL_S, POLL_LOSSLESS_S = 0.0005, 0.02
# What the pipe to a writer process may hold before the run holds the rest itself (1 MiB is Linux's
# default ceiling for an unprivileged process; ≈ 0.4 s at 1 kHz on CAN FD).
PIPE_BYTES = 1 << 20
START_TIMEOUT_S = 60.0  # for the writer process to start: generous, for a slow machine's first imports
# A writer process that takes nothing for this long, where the run waits for it (its close), is stopped:
# the run's close must end (it runs with Ctrl-C held) and say why.
STALL_TIMEOUT_S = 60.0
WRITE_BYTES = 64 << 10  # the most one write to the pipe takes (a copy: see _send)
REPORT = re.compile(r"^\d+\t")  # the writer process's report of its failure: errno, a tab, the reason
# What the run holds beyond that (≈ 25 s at 1 kHz on CAN FD) before a cycle is dropped and counted.
MAX_BACKLOG_BYTES = 64 << 20
# fmt: on


class LogExists(LogError):
    """The log's name is taken (by another run, or by anything planted there): pick another."""


class RunLog:
    """Context manager. The control thread only hands items over: it never blocks on the disk."""

    def __init__(self, path: Path, n_joints: int, with_truth: bool, metadata: dict[str, str],
                 lossless: bool = False, extra_topics: tuple[str, ...] = (), extra_fields: tuple[str, ...] = (),
                 records: dict[str, dict[str, str]] | None = None, own_process: bool = False):
        """records: metadata records besides `hilctl` (CAN runs: `motors`, key `joints`, a JSON array).
        own_process: written by a process of its own (a run on the wall clock), not a thread of this one."""
        # lossless: wait for the writer instead of dropping when it falls far behind. Right for a
        # stepped simulation, which has no deadline and can outrun the disk; wrong on hardware.
        self.lossless = lossless
        self.path, self.n_joints = Path(path), int(n_joints)
        # extra_fields: of EXTRA_FIELDS, after the others (a replayed hardware log's residual).
        self.fields: tuple[str, ...] = CYCLE_FIELDS + (TRUTH_FIELDS if with_truth else ()) + tuple(extra_fields)
        self._shape = (len(self.fields), self.n_joints)
        if not set(extra_fields) <= set(EXTRA_FIELDS):
            raise ValueError(f"extra log fields must be of {EXTRA_FIELDS}, got {extra_fields}")
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in metadata.items()):
            raise TypeError("run log metadata must map str to str")
        self.extra_topics = tuple(extra_topics)
        self.failed: BaseException | None = None  # the writer's exception, once it has died
        self._closed, self._close_lock = False, threading.Lock()
        self.dropped = 0  # write_cycle/event calls not logged (writer failed, closed, or far behind)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # Never over an existing file, never through a planted link: two runs in one second pick one
            # name, and in a shared folder a link could point anywhere (see hilctl.safeio).
            try:
                stream = create_exclusive(self.path)  # the writer's to close
            except FileExistsError:
                raise LogExists(f"cannot write log {self.path}: something is already there") from None
            self.start_ns = time.time_ns()
            spec = LogSpec(self.fields, self.n_joints, dict(metadata), dict(records or {}), self.extra_topics,
                           self.start_ns)
            self._writer = (_WriterProcess if own_process else _WriterThread)(self, stream, spec)
            if self.failed is not None:  # a writer process that never started: before anything is enabled
                raise self.failed
        except OSError as exc:
            if "stream" in locals():
                stream.close()
            raise LogError(f"cannot write log {self.path}: {os_reason(exc)}") from exc

    def writer_thread(self) -> int | None:
        """Native id of the writer thread, if it is one of this process: a real-time loop gives it its
        priority, since a writer descheduled while it holds the interpreter's lock would hold up the loop too."""
        return self._writer.thread_id()

    @property
    def cycles_written(self) -> int:
        return self._writer.cycles_written()

    def write_cycle(self, k: int, t: float, values: np.ndarray) -> None:
        if self.failed is not None or self._closed or not self._writer.room_for_a_cycle():
            self.dropped += 1
            return
        rows = np.asarray(values, dtype=np.float64)
        if rows.shape != self._shape:
            raise ValueError(f"write_cycle expects shape {self._shape}, got {rows.shape}")
        self._writer.cycle(int(k), float(t), rows)  # the writer takes its copy: the caller reuses its buffer

    def event(self, t: float, kind: str, reason: str = "", detail: str = "") -> None:
        if kind not in EVENT_KINDS:
            raise ValueError(f"event kind must be one of {EVENT_KINDS}, got {kind!r}")
        if self.failed is not None or self._closed:
            self.dropped += 1
            return
        data = orjson.dumps({"t": float(t), "kind": kind, "reason": str(reason), "detail": str(detail)})
        self._writer.event(float(t), data)

    def record(self, topic: str, t: float, payload: dict) -> None:
        """A message on one of the extra JSON topics (/hil/timing, /can/frames, /monitor/joints); never blocks."""
        if topic not in self.extra_topics:
            raise ValueError(f"{topic} is not one of this log's topics {self.extra_topics}")
        if self.failed is not None or self._closed:
            self.dropped += 1
            return
        self._writer.record(topic, float(t), orjson.dumps(payload))

    def frame(self, t: float, direction: str, msg) -> None:
        """A python-can Message sent ("tx") or received ("rx") at t, on /can/frames; never blocks."""
        if FRAMES_TOPIC not in self.extra_topics:
            raise ValueError(f"{FRAMES_TOPIC} is not one of this log's topics {self.extra_topics}")
        if self.failed is not None or self._closed:
            self.dropped += 1
            return
        self._writer.frame(float(t), direction, msg)

    def write_cycles(self, k: np.ndarray, t: np.ndarray, values: np.ndarray) -> None:
        """Many cycles at once (N,), (N,), (N, fields, joints): for a writer without a deadline (a replay, a
        simulation's compiled stretches)."""
        values = np.array(values, dtype=np.float64, order="C")
        if values.shape[1:] != self._shape or len(k) != len(values) or len(t) != len(values):
            raise ValueError(f"write_cycles expects (N, {self._shape[0]}, {self._shape[1]}) values and N k, t")
        if self.failed is not None or self._closed:
            self.dropped += len(values)
            return
        self._writer.cycles(np.asarray(k, np.int64), np.asarray(t, np.float64), values)

    def close(self) -> None:
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
            self._writer.close()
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


class _WriterThread:
    """The file written by a thread of this process, from a queue the control thread puts items in."""

    def __init__(self, log: RunLog, stream, spec: LogSpec):
        self.log, self._queue = log, queue.SimpleQueue()  # put is C code and never blocks
        self._poll_s = POLL_LOSSLESS_S if log.lossless else POLL_S
        self._file = LogFile(stream, spec)  # its header written here: an error shows at the call
        self._thread = threading.Thread(target=self._run, name=f"RunLog({log.path.name})", daemon=True)
        self._thread.start()

    def thread_id(self) -> int | None:
        return self._thread.native_id

    def cycles_written(self) -> int:
        return self._file.written

    def room_for_a_cycle(self) -> bool:
        if self._queue.qsize() >= MAX_QUEUED and self.log.lossless:
            while self._queue.qsize() >= MAX_QUEUED // 2 and self.log.failed is None:
                time.sleep(self._poll_s)
        return self._queue.qsize() < MAX_QUEUED

    def cycle(self, k: int, t: float, rows: np.ndarray) -> None:
        self._queue.put((k, t, np.array(rows, order="C")))

    def cycles(self, k: np.ndarray, t: np.ndarray, values: np.ndarray) -> None:
        for at in range(0, len(values), BLOCK):
            if self.log.lossless:  # as room_for_a_cycle: a simulation's stretches wait for the disk
                while self._queue.qsize() >= max(1, MAX_QUEUED // BLOCK) and self.log.failed is None:
                    time.sleep(self._poll_s)
            self._queue.put((k[at:at + BLOCK], t[at:at + BLOCK], values[at:at + BLOCK]))

    def event(self, t: float, data: bytes) -> None:
        self._queue.put((None, t, data))

    def record(self, topic: str, t: float, data: bytes) -> None:
        self._queue.put((topic, t, data))

    def frame(self, t: float, direction: str, msg) -> None:
        self._queue.put((FRAMES_TOPIC, t, orjson.dumps(message_record(t, direction, msg))))

    def _get(self):
        while True:  # poll: a put that must wake a blocked get() costs the control thread ~8 µs more
            try:
                return self._queue.get_nowait()
            except queue.Empty:
                time.sleep(self._poll_s)

    def _run(self) -> None:
        try:
            t = self._file.write_items(self._get, self._queue.get_nowait)
        except Exception as exc:
            self._failed(exc)
            while self._get() is not None:  # drain up to close()'s sentinel
                pass
            return
        try:
            self._file.finish(self.log.dropped, t)
        except Exception as exc:
            self._failed(exc)

    def _failed(self, exc: Exception) -> None:
        """Reported by close(), never on the control thread."""
        self.log.failed = exc
        try:
            self._file.stream.close()
        except OSError:
            pass  # the buffered tail fails the same way; the first error is the one to report

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join()


class _WriterProcess:
    """The file written by `python -m hilctl.log_writer`: this process frames the items into a pipe,
    once a cycle, and never waits on it (what the pipe cannot take yet waits here, up to a bound)."""

    def __init__(self, log: RunLog, stream, spec: LogSpec):
        self.log = log
        self._topics = {topic: i for i, topic in enumerate(spec.extra_topics)}
        self._pending = bytearray(frame(SPEC, 0, 0.0, spec.to_json()))
        self._cycles = 0
        self._stderr = tempfile.TemporaryFile()
        read, self._pipe = os.pipe()
        # The child's own fds: numbers of 3 and up, whatever this process has open. A run started with
        # its stdin closed has the log's file as fd 0, which the child's stdin would replace.
        given = []
        try:
            given = [fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 3) for fd in (read, stream.fileno())]
            try:
                fcntl.fcntl(self._pipe, fcntl.F_SETPIPE_SZ, PIPE_BYTES)
            except OSError:
                pass  # a lower ceiling: the backlog here takes the rest
            os.set_blocking(self._pipe, False)
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "hilctl.log_writer", *map(str, given)],
                stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=self._stderr, pass_fds=given,
                start_new_session=True)  # a Ctrl-C at the terminal is the run's: it ends the log itself
        except BaseException:
            os.close(self._pipe)
            self._stderr.close()
            raise
        finally:
            for fd in (read, *given):
                os.close(fd)
            stream.close()  # the writer's copy is the one that writes
        self._send(wait=True)  # the spec whole: the writer reads it first
        if self.log.failed is None:
            self._wait_ready()

    def _wait_ready(self) -> None:
        """Until the writer has started and written the log's header. Its start (an interpreter, NumPy and
        the MCAP writer imported: ≈ 0.15 s of CPU) is over before the first cycle, which on a loaded machine
        or under a CPU quota it would otherwise delay."""
        with self.proc.stdout as ready:
            if not select.select([ready], [], [], START_TIMEOUT_S)[0]:
                self.proc.kill()
                self.proc.wait()
                self.log.failed = ChildProcessError(
                    errno.ETIMEDOUT, f"the log writer process did not start within {START_TIMEOUT_S:g} s")
            elif not ready.read(1):  # it ended first
                self._ended(expected=False)

    def thread_id(self) -> int | None:
        return None  # none of this process's: it shares no interpreter with the loop

    def cycles_written(self) -> int:
        return self._cycles  # handed to the writer; close() waits until they are written

    def room_for_a_cycle(self) -> bool:
        if len(self._pending) < MAX_BACKLOG_BYTES:
            return True
        if self.log.lossless:
            self._send(wait=True)
            return self.log.failed is None
        return False

    def cycle(self, k: int, t: float, rows: np.ndarray) -> None:
        self._pending += frame(CYCLE, k, t, rows.tobytes())
        self._cycles += 1
        self._send()  # once a cycle: what came since the last one goes with it

    def cycles(self, k: np.ndarray, t: np.ndarray, values: np.ndarray) -> None:
        for cycle in zip(k.tolist(), t.tolist(), values, strict=True):
            if self.room_for_a_cycle():
                self.cycle(*cycle)
            else:
                self.log.dropped += 1

    def event(self, t: float, data: bytes) -> None:
        self._pending += frame(EVENT, 0, t, data)

    def record(self, topic: str, t: float, data: bytes) -> None:
        self._pending += frame(RECORD, 0, t, data, self._topics[topic])

    def frame(self, t: float, direction: str, msg) -> None:
        self._pending += can_frame(t, direction, msg)

    def _send(self, wait: bool = False) -> None:
        """What is pending into the pipe: as much as it takes now, or (wait) all of it, unless the writer
        takes nothing for STALL_TIMEOUT_S."""
        try:
            while self._pending:
                if wait and not select.select([], [self._pipe], [], STALL_TIMEOUT_S)[1]:
                    self._stalled()
                    return
                try:
                    # A copy of a slice: the write lets go of the interpreter, and a bytearray that a
                    # write holds cannot grow meanwhile.
                    sent = os.write(self._pipe, self._pending[:WRITE_BYTES])
                except BlockingIOError:
                    sent = 0  # the pipe is full: the rest goes with a later cycle, or when it has room
                del self._pending[:sent]
                if not wait:
                    break
        except BrokenPipeError:
            self._pending.clear()
            self._ended(expected=False)

    def _stalled(self) -> None:
        self.proc.kill()
        self.proc.wait()
        self._pending.clear()
        self.log.failed = ChildProcessError(
            errno.ETIMEDOUT, f"the log writer process took nothing for {STALL_TIMEOUT_S:g} s and was stopped")

    def _ended(self, expected: bool, timeout: float | None = None) -> None:
        """The writer has exited (or will, within timeout): unless it finished the log (expected, status
        0), the reason it gave is the run's log error."""
        try:
            code = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self._stalled()
            return
        if code == 0 and expected:
            return
        self._stderr.seek(0)
        lines = self._stderr.read().decode(errors="replace").strip().splitlines()
        own = [line for line in lines if REPORT.match(line)]  # its report, among any warnings printed
        if own:
            number, _, reason = own[-1].partition("\t")
            if int(number):
                self.log.failed = OSError(int(number), reason)
                return
        else:
            reason = lines[-1] if lines else ""  # the end of a traceback, if anything
        if code == 0:
            why = "it ended before the run did"
        else:
            why = reason or (f"exit status {code}" if code > 0 else f"killed by signal {-code}")
        self.log.failed = ChildProcessError(errno.ECHILD, f"the log writer process failed ({why})")

    def close(self) -> None:
        if self.log.failed is None:
            self._pending += frame(END, self.log.dropped, 0.0, b"")
            self._send(wait=True)
        os.close(self._pipe)
        if self.log.failed is None:
            self._ended(expected=True, timeout=STALL_TIMEOUT_S)
        self._stderr.close()
