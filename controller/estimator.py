"""State estimation from the sensor frame: the velocities the control laws need.

Inputs (SensorFrame of the DBC): sprung mass acceleration ``a_s`` [m/s^2] from the
accelerometer and suspension travel ``x_rel = z_s - z_u`` [m] (positive = extension)
from the wire displacement sensor; from the AbsorberFrame of the same PlantStep, when it
came, the rocker angle and the motor speed.

- Sprung absolute velocity ``v_s``: leaky integration of ``a_s``,
  ``V_s(s) = A_s(s) / (s + w_c)`` (an integrator behind a first-order high-pass at
  ``sprung_velocity_corner_hz``). A pure integrator would turn accelerometer bias into an
  unbounded ramp; the leak bounds it to ``bias / w_c``, at the price of a phase lead
  ``atan(f_c / f)`` and a gain ``f / sqrt(f^2 + f_c^2)`` at frequency ``f``.
- Relative velocity ``v_rel = dx_rel/dt``: backward difference behind a first-order
  low-pass at ``relative_velocity_bandwidth_hz`` (the travel's 1e-5 m quantisation
  differentiated at 500 Hz is 5 mm/s of noise without it).
- Lower-node velocity ``v_u = v_s - v_rel``.
- Absorber velocity ``v_abs`` (its upper minus its lower node: what the damping
  multiplies): the motor speed over ``i_g k_theta`` when the AbsorberFrame came, else
  ``v_rel``. Without the SBDS the two are the same; with it the absorber works between
  the sprung mass and the SBDS node, and the travel rate is not its velocity.
- SBDS deformation ``zh - zu`` = travel minus the absorber's stroke (rocker angle over
  ``k_theta``), and its rate ``v_rel - v_abs``; 0 without the AbsorberFrame.
- The road ahead (:class:`RoadPreview`, for a preview law): from the RoadPreview frames
  of a rig that sends them, the mean road velocity of each control period from this one on.

Both filters use the exact (matched) pole ``exp(-w dt)``, so they stay stable and
meaningful for any step ``dt`` (missed periods, other rates), not only the nominal one.

Accuracy at 500 Hz with the defaults (0.15 Hz, 80 Hz), 1..10 Hz, against the true
signals (checked by tests/test_controller_core.py on synthetic sines):
``v_s`` gain within 1.5 %, phase lead at most 9 degrees (8.5 at 1 Hz, 0.9 at 10 Hz);
``v_rel`` gain within 1 %, phase lag at most 8 degrees (7.7 at 10 Hz). ``v_u`` carries
both errors in absolute terms: ``|dV_u| <= 0.16 |V_s| + 0.14 |V_rel|`` (relative to a
small ``v_u`` that can be large: groundhook inherits it).
"""

from __future__ import annotations

import collections
import math
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

#: Default corner of the leaky integrator [Hz] (bias 0.05 m/s^2 -> 0.053 m/s offset).
DEFAULT_SPRUNG_VELOCITY_CORNER_HZ = 0.15
#: Default bandwidth of the travel differentiator [Hz].
DEFAULT_RELATIVE_VELOCITY_BANDWIDTH_HZ = 80.0


class SensorSample(NamedTuple):
    """One decoded sensor frame (immutable; a named tuple, as :class:`Estimate`: one of
    each is made every control period, and a frozen dataclass costs 4x to create).

    Attributes
    ----------
    a_s : float
        Sprung mass acceleration [m/s^2].
    x_rel : float
        Suspension travel ``z_s - z_u`` [m], positive = extension.
    motor_speed_rad_s : float or None
        Motor shaft speed [rad/s] when known (AbsorberFrame of the same PlantStep),
        positive = extension.
    sensor_fault : bool
        The sender marked a reading bad (SensorFrame.SensorFault): never use it.
    plant_step : int or None
        PlantStep of the frame (lockstep pairs command k with sensor frame k).
    rocker_angle_rad : float or None
        Rocker-arm angle from its static position [rad] when known (AbsorberFrame of the
        same PlantStep): k_theta times the absorber's stroke.
    road_height_ahead_m : float or None
        Road height ``road_ahead_s`` after this sample [m] when the rig sends a preview (its
        latest RoadPreview, of this PlantStep or a few before).
    road_ahead_s : float or None
        How far ahead of this sample that height is [s].
    """

    a_s: float
    x_rel: float
    motor_speed_rad_s: float | None = None
    sensor_fault: bool = False
    plant_step: int | None = None
    rocker_angle_rad: float | None = None
    road_height_ahead_m: float | None = None
    road_ahead_s: float | None = None

    def is_finite(self) -> bool:
        """Whether the readings the estimator uses are finite numbers."""
        speed_ok = self.motor_speed_rad_s is None or math.isfinite(self.motor_speed_rad_s)
        angle_ok = self.rocker_angle_rad is None or math.isfinite(self.rocker_angle_rad)
        return math.isfinite(self.a_s) and math.isfinite(self.x_rel) and speed_ok and angle_ok


