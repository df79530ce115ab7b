"""What the firmware's plant (the truth) and the controller's own plant model (its belief)
share: the suspension parameter keys both name (specs, units and ranges) and the standard
gravity both take the relative dynamic load over."""

from __future__ import annotations

from runtime.config import QuantitySpec

#: Standard gravity [m/s^2] (the conventional value): the weight the relative dynamic load
#: is taken over, on both sides.
GRAVITY_MPS2 = 9.80665

#: Keys shared by ``firmware_sim/physics/suspension.toml`` and ``controller/plant_model.toml``.
SHARED_PLANT_SPECS: dict[str, QuantitySpec] = {
    "ms": QuantitySpec("kg", 0.0, 1e6, doc="sprung mass per road-wheel station"),
    "mu": QuantitySpec("kg", 0.0, 1e5, doc="unsprung mass: road wheel + balance elbow"),
    "mr": QuantitySpec("kg", 0.0, 1e5, lo_open=False, doc="inertance of the absorber (rotor + gears)"),
    "ks": QuantitySpec("N/m", 0.0, 1e9, doc="torsion bar stiffness at the suspension coordinate"),
    "ku": QuantitySpec("N/m", 0.0, 1e10, doc="wheel/track vertical stiffness"),
    "cu": QuantitySpec("N*s/m", 0.0, 1e7, lo_open=False, doc="wheel/track damping"),
    "kh": QuantitySpec("N/m", 0.0, 1e13, doc="SBDS stiffness at the suspension coordinate"),
    "ch": QuantitySpec("N*s/m", 0.0, 1e7, lo_open=False, doc="SBDS damping at the suspension coordinate"),
    "mh": QuantitySpec("kg", 0.0, 1e4, doc="SBDS node mass"),
    "Mh": QuantitySpec("m", 0.0, 1.0, doc="SBDS stroke limit (each way)"),
    "stop_k": QuantitySpec("N/m", 0.0, 1e12, doc="SBDS end-stop contact stiffness"),
    "stop_c": QuantitySpec("N*s/m", 0.0, 1e9, lo_open=False, doc="SBDS end-stop contact damping"),
}
