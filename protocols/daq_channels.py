"""The DAQ channels: every channel the rig can acquire, its SI unit and what it measures.

The names are what the DAQ link's ``configure`` message and its sample blocks carry
(:mod:`protocols.daq_wire`), so they belong to the contract: the bench asks for them by
name and never needs the simulator to know them. Each specimen provides its own list.
"""

from __future__ import annotations

import types
from collections.abc import Mapping
from typing import NamedTuple

from protocols.rig_wire import Specimen


class DaqChannel(NamedTuple):
    """One channel of the rig's DAQ.

    Attributes
    ----------
    name : str
        What the DAQ link calls it.
    unit : str
        SI unit of its samples.
    description : str
        What it measures, one line.
    """

    name: str
    unit: str
    description: str


_TABLE: tuple[DaqChannel, ...] = (
    # The rig's sensors on the road-wheel station.
    DaqChannel("sprung_acc", "m/s^2", "sprung mass acceleration (accelerometer)"),
    DaqChannel("sprung_disp", "m", "sprung mass displacement z_s (wire sensor; 0 when clamped)"),
    DaqChannel("exciter_disp", "m", "exciter displacement z_r (the road)"),
    DaqChannel("exciter_force", "N", "wheel pad load ku (zr - zu) + cu (vr - vu), compression positive"),
    DaqChannel("rocker_angle", "rad", "rocker arm angle: k_theta times the absorber stroke"),
    DaqChannel("motor_current", "A", "absorber motor current"),
    DaqChannel("motor_voltage", "V", "absorber DC link voltage"),
    # The model's truth for comparison (PHYSICS.md "Outputs").
    DaqChannel("dynamic_load", "-", "relative dynamic wheel load (truth)"),
    DaqChannel("deflection", "m", "dynamic suspension deflection zs - zu (truth)"),
    DaqChannel("inertial_acc", "m/s^2", "inertial mass acceleration (truth)"),
    DaqChannel("absorber_force", "N", "absorber force: circuit force plus inertial force (truth)"),
    DaqChannel("sbds_deformation", "m", "SBDS buffer deformation, 0 without SBDS (truth)"),
    DaqChannel("absorber_velocity", "m/s", "absorber relative velocity (truth)"),
    # The absorber's energy ledger, cumulative (balance residual: energy_in - energy_stored - heat_total).
    DaqChannel("energy_in", "J", "mechanical work into the absorber's circuit (force times relative velocity)"),
    DaqChannel("energy_stored", "J", "energy into the storage (REGEN, after the converter's efficiency)"),
    DaqChannel("heat_total", "J", "every dissipation: Rm, diodes, Rh, Rb, converter, friction"),
    DaqChannel("heat_rh", "J", "heat in the energy-consumption resistor Rh (ENERGY)"),
    DaqChannel("heat_rb", "J", "heat in the passive resistor Rb (PASSIVE)"),
    DaqChannel("heat_rm", "J", "heat in the motor's winding resistance Rm"),
    # The SBDS buffer alone on the single-DOF bench.
    DaqChannel("buffer_disp", "m", "buffer displacement (LVDT)"),
    DaqChannel("buffer_force", "N", "buffer force (load cell), compression positive"),
)

#: Every channel the rig can acquire, by name, in the order above.
CHANNELS: Mapping[str, DaqChannel] = types.MappingProxyType({c.name: c for c in _TABLE})

#: What the road-wheel station provides, in the order of its DAQ rows.
SUSPENSION_CHANNELS: tuple[str, ...] = (
    "sprung_acc", "sprung_disp", "exciter_disp", "exciter_force", "rocker_angle", "motor_current",
    "motor_voltage", "dynamic_load", "deflection", "inertial_acc", "absorber_force", "sbds_deformation",
    "absorber_velocity", "energy_in", "energy_stored", "heat_total", "heat_rh", "heat_rb", "heat_rm")

#: What the buffer bench provides, in the order of its DAQ rows (the exciter's own displacement
#: and force read the same as the buffer's there).
BUFFER_CHANNELS: tuple[str, ...] = ("buffer_disp", "buffer_force", "exciter_disp", "exciter_force")

#: The channels of each specimen.
SPECIMEN_CHANNELS: Mapping[Specimen, tuple[str, ...]] = types.MappingProxyType({
    Specimen.SUSPENSION: SUSPENSION_CHANNELS, Specimen.BUFFER: BUFFER_CHANNELS})


__all__ = ["BUFFER_CHANNELS", "CHANNELS", "DaqChannel", "SPECIMEN_CHANNELS", "SUSPENSION_CHANNELS"]
