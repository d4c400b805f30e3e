"""`fdir record` and `fdir replay`: every `fdir/@v1/**` message to an MCAP file with its
schema, and back onto Zenoh byte for byte with the original relative timing (or as fast as
possible)."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import zenoh

from fdir import telemetry

from .diagnose import REPLAY_ROLE
from .health import ENDED_ROLE
from .mcap_io import McapError, McapRecorder, read_messages, scan


CHUNK_S = 1.0
"""A recording's chunk holds the messages of this long at most: written and flushed to the
operating system as it completes, so a recorder killed (SIGKILL, power) loses the messages of
the last chunk_s or so, and the file reads as truncated (read_messages)."""


class Recorder:
    """Subscribes to `fdir/@v1/**` and writes each message as it arrives (log time = arrival,
    wall clock), a chunk every `chunk_s` (McapRecorder writes one sooner if 1 MiB waits).
    `close` finishes the file (summary and footer)."""

    def __init__(self, session: zenoh.Session, path: str | Path, chunk_s: float = CHUNK_S):
        self._lock = threading.Lock()
        self._file = McapRecorder(path)
        self.count = 0
        self._closing = threading.Event()
        self._flusher = threading.Thread(target=self._flush_every, args=(chunk_s,),
                                         name="record-flush", daemon=True)
        self._flusher.start()
        self._sub = session.declare_subscriber(f"fdir/@{telemetry.VERSION}/**", self._on_sample)
        # declared after the subscriber, so a lock-step satellite that waits for it
        # (`--wait-for record`) misses nothing
        self._token = session.liveliness().declare_token(
            telemetry.process_liveliness_key("record", telemetry.new_session()))

    def _flush_every(self, chunk_s: float):
        while not self._closing.wait(chunk_s):
            with self._lock:
                if self._file is not None:
                    self._file.flush()

    def _on_sample(self, sample: zenoh.Sample):
        key = str(sample.key_expr)
        parsed = telemetry.parse_key(key)
        if parsed is None:
            return
        with self._lock:
            if self._file is None:
                return
            self._file.write(key, parsed[1], sample.payload.to_bytes(), time.time_ns(), self.count)
            self.count += 1

    def close(self):
        self._token.undeclare()
        self._sub.undeclare()
        self._closing.set()
        self._flusher.join()
        with self._lock:
            if self._file is not None:
                self._file.close()
                self._file = None


class Replayer:
    """A publisher for every topic of a recorded file, declared before the first message, so
    that whether anyone subscribes can be asked first. While it lives, each satellite of the
    file has a `replay` liveliness token (fdir/@v1/<satellite>/alive/replay): a diagnosis
    records the commands it decides on replayed telemetry but sends none (no estimator can
    apply them to a recorded pass). At the end of a replay each satellite's `ended` token is
    declared, as a satellite process does at the end of its scenario, so the diagnosis takes
    the silence that follows as the pass's end, not as a telemetry gap."""

    def __init__(self, session: zenoh.Session, topics):
        self._session = session
        self._publishers = {t: session.declare_publisher(
            t, congestion_control=zenoh.CongestionControl.BLOCK) for t in topics}
        self.satellites = sorted({telemetry.parse_key(t)[0] for t in topics})
        self._tokens = [self._declare(satellite, REPLAY_ROLE) for satellite in self.satellites]

    def _declare(self, satellite: str, role: str):
        return self._session.liveliness().declare_token(telemetry.liveliness_key(satellite, role))

    def matched(self) -> list[str]:
        """The topics that at least one subscriber somewhere matches."""
        return sorted(t for t, p in self._publishers.items() if p.matching_status.matching)

    def run(self, path: str | Path, speed: float | None = None) -> int:
        """Publish every message of the file on an fdir topic, with the recorded relative
        timing divided by `speed` (None or "max": as fast as possible), then declare the
        satellites' `ended` tokens; returns how many. A truncated file was told by `scan`,
        which gave the topics: its warning is not repeated."""
        if not self._publishers:
            raise McapError(f"{path} holds no fdir telemetry: no messages")
        speed = None if speed == "max" else speed
        first_log = None
        started = time.monotonic()
        count = 0
        for topic, _, payload, log_ns in read_messages(path, warn=False):
            publisher = self._publishers.get(topic)
            if publisher is None:  # not an fdir topic (scan left it out)
                continue
            if speed is not None:
                first_log = log_ns if first_log is None else first_log
                due = started + (log_ns - first_log) / 1e9 / speed
                time.sleep(max(0.0, due - time.monotonic()))
            publisher.put(payload)
            count += 1
        self._tokens += [self._declare(satellite, ENDED_ROLE) for satellite in self.satellites]
        return count

    def close(self):
        for token in self._tokens:
            token.undeclare()
        self._tokens.clear()
        for p in self._publishers.values():
            p.undeclare()
        self._publishers.clear()


def replay(session: zenoh.Session, path: str | Path, speed: float | None = None) -> int:
    """Publish every message of the file on its topic; `speed` None = as fast as possible."""
    replayer = Replayer(session, scan(path))
    try:
        return replayer.run(path, speed)
    finally:
        replayer.close()
