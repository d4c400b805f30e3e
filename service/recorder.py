"""`fdir record` and `fdir replay`: every `fdir/@v1/**` message to an MCAP file with its
schema, and back onto Zenoh byte for byte with the original relative timing (or as fast as
possible)."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import zenoh

from fdir import telemetry

from .mcap_io import McapRecorder, read_messages, scan


class Recorder:
    """Subscribes to `fdir/@v1/**` and writes each message as it arrives (log time = arrival,
    wall clock). `close` finishes the file (summary and footer)."""

    def __init__(self, session: zenoh.Session, path: str | Path):
        self._lock = threading.Lock()
        self._file = McapRecorder(path)
        self.count = 0
        self._sub = session.declare_subscriber(f"fdir/@{telemetry.VERSION}/**", self._on_sample)
        # declared after the subscriber, so a lock-step satellite that waits for it
        # (`--wait-for record`) misses nothing
        self._token = session.liveliness().declare_token(
            telemetry.process_liveliness_key("record", telemetry.new_session()))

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
        with self._lock:
            if self._file is not None:
                self._file.close()
                self._file = None


class Replayer:
    """A publisher for every topic of a recorded file, declared before the first message, so
    that whether anyone subscribes can be asked first."""

    def __init__(self, session: zenoh.Session, topics):
        self._publishers = {t: session.declare_publisher(
            t, congestion_control=zenoh.CongestionControl.BLOCK) for t in topics}

    def matched(self) -> list[str]:
        """The topics that at least one subscriber somewhere matches."""
        return sorted(t for t, p in self._publishers.items() if p.matching_status.matching)

    def run(self, path: str | Path, speed: float | None = None) -> int:
        """Publish every message of the file on its topic, with the recorded relative timing
        divided by `speed` (None or "max": as fast as possible); returns how many."""
        speed = None if speed == "max" else speed
        first_log = None
        started = time.monotonic()
        count = 0
        for topic, _, payload, log_ns in read_messages(path):
            if speed is not None:
                first_log = log_ns if first_log is None else first_log
                due = started + (log_ns - first_log) / 1e9 / speed
                time.sleep(max(0.0, due - time.monotonic()))
            self._publishers[topic].put(payload)
            count += 1
        return count

    def close(self):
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
