"""Delivered damping through the controller's mapping (bench/duty.py, sbds-theory duty-sweep --delivered)."""

from __future__ import annotations

import math

import pytest

from bench.duty import delivered_damping
from controller.damping import load_actuator_model
from firmware_sim.actuator.identify import dead_zone_fundamental_ratio
from protocols.value_tables import Mode

MODEL = load_actuator_model()


@pytest.mark.parametrize(("amplitude", "duty"), [(0.05, 0.5), (2 * math.pi * 0.010, 0.8), (0.1, 0.3),
                                                 (2 * math.pi * 0.040, 0.9)])
def test_commands_within_reach_are_delivered_within_3_percent(amplitude: float, duty: float) -> None:
    # 1 Hz sines from 0.05 m/s (the force-displacement loops at 10 and 40 mm among them),
    # eq. 31's damping at the duty commanded through the mapping at 500 Hz.
    target = float(MODEL.damping_n_s_per_m(duty, Mode.ENERGY))
    res = delivered_damping(target, amplitude, 1.0)
    assert res["delivered"] == pytest.approx(target, rel=0.03)
    assert res["delivered"] == pytest.approx(res["reported"], rel=5e-4)  # TargetDamping tells the truth
    # Without the velocity the diodes' dead zone takes its describing-function share off.
    plain = delivered_damping(target, amplitude, 1.0, compensate=False)
    share = dead_zone_fundamental_ratio(MODEL.dead_velocity_m_s, amplitude)
    assert plain["delivered"] == pytest.approx(MODEL.c0 + (target - MODEL.c0) * share, rel=5e-3)
    assert plain["delivered"] < 0.97 * target


def test_beyond_reach_the_mapping_takes_duty_one_and_reports_what_that_gives() -> None:
    top = MODEL.damping_range(Mode.ENERGY).max_n_s_per_m
    res = delivered_damping(top, 0.05, 1.0)
    assert res["clamped_share"] == 1.0
    assert res["delivered"] < 0.8 * top
    assert res["delivered"] == pytest.approx(res["reported"], rel=5e-4)


def test_regen_is_delivered_too() -> None:
    rng = MODEL.damping_range(Mode.REGEN)
    target = 0.5 * (rng.min_n_s_per_m + rng.max_n_s_per_m)
    res = delivered_damping(target, 0.1, 1.0, mode=Mode.REGEN)
    assert res["delivered"] == pytest.approx(target, rel=0.03)


def test_duty_sweep_cli_shows_the_delivered_table(tmp_path, capsys) -> None:
    import json

    from bench.theory import main

    assert main(["duty-sweep", "--points", "3", "--delivered", "--amplitudes-mps", "0.1", "--json",
                 "--out", str(tmp_path)]) == 0
    data = json.loads(capsys.readouterr().out)["delivered"]
    assert len(data["rows"]) == 10 and data["max_abs_delivered_vs_commanded_pct_within_reach"] < 3.0
    assert data["max_abs_delivered_vs_reported_pct"] < 0.05 and data["max_abs_uncompensated_pct"] > 10.0
    assert (tmp_path / "duty_delivered.png").exists() and (tmp_path / "duty_delivered.csv").exists()


def test_the_bench_duty_sweeps_reach_is_what_duty_one_gives_at_the_recorded_speed() -> None:
    # A synthesized sweep holds each duty constant (no controller in the loop): at duty 1 the
    # delivered damping is the absorber's reach at that speed, below eq. 31's command.
    from bench.procedures.duty_sweep import duty_sweep
    from tests.synthetic import synthesize_test_data

    res = duty_sweep(synthesize_test_data("duty_sweep", "sbds", points=5, frequency_hz=2.0,
                                          velocity_amplitude_mps=0.06))
    assert res.measured_n_s_per_m[-1] == pytest.approx(res.reach_n_s_per_m[-1], rel=5e-3)
    assert list(res.within_reach) == [True, True, True, True, False]
    assert res.json_fields()["duty_sweep"]["reach_n_s_per_m"][-1] == pytest.approx(res.reach_n_s_per_m[-1])
