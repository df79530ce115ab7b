"""Log at most one record per kind and interval: the receive path's drop log.

RELIABILITY.md: bad frames are counted, logged at a rate limit and dropped. A flood of
bad frames must not turn into a flood of log lines (or of the time spent writing them).
"""

from __future__ import annotations

import collections
import logging
import time
from collections.abc import Callable
from typing import Any


class RateLimitedLog:
    """Log at most one record per key and interval; count what it suppressed.

    Parameters
    ----------
    log : logging.Logger
        Where records go.
    interval_s : float
        Minimum time between two records of the same key.
    clock : callable
        Monotonic time source in seconds (injected for tests).
    """

    def __init__(self, log: logging.Logger, *, interval_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.log = log
        self.interval_s = interval_s
        self.clock = clock
        self._last_s: dict[str, float] = {}
        self.suppressed: collections.Counter[str] = collections.Counter()

    def __call__(self, key: str, level: int, msg: str, *args: Any) -> bool:
        """Log ``msg % args`` under ``key`` unless one was logged within ``interval_s``.

        Returns
        -------
        bool
            True when the record was emitted.
        """
        now = self.clock()
        last = self._last_s.get(key)
        if last is not None and now - last < self.interval_s:
            self.suppressed[key] += 1
            return False
        self._last_s[key] = now
        skipped = self.suppressed.pop(key, 0)
        if skipped:
            msg = f"{msg} ({skipped} similar suppressed)"
        self.log.log(level, msg, *args)
        return True
