"""The run log contract: what RunLog writes is checked with mcap's own reader and a generic protobuf
decoder built from the file's own schema, not only with read_log; a torn file is recovered to exactly
its intact chunks, counted from the chunk index."""

import errno
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import can
import numpy as np
import pytest
from conftest import wait_until
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from mcap.writer import Writer

import hilctl.log
import hilctl.log_writer
from hilctl.cycle_codec import CYCLE_FIELDS, TRUTH_FIELDS
from hilctl.errors import LogError
from hilctl.log import RunLog
from hilctl.log_format import FRAMES_TOPIC, TIMING_TOPIC, metadata_crc
from hilctl.log_reader import read_log
from hilctl.safeio import create_exclusive


@pytest.fixture(autouse=True)
def devices_as_logs(monkeypatch):
    """Some tests here log to /dev/full (a full disk) and /dev/null: RunLog creates only new files
    (exclusively, never through a link), so these two devices are opened as they are."""
    def create(path):
        return open(path, "wb") if str(path) in ("/dev/full", os.devnull) else create_exclusive(path)

    monkeypatch.setattr(hilctl.log, "create_exclusive", create)

N_JOINTS = 6
DT = 1e-3
META = {"profile": "plant:\n  kind: sim\n", "version": "0.1.0", "seed": "7"}


def write_run(path: Path, n: int, truth: bool, seed: int = 0, own_process: bool = False):
    """Log n cycles of random values through one reused buffer; return (log, expected values)."""
    rng = np.random.default_rng(seed)
    log = RunLog(path, N_JOINTS, truth, META, own_process=own_process)
    buf = np.empty((len(log.fields), N_JOINTS))
    expected = np.empty((n, *buf.shape))
    log.event(0.0, "start", "run started", f"{n} cycles")
    for k in range(n):
        buf[:] = rng.standard_normal(buf.shape)
        expected[k] = buf
        log.write_cycle(k, k * DT, buf)
        buf[:] = np.nan  # the caller reuses its buffer at once; the log must hold its own copy
    log.event(n * DT, "stop", "completed", f"{n} cycles")
    log.close()
    return log, expected


def protobuf_class(schema):
    """A message class from the schema stored in the file: the way Foxglove or any reader decodes it."""
    pool = descriptor_pool.DescriptorPool()
    for proto in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
        pool.Add(proto)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


