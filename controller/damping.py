"""The controller's model of the absorber: damping from the duty and duty for a damping.

PHYSICS.md eqs. 30-31. Every mode makes the rectifier's DC side see a load conductance
``g`` (``1/Rd``), and the damping is

    c(g, v) = c0 + ke kt (i_g k_theta)^2 / (Rm + 1/g) * max(0, 1 - v_d / |v|)

with ``g = du / Rh`` in ENERGY (Rd = Rh/du), ``1/Rb`` in PASSIVE, a conductance linear in
``du`` from ``1/converter_r_max_ohm`` to ``1/converter_r_min_ohm`` in REGEN, and 0 in
OPEN. The last factor is the rectifier: two diodes conduct at any instant, and the
current flows only once the back-EMF ``ke i_g k_theta |v|`` exceeds their drops ``2 Vd``,
so at absorber velocity ``v`` the electromagnetic part of the force falls short of eq. 31
by ``v_d / |v|`` (``v_d = 2 Vd / (ke i_g k_theta)``, 8.9 mm/s with the shipped values: 18 %
at 0.05 m/s). Given the velocity, :meth:`ActuatorModel.duty_for_damping` asks for the
conductance that makes up for it (where the mode's range allows); without one it maps by
eq. 31 alone.

This is the controller's belief (its own file, ``actuator_model.toml``); the firmware's
circuit (PWM ripple, storage limits) is the truth it is tested against. One mapping,
written once for one float (the control loop's case, every period); arrays go through it
element by element. No I/O besides the loader.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from protocols.errors import ConfigError, SbdsError
from protocols.value_tables import Mode
from runtime.actuator_params import SHARED_ACTUATOR_SPECS
from runtime.config import Quantity, QuantitySpec, load_parsed, parse_quantities

__all__ = [
    "CURRENT_SHARE",
    "MODEL_SPECS",
    "ActuatorModel",
    "Clamp",
    "DampingDomainError",
    "DampingRange",
    "DutyResult",
    "LinearityDeviation",
    "Mode",
    "default_model_path",
    "load_actuator_model",
]

FloatArray = npt.NDArray[np.float64]


class Clamp(enum.IntEnum):
    """Whether a target damping was outside the achievable range, and on which side."""

    LOW = -1
    NONE = 0
    HIGH = 1


class DampingDomainError(SbdsError, ValueError):
    """A duty or target damping given to the model is not a valid number for it."""


#: What ``actuator_model.toml`` may hold (the datasheet's keys the controller believes in).
MODEL_SPECS: dict[str, QuantitySpec] = dict(SHARED_ACTUATOR_SPECS)

#: Share of ``max_current_a`` the mapping lets the current reach at the estimated speed
#: (assumed: room for the speed to grow within a control period and for the estimate's
#: error before the ECU's over-current trip, firmware_sim/protection.py).
CURRENT_SHARE = 0.75

#: Relative tolerance within which a target equals a fixed mode's damping.
FIXED_MODE_RTOL = 1e-12


@dataclasses.dataclass(frozen=True)
class DampingRange:
    """Damping a mode can give, from ``min_n_s_per_m`` to ``max_n_s_per_m`` (equal: fixed)."""

    min_n_s_per_m: float
    max_n_s_per_m: float


class DutyResult(NamedTuple):
    """Duty chosen for a target damping: floats for a float target, arrays shaped like
    an array of targets (a named tuple: the control loop makes one every period).

    Attributes
    ----------
    duty : float or ndarray
        Duty in [0, 1] (0 in PASSIVE and OPEN, where it does nothing).
    clamped : int or ndarray of int8
        :class:`Clamp` value: LOW/HIGH when the target was below/above what the mode can
        give (at the velocity given, if one was) and the nearest end was taken, NONE when
        it was reachable.
    damping_n_s_per_m : float or ndarray
        The damping the model expects at ``duty`` (and at the velocity, if given).
    """

    duty: Any
    clamped: Any
    damping_n_s_per_m: Any

    @property
    def any_clamped(self) -> bool:
        """Whether any target was out of reach."""
        return bool(np.any(np.asarray(self.clamped) != Clamp.NONE))


@dataclasses.dataclass(frozen=True)
class LinearityDeviation:
    """Largest gap between c(du) and its chord ``c(0) + (c(1) - c(0)) du``.

    Attributes
    ----------
    duty : float
        Duty where the gap is largest.
    deviation_n_s_per_m : float
        The gap there (c lies above the chord: the curve is concave).
    relative_to_span : float
        The gap over ``c(1) - c(0)``.
    """

    duty: float
    deviation_n_s_per_m: float
    relative_to_span: float


def _as_array(values: Any, name: str) -> FloatArray:
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DampingDomainError(f"{name} must be numbers, got {type(values).__name__}") from exc
    if not np.all(np.isfinite(arr)):
        raise DampingDomainError(f"{name} must be finite (got NaN or inf); allowed: finite numbers >= 0")
    if np.any(arr < 0.0):
        raise DampingDomainError(f"{name} {float(np.min(arr)):g} is negative; allowed: >= 0")
    return arr


def _flag_bounds(lo: float, hi: float) -> tuple[float, float]:
    """The bounds a target is flagged LOW/HIGH against: the range, widened by
    FIXED_MODE_RTOL where it is one value (a fixed mode), so that value itself is NONE."""
    if lo == hi:
        tol = FIXED_MODE_RTOL * max(abs(lo), 1.0)
        return lo - tol, hi + tol
    return lo, hi


def _mode(mode: int) -> Mode:
    if type(mode) is Mode:  # the loop passes members: no enum lookup per call
        return mode
    try:
        return Mode(mode)
    except ValueError as exc:
        allowed = ", ".join(f"{m.name}={m.value}" for m in Mode)
        raise DampingDomainError(f"unknown mode {mode!r}; allowed: {allowed}") from exc


def _finite_velocity(velocity_m_s: float | None) -> float | None:
    if velocity_m_s is None:
        return None
    v = float(velocity_m_s)
    if not math.isfinite(v):
        raise DampingDomainError("velocity must be finite (got NaN or inf); allowed: a finite number or None")
    return v


@dataclasses.dataclass(frozen=True)
class ActuatorModel:
    """The controller's belief of the absorber (keys and units as in ``MODEL_SPECS``).

    Attributes
    ----------
    ke : float
        Back-EMF constant [V*s/rad].
    kt : float
        Torque constant [N*m/A].
    Rm, Rh, Rb : float
        Motor, energy-consumption and passive resistances [ohm].
    i_g : float
        Gear ratio [-].
    k_theta : float
        Rocker-arm angle per suspension travel [rad/m].
    c0 : float
        Mechanical friction [N*s/m].
    converter_r_min_ohm, converter_r_max_ohm : float
        Input-resistance range of the regenerative converter [ohm].
    converter_efficiency : float
        Converter power out / power in [-].
    diode_drop_v : float
        Forward drop of one rectifier diode [V] (two conduct at any instant).
    max_current_a : float
        Peak DC-side current [A] (above it the actuator reports over-current).
    provenance : mapping
        For every field, its :class:`~runtime.config.Quantity`.

    Raises
    ------
    ConfigError
        ``converter_r_min_ohm`` not below ``converter_r_max_ohm``.
    """

    ke: float
    kt: float
    Rm: float
    Rh: float
    Rb: float
    i_g: float
    k_theta: float
    c0: float
    converter_r_min_ohm: float
    converter_r_max_ohm: float
    converter_efficiency: float
    diode_drop_v: float
    max_current_a: float
    provenance: Mapping[str, Quantity] = dataclasses.field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        if self.converter_r_min_ohm >= self.converter_r_max_ohm:
            raise ConfigError(f"converter_r_min_ohm {self.converter_r_min_ohm:g} must be below "
                              f"converter_r_max_ohm {self.converter_r_max_ohm:g}", key="converter_r_min_ohm")

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], *, file: str | None = None,
                     text: str | None = None) -> ActuatorModel:
        """Build from ``key -> number | Quantity | {value, unit, source, note}``.

        Raises
        ------
        ConfigError
            Unknown or missing key, wrong unit or source, NaN or out-of-range value.
        """
        data = {k: dataclasses.asdict(v) if isinstance(v, Quantity) else v for k, v in values.items()}
        q = parse_quantities(data, MODEL_SPECS, file=file, text=text)
        try:
            return cls(**{k: v.value for k, v in q.items()}, provenance=q)
        except ConfigError as exc:
            exc.file = exc.file or file
            raise

    # -- the mapping -------------------------------------------------------------------

    @property
    def motion_ratio(self) -> float:
        """Motor angle per absorber travel, i_g * k_theta [rad/m]."""
        return self.i_g * self.k_theta

    @functools.cached_property
    def gain_n_s_ohm_per_m(self) -> float:
        """``K = ke kt (i_g k_theta)^2``: damping times circuit resistance [N*s*ohm/m]
        (computed once: the control loop maps damping to duty every period)."""
        return self.ke * self.kt * self.motion_ratio ** 2

    def _conductance_span(self, mode: Mode) -> tuple[float, float]:
        """Load conductance at duty 0 and its increase to duty 1 [S]."""
        if mode is Mode.ENERGY:
            return 0.0, 1.0 / self.Rh
        if mode is Mode.REGEN:
            g_lo = 1.0 / self.converter_r_max_ohm
            return g_lo, 1.0 / self.converter_r_min_ohm - g_lo
        return (1.0 / self.Rb if mode is Mode.PASSIVE else 0.0), 0.0

    @property
    def max_force_n(self) -> float:
        """Largest electromagnetic force the absorber gives, at its peak current [N]."""
        return self.kt * self.motion_ratio * self.max_current_a

    @functools.cached_property
    def dead_velocity_m_s(self) -> float:
        """``v_d = 2 Vd / (ke i_g k_theta)``: below this absorber speed the rectifier
        conducts nothing [m/s]."""
        return 2.0 * self.diode_drop_v / (self.ke * self.motion_ratio)

    def delivery(self, velocity_m_s: float | None) -> float:
        """Share of the eq. 31 electromagnetic damping the diodes let through at
        ``velocity_m_s``: ``max(0, 1 - v_d / |v|)``; 1 for None (velocity unknown)."""
        if velocity_m_s is None:
            return 1.0
        speed = abs(velocity_m_s)
        vd = self.dead_velocity_m_s
        return 1.0 - vd / speed if speed > vd else 0.0

    def _electromagnetic(self, g: float) -> float:
        """Eq. 31 without friction: ``K g / (1 + Rm g)`` [N*s/m]."""
        return self.gain_n_s_ohm_per_m * g / (1.0 + self.Rm * g)

    def _conductance_of(self, em: float) -> float:
        """:meth:`_electromagnetic` inverted (``em`` within the mode's range)."""
        return em / (self.gain_n_s_ohm_per_m - self.Rm * em)

    def _damping(self, duty: float, mode: Mode, velocity_m_s: float | None) -> float:
        g0, dg = self._conductance_span(mode)
        return self.c0 + self.delivery(velocity_m_s) * self._electromagnetic(g0 + dg * duty)

    def _em_span(self, mode: Mode, share: float, velocity_m_s: float | None) -> tuple[float, float]:
        """Eq. 31's electromagnetic damping at duty 0 and the highest the mapping asks for:
        duty 1, or less where the current at ``velocity_m_s`` would pass CURRENT_SHARE of
        ``max_current_a`` (above the limit the ECU trips the power stage to PASSIVE)."""
        g0, dg = self._conductance_span(mode)
        em_lo, em_hi = self._electromagnetic(g0), self._electromagnetic(g0 + dg)
        if share > 0.0 and velocity_m_s is not None:  # share > 0 implies |v| > v_d >= 0
            # kt i_g k_theta i = share em |v|: the force the current makes.
            em_cap = CURRENT_SHARE * self.max_force_n / (share * abs(velocity_m_s))
            em_hi = max(em_lo, min(em_hi, em_cap))
        return em_lo, em_hi

    def _duty(self, target: float, mode: Mode, velocity_m_s: float | None) -> tuple[float, int, float]:
        """The one mapping: ``(duty, clamp, expected damping)`` for one float target."""
        if not math.isfinite(target):
            raise DampingDomainError("target damping must be finite (got NaN or inf); allowed: finite numbers >= 0")
        if target < 0.0:
            raise DampingDomainError(f"target damping {target:g} is negative; allowed: >= 0")
        g0, dg = self._conductance_span(mode)
        share = self.delivery(velocity_m_s)
        em_lo, em_hi = self._em_span(mode, share, velocity_m_s)
        lo, hi = _flag_bounds(self.c0 + share * em_lo, self.c0 + share * em_hi)
        clamp = Clamp.LOW if target < lo else (Clamp.HIGH if target > hi else Clamp.NONE)
        if dg == 0.0:
            duty = 0.0
        else:
            # Where the diodes pass nothing (|v| <= v_d) no duty changes the force now:
            # take eq. 31's, the neutral choice for when the speed picks up.
            em = (target - self.c0) / share if share > 0.0 else target - self.c0
            g = self._conductance_of(min(max(em, em_lo), em_hi))
            duty = min(max((g - g0) / dg, 0.0), 1.0)
        return duty, int(clamp), self.c0 + share * self._electromagnetic(g0 + dg * duty)

    def damping_n_s_per_m(self, duty: npt.ArrayLike, mode: int = Mode.ENERGY,
                          velocity_m_s: float | None = None) -> Any:
        """Damping coefficient at ``duty`` in ``mode`` (eqs. 30-31) [N*s/m].

        Parameters
        ----------
        duty : float or array_like
            Duty in [0, 1].
        mode : Mode
            Mode (the duty does nothing in PASSIVE and OPEN).
        velocity_m_s : float, optional
            Absorber velocity: the damping then is force over velocity with the diode
            drops (module docstring); None: eq. 31 alone.

        Returns
        -------
        float or ndarray
            A float for a float duty, else an array shaped like ``duty``.

        Raises
        ------
        DampingDomainError
            Duty NaN, infinite, negative or above 1; velocity not finite; unknown mode.
        """
        m, v = _mode(mode), _finite_velocity(velocity_m_s)
        if isinstance(duty, float) and 0.0 <= duty <= 1.0:  # NaN fails the range test
            return self._damping(duty, m, v)
        du = _as_array(duty, "duty")
        if np.any(du > 1.0):
            raise DampingDomainError(f"duty {float(np.max(du)):g} is above 1; allowed: [0, 1]")
        return np.vectorize(lambda d: self._damping(float(d), m, v), otypes=[np.float64])(du)

    def damping_range(self, mode: int = Mode.ENERGY, velocity_m_s: float | None = None) -> DampingRange:
        """Damping reachable in ``mode`` (ENERGY [c0, c(Rh)], PASSIVE c(Rb), REGEN
        [c(Rmax), c(Rmin)], OPEN c0), at ``velocity_m_s`` when given (the diode drops,
        and the current limit on what :meth:`duty_for_damping` asks for).

        Raises
        ------
        DampingDomainError
            Unknown mode; velocity not finite.
        """
        m, v = _mode(mode), _finite_velocity(velocity_m_s)
        share = self.delivery(v)
        em_lo, em_hi = self._em_span(m, share, v)
        return DampingRange(self.c0 + share * em_lo, self.c0 + share * em_hi)

    def duty_for_damping(self, target_n_s_per_m: npt.ArrayLike, mode: int = Mode.ENERGY,
                         velocity_m_s: float | None = None) -> DutyResult:
        """Duty that gives ``target_n_s_per_m`` in ``mode``; out-of-range targets clamp.

        A target outside what the mode can give gets the duty of the nearest end and is
        flagged LOW or HIGH. In PASSIVE and OPEN the duty is 0 and the flag says how the
        fixed damping compares with the target. With the absorber velocity the duty
        makes up for the diode drops, so the force over the velocity is the target
        wherever the mode's range reaches it at that speed, and it keeps the current within
        :data:`CURRENT_SHARE` of ``max_current_a`` (a target above that clamps HIGH).

        Parameters
        ----------
        target_n_s_per_m : float or array_like
            Target damping coefficients (finite, >= 0) [N*s/m].
        mode : Mode
            Mode to realise them in.
        velocity_m_s : float, optional
            Absorber velocity the duty will act at [m/s]; None: eq. 31 alone.

        Returns
        -------
        DutyResult
            Floats for a float target, else arrays shaped like the target.

        Raises
        ------
        DampingDomainError
            Target NaN, infinite or negative; velocity not finite; unknown mode.
        """
        m, v = _mode(mode), _finite_velocity(velocity_m_s)
        if isinstance(target_n_s_per_m, float):
            return DutyResult(*self._duty(target_n_s_per_m, m, v))
        target = _as_array(target_n_s_per_m, "target damping")
        duty, clamp, damping = np.vectorize(lambda c: self._duty(float(c), m, v),
                                            otypes=[np.float64, np.int8, np.float64])(target)
        return DutyResult(duty, clamp, damping)

    def linearity_deviation(self, mode: int = Mode.ENERGY) -> LinearityDeviation:
        """Largest deviation of c(du) from its straight line, in closed form.

        With ``g`` affine in ``du``, ``c - c0`` is ``(a + b du) / (1 + q du)``; its gap to
        the chord is ``span * q du (1 - du) / (1 + q du)``, largest at
        ``du = (sqrt(1 + q) - 1) / q``. In ENERGY ``q = Rm / Rh``: nearly linear while
        ``Rm << Rh``.

        Raises
        ------
        DampingDomainError
            Unknown mode.
        """
        m = _mode(mode)
        g0, dg = self._conductance_span(m)
        rng = self.damping_range(m)
        q = self.Rm * dg / (1.0 + self.Rm * g0)
        if q == 0.0:
            return LinearityDeviation(0.5, 0.0, 0.0)
        du = (math.sqrt(1.0 + q) - 1.0) / q
        relative = q * du * (1.0 - du) / (1.0 + q * du)
        return LinearityDeviation(du, relative * (rng.max_n_s_per_m - rng.min_n_s_per_m), relative)


def default_model_path() -> Path:
    """Path of the controller's shipped actuator model."""
    return Path(__file__).with_name("actuator_model.toml")


def load_actuator_model(path: str | Path | None = None) -> ActuatorModel:
    """Load the controller's actuator model (the shipped file when None).

    Raises
    ------
    ConfigError
        Missing file, TOML syntax error, or any invalid value (one line naming the key).
    """
    return load_parsed(path, default_model_path(), ActuatorModel.from_mapping)
