"""The fixed-rate loop clock: absolute deadlines, skipped (never caught-up) periods, stats.

Deadline ``k`` is ``t0 + k * period_s``, computed fresh every period, so neither sleep
jitter nor the work done in a period accumulates into drift (the python-can
``broadcastmanager`` idea: due time += period, never "sleep one period"). When the loop
comes back too late for one or more deadlines, those periods are counted as missed and
skipped: the next tick serves the latest deadline that has passed, so there is at most
one tick (one command) per period and never a burst to catch up.

Clock and sleep are injected (``time.monotonic``/``time.sleep`` by default), so tests
drive the scheduler with a fake clock and never sleep in wall time (RELIABILITY.md,
"Timing": function is asserted, figures are measured by benchmarks).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import numpy as np

#: Consecutive overruns after which :attr:`LoopScheduler.overrun_tripped` is set.
DEFAULT_OVERRUN_LIMIT = 5
#: On-time ticks in a row that clear a tripped overrun flag (0: latched until reset()).
DEFAULT_OVERRUN_RECOVERY_TICKS = 250
#: Ticks kept for the window statistics (20 s at 500 Hz).
DEFAULT_STATS_WINDOW = 10_000

#: A deadline this close is reached: a sleep that keeps returning early by a fraction
#: (signals, a coarse or fake clock) must not spin towards it forever [s].
RELEASE_TOLERANCE_S = 1e-9



@dataclasses.dataclass(frozen=True)
class Tick:
    """One period served by :meth:`LoopScheduler.wait_next`.

    Attributes
    ----------
    index : int
        Period index ``k`` since :meth:`LoopScheduler.start` (missed ones included).
    deadline : float
        ``t0 + index * period_s`` on the scheduler's clock [s].
    now : float
        Clock reading when the tick was released [s].
    late_s : float
        ``now - deadline`` [s]; in ``[-RELEASE_TOLERANCE_S, period_s)``.
    missed : int
        Periods skipped just before this one (their deadlines passed unserved).
    overrun : bool
        The previous step ran past this tick's first due deadline, or periods were missed.
    """

    index: int
    deadline: float
    now: float
    late_s: float
    missed: int
    overrun: bool = False


@dataclasses.dataclass(frozen=True)
class PeriodStatsSnapshot:
    """Cyclictest-style figures at one moment.

    The period error of a tick is its release time minus the first deadline that was due
    (so a tick that skipped ``m`` periods counts ``late_s + m * period_s``: the size of
    the overrun shows). ``min_s``/``avg_s``/``p99_s``/``max_s`` are over the last
    ``window`` ticks (all 0.0 before the first tick); ``max_total_s`` since reset.

    Attributes
    ----------
    ticks : int
        Ticks released since reset.
    overruns : int
        Ticks flagged as overrun since reset.
    missed : int
        Periods skipped since reset.
    window : int
        Ticks the window figures are computed over.
    min_s, avg_s, p99_s, max_s : float
        Period error figures over the window [s].
    max_total_s : float
        Largest period error since reset [s].
    """

    ticks: int
    overruns: int
    missed: int
    window: int
    min_s: float
    avg_s: float
    p99_s: float
    max_s: float
    max_total_s: float


class PeriodStats:
    """Period error recorder over a bounded ring buffer (memory stays flat on long runs).

    Parameters
    ----------
    window : int
        Ticks kept for the window figures.

    Raises
    ------
    ValueError
        ``window`` below 1.
    """

    def __init__(self, window: int = DEFAULT_STATS_WINDOW) -> None:
        if window < 1:
            raise ValueError(f"stats window {window} must be >= 1")
        self._ring = np.zeros(window, dtype=np.float64)
        self.reset()

    def reset(self) -> None:
        """Forget every recorded tick."""
        self._next = 0
        self._filled = 0
        self.ticks = 0
        self.overruns = 0
        self.missed = 0
        self.max_total_s = 0.0

    def record(self, error_s: float, *, missed: int = 0, overrun: bool = False) -> None:
        """Add one tick's period error [s], its skipped periods and overrun flag."""
        self._ring[self._next] = error_s
        self._next = (self._next + 1) % self._ring.size
        self._filled = min(self._filled + 1, self._ring.size)
        self.ticks += 1
        self.missed += missed
        self.overruns += bool(overrun)
        if self.ticks == 1 or error_s > self.max_total_s:
            self.max_total_s = error_s

    def snapshot(self) -> PeriodStatsSnapshot:
        """The figures now (O(window): call at heartbeat rate, not per tick)."""
        if self._filled == 0:
            return PeriodStatsSnapshot(self.ticks, self.overruns, self.missed, 0, 0.0, 0.0, 0.0, 0.0, 0.0)
        data = self._ring[: self._filled]
        # Nearest rank (the ceil(0.99 n)-th smallest): an observed sample, as read off
        # cyclictest's histogram; no interpolated figure that never happened. It is
        # np.percentile(method="inverted_cdf"), by a partition instead of a sort: this runs
        # inside a control tick (the heartbeat's), and a sort of the window took several
        # hundred us there, an overrun at every heartbeat at 1 kHz.
        rank = math.ceil(0.99 * data.size) - 1
        return PeriodStatsSnapshot(
            ticks=self.ticks, overruns=self.overruns, missed=self.missed, window=self._filled,
            min_s=float(data.min()), avg_s=float(data.mean()),
            p99_s=float(np.partition(data, rank)[rank]),
            max_s=float(data.max()), max_total_s=self.max_total_s)


