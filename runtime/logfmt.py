"""Structured log lines (logfmt: ``ts=... proc=... level=... event=... key=value``) on stderr."""

from __future__ import annotations

import contextlib
import logging
import sys
import time
from collections.abc import Iterator
from typing import Any, TextIO


def _fmt(value: Any) -> str:
    text = f"{value:.6g}" if isinstance(value, float) else str(value)
    return f'"{text}"' if (" " in text or "=" in text or not text) else text


#: Levels in order; a logger writes its :attr:`StructuredLogger.min_level` and above.
LEVELS = ("info", "warning", "error")


class StructuredLogger:
    """A tiny logfmt logger: one line per event, machine- and human-readable.

    ``min_level`` (one of :data:`LEVELS`, default ``"info"``) drops lines below it, e.g.
    for a daemon's code run inside another tool (``bench/reference_loop.py``).
    """

    def __init__(self, proc: str, stream: TextIO | None = None, min_level: str = "info") -> None:
        self.proc = proc
        self.stream = stream
        self.min_level = min_level

    @contextlib.contextmanager
    def at_least(self, level: str) -> Iterator[None]:
        """Within the block, write only ``level`` and above (restored afterwards)."""
        if level not in LEVELS:
            raise ValueError(f"log level {level!r}; allowed: {', '.join(LEVELS)}")
        old, self.min_level = self.min_level, level
        try:
            yield
        finally:
            self.min_level = old

    def _emit(self, level: str, event: str, fields: dict[str, Any]) -> None:
        if LEVELS.index(level) < LEVELS.index(self.min_level):
            return
        # mono: CLOCK_MONOTONIC, comparable between processes on one machine (fault timing).
        parts = [f"ts={time.time():.6f}", f"mono={time.monotonic():.6f}", f"proc={self.proc}",
                 f"level={level}", f"event={event}"]
        parts += [f"{k}={_fmt(v)}" for k, v in fields.items()]
        stream = self.stream or sys.stderr
        try:
            stream.write(" ".join(parts) + "\n")
            stream.flush()
        except (OSError, ValueError):  # a closed pipe must not kill a safety loop
            pass

    def info(self, event: str, **fields: Any) -> None:
        self._emit("info", event, fields)

    def warning(self, event: str, **fields: Any) -> None:
        self._emit("warning", event, fields)

    def error(self, event: str, **fields: Any) -> None:
        self._emit("error", event, fields)


def parse_line(line: str) -> dict[str, str]:
    """Fields of one logfmt line (quoted values unquoted); {} for a line that is not logfmt."""
    import shlex

    try:
        parts = shlex.split(line)
    except ValueError:
        return {}
    out = {}
    for part in parts:
        key, sep, value = part.partition("=")
        if not sep:
            return {}
        out[key] = value
    return out if "event" in out else {}


def get_logger(proc: str) -> StructuredLogger:
    """Logger for process ``proc``."""
    return StructuredLogger(proc)


class LogfmtHandler(logging.Handler):
    """A ``logging`` handler that writes records as logfmt lines of process ``proc``.

    So the rate-limited warnings of the codec and the controller core come out in the same
    structured form as the daemons' own events (``event=log``, ``logger=...``, ``msg=...``).
    """

    LEVELS = {"WARNING": "warning", "ERROR": "error", "CRITICAL": "error"}

    def __init__(self, proc: str) -> None:
        super().__init__()
        self.logger = StructuredLogger(proc)

    def emit(self, record: logging.LogRecord) -> None:
        self.logger._emit(self.LEVELS.get(record.levelname, "info"), "log",
                          {"logger": record.name, "msg": record.getMessage()})


def install_logging(proc: str, level: int | None = None) -> None:
    """Route the ``logging`` records of this process to logfmt lines on stderr."""
    root = logging.getLogger()
    root.handlers[:] = [LogfmtHandler(proc)]
    root.setLevel(logging.INFO if level is None else level)
