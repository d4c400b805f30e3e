"""MCAP files: one channel per telemetry key, JSON messages, each channel's JSON Schema
registered as its schema (encoding "jsonschema"), chunks compressed with zstd, so Foxglove
opens the files as they are. Any MCAP file reads the same whatever its chunks' compression
(none, lz4 or zstd): the reader decompresses them."""

from __future__ import annotations

import struct
import threading
from datetime import datetime
from io import BytesIO
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import StreamReader, get_chunk_data_stream
from mcap.writer import CompressionType, Writer

from fdir import telemetry

from .mcap_writer import ChunkWriter
from .messages import block_payloads

CHUNK_STEPS = 1024
"""Steps a chunk of a batch run holds: four messages each, about 3 MB before compression."""


class McapError(ValueError):
    """An MCAP file that cannot be read (missing, empty, truncated or corrupt), with why."""


class McapRecorder:
    """Writes telemetry messages to an MCAP file; use as a context manager so the file is
    finished (summary and footer written) however the block ends."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._stream = open(self.path, "wb")
        self._writer = Writer(self._stream, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="fdir")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}

    def channel(self, topic: str, kind: str) -> int:
        if topic not in self._channels:
            if kind not in self._schemas:
                self._schemas[kind] = self._writer.register_schema(
                    name=telemetry.SCHEMAS[kind]["$id"], encoding="jsonschema",
                    data=telemetry.schema_bytes(kind))
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding="json", schema_id=self._schemas[kind])
        return self._channels[topic]

    def write(self, topic: str, kind: str, payload: bytes, log_time_ns: int, sequence: int = 0):
        self._writer.add_message(self.channel(topic, kind), log_time=log_time_ns, data=payload,
                                 publish_time=log_time_ns, sequence=sequence)

    def close(self):
        if self._stream.closed:
            return
        self._writer.finish()
        self._stream.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class RunFile:
    """A batch run's MCAP file written a chunk at a time: `write(records, start, stop)` adds
    record rows start..stop-1 (CHUNK_STEPS at most), the four messages of a step in the order
    of telemetry.KINDS; `close` finishes the file."""

    def __init__(self, path: str | Path, satellite: str, epoch: datetime, seed: int = 0):
        self.satellite, self.epoch, self.seed = satellite, epoch, seed
        self.epoch_ns = int(epoch.timestamp() * 1e9)
        self.steps = 0
        self._stream = open(path, "wb")
        self._writer = ChunkWriter(self._stream)
        self._channels = np.array([self._writer.channel(
            telemetry.key(satellite, kind), "json",
            self._writer.schema(telemetry.SCHEMAS[kind]["$id"], "jsonschema",
                                telemetry.schema_bytes(kind))) for kind in telemetry.KINDS])

    def write(self, records, start: int, stop: int):
        kinds = len(telemetry.KINDS)
        by_kind = block_payloads(records, start, stop, self.satellite, self.epoch, self.seed)
        payloads: list = [None] * ((stop - start) * kinds)
        for j, kind in enumerate(telemetry.KINDS):
            payloads[j::kinds] = by_kind[kind]
        k = records.first_step + np.arange(start, stop, dtype=np.int64)
        log_ns = self.epoch_ns + np.rint(k * records.step_s * 1e9).astype(np.int64)
        self._writer.add_chunk(np.tile(self._channels, stop - start), np.repeat(k, kinds),
                               np.repeat(log_ns, kinds), payloads)
        self.steps += stop - start

    def close(self, failed: bool = False):
        if self._stream.closed:
            return
        try:
            if not failed:  # a failed file is left without its summary: it reads as truncated
                self._writer.finish()
        finally:
            self._stream.close()


def write_run(path: str | Path, records, satellite: str, epoch: datetime, seed: int = 0,
              progress: Callable[[int], None] | None = None) -> int:
    """Write every step of a batch run's records, CHUNK_STEPS steps a chunk (RunFile); returns
    the number of messages written. `progress` is called with the number of steps each chunk
    added."""
    run_file = RunFile(path, satellite, epoch, seed)
    try:
        for start in range(0, len(records), CHUNK_STEPS):
            stop = min(start + CHUNK_STEPS, len(records))
            run_file.write(records, start, stop)
            if progress is not None:
                progress(stop - start)
    except BaseException:
        run_file.close(failed=True)
        raise
    run_file.close()
    return len(records) * len(telemetry.KINDS)


class RunWriterThread:
    """write_run's file, byte for byte, written on a thread of its own while a simulation
    fills the records: `advance(records, done)` (from the simulating thread, after each block)
    hands over the steps simulated so far, and every whole chunk of them is encoded,
    compressed and written at once, the last part at `close`. The simulation's kernels release
    the GIL, so on a second core the writing overlaps the simulating instead of following
    it. `close` waits for the file and raises the writer's error, if it had one."""

    def __init__(self, path: str | Path, satellite: str, epoch: datetime, seed: int = 0,
                 progress: Callable[[int], None] | None = None):
        # written as PATH.part and renamed at the end: a run that fails leaves no file that
        # looks whole, and a file already at PATH stays until the new one is complete
        self.path = Path(path)
        self._part = self.path.with_name(self.path.name + ".part")
        self._run_file = RunFile(self._part, satellite, epoch, seed)
        self._progress = progress
        self._records, self._done, self._final = None, 0, False
        self._error: BaseException | None = None
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._work, name="mcap-writer", daemon=True)
        self._thread.start()

    def advance(self, records, done: int):
        if self._error is not None:  # the simulation need not fly on for a file not written
            raise self._error
        with self._cond:
            self._records, self._done = records, done
            self._cond.notify()

    def _work(self):
        written = 0
        try:
            while True:
                with self._cond:
                    while not self._final and self._done - written < CHUNK_STEPS:
                        self._cond.wait()
                    records, done, final = self._records, self._done, self._final
                while done - written >= CHUNK_STEPS or (final and done > written):
                    stop = min(written + CHUNK_STEPS, done)
                    self._run_file.write(records, written, stop)
                    if self._progress is not None:
                        self._progress(stop - written)
                    written = stop
                if final:
                    return
        except BaseException as exc:  # raised again on the caller's thread, by close
            self._error = exc

    def _stop(self):
        """Until the thread has written what it was handed, and ended."""
        with self._cond:
            self._final = True
            self._cond.notify()
        self._thread.join()

    def close(self) -> int:
        """Write what is left, finish the file, put it at its path; the number of messages
        written."""
        self._stop()
        if self._error is not None:
            self.abort()
            raise self._error
        self._run_file.close()
        self._part.replace(self.path)
        return self._run_file.steps * len(telemetry.KINDS)

    def abort(self):
        """Stop without a file: what was written is removed (a run that failed)."""
        self._stop()
        self._run_file.close(failed=True)
        self._part.unlink(missing_ok=True)


