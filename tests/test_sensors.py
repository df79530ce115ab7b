"""Sensor front end: noise sequence, quantisation, clipping."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_sim.sensors import ACCELEROMETER, NOISE_BLOCK, TRAVEL, Sensors


def test_noise_is_the_seeded_generators_sequence_across_blocks():
    # Drawn in blocks, the noise is what per-sample normal(0, rms) calls give, acc and
    # travel interleaved, past a block boundary too.
    n = NOISE_BLOCK + 37
    sensors = Sensors(seed=7)
    rng = np.random.default_rng(7)
    for k in range(n):
        r = sensors.sample(1.0, 0.01, k)
        acc = 1.0 + rng.normal(0.0, ACCELEROMETER.noise_rms)
        travel = 0.01 + rng.normal(0.0, TRAVEL.noise_rms)
        assert r.sprung_acc_mps2 == round(acc / ACCELEROMETER.lsb) * ACCELEROMETER.lsb
        assert r.travel_m == round(travel / TRAVEL.lsb) * TRAVEL.lsb


def test_ideal_sensors_only_quantise_and_clip():
    sensors = Sensors(noise=False)
    r = sensors.sample(1.234567, -0.1234567, 3)
    assert r.sprung_acc_mps2 == pytest.approx(1.234567, abs=ACCELEROMETER.lsb / 2)
    assert r.travel_m == pytest.approx(-0.1234567, abs=TRAVEL.lsb / 2)
    assert not r.acc_clipped and not r.travel_clipped and r.plant_step == 3
    r = sensors.sample(500.0, -2.0, 4)
    assert r.acc_clipped and r.travel_clipped
    assert r.sprung_acc_mps2 <= ACCELEROMETER.full_scale and r.travel_m >= -TRAVEL.full_scale


def test_rate_must_be_positive():
    with pytest.raises(ValueError, match="sensor rate 0 Hz; allowed: > 0"):
        Sensors(rate_hz=0)
