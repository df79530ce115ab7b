"""Shared fixtures: every test must leave no thread or child process behind."""

from __future__ import annotations

import multiprocessing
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
def no_leaks():
    """Fail a test that leaks a thread or a child process."""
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
