"""The DBC's value tables and bit masks as Python enums, and the mode-transition contract.

Both sides of the bus speak these names: the codec decodes enum signals into them
(:data:`ENUM_SIGNALS`; a test checks they agree with ``suspension.dbc``), the firmware
applies :data:`ALLOWED_EDGES`, and the controller plans along them.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping


class Mode(enum.IntEnum):
    """Actuator mode (value table of ControllerCommand.RequestedMode and ActuatorStatus.Mode)."""

    PASSIVE = 0  # Db closes Rb: the fail-safe state
    ENERGY = 1   # Dh chopped by PWM onto Rh
    REGEN = 2    # De feeds the converter into the storage
    OPEN = 3     # all switches open (c0 only)


#: Transitions between distinct modes the firmware applies (staying is always allowed):
#: PASSIVE <-> ENERGY, REGEN, OPEN; ENERGY <-> REGEN; anything -> PASSIVE; OPEN only via
#: PASSIVE. The controller plans along these edges, the firmware refuses any other.
ALLOWED_EDGES: frozenset[tuple[Mode, Mode]] = frozenset(
    {(a, b) for x, y in ((Mode.PASSIVE, Mode.ENERGY), (Mode.PASSIVE, Mode.REGEN), (Mode.PASSIVE, Mode.OPEN),
                         (Mode.ENERGY, Mode.REGEN)) for a, b in ((x, y), (y, x))})


def edge_allowed(current: int, requested: int) -> bool:
    """Whether the firmware applies ``requested`` while in ``current`` (no faults).

    Values that are not modes are never allowed.
    """
    try:
        cur, req = Mode(current), Mode(requested)
    except ValueError:
        return False
    return cur is req or req is Mode.PASSIVE or (cur, req) in ALLOWED_EDGES


class ControllerState(enum.IntEnum):
    """Controller daemon state (value table of ControllerHeartbeat.State)."""

    INIT = 0
    RUN = 1
    PASSIVE = 2
    FAULT = 3
    STOPPING = 4


class ActuatorFaultBits(enum.IntFlag):
    """Bits of ActuatorStatus.FaultBits (what the actuator ECU reports)."""

    COMMAND_TIMEOUT_LATCHED = 1
    COMMAND_COUNTER_ERROR = 2
    COMMAND_CRC_ERROR = 4
    STORAGE_FULL = 8
    OVER_CURRENT = 16
    OVER_VOLTAGE = 32


class ControllerFaultBits(enum.IntFlag):
    """Bits of ControllerHeartbeat.FaultBits (what the controller reports)."""

    SENSOR_INVALID = 1
    SENSOR_TIMEOUT = 2
    ACTUATOR_STATUS_INVALID = 4
    OVERRUNS = 8
    BUS_ERROR = 16
    CONFIG_ERROR = 32


#: Signals decoded into an enum (the DBC value tables).
ENUM_SIGNALS: Mapping[str, type[enum.IntEnum]] = {
    "RequestedMode": Mode, "Mode": Mode, "State": ControllerState}
