"""An MCAP writer that takes a whole chunk of messages at once: the message records and their
indexes are laid out with numpy instead of a Python call or two per message (the mcap
library's Writer.add_message), and each chunk is zstd-compressed. The file is a standard
MCAP file: the mcap library and Foxglove read it like one of theirs."""

from __future__ import annotations

import struct
import zlib
from typing import BinaryIO

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Schema,
                          Statistics, SummaryOffset)
from mcap.writer import MCAP0_MAGIC

ZSTD_LEVEL = 1
"""On these JSON messages level 1 compresses better than the default 3 (a 30-orbit pass: 4.0
against 3.6 times) and about twice as fast; negative levels are 10 to 20 % faster but make
files two thirds larger."""

# A message record as the MCAP specification lays it out: opcode, record length, channel id,
# sequence, log time, publish time; then the payload.
_MESSAGE = np.dtype([("opcode", "u1"), ("length", "<u8"), ("channel", "<u2"),
                     ("sequence", "<u4"), ("log_time", "<u8"), ("publish_time", "<u8")])
_INDEX_ENTRY = np.dtype([("log_time", "<u8"), ("offset", "<u8")])


def _record(record) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


class ChunkWriter:
    """Writes an MCAP file to `stream` (binary, seekable or not) chunk by chunk. Register
    schemas and channels, add chunks of messages in log-time order, then finish(); as a
    context manager it finishes the file however the block ends."""

    def __init__(self, stream: BinaryIO, library: str = "fdir", level: int = ZSTD_LEVEL):
        self._stream = stream
        self._offset = 0
        self._compressor = zstandard.ZstdCompressor(level=level)
        self._finished = False
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._counts = np.zeros(1, dtype=np.int64)
        self._start_time = self._end_time = None
        self._write(MCAP0_MAGIC + _record(Header(profile="", library=library)))

    def _write(self, data: bytes):
        self._stream.write(data)
        self._offset += len(data)

    def schema(self, name: str, encoding: str, data: bytes) -> int:
        """Id of a new schema (written at once, before the chunks that use it)."""
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._write(_record(schema))
        return schema.id

    def channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        channel = Channel(id=len(self._channels) + 1, topic=topic,
                          message_encoding=message_encoding, schema_id=schema_id, metadata={})
        self._channels.append(channel)
        self._counts = np.append(self._counts, 0)
        self._write(_record(channel))
        return channel.id

    def add_chunk(self, channel_ids: np.ndarray, sequences: np.ndarray,
                  log_times_ns: np.ndarray, payloads: list[bytes]):
        """One chunk of messages, in the order given (publish time = log time). Payloads must
        not be empty."""
        n = len(payloads)
        if n == 0:
            return
        sizes = np.fromiter(map(len, payloads), dtype=np.int64, count=n)
        heads = np.empty(n, dtype=_MESSAGE)
        heads["opcode"] = Opcode.MESSAGE
        heads["length"] = sizes + (_MESSAGE.itemsize - 9)
        heads["channel"] = channel_ids
        heads["sequence"] = sequences
        heads["log_time"] = heads["publish_time"] = log_times_ns
        pieces: list = [None] * (2 * n)
        # a void (not a bytes) dtype, so that the headers keep their trailing zero bytes
        pieces[0::2] = heads.view(f"V{_MESSAGE.itemsize}").tolist()
        pieces[1::2] = payloads
        offsets = np.zeros(n, dtype=np.int64)
        np.cumsum(sizes[:-1] + _MESSAGE.itemsize, out=offsets[1:])
        channel_ids = np.asarray(channel_ids)
        indexes = []
        for channel in dict.fromkeys(channel_ids.tolist()):
            mine = channel_ids == channel
            entries = np.empty(int(mine.sum()), dtype=_INDEX_ENTRY)
            entries["log_time"], entries["offset"] = log_times_ns[mine], offsets[mine]
            indexes.append((channel, entries.tobytes()))
        np.add.at(self._counts, channel_ids, 1)
        start, end = int(log_times_ns.min()), int(log_times_ns.max())
        self._start_time = start if self._start_time is None else min(self._start_time, start)
        self._end_time = end if self._end_time is None else max(self._end_time, end)
        self._write_chunk(b"".join(pieces), start, end, indexes)

    def _write_chunk(self, records: bytes, start: int, end: int, indexes: list):
        compressed = self._compressor.compress(records)
        chunk_start = self._offset
        self._write(_record(Chunk(compression="zstd", data=compressed, message_start_time=start,
                                  message_end_time=end, uncompressed_size=len(records),
                                  uncompressed_crc=zlib.crc32(records))))
        chunk_length = self._offset - chunk_start
        index_start, offsets = self._offset, {}
        for channel, entries in indexes:
            offsets[channel] = self._offset
            self._write(struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 6 + len(entries), channel,
                                    len(entries)) + entries)
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=start, message_end_time=end, chunk_start_offset=chunk_start,
            chunk_length=chunk_length, message_index_offsets=offsets,
            message_index_length=self._offset - index_start, compression="zstd",
            compressed_size=len(compressed), uncompressed_size=len(records)))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.finish()

    def finish(self):
        """Wait for the chunks, then write the summary (schemas, channels, statistics, chunk
        indexes, and the offsets of each group) and the footer, as the mcap library does."""
        if self._finished:
            return
        self._finished = True
        self._write(_record(DataEnd(data_section_crc=0)))
        summary_start = self._offset
        groups = [(Opcode.SCHEMA, self._schemas), (Opcode.CHANNEL, self._channels),
                  (Opcode.STATISTICS, [Statistics(
                      attachment_count=0, channel_count=len(self._channels),
                      channel_message_counts={c.id: int(self._counts[c.id])
                                              for c in self._channels},
                      chunk_count=len(self._chunk_indexes),
                      message_count=int(self._counts.sum()),
                      message_start_time=self._start_time or 0,
                      message_end_time=self._end_time or 0, metadata_count=0,
                      schema_count=len(self._schemas))]),
                  (Opcode.CHUNK_INDEX, self._chunk_indexes)]
        summary, group_offsets = b"", []
        for opcode, records in groups:
            group = b"".join(_record(r) for r in records)
            group_offsets.append(SummaryOffset(group_opcode=opcode,
                                               group_start=summary_start + len(summary),
                                               group_length=len(group)))
            summary += group
        offsets_start = summary_start + len(summary)
        summary += b"".join(_record(o) for o in group_offsets)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offsets_start),
                         zlib.crc32(summary))
        self._write(summary + _record(Footer(summary_start=summary_start,
                                             summary_offset_start=offsets_start,
                                             summary_crc=crc)) + MCAP0_MAGIC)
