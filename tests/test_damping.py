"""The controller's duty <-> damping model (controller/damping.py) and its shipped file."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.damping import ActuatorModel, Clamp, DampingDomainError, default_model_path, load_actuator_model
from protocols.errors import ConfigError
from protocols.value_tables import Mode
from runtime.config import load_toml

MODEL = load_actuator_model()
#: c(1) from the file's numbers, written out independently of the module.
C_RH = MODEL.c0 + MODEL.ke * MODEL.kt * (MODEL.i_g * MODEL.k_theta) ** 2 / (MODEL.Rm + MODEL.Rh)
C_RB = MODEL.c0 + MODEL.ke * MODEL.kt * (MODEL.i_g * MODEL.k_theta) ** 2 / (MODEL.Rm + MODEL.Rb)

duties = st.floats(0.0, 1.0, allow_nan=False)
controlled = st.sampled_from([Mode.ENERGY, Mode.REGEN])


@settings(max_examples=200, deadline=None)
@given(a=duties, b=duties, mode=controlled)
def test_damping_is_non_decreasing_in_duty(a: float, b: float, mode: Mode) -> None:
    lo, hi = sorted((a, b))
    assert MODEL.damping_n_s_per_m(lo, mode) <= MODEL.damping_n_s_per_m(hi, mode)


@settings(max_examples=200, deadline=None)
@given(du=duties, mode=st.sampled_from(list(Mode)))
def test_damping_stays_within_the_mode_range(du: float, mode: Mode) -> None:
    rng = MODEL.damping_range(mode)
    c = float(MODEL.damping_n_s_per_m(du, mode))
    assert rng.min_n_s_per_m <= c <= rng.max_n_s_per_m


def test_end_points_are_c0_and_c_of_rh() -> None:
    assert MODEL.damping_n_s_per_m(0.0) == MODEL.c0
    assert MODEL.damping_n_s_per_m(1.0) == pytest.approx(C_RH, rel=1e-14)
    half = MODEL.c0 + (C_RH - MODEL.c0) * (MODEL.Rm + MODEL.Rh) / (MODEL.Rm + 2 * MODEL.Rh)  # Rd = 2 Rh
    assert MODEL.damping_n_s_per_m(0.5) == pytest.approx(half, rel=1e-12)


def test_ranges_per_mode_and_authority() -> None:
    assert MODEL.damping_range(Mode.ENERGY).min_n_s_per_m == MODEL.c0
    assert MODEL.damping_range(Mode.ENERGY).max_n_s_per_m == pytest.approx(C_RH, rel=1e-14)
    passive = MODEL.damping_range(Mode.PASSIVE)
    assert passive.min_n_s_per_m == passive.max_n_s_per_m == pytest.approx(C_RB, rel=1e-14)
    assert MODEL.damping_range(Mode.OPEN).max_n_s_per_m == MODEL.c0
    k = MODEL.gain_n_s_ohm_per_m
    regen = MODEL.damping_range(Mode.REGEN)
    assert regen.min_n_s_per_m == pytest.approx(MODEL.c0 + k / (MODEL.Rm + MODEL.converter_r_max_ohm))
    assert regen.max_n_s_per_m == pytest.approx(MODEL.c0 + k / (MODEL.Rm + MODEL.converter_r_min_ohm))
    # The brief's sizing: full authority above 45 kN*s/m, fail-safe in the middle.
    assert C_RH >= 45e3
    assert 8e3 <= C_RB <= 15e3


@settings(max_examples=300, deadline=None)
@given(frac=st.floats(0.0, 1.0), mode=controlled)
def test_inverse_round_trips_over_the_achievable_range(frac: float, mode: Mode) -> None:
    rng = MODEL.damping_range(mode)
    target = rng.min_n_s_per_m + frac * (rng.max_n_s_per_m - rng.min_n_s_per_m)
    result = MODEL.duty_for_damping(target, mode)
    assert Clamp(int(result.clamped)) is Clamp.NONE
    assert 0.0 <= float(result.duty) <= 1.0
    assert float(MODEL.damping_n_s_per_m(result.duty, mode)) == pytest.approx(target, rel=1e-9)


@settings(max_examples=100, deadline=None)
@given(du=duties)
def test_duty_round_trips_through_the_damping(du: float) -> None:
    back = MODEL.duty_for_damping(MODEL.damping_n_s_per_m(du)).duty
    assert float(back) == pytest.approx(du, abs=1e-9)


def test_out_of_range_targets_clamp_to_the_nearest_end_and_say_so() -> None:
    result = MODEL.duty_for_damping([0.0, MODEL.c0 / 2, 20e3, 2 * C_RH, 1e9])
    np.testing.assert_array_equal(result.clamped, [Clamp.LOW, Clamp.LOW, Clamp.NONE, Clamp.HIGH, Clamp.HIGH])
    np.testing.assert_array_equal(result.duty[[0, 1, 3, 4]], [0.0, 0.0, 1.0, 1.0])
    np.testing.assert_allclose(result.damping_n_s_per_m[[0, 3]], [MODEL.c0, C_RH], rtol=1e-12)
    assert result.any_clamped
    assert not MODEL.duty_for_damping(20e3).any_clamped


def test_fixed_modes_flag_how_the_target_compares() -> None:
    result = MODEL.duty_for_damping([1e3, C_RB, 30e3], Mode.PASSIVE)
    np.testing.assert_array_equal(result.clamped, [Clamp.LOW, Clamp.NONE, Clamp.HIGH])
    np.testing.assert_array_equal(result.duty, 0.0)
    np.testing.assert_allclose(result.damping_n_s_per_m, C_RB)


def test_vectorised_shapes_follow_the_input() -> None:
    grid = np.linspace(0.0, 1.0, 12).reshape(3, 4)
    assert MODEL.damping_n_s_per_m(grid).shape == (3, 4)
    assert MODEL.duty_for_damping(MODEL.damping_n_s_per_m(grid)).duty.shape == (3, 4)


@pytest.mark.parametrize("bad", [np.nan, -0.1, np.inf, -np.inf, 1.5, [0.2, np.nan]])
def test_bad_duty_raises_a_value_error_naming_it(bad: object) -> None:
    with pytest.raises(DampingDomainError, match="duty"):
        MODEL.damping_n_s_per_m(bad)  # type: ignore[arg-type]
    assert issubclass(DampingDomainError, ValueError)


@pytest.mark.parametrize("bad", [np.nan, -1.0, np.inf, [1e4, -5.0]])
def test_bad_target_raises(bad: object) -> None:
    with pytest.raises(DampingDomainError, match="target damping"):
        MODEL.duty_for_damping(bad)  # type: ignore[arg-type]


def test_unknown_mode_raises_naming_the_allowed_ones() -> None:
    with pytest.raises(DampingDomainError, match="PASSIVE=0"):
        MODEL.damping_range(7)


def test_linearity_deviation_closed_form_matches_a_dense_grid() -> None:
    du = np.linspace(0.0, 1.0, 200_001)
    for mode in (Mode.ENERGY, Mode.REGEN):
        c = MODEL.damping_n_s_per_m(du, mode)
        gap = c - (c[0] + (c[-1] - c[0]) * du)
        stated = MODEL.linearity_deviation(mode)
        assert gap.min() >= -1e-9  # concave: never below its chord
        assert stated.deviation_n_s_per_m == pytest.approx(gap.max(), rel=1e-6)
        assert stated.duty == pytest.approx(du[np.argmax(gap)], abs=1e-4)


def test_shipped_model_is_nearly_linear_as_stated() -> None:
    # Rm/Rh = 0.077: the gap is 1.85 % of the span (858 N*s/m) near du = 0.49.
    stated = MODEL.linearity_deviation(Mode.ENERGY)
    assert stated.relative_to_span == pytest.approx(0.01852, abs=5e-5)
    assert stated.deviation_n_s_per_m == pytest.approx(857.4, abs=0.5)
    r = MODEL.Rm / MODEL.Rh
    assert stated.relative_to_span < r / 4  # the small-Rm bound r du (1 - du) <= r/4


def test_from_mapping_accepts_numbers_and_quantities_and_rejects_unknown_keys() -> None:
    values = {k: q.value for k, q in MODEL.provenance.items()}
    assert ActuatorModel.from_mapping(values) == MODEL
    assert ActuatorModel.from_mapping(dict(MODEL.provenance)) == MODEL
    with pytest.raises(ConfigError, match="unknown parameter"):
        ActuatorModel.from_mapping({**values, "Rx": 1.0})
    with pytest.raises(ConfigError, match="converter_r_min_ohm"):
        ActuatorModel.from_mapping({**values, "converter_r_min_ohm": 30.0})
    with pytest.raises(ConfigError, match="Rh"):
        ActuatorModel.from_mapping({**values, "Rh": -1.0})


def test_shipped_model_file_is_derived_from_the_datasheet() -> None:
    from firmware_sim.actuator.datasheet import default_datasheet_path

    model, _ = load_toml(default_model_path())
    sheet, _ = load_toml(default_datasheet_path())
    assert set(model) <= set(sheet)
    for key, entry in model.items():
        assert entry["value"] == sheet[key]["value"], key
        assert entry["unit"] == sheet[key]["unit"], key
        assert entry["source"] == "derived", key


def test_controller_and_firmware_share_the_dbc_mode_enum() -> None:
    from protocols.value_tables import Mode as DbcMode
    from protocols.value_tables import Mode as FirmwareMode

    assert Mode is DbcMode and FirmwareMode is DbcMode


def test_controller_does_not_import_firmware_sim() -> None:
    import ast

    import controller.damping

    tree = ast.parse(open(controller.damping.__file__, encoding="utf-8").read())
    imported = [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    imported += [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    assert not [m for m in imported if m.startswith("firmware_sim")]


@settings(max_examples=300, deadline=None)
@given(target=st.floats(0.0, 80_000.0), mode=st.sampled_from(list(Mode)),
       velocity=st.one_of(st.none(), st.floats(-2.0, 2.0)))
def test_a_float_and_an_array_of_one_map_alike(target: float, mode: Mode, velocity: float | None) -> None:
    one = MODEL.duty_for_damping(target, mode, velocity)
    many = MODEL.duty_for_damping(np.array([target]), mode, velocity)
    assert isinstance(one.duty, float) and isinstance(one.clamped, int)
    assert (one.duty, one.clamped, one.damping_n_s_per_m) == (many.duty[0], many.clamped[0],
                                                                many.damping_n_s_per_m[0])


def _circuit_damping(mode: Mode, duty: float, velocity: float) -> float:
    """Force over velocity of the firmware's circuit (the truth) at one constant speed."""
    from firmware_sim.actuator.circuit import Actuator
    from firmware_sim.actuator.datasheet import load_datasheet

    act = Actuator(load_datasheet(), mode=mode, duty=duty, soc=0.5)
    return act.step(velocity, 1e-4).force_n / velocity


