"""The absorber's energy ledger of a bench test, from the DAQ's cumulative ledger channels.

The rig's station records the actuator's ledger as cumulative energies (``energy_in``, the
mechanical work into the absorber's circuit; ``energy_stored``, into the storage after
the converter; ``heat_total``, every dissipation; and its parts ``heat_rh``, ``heat_rb``,
``heat_rm``; ``protocols.daq_channels``). A test's ledger is what they gained over the
recording (first to last sample): the energy into the storage, the heat in Rh, Rb and Rm,
the mean harvested power (stored energy over the recorded time) and the balance residual
(work in minus stored minus heat, over the work in: zero up to the recording's float32
resolution when nothing is lost from the books).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from bench.testdata import TestData

#: The ledger channels a recording must have for a ledger (protocols.daq_channels).
LEDGER_CHANNELS = ("energy_in", "energy_stored", "heat_total", "heat_rh", "heat_rb", "heat_rm")


@dataclasses.dataclass(frozen=True)
class EnergyLedger:
    """What the absorber did with the energy of one test [J, W, %].

    Attributes
    ----------
    energy_in_j : float
        Mechanical work into the absorber's circuit.
    stored_j : float
        Energy into the storage.
    heat_j : float
        Every dissipation.
    heat_rh_j, heat_rb_j, heat_rm_j : float
        Heat in the energy-consumption resistor, the passive resistor and the motor.
    harvested_power_w : float
        Mean power into the storage over the recording.
    residual_pct : float
        ``100 (energy_in - stored - heat) / energy_in`` (NaN without work in).
    """

    energy_in_j: float
    stored_j: float
    heat_j: float
    heat_rh_j: float
    heat_rb_j: float
    heat_rm_j: float
    harvested_power_w: float
    residual_pct: float

    def json_fields(self) -> dict[str, Any]:
        """The ``results.json`` fields (NaN as null)."""
        return {k: (v if math.isfinite(v) else None) for k, v in dataclasses.asdict(self).items()}


def _gain(test: TestData, name: str) -> float:
    x = test.channels[name]
    finite = x[np.isfinite(x)]  # a DAQ gap is NaN; the ledger is cumulative, so its ends suffice
    return float(finite[-1] - finite[0]) if finite.size else math.nan


def energy_ledger(test: TestData) -> EnergyLedger | None:
    """The ledger of ``test`` (module docstring), None when it has no ledger channels (a
    recording made before the station had them, or the buffer bench)."""
    if not all(name in test.channels for name in LEDGER_CHANNELS):
        return None
    g = {name: _gain(test, name) for name in LEDGER_CHANNELS}
    work = g["energy_in"]
    residual = 100.0 * (work - g["energy_stored"] - g["heat_total"]) / work if work > 0 else math.nan
    return EnergyLedger(work, g["energy_stored"], g["heat_total"], g["heat_rh"], g["heat_rb"], g["heat_rm"],
                        g["energy_stored"] / test.duration_s, residual)


__all__ = ["LEDGER_CHANNELS", "EnergyLedger", "energy_ledger"]