def read_messages(path: str | Path, log_time_order: bool = True) \
        -> Iterator[tuple[str, str, bytes, int]]:
    """(topic, schema name, payload bytes, log time ns) of every message, in log-time order,
    or with `log_time_order` False in the file's order (cheaper: no merge of the chunks).
    Raises McapError when the file cannot be opened or read to its end."""
    try:
        stream = open(path, "rb")
    except OSError as exc:
        raise McapError(f"cannot open {path}: {exc.strerror or exc}") from exc
    with stream:
        # the reader's errors (mcap's own, and struct or decompression errors of a corrupt
        # chunk) are all about the file's bytes, never about the caller's code
        try:
            if not log_time_order:
                yield from _in_file_order(stream)
                return
            reader = make_reader(stream)
            messages = reader.iter_messages(log_time_order=log_time_order)
            for schema, channel, message in messages:
                yield channel.topic, schema.name if schema else "", message.data, message.log_time
        except Exception as exc:
            reason = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
            raise McapError(f"{path} is not a readable MCAP file ({' '.join(reason.split())}); "
                            "an empty, truncated or unfinished recording?") from exc


_RECORD_HEAD = struct.Struct("<BQ")  # opcode, record length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


def _in_file_order(stream) -> Iterator[tuple[str, str, bytes, int]]:
    """read_messages in the file's order: the records read front to back, each chunk's
    message records cut out with struct rather than one record object each (the mcap
    library's way, about half the time a dataset pass takes to read)."""
    schemas, channels = {}, {}

    def take(record):
        if isinstance(record, Schema):
            schemas[record.id] = record.name
        elif isinstance(record, Channel):
            channels[record.id] = (record.topic, schemas.get(record.schema_id, ""))

    for record in StreamReader(stream, emit_chunks=True).records:
        if isinstance(record, Chunk):
            data_stream, end = get_chunk_data_stream(record)
            data = data_stream.read(end)
            offset = 0
            while offset < end:
                opcode, length = _RECORD_HEAD.unpack_from(data, offset)
                body = offset + _RECORD_HEAD.size
                offset = body + length
                if opcode == Opcode.MESSAGE:
                    channel, _, log_time, _ = _MESSAGE_HEAD.unpack_from(data, body)
                    topic, schema = channels[channel]
                    yield topic, schema, data[body + _MESSAGE_HEAD.size:offset], log_time
                elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                    record_stream = ReadDataStream(BytesIO(data[body:offset]))
                    take((Schema if opcode == Opcode.SCHEMA else Channel).read(record_stream))
        elif isinstance(record, Message):
            topic, schema = channels[record.channel_id]
            yield topic, schema, record.data, record.log_time
        else:
            take(record)


def scan(path: str | Path) -> dict[str, int]:
    """Read the whole file once: messages by topic. Raises McapError as read_messages does."""
    topics: dict[str, int] = {}
    for topic, _, _, _ in read_messages(path):
        topics[topic] = topics.get(topic, 0) + 1
    return topics
