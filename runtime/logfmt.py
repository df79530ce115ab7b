"""One logging API: stdlib ``logging`` underneath, structured events on top, logfmt lines on stderr.

A process's own events go through :class:`EventLogger` (``log.info(event, **fields)``);
any other module logs with ``logging.getLogger(__name__)`` as usual. Both become
``logging`` records, and :class:`LogfmtFormatter` writes each as one line
``ts=... mono=... proc=... level=... event=... key=value ...`` that
:func:`parse_line` reads back (the bench's runner and the fault tests read the daemons'
logs so). Events are written from import on; :func:`install_logging` routes the other
records of a process there too.
"""

from __future__ import annotations

import contextlib
import logging
import shlex
import sys
import time
from collections.abc import Iterator
from typing import Any

#: Levels in order; an event logger writes its :attr:`EventLogger.min_level` and above.
LEVELS: dict[str, int] = {"info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}

#: Parent of every event logger in the ``logging`` tree.
EVENT_LOGGER_PREFIX = "sbds."


def _fmt(value: Any) -> str:
    text = f"{value:.6g}" if isinstance(value, float) else str(value)
    return f'"{text}"' if (" " in text or "=" in text or not text) else text


def _level_name(levelno: int) -> str:
    return "error" if levelno >= logging.ERROR else "warning" if levelno >= logging.WARNING else "info"


class LogfmtFormatter(logging.Formatter):
    """A record as one logfmt line of process ``proc``.

    An event's record carries ``event`` and ``fields`` (see :class:`EventLogger`); any
    other record becomes ``event=log logger=<name> msg=<message>``. ``mono`` is
    CLOCK_MONOTONIC, comparable between processes on one machine (fault timing).
    """

    def __init__(self, proc: str) -> None:
        super().__init__()
        self.proc = proc

    def format(self, record: logging.LogRecord) -> str:
        event = getattr(record, "event", None)
        fields = getattr(record, "fields", None) if event is not None else None
        if event is None:
            event, fields = "log", {"logger": record.name, "msg": record.getMessage()}
        parts = [f"ts={record.created:.6f}", f"mono={getattr(record, 'mono', time.monotonic()):.6f}",
                 f"proc={getattr(record, 'proc', self.proc)}", f"level={_level_name(record.levelno)}",
                 f"event={event}"]
        parts += [f"{k}={_fmt(v)}" for k, v in (fields or {}).items()]
        return " ".join(parts)


class LogfmtHandler(logging.Handler):
    """Writes records as logfmt lines on stderr, looked up at each write (so a redirected stderr is
    followed). A write that fails is dropped: a closed pipe must not kill a safety loop."""

    def __init__(self, proc: str) -> None:
        super().__init__()
        self.setFormatter(LogfmtFormatter(proc))

    def emit(self, record: logging.LogRecord) -> None:
        try:
            sys.stderr.write(self.format(record) + "\n")
            sys.stderr.flush()
        except (OSError, ValueError):
            pass


class EventLogger:
    """Structured events of process ``proc``: ``log.info("start", law="skyhook", rate_hz=500.0)``.

    Each event is a ``logging`` record of logger ``sbds.<proc>``, which writes its own
    logfmt lines (it does not propagate, so an installed root handler does not repeat them).

    Parameters
    ----------
    proc : str
        The ``proc`` field of its lines.
    """

    def __init__(self, proc: str) -> None:
        self.proc = proc
        self.logger = logging.getLogger(EVENT_LOGGER_PREFIX + proc)
        if not self.logger.handlers:
            self.logger.addHandler(LogfmtHandler(proc))
            self.logger.setLevel(logging.INFO)
            self.logger.propagate = False

    @property
    def min_level(self) -> str:
        """Lowest level written, one of :data:`LEVELS`."""
        return _level_name(self.logger.level)

    @contextlib.contextmanager
    def at_least(self, level: str) -> Iterator[None]:
        """Within the block, write only ``level`` and above (restored afterwards), e.g. for a
        daemon's code run inside another tool (``bench/reference_loop.py``).

        Raises
        ------
        ValueError
            ``level`` is not one of :data:`LEVELS`.
        """
        if level not in LEVELS:
            raise ValueError(f"log level {level!r}; allowed: {', '.join(LEVELS)}")
        old = self.logger.level
        self.logger.setLevel(LEVELS[level])
        try:
            yield
        finally:
            self.logger.setLevel(old)

    def _event(self, level: int, event: str, fields: dict[str, Any]) -> None:
        if self.logger.isEnabledFor(level):
            self.logger.log(level, event, extra={"event": event, "fields": fields, "mono": time.monotonic(),
                                                 "proc": self.proc})

    def info(self, event: str, **fields: Any) -> None:
        """An event at level info."""
        self._event(logging.INFO, event, fields)

    def warning(self, event: str, **fields: Any) -> None:
        """An event at level warning."""
        self._event(logging.WARNING, event, fields)

    def error(self, event: str, **fields: Any) -> None:
        """An event at level error."""
        self._event(logging.ERROR, event, fields)


def get_logger(proc: str) -> EventLogger:
    """The event logger of process ``proc``."""
    return EventLogger(proc)


def install_logging(proc: str, level: int | None = None) -> None:
    """Route the other ``logging`` records of this process to logfmt lines of ``proc`` on stderr."""
    root = logging.getLogger()
    root.handlers[:] = [LogfmtHandler(proc)]
    root.setLevel(logging.INFO if level is None else level)


def parse_line(line: str) -> dict[str, str]:
    """Fields of one logfmt line (quoted values unquoted); {} for a line that is not logfmt."""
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


__all__ = ["EventLogger", "LEVELS", "LogfmtFormatter", "LogfmtHandler", "get_logger", "install_logging",
           "parse_line"]
