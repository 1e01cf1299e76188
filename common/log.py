"""Structured logging for every service.

One line per event: ``date time level service message key=value ...`` (or
one JSON object per line with ``--log-format json``). Extra context goes in
``extra={"fields": {...}}``; :class:`RateLimitedLog` keeps a flood of bad input
from flooding the log.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
import time
from typing import Mapping

_FMT_TIME = "%Y-%m-%d %H:%M:%S"
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")
LOG_FORMATS = ("text", "json")


class _TextFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        ts = time.strftime(_FMT_TIME, time.localtime(record.created)) + f".{int(record.msecs):03d}"
        line = f"{ts} {record.levelname:<7} {record.name}: {record.getMessage()}"
        fields = getattr(record, "fields", None)
        if fields:
            line += " " + " ".join(f"{k}={v}" for k, v in fields.items())
        if record.exc_info:
            line += "\n" + self.formatException(record.exc_info)
        return line


class _JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        obj = {
            "t": round(record.created, 3),
            "level": record.levelname,
            "logger": record.name,
            "msg": record.getMessage(),
        }
        obj.update(getattr(record, "fields", None) or {})
        if record.exc_info:
            obj["exc"] = self.formatException(record.exc_info)
        return json.dumps(obj, default=str)


def add_log_arguments(parser: argparse.ArgumentParser, *, formats: bool = True) -> None:
    """``--log-level`` (and ``--log-format``); resolve them with :func:`log_options`."""
    g = parser.add_argument_group("logging")
    g.add_argument(
        "--log-level", type=str.upper, choices=LOG_LEVELS, metavar="{" + ",".join(LOG_LEVELS) + "}",
        help="log level (default: INFO, or $REFLEXNAV_LOG_LEVEL)",
    )
    if formats:
        g.add_argument(
            "--log-format", choices=LOG_FORMATS, help="one line of text or one JSON object per event (default: text, or $REFLEXNAV_LOG_FORMAT)"
        )


def log_options(args: argparse.Namespace, env: Mapping[str, str] | None = None) -> tuple[str, str]:
    """(level, format) from the flags over ``REFLEXNAV_LOG_LEVEL``/``REFLEXNAV_LOG_FORMAT``; ValueError names the variable."""
    env = os.environ if env is None else env
    level = getattr(args, "log_level", None)
    if level is None:
        raw = env.get("REFLEXNAV_LOG_LEVEL", "INFO")
        level = raw.strip().upper()
        if level not in LOG_LEVELS:
            raise ValueError(f"environment variable REFLEXNAV_LOG_LEVEL={raw!r}: expected one of {', '.join(LOG_LEVELS)}")
    fmt = getattr(args, "log_format", None)
    if fmt is None:
        fmt = env.get("REFLEXNAV_LOG_FORMAT", "text").strip().lower()
        if fmt not in LOG_FORMATS:
            raise ValueError(f"environment variable REFLEXNAV_LOG_FORMAT={fmt!r}: expected one of {', '.join(LOG_FORMATS)}")
    return level, fmt


#: Set when the log is not a terminal (`reflexnav up`'s prefixed output, a container's log): no colour codes from
#: zenoh's own log, no progress bars from the model hub's downloads and transformers' loading, which would
#: garble line-by-line output. A value already set wins.
PLAIN_OUTPUT_ENV = {"NO_COLOR": "1", "HF_HUB_DISABLE_PROGRESS_BARS": "1", "TQDM_DISABLE": "1"}


def setup_logging(level: str = "INFO", fmt: str = "text") -> None:
    """Configure the root logger once, at a process's edge (``__main__``), before any heavy import."""
    if fmt not in ("text", "json"):
        raise ValueError(f"log format must be 'text' or 'json', got {fmt!r}")
    if not sys.stderr.isatty():
        for name, value in PLAIN_OUTPUT_ENV.items():
            os.environ.setdefault(name, value)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_JsonFormatter() if fmt == "json" else _TextFormatter())
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())


class RateLimitedLog:
    """Log a recurring problem at most once per ``interval_s`` per topic.

    The first occurrence is logged at once; later ones within the interval are
    counted and the count is reported with the next line. Thread-safe: zenoh
    callbacks call it from zenoh's threads.
    """

    def __init__(self, logger: logging.Logger, interval_s: float = 5.0) -> None:
        self._logger = logger
        self._interval_s = interval_s
        self._lock = threading.Lock()
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warning(self, topic: str, message: str, **fields: object) -> bool:
        return self.log(logging.WARNING, topic, message, **fields)

    def info(self, topic: str, message: str, **fields: object) -> bool:
        return self.log(logging.INFO, topic, message, **fields)

    def log(self, level: int, topic: str, message: str, **fields: object) -> bool:
        """Log ``message`` unless ``topic`` was logged recently; True if logged."""
        now = time.monotonic()
        with self._lock:
            last = self._last.get(topic)
            if last is not None and now - last < self._interval_s:
                self._suppressed[topic] = self._suppressed.get(topic, 0) + 1
                return False
            self._last[topic] = now
            suppressed = self._suppressed.pop(topic, 0)
        if suppressed:
            fields["suppressed"] = suppressed
        self._logger.log(level, message, extra={"fields": fields})
        return True
