"""The ECU's power-stage protection: DC-side over-current and DC-link over-voltage.

A real actuator ECU samples its shunt current and its DC-link voltage divider every PWM
period and trips through a short digital filter: one noisy sample must not trip it, a
sustained excess must, and the trip is latched. The simulated ECU sees the circuit once
per plant advance (one sensor period); per advance the circuit reports the peak of each
quantity, and :meth:`PowerProtection.check` applies the rule:

- **trip**: the advance's peak above the limit in ``debounce`` consecutive advances
  (over-current: 2, i.e. sustained for 1-2 ms at the 1 kHz sensor rate, the time scale on
  which switches and windings heat; over-voltage: 1, breakdown does not wait);
- **latch**: the fault's bit stays set; the ECU holds PASSIVE (Db on Rb, the known load)
  whatever is commanded, and reports the bit in ActuatorStatus.FaultBits, which the
  controller treats as a blocking fault (it commands PASSIVE too);
- **clear**: once the quantity has stayed below ``release_fraction`` of its limit for
  ``hold_s`` of plant time; the :data:`LOCKOUT_TRIPS`-th trip within
  ``lockout_window_s`` latches for good (until the ECU restarts): a fault that keeps
  returning is no transient.

The ECU (``firmware_sim.ecu.ActuatorEcu.check_power``) feeds it the peaks the plant +
circuit kernel keeps over every advance (``FirmwareSim.advance``), so the rule runs on
the plant's time in both clocks, the same in a campaign as live.
"""

from __future__ import annotations

import collections
import dataclasses
import math

from firmware_sim.actuator.modes import Interlock

#: Consecutive advances over the limit that trip, per fault (assumed: see the module docstring).
CURRENT_DEBOUNCE_ADVANCES = 2
VOLTAGE_DEBOUNCE_ADVANCES = 1
#: A latched fault clears after its quantity stayed below this share of the limit ... (assumed)
RELEASE_FRACTION = 0.9
#: ... for this long [s of plant time] (assumed: ten status frames, so the controller sees it).
HOLD_S = 0.1
#: This many trips within LOCKOUT_WINDOW_S [s] latch the fault until restart (assumed).
LOCKOUT_TRIPS = 3
LOCKOUT_WINDOW_S = 10.0


@dataclasses.dataclass
class _Channel:
    """One protected quantity: its limit, debounce and latch."""

    fault: Interlock
    limit: float
    debounce: int
    over: int = 0
    latched: bool = False
    below_since_s: float | None = None
    trips: collections.deque[float] = dataclasses.field(default_factory=lambda: collections.deque(maxlen=LOCKOUT_TRIPS))
    locked_out: bool = False

    def check(self, peak: float, now_s: float, release_fraction: float, hold_s: float,
              lockout_window_s: float) -> bool:
        """Take one advance's peak; True when this advance tripped the fault."""
        # A non-finite reading is a failed measurement: treated as over the limit.
        over = not peak <= self.limit
        self.over = self.over + 1 if over else 0
        if not self.latched:
            if self.over >= self.debounce:
                self.latched, self.below_since_s = True, None
                self.trips.append(now_s)
                if len(self.trips) == LOCKOUT_TRIPS and now_s - self.trips[0] <= lockout_window_s:
                    self.locked_out = True
                return True
            return False
        if self.locked_out:
            return False
        if peak < release_fraction * self.limit:
            if self.below_since_s is None:
                self.below_since_s = now_s
            elif now_s - self.below_since_s >= hold_s:
                self.latched, self.over = False, 0
        else:
            self.below_since_s = None
        return False


class PowerProtection:
    """Over-current and over-voltage trips with debounce, latch and clearing rule.

    Parameters
    ----------
    max_current_a : float
        DC-side current limit (datasheet ``max_current_a``) [A].
    max_dc_link_voltage_v : float
        DC-link voltage limit [V].
    release_fraction, hold_s, lockout_window_s : float
        The clearing rule (module docstring).

    Raises
    ------
    ValueError
        A limit that is not a positive finite number, or a clearing rule out of range.
    """

    def __init__(self, max_current_a: float, max_dc_link_voltage_v: float, *,
                 release_fraction: float = RELEASE_FRACTION, hold_s: float = HOLD_S,
                 lockout_window_s: float = LOCKOUT_WINDOW_S) -> None:
        for name, value in (("max_current_a", max_current_a), ("max_dc_link_voltage_v", max_dc_link_voltage_v)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} {value}; allowed: a finite number > 0")
        if not 0 < release_fraction < 1:
            raise ValueError(f"release_fraction {release_fraction}; allowed: (0, 1)")
        if not (hold_s >= 0 and lockout_window_s >= 0):
            raise ValueError(f"hold_s {hold_s}, lockout_window_s {lockout_window_s}; allowed: >= 0 s")
        self.release_fraction = release_fraction
        self.hold_s = hold_s
        self.lockout_window_s = lockout_window_s
        self._current = _Channel(Interlock.OVER_CURRENT, float(max_current_a), CURRENT_DEBOUNCE_ADVANCES)
        self._voltage = _Channel(Interlock.OVER_VOLTAGE, float(max_dc_link_voltage_v), VOLTAGE_DEBOUNCE_ADVANCES)

    def reset(self) -> None:
        """Back to the power-on state: nothing latched, no trips counted (an ECU restart)."""
        for ch in (self._current, self._voltage):
            ch.over, ch.latched, ch.below_since_s, ch.locked_out = 0, False, None, False
            ch.trips.clear()

    def _those(self, state: str) -> Interlock:
        out = Interlock.NONE
        for ch in (self._current, self._voltage):
            if getattr(ch, state):
                out |= ch.fault
        return out

    @property
    def faults(self) -> Interlock:
        """The latched faults now."""
        return self._those("latched")

    @property
    def locked_out(self) -> Interlock:
        """The faults latched for good (until the ECU restarts)."""
        return self._those("locked_out")

    def check(self, peak_current_a: float, peak_dc_link_voltage_v: float, now_s: float) -> Interlock:
        """Take one plant advance's peaks (at plant time ``now_s``); return the faults it tripped."""
        tripped = Interlock.NONE
        for ch, peak in ((self._current, peak_current_a), (self._voltage, peak_dc_link_voltage_v)):
            if ch.check(float(peak), now_s, self.release_fraction, self.hold_s, self.lockout_window_s):
                tripped |= ch.fault
        return tripped
