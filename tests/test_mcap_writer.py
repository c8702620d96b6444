"""BlockWriter against mcap's own reader: the same file structure as mcap's Writer would give, read
through the summary (chunk and message indexes) and as a plain stream, with CRCs checked."""

import io

import numpy as np
import pytest
import zstandard
from mcap.reader import make_reader
from mcap.records import Chunk, DataEnd, Footer, MessageIndex
from mcap.stream_reader import StreamReader

from hilctl.mcap_writer import BlockWriter


def written(chunk_size: int, blocks: int = 5, per_block: int = 37) -> tuple[bytes, list]:
    """A file with a block channel (8-byte payloads) and a JSON-ish channel, interleaved."""
    out, expected = io.BytesIO(), []
    w = BlockWriter(out, chunk_size=chunk_size)
    w.start(profile="", library="test")
    schema = w.register_schema("s", "jsonschema", b"{}")
    block_ch = w.register_channel("/block", "raw", schema, {"layout": "u64"})
    event_ch = w.register_channel("/events", "json", schema)
    w.add_metadata("hilctl", {"a": "1"})
    seq = 0
    for b in range(blocks):
        times = np.arange(seq, seq + per_block, dtype=np.uint64) * 1000 + 5
        payloads = np.arange(seq, seq + per_block, dtype="<u8").reshape(-1, 1).view(np.uint8)
        w.add_block(block_ch, times, payloads, np.arange(seq, seq + per_block, dtype=np.uint32))
        expected += [("/block", int(t), int(t), s, int(s).to_bytes(8, "little")) for s, t in
                     zip(range(seq, seq + per_block), times, strict=True)]
        seq += per_block
        event = b'{"b": %d}' % b
        if b % 2:  # add_messages: any number of them, of any sizes, in one call
            more = [event, b'{"b": %d, "again": true}' % b]
            w.add_messages(event_ch, [10**9 + b, 10**9 + b], more, [b + 1, b + 101])
            expected += [("/events", 10**9 + b, 10**9 + b, s, e) for s, e in zip((b + 1, b + 101), more, strict=True)]
        else:
            w.add_message(event_ch, 10**9 + b, event, 10**9 + b, b + 1)
            expected.append(("/events", 10**9 + b, 10**9 + b, b + 1, event))
    w.finish()
    return out.getvalue(), expected


@pytest.mark.parametrize("chunk_size", [64, 1024, 1 << 20])  # many chunks, a few, one
def test_mcap_reader_reads_every_message_back_in_order(chunk_size):
    data, expected = written(chunk_size)
    reader = make_reader(io.BytesIO(data), validate_crcs=True)
    got = [(ch.topic, m.log_time, m.publish_time, m.sequence, m.data) for _, ch, m in reader.iter_messages()]
    assert sorted(got, key=lambda x: x[1]) == sorted(expected, key=lambda x: x[1])
    summary = reader.get_summary()
    stats = summary.statistics
    assert stats.message_count == len(expected) and stats.channel_count == 2 and stats.schema_count == 1
    assert stats.message_start_time == 5 and stats.message_end_time == 10**9 + 4
    assert stats.chunk_count == len(summary.chunk_indexes) >= (1 if chunk_size > 10**5 else 3)
    assert summary.channels[0].metadata == {"layout": "u64"}
    assert dict(reader.iter_metadata().__next__().metadata) == {"a": "1"}


def test_message_indexes_point_at_their_messages():
    """Each MessageIndex entry's offset lands on a Message record of that channel with that log time."""
    data, expected = written(chunk_size=256)
    records = list(StreamReader(io.BytesIO(data), skip_magic=False, emit_chunks=True).records)
    assert isinstance(records[-1], Footer) and any(isinstance(r, DataEnd) for r in records)
    checked = 0
    for i, record in enumerate(records):
        if not isinstance(record, Chunk):
            continue
        body = zstandard.decompress(record.data, max_output_size=record.uncompressed_size)
        assert len(body) == record.uncompressed_size
        j = i + 1
        while j < len(records) and isinstance(records[j], MessageIndex):
            for log_time, offset in records[j].records:
                assert body[offset] == 0x05  # a Message record starts there
                channel = int.from_bytes(body[offset + 9:offset + 11], "little")
                assert channel == records[j].channel_id
                assert int.from_bytes(body[offset + 15:offset + 23], "little") == log_time
                checked += 1
            j += 1
    assert checked == len(expected) == 5 * 37 + 5 + 2  # blocks of 37, five events and two more


def test_a_block_larger_than_a_chunk_is_split_so_that_no_chunk_grows_past_its_size():
    """A writer that fell behind hands over one big block (here 1024 messages of 1.3 kB, ≈ 1.3 MB): it
    goes into chunks of at most chunk_size and one message more, not into one chunk five times that (all
    of it lost to a kill or a full disk before the chunk is written); every message reads back."""
    chunk_size, size, count = 256 * 1024, 1300, 1024
    out = io.BytesIO()
    w = BlockWriter(out, chunk_size=chunk_size)
    w.start(profile="", library="test")
    channel = w.register_channel("/block", "raw", w.register_schema("s", "jsonschema", b"{}"))
    rng = np.random.default_rng(5)
    payloads = rng.integers(0, 256, (count, size), dtype=np.uint8)
    times = np.arange(count, dtype=np.uint64) * 1000
    w.add_block(channel, times, payloads, np.arange(count, dtype=np.uint32))
    w.finish()
    reader = make_reader(io.BytesIO(out.getvalue()), validate_crcs=True)
    chunks = reader.get_summary().chunk_indexes
    assert len(chunks) >= count * (size + 31) // chunk_size
    assert all(c.uncompressed_size < chunk_size + size + 31 for c in chunks)
    got = [(m.log_time, m.sequence, m.data) for _, _, m in reader.iter_messages()]
    assert got == [(int(t), s, payloads[s].tobytes()) for s, t in enumerate(times)]
