"""Actuator modes as the controller sees them, and the mode manager that requests one.

The controller only requests; the firmware applies a request only along an allowed edge
and only when no fault forbids it. The manager plans along the same edge table
(``protocols.value_tables.ALLOWED_EDGES``, the contract the firmware applies) so it never
asks for an edge the firmware would refuse: it routes through PASSIVE instead.

Per step, for a target damping ``c`` [N*s/m] (:meth:`ModeManager.decide`):

1. any controller fault, or a non-finite target -> PASSIVE (duty 0);
2. REGEN when ``allow_regen``, the storage can take charge (state of charge from
   ActuatorStatus below ``regen_soc_high``, with hysteresis down to ``regen_soc_low``;
   unknown SOC or STORAGE_FULL: no) and ``c`` lies within the REGEN range of the
   actuator model;
3. ENERGY otherwise, with the duty from the model's inverse ``du(c, v)`` at the
   absorber velocity estimate (clamped to the achievable range).

OPEN (friction only) is a diagnostic mode: the manager never requests it.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

from controller.config import ModeConfig
from protocols.value_tables import ActuatorFaultBits, Mode, edge_allowed

if TYPE_CHECKING:  # the damping module is another concern's; only its API is used here
    from controller.damping import ActuatorModel

__all__ = ["ACTUATOR_BLOCKING_FAULTS", "ActuatorStatus", "ModeDecision", "ModeManager"]

#: Actuator fault bits that are faults for the controller too (-> PASSIVE). Not in it:
#: STORAGE_FULL (only forbids REGEN), COMMAND_TIMEOUT_LATCHED (the actuator's reaction to
#: our missing commands; it unlatches on a fresh stream, whatever mode we ask for), and
#: the command counter/CRC errors (link glitches, which E2E already judges).
ACTUATOR_BLOCKING_FAULTS = ActuatorFaultBits.OVER_CURRENT | ActuatorFaultBits.OVER_VOLTAGE


class ActuatorStatus(NamedTuple):
    """One decoded ActuatorStatus frame (immutable; a named tuple, cheap to make per frame).

    Attributes
    ----------
    mode : int
        Mode the actuator is in (:class:`Mode` value).
    soc : float
        Storage state of charge [0..1].
    fault_bits : int
        ``ActuatorFaultBits`` mask.
    applied_duty : float
        Duty applied to Dh.
    motor_speed_rad_s : float or None
        Motor shaft speed [rad/s].
    """

    mode: int
    soc: float
    fault_bits: int = 0
    applied_duty: float = 0.0
    motor_speed_rad_s: float | None = None

    @property
    def blocking_fault(self) -> bool:
        """Whether the actuator reports a fault that puts the controller in PASSIVE."""
        return bool(self.fault_bits & ACTUATOR_BLOCKING_FAULTS)

    @property
    def storage_full(self) -> bool:
        """Whether the storage refuses charge."""
        return bool(self.fault_bits & ActuatorFaultBits.STORAGE_FULL)


class ModeDecision(NamedTuple):
    """What the manager requests for one step (immutable; a named tuple, made every period).

    Attributes
    ----------
    mode : Mode
        Mode to request now.
    duty : float
        Duty in [0, 1] (0 outside ENERGY and REGEN).
    damping_n_s_per_m : float
        Damping the actuator model expects at ``mode`` and ``duty`` [N*s/m].
    clamped : int
        ``controller.damping.Clamp`` value: the target was below (-1) / above (+1) what
        ``mode`` can give, or reachable (0).
    desired : Mode
        The mode the manager wants; differs from ``mode`` while routing via PASSIVE.
    """

    mode: Mode
    duty: float
    damping_n_s_per_m: float
    clamped: int
    desired: Mode


class ModeManager:
    """Choose mode and duty for a target damping (see the module docstring).

    Parameters
    ----------
    config : ModeConfig
        Thresholds and ``allow_regen``.
    actuator_model : controller.damping.ActuatorModel
        The controller's model of the absorber (ranges per mode and ``du(c)``).
    """

    def __init__(self, config: ModeConfig, actuator_model: ActuatorModel) -> None:
        self.config = config
        self.model = actuator_model
        self._ranges = {m: actuator_model.damping_range(m) for m in (Mode.PASSIVE, Mode.ENERGY, Mode.REGEN)}
        self.passive_damping_n_s_per_m = self._ranges[Mode.PASSIVE].min_n_s_per_m
        self._regen_range = self._ranges[Mode.REGEN]
        self.reset()

    def reset(self) -> None:
        """Back to the boot assumption: actuator in PASSIVE, storage state unknown."""
        self.last_requested = Mode.PASSIVE
        self._regen_ok: bool | None = None

    def semi_active_range(self) -> tuple[float, float]:
        """Lowest and highest damping over ENERGY and REGEN [N*s/m] (the laws' default)."""
        energy, regen = self._ranges[Mode.ENERGY], self._ranges[Mode.REGEN]
        return (min(energy.min_n_s_per_m, regen.min_n_s_per_m), max(energy.max_n_s_per_m, regen.max_n_s_per_m))

    def regen_possible(self, status: ActuatorStatus | None) -> bool:
        """Update the SOC hysteresis with ``status`` and say whether REGEN may be asked for."""
        if status is None or not math.isfinite(status.soc) or status.storage_full:
            # Unknown storage: never push charge into it.
            self._regen_ok = None
            return False
        if status.soc >= self.config.regen_soc_high:
            self._regen_ok = False
        elif status.soc <= self.config.regen_soc_low or self._regen_ok is None:
            # A first reading below the high threshold is enough; the band between the
            # two thresholds only keeps whatever was decided before (no chatter).
            self._regen_ok = True
        return bool(self._regen_ok)

    def _passive(self, desired: Mode = Mode.PASSIVE) -> ModeDecision:
        self.last_requested = Mode.PASSIVE
        return ModeDecision(Mode.PASSIVE, 0.0, self.passive_damping_n_s_per_m, 0, desired)

    def decide(self, target_n_s_per_m: float, *, fault_active: bool,
               status: ActuatorStatus | None, velocity_m_s: float | None = None) -> ModeDecision:
        """Mode and duty to request for ``target_n_s_per_m`` this step.

        Parameters
        ----------
        target_n_s_per_m : float
            Damping the law asks for [N*s/m].
        fault_active : bool
            Any controller fault now (forces PASSIVE, and so never REGEN).
        status : ActuatorStatus or None
            Latest actuator status (its mode for the edge check, its SOC for REGEN);
            None when none has arrived.
        velocity_m_s : float, optional
            Absorber velocity estimate: the duty then makes up for the rectifier's diode
            drops (:meth:`controller.damping.ActuatorModel.duty_for_damping`); None (or
            not finite): eq. 31 alone.

        Returns
        -------
        ModeDecision
            Always a valid request: duty within [0, 1].
        """
        regen_ok = self.regen_possible(status)
        if fault_active or not math.isfinite(target_n_s_per_m):
            return self._passive()
        target = max(0.0, float(target_n_s_per_m))
        regen = self._regen_range
        if (self.config.allow_regen and regen_ok
                and regen.min_n_s_per_m <= target <= regen.max_n_s_per_m):
            desired = Mode.REGEN
        else:
            desired = Mode.ENERGY
        current = self.last_requested
        if status is not None:
            try:
                current = Mode(status.mode)
            except ValueError:  # an unknown reported mode: take the only safe edge
                current = Mode.PASSIVE
        if not edge_allowed(current, desired):
            return self._passive(desired)  # e.g. OPEN -> ENERGY: via PASSIVE
        if velocity_m_s is not None and not math.isfinite(velocity_m_s):
            velocity_m_s = None
        duty, clamped, damping = self.model.duty_for_damping(target, desired, velocity_m_s)
        if not 0.0 <= duty <= 1.0:  # defensive: the model clips, but a NaN must not pass
            return self._passive(desired)
        self.last_requested = desired
        return ModeDecision(desired, duty, damping, clamped, desired)
