"""Control laws: pure steps from an :class:`~controller.estimator.Estimate` to a damping.

Each law is a small frozen dataclass holding its parameters; ``target_damping(est)``
returns the damping coefficient it asks for [N*s/m], always finite and within
``[c_min, c_max]`` (the fixed law: its ``c``). Velocities follow the estimator's
convention: ``v_rel = v_s - v_u`` (positive = extension), and the absorber pushes the
sprung mass with ``-c * v_rel``.

Non-finite inputs: an estimate with any NaN or infinite field gives ``c_max``. The law
knows only its bounds; any ``c`` in range keeps the semi-active absorber passive (it can
only dissipate), so every choice is stable, and the firmest one keeps body and wheel
travel smallest until the core, which also sees the bad estimate, commands PASSIVE.

``c_min``/``c_max`` may be left out of the config: the core fills them with the
actuator model's semi-active range (:meth:`Law.with_range`), so a law never asks for
what the absorber cannot give.

Laws by name (:data:`LAWS`, :func:`make_law`):

==============  ===========================================================================
fixed           ``c``, whatever the state
skyhook_onoff   ``c_max`` if ``v_s * v_rel > 0`` else ``c_min``
skyhook         ``c_sky * v_s / v_rel`` where ``v_s * v_rel > 0`` (else ``c_min``), clipped
groundhook      ``c_ground * (-v_u) / v_rel`` where ``-v_u * v_rel > 0`` (else ``c_min``)
hybrid          ``(alpha * skyhook force + (1 - alpha) * groundhook force) / v_rel``, clipped
add             acceleration-driven damper: ``c_max`` if ``a_s * v_rel > 0`` else ``c_min``
==============  ===========================================================================

The continuous laws divide by ``max(|v_rel|, v_guard_m_s)``: near ``v_rel = 0`` the ratio
would be huge and flip sign with sensor noise; the guard bounds it (it then clips to
``c_max`` anyway).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any, ClassVar

from controller.estimator import Estimate
from protocols.errors import ConfigError
from runtime.config import TomlLines, bounded, from_mapping

#: Largest damping any law may ask for [N*s/m] (the DBC's TargetDamping range).
C_LIMIT_N_S_PER_M = 100_000.0
#: Default velocity guard of the continuous laws [m/s] (~ the travel derivative's noise).
DEFAULT_V_GUARD_M_S = 0.005



def _damping_field(default: float | None, doc: str) -> Any:
    return bounded(default, lo=0.0, hi=C_LIMIT_N_S_PER_M, unit="N*s/m", doc=doc)


def _guard_field() -> Any:
    return bounded(DEFAULT_V_GUARD_M_S, lo=0.0, hi=1.0, lo_open=True, unit="m/s", doc="smallest |v_rel| divided by")


def _same_sign(a: float, b: float) -> bool:
    # Compared, not multiplied: a product of two tiny values underflows to 0 and of two
    # huge ones overflows; the sign test has neither problem.
    return (a > 0.0 and b > 0.0) or (a < 0.0 and b < 0.0)


def _hook_force(gain: float, v_ref: float, v_rel: float) -> float:
    """Magnitude of the force ``-gain * v_ref`` the absorber can give (its force on the
    node of ``v_ref`` is ``-c * v_rel``: only when the signs agree), else 0."""
    return gain * abs(v_ref) if _same_sign(v_ref, v_rel) else 0.0


def _per_velocity(force: float, v_rel: float, guard: float) -> float:
    return force / max(abs(v_rel), guard)


def _clip(c: float, lo: float, hi: float) -> float:
    # NaN compares false everywhere and would pass min/max: map it to the top.
    if not c <= hi:
        return hi
    return lo if c < lo else c


@dataclasses.dataclass(frozen=True)
class Law:
    """Base of every law: the NaN-safe frame around the law's own rule."""

    name: ClassVar[str] = ""

    def with_range(self, c_min: float, c_max: float) -> Law:
        """A copy with unset bounds taken from ``[c_min, c_max]`` [N*s/m]."""
        return self

    def bounds(self) -> tuple[float, float]:
        """``(c_min, c_max)`` the law keeps to [N*s/m]."""
        raise NotImplementedError

    def target_damping(self, est: Estimate) -> float:
        """Damping asked for in state ``est`` [N*s/m], finite and within :meth:`bounds`.

        Raises
        ------
        ConfigError
            Bounds unset (see :meth:`BoundedLaw.bounds`).
        """
        lo, hi = self.bounds()
        if not est.is_finite():
            return hi
        return _clip(self._damping(est, lo, hi), lo, hi)

    def _damping(self, est: Estimate, lo: float, hi: float) -> float:
        raise NotImplementedError