class Estimate(NamedTuple):
    """Estimated state at one step (all SI).

    Attributes
    ----------
    v_s : float
        Sprung mass absolute velocity [m/s].
    v_rel : float
        Travel rate ``v_s - v_u`` [m/s], positive = extension.
    v_u : float
        Lower-node (unsprung side) absolute velocity [m/s].
    a_s : float
        Sprung mass acceleration, as measured [m/s^2].
    x_rel : float
        Suspension travel, as measured [m].
    v_abs : float
        Absorber velocity, upper minus lower node [m/s]: the damping force is
        ``c * v_abs``.
    sbds_deformation : float
        SBDS deformation ``zh - zu`` [m] (0 when unknown or without the SBDS).
    sbds_rate : float
        Its rate [m/s] (0 when unknown).
    state : ndarray or None
        The observer's estimate of the plant model's state (``controller.plant_model``
        order), when the core runs one (a model-based law).
    road_preview : ndarray or None
        The road velocity ahead [m/s], one mean per control period from this one on, when
        the core keeps a :class:`RoadPreview` (a preview law) and the rig sends one.
    """

    v_s: float
    v_rel: float
    v_u: float
    a_s: float
    x_rel: float
    v_abs: float
    sbds_deformation: float = 0.0
    sbds_rate: float = 0.0
    state: npt.NDArray[np.float64] | None = None
    road_preview: npt.NDArray[np.float64] | None = None

    def is_finite(self) -> bool:
        """Whether every field is a finite number (the state's: its sum is, which a NaN or
        an infinity in it never leaves finite)."""
        isfinite = math.isfinite
        return (isfinite(self.v_s) and isfinite(self.v_rel) and isfinite(self.v_u) and isfinite(self.a_s)
                and isfinite(self.x_rel) and isfinite(self.v_abs) and isfinite(self.sbds_deformation)
                and isfinite(self.sbds_rate) and (self.state is None or isfinite(self.state.sum()))
                and (self.road_preview is None or isfinite(self.road_preview.sum())))


_NAN_ESTIMATE = Estimate(math.nan, math.nan, math.nan, math.nan, math.nan, math.nan)


class Estimator:
    """Velocities from acceleration and travel (see the module docstring).

    Parameters
    ----------
    sprung_velocity_corner_hz : float
        Corner of the leaky integrator of ``a_s`` [Hz] (0.1..0.3 is the useful band:
        lower drifts longer on bias, higher leads more in phase near the 1 Hz body mode).
    relative_velocity_bandwidth_hz : float
        Low-pass bandwidth of the travel derivative [Hz].
    motion_ratio_rad_per_m : float or None
        Motor angle per absorber travel (``i_g * k_theta``); None: the motor speed is not
        used (``v_abs = v_rel``).
    k_theta_rad_per_m : float or None
        Rocker angle per absorber travel; None: the rocker angle is not used (no SBDS
        deformation).

    Raises
    ------
    ValueError
        Non-positive or non-finite frequency or ratio.
    """

    def __init__(self, sprung_velocity_corner_hz: float = DEFAULT_SPRUNG_VELOCITY_CORNER_HZ,
                 relative_velocity_bandwidth_hz: float = DEFAULT_RELATIVE_VELOCITY_BANDWIDTH_HZ, *,
                 motion_ratio_rad_per_m: float | None = None, k_theta_rad_per_m: float | None = None) -> None:
        for name, value in (("sprung_velocity_corner_hz", sprung_velocity_corner_hz),
                            ("relative_velocity_bandwidth_hz", relative_velocity_bandwidth_hz)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} {value!r} must be a positive finite frequency in Hz")
        for name, ratio in (("motion_ratio_rad_per_m", motion_ratio_rad_per_m),
                            ("k_theta_rad_per_m", k_theta_rad_per_m)):
            if ratio is not None and not (math.isfinite(ratio) and ratio > 0.0):
                raise ValueError(f"{name} {ratio!r} must be a positive finite ratio in rad/m, or None")
        self.sprung_velocity_corner_hz = float(sprung_velocity_corner_hz)
        self.relative_velocity_bandwidth_hz = float(relative_velocity_bandwidth_hz)
        self.motion_ratio_rad_per_m = motion_ratio_rad_per_m
        self.k_theta_rad_per_m = k_theta_rad_per_m
        self._w_c = 2.0 * math.pi * self.sprung_velocity_corner_hz
        self._w_d = 2.0 * math.pi * self.relative_velocity_bandwidth_hz
        self.reset()

    def reset(self) -> None:
        """Forget the filter states; the next update starts from rest (v_s = v_rel = 0)."""
        self._primed = False
        self._v_s = 0.0
        self._v_rel = 0.0
        self._a_prev = 0.0
        self._x_prev = 0.0
        self._dt_cached = -1.0
        self._leak = 1.0
        self._smooth = 0.0

    @property
    def primed(self) -> bool:
        """Whether a sample has been seen since the last reset."""
        return self._primed

    def update(self, sample: SensorSample, dt: float) -> Estimate:
        """Advance the filters by one sample taken ``dt`` after the previous one.

        Parameters
        ----------
        sample : SensorSample
            The new readings.
        dt : float
            Time since the previous sample [s]; ignored on the first sample after a
            reset (there is no previous one to differentiate against).

        Returns
        -------
        Estimate
            The state now. A non-finite reading or ``dt`` (NaN, inf, or ``dt <= 0``)
            resets the filters and returns an estimate of NaN, so a bad value is never
            integrated into the state and the caller's NaN path (PASSIVE) takes over.
        """
        if not sample.is_finite() or (self._primed and not (math.isfinite(dt) and dt > 0.0)):
            self.reset()
            return _NAN_ESTIMATE
        a_s, x_rel = float(sample.a_s), float(sample.x_rel)
        if not self._primed:
            self._primed = True
        else:
            if dt != self._dt_cached:  # exp() only when the step changes (rarely)
                self._dt_cached = dt
                self._leak = math.exp(-self._w_c * dt)
                self._smooth = 1.0 - math.exp(-self._w_d * dt)
            # Trapezoid on the acceleration (no half-sample lag), then the leak.
            self._v_s = self._leak * self._v_s + 0.5 * dt * (a_s + self._a_prev)
            self._v_rel += self._smooth * ((x_rel - self._x_prev) / dt - self._v_rel)
        self._a_prev, self._x_prev = a_s, x_rel
        v_rel = self._v_rel
        v_abs, deformation, rate = v_rel, 0.0, 0.0
        speed, angle = sample.motor_speed_rad_s, sample.rocker_angle_rad
        if speed is not None and self.motion_ratio_rad_per_m is not None:
            v_abs = speed / self.motion_ratio_rad_per_m
            if angle is not None and self.k_theta_rad_per_m is not None:
                deformation = x_rel - angle / self.k_theta_rad_per_m
                rate = v_rel - v_abs
        return Estimate(self._v_s, v_rel, self._v_s - v_rel, a_s, x_rel, v_abs, deformation, rate)


