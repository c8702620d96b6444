"""An MCAP writer that takes blocks of same-sized messages in one call.

mcap's own Writer builds a Python object per message (≈ 4 µs each); at 1 kHz that is the log
writer's whole cost, and the control thread shares the interpreter with it. Here a block of messages
of one channel becomes its records and message-index entries in a few NumPy operations; the rare
records (schemas, channels, metadata, events) and the file's structure (chunks, indexes, summary,
CRCs) are mcap's record classes, laid out as its Writer lays them out, so every MCAP reader reads it.
"""

from __future__ import annotations

import struct
import zlib
from typing import BinaryIO

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

MAGIC = b"\x89MCAP0\r\n"
_MESSAGE_HEAD = 2 + 4 + 8 + 8  # channel id, sequence, log time, publish time
_INDEX_ENTRY = np.dtype([("time", "<u8"), ("offset", "<u8")])
_INDEX_RECORD = struct.Struct("<QQ")
_MESSAGE_RECORD = struct.Struct("<BQHIQQ")


def _message_dtype(size: int) -> np.dtype:
    return np.dtype([("op", "u1"), ("length", "<u8"), ("channel", "<u2"), ("sequence", "<u4"),
                     ("log_time", "<u8"), ("publish_time", "<u8"), ("data", "u1", (size,))])