@dataclasses.dataclass(frozen=True)
class FixedDamping(Law):
    """Constant damping ``c`` (a passive reference inside the semi-active hardware)."""

    name: ClassVar[str] = "fixed"

    c: float = _damping_field(12_000.0, "damping (default ~ c(Rb) of the shipped model; assumed)")

    def bounds(self) -> tuple[float, float]:
        """``(c, c)``: the mode manager clamps it to what the absorber can give."""
        return self.c, self.c

    def _damping(self, est: Estimate, lo: float, hi: float) -> float:
        return self.c


@dataclasses.dataclass(frozen=True)
class BoundedLaw(Law):
    """A law switching or varying within ``[c_min, c_max]``.

    Attributes
    ----------
    c_min, c_max : float or None
        Damping bounds [N*s/m]; None until :meth:`with_range` fills them.

    Raises
    ------
    ConfigError
        ``c_min > c_max``.
    """

    c_min: float | None = _damping_field(None, "lowest damping asked for (default: actuator range)")
    c_max: float | None = _damping_field(None, "highest damping asked for (default: actuator range)")

    def __post_init__(self) -> None:
        if self.c_min is not None and self.c_max is not None and self.c_min > self.c_max:
            raise ConfigError(f"c_min {self.c_min:g} exceeds c_max {self.c_max:g}; allowed: c_min <= c_max",
                              key="c_min")

    def with_range(self, c_min: float, c_max: float) -> Law:
        """A copy with unset bounds taken from ``[c_min, c_max]`` (set ones are kept).

        Raises
        ------
        ConfigError
            The result has ``c_min > c_max``.
        """
        return dataclasses.replace(self, c_min=float(c_min) if self.c_min is None else self.c_min,
                                   c_max=float(c_max) if self.c_max is None else self.c_max)

    def bounds(self) -> tuple[float, float]:
        """``(c_min, c_max)`` [N*s/m].

        Raises
        ------
        ConfigError
            A bound is unset (build laws with :func:`make_law` and a range).
        """
        if self.c_min is None or self.c_max is None:
            raise ConfigError("c_min/c_max not set and no actuator range given", key="c_min")
        return self.c_min, self.c_max


@dataclasses.dataclass(frozen=True)
class SkyhookOnOff(BoundedLaw):
    """Two-state skyhook: firm while the absorber force opposes the body velocity."""

    name: ClassVar[str] = "skyhook_onoff"

    def _damping(self, est: Estimate, lo: float, hi: float) -> float:
        return hi if _same_sign(est.v_s, est.v_rel) else lo


@dataclasses.dataclass(frozen=True)
class Skyhook(BoundedLaw):
    """Continuous skyhook: the damping whose force equals ``-c_sky * v_s`` when it can."""

    name: ClassVar[str] = "skyhook"

    c_sky: float = _damping_field(20_000.0, "skyhook gain (~0.5 of critical for 3 t on 157 kN/m; assumed)")
    v_guard_m_s: float = _guard_field()

    def _damping(self, est: Estimate, lo: float, hi: float) -> float:
        return _per_velocity(_hook_force(self.c_sky, est.v_s, est.v_rel), est.v_rel, self.v_guard_m_s)


@dataclasses.dataclass(frozen=True)
class Groundhook(BoundedLaw):
    """Continuous groundhook: the damping whose force on the wheel is ``-c_ground * v_u``."""

    name: ClassVar[str] = "groundhook"

    c_ground: float = _damping_field(10_000.0, "groundhook gain (assumed)")
    v_guard_m_s: float = _guard_field()

    def _damping(self, est: Estimate, lo: float, hi: float) -> float:
        # The absorber pushes the lower node with +c * v_rel: seen from -v_u it is the
        # skyhook rule, damping v_u when v_u and v_rel have opposite signs.
        return _per_velocity(_hook_force(self.c_ground, -est.v_u, est.v_rel), est.v_rel, self.v_guard_m_s)


