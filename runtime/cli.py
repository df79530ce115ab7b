"""What every console script shares: one-line errors with exit code 2, ``--debug``, and
the stop flag SIGTERM/SIGINT set for the daemons' loops."""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from protocols.errors import SbdsError

EXIT_USAGE = 2


class ArgumentParser(argparse.ArgumentParser):
    """argparse that ends bad usage in one line and exit code 2 (no usage dump)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def list_of(name: str, kind: Callable[[str], Any], allowed: str,
            ok: Callable[[Any], bool]) -> Callable[[str], tuple[Any, ...]]:
    """An argparse type: a comma-separated list of ``kind``, none empty, each passing ``ok``."""
    def conv(text: str) -> tuple[Any, ...]:
        try:
            values = tuple(kind(x) for x in text.split(",") if x.strip())
        except ValueError:
            values = ()
        if not values or not all(ok(v) for v in values):
            raise argparse.ArgumentTypeError(f"{name} must be comma-separated {allowed}, got {text!r}")
        return values
    return conv


def add_debug_argument(parser: argparse.ArgumentParser) -> None:
    """Add ``--debug`` (show tracebacks instead of one-line errors)."""
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")


def run_main(body: Callable[[argparse.Namespace], int | None], parser: argparse.ArgumentParser,
             argv: Sequence[str] | None) -> int:
    """Parse ``argv``, run ``body`` and turn user errors into one line and exit code 2.

    Parameters
    ----------
    body : callable
        Receives the parsed namespace; returns an exit code or None for 0.
    parser : argparse.ArgumentParser
        The parser; should have ``--debug`` (see :func:`add_debug_argument`).
    argv : sequence of str, optional
        Arguments without the program name; ``sys.argv[1:]`` when None.

    Returns
    -------
    int
        The exit code.
    """
    args = parser.parse_args(argv)
    try:
        code = body(args)
    except (SbdsError, FileNotFoundError, FileExistsError, IsADirectoryError, NotADirectoryError, PermissionError) as exc:
        if getattr(args, "debug", False):
            raise
        name = type(exc).__name__ if not isinstance(exc, SbdsError) else "error"
        text = str(exc) if isinstance(exc, SbdsError) else f"{name}: {exc}"
        print(f"{parser.prog}: {text}".splitlines()[0], file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted", file=sys.stderr)
        return 130
    return int(code or 0)


class StopFlag:
    """Set when a stop was asked for (SIGTERM/SIGINT while :func:`stop_on_signals` holds
    it); the daemons' loops check :attr:`requested` once per period."""

    def __init__(self) -> None:
        self.requested = False

    def __call__(self, signum: int = 0, frame: Any = None) -> None:
        self.requested = True


@contextlib.contextmanager
def stop_on_signals(signals: Sequence[int] = (signal.SIGTERM, signal.SIGINT)) -> Iterator[StopFlag]:
    """A :class:`StopFlag` set by ``signals`` within the block; the previous handlers are
    restored on the way out, whatever ends the block (an in-process caller, a test runner,
    keeps its own handlers)."""
    stop = StopFlag()
    previous = {sig: signal.signal(sig, stop) for sig in signals}
    try:
        yield stop
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def add_parent_watch_argument(parser: argparse.ArgumentParser) -> None:
    """Add ``--exit-with-parent``: stop when standard input closes (see :func:`watch_parent`)."""
    parser.add_argument("--exit-with-parent", action="store_true",
                        help="stop (as on SIGTERM) when standard input closes: the parent that "
                             "started this process with a pipe on stdin has gone")


def watch_parent(stop: StopFlag) -> threading.Thread:
    """Set ``stop`` once standard input reaches end of file.

    A launcher that starts a daemon with a pipe on its stdin and never writes to it holds
    the write end; when the launcher dies (SIGKILL included: a Dask worker killed mid-test)
    the kernel closes it and the daemon stops as on SIGTERM, commanding PASSIVE on its way
    out, instead of being left behind as an orphan.
    """

    def wait_for_eof() -> None:
        # os.read on the descriptor, not sys.stdin.buffer: a daemon thread blocked inside the
        # buffered reader holds its lock, and the interpreter aborts at exit when it cannot
        # take it ("Fatal Python error: _enter_buffered_busy", exit code -6).
        try:
            while os.read(sys.stdin.fileno(), 4096):
                pass
        except (OSError, ValueError):
            pass
        stop()

    thread = threading.Thread(target=wait_for_eof, name="parent-watch", daemon=True)
    thread.start()
    return thread