class BlockWriter:
    """start(), register_schema/channel, add_metadata, add_message / add_block, finish(); the stream is
    the caller's to close. A chunk is closed once it holds chunk_size bytes or more."""

    def __init__(self, stream: BinaryIO, chunk_size: int):
        self.stream, self.chunk_size = stream, chunk_size
        # Level 1: cycle data (mostly doubles) compresses 1.35× there against 1.37× at the default
        # level 3, in half the time (measured on a sim run's chunks: 0.55 against 0.97 ms per 256 KB).
        self._compressor = zstandard.ZstdCompressor(level=1)
        self._data_crc = 0
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._stats = Statistics(attachment_count=0, channel_count=0, channel_message_counts={}, chunk_count=0,
                                 message_count=0, message_end_time=0, message_start_time=0, metadata_count=0,
                                 schema_count=0)
        self._chunk = bytearray()
        self._chunk_start = self._chunk_end = None  # log times of the open chunk's first and last messages
        self._index: dict[int, list[bytes]] = {}  # channel → packed (time, offset) entries in the open chunk
        self._offset = 0

    # --- the data section ---

    def _write(self, data: bytes) -> None:
        self._data_crc = zlib.crc32(data, self._data_crc)
        self.stream.write(data)
        self._offset += len(data)

    def _write_record(self, record) -> int:
        builder = RecordBuilder()
        record.write(builder)
        data = builder.end()
        self._write(data)
        return len(data)

    def start(self, profile: str, library: str) -> None:
        self._write(MAGIC)
        self._write_record(Header(profile=profile, library=library))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._stats.schema_count += 1
        # In the data section, not in a chunk: a file cut before its first chunk is complete (a full disk,
        # a kill in the first quarter second) still says what its channels are.
        self._write_record(schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:
        channel = Channel(id=len(self._channels), topic=topic, message_encoding=message_encoding,
                          schema_id=schema_id, metadata=dict(metadata or {}))
        self._channels.append(channel)
        self._stats.channel_count += 1
        self._write_record(channel)
        return channel.id

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        offset = self._offset
        length = self._write_record(Metadata(name=name, metadata=dict(data)))
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))
        self._stats.metadata_count += 1

    @staticmethod
    def _serialise(record) -> bytes:
        builder = RecordBuilder()
        record.write(builder)
        return builder.end()

    def add_message(self, channel: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        self._index.setdefault(channel, []).append(_INDEX_RECORD.pack(log_time, len(self._chunk)))
        self._chunk += _MESSAGE_RECORD.pack(Opcode.MESSAGE, _MESSAGE_HEAD + len(data), channel, sequence, log_time,
                                            publish_time)
        self._chunk += data
        self._added(channel, 1, log_time, log_time)

    def add_messages(self, channel: int, log_times: list[int], datas: list[bytes], sequences: list[int]) -> None:
        """Messages of one channel, of any sizes; publish time = log time."""
        if not datas:
            return
        index, chunk = self._index.setdefault(channel, []), self._chunk
        pack, opcode = _MESSAGE_RECORD.pack, Opcode.MESSAGE
        for log_time, data, sequence in zip(log_times, datas, sequences, strict=True):
            index.append(_INDEX_RECORD.pack(log_time, len(chunk)))
            chunk += pack(opcode, _MESSAGE_HEAD + len(data), channel, sequence, log_time, log_time)
            chunk += data
        self._added(channel, len(datas), min(log_times), max(log_times))

    def add_block(self, channel: int, log_times: np.ndarray, payloads: np.ndarray, sequences: np.ndarray) -> None:
        """Messages of one channel, payloads (B, size) uint8; publish time = log time. A block that would
        take the chunk past chunk_size is split there: a writer that fell behind hands over up to
        log_writer.BLOCK cycles at once, ≈ 1.3 MB, and one chunk of them would be lost whole to a kill or
        a full disk."""
        record = _MESSAGE_RECORD.size + payloads.shape[1]
        while len(payloads):
            n = max(1, -(-(self.chunk_size - len(self._chunk)) // record))  # what fills the chunk, rounded up
            self._add_records(channel, log_times[:n], payloads[:n], sequences[:n])
            log_times, payloads, sequences = log_times[n:], payloads[n:], sequences[n:]

    def _add_records(self, channel: int, log_times: np.ndarray, payloads: np.ndarray, sequences: np.ndarray) -> None:
        count, size = payloads.shape
        records = np.empty(count, _message_dtype(size))
        records["op"], records["length"], records["channel"] = Opcode.MESSAGE, _MESSAGE_HEAD + size, channel
        records["sequence"], records["log_time"] = sequences, log_times
        records["publish_time"], records["data"] = log_times, payloads
        entries = np.empty(count, _INDEX_ENTRY)
        entries["time"] = log_times
        start = np.uint64(len(self._chunk))
        entries["offset"] = start + np.arange(count, dtype=np.uint64) * np.uint64(records.itemsize)
        self._index.setdefault(channel, []).append(entries.tobytes())
        self._chunk += records.tobytes()
        self._added(channel, count, int(log_times.min()), int(log_times.max()))

    def _added(self, channel: int, count: int, low: int, high: int) -> None:
        self._chunk_start = low if self._chunk_start is None else min(self._chunk_start, low)
        self._chunk_end = high if self._chunk_end is None else max(self._chunk_end, high)
        stats = self._stats
        stats.message_start_time = low if not stats.message_count else min(stats.message_start_time, low)
        stats.message_end_time = max(stats.message_end_time, high)
        stats.message_count += count
        stats.channel_message_counts[channel] = stats.channel_message_counts.get(channel, 0) + count
        if len(self._chunk) >= self.chunk_size:
            self.close_chunk()

    def close_chunk(self) -> None:
        if self._chunk_start is None:  # schemas and channels alone wait for the first message
            return
        data = bytes(self._chunk)
        compressed = self._compressor.compress(data)
        start, end = self._chunk_start, self._chunk_end
        chunk_offset = self._offset
        chunk_length = self._write_record(Chunk(compression="zstd", data=compressed, message_start_time=start,
                                                message_end_time=end, uncompressed_crc=zlib.crc32(data),
                                                uncompressed_size=len(data)))
        index_offsets, index_start = {}, self._offset
        for channel, blocks in self._index.items():
            entries = b"".join(blocks)
            index_offsets[channel] = self._offset
            self._write(struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 2 + 4 + len(entries), channel, len(entries))
                        + entries)
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=start, message_end_time=end, chunk_start_offset=chunk_offset,
            chunk_length=chunk_length, message_index_offsets=index_offsets,
            message_index_length=self._offset - index_start, compression="zstd",
            compressed_size=len(compressed), uncompressed_size=len(data)))
        self._stats.chunk_count += 1
        self._chunk, self._index = bytearray(), {}
        self._chunk_start = self._chunk_end = None

    # --- the summary ---

    def finish(self) -> None:
        self.close_chunk()
        self._write_record(DataEnd(data_section_crc=self._data_crc))
        summary_start = self._offset
        summary, offsets = bytearray(), []
        groups = ((Opcode.SCHEMA, self._schemas), (Opcode.CHANNEL, self._channels),
                  (Opcode.STATISTICS, [self._stats]), (Opcode.CHUNK_INDEX, self._chunk_indexes),
                  (Opcode.METADATA_INDEX, self._metadata_indexes))
        for opcode, records in groups:
            if not records:
                continue
            group_start = len(summary)
            for record in records:
                summary += self._serialise(record)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + group_start,
                                         group_length=len(summary) - group_start))
        offset_start = summary_start + len(summary)
        for offset in offsets:
            summary += self._serialise(offset)
        footer_head = struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(bytes(summary)))
        self.stream.write(bytes(summary))
        self.stream.write(self._serialise(Footer(summary_start=summary_start, summary_offset_start=offset_start,
                                                 summary_crc=crc)))
        self.stream.write(MAGIC)
