"""The absorber's datasheet: every electrical and mechanical value with unit and provenance.

The shipped values live in ``datasheet.toml`` beside this module. The controller keeps
its own belief of a subset of them (``controller/actuator_model.toml``); a test checks
the two agree.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

from protocols.errors import ConfigError
from runtime.actuator_params import SHARED_ACTUATOR_SPECS
from runtime.config import Quantity, QuantitySpec, load_parsed, parse_quantities

#: What a datasheet file may hold: SI unit and the physically allowed range (sanity bounds).
DATASHEET_SPECS: dict[str, QuantitySpec] = {
    **SHARED_ACTUATOR_SPECS,
    "J": QuantitySpec("kg*m^2", 0.0, 10.0, doc="rotor + gear inertia at the motor shaft"),
    "pwm_freq_hz": QuantitySpec("Hz", 0.0, 1e6, doc="PWM frequency of switch Dh"),
    "inductance_h": QuantitySpec("H", 0.0, 1.0, doc="motor inductance in the conduction path"),
    "dc_link_capacitance_f": QuantitySpec("F", 0.0, 10.0, doc="rectifier output capacitor"),
    "storage_capacity_j": QuantitySpec("J", 0.0, 1e10, doc="usable storage energy"),
    "storage_v_min_v": QuantitySpec("V", 0.0, 1e4, doc="storage voltage when empty"),
    "storage_v_max_v": QuantitySpec("V", 0.0, 1e4, doc="storage voltage when full"),
    "max_dc_link_voltage_v": QuantitySpec("V", 0.0, 1e5, doc="DC-link voltage rating of the power stage"),
}


@dataclasses.dataclass(frozen=True)
class Datasheet:
    """The absorber as built, SI units (keys and units as in ``DATASHEET_SPECS``).

    Attributes
    ----------
    ke : float
        Back-EMF constant of the DC equivalent machine [V*s/rad].
    kt : float
        Torque constant per DC-side ampere [N*m/A].
    Rm, Rh, Rb : float
        Motor, energy-consumption and passive resistances [ohm].
    i_g : float
        Gear ratio [-].
    k_theta : float
        Rocker-arm angle per suspension travel [rad/m].
    J : float
        Rotor + gear inertia at the motor shaft [kg*m^2].
    c0 : float
        Mechanical friction at the absorber coordinate [N*s/m].
    diode_drop_v : float
        Forward drop of one rectifier diode [V].
    pwm_freq_hz : float
        Chopping frequency of switch Dh [Hz].
    inductance_h, dc_link_capacitance_f : float
        Conduction-path inductance [H] and DC-link capacitance [F] (switching model).
    converter_r_min_ohm, converter_r_max_ohm : float
        Input-resistance range of the regenerative converter [ohm].
    converter_efficiency : float
        Converter power out / power in [-].
    storage_capacity_j : float
        Usable energy of the storage between its voltage limits [J].
    storage_v_min_v, storage_v_max_v : float
        Storage voltage when empty and when full [V].
    max_current_a : float
        Peak DC-side current [A]: the ECU's over-current trip limit.
    max_dc_link_voltage_v : float
        DC-link voltage rating of the bridge and switches [V]: the ECU's over-voltage trip limit.
    provenance : mapping
        For every field, its :class:`~runtime.config.Quantity` (unit, source, note).
    """

    ke: float
    kt: float
    Rm: float
    Rh: float
    Rb: float
    i_g: float
    k_theta: float
    J: float
    c0: float
    diode_drop_v: float
    pwm_freq_hz: float
    inductance_h: float
    dc_link_capacitance_f: float
    converter_r_min_ohm: float
    converter_r_max_ohm: float
    converter_efficiency: float
    storage_capacity_j: float
    storage_v_min_v: float
    storage_v_max_v: float
    max_current_a: float
    max_dc_link_voltage_v: float
    provenance: Mapping[str, Quantity] = dataclasses.field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        if self.converter_r_min_ohm >= self.converter_r_max_ohm:
            raise ConfigError(f"converter_r_min_ohm {self.converter_r_min_ohm:g} must be below "
                              f"converter_r_max_ohm {self.converter_r_max_ohm:g}",
                              key="converter_r_min_ohm")
        if self.storage_v_min_v >= self.storage_v_max_v:
            raise ConfigError(f"storage_v_min_v {self.storage_v_min_v:g} must be below "
                              f"storage_v_max_v {self.storage_v_max_v:g}", key="storage_v_min_v")

    @functools.cached_property
    def motion_ratio(self) -> float:
        """Motor angle per absorber travel, i_g * k_theta [rad/m]."""
        return self.i_g * self.k_theta

    @property
    def mr_kg(self) -> float:
        """Inertance the rotor and gears add to the absorber, J * (i_g k_theta)^2 [kg]."""
        return self.J * self.motion_ratio ** 2

    def replace(self, **changes: float) -> Datasheet:
        """Return a copy with ``changes`` applied and validated (provenance ``assumed``).

        Raises
        ------
        ConfigError
            Unknown key, NaN, out-of-range value or an inverted range.
        """
        parsed = parse_quantities(changes, DATASHEET_SPECS, require_all=False)
        quantities = {**self.provenance, **parsed}
        return _from_quantities(quantities)


def default_datasheet_path() -> Path:
    """Path of the shipped datasheet."""
    return Path(str(resources.files("firmware_sim.actuator") / "datasheet.toml"))


def _from_quantities(quantities: Mapping[str, Quantity], file: str | None = None) -> Datasheet:
    try:
        return Datasheet(**{k: q.value for k, q in quantities.items()}, provenance=dict(quantities))
    except ConfigError as exc:
        exc.file = exc.file or file
        raise


def datasheet_from_mapping(data: Mapping[str, Any], *, file: str | None = None,
                           text: str | None = None) -> Datasheet:
    """Validate a datasheet table (see ``datasheet.toml``) into a :class:`Datasheet`.

    Raises
    ------
    ConfigError
        Unknown or missing key, wrong unit or source, NaN, out-of-range value, or a
        minimum not below its maximum (converter resistance, storage voltage).
    """
    return _from_quantities(parse_quantities(data, DATASHEET_SPECS, file=file, text=text), file)


def load_datasheet(path: str | Path | None = None) -> Datasheet:
    """Load the absorber datasheet from a TOML file (the shipped one when None).

    Raises
    ------
    ConfigError
        Missing file, TOML syntax error, or any invalid value (one line naming the key).
    """
    return load_parsed(path, default_datasheet_path(), datasheet_from_mapping)