class RoadPreview:
    """The road ahead from the rig's RoadPreview frames: the mean road velocity of each of
    the next ``periods`` control periods, what a preview law takes (``Estimate.road_preview``).

    Each sample that brings a preview gives the road height ``ahead_s`` after the sample's
    time; the heights are kept by the time they belong to. Each period the height at the
    start of each period ahead is read off them (linear between two, the nearest beyond
    them: a stretch not yet seen counts as flat) and differenced over the period. With one
    preview per control period ``ahead_s`` after it, a whole number of periods (lockstep),
    every height is read at a time it was given for.

    Parameters
    ----------
    periods : int
        Periods ahead the law takes.
    period_s : float
        Control period [s].
    timeout_s : float
        No preview for this long and there is none (:meth:`velocities` gives None) [s].
    """

    def __init__(self, periods: int, period_s: float, timeout_s: float) -> None:
        if periods < 1 or not (period_s > 0.0 and timeout_s > 0.0):
            raise ValueError(f"road preview of {periods} periods of {period_s!r} s, timeout {timeout_s!r} s; "
                             "allowed: >= 1 period, a period and timeout > 0")
        self.periods = periods
        self.period_s = period_s
        self.timeout_s = timeout_s
        self._offsets = np.arange(periods + 1) * period_s
        #: Previews taken since construction (``reset`` keeps the count).
        self.taken = 0
        self.reset()

    def reset(self) -> None:
        """Forget every height seen."""
        self._times: collections.deque[float] = collections.deque()
        self._heights: collections.deque[float] = collections.deque()
        self._last_sample_s = -math.inf

    def add(self, sample_s: float, height_m: float, ahead_s: float) -> None:
        """The preview of the sample taken at ``sample_s``: the road is ``height_m`` high
        ``ahead_s`` later. A non-finite value or a time before the last one is dropped."""
        t = sample_s + ahead_s
        if not (math.isfinite(t) and math.isfinite(height_m)) or (self._times and t <= self._times[-1]):
            return
        self._times.append(t)
        self._heights.append(height_m)
        self.taken += 1
        self._last_sample_s = sample_s

    def covers(self, now_s: float) -> bool:
        """Whether the heights kept reach back to ``now_s`` (within half a period), so the
        whole window ahead is the rig's road: not so for a preview's first ``ahead_s``.
        Read after :meth:`velocities`, which forgets a preview past its timeout."""
        return bool(self._times) and self._times[0] <= now_s + 0.5 * self.period_s

    def velocities(self, now_s: float) -> npt.NDArray[np.float64] | None:
        """The mean road velocity of each of the next :attr:`periods` periods from
        ``now_s`` on [m/s]; None without a preview newer than :attr:`timeout_s`."""
        if now_s - self._last_sample_s > self.timeout_s:
            if self._times:
                self.reset()
            return None
        times, heights = self._times, self._heights
        while len(times) > 1 and times[1] <= now_s:  # the one before now stays: it bounds now
            times.popleft()
            heights.popleft()
        at = np.interp(now_s + self._offsets, np.fromiter(times, float, len(times)),
                       np.fromiter(heights, float, len(heights)))
        return np.diff(at) / self.period_s
