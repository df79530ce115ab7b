"""The absorber's electrical truth: rectified PM machine, DC link, the three loads, storage.

Stepped at the plant step with the absorber's relative velocity ``v`` (upper node minus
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
- The DC side sees a conductance ``g`` set by the mode (see :func:`load_conductance_s`):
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
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from firmware_sim.actuator.datasheet import Datasheet
from firmware_sim.actuator.modes import Interlock, Refusal, apply_request
from protocols.errors import SbdsError
from protocols.value_tables import Mode

FloatArray = npt.NDArray[np.float64]


class ActuatorInputError(SbdsError, ValueError):
    """A value given to the actuator model is not physical (NaN, inf, non-positive step)."""


def load_conductance_s(ds: Datasheet, mode: Mode, duty: float, *, storage_full: bool = False) -> float:
    """Cycle-averaged conductance the DC side of the rectifier sees [S].

    Parameters
    ----------
    ds : Datasheet
        The absorber.
    mode : Mode
        Operating mode.
    duty : float
        Duty in [0, 1]: PWM duty of Dh (ENERGY) or the converter's setting (REGEN,
        conductance linear from ``1/converter_r_max_ohm`` at 0 to ``1/converter_r_min_ohm``
        at 1); ignored in PASSIVE and OPEN.
    storage_full : bool
        The converter refuses charge (REGEN conducts nothing).

    Returns
    -------
    float
        Load conductance (0 = open circuit).
    """
    if mode is Mode.ENERGY:
        return duty / ds.Rh
    if mode is Mode.PASSIVE:
        return 1.0 / ds.Rb
    if mode is Mode.REGEN:
        if storage_full:
            return 0.0
        g_lo, g_hi = 1.0 / ds.converter_r_max_ohm, 1.0 / ds.converter_r_min_ohm
        return g_lo + duty * (g_hi - g_lo)
    return 0.0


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



@dataclasses.dataclass
class _Segment:
    """Per-step arrays of a run stretch spent in one mode."""

    v: FloatArray
    current_a: FloatArray
    link_v: FloatArray
    em_force_n: FloatArray
    storage_j: FloatArray
    mode: Mode
    duty: float


def _averaged_sample(ds: Datasheet, v: Any, g: float) -> tuple[Any, Any, Any]:
    """Cycle-averaged current [A], link voltage [V] and electromagnetic force [N] at ``v``.

    Operators and ``abs`` only, so one code path serves a float (one plant step) and an
    array (a run).
    """
    x = ds.ke * ds.motion_ratio * v
    drop = 2.0 * ds.diode_drop_v
    drive = x - 0.5 * (abs(x + drop) - abs(x - drop))  # sign(x) * max(|x| - 2 Vd, 0)
    gain = g / (1.0 + ds.Rm * g)  # 1 / (Rm + 1/g), finite at g = 0 (open circuit)
    i = abs(drive) * gain
    return i, abs(drive) - ds.Rm * i, (ds.motion_ratio * ds.kt * gain) * drive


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


def _array_total(values: FloatArray) -> float:
    return float(np.sum(values))


class Actuator:
    """The absorber's electrical truth, stepped at the plant step.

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
        if not (math.isfinite(duty) and 0.0 <= duty <= 1.0):
            raise ActuatorInputError(f"duty {duty} is out of range; allowed: [0, 1]")
        if not (math.isfinite(soc) and 0.0 <= soc <= 1.0):
            raise ActuatorInputError(f"soc {soc} is out of range; allowed: [0, 1]")
        if substeps_per_pwm_period < 8:
            raise ActuatorInputError(f"substeps_per_pwm_period {substeps_per_pwm_period} is too small; "
                                     "allowed: >= 8")
        self._ds = datasheet
        self._mode = Mode(mode)
        self._duty = float(duty)
        self._storage_j = soc * datasheet.storage_capacity_j
        self._switching = switching
        self._substeps = int(substeps_per_pwm_period)
        self._ledger = EnergyLedger()
        self._current_a = 0.0
        self._link_v = 0.0
        self._pwm_phase_s = 0.0
        #: Why the firmware last left a mode on its own (storage full), or None.
        self.last_fallback: Refusal | None = None

    # -- state -------------------------------------------------------------------------

    @property
    def datasheet(self) -> Datasheet:
        """The absorber as built."""
        return self._ds

    @property
    def mode(self) -> Mode:
        """Current mode."""
        return self._mode

    @property
    def duty(self) -> float:
        """Current duty in [0, 1]."""
        return self._duty

    @property
    def switching(self) -> bool:
        """Whether the PWM is resolved."""
        return self._switching

    @property
    def soc(self) -> float:
        """Storage state of charge in [0, 1]."""
        return self._storage_j / self._ds.storage_capacity_j

    @property
    def storage_full(self) -> bool:
        """The storage is at its upper voltage limit."""
        return self._storage_j >= self._ds.storage_capacity_j

    @property
    def ledger(self) -> EnergyLedger:
        """A snapshot of the cumulative energy ledger."""
        return dataclasses.replace(self._ledger)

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
        self._mode, refused = apply_request(self._mode, mode, faults)
        try:
            value = float(duty)
        except (TypeError, ValueError):
            value = math.nan
        if math.isfinite(value):
            self._duty = min(max(value, 0.0), 1.0)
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
        if self._switching:
            out = self.run(np.array([v_mps], dtype=np.float64), dt_s)
            return ActuatorOutput(**{f.name: getattr(out, f.name)[0].item()
                                     for f in dataclasses.fields(ActuatorOutput)})
        try:  # the scalar path runs every plant step: no array round trip
            v = float(v_mps)
        except (TypeError, ValueError) as exc:
            raise ActuatorInputError(f"velocity v_mps must be a number, got {type(v_mps).__name__}") from exc
        if not math.isfinite(v):
            raise ActuatorInputError("velocity v_mps must be a finite number (got NaN or inf)")
        self._check_step(dt_s)
        mode, duty = self._mode, self._duty
        i, link, em = self._averaged_step(v, dt_s)
        return _output(self._ds, v, i, link, em, self._storage_j, int(mode), duty)

    def step_force(self, v_mps: float, dt_s: float) -> tuple[float, float, float]:
        """:meth:`step` for the plant's hot loop: ``(force_n, current_a, dc_link_voltage_v)`` only.

        Same state update and ledger as :meth:`step`; the caller guarantees a finite float
        velocity and a valid step (the HIL reads them off its own state).
        """
        if self._switching:
            out = self.step(v_mps, dt_s)
            return out.force_n, out.current_a, out.dc_link_voltage_v
        i, link, em = self._averaged_step(v_mps, dt_s)
        return em + self._ds.c0 * v_mps, i, link

    def hot_loop_constants(self) -> tuple[float, float, float, float, float, float] | None:
        """Constants of the cycle-averaged model in the present mode, for a fused plant loop.

        ``(kem, drop, gain, kforce, c0, Rm)``: back-EMF per velocity ke*i_g*k_theta [V s/m],
        the two diode drops [V], 1/(Rm + 1/g) [S], force per rectified volt [N/V], friction
        [N s/m] and motor resistance [ohm] -- the arithmetic of :func:`_averaged_sample`.
        None where a step is more than algebra (switching model; REGEN, whose storage
        fills step by step): then :meth:`step` must be used.
        """
        if self._switching or self._mode is Mode.REGEN:
            return None
        ds = self._ds
        g = load_conductance_s(ds, self._mode, self._duty, storage_full=self.storage_full)
        gain = g / (1.0 + ds.Rm * g)
        return ds.ke * ds.motion_ratio, 2.0 * ds.diode_drop_v, gain, ds.motion_ratio * ds.kt * gain, ds.c0, ds.Rm

    def book_hot_loop(self, *, emf_vas: float, friction_w: float, copper_w: float, diodes_w: float,
                      load_w: float, dt_s: float, current_a: float, link_v: float) -> None:
        """Book a fused loop's summed powers (each times ``dt_s``) and its last electrical state."""
        self._book(emf_j=emf_vas * dt_s, friction_j=friction_w * dt_s, copper_j=copper_w * dt_s,
                   diodes_j=diodes_w * dt_s, load_j=load_w * dt_s, stored_j=0.0)
        self._current_a, self._link_v = current_a, link_v

    def _averaged_step(self, v: float, dt_s: float) -> tuple[float, float, float]:
        ds, mode = self._ds, self._mode
        i, link, em = _averaged_sample(ds, v, load_conductance_s(ds, mode, self._duty,
                                                                 storage_full=self.storage_full))
        stored, filled = 0.0, False
        if mode is Mode.REGEN:
            offered = ds.converter_efficiency * link * i * dt_s
            room = ds.storage_capacity_j - self._storage_j
            stored, filled = min(offered, room), offered >= room
        self._book_averaged(v, i, link, stored, dt_s, float)
        self._store(stored, filled)
        self._current_a, self._link_v = i, link
        self._fall_back_if_full()
        return i, link, em

    def run(self, v_mps: npt.ArrayLike, dt_s: float) -> ActuatorOutput:
        """Advance one plant step per element of ``v_mps`` (vectorised when averaged).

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
        v = np.atleast_1d(_finite_array(v_mps, "velocity v_mps"))
        self._check_step(dt_s)
        block = self._switching_block if self._switching else self._averaged_block
        segments: list[_Segment] = []
        start = 0
        while start < v.size:
            segments.append(block(v[start:], dt_s))
            start += segments[-1].v.size
            self._fall_back_if_full()
        if self._switching:
            self._ledger.field_j = (0.5 * self._ds.inductance_h * self._current_a ** 2
                                    + 0.5 * self._ds.dc_link_capacitance_f * self._link_v ** 2)

        def joined(name: str) -> FloatArray:
            return np.concatenate([getattr(s, name) for s in segments])

        return _output(self._ds, joined("v"), joined("current_a"), joined("link_v"), joined("em_force_n"),
                       joined("storage_j"), np.concatenate([np.full(s.v.size, int(s.mode)) for s in segments]),
                       np.concatenate([np.full(s.v.size, s.duty) for s in segments]))

    # -- internals ---------------------------------------------------------------------

    @staticmethod
    def _check_step(dt_s: float) -> None:
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ActuatorInputError(f"step dt_s {dt_s} is not allowed; allowed: finite and > 0 s")

    def _fall_back_if_full(self) -> None:
        if self._mode is Mode.REGEN and self.storage_full:
            self._mode, self.last_fallback = Mode.PASSIVE, Refusal.STORAGE_FULL

    def _store(self, stored_j: float, filled: bool) -> None:
        # Exactly full when it filled, so the fallback cannot miss it by a rounding error.
        self._storage_j = self._ds.storage_capacity_j if filled else self._storage_j + stored_j

    def _book(self, *, emf_j: float, friction_j: float, copper_j: float, diodes_j: float, load_j: float,
              stored_j: float) -> None:
        """Add a stretch's energies, all spent in the current mode, to the ledger."""
        ds, led = self._ds, self._ledger
        mech_em = emf_j * ds.kt / ds.ke  # force * v = (kt/ke) * e * i
        led.mechanical_in_j += mech_em + friction_j
        led.friction_j += friction_j
        led.motor_copper_j += copper_j
        led.diodes_j += diodes_j
        led.conversion_j += mech_em - emf_j
        if self._mode is Mode.REGEN:
            led.stored_j += stored_j
            led.converter_loss_j += load_j - stored_j
        elif self._mode is Mode.ENERGY:
            led.rh_j += load_j
        elif self._mode is Mode.PASSIVE:
            led.rb_j += load_j

    def _book_averaged(self, v: Any, i: Any, link: Any, stored_j: Any, dt_s: float,
                       total: Callable[[Any], float]) -> None:
        ds = self._ds
        self._book(emf_j=total(ds.ke * ds.motion_ratio * abs(v) * i) * dt_s, friction_j=total(ds.c0 * v * v) * dt_s,
                   copper_j=total(ds.Rm * i * i) * dt_s, diodes_j=total(2.0 * ds.diode_drop_v * i) * dt_s,
                   load_j=total(link * i) * dt_s, stored_j=total(stored_j))

    def _take_storage(self, offered_j: FloatArray) -> tuple[int, FloatArray, bool]:
        """Steps of ``offered_j`` the storage takes up to full, what it takes, whether it filled."""
        room = self._ds.storage_capacity_j - self._storage_j
        cum = np.cumsum(offered_j)
        if cum[-1] < room:
            return offered_j.size, offered_j, False
        n = int(np.searchsorted(cum, room, side="left")) + 1
        taken = offered_j[:n].copy()
        taken[-1] = room - (cum[n - 2] if n > 1 else 0.0)
        return n, taken, True

    def _averaged_block(self, v: FloatArray, dt_s: float) -> _Segment:
        ds, mode = self._ds, self._mode
        i, link, em = _averaged_sample(ds, v, load_conductance_s(ds, mode, self._duty,
                                                                 storage_full=self.storage_full))
        stored, filled = np.zeros(v.size), False
        if mode is Mode.REGEN:
            n, stored, filled = self._take_storage(ds.converter_efficiency * link * i * dt_s)
            v, i, link, em = v[:n], i[:n], link[:n], em[:n]
        storage_j = np.minimum(self._storage_j + np.cumsum(stored), ds.storage_capacity_j)
        self._book_averaged(v, i, link, stored, dt_s, _array_total)
        self._store(float(np.sum(stored)), filled)
        self._current_a, self._link_v = float(i[-1]), float(link[-1])
        return _Segment(v, i, link, em, storage_j, mode, self._duty)

    def _switching_block(self, v: FloatArray, dt_s: float) -> _Segment:
        """Integrate the switched circuit step by step until the mode changes (storage full)."""
        ds, mode, n = self._ds, self._mode, v.size
        charge, link_integral, storage_j = np.zeros(n), np.zeros(n), np.zeros(n)
        totals = {"copper_j": 0.0, "diodes_j": 0.0, "load_j": 0.0, "stored_j": 0.0}
        k = 0
        while k < n:
            charge[k], link_integral[k] = self._switching_step(float(v[k]), dt_s, totals)
            storage_j[k] = self._storage_j
            k += 1
            if mode is Mode.REGEN and self.storage_full:
                break
        v, i = v[:k], charge[:k] / dt_s
        self._book(emf_j=float(np.sum(ds.ke * ds.motion_ratio * np.abs(v) * charge[:k])),
                   friction_j=float(np.sum(ds.c0 * v * v)) * dt_s, **totals)
        em = np.sign(v) * (ds.motion_ratio * ds.kt) * i
        return _Segment(v, i, link_integral[:k] / dt_s, em, storage_j[:k], mode, self._duty)

    def _switching_step(self, v_mps: float, dt_s: float, totals: dict[str, float]) -> tuple[float, float]:
        """One plant step of the switched circuit; returns (charge [C], integral of vc [V*s])."""
        ds = self._ds
        src = ds.ke * ds.motion_ratio * abs(v_mps) - 2.0 * ds.diode_drop_v
        ind, cap, rm = ds.inductance_h, ds.dc_link_capacitance_f, ds.Rm
        period = 1.0 / ds.pwm_freq_hz
        h_max = period / self._substeps
        on_s = self._duty * period
        chopped = self._mode is Mode.ENERGY
        g_const = load_conductance_s(ds, self._mode, self._duty, storage_full=self.storage_full)
        regen = self._mode is Mode.REGEN
        room = ds.storage_capacity_j - self._storage_j
        i, vc, phase = self._current_a, self._link_v, self._pwm_phase_s
        charge = link_integral = copper = diodes = load = stored = 0.0
        filled = False
        left = dt_s
        while left > 1e-15 * dt_s:
            if chopped:
                on = phase < on_s
                g = 1.0 / ds.Rh if on else 0.0
                seg = min((on_s if on else period) - phase, left)
            else:
                g, seg = g_const, left
            m = max(1, math.ceil(seg / h_max - 1e-9))
            h = seg / m
            a, b = h / (2.0 * ind), h / (2.0 * cap)
            for _ in range(m):
                # Trapezoidal rule: (x1 - x0)/h = A x_mid + u, so the energy balances exactly.
                m11, m22 = 1.0 + a * rm, 1.0 + b * g
                r1 = i * (1.0 - a * rm) - a * vc + 2.0 * a * src
                r2 = vc * (1.0 - b * g) + b * i
                det = m11 * m22 + a * b
                i1 = (r1 * m22 - a * r2) / det
                if i1 >= 0.0:
                    vc1 = (m11 * r2 + b * r1) / det
                    im = 0.5 * (i + i1)
                    charge += im * h
                    copper += rm * im * im * h
                    diodes += 2.0 * ds.diode_drop_v * im * h
                else:
                    # Diodes block: the inductor's residual energy ends as diode heat.
                    i1, vc1 = 0.0, vc * (1.0 - b * g) / m22
                    diodes += 0.5 * ind * i * i
                vm = 0.5 * (vc + vc1)
                link_integral += vm * h
                p_load_j = g * vm * vm * h
                load += p_load_j
                if regen:
                    stored += min(ds.converter_efficiency * p_load_j, room - stored)
                    if stored >= room:
                        filled = True
                        g = g_const = 0.0  # the converter refuses charge from here on
                i, vc = i1, vc1
            left -= seg
            phase += seg
            if phase >= period * (1.0 - 1e-12):
                phase = 0.0
        self._current_a, self._link_v, self._pwm_phase_s = i, vc, phase
        self._store(stored, filled)
        for key, value in (("copper_j", copper), ("diodes_j", diodes), ("load_j", load), ("stored_j", stored)):
            totals[key] += value
        return charge, link_integral
