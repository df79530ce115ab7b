"""The controller's model of the absorber: damping from the duty and duty for a damping.

PHYSICS.md eqs. 30-31. Every mode makes the rectifier's DC side see a load conductance
``g`` (``1/Rd``), and the damping is

    c(g) = c0 + ke kt (i_g k_theta)^2 / (Rm + 1/g)        (g = 0: c0)

with ``g = du / Rh`` in ENERGY (Rd = Rh/du), ``1/Rb`` in PASSIVE, a conductance linear in
``du`` from ``1/converter_r_max_ohm`` to ``1/converter_r_min_ohm`` in REGEN, and 0 in
OPEN. This is the controller's belief (its own file, ``actuator_model.toml``); the
firmware's circuit (diode drops, PWM ripple, storage limits) is the truth it is tested
against. Pure and vectorised: arrays in, arrays out, no I/O besides the loader.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from protocols.errors import ConfigError, SbdsError
from protocols.value_tables import Mode
from runtime.actuator_params import SHARED_ACTUATOR_SPECS
from runtime.config import Quantity, QuantitySpec, load_parsed, parse_quantities

__all__ = ["ActuatorModel", "Clamp", "DampingDomainError", "DampingRange", "DutyResult", "LinearityDeviation",
           "MODEL_SPECS", "Mode", "default_model_path", "load_actuator_model"]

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

#: Relative tolerance within which a target equals a fixed mode's damping.
FIXED_MODE_RTOL = 1e-12


@dataclasses.dataclass(frozen=True)
class DampingRange:
    """Damping a mode can give, from ``min_n_s_per_m`` to ``max_n_s_per_m`` (equal: fixed)."""

    min_n_s_per_m: float
    max_n_s_per_m: float


@dataclasses.dataclass(frozen=True)
class DutyResult:
    """Duty chosen for target dampings (arrays shaped like the targets).

    Attributes
    ----------
    duty : ndarray
        Duty in [0, 1] (0 in PASSIVE and OPEN, where it does nothing).
    clamped : ndarray of int8
        :class:`Clamp` value per target: LOW/HIGH when it was below/above the range and
        the nearest end was taken, NONE when it was reachable.
    damping_n_s_per_m : ndarray
        The damping the model expects at ``duty``.
    """

    duty: FloatArray
    clamped: npt.NDArray[np.int8]
    damping_n_s_per_m: FloatArray

    @property
    def any_clamped(self) -> bool:
        """Whether any target was out of reach."""
        return bool(np.any(self.clamped != Clamp.NONE))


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


_LOW, _NONE, _HIGH = int(Clamp.LOW), int(Clamp.NONE), int(Clamp.HIGH)


def _flag_bounds(lo: float, hi: float) -> tuple[float, float]:
    """The bounds a target is flagged LOW/HIGH against: the range, widened by
    FIXED_MODE_RTOL where it is one value (a fixed mode), so that value itself is NONE."""
    if lo == hi:
        tol = FIXED_MODE_RTOL * max(abs(lo), 1.0)
        return lo - tol, hi + tol
    return lo, hi


def _mode(mode: int) -> Mode:
    try:
        return Mode(mode)
    except ValueError as exc:
        allowed = ", ".join(f"{m.name}={m.value}" for m in Mode)
        raise DampingDomainError(f"unknown mode {mode!r}; allowed: {allowed}") from exc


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

    def _damping_of_conductance(self, g: Any) -> Any:
        return self.c0 + self.gain_n_s_ohm_per_m * g / (1.0 + self.Rm * g)

    def _conductance_of_damping(self, c: Any) -> Any:
        """:meth:`_damping_of_conductance` inverted (``c`` within the mode's range)."""
        excess = c - self.c0
        return excess / (self.gain_n_s_ohm_per_m - self.Rm * excess)

    def damping_n_s_per_m(self, duty: npt.ArrayLike, mode: int = Mode.ENERGY) -> FloatArray:
        """Damping coefficient at ``duty`` in ``mode`` (eqs. 30-31) [N*s/m].

        Parameters
        ----------
        duty : array_like
            Duty in [0, 1].
        mode : Mode
            Mode (the duty does nothing in PASSIVE and OPEN).

        Returns
        -------
        ndarray
            Shaped like ``duty`` (0-d for a scalar).

        Raises
        ------
        DampingDomainError
            Duty NaN, infinite, negative or above 1; unknown mode.
        """
        du = _as_array(duty, "duty")
        if np.any(du > 1.0):
            raise DampingDomainError(f"duty {float(np.max(du)):g} is above 1; allowed: [0, 1]")
        g0, dg = self._conductance_span(_mode(mode))
        return np.asarray(self._damping_of_conductance(g0 + dg * du), dtype=np.float64)

    def damping_range(self, mode: int = Mode.ENERGY) -> DampingRange:
        """Damping reachable in ``mode`` (ENERGY [c0, c(Rh)], PASSIVE c(Rb), REGEN
        [c(Rmax), c(Rmin)], OPEN c0).

        Raises
        ------
        DampingDomainError
            Unknown mode.
        """
        g0, dg = self._conductance_span(_mode(mode))
        return DampingRange(float(self._damping_of_conductance(g0)), float(self._damping_of_conductance(g0 + dg)))

    def duty_for_damping(self, target_n_s_per_m: npt.ArrayLike, mode: int = Mode.ENERGY) -> DutyResult:
        """Duty that gives ``target_n_s_per_m`` in ``mode``; out-of-range targets clamp.

        A target outside the mode's :meth:`damping_range` gets the duty of the nearest end
        and is flagged LOW or HIGH. In PASSIVE and OPEN the duty is 0 and the flag says
        how the fixed damping compares with the target.

        Parameters
        ----------
        target_n_s_per_m : array_like
            Target damping coefficients (finite, >= 0) [N*s/m].
        mode : Mode
            Mode to realise them in.

        Returns
        -------
        DutyResult
            Duty, clamp flag and expected damping, shaped like the target.

        Raises
        ------
        DampingDomainError
            Target NaN, infinite or negative; unknown mode.
        """
        if isinstance(target_n_s_per_m, float):
            return self._duty_for_scalar(target_n_s_per_m, _mode(mode))
        target = _as_array(target_n_s_per_m, "target damping")
        m = _mode(mode)
        rng = self.damping_range(m)
        lo, hi = _flag_bounds(rng.min_n_s_per_m, rng.max_n_s_per_m)
        clamped = np.where(target < lo, Clamp.LOW, np.where(target > hi, Clamp.HIGH, Clamp.NONE)).astype(np.int8)
        g0, dg = self._conductance_span(m)
        if dg == 0.0:
            duty = np.zeros_like(target)
        else:
            g = self._conductance_of_damping(np.clip(target, rng.min_n_s_per_m, rng.max_n_s_per_m))
            duty = np.clip((g - g0) / dg, 0.0, 1.0)
        return DutyResult(duty, clamped, self.damping_n_s_per_m(duty, m))

    @functools.cached_property
    def _scalar_table(self) -> dict[Mode, tuple[float, ...]]:
        """Per mode, what :meth:`duty_of` needs: g0, dg, the damping at duty 0 and 1, and
        the bounds a target is flagged against."""
        table = {}
        for m in Mode:
            g0, dg = self._conductance_span(m)
            rng = self.damping_range(m)
            table[m] = (g0, dg, rng.min_n_s_per_m, rng.max_n_s_per_m,
                        *_flag_bounds(rng.min_n_s_per_m, rng.max_n_s_per_m))
        return table

    def duty_of(self, target: float, mode: int = Mode.ENERGY) -> tuple[float, int, float]:
        """:meth:`duty_for_damping` of one float target, as plain numbers.

        The control loop calls it every period, where numpy's per-call overhead would
        dominate for one value: the same formulas in the same order, in float arithmetic.

        Parameters
        ----------
        target : float
            Target damping (finite, >= 0) [N*s/m].
        mode : Mode
            Mode to realise it in.

        Returns
        -------
        tuple of (float, int, float)
            Duty in [0, 1], :class:`Clamp` value, expected damping [N*s/m].

        Raises
        ------
        DampingDomainError
            Target NaN, infinite or negative; unknown mode.
        """
        if not math.isfinite(target):
            raise DampingDomainError("target damping must be finite (got NaN or inf); allowed: finite numbers >= 0")
        if target < 0.0:
            raise DampingDomainError(f"target damping {target:g} is negative; allowed: >= 0")
        row = self._scalar_table.get(mode)  # type: ignore[call-overload]
        if row is None:
            _mode(mode)  # raises the one-line error
        g0, dg, c_lo, c_hi, lo, hi = row
        clamp = _LOW if target < lo else (_HIGH if target > hi else _NONE)
        if dg == 0.0:
            duty = 0.0
        else:
            g = self._conductance_of_damping(min(max(target, c_lo), c_hi))
            duty = min(max((g - g0) / dg, 0.0), 1.0)
        return duty, clamp, self._damping_of_conductance(g0 + dg * duty)

    def _duty_for_scalar(self, target: float, m: Mode) -> DutyResult:
        """:meth:`duty_for_damping` of one float, through :meth:`duty_of`; 0-d results."""
        duty, clamp, damping = self.duty_of(target, m)
        return DutyResult(np.asarray(duty, dtype=np.float64), np.asarray(clamp, dtype=np.int8),
                          np.asarray(damping, dtype=np.float64))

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
