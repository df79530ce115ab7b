"""State observer: the plant model's full state from what the sensor frames carry.

A steady-state Kalman filter on the controller's linear plant model
(:mod:`controller.plant_model`), discretised at the control period with the damper force
held over it. It is what a model-based law acts on: the wheel and the SBDS node are not
measured, only the sprung mass acceleration, the suspension travel and, from the
AbsorberFrame of the same PlantStep, the rocker angle (the absorber's stroke through
``k_theta``) and the motor speed (its velocity through ``i_g k_theta``).

- Process noise: the road velocity, white (ISO 8608: the road velocity PSD is flat), at
  ``road_velocity_psd_m2_per_s`` (one-sided), plus a white force on every node of
  ``model_force_noise_n`` that stands for what the linear model leaves out (the SBDS end
  stops, the duty's effect between two samples).
- Measurement noise: each channel's white noise and its DBC quantisation.
- Input: the damper force over the last period, which the caller knows from its own last
  command and the measured absorber velocity (the actuator model's force at that duty).

Two gains are computed once: with the AbsorberFrame's readings and without them (a frame
missing or clipped); each update takes the one its sample allows. The a_s reading feeds
the force of the same instant straight through (``D``), as the accelerometer does.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import numpy as np
import numpy.typing as npt
import scipy.linalg

from controller.plant_model import LinearPlant

__all__ = ["MeasurementNoise", "StateObserver"]

FloatArray = npt.NDArray[np.float64]

#: Measured channels with the AbsorberFrame, and without it (SI, see :class:`StateObserver`).
FULL_CHANNELS = ("deflection", "absorber_stroke", "absorber_velocity", "sprung_acc")
REDUCED_CHANNELS = ("deflection", "sprung_acc")


@dataclasses.dataclass(frozen=True)
class MeasurementNoise:
    """Standard deviations of the measured channels in SI units.

    Attributes
    ----------
    travel_m : float
        Suspension travel [m].
    stroke_m : float
        Absorber stroke (rocker angle over ``k_theta``) [m].
    absorber_velocity_m_s : float
        Absorber velocity (motor speed over ``i_g k_theta``) [m/s].
    sprung_acc_m_s2 : float
        Sprung mass acceleration [m/s^2].
    """

    travel_m: float
    stroke_m: float
    absorber_velocity_m_s: float
    sprung_acc_m_s2: float

    def variances(self, channels: tuple[str, ...]) -> FloatArray:
        by_channel = {"deflection": self.travel_m, "absorber_stroke": self.stroke_m,
                      "absorber_velocity": self.absorber_velocity_m_s, "sprung_acc": self.sprung_acc_m_s2}
        return np.array([by_channel[c] ** 2 for c in channels])


class StateObserver:
    """Steady-state Kalman filter of the plant model, one gain per contact regime.

    Parameters
    ----------
    plants : mapping of int to LinearPlant
        The model in each SBDS contact regime (``{0: free, 1: upper stop, -1: lower}``;
        ``{0: ...}`` alone without the SBDS), the force input on top of the same base
        damping.
    period_s : float
        Sample and control period [s].
    noise : MeasurementNoise
        Measurement noise of each channel.
    stroke_m : float
        SBDS stroke ``Mh`` [m] where a contact regime starts (ignored without one).
    road_velocity_psd_m2_per_s : float
        One-sided PSD of the road velocity the filter expects [m^2/s].
    model_force_noise_n : float
        RMS of a white force on each node per period for what the model leaves out [N].

    Raises
    ------
    ValueError
        A non-positive period, noise or PSD; regimes that do not share their state.
    """

    def __init__(self, plants: Mapping[int, LinearPlant], period_s: float, noise: MeasurementNoise, *,
                 stroke_m: float, road_velocity_psd_m2_per_s: float, model_force_noise_n: float) -> None:
        values = {"period_s": period_s, "road_velocity_psd_m2_per_s": road_velocity_psd_m2_per_s,
                  **dataclasses.asdict(noise)}
        for name, value in values.items():
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} {value!r}; allowed: finite and > 0")
        if not (math.isfinite(model_force_noise_n) and model_force_noise_n >= 0.0):
            raise ValueError(f"model_force_noise_n {model_force_noise_n!r}; allowed: finite and >= 0")
        if 0 not in plants or len({p.states for p in plants.values()}) != 1:
            raise ValueError("plants: a free regime (0) is needed, and every regime must share its states")
        self.period_s = float(period_s)
        self.stroke_m = float(stroke_m)
        self._contact = set(plants) >= {1, -1}
        free = plants[0]
        self._deformation = free.row("sbds_deformation").state
        n = free.A.shape[0]
        half = n // 2
        # A white force on each node enters the velocities through the mass matrix, as the
        # damper force does (over one period).
        node_acc = np.zeros((n, half))
        node_acc[half:, :] = free.inverse_mass * period_s
        model_q = (model_force_noise_n ** 2) * node_acc @ node_acc.T
        self._steps: dict[int, tuple[FloatArray, FloatArray, FloatArray]] = {}
        self._gains: dict[tuple[int, bool], tuple[FloatArray, FloatArray, FloatArray, FloatArray]] = {}
        for regime, plant in plants.items():
            ad, bd, bc, qd_road = plant.discretise(period_s)
            self._steps[regime] = (ad, bd, bc)
            # Two-sided intensity of the road velocity is half its one-sided PSD.
            q = 0.5 * road_velocity_psd_m2_per_s * qd_road + model_q
            for full, channels in ((True, FULL_CHANNELS), (False, REDUCED_CHANNELS)):
                rows = [plant.row(c) for c in channels]
                c_mat = np.array([r.state for r in rows])
                # A road-velocity feedthrough (a_s without the SBDS) is white measurement
                # noise correlated with the process noise: its variance is added, the
                # correlation neglected.
                r_var = np.diag(noise.variances(channels)
                                + 0.5 * road_velocity_psd_m2_per_s / period_s * np.array([r.road ** 2 for r in rows]))
                p = scipy.linalg.solve_discrete_are(ad.T, c_mat.T, q, r_var)
                gain = p @ c_mat.T @ np.linalg.inv(c_mat @ p @ c_mat.T + r_var)
                self._gains[(regime, full)] = (c_mat, np.array([r.force for r in rows]),
                                               np.array([r.const for r in rows]), gain)
        self.reset()

    def reset(self) -> None:
        """Back to rest: the state at static equilibrium, SBDS free, no previous sample."""
        self._x = np.zeros(self._steps[0][0].shape[0])
        self._primed = False
        self.regime = 0

    @property
    def state(self) -> FloatArray:
        """The latest estimate (a copy)."""
        return self._x.copy()

    def _regime_of(self, deformation_m: float) -> int:
        if not self._contact or -self.stroke_m <= deformation_m <= self.stroke_m:
            return 0
        return 1 if deformation_m > 0.0 else -1

    def update(self, travel_m: float, sprung_acc_m_s2: float, force_n: float, previous_force_n: float, *,
               stroke_m: float | None = None, absorber_velocity_m_s: float | None = None) -> FloatArray:
        """Predict over the last period with ``previous_force_n``, correct with this sample.

        With the AbsorberFrame the contact regime of both the prediction and the
        correction is the one of this sample's measured SBDS deformation (travel minus
        stroke); without it the prediction keeps the previous regime and the correction
        takes the predicted deformation's.

        Parameters
        ----------
        travel_m, sprung_acc_m_s2 : float
            This sample's travel and sprung mass acceleration.
        force_n : float
            Damper force at this sample's instant (feeds the a_s reading through).
        previous_force_n : float
            Damper force held over the period that ends now.
        stroke_m, absorber_velocity_m_s : float, optional
            The AbsorberFrame's readings; both or neither.

        Returns
        -------
        ndarray
            The state estimate (a new array; the plant model's state order).
        """
        full = stroke_m is not None and absorber_velocity_m_s is not None
        # The regime the period ended in predicts it: with the measured deformation it is
        # known (the stop's stiff contact mis-predicted for a whole period costs far more
        # than entering it a little early); without it, the one the last update found.
        regime = self._regime_of(travel_m - stroke_m) if full else self.regime  # type: ignore[operator]
        if self._primed:
            ad, bd, bc = self._steps[regime]
            prior = ad @ self._x + bd * previous_force_n + bc
        else:
            prior = self._x
            self._primed = True
        if full:
            y = np.array((travel_m, stroke_m, absorber_velocity_m_s, sprung_acc_m_s2))
        else:
            y = np.array((travel_m, sprung_acc_m_s2))
            regime = self._regime_of(float(self._deformation @ prior))
        c_mat, d_force, d_const, gain = self._gains[(regime, full)]
        self._x = prior + gain @ (y - c_mat @ prior - d_force * force_n - d_const)
        self.regime = regime
        return self._x
