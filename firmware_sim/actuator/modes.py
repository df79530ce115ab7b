"""Actuator modes, their switch states, and the transitions the firmware allows.

The controller requests a mode; the firmware applies it only along an allowed edge and
only when no fault forbids it (RELIABILITY.md, "Fail-safe").

====== ===== ============== ===== ===== ========================= ==========================
mode   value Dh             Db    De    damping                   power goes to
====== ===== ============== ===== ===== ========================= ==========================
PASSIVE  0   off            on    off   c(Rb), fixed (fail-safe)  heat in Rb (and Rm, diodes)
ENERGY   1   PWM at duty du off   off   c0 .. c(Rh), set by du    heat in Rh (and Rm, diodes)
REGEN    2   off            off   on    c(Rmax) .. c(Rmin), du    storage, converter loss
OPEN     3   off            off   off   c0 (friction only)        nowhere (diagnostics)
====== ===== ============== ===== ===== ========================= ==========================

:class:`~protocols.value_tables.Mode` and ``ALLOWED_EDGES`` are the contract's (``protocols.value_tables``).

Allowed edges (``ALLOWED_EDGES``; staying in a mode is always allowed)::

    any ------> PASSIVE            always, whatever the faults
    PASSIVE <-> ENERGY, REGEN, OPEN
    ENERGY  <-> REGEN              both semi-active: swap the load, keep control
    OPEN only via PASSIVE          a semi-active mode never drops straight to no damping

Interlocks: any other than ``STORAGE_FULL`` allows only PASSIVE (the current mode is
forced to PASSIVE too). ``STORAGE_FULL`` forbids REGEN only: a REGEN request is refused
and a mode already in REGEN falls back to PASSIVE (so damping never collapses to c0
when the converter stops accepting charge).
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Mapping
from types import MappingProxyType

from protocols.value_tables import ALLOWED_EDGES, Mode

__all__ = ["BLOCKING_INTERLOCKS", "SWITCHES", "Interlock", "Refusal", "Switches",
           "apply_request", "mode_allowed"]


class Interlock(enum.IntFlag):
    """Conditions that interlock the firmware's mode switch (combine with ``|``).

    Not the DBC's fault masks (``ActuatorFaultBits`` reported, ``ControllerFaultBits``
    received): what the mode switch itself takes into account."""

    NONE = 0
    #: The storage is at its upper voltage limit; the converter refuses charge.
    STORAGE_FULL = enum.auto()
    #: No valid command stream (timeout, stuck counter, CRC errors).
    COMMAND_INVALID = enum.auto()
    #: DC-side current above the datasheet's maximum.
    OVER_CURRENT = enum.auto()
    #: DC-link or storage voltage above its limit.
    OVER_VOLTAGE = enum.auto()
    #: The controller reports a fault of its own.
    CONTROLLER = enum.auto()


#: Faults after which only PASSIVE is allowed.
BLOCKING_INTERLOCKS = Interlock.COMMAND_INVALID | Interlock.OVER_CURRENT | Interlock.OVER_VOLTAGE | Interlock.CONTROLLER


class Refusal(enum.Enum):
    """Why a request was not applied as asked."""

    EDGE_NOT_ALLOWED = "transition not in the allowed edge set"
    FAULT_ACTIVE = "a fault is active: only PASSIVE is allowed"
    STORAGE_FULL = "storage full: REGEN is not allowed"
    UNKNOWN_MODE = "unknown mode value; allowed: 0..3"
    BAD_DUTY = "duty is not a finite number; the previous duty is kept"


@dataclasses.dataclass(frozen=True)
class Switches:
    """Which DC-side switches a mode uses (``dh_pwm``: Dh chopped at the duty)."""

    dh_pwm: bool
    db: bool
    de: bool


#: The switch state of every mode (the table in the module docstring).
SWITCHES: Mapping[Mode, Switches] = MappingProxyType({
    Mode.PASSIVE: Switches(dh_pwm=False, db=True, de=False),
    Mode.ENERGY: Switches(dh_pwm=True, db=False, de=False),
    Mode.REGEN: Switches(dh_pwm=False, db=False, de=True),
    Mode.OPEN: Switches(dh_pwm=False, db=False, de=False),
})





def mode_allowed(mode: Mode, faults: Interlock) -> bool:
    """Whether ``mode`` may stay active while ``faults`` are present."""
    if mode is Mode.PASSIVE:
        return True
    if faults & BLOCKING_INTERLOCKS:
        return False
    return not (mode is Mode.REGEN and faults & Interlock.STORAGE_FULL)


def apply_request(current: Mode, requested: int, faults: Interlock = Interlock.NONE) -> tuple[Mode, Refusal | None]:
    """Decide the mode to apply when ``requested`` arrives while in ``current``.

    Pure: no state, no I/O. A request is never an error (it comes off the bus); a refused
    request keeps the current mode, unless the faults forbid the current mode itself,
    in which case the result is PASSIVE.

    Parameters
    ----------
    current : Mode
        The mode the actuator is in.
    requested : int
        The mode asked for (a :class:`Mode` or its DBC value; other values are refused).
    faults : Fault
        The active faults and conditions.

    Returns
    -------
    new_mode : Mode
        The mode to apply now.
    refused : Refusal or None
        Why the request was not applied as asked; None when it was.

    Raises
    ------
    ValueError
        ``current`` is not a mode (a firmware bug, not an input error).
    """
    current = Mode(current)
    base = current if mode_allowed(current, faults) else Mode.PASSIVE
    try:
        req = Mode(requested)
    except ValueError:
        return base, Refusal.UNKNOWN_MODE
    if req is Mode.PASSIVE:
        return Mode.PASSIVE, None
    if faults & BLOCKING_INTERLOCKS:
        return Mode.PASSIVE, Refusal.FAULT_ACTIVE
    if req is Mode.REGEN and faults & Interlock.STORAGE_FULL:
        return base, Refusal.STORAGE_FULL
    if req is not base and (base, req) not in ALLOWED_EDGES:
        return base, Refusal.EDGE_NOT_ALLOWED
    return req, None
