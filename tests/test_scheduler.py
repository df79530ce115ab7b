"""LoopScheduler on a fake clock: zero drift, missed periods skipped, stats, overrun policy.

Function only (counts, order, states); no wall-clock sleeps, no timing figures.
"""

from __future__ import annotations

import errno
import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.scheduler import LoopScheduler, PeriodStats, PhaseLock, Tick
from runtime.realtime import realtime_setup
from tests.clocks import FakeClock

PERIOD_S = 0.002


def make(clock: FakeClock, **kwargs: object) -> LoopScheduler:
    return LoopScheduler(PERIOD_S, clock=clock, sleep=clock.sleep, **kwargs)  # type: ignore[arg-type]


def test_zero_drift_over_100000_periods_with_varying_work() -> None:
    clock = FakeClock(t0_s=86_400.0)  # a day of uptime: large clock values, coarse floats
    sched = make(clock)
    rng = random.Random(1)
    n = 100_000
    worst_late = 0.0
    for k in range(n):
        tick = sched.wait_next()
        assert tick.index == k and tick.missed == 0 and not tick.overrun
        worst_late = max(worst_late, abs(tick.late_s))
        clock.work(rng.uniform(0.0, 0.9 * PERIOD_S))  # the step's work, always within budget
    # A relative "sleep(period)" loop would have drifted by the summed work (~90 s here).
    assert tick.deadline == pytest.approx(86_400.0 + (n - 1) * PERIOD_S, abs=1e-9)
    assert worst_late < 1e-9
    snap = sched.stats.snapshot()
    assert (snap.ticks, snap.overruns, snap.missed) == (n, 0, 0)


def test_early_returning_sleep_still_releases_at_the_deadline() -> None:
    clock = FakeClock(sleep_fraction=0.3)
    sched = make(clock)
    sched.wait_next()
    tick = sched.wait_next()
    assert tick.index == 1 and abs(tick.late_s) <= 1e-9
    assert clock.sleeps > 2  # it re-slept instead of releasing early


def test_missed_periods_are_counted_and_skipped_not_caught_up() -> None:
    clock = FakeClock()
    sched = make(clock)
    ticks: list[Tick] = [sched.wait_next()]
    clock.work(3.5 * PERIOD_S)  # a step that blew 3.5 periods
    ticks.append(sched.wait_next())
    for _ in range(3):
        clock.work(0.1 * PERIOD_S)
        ticks.append(sched.wait_next())
    late = ticks[1]
    # Deadlines 1, 2 and 3 passed during the work: 3 is served now, 1 and 2 are missed.
    assert late.missed == 2 and late.index == 3 and late.overrun
    assert late.late_s == pytest.approx(0.5 * PERIOD_S)
    # Afterwards one tick per period, on the grid again: no burst of catch-up ticks.
    assert [t.index for t in ticks] == [0, 3, 4, 5, 6]
    assert [t.missed for t in ticks[2:]] == [0, 0, 0]
    deadlines = np.array([t.deadline for t in ticks])
    assert np.all(np.diff(deadlines) >= PERIOD_S * 0.999)
    snap = sched.stats.snapshot()
    assert (snap.ticks, snap.missed, snap.overruns) == (5, 2, 1)
    # The period error of the late tick counts from the first deadline that was due.
    assert snap.max_s == pytest.approx(2.5 * PERIOD_S)


def test_os_oversleep_beyond_a_period_skips_too() -> None:
    clock = FakeClock()
    sched = make(clock)
    sched.wait_next()
    clock.oversleep_s = [2.2 * PERIOD_S]
    tick = sched.wait_next()
    assert (tick.index, tick.missed, tick.overrun) == (3, 2, True)
    assert 0.0 <= tick.late_s < PERIOD_S


def test_stats_match_numpy_over_the_ring_window() -> None:
    clock = FakeClock()
    sched = make(clock, stats_window=100)
    rng = random.Random(7)
    lateness = [rng.uniform(0.0, 0.4 * PERIOD_S) for _ in range(250)]
    sched.wait_next()  # tick 0, late 0
    clock.oversleep_s = list(lateness)
    for _ in lateness:
        sched.wait_next()
    window = np.array(lateness[-100:])
    snap = sched.stats.snapshot()
    assert snap.ticks == 251 and snap.window == 100 and snap.overruns == 0
    assert snap.min_s == pytest.approx(window.min())
    assert snap.avg_s == pytest.approx(window.mean())
    assert snap.max_s == pytest.approx(window.max())
    assert snap.p99_s == pytest.approx(np.sort(window)[98])  # nearest rank: the 99th of 100
    assert snap.max_total_s == pytest.approx(max(lateness))


