"""Sensor models of the rig: noise, ADC quantisation and sample-and-hold at the sensor rate.

What the controller sees of the plant: the sprung-mass accelerometer, the suspension
travel (wire displacement), the rocker (inertial mass) angle and the motor speed, sampled
at ``rate_hz`` (held between samples), with white noise and the quantisation of a
``bits``-bit converter over its range.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Channel:
    """One analogue sensor channel.

    Attributes
    ----------
    noise_rms : float
        White noise RMS in the channel's unit (assumed figures below).
    full_scale : float
        ADC range is +-full_scale; readings clip there.
    bits : int
        ADC resolution.
    """

    noise_rms: float
    full_scale: float
    bits: int = 16

    @property
    def lsb(self) -> float:
        return 2.0 * self.full_scale / (2**self.bits)


#: Accelerometer: 0.02 m/s^2 RMS noise, +-200 m/s^2 (assumed: an industrial MEMS sensor).
ACCELEROMETER = Channel(noise_rms=0.02, full_scale=200.0)
#: Travel sensor: 20 um RMS noise, +-0.5 m (assumed: a wire potentiometer over the 400 mm travel).
TRAVEL = Channel(noise_rms=20e-6, full_scale=0.5)
#: Rocker angle: 5e-5 rad RMS noise, +-0.65 rad (assumed: a 16-bit absolute encoder, 2e-5
#: rad per count, 20 um at the suspension coordinate through k_theta = 2.5 rad/m).
ROCKER_ANGLE = Channel(noise_rms=5e-5, full_scale=0.65)
#: Motor speed: 0.05 rad/s RMS noise, +-320 rad/s (assumed: resolver-derived speed; 320
#: rad/s is 2.7 m/s of absorber velocity through i_g k_theta = 120 rad/m).
MOTOR_SPEED = Channel(noise_rms=0.05, full_scale=320.0)
#: Road preview: noiseless, 20 bits of 1e-5 m (+-5.24 m), the RoadPreview frame's (assumed:
#: on the rig the preview is the exciter's own drive, known exactly; a vehicle's look-ahead
#: sensor would add noise).
ROAD_PREVIEW = Channel(noise_rms=0.0, full_scale=2**19 * 1e-5, bits=20)


#: Noise samples drawn per generator call.
NOISE_BLOCK = 4096


@dataclasses.dataclass
class Reading:
    """One sample of the sensors: values, clip flags and the plant step it was taken at."""

    sprung_acc_mps2: float
    travel_m: float
    rocker_angle_rad: float
    motor_speed_rad_s: float
    acc_clipped: bool
    travel_clipped: bool
    angle_clipped: bool
    speed_clipped: bool
    plant_step: int


class Sensors:
    """Sample-and-hold sensor front end with seeded noise.

    Parameters
    ----------
    rate_hz : float
        Sampling rate; the plant must step at an integer multiple of it.
    seed : int or SeedSequence
        Noise seed (runs are reproducible).
    noise : bool
        False: ideal sensors (only ADC quantisation), for comparisons with theory.
    """

    def __init__(self, rate_hz: float = 1000.0, *, seed: int | np.random.SeedSequence = 0, noise: bool = True,
                 accelerometer: Channel = ACCELEROMETER, travel: Channel = TRAVEL,
                 rocker_angle: Channel = ROCKER_ANGLE, motor_speed: Channel = MOTOR_SPEED,
                 road_preview: Channel = ROAD_PREVIEW) -> None:
        if not rate_hz > 0:
            raise ValueError(f"sensor rate {rate_hz} Hz; allowed: > 0")
        self.rate_hz = float(rate_hz)
        self.noise = noise
        self.acc = accelerometer
        self.travel = travel
        self.rocker_angle = rocker_angle
        self.motor_speed = motor_speed
        self.road_preview = road_preview
        self.reseed(seed)

    def reseed(self, seed: int | np.random.SeedSequence) -> None:
        """Start the noise sequence again from ``seed`` (a new test, :meth:`FirmwareSim.new_test`)."""
        self._rng = np.random.default_rng(seed)
        self._z: list[float] = []
        self._next = 0

    def _standard_normal(self) -> float:
        # Drawn in blocks (one generator call per 4096 samples, not per sample): the
        # same sequence as scalar draws, since normal(0, s) is s times the next one.
        if self._next >= len(self._z):
            self._z = self._rng.standard_normal(NOISE_BLOCK).tolist()
            self._next = 0
        z = self._z[self._next]
        self._next += 1
        return z

    def _convert(self, value: float, ch: Channel) -> tuple[float, bool]:
        if self.noise and ch.noise_rms > 0:
            value += ch.noise_rms * self._standard_normal()
        clipped = abs(value) >= ch.full_scale
        value = min(max(value, -ch.full_scale), ch.full_scale - ch.lsb)
        return round(value / ch.lsb) * ch.lsb, clipped

    def sample(self, sprung_acc_mps2: float, travel_m: float, rocker_angle_rad: float, motor_speed_rad_s: float,
               plant_step: int) -> Reading:
        """Convert true plant values into a reading (noise drawn in this order)."""
        a, a_clip = self._convert(sprung_acc_mps2, self.acc)
        x, x_clip = self._convert(travel_m, self.travel)
        angle, angle_clip = self._convert(rocker_angle_rad, self.rocker_angle)
        speed, speed_clip = self._convert(motor_speed_rad_s, self.motor_speed)
        return Reading(a, x, angle, speed, a_clip, x_clip, angle_clip, speed_clip, plant_step)

    def road_height(self, road_height_m: float) -> tuple[float, bool]:
        """Convert the road height ahead into the preview's reading and its clip flag (it
        draws noise only when its channel has some: none by default, so a rig with a
        preview draws the same noise for the other channels as one without)."""
        return self._convert(road_height_m, self.road_preview)
