"""Logging of the fdir processes: every record one line on stderr, human-readable by default,
or one JSON object a line (time in ISO-8601 UTC, level, logger, message and the record's
`extra` fields) for a log collector."""

from __future__ import annotations

import json
import logging
import sys
import time
from datetime import datetime, timezone

FORMATS = ("text", "json")

# the attributes every LogRecord has; whatever else a record carries came from `extra=`
_STANDARD = set(vars(logging.LogRecord("", logging.INFO, "", 0, "", (), None))) | {
    "message", "asctime", "taskName", "color_message"}


def _utc(created: float) -> str:
    return datetime.fromtimestamp(created, timezone.utc).isoformat(
        timespec="milliseconds").replace("+00:00", "Z")


class JsonFormatter(logging.Formatter):
    """One JSON object a record; a traceback goes in "exception" as one string."""

    def format(self, record: logging.LogRecord) -> str:
        entry = {"time": _utc(record.created), "level": record.levelname,
                 "logger": record.name, "message": record.getMessage()}
        entry.update({k: v for k, v in vars(record).items() if k not in _STANDARD})
        if record.exc_info:
            entry["exception"] = self.formatException(record.exc_info)
        return json.dumps(entry, default=str)


class TextFormatter(logging.Formatter):
    """`time level logger: message`, time in UTC (the `extra` fields are for JSON; a message
    says what they hold in words)."""

    def format(self, record: logging.LogRecord) -> str:
        line = f"{_utc(record.created)} {record.levelname} {record.name}: {record.getMessage()}"
        if record.exc_info:
            line += "\n" + self.formatException(record.exc_info)
        return line


def package_version() -> str:
    """The installed fdir's version, which every process's start line gives."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("fdir")
    except PackageNotFoundError:
        return "unknown (not installed)"


def configure(fmt: str = "text", level: int = logging.INFO) -> None:
    """The root logger writes every record at `level` or above to stderr in `fmt` (text or
    json), replacing any handler it had."""
    if fmt not in FORMATS:
        raise ValueError(f"log format must be one of {', '.join(FORMATS)}")
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter() if fmt == "json" else TextFormatter())
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level)


def add_argument(parser) -> None:
    parser.add_argument("--log-format", choices=FORMATS, default="text",
                        help="log lines on stderr: text for people, json (one object a line) "
                             "for a log collector")


class Throttle:
    """One line a key every `interval_s`, with the count held back since: a condition repeated
    many times a second (a command no estimator answers, sent again and again) logs a line
    now and then, not a flood."""

    def __init__(self, interval_s: float = 10.0, clock=time.monotonic):
        self.interval_s, self.clock = interval_s, clock
        self._last: dict = {}  # key -> (when its last line went out, lines held back since)

    def __call__(self, key) -> int | None:
        """None: hold this line back; else the number held back since the key's last line."""
        now = self.clock()
        last = self._last.get(key)
        if last is not None and now - last[0] < self.interval_s:
            self._last[key] = (last[0], last[1] + 1)
            return None
        self._last[key] = (now, 0)
        return 0 if last is None else last[1]
