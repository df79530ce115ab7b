"""Real-time measures for a daemon: SCHED_FIFO, mlockall, gc.freeze (RELIABILITY.md).

Shared by ``sbds-controller`` and ``sbds-firmware``. :func:`realtime_setup`
(``--realtime-setup``) tries the measures that need permissions and reports each; nothing
there raises. :func:`startup_heap_frozen` needs none, and every daemon loop runs inside
it: a full collection of a heap the size of the start-up imports stalls a loop for many
periods.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import dataclasses
import gc
import os
from collections.abc import Callable, Iterator

#: SCHED_FIFO priority of the controller (1..99; cyclictest uses 80-99, a daemon beside
#: other real-time work should stay in the middle).
DEFAULT_FIFO_PRIORITY = 50
#: The firmware's, below the controller's: on a shared machine the control loop's
#: deadlines come first; the plant only has to keep up on average.
FIRMWARE_FIFO_PRIORITY = 40

#: The loopback bridge's, between the two: it plays the CAN hardware, which a slow plant
#: must not hold up (a starved relay queues frames for every client).
BRIDGE_FIFO_PRIORITY = 45

# Linux values of <sys/mman.h> (ctypes has no header access).
_MCL_CURRENT = 1
_MCL_FUTURE = 2


@dataclasses.dataclass(frozen=True)
class RealtimeItem:
    """Outcome of one real-time measure: applied or not, and why."""

    name: str
    applied: bool
    detail: str


@dataclasses.dataclass(frozen=True)
class RealtimeReport:
    """What :func:`realtime_setup` did (for the log and the run report)."""

    items: tuple[RealtimeItem, ...]

    def lines(self) -> list[str]:
        """One human-readable line per measure."""
        return [f"{i.name}: {'applied' if i.applied else 'not applied'} ({i.detail})" for i in self.items]


def _libc_mlockall(flags: int) -> int:
    libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
    if libc.mlockall(flags) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))
    return 0


def _memlock_unlimited() -> bool:
    try:
        import resource
        soft, _hard = resource.getrlimit(resource.RLIMIT_MEMLOCK)
        return soft == resource.RLIM_INFINITY
    except (ImportError, OSError, AttributeError):
        return False


def realtime_setup(*, fifo_priority: int | None = DEFAULT_FIFO_PRIORITY, lock_memory: bool = True,
                   freeze_gc: bool = True,
                   sched_setscheduler: Callable[[int, int, object], object] | None = None,
                   mlockall: Callable[[int], object] = _libc_mlockall,
                   gc_freeze: Callable[[], object] = gc.freeze,
                   memlock_unlimited: Callable[[], bool] = _memlock_unlimited,
                   is_root: Callable[[], bool] = lambda: os.geteuid() == 0) -> RealtimeReport:
    """Try SCHED_FIFO, mlockall and gc.freeze() for the calling process; never fail.

    Each measure is attempted only where the platform offers it and reported either way;
    a refusal (no CAP_SYS_NICE, RLIMIT_MEMLOCK, container) is a line in the report, not
    an error: both daemons are soft real-time and run without them.

    Parameters
    ----------
    fifo_priority : int or None
        SCHED_FIFO priority (1..99); None skips the scheduler change.
    lock_memory : bool
        Try ``mlockall(MCL_CURRENT | MCL_FUTURE)``.
    freeze_gc : bool
        Call ``gc.freeze()`` (moves the startup heap out of the collector's sight, so
        collections in the loop scan only what the loop allocates).
    sched_setscheduler, mlockall, gc_freeze, memlock_unlimited, is_root : callable
        The system calls, injectable so tests never change the test process.

    Returns
    -------
    RealtimeReport
        One item per measure.
    """
    items: list[RealtimeItem] = []
    if fifo_priority is not None:
        setter = sched_setscheduler or getattr(os, "sched_setscheduler", None)
        policy = getattr(os, "SCHED_FIFO", None)
        if setter is None or policy is None:
            items.append(RealtimeItem("SCHED_FIFO", False, "not offered by this platform"))
        else:
            try:
                setter(0, policy, os.sched_param(fifo_priority))
                items.append(RealtimeItem("SCHED_FIFO", True, f"priority {fifo_priority}"))
            except (OSError, ValueError, AttributeError) as exc:
                items.append(RealtimeItem("SCHED_FIFO", False, str(exc)))
    if lock_memory:
        # With a finite RLIMIT_MEMLOCK a successful MCL_FUTURE makes every later
        # allocation past the limit fail (MemoryError mid-run): only lock when the
        # limit cannot bite.
        if not (is_root() or memlock_unlimited()):
            items.append(RealtimeItem("mlockall", False, "RLIMIT_MEMLOCK is finite and not root: skipped"))
        else:
            try:
                mlockall(_MCL_CURRENT | _MCL_FUTURE)
                items.append(RealtimeItem("mlockall", True, "MCL_CURRENT | MCL_FUTURE"))
            except (OSError, AttributeError, TypeError) as exc:
                items.append(RealtimeItem("mlockall", False, str(exc)))
    if freeze_gc:
        try:
            gc_freeze()
            items.append(RealtimeItem("gc.freeze", True, "startup objects frozen"))
        except (AttributeError, RuntimeError) as exc:
            items.append(RealtimeItem("gc.freeze", False, str(exc)))
    return RealtimeReport(tuple(items))


@contextlib.contextmanager
def startup_heap_frozen() -> Iterator[int]:
    """Collect once, then keep every object alive now out of the collector's sight
    (``gc.freeze``) for the block; unfreeze on the way out.

    A daemon's start-up (numpy, scipy, cantools, the DBC, the codec) leaves tens of
    thousands of tracked objects and a full collection walks all of them: many periods of
    a 1-2 ms loop (``scripts/bench_soak.py`` prints what one costs). The controller's
    periodic full collection so outlasted its sensor timeout and restarted the estimator
    (PASSIVE for the warm-up), and a firmware's automatic one could land inside a watchdog
    window. Frozen, a collection sees only what the loop allocated.

    Yields
    ------
    int
        Objects frozen (``gc.get_freeze_count()`` after the freeze).
    """
    gc.collect()
    gc.freeze()
    try:
        yield gc.get_freeze_count()
    finally:
        # Objects frozen before (realtime_setup's freeze) thaw too: at a daemon's exit that
        # is moot, and an in-process caller (a test) gets its heap back as the collector had it.
        gc.unfreeze()