def mcap_messages(path: Path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages = [(ch.topic, schema, msg) for schema, ch, msg in reader.iter_messages(log_time_order=False)]
        metadata = list(reader.iter_metadata())
    return summary, messages, metadata


WRITERS = pytest.mark.parametrize("own_process", [False, True], ids=["thread", "process"])


@WRITERS
@pytest.mark.parametrize("truth", [False, True])
def test_round_trip_through_mcap_reader(tmp_path, truth, own_process):
    n = 1500  # several 256 KiB chunks
    path = tmp_path / "sub" / "run.mcap"  # parent dirs are created
    log, expected = write_run(path, n, truth, own_process=own_process)
    fields = CYCLE_FIELDS + (TRUTH_FIELDS if truth else ())
    assert log.fields == fields and log.cycles_written == n and log.dropped == 0 and log.failed is None

    summary, messages, metadata = mcap_messages(path)
    cycles = [(s, m) for topic, s, m in messages if topic == "/hil/cycle"]
    events = [(s, m) for topic, s, m in messages if topic == "/hil/events"]
    assert len(cycles) == n and len(events) == 2
    assert summary.statistics.message_count == n + 2 and len(summary.chunk_indexes) > 1
    assert all(c.compression == "zstd" for c in summary.chunk_indexes)

    schema = cycles[0][0]
    assert schema.name == "hilctl.Cycle" and schema.encoding == "protobuf"
    Cycle = protobuf_class(schema)
    descriptor = Cycle.DESCRIPTOR
    assert [f.name for f in descriptor.fields] == ["k", "t", *CYCLE_FIELDS, *TRUTH_FIELDS, "d_residual"]
    assert all(descriptor.fields_by_name[f].is_repeated for f in fields)
    event_doc = json.loads(events[0][0].data)
    assert events[0][0].name == "hilctl.Event" and set(event_doc["required"]) == {"t", "kind", "reason", "detail"}
    encodings = {ch.topic: ch.message_encoding for ch in summary.channels.values()}
    assert encodings == {"/hil/cycle": "protobuf", "/hil/events": "json"}

    for k, (_, msg) in enumerate(cycles):
        body = Cycle.FromString(msg.data)
        assert body.k == k and body.t == k * DT
        assert msg.log_time == msg.publish_time == log.start_ns + round(k * DT * 1e9)
        got = np.array([list(getattr(body, f)) for f in fields])
        np.testing.assert_array_equal(got, expected[k])  # exact: doubles are stored as they are
        assert all(len(getattr(body, f)) == 0 for f in TRUTH_FIELDS if f not in fields)

    assert [json.loads(m.data) for _, m in events] == [
        {"t": 0.0, "kind": "start", "reason": "run started", "detail": f"{n} cycles"},
        {"t": n * DT, "kind": "stop", "reason": "completed", "detail": f"{n} cycles"},
    ]
    assert [m.name for m in metadata] == ["hilctl"]
    assert metadata[0].metadata.pop("metadata_crc32") == metadata_crc(META)  # a flipped bit is found
    assert metadata[0].metadata == META

    data = read_log(path)
    assert data.complete and data.has_truth() is truth and data.metadata == META
    assert data.k.dtype == np.int64 and data.t.dtype == np.float64
    np.testing.assert_array_equal(data.k, np.arange(n))
    np.testing.assert_array_equal(data.t, np.arange(n) * DT)
    assert list(data.fields) == list(fields)
    for i, f in enumerate(fields):
        assert data.fields[f].shape == (n, N_JOINTS) and data.fields[f].dtype == np.float64
        np.testing.assert_array_equal(data.fields[f], expected[:, i])
    assert [e["kind"] for e in data.events] == ["start", "stop"]


@pytest.mark.parametrize("small_block", [0, 10**9])  # every group as an array block; every cycle on its own
def test_cycles_are_the_same_messages_however_the_writer_groups_them(tmp_path, monkeypatch, small_block):
    """A real-time writer takes a cycle or two per wake-up and writes them message by message; a replay's
    thousands go as array blocks. The messages (times, sequence numbers, bytes) are the same."""
    def messages(path, log):  # times from the run's start: two runs start at two times
        return sorted((m.log_time - log.start_ns, m.publish_time - log.start_ns, m.sequence, m.data)
                      for _, _, m in mcap_messages(path)[1])

    reference = tmp_path / "reference.mcap"
    reference_log, _ = write_run(reference, 300, truth=True)
    monkeypatch.setattr(hilctl.log_writer, "SMALL_BLOCK", small_block)
    path = tmp_path / "grouped.mcap"
    log, _ = write_run(path, 300, truth=True)
    assert messages(path, log) == messages(reference, reference_log)


def test_non_finite_values_round_trip_exactly(tmp_path):
    path = tmp_path / "nan.mcap"
    with RunLog(path, N_JOINTS, False, {}) as log:
        row = np.zeros((len(log.fields), N_JOINTS))
        row[0, 1], row[2, 3], row[4, 0] = np.nan, np.inf, -0.0
        log.write_cycle(0, 0.0, row)
    _, messages, _ = mcap_messages(path)
    body = protobuf_class(messages[0][1]).FromString(messages[0][2].data)
    assert np.isnan(body.q_des[1]) and body.qdd_des[3] == np.inf
    data = read_log(path)
    assert np.isnan(data.fields["q_des"][0, 1]) and data.fields["qdd_des"][0, 3] == np.inf
    assert np.signbit(data.fields["q_hat"][0, 0]) and np.count_nonzero(np.isnan(data.fields["q_des"])) == 1


def test_a_message_in_another_valid_encoding_is_decoded_generically(tmp_path):
    """read_log's fast path assumes hilctl's fixed layout; a valid protobuf message in any other
    layout (here: built by the protobuf library, k = 0 omitted as proto3 does) still reads right."""
    path = tmp_path / "run.mcap"
    log, expected = write_run(path, 3, False)
    _, messages, _ = mcap_messages(path)
    schema = next(s for topic, s, _ in messages if topic == "/hil/cycle")
    Cycle = protobuf_class(schema)
    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema(schema.name, "protobuf", schema.data)
        cid = w.register_channel("/hil/cycle", "protobuf", sid, {"fields": ",".join(log.fields), "joints": "6"})
        for k in range(3):
            msg = Cycle(k=k, t=k * DT, **{name: expected[k, i] for i, name in enumerate(log.fields)})
            w.add_message(cid, k, msg.SerializeToString(), k)
        w.finish()
    data = read_log(other)
    assert data.k.tolist() == [0, 1, 2]
    for i, name in enumerate(log.fields):
        np.testing.assert_array_equal(data.fields[name], expected[:, i])


def test_empty_run_reads_as_zero_cycles(tmp_path):
    path = tmp_path / "empty_run.mcap"
    RunLog(path, N_JOINTS, True, {"seed": "1"}).close()
    data = read_log(path)
    assert data.complete and data.metadata == {"seed": "1"} and data.k.shape == (0,)
    assert data.fields["q_true"].shape == (0, N_JOINTS) and data.has_truth()


def test_truncated_file_recovers_intact_chunks(tmp_path):
    n = 3000
    path = tmp_path / "run.mcap"
    write_run(path, n, True)
    raw = path.read_bytes()
    cut = int(len(raw) * 0.6)
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(raw[:cut])

    # Independently: the cycles in chunks that lie wholly before the cut, from the intact file's index.
    summary, messages, _ = mcap_messages(path)
    intact = [c for c in summary.chunk_indexes if c.chunk_start_offset + c.chunk_length <= cut]
    assert 0 < len(intact) < len(summary.chunk_indexes)
    last_time = max(c.message_end_time for c in intact)
    expected = sum(1 for topic, _, m in messages if topic == "/hil/cycle" and m.log_time <= last_time)
    assert 0 < expected < n

    data = read_log(torn)
    assert not data.complete
    assert len(data.k) == expected
    np.testing.assert_array_equal(data.k, np.arange(expected))
    assert data.metadata == META and data.has_truth()
    assert [e["kind"] for e in data.events] == ["start"]
    full = read_log(path)
    for f, values in data.fields.items():
        np.testing.assert_array_equal(values, full.fields[f][:expected])


def test_file_cut_inside_its_summary_is_still_read(tmp_path):
    path = tmp_path / "run.mcap"
    write_run(path, 300, False)
    raw = path.read_bytes()
    path.write_bytes(raw[:-40])  # footer and trailing magic gone; every chunk intact
    data = read_log(path)
    assert not data.complete and len(data.k) == 300 and [e["kind"] for e in data.events] == ["start", "stop"]


def test_unreadable_files_raise_log_error_naming_the_path(tmp_path):
    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start()
        ch = w.register_channel("/camera", "json", w.register_schema("x", "jsonschema", b"{}"))
        w.add_message(ch, 1, b"{}", 1)
        w.finish()
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    text = tmp_path / "notes.mcap"
    text.write_text("not an mcap file at all\n")
    cases = {tmp_path / "missing.mcap": "No such file", empty: "empty", text: "not an MCAP", other: "/hil/cycle"}
    for path, why in cases.items():
        with pytest.raises(LogError) as info:
            read_log(path)
        message = str(info.value)
        assert str(path) in message and why in message and "\n" not in message


def test_log_that_cannot_be_opened_raises_log_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(LogError, match="cannot write log .*file/run.mcap"):
        RunLog(blocker / "run.mcap", N_JOINTS, False, {})


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
@WRITERS
def test_disk_full_never_raises_on_the_control_thread(own_process):
    log = RunLog(Path("/dev/full"), N_JOINTS, True, META, own_process=own_process)
    row = np.ones((len(log.fields), N_JOINTS))
    for k in range(2000):  # several chunks, so writes reach the device before close
        log.write_cycle(k, k * DT, row)
    # It writes in the background; a writer process's end is seen at the next hand-over.
    wait_until(lambda: log.write_cycle(k, k * DT, row) or log.failed is not None, what="the writer's failure")
    assert isinstance(log.failed, OSError) and log.failed.errno == errno.ENOSPC
    log.write_cycle(2000, 2.0, row)
    log.event(2.0, "info", "still alive")
    assert log.dropped >= 2
    with pytest.raises(LogError, match="cannot write log /dev/full: No space left on device"):
        log.close()
    log.close()  # idempotent


def test_bad_input_is_refused_at_the_call():
    log = RunLog(Path(os.devnull), N_JOINTS, False, {})
    with pytest.raises(ValueError, match="shape"):
        log.write_cycle(0, 0.0, np.zeros((len(CYCLE_FIELDS) + 3, N_JOINTS)))
    with pytest.raises(ValueError, match="kind"):
        log.event(0.0, "oops")
    log.close()
    log.write_cycle(0, 0.0, np.zeros((len(CYCLE_FIELDS), N_JOINTS)))  # after close: dropped, no raise
    assert log.dropped == 1
    with pytest.raises(TypeError):
        RunLog(Path(os.devnull), N_JOINTS, False, {"seed": 7})


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
@WRITERS
def test_disk_full_within_the_first_chunk_shows_at_close_and_keeps_the_run_error(own_process):
    log = RunLog(Path("/dev/full"), N_JOINTS, False, {}, own_process=own_process)
    log.write_cycle(0, 0.0, np.zeros((len(log.fields), N_JOINTS)))  # buffered: nothing fails yet
    with pytest.raises(LogError, match="/dev/full"):
        log.close()
    with pytest.raises(RuntimeError) as info:  # a log failure must not mask the error that ended the run
        with RunLog(Path("/dev/full"), N_JOINTS, False, {}):
            raise RuntimeError("safety fault")
    assert any("cannot write log /dev/full" in note for note in getattr(info.value, "__notes__", []))


@WRITERS
def test_cycles_dropped_for_a_full_queue_are_counted_and_logged(tmp_path, monkeypatch, own_process):
    monkeypatch.setattr("hilctl.log.MAX_QUEUED", 0)
    monkeypatch.setattr("hilctl.log.MAX_BACKLOG_BYTES", 0)
    path = tmp_path / "run.mcap"
    log = RunLog(path, N_JOINTS, False, {}, own_process=own_process)
    for k in range(3):
        log.write_cycle(k, k * DT, np.zeros((len(log.fields), N_JOINTS)))
    log.close()
    assert log.dropped == 3 and log.cycles_written == 0
    data = read_log(path)
    assert len(data.k) == 0 and [(e["kind"], e["reason"]) for e in data.events] == [("info", "dropped")]


def test_a_lossless_log_waits_for_the_writer_instead_of_dropping(tmp_path, monkeypatch):
    """A stepped simulation may outrun the disk; with lossless=True every cycle still lands."""
    monkeypatch.setattr("hilctl.log.MAX_QUEUED", 10)
    path = tmp_path / "run.mcap"
    log = RunLog(path, N_JOINTS, False, {}, lossless=True)
    for k in range(500):
        log.write_cycle(k, k * DT, np.full((len(log.fields), N_JOINTS), float(k)))
    log.close()
    assert log.dropped == 0
    data = read_log(path)
    assert data.k.tolist() == list(range(500)) and data.complete
    assert np.array_equal(data.fields["tau_applied"][:, 0], np.arange(500.0))


def test_a_lossless_log_takes_blocks_of_cycles_through_a_short_queue_too(tmp_path, monkeypatch):
    """write_cycles (a simulation's compiled stretches) waits for room in blocks; with a queue shorter than
    a block it once waited for room that could never come."""
    import threading

    monkeypatch.setattr("hilctl.log.MAX_QUEUED", 10)
    path = tmp_path / "run.mcap"
    log = RunLog(path, N_JOINTS, False, {}, lossless=True)
    values = np.arange(3000.0)[:, None, None] * np.ones((len(log.fields), N_JOINTS))
    writer = threading.Thread(target=lambda: [log.write_cycles(np.arange(k, k + 100), np.arange(k, k + 100) * DT,
                                                               values[k:k + 100]) for k in range(0, 3000, 100)],
                              daemon=True)
    writer.start()
    writer.join(60)
    assert not writer.is_alive(), "write_cycles never returned"
    log.close()
    data = read_log(path)
    assert data.k.tolist() == list(range(3000)) and data.complete and log.dropped == 0


@pytest.mark.parametrize("truth", [False, True])
def test_the_fixed_layout_is_the_protobuf_encoding(truth):
    """hilctl's hand-filled template gives the same bytes as the protobuf library (k ≠ 0, where proto3
    would otherwise omit a default), and decodes back exactly."""
    from hilctl.cycle_codec import CycleLayout, file_descriptor_set, message_class

    fields = CYCLE_FIELDS + (TRUTH_FIELDS if truth else ())
    layout = CycleLayout(fields, N_JOINTS)
    values = np.random.default_rng(3).standard_normal((len(fields), N_JOINTS))
    Cycle = message_class(file_descriptor_set())
    reference = Cycle(k=12345, t=12.345, **{name: values[i] for i, name in enumerate(fields)})
    assert layout.encode(12345, 12.345, values) == reference.SerializeToString()
    assert layout.encode_one(12345, 12.345, values) == reference.SerializeToString()  # the live view's few at a time
    k, t, decoded = layout.decode([layout.encode(7, 0.007, values), reference.SerializeToString()])
    assert k.tolist() == [7, 12345] and t.tolist() == [0.007, 12.345]
    np.testing.assert_array_equal(decoded, np.stack([values, values]))
    assert layout.decode([reference.SerializeToString()[:-1]]) is None  # not the layout: caller falls back


# --- the writer in a process of its own (a run on the wall clock) ----------------------------------------


def interleaved_run(path: Path, own_process: bool) -> RunLog:
    """Cycles, events and two extra topics' messages interleaved as a CAN run makes them."""
    log = RunLog(path, N_JOINTS, False, META, extra_topics=(TIMING_TOPIC, FRAMES_TOPIC),
                 records={"motors": {"joints": "[]"}}, own_process=own_process)
    rng = np.random.default_rng(3)
    log.event(0.0, "info", "real-time", "SCHED_FIFO")
    for k in range(700):
        log.frame(k * DT, "tx", can.Message(arbitration_id=k % 7 + 1, data=k.to_bytes(2, "little"),
                                            is_extended_id=False))
        log.frame(k * DT, "tx", can.Message(arbitration_id=0x1FFF0000 + k, data=bytes(range(k % 65)), is_fd=True,
                                            bitrate_switch=k % 2 == 0))  # FD payloads up to 64 bytes
        log.frame(k * DT + 3e-4, "rx", can.Message(arbitration_id=0x11, data=bytes(8), is_extended_id=False,
                                                   timestamp=1.7e9 + k * DT if k % 3 else 0.0))
        log.write_cycle(k, k * DT, rng.standard_normal((len(log.fields), N_JOINTS)))
        log.record(TIMING_TOPIC, k * DT, {"k": k, "lateness": float(rng.random())})
        if k % 250 == 0:
            log.event(k * DT, "info", "note", f"cycle {k}")
    log.event(0.7, "stop", "completed", "700 cycles")
    log.close()
    return log


def test_a_writer_process_writes_the_messages_a_writer_thread_writes(tmp_path):
    def messages(path, log):  # times from the log's start: two logs start at two times
        summary, messages, metadata = mcap_messages(path)
        return (sorted((topic, m.log_time - log.start_ns, m.sequence, m.data) for topic, _, m in messages),
                [(m.name, m.metadata) for m in metadata if m.name != "hilctl"],
                sorted(ch.topic for ch in summary.channels.values()))

    thread = interleaved_run(tmp_path / "thread.mcap", own_process=False)
    process = interleaved_run(tmp_path / "process.mcap", own_process=True)
    assert process.writer_thread() is None and process.cycles_written == 700 and process.failed is None
    expected = messages(tmp_path / "thread.mcap", thread)
    assert len(expected[0]) == 700 * 5 + 5
    frames = [json.loads(data) for topic, _, _, data in expected[0] if topic == FRAMES_TOPIC]
    assert {"id": 0x1FFF0000 + 64, "dlc": 64, "extended": True, "fd": True, "brs": True}.items() <= next(
        f for f in frames if f["id"] == 0x1FFF0000 + 64).items()
    assert sum("rx_timestamp" in f for f in frames) == sum(1 for k in range(700) if k % 3)
    assert messages(tmp_path / "process.mcap", process) == expected
    assert read_log(tmp_path / "process.mcap").complete


def test_a_record_on_a_topic_the_log_does_not_have_is_refused_at_the_call(tmp_path):
    log = RunLog(tmp_path / "run.mcap", N_JOINTS, False, {}, extra_topics=(TIMING_TOPIC,))
    with pytest.raises(ValueError, match="/can/frames is not one of this log's topics"):
        log.record(FRAMES_TOPIC, 0.0, {})
    log.close()


KILLED_RUN = """
import os, signal, sys
import numpy as np
from hilctl.log import RunLog
log = RunLog(sys.argv[1], 6, False, {}, own_process=True)
log.event(0.0, "start", "run started")
for k in range(40):  # 40 cycles of 12 x 6 doubles: within any pipe's capacity, so all handed over
    log.write_cycle(k, k * 1e-3, np.full((12, 6), float(k)))
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_a_killed_run_keeps_every_cycle_it_handed_to_its_writer_process(tmp_path):
    """The writer process outlives a SIGKILLed run: it writes out the chunk being filled and leaves the
    summary off, so the log reads as cut short (what `hilctl report` says of a killed run) with every
    cycle; a writer thread would have lost that chunk with the process."""
    path = tmp_path / "killed.mcap"
    proc = subprocess.run([sys.executable, "-c", KILLED_RUN, str(path)], capture_output=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    def written():
        try:
            data = read_log(path)
        except LogError:  # the writer has not written its header yet
            return None
        return data.k.size == 40 and data

    log = wait_until(written, what="the writer's last chunk")
    assert not log.complete and log.k.tolist() == list(range(40))
    assert np.array_equal(log.fields["tau_applied"][:, 0], np.arange(40.0))
    assert [e["kind"] for e in log.events] == ["start"]


def test_a_writer_process_ignores_the_signals_that_end_a_run(tmp_path):
    """A Ctrl-C, a hang-up or a SIGTERM to every process of the run: the run stops itself and closes its log,
    which the writer must still be there to finish."""
    path = tmp_path / "run.mcap"
    log = RunLog(path, N_JOINTS, False, {}, own_process=True)
    wait_until(lambda: path.stat().st_size > 0, what="the header on disk (the writer's handlers set)")
    for sig in (signal.SIGINT, signal.SIGHUP, signal.SIGTERM):
        os.kill(log._writer.proc.pid, sig)
    for k in range(10):
        log.write_cycle(k, k * DT, np.zeros((len(log.fields), N_JOINTS)))
    log.close()
    assert log.failed is None and read_log(path).k.tolist() == list(range(10))


def test_a_writer_process_that_dies_is_the_runs_log_error(tmp_path):
    path = tmp_path / "run.mcap"
    log = RunLog(path, N_JOINTS, False, {}, own_process=True)
    log._writer.proc.kill()
    row = np.zeros((len(log.fields), N_JOINTS))
    wait_until(lambda: log.write_cycle(0, 0.0, row) or log.failed is not None, what="the writer's end seen")
    assert "the log writer process failed (killed by signal 9)" in str(log.failed)
    with pytest.raises(LogError, match=r"cannot write log .*run.mcap: the log writer process failed \(killed"):
        log.close()


WITH_STDIN_CLOSED = """
import sys
import numpy as np
from hilctl.log import RunLog
log = RunLog(sys.argv[1], 6, False, {}, own_process=True)  # its file is fd 0: stdin is closed
for k in range(20):
    log.write_cycle(k, k * 1e-3, np.zeros((12, 6)))
log.close()
"""


def test_a_run_started_with_its_stdin_closed_still_writes_its_log(tmp_path):
    """The log's file is then fd 0, which the writer process's own stdin would replace."""
    path = tmp_path / "run.mcap"
    proc = subprocess.run([sys.executable, "-c", WITH_STDIN_CLOSED, str(path)], stdin=subprocess.DEVNULL,
                          capture_output=True, timeout=120, preexec_fn=lambda: os.close(0))
    assert proc.returncode == 0, proc.stderr
    assert read_log(path).k.tolist() == list(range(20))


def test_metadata_bigger_than_the_pipe_reaches_the_writer_process(tmp_path, monkeypatch):
    monkeypatch.setattr("hilctl.log.PIPE_BYTES", 4096)  # the least a pipe holds: one page
    metadata = {"profile": "x" * 200_000}
    log = RunLog(tmp_path / "run.mcap", N_JOINTS, False, metadata, own_process=True)
    log.write_cycle(0, 0.0, np.zeros((len(log.fields), N_JOINTS)))
    log.close()
    assert read_log(tmp_path / "run.mcap").metadata == metadata


def test_a_writer_process_that_takes_nothing_is_stopped_at_close_and_named(tmp_path, monkeypatch):
    """close() runs with Ctrl-C held: a writer stopped (here SIGSTOP) or stuck on its disk must not hold it
    for ever."""
    monkeypatch.setattr("hilctl.log.PIPE_BYTES", 4096)
    monkeypatch.setattr("hilctl.log.STALL_TIMEOUT_S", 1.0)
    log = RunLog(tmp_path / "run.mcap", N_JOINTS, False, {}, own_process=True)
    os.kill(log._writer.proc.pid, signal.SIGSTOP)
    for k in range(200):  # more than the pipe holds: the rest waits here
        log.write_cycle(k, k * DT, np.zeros((len(log.fields), N_JOINTS)))
    with pytest.raises(LogError, match=r"the log writer process took nothing for 1 s and was stopped"):
        log.close()
    assert log._writer.proc.returncode == -signal.SIGKILL
