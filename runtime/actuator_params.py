"""The absorber's parameter keys that both sides name: the firmware's datasheet (the truth)
and the controller's actuator model (its belief) use these specs, units and ranges."""

from __future__ import annotations

from runtime.config import QuantitySpec

#: Keys shared by ``firmware_sim/actuator/datasheet.toml`` and ``controller/actuator_model.toml``.
SHARED_ACTUATOR_SPECS: dict[str, QuantitySpec] = {
    "ke": QuantitySpec("V*s/rad", 0.0, 100.0, doc="back-EMF constant (DC equivalent)"),
    "kt": QuantitySpec("N*m/A", 0.0, 100.0, doc="torque constant (DC equivalent)"),
    "Rm": QuantitySpec("ohm", 0.0, 100.0, doc="motor resistance in the conduction path"),
    "Rh": QuantitySpec("ohm", 0.0, 1e4, doc="energy-consumption resistor (switch Dh, PWM)"),
    "Rb": QuantitySpec("ohm", 0.0, 1e4, doc="passive fail-safe resistor (switch Db)"),
    "i_g": QuantitySpec("1", 1.0, 1e3, lo_open=False, doc="gear ratio"),
    "k_theta": QuantitySpec("rad/m", 0.0, 100.0, doc="rocker-arm angle per suspension travel"),
    "c0": QuantitySpec("N*s/m", 0.0, 1e4, lo_open=False, doc="mechanical friction"),
    "converter_r_min_ohm": QuantitySpec("ohm", 0.0, 1e4, doc="converter input resistance, lowest"),
    "converter_r_max_ohm": QuantitySpec("ohm", 0.0, 1e4, doc="converter input resistance, highest"),
    "converter_efficiency": QuantitySpec("1", 0.0, 1.0, doc="converter efficiency"),
    "diode_drop_v": QuantitySpec("V", 0.0, 5.0, lo_open=False, doc="forward drop of one rectifier diode"),
    "max_current_a": QuantitySpec("A", 0.0, 1e5, doc="peak DC-side current"),
}