@settings(max_examples=200, deadline=None)
@given(frac=st.floats(0.0, 1.0), mode=controlled, speed=st.floats(0.02, 2.0), sign=st.sampled_from([-1.0, 1.0]))
def test_with_the_velocity_the_circuit_delivers_the_target_where_it_can(frac: float, mode: Mode, speed: float,
                                                                        sign: float) -> None:
    # The diode drops take v_d / |v| off the electromagnetic damping; given the velocity
    # the mapping asks for more conductance, so the circuit's force over velocity is the
    # target wherever the mode's range reaches it, and the reachable end otherwise; the
    # damping the model expects is what the circuit gives in both cases.
    v = sign * speed
    reach = MODEL.damping_range(mode, v)
    nominal = MODEL.damping_range(mode)
    target = nominal.min_n_s_per_m + frac * (nominal.max_n_s_per_m - nominal.min_n_s_per_m)
    result = MODEL.duty_for_damping(target, mode, v)
    truth = _circuit_damping(mode, result.duty, v)
    assert truth == pytest.approx(result.damping_n_s_per_m, rel=1e-9)
    if reach.min_n_s_per_m <= target <= reach.max_n_s_per_m:
        assert Clamp(result.clamped) is Clamp.NONE
        assert truth == pytest.approx(target, rel=1e-9)
    else:
        assert Clamp(result.clamped) is (Clamp.HIGH if target > reach.max_n_s_per_m else Clamp.LOW)


