"""The absorber's electrical truth: rectified PM machine, DC link, the three loads, storage.

:class:`Actuator` holds the circuit's state and API; its steps run in the compiled kernel
(:mod:`firmware_sim.kernel`), where the equations below are written, once. Stepped at the
plant step with the absorber's relative velocity ``v`` (upper node minus
lower node, m/s). It returns the absorber force in the PHYSICS.md convention
``Fc = c * v`` (same sign as ``v``: the plant applies ``-force_n`` to the upper node and
``+force_n`` to the lower one), so mechanical power in is ``force_n * v >= 0``.

Model (and its simplifications):

- Motor speed ``w = i_g k_theta v``; the rotor and gear inertia is the plant's inerter
  ``mr`` and is not counted here (its kinetic energy is the plant's).
- The three-phase machine and its six-diode bridge are one DC equivalent: rectified EMF
  ``e = ke |w|`` (the 6-pulse ripple of the line-to-line EMF is ignored; ``ke`` is the
  DC-equivalent constant), two diodes in the conduction path at any instant (``2 Vd``),
  ``Rm`` and ``L`` the two phases in series. Current flows one way only (``i >= 0``);
  torque ``kt i`` opposes the motion, force ``F = i_g k_theta kt i``.
- The DC side sees a conductance ``g`` set by the mode (see
  :func:`firmware_sim.kernel.dc_load_conductance`):
  Dh chopping ``Rh`` (cycle average ``du / Rh``), Db on ``Rb``, De into a converter that
  emulates an input resistance in its range (conductance linear in ``du``) and passes
  ``eta`` of the power to the storage, or nothing (OPEN).
- Cycle-averaged (default): ``i = max(e - 2 Vd, 0) / (Rm + 1/g)``, algebraic, no L or C.
- Switching-resolved (``switching=True``): states ``i`` (through ``L``) and the DC-link
  capacitor voltage ``vc``; Dh is on for the first ``du`` of each PWM period. Integrated
  by the trapezoidal rule on sub-steps that end on every switching edge, so the discrete
  energy balance is exact; the plant step need not resolve the PWM (sub-stepping does).
  When the diodes block within a sub-step the inductor's residual energy is counted as
  diode heat. Its mean current tends to the averaged model as 1/f_pwm^2 (1.2 % low at
  1 kHz, under 0.01 % at the datasheet's 20 kHz).
- Storage: energy between its voltage limits, voltage linear in state of charge. In the
  step that fills it the converter takes only what fits (the rest of that step's power is
  its clamp loss) and refuses charge from then on; at the end of that step the firmware
  leaves REGEN for PASSIVE (the ``modes`` rule), so the damping falls back to ``c(Rb)``
  rather than collapsing to ``c0``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import numpy.typing as npt

from firmware_sim import kernel
from firmware_sim.actuator.datasheet import Datasheet
from firmware_sim.actuator.modes import Interlock, Refusal, apply_request
from protocols.errors import SbdsError
from protocols.value_tables import Mode

FloatArray = npt.NDArray[np.float64]


class ActuatorInputError(SbdsError, ValueError):
    """A value given to the actuator model is not physical (NaN, inf, non-positive step)."""


def circuit_constants(ds: Datasheet, substeps_per_pwm_period: int = 40) -> kernel.CircuitConstants:
    """The datasheet values the kernel's circuit step takes.

    Parameters
    ----------
    ds : Datasheet
        The absorber.
    substeps_per_pwm_period : int
        Switching model: sub-steps per PWM period.

    Returns
    -------
    CircuitConstants
    """
    return kernel.CircuitConstants(
        ke=ds.ke, kt=ds.kt, motion_ratio=ds.motion_ratio, rm_ohm=ds.Rm, rh_ohm=ds.Rh, rb_ohm=ds.Rb,
        diode_drop_v=ds.diode_drop_v, converter_r_min_ohm=ds.converter_r_min_ohm,
        converter_r_max_ohm=ds.converter_r_max_ohm, converter_efficiency=ds.converter_efficiency, c0=ds.c0,
        storage_capacity_j=ds.storage_capacity_j, inductance_h=ds.inductance_h,
        dc_link_capacitance_f=ds.dc_link_capacitance_f, pwm_freq_hz=ds.pwm_freq_hz,
        substeps_per_pwm_period=int(substeps_per_pwm_period))


@dataclasses.dataclass
class EnergyLedger:
    """Cumulative energy per component since the actuator was built [J].

    ``mechanical_in_j`` (integral of force * v) equals ``heat_j + stored_j + field_j``;
    ``conversion_j`` is nonzero only when ``kt`` differs from ``ke`` (a machine whose
    torque exceeds its EMF in SI turns the difference into loss).
    """

    mechanical_in_j: float = 0.0
    friction_j: float = 0.0
    motor_copper_j: float = 0.0
    diodes_j: float = 0.0
    rh_j: float = 0.0
    rb_j: float = 0.0
    converter_loss_j: float = 0.0
    conversion_j: float = 0.0
    stored_j: float = 0.0
    #: Energy in the inductor and the DC-link capacitor now (switching model only).
    field_j: float = 0.0

    @property
    def heat_j(self) -> float:
        """Every dissipation: friction, Rm, diodes, Rh, Rb, converter and conversion loss."""
        return (self.friction_j + self.motor_copper_j + self.diodes_j + self.rh_j + self.rb_j
                + self.converter_loss_j + self.conversion_j)

    @property
    def balance_error_j(self) -> float:
        """Mechanical energy in minus heat, stored and field energy (zero when it balances)."""
        return self.mechanical_in_j - self.heat_j - self.stored_j - self.field_j


@dataclasses.dataclass(frozen=True)
class ActuatorOutput:
    """What the actuator does over a step (floats) or a run of steps (arrays, one per step).

    Forces, current and link voltage are averages over the step; ``soc`` and
    ``storage_voltage_v`` are at its end; ``mode`` is the mode the step ran in.

    Attributes
    ----------
    force_n : float or ndarray
        Absorber force, electromagnetic plus friction, ``Fc`` convention (sign of v) [N].
    em_force_n, friction_force_n : float or ndarray
        Its electromagnetic and friction parts [N].
    motor_speed_rad_s : float or ndarray
        Motor shaft speed, signed [rad/s].
    emf_v : float or ndarray
        Rectified back-EMF ``ke |w|`` [V].
    current_a : float or ndarray
        DC-side current (>= 0) [A].
    dc_link_voltage_v : float or ndarray
        Voltage across the load [V].
    storage_voltage_v, soc : float or ndarray
        Storage voltage [V] and state of charge [-].
    mode : int or ndarray
        Mode value (see :class:`~firmware_sim.actuator.modes.Mode`).
    duty : float or ndarray
        Duty the step ran at.
    over_current : bool or ndarray
        Current above the datasheet's ``max_current_a``.
    """

    force_n: Any
    em_force_n: Any
    friction_force_n: Any
    motor_speed_rad_s: Any
    emf_v: Any
    current_a: Any
    dc_link_voltage_v: Any
    storage_voltage_v: Any
    soc: Any
    mode: Any
    duty: Any
    over_current: Any



def _output(ds: Datasheet, v: Any, i: Any, link: Any, em: Any, storage_j: Any, mode: Any,
            duty: Any) -> ActuatorOutput:
    soc = storage_j / ds.storage_capacity_j
    friction = ds.c0 * v
    return ActuatorOutput(
        force_n=em + friction, em_force_n=em, friction_force_n=friction,
        motor_speed_rad_s=ds.motion_ratio * v, emf_v=ds.ke * ds.motion_ratio * abs(v), current_a=i,
        dc_link_voltage_v=link,
        storage_voltage_v=ds.storage_v_min_v + soc * (ds.storage_v_max_v - ds.storage_v_min_v),
        soc=soc, mode=mode, duty=duty, over_current=i > ds.max_current_a)


def _finite_array(values: Any, name: str) -> FloatArray:
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ActuatorInputError(f"{name} must be numbers, got {type(values).__name__}") from exc
    if not np.all(np.isfinite(arr)):
        raise ActuatorInputError(f"{name} must be finite numbers (got NaN or inf)")
    return arr


class Actuator:
    """The absorber's electrical truth, stepped at the plant step.

    Holds the circuit's state (:attr:`state`, a kernel record) and steps it through the
    compiled kernel (:mod:`firmware_sim.kernel`), the same code the firmware co-simulates
    the plant with.

    Parameters
    ----------
    datasheet : Datasheet
        The absorber as built.
    mode : Mode
        Initial mode. Boots in PASSIVE (RELIABILITY.md); bench characterisation may build
        one directly in another mode (see :mod:`firmware_sim.actuator.identify`).
    duty : float
        Initial duty in [0, 1].
    soc : float
        Initial storage state of charge in [0, 1].
    switching : bool
        Resolve the PWM of Dh (inductor and DC-link capacitor states, ripple) instead of
        the cycle-averaged algebraic model. Much slower: for studies, not real time.
    substeps_per_pwm_period : int
        Sub-steps per PWM period in the switching model (at least 8); each on- and
        off-interval gets its share, ending exactly on the switching edges.

    Raises
    ------
    ActuatorInputError
        Duty or state of charge outside [0, 1], or too few sub-steps.
    """

    def __init__(self, datasheet: Datasheet, *, mode: Mode = Mode.PASSIVE, duty: float = 0.0,
                 soc: float = 0.5, switching: bool = False, substeps_per_pwm_period: int = 40) -> None:
        if substeps_per_pwm_period < 8:
            raise ActuatorInputError(f"substeps_per_pwm_period {substeps_per_pwm_period} is too small; "
                                     "allowed: >= 8")
        self._ds = datasheet
        self._switching = switching
        #: The datasheet values the kernel's circuit step takes.
        self.constants = circuit_constants(datasheet, substeps_per_pwm_period)
        #: The circuit's state (:data:`firmware_sim.kernel.ACTUATOR_STATE`), updated in place.
        self.state = kernel.new_actuator_state(Mode.PASSIVE, 0.0, 0.0)
        self.reset(mode=mode, duty=duty, soc=soc)

    def reset(self, *, mode: Mode = Mode.PASSIVE, duty: float = 0.0, soc: float = 0.5) -> None:
        """Back to a defined state: ``mode`` at ``duty``, storage at ``soc``, electrical state
        at rest, an empty ledger.

        Raises
        ------
        ActuatorInputError
            Duty or state of charge outside [0, 1].
        """
        if not (math.isfinite(duty) and 0.0 <= duty <= 1.0):
            raise ActuatorInputError(f"duty {duty} is out of range; allowed: [0, 1]")
        if not (math.isfinite(soc) and 0.0 <= soc <= 1.0):
            raise ActuatorInputError(f"soc {soc} is out of range; allowed: [0, 1]")
        self.state[:] = kernel.new_actuator_state(Mode(mode), float(duty), soc * self._ds.storage_capacity_j)

    # -- state -------------------------------------------------------------------------

    @property
    def datasheet(self) -> Datasheet:
        """The absorber as built."""
        return self._ds

    @property
    def mode(self) -> Mode:
        """Current mode."""
        return Mode(int(self.state[0]["mode"]))

    @property
    def duty(self) -> float:
        """Current duty in [0, 1]."""
        return float(self.state[0]["duty"])

    @property
    def switching(self) -> bool:
        """Whether the PWM is resolved."""
        return self._switching

    @property
    def soc(self) -> float:
        """Storage state of charge in [0, 1]."""
        return float(self.state[0]["storage_j"]) / self._ds.storage_capacity_j

    @property
    def storage_full(self) -> bool:
        """The storage is at its upper voltage limit."""
        return float(self.state[0]["storage_j"]) >= self._ds.storage_capacity_j

    @property
    def ledger(self) -> EnergyLedger:
        """A snapshot of the cumulative energy ledger."""
        return EnergyLedger(**{name: float(self.state[0][name]) for name in kernel.LEDGER_FIELDS})

    @property
    def last_fallback(self) -> Refusal | None:
        """Why the firmware last left a mode on its own (storage full), or None."""
        return Refusal.STORAGE_FULL if self.state[0]["fell_back"] else None

    def command(self, mode: int, duty: float, faults: Interlock = Interlock.NONE) -> Refusal | None:
        """Apply a mode/duty request along the allowed edges (firmware side).

        The duty is clamped to [0, 1]; a non-finite duty keeps the previous one. The
        storage-full condition is added to ``faults`` by the actuator itself.

        Parameters
        ----------
        mode : int
            Requested mode (a :class:`Mode` or its DBC value).
        duty : float
            Requested duty.
        faults : Interlock
            Active faults known to the firmware.

        Returns
        -------
        Refusal or None
            Why the request was not applied as asked, or None.
        """
        if self.storage_full:
            faults |= Interlock.STORAGE_FULL
        new, refused = apply_request(self.mode, mode, faults)
        self.state[0]["mode"] = int(new)
        try:
            value = float(duty)
        except (TypeError, ValueError):
            value = math.nan
        if math.isfinite(value):
            self.state[0]["duty"] = min(max(value, 0.0), 1.0)
        elif refused is None:
            refused = Refusal.BAD_DUTY
        return refused

    # -- stepping ----------------------------------------------------------------------

    def step(self, v_mps: float, dt_s: float) -> ActuatorOutput:
        """Advance one plant step at relative velocity ``v_mps`` held over ``dt_s``.

        Returns
        -------
        ActuatorOutput
            Floats for this step.

        Raises
        ------
        ActuatorInputError
            Velocity not finite, step not finite and positive.
        """
        try:
            v = float(v_mps)
        except (TypeError, ValueError) as exc:
            raise ActuatorInputError(f"velocity v_mps must be a number, got {type(v_mps).__name__}") from exc
        out = self.run(np.array([v]), dt_s)
        return ActuatorOutput(**{f.name: getattr(out, f.name)[0].item() for f in dataclasses.fields(ActuatorOutput)})

    def run(self, v_mps: npt.ArrayLike, dt_s: float) -> ActuatorOutput:
        """Advance one plant step per element of ``v_mps``.

        Mode and duty stay as commanded, except the storage-full fallback to PASSIVE.

        Parameters
        ----------
        v_mps : array_like
            Relative velocity per step [m/s].
        dt_s : float
            Plant step [s].

        Returns
        -------
        ActuatorOutput
            Arrays, one element per step.

        Raises
        ------
        ActuatorInputError
            Velocity not finite, step not finite and positive.
        """
        v = np.ascontiguousarray(np.atleast_1d(_finite_array(v_mps, "velocity v_mps")), dtype=np.float64)
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ActuatorInputError(f"step dt_s {dt_s} is not allowed; allowed: finite and > 0 s")
        n = v.size
        em, i, link, storage_j, duty = (np.empty(n) for _ in range(5))
        mode = np.empty(n, dtype=np.int64)
        kernel.run_circuit(self.constants, self.state, v, float(dt_s), self._switching, em, i, link, storage_j,
                           mode, duty)
        return _output(self._ds, v, i, link, em, storage_j, mode, duty)