class LoopScheduler:
    """Release one tick per period on absolute deadlines.

    Parameters
    ----------
    period_s : float
        Loop period [s] (2e-3 at the default 500 Hz).
    clock : callable
        Monotonic time source [s].
    sleep : callable
        Blocks for the given seconds (may return early: the scheduler re-checks).
    overrun_limit : int
        Consecutive overrun ticks that set :attr:`overrun_tripped`.
    overrun_recovery_ticks : int
        Consecutive on-time ticks that clear it again; 0 keeps it latched until
        :meth:`reset`.
    stats_window : int
        Ticks kept for :attr:`stats` window figures.

    Raises
    ------
    ValueError
        Non-positive or non-finite period, ``overrun_limit`` below 1, negative
        ``overrun_recovery_ticks``.
    """

    def __init__(self, period_s: float, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], object] = time.sleep, *,
                 overrun_limit: int = DEFAULT_OVERRUN_LIMIT,
                 overrun_recovery_ticks: int = DEFAULT_OVERRUN_RECOVERY_TICKS,
                 stats_window: int = DEFAULT_STATS_WINDOW) -> None:
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ValueError(f"period_s {period_s!r} must be a positive finite number of seconds")
        if overrun_limit < 1:
            raise ValueError(f"overrun_limit {overrun_limit} must be >= 1")
        if overrun_recovery_ticks < 0:
            raise ValueError(f"overrun_recovery_ticks {overrun_recovery_ticks} must be >= 0")
        self.period_s = float(period_s)
        self.clock = clock
        self.sleep = sleep
        self.overrun_limit = overrun_limit
        self.overrun_recovery_ticks = overrun_recovery_ticks
        self.stats = PeriodStats(stats_window)
        self.reset()

    def reset(self) -> None:
        """Forget the start time, statistics and overrun state (next tick restarts at 0)."""
        self.t0: float | None = None
        self._next_index = 0
        self.consecutive_overruns = 0
        self._on_time_run = 0
        self.overrun_tripped = False
        self.stats.reset()

    def start(self, t0: float | None = None) -> None:
        """Anchor deadline 0 at ``t0`` (the clock's now when None)."""
        self.t0 = self.clock() if t0 is None else float(t0)
        self._next_index = 0

    def shift(self, delta_s: float) -> None:
        """Move every deadline not yet served by ``delta_s`` [s] (phase alignment).

        The deadlines stay absolute (``t0 + k * period_s``, with ``t0`` moved), so a
        shift neither accumulates rounding nor changes the period; a caller that shifts
        by a small fraction of the period each tick slews the phase without a jump.

        Raises
        ------
        RuntimeError
            The scheduler was not started.
        ValueError
            ``delta_s`` not finite or not below half a period in magnitude.
        """
        if self.t0 is None:
            raise RuntimeError("scheduler not started")
        if not (math.isfinite(delta_s) and abs(delta_s) < 0.5 * self.period_s):
            raise ValueError(f"shift {delta_s!r} s: allowed a finite value below half the period "
                             f"({0.5 * self.period_s:g} s) in magnitude")
        self.t0 += delta_s

    def next_deadline(self) -> float:
        """Absolute deadline of the next tick :meth:`wait_next` will release [s].

        Raises
        ------
        RuntimeError
            The scheduler was not started.
        """
        return self.deadline_of(self._next_index)

    def deadline_of(self, index: int) -> float:
        """Absolute deadline of period ``index`` [s].

        Raises
        ------
        RuntimeError
            The scheduler was not started.
        """
        if self.t0 is None:
            raise RuntimeError("scheduler not started")
        # Multiply, never accumulate: k * period has one rounding, a running sum has k.
        return self.t0 + index * self.period_s

    def wait_next(self) -> Tick:
        """Block until the next due deadline and release its tick.

        Starts the scheduler on first use (tick 0 is released at once). Periods whose
        deadlines passed while the caller was busy are counted in ``missed`` and skipped.

        Returns
        -------
        Tick
            The period served now.
        """
        now = self.clock()
        if self.t0 is None:
            self.start(now)
        index = self._next_index
        deadline = self.deadline_of(index)
        # Overrun = the previous step was still running when this deadline came: it ran
        # past its period. Tick 0 has no previous step. (Oversleeping by the OS shows up
        # as missed periods below.)
        overrun = index > 0 and now > deadline
        while deadline - now > RELEASE_TOLERANCE_S:
            self.sleep(deadline - now)
            now = self.clock()
        due = math.floor((now - self.t0) / self.period_s)  # type: ignore[operator]
        missed = max(0, due - index)
        if missed and now < self.deadline_of(index + missed):
            missed -= 1  # rounding in floor() put us a hair before that deadline
        if missed:
            overrun = True
            index += missed
            deadline = self.deadline_of(index)
        self._next_index = index + 1
        late_s = now - deadline
        self.stats.record(late_s + missed * self.period_s, missed=missed, overrun=overrun)
        self._update_overrun_policy(overrun)
        return Tick(index, deadline, now, late_s, missed, overrun)

    def _update_overrun_policy(self, overrun: bool) -> None:
        if overrun:
            self.consecutive_overruns += 1
            self._on_time_run = 0
            if self.consecutive_overruns >= self.overrun_limit:
                self.overrun_tripped = True
            return
        self.consecutive_overruns = 0
        self._on_time_run += 1
        if (self.overrun_tripped and self.overrun_recovery_ticks
                and self._on_time_run >= self.overrun_recovery_ticks):
            self.overrun_tripped = False


