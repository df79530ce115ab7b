"""The actuator ECU's firmware logic: command acceptance, watchdog and fail-safe.

The ECU boots in PASSIVE (Db on Rb) and stays there until the command stream is VALID
(E2E state machine of ``protocols.e2e``). With no usable command for
``command_timeout_s`` (default 50 ms, RELIABILITY.md) it falls to PASSIVE and latches
there until the stream is VALID again with fresh, incrementing counters. The watchdog
runs on the ECU's clock: the wall clock in real time, the plant's clock in lockstep
(where the plant waits for each command, so only commands the ECU rejects let plant time
pass without one; a controller that does not answer at all is the lockstep loop's to
judge, see ``firmware_sim.process``).

In real time a command also has to be fresh in time, not only in its counter: the link
passes when the SensorFrame it answers (its PlantStep) went out, and the watchdog times the
newest sample a usable command has answered instead of the command's arrival. A command
answering a sample older than the timeout is stale and not applied, and the latch opens only
on commands answering samples sent after the trip. So a bus or bridge that delays frames
(commands of a dead controller still queued) neither stretches the time to PASSIVE nor
unlatches the ECU (RELIABILITY.md tests 1 and 2).

The power stage is protected on the plant's time: after every plant advance the ECU takes
the advance's peak DC current and DC-link voltage (:meth:`ActuatorEcu.check_power`, the
rule of ``firmware_sim.protection``); a trip holds PASSIVE whatever is commanded and sets
OVER_CURRENT / OVER_VOLTAGE in ActuatorStatus.FaultBits until the rule clears it.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

from firmware_sim.actuator.circuit import Actuator
from firmware_sim.actuator.modes import Interlock, Refusal
from firmware_sim.protection import PowerProtection
from protocols.can_codec import DecodedFrame
from protocols.e2e import E2EState
from protocols.value_tables import ActuatorFaultBits, Mode
from runtime.logfmt import get_logger

log = get_logger("firmware")

#: Command timeout after which the actuator falls to PASSIVE [s] (RELIABILITY.md).
COMMAND_TIMEOUT_S = 0.05
#: Consecutive usable commands (fresh, incrementing counters in a VALID stream) needed to
#: leave the PASSIVE latch; a lone frame after a freeze or a replay does not unlatch.
UNLATCH_FRAMES = 3


@dataclasses.dataclass
class EcuCounters:
    """What the ECU saw, for status frames, logs and tests."""

    applied: int = 0
    rejected: int = 0
    refused: int = 0
    stale: int = 0
    timeouts: int = 0
    latched_passive_s: float = 0.0
    power_trips: int = 0


class ActuatorEcu:
    """Command acceptance and watchdog around the actuator circuit.

    The latch (at boot and after a trip) opens only after ``unlatch_frames`` consecutive
    usable commands; any unusable frame in between starts the count again.

    Parameters
    ----------
    actuator : Actuator
        The circuit the ECU switches.
    command_timeout_s : float
        No usable command for this long -> PASSIVE, latched.
    clock : callable
        The watchdog's clock [s]: the wall clock in real time, the plant's in lockstep.
    protection : PowerProtection, optional
        The power stage's trips (default: the actuator datasheet's ``max_current_a`` and
        ``max_dc_link_voltage_v``).
    """

    def __init__(self, actuator: Actuator, *, command_timeout_s: float = COMMAND_TIMEOUT_S,
                 unlatch_frames: int = UNLATCH_FRAMES, clock: Callable[[], float] = time.monotonic,
                 protection: PowerProtection | None = None) -> None:
        if not command_timeout_s > 0:
            raise ValueError(f"command_timeout_s {command_timeout_s}; allowed: > 0")
        self.actuator = actuator
        self.command_timeout_s = float(command_timeout_s)
        self.unlatch_frames = max(1, int(unlatch_frames))
        self.clock = clock
        self.counters = EcuCounters()
        ds = actuator.datasheet
        self.protection = protection or PowerProtection(ds.max_current_a, ds.max_dc_link_voltage_v)
        self.reset()

    @property
    def faults(self) -> Interlock:
        """The power stage's latched faults (blocking: every command is applied as PASSIVE)."""
        return self.protection.faults

    def reset(self) -> None:
        """Back to the boot state: PASSIVE, latched until the stream is VALID again, the power
        stage's trips cleared (the counters stay: they count since the ECU started)."""
        now = self.clock()
        self.protection.reset()
        self.latched = True  # boot: PASSIVE until the stream is VALID
        self.latched_since_s = now
        self._fresh = 0
        self.last_valid_s: float | None = None
        self.last_refusal: Refusal | None = None
        self.actuator.command(Mode.PASSIVE, 0.0, Interlock.COMMAND_INVALID)
        self.passive_since_s: float | None = now

    @property
    def mode(self) -> Mode:
        return Mode(self.actuator.mode)

    def on_command(self, frame: DecodedFrame, now_s: float | None = None, *,
                   answered_s: float | None = None) -> bool:
        """Handle a decoded ControllerCommand; apply it only if it is usable.

        Parameters
        ----------
        frame : DecodedFrame
            The command, with its E2E verdict.
        now_s : float, optional
            Time of arrival (default: the clock).
        answered_s : float, optional
            Real time: wall-clock time the SensorFrame this command answers was sent
            (``-inf`` for a PlantStep the plant did not send lately). None (lockstep,
            tests of the counter rules alone): freshness in time is not checked.

        Returns
        -------
        bool
            True when the command was applied (possibly with a refused mode edge).
        """
        now = self.clock() if now_s is None else now_s
        if not frame.usable or frame.state is not E2EState.VALID:
            self.counters.rejected += 1
            self._fresh = 0
            return False
        if answered_s is not None and (now - answered_s > self.command_timeout_s
                                       or (self.latched and answered_s <= self.latched_since_s)):
            # Computed from a sample too old, or from before the trip: a queued command of a
            # controller that may be gone. Counter-fresh but not time-fresh.
            self.counters.stale += 1
            self.counters.rejected += 1
            self._fresh = 0
            return False
        if self.latched:
            self._fresh += 1
            if self._fresh < self.unlatch_frames:
                self.counters.rejected += 1
                return False
        self.last_valid_s = now if answered_s is None else min(answered_s, now)
        self.latched = False
        sig = frame.signals
        faults = self.faults | (Interlock.CONTROLLER if sig.get("ControllerFault") else Interlock.NONE)
        refusal = self.actuator.command(int(sig["RequestedMode"]), float(sig["Duty"]), faults)
        self.last_refusal = refusal
        if refusal is not None:
            self.counters.refused += 1
        self.counters.applied += 1
        if self.mode is not Mode.PASSIVE:
            self.passive_since_s = None
        elif self.passive_since_s is None:
            self.passive_since_s = now
        return True

    def check_power(self, peak_current_a: float, peak_dc_link_voltage_v: float, plant_time_s: float) -> Interlock:
        """Take one plant advance's peaks (at plant time ``plant_time_s``); on a trip, PASSIVE
        now. Returns the faults this advance tripped."""
        tripped = self.protection.check(peak_current_a, peak_dc_link_voltage_v, plant_time_s)
        if tripped:
            self.counters.power_trips += 1
            log.warning("power_trip", fault=tripped.name, peak_current_a=round(float(peak_current_a), 1),
                        peak_dc_link_v=round(float(peak_dc_link_voltage_v), 1), plant_time_s=round(plant_time_s, 4),
                        trips=self.counters.power_trips,
                        locked_out=bool(self.protection.locked_out & tripped))
            self.actuator.command(Mode.PASSIVE, 0.0, self.faults)
            self.passive_since_s = self.clock()
        return tripped

    def tick(self, now_s: float | None = None) -> bool:
        """Run the watchdog; return True when it has just tripped to PASSIVE."""
        now = self.clock() if now_s is None else now_s
        if self.latched:
            return False
        if self.last_valid_s is None or now - self.last_valid_s > self.command_timeout_s:
            self.trip(now)
            return True
        return False

    def trip(self, now_s: float, *, timeout: bool = True) -> None:
        """Fall to PASSIVE and latch (stream invalid or command timeout; ``timeout=False``
        for an orderly shutdown, which is not counted as a timeout)."""
        self.latched = True
        self.latched_since_s = now_s
        self._fresh = 0
        self.counters.timeouts += int(timeout)
        self.actuator.command(Mode.PASSIVE, 0.0, Interlock.COMMAND_INVALID)
        self.passive_since_s = now_s

    def on_stream_invalid(self, now_s: float | None = None) -> None:
        """The command stream's E2E state left VALID: fail safe at once."""
        if not self.latched:
            self.trip(self.clock() if now_s is None else now_s)

    def fault_bits(self, codec_counters: dict[str, int] | None = None) -> ActuatorFaultBits:
        """ActuatorStatus.FaultBits from the ECU state (and the codec's error counters)."""
        bits = ActuatorFaultBits(0)
        if self.latched:
            bits |= ActuatorFaultBits.COMMAND_TIMEOUT_LATCHED
        if self.actuator.storage_full:
            bits |= ActuatorFaultBits.STORAGE_FULL
        if self.faults & Interlock.OVER_CURRENT:
            bits |= ActuatorFaultBits.OVER_CURRENT
        if self.faults & Interlock.OVER_VOLTAGE:
            bits |= ActuatorFaultBits.OVER_VOLTAGE
        if codec_counters:
            if codec_counters.get("wrong_crc", 0):
                bits |= ActuatorFaultBits.COMMAND_CRC_ERROR
            if codec_counters.get("wrong_sequence", 0) or codec_counters.get("repeated", 0):
                bits |= ActuatorFaultBits.COMMAND_COUNTER_ERROR
        return bits