@dataclasses.dataclass(frozen=True)
class Hybrid(BoundedLaw):
    """Skyhook and groundhook blended at the force level (one clip at the end)."""

    name: ClassVar[str] = "hybrid"

    alpha: float = bounded(0.7, lo=0.0, hi=1.0, doc="1: pure skyhook, 0: pure groundhook (assumed)")
    c_sky: float = _damping_field(20_000.0, "skyhook gain (assumed)")
    c_ground: float = _damping_field(10_000.0, "groundhook gain (assumed)")
    v_guard_m_s: float = _guard_field()

    def _damping(self, est: Estimate, lo: float, hi: float) -> float:
        sky = _hook_force(self.c_sky, est.v_s, est.v_rel)
        ground = _hook_force(self.c_ground, -est.v_u, est.v_rel)
        force = self.alpha * sky + (1.0 - self.alpha) * ground  # sum of non-negatives: no inf-inf
        return _per_velocity(force, est.v_rel, self.v_guard_m_s)


@dataclasses.dataclass(frozen=True)
class AccelerationDriven(BoundedLaw):
    """Acceleration-driven damper (ADD): firm while ``a_s`` and ``v_rel`` agree in sign."""

    name: ClassVar[str] = "add"

    def _damping(self, est: Estimate, lo: float, hi: float) -> float:
        return hi if _same_sign(est.a_s, est.v_rel) else lo


#: Laws by config name.
LAWS: Mapping[str, type[Law]] = {cls.name: cls for cls in (
    FixedDamping, SkyhookOnOff, Skyhook, Groundhook, Hybrid, AccelerationDriven)}
#: The allowed config names, in documentation order.
LAW_NAMES: tuple[str, ...] = tuple(LAWS)


def parse_law(name: str, params: Mapping[str, Any] | None = None, *, file: str | None = None,
              text: str | None = None, prefix: str = "") -> Law:
    """Build law ``name`` from ``params``, bounds possibly unset (validation only).

    Raises
    ------
    ConfigError
        Unknown law name (naming the allowed ones), unknown parameter, wrong type,
        out-of-range value or ``c_min > c_max``; the key is ``prefix.param``.
    """
    cls = LAWS.get(name)
    if cls is None:
        raise ConfigError(f"unknown law {name!r}; allowed: {', '.join(LAW_NAMES)}", file=file,
                          key=prefix or None, line=TomlLines(text).of(prefix) if prefix else None)
    try:
        return from_mapping(cls, params or {}, file=file, text=text, prefix=prefix)
    except ConfigError as exc:
        if exc.key and prefix and not exc.key.startswith(prefix + "."):
            exc.key = f"{prefix}.{exc.key}"  # raised by __post_init__, which has no prefix
        if exc.key and prefix and exc.key.startswith(prefix + "."):
            exc.line = TomlLines(text).in_table(prefix, exc.key[len(prefix) + 1:])
        exc.file = exc.file or file
        exc.args = (str(exc),)
        raise


def make_law(name: str, params: Mapping[str, Any] | None = None, *,
             c_range: tuple[float, float] | None = None, file: str | None = None,
             text: str | None = None, prefix: str = "") -> Law:
    """Build a ready law: :func:`parse_law`, then unset bounds from ``c_range``.

    Parameters
    ----------
    name : str
        One of :data:`LAW_NAMES`.
    params : mapping, optional
        The law's parameters (its dataclass fields).
    c_range : (float, float), optional
        ``(c_min, c_max)`` for bounds the params leave out [N*s/m].
    file, text, prefix : optional
        Where ``params`` came from, for error messages.

    Returns
    -------
    Law
        A law whose :meth:`Law.bounds` are set.

    Raises
    ------
    ConfigError
        As :func:`parse_law`; a bound neither given nor in ``c_range``.
    """
    law = parse_law(name, params, file=file, text=text, prefix=prefix)
    if c_range is not None:
        try:
            law = law.with_range(*c_range)
        except ConfigError as exc:
            raise ConfigError(f"{exc.message} (after filling from the actuator range "
                              f"[{c_range[0]:g}, {c_range[1]:g}] N*s/m)", file=file,
                              key=f"{prefix}.c_min" if prefix else "c_min") from exc
    try:
        law.bounds()
    except ConfigError as exc:
        raise ConfigError(exc.message, file=file, key=f"{prefix}.c_min" if prefix else "c_min") from exc
    return law
