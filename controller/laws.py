"""Control laws: pure steps from an :class:`~controller.estimator.Estimate` to a damping
(but for ``mpc``, which carries its last plan as its solver's warm start: :meth:`Law.reset`).

Each law is a small frozen dataclass holding its parameters; ``target_damping(est)``
returns the damping coefficient it asks for [N*s/m], always finite and within
``[c_min, c_max]`` (the fixed law: its ``c``). Velocities follow the estimator's
convention: ``v_abs`` is the absorber's velocity, upper minus lower node (positive =
extension), and the absorber pushes the sprung mass with ``-c * v_abs`` and its lower
node (the SBDS node when fitted, else the wheel) with ``+c * v_abs``. The classical laws
compare the sign of that force with the velocity they damp.

Non-finite inputs: an estimate with any NaN or infinite field gives ``c_max``. The law
knows only its bounds; any ``c`` in range keeps the semi-active absorber passive (it can
only dissipate), so every choice is stable, and the firmest one keeps body and wheel
travel smallest until the core, which also sees the bad estimate, commands PASSIVE.

``c_min``/``c_max`` may be left out of the config: the core fills them with the
actuator model's semi-active range (:meth:`Law.with_range`), so a law never asks for
what the absorber cannot give. A model-based law is also bound to the controller's plant
model (:meth:`Law.with_plant`), which computes its gains once.

Laws by name (:data:`LAWS`, :func:`make_law`):

==============  ===========================================================================
fixed           ``c``, whatever the state
skyhook_onoff   ``c_max`` if ``v_s * v_abs > 0`` else ``c_min``
skyhook         ``c_sky * v_s / v_abs`` where ``v_s * v_abs > 0`` (else ``c_min``), clipped
groundhook      ``c_ground * (-v_u) / v_abs`` where ``-v_u * v_abs > 0`` (else ``c_min``)
hybrid          ``(alpha * skyhook force + (1 - alpha) * groundhook force) / v_abs``, clipped
add             acceleration-driven damper: ``c_max`` if ``a_s * v_abs > 0`` else ``c_min``
lqr             clipped-optimal: the force of an LQR on the observer's full state (inertial
                mass and SBDS included) over ``v_abs`` where it dissipates, clipped; near
                an SBDS end stop the damping that pulls the SBDS back (:class:`ClippedLqr`)
mpc             model-predictive: the damping over the next ``horizon_s`` that the plant
                model says is best, from the observer's state and the road preview; the
                first period's applied (:class:`RecedingHorizon`)
==============  ===========================================================================

The continuous laws divide by ``max(|v_abs|, v_guard_m_s)``: near ``v_abs = 0`` the ratio
would be huge and flip sign with sensor noise; the guard bounds it (it then clips to
``c_max`` anyway).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, ClassVar

from controller.estimator import Estimate
from protocols.errors import ConfigError
from runtime.config import TomlLines, bounded, from_mapping

if TYPE_CHECKING:  # the plant model pulls scipy; only a model-based law needs it, at bind time
    from controller.plant_model import PlantModel

#: Largest damping any law may ask for [N*s/m] (the DBC's TargetDamping range).
C_LIMIT_N_S_PER_M = 100_000.0
#: Default velocity guard of the continuous laws [m/s] (~ the travel derivative's noise).
DEFAULT_V_GUARD_M_S = 0.005



def _damping_field(default: float | None, doc: str) -> Any:
    return bounded(default, lo=0.0, hi=C_LIMIT_N_S_PER_M, unit="N*s/m", doc=doc)


def _guard_field() -> Any:
    return bounded(DEFAULT_V_GUARD_M_S, lo=0.0, hi=1.0, lo_open=True, unit="m/s", doc="smallest |v_abs| divided by")


def _same_sign(a: float, b: float) -> bool:
    # Compared, not multiplied: a product of two tiny values underflows to 0 and of two
    # huge ones overflows; the sign test has neither problem.
    return (a > 0.0 and b > 0.0) or (a < 0.0 and b < 0.0)


def _hook_force(gain: float, v_ref: float, v_abs: float) -> float:
    """Magnitude of the force ``-gain * v_ref`` the absorber can give (its force on the
    node of ``v_ref`` is ``-c * v_abs``: only when the signs agree), else 0."""
    return gain * abs(v_ref) if _same_sign(v_ref, v_abs) else 0.0


def _per_velocity(force: float, v_abs: float, guard: float) -> float:
    return force / max(abs(v_abs), guard)


def _clip(c: float, lo: float, hi: float) -> float:
    # NaN compares false everywhere and would pass min/max: map it to the top.
    if not c <= hi:
        return hi
    return lo if c < lo else c


@dataclasses.dataclass(frozen=True)
class Law:
    """Base of every law: the NaN-safe frame around the law's own rule."""

    name: ClassVar[str] = ""
    #: Whether the law acts on the observer's full state (``Estimate.state``): the core
    #: then runs a :class:`~controller.observer.StateObserver`.
    needs_state: ClassVar[bool] = False

    def with_range(self, c_min: float, c_max: float, harvest_n_s_per_m: float | None = None) -> Law:
        """A copy with unset bounds taken from ``[c_min, c_max]`` [N*s/m] (and, for a law
        that harvests, the harvest damping)."""
        return self

    def with_plant(self, plant: PlantModel, *, sbds: bool, rate_hz: float | None = None) -> Law:
        """A copy bound to the controller's plant model (a model-based law computes its
        gains here, a preview law for the control rate ``rate_hz``); the others are
        returned as they are.

        Raises
        ------
        ConfigError
            The law's parameters give no stabilising design for this plant.
        """
        return self

    @property
    def preview_periods(self) -> int:
        """Control periods of road preview the law takes (``Estimate.road_preview``; 0: none)."""
        return 0

    def reset(self) -> None:
        """Forget what the law carries between periods: nothing, but for the
        receding-horizon law's warm start (the core calls this with the observer's reset,
        and when the law takes over from its fallback or the fallback from it)."""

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

    A harvest weight ``w`` trades comfort for energy: the law's damping ``c`` becomes
    ``c + w (c_harvest - c)``, ``c_harvest`` the damping that puts the most power into the
    storage (the top of the REGEN range, where the converter presents its lowest input
    resistance), then clipped: 0 is the law as designed, 1 the harvester alone.

    Attributes
    ----------
    c_min, c_max : float or None
        Damping bounds [N*s/m]; None until :meth:`with_range` fills them.
    harvest_weight : float
        ``w`` in [0, 1].
    harvest_n_s_per_m : float or None
        ``c_harvest`` [N*s/m]; None until :meth:`with_range` fills it (else ``c_max``).

    Raises
    ------
    ConfigError
        ``c_min > c_max``.
    """

    c_min: float | None = _damping_field(None, "lowest damping asked for (default: actuator range)")
    c_max: float | None = _damping_field(None, "highest damping asked for (default: actuator range)")
    harvest_weight: float = bounded(0.0, lo=0.0, hi=1.0, doc="0: the law as designed; 1: the harvester alone "
                                                             "(assumed: off by default)")
    harvest_n_s_per_m: float | None = _damping_field(None, "damping the harvest weight pulls toward "
                                                           "(default: the top of the REGEN range)")

    def __post_init__(self) -> None:
        if self.c_min is not None and self.c_max is not None and self.c_min > self.c_max:
            raise ConfigError(f"c_min {self.c_min:g} exceeds c_max {self.c_max:g}; allowed: c_min <= c_max",
                              key="c_min")

    def with_range(self, c_min: float, c_max: float, harvest_n_s_per_m: float | None = None) -> Law:
        """A copy with unset bounds taken from ``[c_min, c_max]`` and an unset harvest
        damping from ``harvest_n_s_per_m`` (set ones are kept).

        Raises
        ------
        ConfigError
            The result has ``c_min > c_max``.
        """
        harvest = self.harvest_n_s_per_m if self.harvest_n_s_per_m is not None else harvest_n_s_per_m
        return dataclasses.replace(self, c_min=float(c_min) if self.c_min is None else self.c_min,
                                   c_max=float(c_max) if self.c_max is None else self.c_max,
                                   harvest_n_s_per_m=None if harvest is None else float(harvest))

    def target_damping(self, est: Estimate) -> float:
        """The law's damping (:meth:`Law.target_damping`), pulled toward the harvest
        damping by the harvest weight.

        Raises
        ------
        ConfigError
            Bounds unset.
        """
        c = super().target_damping(est)
        w = self.harvest_weight
        if w > 0.0:
            lo, hi = self.bounds()
            goal = self.harvest_n_s_per_m if self.harvest_n_s_per_m is not None else hi
            c = _clip(c + w * (goal - c), lo, hi)
        return c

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
        return hi if _same_sign(est.v_s, est.v_abs) else lo


@dataclasses.dataclass(frozen=True)
class Skyhook(BoundedLaw):
    """Continuous skyhook: the damping whose force equals ``-c_sky * v_s`` when it can."""

    name: ClassVar[str] = "skyhook"

    c_sky: float = _damping_field(20_000.0, "skyhook gain (~0.5 of critical for 3 t on 157 kN/m; assumed)")
    v_guard_m_s: float = _guard_field()

    def _damping(self, est: Estimate, lo: float, hi: float) -> float:
        return _per_velocity(_hook_force(self.c_sky, est.v_s, est.v_abs), est.v_abs, self.v_guard_m_s)


@dataclasses.dataclass(frozen=True)
class Groundhook(BoundedLaw):
    """Continuous groundhook: the damping whose force on the wheel is ``-c_ground * v_u``."""

    name: ClassVar[str] = "groundhook"

    c_ground: float = _damping_field(10_000.0, "groundhook gain (assumed)")
    v_guard_m_s: float = _guard_field()

    def _damping(self, est: Estimate, lo: float, hi: float) -> float:
        # The absorber pushes its lower node with +c * v_abs (with the SBDS that force
        # reaches the wheel through it): seen from -v_u it is the skyhook rule, damping
        # v_u when v_u and v_abs have opposite signs.
        return _per_velocity(_hook_force(self.c_ground, -est.v_u, est.v_abs), est.v_abs, self.v_guard_m_s)


@dataclasses.dataclass(frozen=True)
class Hybrid(BoundedLaw):
    """Skyhook and groundhook blended at the force level (one clip at the end)."""

    name: ClassVar[str] = "hybrid"

    alpha: float = bounded(0.7, lo=0.0, hi=1.0, doc="1: pure skyhook, 0: pure groundhook (assumed)")
    c_sky: float = _damping_field(20_000.0, "skyhook gain (assumed)")
    c_ground: float = _damping_field(10_000.0, "groundhook gain (assumed)")
    v_guard_m_s: float = _guard_field()

    def _damping(self, est: Estimate, lo: float, hi: float) -> float:
        sky = _hook_force(self.c_sky, est.v_s, est.v_abs)
        ground = _hook_force(self.c_ground, -est.v_u, est.v_abs)
        force = self.alpha * sky + (1.0 - self.alpha) * ground  # sum of non-negatives: no inf-inf
        return _per_velocity(force, est.v_abs, self.v_guard_m_s)


@dataclasses.dataclass(frozen=True)
class AccelerationDriven(BoundedLaw):
    """Acceleration-driven damper (ADD): firm while ``a_s`` and ``v_abs`` agree in sign."""

    name: ClassVar[str] = "add"

    def _damping(self, est: Estimate, lo: float, hi: float) -> float:
        return hi if _same_sign(est.a_s, est.v_abs) else lo


#: The longest road preview a law takes [s] (assumed: on this plant the preview gains have
#: decayed well within it; 0.5 and 0.8 s give the same figures).
MAX_LAW_PREVIEW_S = 1.0
#: Step of :class:`RecedingHorizon`'s design model, at most [s] (assumed: the plant's
#: fastest mode, 21 Hz, is far slower; 10x the plant's own step).
HORIZON_STEP_S = 1e-3


def _weight_field(default: float, doc: str, unit: str) -> Any:
    return bounded(default, lo=0.0, hi=1e12, unit=unit, doc=doc)


def _periods(seconds: float, rate_hz: float) -> int:
    """Control periods a preview or a window of ``seconds`` covers at ``rate_hz`` (one at least)."""
    return max(1, round(seconds * rate_hz))


@dataclasses.dataclass(frozen=True)
class ClippedLqr(BoundedLaw):
    """Clipped-optimal control on the full state, aware of the SBDS end stops.

    Design (once, in :meth:`with_plant`): the continuous-time LQR of the controller's
    linear plant model (inertial mass and, when fitted, the SBDS; ``c_base`` folded in)
    for the cost ``E[a_s^2 + q_load L^2 + q_deflection (zs - zu)^2 + q_sbds (zh - zu)^2
    + r_force F^2]``, ``L`` the relative dynamic load and ``F`` the damper force on top of
    ``c_base v_abs``. Each step the wanted force ``c_base v_abs - K x`` (``x`` the
    observer's state) becomes the damping that gives it where it dissipates (same sign
    as ``v_abs``), ``c_min`` where it would have to push; then clipped.

    Without a state (no observer, or an SBDS sample without its AbsorberFrame) the law
    asks for ``c_base``, the passive damping its design is made around.

    Road preview (``preview_s > 0``): the design is then the discrete-time LQR at the
    control rate of the plant augmented with the road velocity ahead, one mean per period
    over ``preview_s``, as a shift register (preview control: the state gain is the one
    without preview, and a gain on each previewed period is added). The wanted force
    takes ``preview_gain @ Estimate.road_preview`` off as well; without a preview in the
    estimate, the previewed road counts as zero, its mean. The controller then reads the
    road ahead from a rig's RoadPreview frames (``sbds-firmware --preview-s``).

    End stops: when the SBDS deformation, ``stop_lookahead_s`` ahead at its present rate,
    comes within ``stop_margin`` of the stroke ``Mh`` and is still moving out, the law
    takes the damping whose force pulls the SBDS node back: the absorber pushes that node
    with ``+c v_abs``, so ``c_max`` when ``v_abs`` points away from the stop, ``c_min``
    (the least push) when toward it. On this plant the force through the SBDS is the
    absorber's (inertial force included), so firmer is not always safer.

    Attributes
    ----------
    q_load, q_deflection, q_sbds, r_force : float
        Weights relative to ``a_s^2``.
    c_base : float
        Damping around which the design is made [N*s/m].
    stop_margin : float
        Share of ``Mh`` where the end-stop rule starts (above 1: only when the extrapolated
        deformation is already past the stroke, in or just before a contact).
    stop_lookahead_s : float
        How far ahead the deformation is extrapolated [s].
    preview_s : float
        Road preview the design takes [s] (0: none).
    v_guard_m_s : float
        Smallest ``|v_abs|`` the force is divided by [m/s].
    """

    name: ClassVar[str] = "lqr"
    needs_state: ClassVar[bool] = True

    q_load: float = _weight_field(0.0, "weight of the relative dynamic load^2 (assumed: see default.toml)",
                                  "(m/s^2)^2")
    q_deflection: float = _weight_field(12_358.2, "weight of the deflection^2 (tuned: see default.toml)",
                                        "(1/s^2)^2")
    q_sbds: float = _weight_field(73_339.2, "weight of the SBDS deformation^2 (tuned: see default.toml)",
                                  "(1/s^2)^2")
    r_force: float = bounded(4.24937e-8, lo=1e-14, hi=1.0, unit="(m/s^2/N)^2",
                             doc="weight of the damper force^2 (tuned: see default.toml)")
    c_base: float = _damping_field(37_900.0, "damping the design is made around (tuned: see default.toml)")
    stop_margin: float = bounded(1.47, lo=0.0, hi=10.0, doc="share of Mh where the end-stop rule starts "
                                                           "(tuned: see default.toml; > 1: within a contact)")
    stop_lookahead_s: float = bounded(0.01, lo=0.0, hi=0.1, unit="s",
                                      doc="extrapolation of the SBDS deformation (assumed: see default.toml)")
    preview_s: float = bounded(0.0, lo=0.0, hi=MAX_LAW_PREVIEW_S, unit="s",
                               doc="road preview the design takes (assumed: none; a rig with a RoadPreview)")
    v_guard_m_s: float = _guard_field()
    #: Set by :meth:`with_plant`: the gain on the plant model's state (and, with a preview,
    #: on each previewed period's road velocity), the rows giving the SBDS deformation and
    #: its rate from that state, and Mh (inf without the SBDS).
    gain: Any = dataclasses.field(default=None, init=False, compare=False, repr=False)
    preview_gain: Any = dataclasses.field(default=None, init=False, compare=False, repr=False)
    sbds_rows: Any = dataclasses.field(default=None, init=False, compare=False, repr=False)
    stroke_m: float = dataclasses.field(default=math.inf, init=False, compare=False, repr=False)

    def with_plant(self, plant: PlantModel, *, sbds: bool, rate_hz: float | None = None) -> Law:
        """A copy with the LQR gain of ``plant`` (see the class docstring). Without a
        preview the design is continuous-time (the plant's fastest mode, 21 Hz, is far
        below the control rate), so ``rate_hz`` does not enter it; with one it is discrete
        at ``rate_hz``.

        Raises
        ------
        ConfigError
            The Riccati equation has no stabilising solution for these weights; a preview
            without a control rate.
        """
        import numpy as np  # lazy: the classical laws need neither numpy nor scipy
        import scipy.linalg

        lin = plant.linear(sbds=sbds, c_base_n_s_per_m=self.c_base)
        rows = [lin.row(n) for n in ("sprung_acc", "dynamic_load", "deflection", "sbds_deformation")]
        w = np.diag([1.0, self.q_load, self.q_deflection, self.q_sbds if sbds else 0.0])
        c = np.array([r.state for r in rows])
        d = np.array([r.force for r in rows])
        n = len(lin.states)
        preview = 0
        if self.preview_s > 0.0:
            if rate_hz is None:
                raise ConfigError(f"preview_s {self.preview_s:g} s needs the control rate; allowed: 0 "
                                  "without one", key="preview_s")
            preview = _periods(self.preview_s, rate_hz)
            period = 1.0 / rate_hz
            ad, bf, br, _ = lin.zoh(period)
            # z = [x, road velocity of this period and the next preview - 1]: a shift register.
            a = np.zeros((n + preview, n + preview))
            a[:n, :n], a[:n, n] = ad, br
            a[n + np.arange(preview - 1), n + 1 + np.arange(preview - 1)] = 1.0
            b = np.concatenate([bf, np.zeros(preview)]).reshape(-1, 1)
            c = np.hstack([c, np.zeros((len(rows), preview))])
            c[:, n] = [r.road for r in rows]
        else:
            a, b = lin.A, lin.b_force.reshape(-1, 1)
        q = c.T @ w @ c
        q, n_cross, r = 0.5 * (q + q.T), (c.T @ w @ d).reshape(-1, 1), np.array([[d @ w @ d + self.r_force]])
        try:
            if preview:
                p = scipy.linalg.solve_discrete_are(a, b, q, r, s=n_cross)
                k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a + n_cross.T).ravel()
                stable = bool(np.all(np.abs(np.linalg.eigvals(ad - bf.reshape(-1, 1) @ k[:n].reshape(1, -1))) < 1))
            else:
                p = scipy.linalg.solve_continuous_are(a, b, q, r, s=n_cross)
                k = np.linalg.solve(r, b.T @ p + n_cross.T).ravel()
                stable = bool(np.all(np.linalg.eigvals(a - b @ k.reshape(1, -1)).real < 0))
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise ConfigError(f"no stabilising LQR design for these weights ({exc}); allowed: weights that "
                              "leave the plant detectable, e.g. the defaults", key="r_force") from exc
        if not stable:
            raise ConfigError("the LQR design is not stabilising; allowed: other weights", key="r_force")
        bound = dataclasses.replace(self)
        object.__setattr__(bound, "gain", k[:n])
        object.__setattr__(bound, "preview_gain", k[n:] if preview else None)
        object.__setattr__(bound, "sbds_rows", np.array([lin.row("sbds_deformation").state,
                                                          lin.row("sbds_rate").state]))
        object.__setattr__(bound, "stroke_m", plant.Mh if sbds else math.inf)
        return bound

    @property
    def preview_periods(self) -> int:
        return 0 if self.preview_gain is None else len(self.preview_gain)

    def preview_force(self, road: Any) -> float:
        """The force the road ahead ``road`` (mean road velocity per period from this one
        on, or None) asks for on top of the state's [N]: 0 without a preview design or a
        preview; a preview shorter than the design's counts the rest as zero."""
        if self.preview_gain is None or road is None:
            return 0.0
        m = min(len(road), len(self.preview_gain))
        return float(self.preview_gain[:m] @ road[:m])

    def _damping(self, est: Estimate, lo: float, hi: float) -> float:
        x, v = est.state, est.v_abs
        if x is None or self.gain is None:
            return self.c_base  # no state (or unbound): the passive damping of the design
        # The end-stop rule first: it overrides the optimum near the stroke (the observer's
        # deformation and rate: it follows the plant through a contact).
        d, rate = (self.sbds_rows @ x).tolist()
        ahead = d + self.stop_lookahead_s * rate
        if abs(ahead) > self.stop_margin * self.stroke_m and _same_sign(ahead, rate):
            return hi if _same_sign(d, -v) else lo
        force = self.c_base * v - float(self.gain @ x) - self.preview_force(est.road_preview)
        return _per_velocity(abs(force), v, self.v_guard_m_s) if _same_sign(force, v) else lo


