"""Sensor front end: noise sequence, quantisation, clipping."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_sim.sensors import ACCELEROMETER, MOTOR_SPEED, NOISE_BLOCK, ROCKER_ANGLE, TRAVEL, Sensors


def test_noise_is_the_seeded_generators_sequence_across_blocks():
    # Drawn in blocks, the noise is what per-sample normal(0, rms) calls give, the four
    # channels interleaved, past a block boundary too.
    n = NOISE_BLOCK + 37
    sensors = Sensors(seed=7)
    rng = np.random.default_rng(7)
    for k in range(n):
        r = sensors.sample(1.0, 0.01, 0.02, 3.0, k)
        for got, true, ch in ((r.sprung_acc_mps2, 1.0, ACCELEROMETER), (r.travel_m, 0.01, TRAVEL),
                              (r.rocker_angle_rad, 0.02, ROCKER_ANGLE), (r.motor_speed_rad_s, 3.0, MOTOR_SPEED)):
            assert got == round((true + rng.normal(0.0, ch.noise_rms)) / ch.lsb) * ch.lsb


def test_ideal_sensors_only_quantise_and_clip():
    sensors = Sensors(noise=False)
    r = sensors.sample(1.234567, -0.1234567, 0.1234567, -12.34567, 3)
    assert r.sprung_acc_mps2 == pytest.approx(1.234567, abs=ACCELEROMETER.lsb / 2)
    assert r.travel_m == pytest.approx(-0.1234567, abs=TRAVEL.lsb / 2)
    assert r.rocker_angle_rad == pytest.approx(0.1234567, abs=ROCKER_ANGLE.lsb / 2)
    assert r.motor_speed_rad_s == pytest.approx(-12.34567, abs=MOTOR_SPEED.lsb / 2)
    assert not (r.acc_clipped or r.travel_clipped or r.angle_clipped or r.speed_clipped) and r.plant_step == 3
    r = sensors.sample(500.0, -2.0, 1.0, -400.0, 4)
    assert r.acc_clipped and r.travel_clipped and r.angle_clipped and r.speed_clipped
    assert r.sprung_acc_mps2 <= ACCELEROMETER.full_scale and r.travel_m >= -TRAVEL.full_scale


def test_rate_must_be_positive():
    with pytest.raises(ValueError, match="sensor rate 0 Hz; allowed: > 0"):
        Sensors(rate_hz=0)
