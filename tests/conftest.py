"""Shared fixtures: every test must leave no thread, child process, open bus or replaced
signal handler behind."""

from __future__ import annotations

import multiprocessing
import signal
import threading
import time

import pytest


def _children() -> set[int]:
    try:
        import os
        pid = os.getpid()
        with open(f"/proc/{pid}/task/{pid}/children") as fh:
            return {int(p) for p in fh.read().split()}
    except OSError:
        return set()


@pytest.fixture(autouse=True)
def no_leaks(request: pytest.FixtureRequest):
    """Fail a test that leaks a thread or a child process."""
    # The session's loopback bridge (tests/buses.py) starts lazily, for the first test on
    # the remote bus; start it before the snapshot so it is not this test's child.
    callspec = getattr(request.node, "callspec", None)
    if callspec is not None and callspec.params.get("bus_spec") == "remote":
        request.getfixturevalue("remote_bridge")
    threads_before = set(threading.enumerate())
    children_before = _children()
    yield
    # Give just-stopped threads a moment to finish joining; bounded.
    deadline = time.monotonic() + 2.0
    while True:
        leaked = [t for t in threading.enumerate() if t not in threads_before and t.is_alive()]
        kids = _children() - children_before
        for p in multiprocessing.active_children():
            kids.discard(p.pid)
        if (not leaked and not kids) or time.monotonic() > deadline:
            break
        threading.Event().wait(0.02)
    assert not leaked, f"leaked threads: {[t.name for t in leaked]}"
    assert not kids, f"leaked child processes: {sorted(kids)}"


# --- bus leak check -------------------------------------------------------------------
# Every python-can bus created in a test must be shut down by it (BusABC.shutdown is
# idempotent; buses are context managers). Creation is tracked by wrapping
# BusABC.__init__ once for the session.

import weakref  # noqa: E402

import can  # noqa: E402

_live_buses: "weakref.WeakSet[can.BusABC]" = weakref.WeakSet()
_bus_init = can.BusABC.__init__


def _tracking_bus_init(self, *args, **kwargs):  # type: ignore[no-untyped-def]
    _bus_init(self, *args, **kwargs)
    _live_buses.add(self)


can.BusABC.__init__ = _tracking_bus_init  # type: ignore[method-assign]


@pytest.fixture(autouse=True)
def no_bus_leaks():
    """Fail a test that leaves a python-can bus open (and close it for the next test)."""
    before = set(_live_buses)
    yield
    leaked = [b for b in list(_live_buses) if b not in before and not getattr(b, "_is_shutdown", True)]
    for bus in leaked:
        bus.shutdown()
    assert not leaked, f"buses not shut down: {[type(b).__name__ + ' ' + str(b.channel_info) for b in leaked]}"


# --- signal handler leak check -----------------------------------------------------------
# An in-process CLI run (main(argv)) installs SIGTERM/SIGINT handlers for its stop flag;
# left in place, the next test's Ctrl-C sets a dead flag instead of stopping pytest.

#: Every signal a handler can be installed for.
_CATCHABLE = sorted(set(signal.valid_signals()) - {signal.SIGKILL, signal.SIGSTOP})


def _handlers() -> dict[int, object]:
    return {sig: signal.getsignal(sig) for sig in _CATCHABLE}


@pytest.fixture(autouse=True)
def no_signal_handler_leaks():
    """Fail a test that leaves a signal handler other than it found (and put it back)."""
    before = _handlers()
    yield
    changed = {sig: handler for sig, handler in _handlers().items() if handler is not before[sig]}
    for sig in changed:
        signal.signal(sig, before[sig])  # type: ignore[arg-type]
    assert not changed, f"signal handlers left replaced: {[signal.Signals(s).name for s in changed]}"
