"""The absorber's truth (firmware_sim/actuator): datasheet, circuit, modes, identification.

The truth is checked against the controller's model (controller/damping.py): equal with
ideal diodes, short by the dead zone's describing function with real ones.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from controller.damping import load_actuator_model
from firmware_sim.actuator.circuit import Actuator, ActuatorInputError
from firmware_sim.actuator.datasheet import default_datasheet_path, load_datasheet
from firmware_sim.actuator.identify import dead_zone_fundamental_ratio, diode_threshold_mps, identify_damping
from firmware_sim.actuator.modes import BLOCKING_INTERLOCKS, SWITCHES, Interlock, Refusal, apply_request
from protocols.errors import ConfigError
from protocols.value_tables import ALLOWED_EDGES, Mode
from runtime.config import SOURCES

SHEET = load_datasheet()
IDEAL = SHEET.replace(diode_drop_v=0.0)
MODEL = load_actuator_model()
DT_S = 1e-4


def random_velocity(seed: int, n: int = 10_000, rms_mps: float = 0.2) -> np.ndarray:
    """Band-limited random relative velocity (a few Hz to ~30 Hz), reproducible."""
    rng = np.random.default_rng(seed)
    white = rng.standard_normal(n + 400)
    smooth = np.convolve(white, np.hanning(41), mode="valid")[:n]
    return rms_mps * smooth / np.std(smooth)


# -- datasheet ---------------------------------------------------------------------------

def test_datasheet_gives_the_papers_inertial_mass_and_provenance() -> None:
    assert SHEET.mr_kg == pytest.approx(526.0, rel=1e-12)
    assert SHEET.motion_ratio == SHEET.i_g * SHEET.k_theta
    assert SHEET.provenance["J"].source == "derived"
    assert {q.source for q in SHEET.provenance.values()} <= set(SOURCES)
    assert all(q.note for q in SHEET.provenance.values())


def test_datasheet_errors_name_the_file_key_and_line(tmp_path) -> None:
    text = default_datasheet_path().read_text(encoding="utf-8")
    bad = tmp_path / "sheet.toml"
    bad.write_text(text.replace("value = 0.65", "value = -0.65"), encoding="utf-8")
    with pytest.raises(ConfigError, match=r"sheet\.toml:\d+: Rh: .*allowed") as info:
        load_datasheet(bad)
    assert info.value.key == "Rh"
    bad.write_text(text.replace("value = 20.0", "value = 0.5"), encoding="utf-8")
    with pytest.raises(ConfigError, match="converter_r_min_ohm .* must be below") as info:
        load_datasheet(bad)
    assert info.value.file == str(bad)


def test_datasheet_replace_validates() -> None:
    assert IDEAL.diode_drop_v == 0.0 and IDEAL.provenance["diode_drop_v"].source == "assumed"
    with pytest.raises(ConfigError, match="unknown parameter"):
        SHEET.replace(diode_drop=0.0)
    with pytest.raises(ConfigError, match="pwm_freq_hz"):
        SHEET.replace(pwm_freq_hz=math.nan)


# -- truth versus the controller's model -------------------------------------------------

DUTY_GRID = (0.0, 0.1, 0.3, 0.5, 0.7, 1.0)
EXCITATIONS = list(itertools.product((1.0, 5.0), (0.05, 0.3)))  # (freq_hz, amplitude_mps)


@pytest.mark.parametrize("freq_hz, amplitude_mps", EXCITATIONS)
@pytest.mark.parametrize("mode", [Mode.ENERGY, Mode.REGEN])
def test_identified_damping_equals_the_model_with_ideal_diodes(mode: Mode, freq_hz: float,
                                                               amplitude_mps: float) -> None:
    for duty in DUTY_GRID:
        measured = identify_damping(Actuator(IDEAL), duty, amplitude_mps, freq_hz, mode)
        assert measured == pytest.approx(float(MODEL.damping_n_s_per_m(duty, mode)), rel=0.01)


@pytest.mark.parametrize("freq_hz, amplitude_mps", EXCITATIONS)
def test_real_diodes_cost_the_dead_zone_fundamental(freq_hz: float, amplitude_mps: float) -> None:
    d = diode_threshold_mps(SHEET) / amplitude_mps
    ratio = dead_zone_fundamental_ratio(diode_threshold_mps(SHEET), amplitude_mps)
    for duty in DUTY_GRID:
        model = float(MODEL.damping_n_s_per_m(duty))
        measured = identify_damping(Actuator(SHEET), duty, amplitude_mps, freq_hz, Mode.ENERGY)
        assert measured == pytest.approx(MODEL.c0 + (model - MODEL.c0) * ratio, rel=1e-6)
        # The model overstates the truth by at most (4/pi) * 2 Vd / (ke i_g k_theta V).
        assert 0.0 <= (model - measured) / model <= 4.0 / math.pi * d + 1e-9


def test_diode_shortfall_figures_for_the_shipped_datasheet() -> None:
    # 2 Vd = 1.6 V against ke i_g k_theta = 180 V*s/m: the diodes block below 8.9 mm/s.
    assert diode_threshold_mps(SHEET) == pytest.approx(0.008889, rel=1e-3)
    shortfall = {v: 1.0 - dead_zone_fundamental_ratio(diode_threshold_mps(SHEET), v) for v in (0.05, 0.1, 0.3)}
    assert shortfall[0.05] == pytest.approx(0.2254, abs=5e-4)
    assert shortfall[0.1] == pytest.approx(0.1131, abs=5e-4)
    assert shortfall[0.3] == pytest.approx(0.0377, abs=5e-4)
    assert dead_zone_fundamental_ratio(0.0, 0.1) == 1.0
    assert dead_zone_fundamental_ratio(0.2, 0.1) == 0.0


def test_passive_damping_equals_c_of_rb() -> None:
    c_rb = MODEL.damping_range(Mode.PASSIVE).max_n_s_per_m
    assert identify_damping(Actuator(IDEAL), 0.7, 0.2, 1.0, Mode.PASSIVE) == pytest.approx(c_rb, rel=1e-9)
    assert c_rb == pytest.approx(12_150.0)
    ratio = dead_zone_fundamental_ratio(diode_threshold_mps(SHEET), 0.2)
    real = identify_damping(Actuator(SHEET), 0.0, 0.2, 1.0, Mode.PASSIVE)
    assert real == pytest.approx(MODEL.c0 + (c_rb - MODEL.c0) * ratio, rel=1e-6)


def test_open_circuit_leaves_friction_only() -> None:
    out = Actuator(SHEET, mode=Mode.OPEN).run(random_velocity(3, 2000), DT_S)
    np.testing.assert_array_equal(out.current_a, 0.0)
    np.testing.assert_allclose(out.force_n, SHEET.c0 * random_velocity(3, 2000))


def test_switching_model_identifies_the_same_damping() -> None:
    sheet = IDEAL.replace(pwm_freq_hz=5000.0)
    measured = identify_damping(Actuator(sheet, switching=True), 0.5, 0.1, 5.0, Mode.ENERGY)
    # Only the L/R lag (tau = L/(Rm + Rh/du) = 1.5 ms at 5 Hz) separates it from the model.
    assert measured == pytest.approx(float(MODEL.damping_n_s_per_m(0.5)), rel=0.01)


def test_identification_leaves_the_given_actuator_alone() -> None:
    actuator = Actuator(SHEET)
    identify_damping(actuator, 0.5, 0.1, 1.0, Mode.REGEN)
    assert actuator.mode is Mode.PASSIVE and actuator.ledger.mechanical_in_j == 0.0


@pytest.mark.parametrize("kwargs", [dict(velocity_amplitude_mps=0.0), dict(freq_hz=-1.0),
                                    dict(freq_hz=500.0), dict(duty=1.5)])
def test_identification_rejects_bad_excitation(kwargs: dict) -> None:
    args = dict(duty=0.5, velocity_amplitude_mps=0.1, freq_hz=1.0) | kwargs
    with pytest.raises(ActuatorInputError):
        identify_damping(Actuator(SHEET), **args)  # type: ignore[arg-type]


# -- energy ledger ---------------------------------------------------------------------

@pytest.mark.parametrize("mode, duty", [(Mode.ENERGY, 0.6), (Mode.PASSIVE, 0.0), (Mode.REGEN, 0.4),
                                        (Mode.OPEN, 0.0)])
@pytest.mark.parametrize("switching", [False, True])
def test_energy_ledger_balances_for_a_random_velocity(mode: Mode, duty: float, switching: bool) -> None:
    n = 400 if switching else 10_000
    v = random_velocity(int(mode) + 10, n)
    actuator = Actuator(SHEET, mode=mode, duty=duty, switching=switching)
    out = actuator.run(v, DT_S)
    led = actuator.ledger
    mechanical_j = float(np.sum(out.force_n * v)) * DT_S  # from the forces, not the ledger
    assert led.mechanical_in_j == pytest.approx(mechanical_j, rel=1e-9)
    assert abs(mechanical_j - led.heat_j - led.stored_j - led.field_j) <= 0.005 * mechanical_j
    loads = {Mode.ENERGY: led.rh_j, Mode.PASSIVE: led.rb_j, Mode.REGEN: led.stored_j + led.converter_loss_j}
    for load_mode, joules in loads.items():
        assert (joules > 0.0) == (load_mode is mode)  # only this mode's load took power
    if mode is Mode.REGEN:
        assert led.stored_j == pytest.approx(SHEET.converter_efficiency * (led.stored_j + led.converter_loss_j))
    if mode is Mode.OPEN and not switching:  # switching: the DC-link capacitor still charges
        assert led.heat_j == pytest.approx(led.friction_j)


def test_step_and_run_agree() -> None:
    v = random_velocity(5, 500)
    one, many = Actuator(SHEET, mode=Mode.REGEN, duty=0.3), Actuator(SHEET, mode=Mode.REGEN, duty=0.3)
    stepped = [one.step(float(x), DT_S) for x in v]
    ran = many.run(v, DT_S)
    np.testing.assert_allclose([s.force_n for s in stepped], ran.force_n, rtol=1e-12)
    np.testing.assert_allclose([s.soc for s in stepped], ran.soc, rtol=1e-12)
    assert one.ledger.stored_j == pytest.approx(many.ledger.stored_j, rel=1e-12)


# -- storage ---------------------------------------------------------------------------

@pytest.mark.parametrize("how", ["run", "step", "switching"])
def test_regen_charges_the_storage_and_stops_at_its_limit(how: str) -> None:
    sheet = IDEAL.replace(storage_capacity_j=20.0, pwm_freq_hz=2000.0)
    actuator = Actuator(sheet, mode=Mode.REGEN, duty=1.0, soc=0.0, switching=how == "switching")
    v = np.full(1000, 0.3)  # ~2.5 kW into the storage: full after ~8 ms
    if how == "step":
        steps = [actuator.step(0.3, DT_S) for _ in v]
        soc, force = np.array([s.soc for s in steps]), np.array([s.force_n for s in steps])
        mode, volts = np.array([s.mode for s in steps]), np.array([s.storage_voltage_v for s in steps])
    else:
        out = actuator.run(v, DT_S)
        soc, force, mode, volts = out.soc, out.force_n, out.mode, out.storage_voltage_v
    assert np.all(np.diff(soc) >= 0.0) and soc[0] > 0.0
    assert soc[-1] == 1.0 and actuator.ledger.stored_j == pytest.approx(20.0, rel=1e-12)
    assert volts.max() == pytest.approx(sheet.storage_v_max_v)
    # Full: the firmware left REGEN for PASSIVE by itself, so the damping is c(Rb).
    assert actuator.mode is Mode.PASSIVE and actuator.last_fallback is Refusal.STORAGE_FULL
    assert mode[0] == Mode.REGEN and mode[-1] == Mode.PASSIVE
    c_rb = MODEL.damping_range(Mode.PASSIVE).max_n_s_per_m
    assert force[-1] == pytest.approx(c_rb * 0.3, rel=1e-3)
    assert actuator.command(Mode.REGEN, 1.0) is Refusal.STORAGE_FULL
    assert actuator.mode is Mode.PASSIVE
    assert abs(actuator.ledger.balance_error_j) <= 1e-6 * actuator.ledger.mechanical_in_j


# -- switching-resolved PWM ------------------------------------------------------------

def _ripple_a(pwm_freq_hz: float) -> tuple[float, float]:
    """Peak-to-peak and mean current at constant velocity and duty 0.5, after settling."""
    sheet = SHEET.replace(pwm_freq_hz=pwm_freq_hz)
    period = 1.0 / pwm_freq_hz
    dt = period / 50
    actuator = Actuator(sheet, mode=Mode.ENERGY, duty=0.5, switching=True)
    i = actuator.run(np.full(round(0.06 / dt), 0.2), dt).current_a[-250:]  # last 5 periods
    return float(np.ptp(i)), float(np.mean(i))


def test_current_ripple_falls_with_the_square_of_the_pwm_frequency() -> None:
    ripple = {f: _ripple_a(f) for f in (1000.0, 2000.0, 4000.0)}
    averaged = float(Actuator(SHEET, mode=Mode.ENERGY, duty=0.5).step(0.2, DT_S).current_a)
    for f in (1000.0, 2000.0):
        assert 3.0 <= ripple[f][0] / ripple[2 * f][0] <= 5.0  # L-C filter: ~1/f^2
    assert ripple[1000.0][0] > 0.02 * averaged  # visible at 1 kHz
    # The mean tends to the cycle-averaged model, also as ~1/f^2 (1.2 % low at 1 kHz).
    error = {f: averaged - mean for f, (_, mean) in ripple.items()}
    assert 0.0 < error[4000.0] < error[2000.0] / 3.0 < error[1000.0] / 9.0
    assert error[1000.0] < 0.015 * averaged


# -- commands and modes ----------------------------------------------------------------

def test_actuator_boots_passive_and_clamps_the_duty() -> None:
    actuator = Actuator(SHEET)
    assert actuator.mode is Mode.PASSIVE
    assert actuator.command(Mode.ENERGY, 1.7) is None and actuator.duty == 1.0
    assert actuator.command(Mode.ENERGY, -3.0) is None and actuator.duty == 0.0
    actuator.command(Mode.ENERGY, 0.4)
    assert actuator.command(Mode.ENERGY, math.nan) is Refusal.BAD_DUTY and actuator.duty == 0.4
    assert actuator.command(Mode.OPEN, 0.4) is Refusal.EDGE_NOT_ALLOWED and actuator.mode is Mode.ENERGY
    assert actuator.command(Mode.ENERGY, 0.4, Interlock.COMMAND_INVALID) is Refusal.FAULT_ACTIVE
    assert actuator.mode is Mode.PASSIVE


def test_over_current_is_reported() -> None:
    out = Actuator(SHEET, mode=Mode.ENERGY, duty=1.0).run(np.array([0.5, -3.0]), DT_S)
    np.testing.assert_array_equal(out.over_current, [False, True])


@pytest.mark.parametrize("v, dt", [(math.nan, DT_S), (math.inf, DT_S), (0.1, 0.0), (0.1, -1e-4)])
def test_bad_step_inputs_raise(v: float, dt: float) -> None:
    with pytest.raises(ActuatorInputError):
        Actuator(SHEET).step(v, dt)


ALL_FAULTS = [Interlock(bits) for bits in range(2 ** len(list(Interlock)))]


@pytest.mark.parametrize("faults", ALL_FAULTS)
def test_transition_table_properties(faults: Interlock) -> None:
    for current, requested in itertools.product(Mode, [*Mode, 9]):
        new, refused = apply_request(current, requested, faults)
        assert (refused is None) == (new == requested)
        assert new in (current, requested, Mode.PASSIVE)
        if faults and new is Mode.REGEN:
            pytest.fail(f"REGEN with faults {faults!r}")
        if faults & BLOCKING_INTERLOCKS:
            assert new is Mode.PASSIVE
        if requested == Mode.PASSIVE:
            assert (new, refused) == (Mode.PASSIVE, None)
        if not faults and requested in list(Mode):
            allowed = requested == current or (current, requested) in ALLOWED_EDGES
            assert (new == requested) == allowed


def test_named_transitions() -> None:
    assert apply_request(Mode.ENERGY, Mode.OPEN) == (Mode.ENERGY, Refusal.EDGE_NOT_ALLOWED)
    assert apply_request(Mode.OPEN, Mode.REGEN) == (Mode.OPEN, Refusal.EDGE_NOT_ALLOWED)
    assert apply_request(Mode.PASSIVE, Mode.OPEN) == (Mode.OPEN, None)
    assert apply_request(Mode.ENERGY, Mode.REGEN) == (Mode.REGEN, None)
    assert apply_request(Mode.PASSIVE, Mode.REGEN, Interlock.STORAGE_FULL) == (Mode.PASSIVE, Refusal.STORAGE_FULL)
    assert apply_request(Mode.REGEN, Mode.REGEN, Interlock.STORAGE_FULL) == (Mode.PASSIVE, Refusal.STORAGE_FULL)
    assert apply_request(Mode.REGEN, Mode.ENERGY, Interlock.STORAGE_FULL) == (Mode.ENERGY, None)
    assert apply_request(Mode.ENERGY, Mode.ENERGY, Interlock.OVER_CURRENT) == (Mode.PASSIVE, Refusal.FAULT_ACTIVE)
    assert apply_request(Mode.ENERGY, 7) == (Mode.ENERGY, Refusal.UNKNOWN_MODE)


def test_mode_numbers_and_switch_table() -> None:
    assert [(m.name, int(m)) for m in Mode] == [("PASSIVE", 0), ("ENERGY", 1), ("REGEN", 2), ("OPEN", 3)]
    on = {m: [name for name, closed in vars(s).items() if closed] for m, s in SWITCHES.items()}
    assert on == {Mode.PASSIVE: ["db"], Mode.ENERGY: ["dh_pwm"], Mode.REGEN: ["de"], Mode.OPEN: []}
