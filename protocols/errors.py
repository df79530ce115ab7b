"""One exception root for the project, with stdlib mix-ins so callers may catch either."""

from __future__ import annotations


class SbdsError(Exception):
    """Root of every error this project raises on purpose."""


class ConfigError(SbdsError, ValueError):
    """A configuration, parameter or campaign value is wrong.

    Parameters
    ----------
    message : str
        What is wrong and what is allowed, in one line.
    file : str, optional
        The file the value came from.
    key : str, optional
        The dotted key of the value.
    line : int, optional
        The line in ``file`` where the key stands, when known.
    """

    def __init__(self, message: str, *, file: str | None = None, key: str | None = None,
                 line: int | None = None) -> None:
        self.message = message
        self.file = file
        self.key = key
        self.line = line
        super().__init__(str(self))

    def __str__(self) -> str:
        where = ""
        if self.file:
            where = f"{self.file}"
            if self.line is not None:
                where += f":{self.line}"
            where += ": "
        if self.key:
            where += f"{self.key}: "
        return f"{where}{self.message}"


class BusUnavailableError(SbdsError, OSError):
    """The requested CAN bus cannot be opened."""


class RecordError(SbdsError, ValueError):
    """A recording or stream is damaged (torn tail, bad CRC, oversized record)."""


class StreamError(SbdsError, IOError):
    """An instrument stream (rig or DAQ link) misbehaved: gap, CRC error, timeout."""
