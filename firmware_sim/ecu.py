"""The actuator ECU's firmware logic: command acceptance, watchdog and fail-safe.

The ECU boots in PASSIVE (Db on Rb) and stays there until the command stream is VALID
(E2E state machine of ``protocols.e2e``). With no usable command for
``command_timeout_s`` (default 50 ms, RELIABILITY.md) it falls to PASSIVE and latches
there until the stream is VALID again with fresh, incrementing counters. The watchdog
runs on the wall clock in real-time and lockstep alike.

In real time a command also has to be fresh in time, not only in its counter: the link
passes when the SensorFrame it answers (its PlantStep) went out, and the watchdog times the
newest sample a usable command has answered instead of the command's arrival. A command
answering a sample older than the timeout is stale and not applied, and the latch opens only
on commands answering samples sent after the trip. So a bus or bridge that delays frames
(commands of a dead controller still queued) neither stretches the time to PASSIVE nor
unlatches the ECU (RELIABILITY.md tests 1 and 2).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

from firmware_sim.actuator.circuit import Actuator
from firmware_sim.actuator.modes import Interlock, Refusal
from protocols.can_codec import DecodedFrame
from protocols.e2e import E2EState
from protocols.value_tables import ActuatorFaultBits, Mode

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
        Wall clock [s] (injected for tests).
    """

    def __init__(self, actuator: Actuator, *, command_timeout_s: float = COMMAND_TIMEOUT_S,
                 unlatch_frames: int = UNLATCH_FRAMES, clock: Callable[[], float] = time.monotonic) -> None:
        if not command_timeout_s > 0:
            raise ValueError(f"command_timeout_s {command_timeout_s}; allowed: > 0")
        self.actuator = actuator
        self.command_timeout_s = float(command_timeout_s)
        self.unlatch_frames = max(1, int(unlatch_frames))
        self._fresh = 0
        self.clock = clock
        self.lockstep = False
        self.pending_since_s: float | None = None
        self.latched = True  # boot: PASSIVE until the stream is VALID
        self.latched_since_s = clock()
        self.last_valid_s: float | None = None
        self.last_refusal: Refusal | None = None
        self.counters = EcuCounters()
        self.faults = Interlock.NONE
        self.actuator.command(Mode.PASSIVE, 0.0, Interlock.COMMAND_INVALID)
        self.passive_since_s: float | None = clock()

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
            Wall-clock time of arrival (default: the clock).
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
        self.pending_since_s = None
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

    def request_sent(self, now_s: float | None = None) -> None:
        """Lockstep: the plant has just asked for a command (sent its sensor frame).

        From then on the watchdog times the oldest unanswered request instead of the last
        command: in lockstep the controller speaks only when asked, so a firmware that was
        itself busy between two requests must not count that as the controller's silence.
        """
        self.lockstep = True
        if self.pending_since_s is None:
            self.pending_since_s = self.clock() if now_s is None else now_s

    def tick(self, now_s: float | None = None) -> bool:
        """Run the watchdog; return True when it has just tripped to PASSIVE."""
        now = self.clock() if now_s is None else now_s
        if self.latched:
            return False
        if self.lockstep:
            late = self.pending_since_s is not None and now - self.pending_since_s > self.command_timeout_s
        else:
            late = self.last_valid_s is None or now - self.last_valid_s > self.command_timeout_s
        if late:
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
