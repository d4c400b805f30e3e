"""MCAP files: one channel per telemetry key, JSON messages, each channel's JSON Schema
registered as its schema (encoding "jsonschema"), so Foxglove opens the files as they are."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path
from typing import Callable, Iterator

from mcap.reader import make_reader
from mcap.writer import Writer

from fdir import telemetry

from .messages import step_messages


class McapError(ValueError):
    """An MCAP file that cannot be read (missing, empty, truncated or corrupt), with why."""


class McapRecorder:
    """Writes telemetry messages to an MCAP file; use as a context manager so the file is
    finished (summary and footer written) however the block ends."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._stream = open(self.path, "wb")
        self._writer = Writer(self._stream)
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
    """Write every step of a batch run's records; returns the number of messages written."""
    epoch_ns = int(epoch.timestamp() * 1e9)
    count = 0
    with McapRecorder(path) as recorder:
        topics = {kind: telemetry.key(satellite, kind) for kind in telemetry.KINDS}
        for i in range(len(records)):
            messages = step_messages(records, i, satellite, epoch, seed)
            log_ns = epoch_ns + int(round(messages["sensors"]["t_s"] * 1e9))
            for kind, message in messages.items():
                recorder.write(topics[kind], kind, telemetry.encode(message), log_ns,
                               message["sequence"])
                count += 1
            if progress is not None:
                progress(1)
    return count


def read_messages(path: str | Path) -> Iterator[tuple[str, str, bytes, int]]:
    """(topic, schema name, payload bytes, log time ns) of every message, in log-time order.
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
            messages = reader.iter_messages(log_time_order=True)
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