@pytest.mark.parametrize("mode", [Mode.ENERGY, Mode.REGEN])
@pytest.mark.parametrize("speed", [0.5, 1.0, 2.0, 3.0])
def test_at_speed_the_mapping_keeps_the_current_within_its_share_of_the_limit(mode: Mode, speed: float) -> None:
    # The firmware's ECU trips to PASSIVE above max_current_a: asked for the most damping,
    # the mapping gives the duty whose current (the circuit's, the truth) stays within
    # CURRENT_SHARE of it, and flags the target HIGH where that is below the mode's range.
    from controller.damping import CURRENT_SHARE
    from firmware_sim.actuator.circuit import Actuator
    from firmware_sim.actuator.datasheet import load_datasheet

    result = MODEL.duty_for_damping(1e6, mode, speed)
    act = Actuator(load_datasheet(), mode=mode, duty=float(result.duty), soc=0.5)
    current = abs(act.step(speed, 1e-4).current_a)
    assert current <= CURRENT_SHARE * MODEL.max_current_a * (1 + 1e-9)
    full = Actuator(load_datasheet(), mode=mode, duty=1.0, soc=0.5).step(speed, 1e-4).current_a
    if abs(full) > CURRENT_SHARE * MODEL.max_current_a:  # the cap binds: the current is at it
        assert current == pytest.approx(CURRENT_SHARE * MODEL.max_current_a, rel=1e-6)
        assert result.damping_n_s_per_m == pytest.approx(MODEL.damping_range(mode, speed).max_n_s_per_m)
    assert Clamp(result.clamped) is Clamp.HIGH