@settings(max_examples=200, deadline=None)
@given(window=st.integers(1, 400), values=st.lists(st.floats(-1e-3, 5e-2, allow_nan=False), min_size=1, max_size=900))
def test_period_stats_p99_is_the_nearest_rank_of_the_window(window, values) -> None:
    # The snapshot finds the p99 by a partition; it must be the nearest-rank sample that
    # numpy's inverted-CDF percentile gives, over the ring however often it wrapped.
    stats = PeriodStats(window=window)
    for v in values:
        stats.record(v)
    kept = np.array(values[-window:])
    snap = stats.snapshot()
    assert snap.p99_s == np.percentile(kept, 99.0, method="inverted_cdf")
    assert (snap.min_s, snap.max_s, snap.window) == (kept.min(), kept.max(), kept.size)


def test_period_stats_closed_form_and_reset() -> None:
    stats = PeriodStats(window=4)
    assert stats.snapshot().window == 0 and stats.snapshot().max_s == 0.0
    for v in (1.0, 2.0, 3.0, 4.0, 10.0):  # 1.0 falls out of the window
        stats.record(v)
    snap = stats.snapshot()
    assert (snap.min_s, snap.avg_s, snap.p99_s, snap.max_s, snap.max_total_s) == (2.0, 4.75, 10.0, 10.0, 10.0)
    stats.reset()
    assert stats.snapshot().ticks == 0
    with pytest.raises(ValueError):
        PeriodStats(window=0)


def test_overrun_policy_trips_after_n_consecutive_and_recovers() -> None:
    clock = FakeClock()
    sched = make(clock, overrun_limit=5, overrun_recovery_ticks=3)
    sched.wait_next()
    for i in range(4):  # 1.2 periods of work: every deadline has passed when we come back
        clock.work(1.2 * PERIOD_S)
        assert sched.wait_next().overrun
        assert not sched.overrun_tripped, i
    clock.work(0.1 * PERIOD_S)
    assert not sched.wait_next().overrun  # one on-time tick breaks the run
    assert sched.consecutive_overruns == 0
    for _ in range(5):
        clock.work(1.2 * PERIOD_S)
        sched.wait_next()
    assert sched.overrun_tripped
    # Recovery needs 3 on-time ticks in a row (the first ones may still be behind).
    on_time = 0
    for _ in range(10):
        on_time = 0 if sched.wait_next().overrun else on_time + 1
        assert sched.overrun_tripped == (on_time < 3)
        if not sched.overrun_tripped:
            break
    assert not sched.overrun_tripped


def test_overrun_latched_without_recovery_until_reset() -> None:
    clock = FakeClock()
    sched = make(clock, overrun_limit=2, overrun_recovery_ticks=0)
    sched.wait_next()
    for _ in range(2):
        clock.work(1.5 * PERIOD_S)
        sched.wait_next()
    assert sched.overrun_tripped
    for _ in range(1000):
        sched.wait_next()
    assert sched.overrun_tripped
    sched.reset()
    assert not sched.overrun_tripped and sched.wait_next().index == 0


def test_explicit_start_anchors_deadline_zero() -> None:
    clock = FakeClock(t0_s=5.0)
    sched = make(clock)
    sched.start(t0=5.01)
    tick = sched.wait_next()
    assert (tick.index, tick.deadline, tick.overrun) == (0, 5.01, False)
    assert sched.deadline_of(10) == pytest.approx(5.01 + 10 * PERIOD_S)