class _Workspace:
    """What :class:`RecedingHorizon` carries from one period to the next: the design
    problem (its state and road buffers filled each period), the cost's weights, and the
    solver's warm start (the last plan shifted by a period, and its next step)."""

    def __init__(self, problem: Any, weights: Any, start: Any) -> None:
        self.problem, self.weights, self.start = problem, weights, start
        self.reset()

    def reset(self) -> None:
        self.share, self.step = self.start.copy(), 1.0


@dataclasses.dataclass(frozen=True)
class RecedingHorizon(BoundedLaw):
    """Model-predictive damping with road preview: each period, the damping over the next
    ``horizon_s`` that the controller's plant model says minimises the cost, from the
    observer's state and the road ahead; the first period's damping is applied.

    Design (once, in :meth:`with_plant`): :mod:`controller.horizon`'s model of the plant
    (inertial mass, SBDS and its end stops blended), at a step of about
    :data:`HORIZON_STEP_S` (a whole number of steps a control period), with the absorber
    as the damping it is asked for: ``F = c v_abs``, ``c`` in ``[c_min, c_max]`` each
    period (the duty mapping delivers what is commanded; the rectifier's dead band and
    the current limit are the mapping's, not the plan's). The damper can only take
    energy out, so the plan is in the damping, not the force: the box ``[c_min, c_max]``
    is exact. The cost is the sum over the window of ``a_s^2 + w_load L^2 +
    w_deflection (zs - zu)^2 + w_sbds (zh - zu)^2``, each term over its mean square on
    the plant damped by ``c_reference`` under a white road velocity (derived: a discrete
    Lyapunov equation). Under a white road velocity the load's mean square is far larger
    against the others' than on the bench roads, so these weights are this law's own
    scale, not a share of each output on a road.

    Each step (:meth:`target_damping`): :func:`controller.horizon.plan`, ``iterations``
    steps of a projected gradient from the last plan shifted by one period. The road
    velocity is ``Estimate.road_preview`` for the periods it covers and zero (its mean)
    after. That warm start is the one thing the law carries between periods; the core
    clears it with the observer, whenever the law was not asked and when it takes over
    from its fallback (:meth:`reset`), and
    a run of the same estimates gives the same dampings. Without a state, unbound, or
    from a state whose plan cost is not finite, the law asks for ``c_reference``.

    The bound law owns its plan: bind it last (:meth:`with_plant`), one owner per law (a
    copy made from it with ``dataclasses.replace`` is unbound).

    Attributes
    ----------
    horizon_s : float
        Length of the window planned [s].
    preview_s : float
        Road preview taken from the rig's RoadPreview frames [s] (at most ``horizon_s``).
    w_load, w_deflection, w_sbds : float
        Weights of the relative dynamic load, the deflection and the SBDS deformation,
        each over its mean square, against the sprung acceleration's.
    c_reference : float
        Damping of the plant the cost's terms are normalised on, and the law's damping
        without a state [N*s/m].
    iterations : int
        Solver steps a period.
    """

    name: ClassVar[str] = "mpc"
    needs_state: ClassVar[bool] = True

    horizon_s: float = bounded(0.2, lo=0.01, hi=MAX_LAW_PREVIEW_S, unit="s",
                               doc="window planned (tuned by hand: scripts/preview_length.py; see default.toml)")
    preview_s: float = bounded(0.1, lo=0.0, hi=MAX_LAW_PREVIEW_S, unit="s",
                               doc="road preview taken (assumed: the shortest that reaches -15 %, "
                                   "scripts/preview_length.py)")
    w_load: float = bounded(5.0, lo=0.0, hi=1e6, doc="weight of the dynamic load's term (tuned by hand: "
                                                    "see default.toml)")
    w_deflection: float = bounded(1.0, lo=0.0, hi=1e6, doc="weight of the deflection's term (tuned by hand "
                                                          "for 0.1 s of preview: see default.toml)")
    w_sbds: float = bounded(1.0, lo=0.0, hi=1e6, doc="weight of the SBDS deformation's term (assumed: the "
                                                    "first tried)")
    c_reference: float = _damping_field(16_798.0, "damping the cost is normalised on (tuned: the best fixed "
                                                  "damper of sbds-theory tune --check)")
    iterations: int = bounded(1, lo=1, hi=100, doc="solver steps a period (tuned by hand: see default.toml)")
    #: Set by :meth:`with_plant`: control periods of road preview, design steps a period,
    #: and the plan carried between periods.
    preview_count: int = dataclasses.field(default=0, init=False, compare=False, repr=False)
    block: int = dataclasses.field(default=1, init=False, compare=False, repr=False)
    work: Any = dataclasses.field(default=None, init=False, compare=False, repr=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.preview_s > self.horizon_s:
            raise ConfigError(f"preview_s {self.preview_s:g} s exceeds horizon_s {self.horizon_s:g} s; allowed: "
                              "a preview within the window", key="preview_s")

    def with_plant(self, plant: PlantModel, *, sbds: bool, rate_hz: float | None = None) -> Law:
        """A copy bound to ``plant`` at the control rate ``rate_hz`` (see the class
        docstring); its first plan is made here, so the solver is compiled before the loop.

        Raises
        ------
        ConfigError
            No control rate; bounds unset.
        """
        import numpy as np
        import scipy.linalg

        from controller import horizon

        if rate_hz is None:
            raise ConfigError("the mpc law needs the control rate; allowed: a rate_hz", key="rate_hz")
        lo, hi = self.bounds()
        block = max(1, math.ceil(1.0 / (rate_hz * HORIZON_STEP_S) - 1e-9))
        dt_s = 1.0 / (rate_hz * block)
        periods = _periods(self.horizon_s, rate_hz)
        design = horizon.design_model(plant, dt_s, block, sbds=sbds, c0=lo, dead_v=0.0, f_cap=math.inf,
                                      u_max=max(hi - lo, 1e-9), road_v=np.zeros(periods * block))
        # Each term's mean square on the plant damped by c_reference, per unit road velocity
        # variance (only their ratios enter the plan).
        lin = plant.linear(sbds=sbds, c_base_n_s_per_m=self.c_reference)
        ad, _, br, _ = lin.zoh(dt_s)
        cov = scipy.linalg.solve_discrete_lyapunov(ad, np.outer(br, br))
        weight = {"sprung_acc": 1.0, "dynamic_load": self.w_load, "deflection": self.w_deflection,
                  "sbds_deformation": self.w_sbds}
        names = horizon.judged(sbds)
        rows = [lin.row(name) for name in names]
        size = np.array([r.state @ cov @ r.state + r.road ** 2 for r in rows])
        weights = np.array([weight[name] for name in names]) / size
        start = np.full(periods, min(max((self.c_reference - lo) / (hi - lo), 0.0), 1.0) if hi > lo else 0.0)
        bound = dataclasses.replace(self)
        object.__setattr__(bound, "preview_count", _periods(self.preview_s, rate_hz) if self.preview_s else 0)
        object.__setattr__(bound, "block", block)
        object.__setattr__(bound, "work", _Workspace(horizon.Problem(design), weights, start))
        horizon.plan(bound.work.problem, weights, start, 1)  # compile (or load) the passes now
        return bound

    @property
    def preview_periods(self) -> int:
        return self.preview_count

    def reset(self) -> None:
        if self.work is not None:
            self.work.reset()

    def _damping(self, est: Estimate, lo: float, hi: float) -> float:
        from controller import horizon

        work = self.work
        if est.state is None or work is None:
            return self.c_reference
        problem = work.problem
        problem.x0[:] = est.state
        road = problem.d.road_v
        road[:] = 0.0
        if est.road_preview is not None:
            ahead = est.road_preview[:min(len(est.road_preview), self.preview_count, len(road) // self.block)]
            road[:len(ahead) * self.block] = ahead.repeat(self.block)
        found = horizon.plan(problem, work.weights, work.share, self.iterations, work.step)
        if not math.isfinite(found.cost):  # a state far outside what the model can follow
            work.reset()
            return self.c_reference
        share = found.share
        work.share[:-1], work.share[-1], work.step = share[1:], share[-1], found.step
        return lo + float(share[0]) * (hi - lo)


#: Laws by config name.
LAWS: Mapping[str, type[Law]] = {cls.name: cls for cls in (
    FixedDamping, SkyhookOnOff, Skyhook, Groundhook, Hybrid, AccelerationDriven, ClippedLqr, RecedingHorizon)}
#: The allowed config names, in documentation order.
LAW_NAMES: tuple[str, ...] = tuple(LAWS)
#: The laws that take a road preview (a ``preview_s`` parameter).
PREVIEW_LAWS: tuple[str, ...] = tuple(name for name, law in LAWS.items()
                                      if "preview_s" in {f.name for f in dataclasses.fields(law)})


def preview_flags(law: str, preview_s: float) -> dict[str, float]:
    """The controller config keys (``--set`` style) by which ``law`` takes a rig's road
    preview of ``preview_s`` (0: none, also where its config gives one); none for a law
    that takes no preview."""
    return {f"laws.{law}.preview_s": preview_s} if law in PREVIEW_LAWS else {}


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