def test_without_compensation_the_circuit_falls_short_by_the_diode_share() -> None:
    # The measurement: eq. 31 alone leaves the delivered damping 4-18 % low at low
    # speed (v_d / |v| of the electromagnetic part).
    vd = 2 * MODEL.diode_drop_v / (MODEL.ke * MODEL.i_g * MODEL.k_theta)
    assert MODEL.dead_velocity_m_s == pytest.approx(vd, rel=1e-15)
    for v in (0.05, 0.2):
        duty = MODEL.duty_for_damping(20e3).duty
        em = 20e3 - MODEL.c0
        assert _circuit_damping(Mode.ENERGY, duty, v) == pytest.approx(MODEL.c0 + em * (1 - vd / v), rel=1e-9)
        assert MODEL.damping_n_s_per_m(duty, Mode.ENERGY, v) == pytest.approx(MODEL.c0 + em * (1 - vd / v))


def test_below_the_dead_velocity_only_friction_is_left_and_the_duty_stays_nominal() -> None:
    v = 0.5 * MODEL.dead_velocity_m_s
    result = MODEL.duty_for_damping(20e3, Mode.ENERGY, v)
    assert result.duty == MODEL.duty_for_damping(20e3).duty
    assert result.damping_n_s_per_m == MODEL.c0 and Clamp(result.clamped) is Clamp.HIGH
    assert _circuit_damping(Mode.ENERGY, result.duty, v) == pytest.approx(MODEL.c0, rel=1e-12)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_bad_velocity_raises_naming_it(bad: float) -> None:
    with pytest.raises(DampingDomainError, match="velocity"):
        MODEL.duty_for_damping(1e4, Mode.ENERGY, bad)


def test_largest_force_is_where_the_circuit_reports_over_current() -> None:
    from firmware_sim.actuator.circuit import Actuator
    from firmware_sim.actuator.datasheet import load_datasheet

    assert MODEL.max_force_n == pytest.approx(MODEL.kt * MODEL.i_g * MODEL.k_theta * MODEL.max_current_a)
    act = Actuator(load_datasheet(), mode=Mode.ENERGY, duty=1.0)
    # The speed at which duty 1 drives the peak current, and 1 % either side of it.
    v_peak = (MODEL.max_current_a * (MODEL.Rm + MODEL.Rh) + 2 * MODEL.diode_drop_v) / (MODEL.ke * MODEL.motion_ratio)
    below, above = act.step(0.99 * v_peak, 1e-4), act.step(1.01 * v_peak, 1e-4)
    assert not below.over_current and above.over_current
    assert below.em_force_n < MODEL.max_force_n < above.em_force_n