class PhaseLock:
    """Keep a fixed-rate loop's ticks a set lead after the arrivals of a periodic frame.

    The TTCAN idea (ISO 11898-4: nodes align their cycle to the time master's reference
    message): the sensor frames come every ``frame_period_s`` on the plant's clock; a
    loop on its own deadlines that ignores their phase waits anywhere between 0 and a
    period for a fresh sample, so sensor-to-command latency is a period plus compute at
    worst. Each tick, :meth:`correction` compares the arrival of the newest sample with
    the tick's deadline and returns a small shift for :meth:`LoopScheduler.shift`, so the
    deadlines settle ``lead_s`` after the arrivals (modulo the frame period) and follow
    slow drift of the plant's clock. The loop stays fixed-rate on absolute deadlines;
    only their phase moves, by at most ``max_step_s`` per tick.

    Parameters
    ----------
    frame_period_s : float
        Period of the frame followed [s] (the DBC cycle time of SensorFrame). The loop
        period must be a whole multiple of it (1 kHz frames: 1 kHz, 500 Hz ... loops).
    lead_s : float
        Wanted time from a frame's arrival stamp to the next deadline [s]; covers the
        delivery from the stamp to the loop's receive queue and its jitter.
    gain : float
        Share of the phase error corrected per tick (0, 1].
    max_step_s : float
        Largest shift per tick [s] (slew limit; the period of a tick changes by at most
        this much).

    Raises
    ------
    ValueError
        Bad period, lead, gain or step.
    """

    def __init__(self, frame_period_s: float, lead_s: float, *, gain: float = 0.1,
                 max_step_s: float | None = None) -> None:
        if not (math.isfinite(frame_period_s) and frame_period_s > 0.0):
            raise ValueError(f"frame period {frame_period_s!r} s must be positive and finite")
        if not (math.isfinite(lead_s) and 0.0 <= lead_s < frame_period_s):
            raise ValueError(f"lead {lead_s!r} s: allowed 0 <= lead < frame period {frame_period_s:g} s")
        if not 0.0 < gain <= 1.0:
            raise ValueError(f"gain {gain!r}: allowed (0, 1]")
        step = 0.02 * frame_period_s if max_step_s is None else max_step_s
        if not (math.isfinite(step) and 0.0 < step < 0.5 * frame_period_s):
            raise ValueError(f"max step {step!r} s: allowed (0, {0.5 * frame_period_s:g}) s")
        self.frame_period_s = float(frame_period_s)
        self.lead_s = float(lead_s)
        self.gain = float(gain)
        self.max_step_s = float(step)
        #: Last phase error (deadline minus wanted deadline, wrapped into +-half a frame
        #: period) [s]; NaN before the first arrival.
        self.error_s = math.nan

    @staticmethod
    def applies(loop_period_s: float, frame_period_s: float) -> bool:
        """Whether the loop period is a whole multiple of the frame period (1e-6 slack)."""
        ratio = loop_period_s / frame_period_s
        return ratio >= 1.0 - 1e-6 and abs(ratio - round(ratio)) <= 1e-6 * ratio

    def correction(self, arrival_s: float, deadline_s: float) -> float:
        """Shift [s] for the deadlines after this tick, from the newest sample's arrival.

        Parameters
        ----------
        arrival_s : float
            When the newest sample consumed this tick arrived, on the loop's clock [s].
        deadline_s : float
            This tick's deadline [s].

        Returns
        -------
        float
            ``gain`` times the phase error, clamped to ``+-max_step_s``; 0.0 for a
            non-finite arrival.
        """
        if not math.isfinite(arrival_s):
            return 0.0
        half = 0.5 * self.frame_period_s
        # Wanted deadline = arrival + lead, modulo the frame period: an older sample (the
        # fresh one came late) has the same phase one period earlier.
        err = (deadline_s - arrival_s - self.lead_s + half) % self.frame_period_s - half
        self.error_s = err
        return -min(max(self.gain * err, -self.max_step_s), self.max_step_s)
