"""The tests' one fake monotonic clock: time moves only when slept on, worked on, read or set."""

from __future__ import annotations


class FakeClock:
    """Monotonic time that only moves when slept on, worked on, or (optionally) read.

    Parameters
    ----------
    t0_s : float
        Time at creation [s].
    sleep_fraction : float
        Share of a requested sleep that passes (< 1: sleeps return early, as on signals
        or coarse timers).
    read_step_s : float
        Time each read adds [s] (> 0 lets a loop that polls the clock come to an end).
    """

    def __init__(self, t0_s: float = 1000.0, *, sleep_fraction: float = 1.0, read_step_s: float = 0.0) -> None:
        self.now_s = t0_s
        self.sleep_fraction = sleep_fraction
        self.read_step_s = read_step_s
        self.oversleep_s: list[float] = []  # extra delay per sleep call, consumed in order
        self.sleeps = 0

    def __call__(self) -> float:
        self.now_s += self.read_step_s
        return self.now_s

    def sleep(self, seconds: float) -> None:
        assert seconds >= 0.0
        self.sleeps += 1
        extra = self.oversleep_s.pop(0) if self.oversleep_s else 0.0
        self.now_s += seconds * self.sleep_fraction + extra

    def work(self, seconds: float) -> None:
        self.now_s += seconds
