"""MCAP files: one channel per telemetry key, JSON messages, each channel's JSON Schema
registered as its schema (encoding "jsonschema"), chunks compressed with zstd, so Foxglove
opens the files as they are. Any MCAP file reads the same whatever its chunks' compression
(none, lz4 or zstd): the reader decompresses them."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
from mcap.reader import make_reader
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


def write_run(path: str | Path, records, satellite: str, epoch: datetime, seed: int = 0,
              progress: Callable[[int], None] | None = None) -> int:
    """Write every step of a batch run's records, the four messages of a step in the order of
    telemetry.KINDS, CHUNK_STEPS steps a chunk; returns the number of messages written.
    `progress` is called with the number of steps each chunk added."""
    epoch_ns = int(epoch.timestamp() * 1e9)
    kinds = len(telemetry.KINDS)
    with open(path, "wb") as stream, ChunkWriter(stream) as writer:
        channels = np.array([writer.channel(
            telemetry.key(satellite, kind), "json",
            writer.schema(telemetry.SCHEMAS[kind]["$id"], "jsonschema",
                          telemetry.schema_bytes(kind))) for kind in telemetry.KINDS])
        for start in range(0, len(records), CHUNK_STEPS):
            stop = min(start + CHUNK_STEPS, len(records))
            by_kind = block_payloads(records, start, stop, satellite, epoch, seed)
            payloads: list = [None] * ((stop - start) * kinds)
            for j, kind in enumerate(telemetry.KINDS):
                payloads[j::kinds] = by_kind[kind]
            k = records.first_step + np.arange(start, stop, dtype=np.int64)
            log_ns = epoch_ns + np.rint(k * records.step_s * 1e9).astype(np.int64)
            writer.add_chunk(np.tile(channels, stop - start), np.repeat(k, kinds),
                             np.repeat(log_ns, kinds), payloads)
            if progress is not None:
                progress(stop - start)
    return len(records) * kinds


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
            reader = make_reader(stream)
            messages = reader.iter_messages(log_time_order=log_time_order)
            for schema, channel, message in messages:
                yield channel.topic, schema.name if schema else "", message.data, message.log_time
        except Exception as exc:
            reason = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
            raise McapError(f"{path} is not a readable MCAP file ({' '.join(reason.split())}); "
                            "an empty, truncated or unfinished recording?") from exc


def scan(path: str | Path) -> dict[str, int]:
    """Read the whole file once: messages by topic. Raises McapError as read_messages does."""
    topics: dict[str, int] = {}
    for topic, _, _, _ in read_messages(path):
        topics[topic] = topics.get(topic, 0) + 1
    return topics