@pytest.mark.parametrize("period_s", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_period_rejected(period_s: float) -> None:
    with pytest.raises(ValueError, match="period_s"):
        LoopScheduler(period_s)


def test_bad_overrun_settings_rejected() -> None:
    with pytest.raises(ValueError, match="overrun_limit"):
        LoopScheduler(PERIOD_S, overrun_limit=0)
    with pytest.raises(ValueError, match="overrun_recovery_ticks"):
        LoopScheduler(PERIOD_S, overrun_recovery_ticks=-1)


def test_shift_moves_future_deadlines_only_and_is_bounded() -> None:
    clock = FakeClock()
    sched = LoopScheduler(PERIOD_S, clock, clock.sleep)
    first = sched.wait_next()
    sched.shift(3e-4)
    second = sched.wait_next()
    assert second.deadline == pytest.approx(first.deadline + PERIOD_S + 3e-4, abs=1e-12)
    assert second.now == pytest.approx(second.deadline, abs=1e-12) and not second.overrun
    for bad in (0.5 * PERIOD_S, -PERIOD_S, float("nan")):
        with pytest.raises(ValueError, match="allowed a finite value below half the period"):
            sched.shift(bad)
    with pytest.raises(RuntimeError, match="not started"):
        LoopScheduler(PERIOD_S, clock, clock.sleep).shift(1e-4)


def _locked_loop(loop_period_s: float, frame_period_s: float, frame_phase_s: float, lead_s: float,
                 ticks: int, jitter_s: float = 0.0, seed: int = 1) -> tuple[list[float], LoopScheduler]:
    """A scheduler on a fake clock following frames that arrive at phase + k * frame period."""
    rng = random.Random(seed)
    clock = FakeClock(t0_s=0.0)
    sched = LoopScheduler(loop_period_s, clock, clock.sleep)
    lock = PhaseLock(frame_period_s, lead_s)
    waits = []
    for _ in range(ticks):
        tick = sched.wait_next()
        # Newest frame that arrived by now (arrivals jitter around their nominal times).
        k = int((tick.now - frame_phase_s) // frame_period_s)
        arrival = frame_phase_s + k * frame_period_s + rng.uniform(-jitter_s, jitter_s)
        waits.append(tick.now - arrival)
        sched.shift(lock.correction(arrival, tick.deadline))
        clock.work(1e-4)
    return waits, sched


@pytest.mark.parametrize("loop_period_s", [1e-3, 2e-3])
def test_phase_lock_settles_the_ticks_lead_after_the_frames(loop_period_s: float) -> None:
    # Frames every 1 ms at phase 0.37 ms; the loop starts at 0 and must end 0.3 ms after them.
    waits, sched = _locked_loop(loop_period_s, 1e-3, 0.37e-3, 0.3e-3, ticks=400)
    assert waits[0] == pytest.approx(0.63e-3, abs=1e-9)  # before locking: most of a period
    assert np.allclose(waits[-50:], 0.3e-3, atol=1e-6)
    assert sched.stats.overruns == 0  # slewing never makes a tick late


def test_phase_lock_slews_at_most_max_step_per_tick_and_tolerates_jitter() -> None:
    lock = PhaseLock(1e-3, 3e-4, gain=1.0, max_step_s=2e-5)
    assert lock.correction(0.0, 0.0) == pytest.approx(2e-5)       # wanted 0.3 ms later: +step
    assert lock.correction(0.0, 0.0007) == pytest.approx(-2e-5)   # 0.4 ms late: -step
    assert lock.correction(0.0, 0.0003) == pytest.approx(0.0)     # on target
    assert lock.correction(-1e-3, 0.0003) == pytest.approx(0.0)   # an older frame: same phase
    assert lock.correction(float("nan"), 0.0) == 0.0              # no arrival stamp: no change
    waits, _ = _locked_loop(1e-3, 1e-3, 0.2e-3, 0.3e-3, ticks=3000, jitter_s=5e-5)
    assert abs(float(np.mean(waits[-1000:])) - 0.3e-3) < 2e-5


def test_phase_lock_applies_only_to_whole_multiples_and_checks_its_arguments() -> None:
    assert PhaseLock.applies(1e-3, 1e-3) and PhaseLock.applies(2e-3, 1e-3)
    assert not PhaseLock.applies(0.5e-3, 1e-3) and not PhaseLock.applies(1.5e-3, 1e-3)
    for kwargs, match in (({"frame_period_s": 0.0, "lead_s": 0.0}, "frame period"),
                          ({"frame_period_s": 1e-3, "lead_s": 1e-3}, "lead"),
                          ({"frame_period_s": 1e-3, "lead_s": 0.0, "gain": 0.0}, "gain"),
                          ({"frame_period_s": 1e-3, "lead_s": 0.0, "max_step_s": 6e-4}, "max step")):
        with pytest.raises(ValueError, match=match):
            PhaseLock(**kwargs)


def test_realtime_setup_reports_refusals_and_never_raises() -> None:
    def refuse_sched(pid: int, policy: int, param: object) -> None:
        raise PermissionError(errno.EPERM, "Operation not permitted")

    def refuse_lock(flags: int) -> None:
        raise OSError(errno.ENOMEM, "Cannot allocate memory")

    def refuse_freeze() -> None:
        raise RuntimeError("no")

    report = realtime_setup(sched_setscheduler=refuse_sched, mlockall=refuse_lock, gc_freeze=refuse_freeze,
                            is_root=lambda: True)
    assert [(i.name, i.applied) for i in report.items] == [
        ("SCHED_FIFO", False), ("mlockall", False), ("gc.freeze", False)]
    assert "not permitted" in report.lines()[0]


def test_realtime_setup_applies_where_permitted_and_guards_memlock() -> None:
    calls: list[tuple[str, object]] = []
    report = realtime_setup(fifo_priority=60,
                            sched_setscheduler=lambda pid, pol, param: calls.append(("sched", getattr(param, "sched_priority"))),
                            mlockall=lambda flags: calls.append(("lock", flags)),
                            gc_freeze=lambda: calls.append(("gc", None)),
                            is_root=lambda: False, memlock_unlimited=lambda: True)
    assert all(i.applied for i in report.items)
    assert calls == [("sched", 60), ("lock", 3), ("gc", None)]
    # A finite RLIMIT_MEMLOCK without root: MCL_FUTURE could make later allocations
    # fail mid-run, so it is not even tried.
    calls.clear()
    report = realtime_setup(fifo_priority=None, freeze_gc=False, mlockall=lambda f: calls.append(("lock", f)),
                            is_root=lambda: False, memlock_unlimited=lambda: False)
    assert calls == [] and [(i.name, i.applied) for i in report.items] == [("mlockall", False)]
