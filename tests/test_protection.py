"""The ECU's power-stage protection rule: debounce, latch, clearing, lockout (pure logic)."""

from __future__ import annotations

import math

import pytest

from firmware_sim.actuator.modes import Interlock
from firmware_sim.protection import (
    CURRENT_DEBOUNCE_ADVANCES,
    HOLD_S,
    LOCKOUT_TRIPS,
    LOCKOUT_WINDOW_S,
    RELEASE_FRACTION,
    PowerProtection,
)

I_MAX, V_MAX = 300.0, 600.0
ADVANCE_S = 1e-3


def run(p: PowerProtection, currents, voltages=None, t0_s: float = 0.0) -> list[Interlock]:
    """Feed one advance per value; the faults latched after each."""
    voltages = voltages or [0.0] * len(currents)
    out = []
    for k, (i, v) in enumerate(zip(currents, voltages)):
        p.check(i, v, t0_s + k * ADVANCE_S)
        out.append(p.faults)
    return out


def test_over_current_trips_only_when_sustained_over_voltage_at_once():
    p = PowerProtection(I_MAX, V_MAX)
    # One advance over the limit between normal ones: a spike, not a fault.
    assert run(p, [100.0, 350.0, 100.0, 350.0, 100.0]) == [Interlock.NONE] * 5
    faults = run(p, [350.0] * CURRENT_DEBOUNCE_ADVANCES, t0_s=1.0)
    assert faults[-1] == Interlock.OVER_CURRENT and all(f == Interlock.NONE for f in faults[:-1])
    q = PowerProtection(I_MAX, V_MAX)
    assert run(q, [0.0], [601.0]) == [Interlock.OVER_VOLTAGE]
    assert run(PowerProtection(I_MAX, V_MAX), [I_MAX] * 5, [V_MAX] * 5)[-1] == Interlock.NONE  # at the limit: fine


def test_a_latched_fault_clears_only_after_the_hold_below_the_release_level():
    p = PowerProtection(I_MAX, V_MAX)
    run(p, [400.0, 400.0])
    assert p.faults == Interlock.OVER_CURRENT
    n_hold = math.ceil(HOLD_S / ADVANCE_S)
    # Under the limit but above the release level: stays latched however long.
    assert all(f == Interlock.OVER_CURRENT for f in run(p, [0.95 * I_MAX] * (3 * n_hold), t0_s=0.01))
    # Below it, but interrupted before the hold is over: the hold starts again.
    low = RELEASE_FRACTION * I_MAX - 1.0
    seq = [low] * (n_hold - 1) + [0.95 * I_MAX] + [low] * (n_hold + 2)  # +2: float sums of 1 ms
    faults = run(p, seq, t0_s=1.0)
    # Latched through the interruption and the first n_hold - 1 advances of the second
    # stretch (less than HOLD_S below), clear once HOLD_S has passed.
    assert all(f == Interlock.OVER_CURRENT for f in faults[:2 * n_hold - 1]) and faults[-1] == Interlock.NONE
    assert p.locked_out == Interlock.NONE


def test_the_third_trip_within_the_window_latches_for_good():
    p = PowerProtection(I_MAX, V_MAX)
    n_hold = math.ceil(HOLD_S / ADVANCE_S) + 1
    t = 0.0
    for trip in range(LOCKOUT_TRIPS):
        run(p, [400.0, 400.0], t0_s=t)
        assert p.faults == Interlock.OVER_CURRENT
        run(p, [0.0] * n_hold, t0_s=t + 0.01)
        t += 1.0
        cleared = p.faults == Interlock.NONE
        assert cleared is (trip < LOCKOUT_TRIPS - 1), trip
    assert p.locked_out == Interlock.OVER_CURRENT
    # Spread over more than the window, as many trips do not lock out.
    q = PowerProtection(I_MAX, V_MAX)
    for k in range(LOCKOUT_TRIPS + 2):
        run(q, [400.0, 400.0, *([0.0] * n_hold)], t0_s=k * (LOCKOUT_WINDOW_S / 2 + 0.1))
    assert q.faults == Interlock.NONE and q.locked_out == Interlock.NONE


def test_a_failed_measurement_counts_as_over_the_limit():
    p = PowerProtection(I_MAX, V_MAX)
    assert run(p, [math.nan, math.nan])[-1] == Interlock.OVER_CURRENT
    assert run(PowerProtection(I_MAX, V_MAX), [0.0], [math.inf]) == [Interlock.OVER_VOLTAGE]


@pytest.mark.parametrize("kwargs", [{"max_current_a": 0.0}, {"max_dc_link_voltage_v": math.nan},
                                    {"release_fraction": 1.0}, {"hold_s": -1.0}])
def test_bad_limits_are_refused(kwargs):
    args = {"max_current_a": I_MAX, "max_dc_link_voltage_v": V_MAX, **kwargs}
    with pytest.raises(ValueError, match="allowed"):
        PowerProtection(**args)
