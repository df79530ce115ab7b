"""The procedures' analyses of synthesized recordings against closed-form and theory oracles."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from bench import results, signals
from bench.procedures import PROCEDURE_NAMES
from bench.procedures.base import prepare_drive
from bench.procedures.duty_sweep import duty_sweep
from bench.procedures.force_displacement import force_loop
from bench.procedures.frequency_point import frequency_point
from bench.procedures.random_road import key_frequencies
from bench.procedures.sbds_characterisation import identify_buffer
from bench.testdata import TestData
from firmware_sim.actuator.datasheet import load_datasheet
from firmware_sim.actuator.identify import dead_zone_fundamental_ratio, diode_threshold_mps
from firmware_sim.physics import frequency as fr
from firmware_sim.physics.buffer import load_buffer
from firmware_sim.physics.parameters import load_parameters
from firmware_sim.physics.roads import RoadSpec, generate_road
from firmware_sim.physics.timedomain import Plant, simulate
from protocols.errors import ConfigError, RecordError
from runtime.plant_params import GRAVITY_MPS2
from tests.synthetic import synthesize_test_data


@pytest.fixture(scope="module")
def params():
    return load_parameters()


@pytest.fixture(scope="module")
def e40(params):
    """The paper's bench road E 40 km/h, 20 s, seed 0 (the campaigns' default), both configurations."""
    return {c: synthesize_test_data("random_road", c, road="E", speed_kmh=40.0, duration_s=20.0, seed=0,
                                       params=params) for c in ("sbds", "original")}


# -- SBDS characterisation ------------------------------------------------------------------------


@pytest.mark.parametrize("noise", [False, True])
def test_characterisation_recovers_the_shipped_buffer(noise, params):
    b = load_buffer()
    td = synthesize_test_data("sbds_characterisation", "sbds", noise=noise, noise_seed=4, params=params)
    ident = identify_buffer(td, b, params)
    print(f"noise={noise}: k={ident.k_n_per_m:.1f} N/m ({ident.k_error_pct:+.3f} %), "
          f"c={ident.c_ns_per_m:.2f} N*s/m ({ident.c_error_pct:+.3f} %)")
    assert ident.k_n_per_m == pytest.approx(b.kb, rel=0.02)
    assert ident.c_ns_per_m == pytest.approx(b.cb, rel=0.02)
    # Without noise only the plate mass biases k (-mb w^2) and the filter/derivative c.
    if not noise:
        assert ident.k_n_per_m == pytest.approx(b.kb - b.mb * (2 * math.pi) ** 2, rel=1e-5)
        assert ident.c_ns_per_m == pytest.approx(b.cb, rel=1e-4)
    else:
        assert ident.residual_rms_n > 0.5  # the 5 N load-cell noise is filtered, not absent
        # Ten times the noise (50 N, 0.2 mm RMS at 10 kHz) still identifies within 2 %.
        rng = np.random.default_rng(9)
        loud = TestData(td.name, td.protocol, td.configuration, td.meta, td.rate_hz, {
            "buffer_disp": td.channels["buffer_disp"] + rng.normal(0, 2e-4, td.n_samples),
            "buffer_force": td.channels["buffer_force"] + rng.normal(0, 50.0, td.n_samples)})
        worse = identify_buffer(loud, b, params)
        assert worse.k_n_per_m == pytest.approx(b.kb, rel=0.02) and worse.c_ns_per_m == pytest.approx(b.cb, rel=0.02)
    assert ident.k_suspension_n_per_m == pytest.approx(b.hb * ident.k_n_per_m)
    assert ident.c_suspension_ns_per_m == pytest.approx(b.hb * ident.c_ns_per_m)
    assert ident.model_kh_n_per_m == params.kh


def test_characterisation_survives_a_daq_gap(params):
    td = synthesize_test_data("sbds_characterisation", "sbds", params=params)
    for ch in ("buffer_disp", "buffer_force"):
        td.channels[ch][30_000:30_050] = np.nan
    td.gaps.append((3.0, 3.005))
    before = td.channels["buffer_disp"].copy()
    ident = identify_buffer(td, params=params)
    assert ident.k_error_pct == pytest.approx(0.0, abs=0.1) and ident.c_error_pct == pytest.approx(0.0, abs=0.5)
    assert np.array_equal(np.isnan(td.channels["buffer_disp"]), np.isnan(before))  # the recording is untouched


# -- random roads ---------------------------------------------------------------------------------


def test_key_frequencies_of_e40_within_5_percent_of_theory(e40, params):
    for conf, td in e40.items():
        kf = key_frequencies(td, params)
        theory = fr.main_frequencies(params, conf)
        assert kf.theory_hz == pytest.approx(tuple(theory))
        print(f"E40 {conf}: test {kf.test_hz[0]:.3f} / {kf.test_hz[1]:.3f} Hz, theory {theory[0]:.3f} / "
              f"{theory[1]:.3f} Hz, error {kf.error_pct[0]:+.2f} / {kf.error_pct[1]:+.2f} %, bare PSD "
              f"{kf.psd_paired_hz}, resolution {kf.resolution_hz} Hz, band {kf.band_hz}")
        assert kf.resolution_hz == pytest.approx(0.2)
        for err in kf.error_pct:
            assert err is not None and abs(err) <= 5.0
        assert kf.band_hz[1] == pytest.approx(2.83 * 40 / 3.6, rel=0.03)  # ISO band top at 40 km/h


def test_f20_does_not_excite_the_sbds_wheel_hop(params):
    td = synthesize_test_data("random_road", "sbds", road="F", speed_kmh=20.0, duration_s=8.0, params=params)
    kf = key_frequencies(td, params)
    assert kf.band_hz[1] == pytest.approx(2.83 * 20 / 3.6, rel=0.03)
    assert kf.test_hz[1] is None and kf.error_pct[1] is None  # 21.3 Hz lies above the 15.7 Hz band


def test_rms_equals_simulate_without_settling(params):
    td = synthesize_test_data("random_road", "sbds", road="E", speed_kmh=40.0, duration_s=2.0, seed=5,
                                 settle_s=0.5, params=params)
    # The rig plays the prepared drive (high-passed, faded), and so does the synthesis.
    road = generate_road(RoadSpec(road_class="E", speed_kmh=40.0, duration_s=2.0, seed=5)).zr_m
    res = simulate(Plant.from_parameters(params, "sbds"), prepare_drive(road, 1e4))
    got = signals.rms(td, settle_s=0.0)
    want = res.rms(signals.OUTPUTS)
    for k in signals.OUTPUTS:
        assert got[k] == pytest.approx(want[k], rel=1e-9, abs=1e-12)
    # The settling time is left out.
    assert signals.rms(td)["sprung_acc"] == pytest.approx(res.rms(("sprung_acc",), skip_s=0.5)["sprung_acc"], rel=1e-9)


def test_spectra_resolution_and_gaps(e40):
    td = e40["original"]
    sp = signals.spectra(td)
    assert sp.resolution_hz == pytest.approx(0.2) and sp.nperseg == 50_000
    assert sp.segments == 1 + (td.n_samples - int(round(td.settle_s() * 1e4)) - 50_000) // 25_000
    # Parseval: the one-sided PSD integrates to the variance (of the Hann-weighted segments,
    # which weigh the record unevenly: hence 10 %, still far from a factor-2 scaling slip).
    x = td.channel("sprung_acc")[int(round(td.settle_s() * 1e4)):]
    assert np.trapezoid(sp.psd["sprung_acc"], sp.freq_hz) == pytest.approx(np.var(x), rel=0.1)
    gapped = TestData(td.name, td.protocol, td.configuration, dict(td.meta), td.rate_hz,
                         {k: v.copy() for k, v in td.channels.items()}, gaps=[(10.0, 10.1)])
    for v in gapped.channels.values():
        v[100_000:101_000] = np.nan
    sp_gap = signals.spectra(gapped)
    assert sp_gap.segments < sp.segments and np.all(np.isfinite(sp_gap.psd["sprung_acc"]))
    assert math.isfinite(signals.rms(gapped)["sprung_acc"])


def test_exciter_force_and_rocker_angle_follow_the_definitions(params):
    td = synthesize_test_data("frequency_point", "original", frequency_hz=10.0, settle_s=0.5, params=params)
    weight = (params.ms + params.mu) * GRAVITY_MPS2
    # Compression of the wheel pad is positive: the load cell reads minus the dynamic load.
    np.testing.assert_allclose(td.channel("exciter_force"), -td.channel("dynamic_load") * weight, rtol=1e-9,
                               atol=1e-6)
    derived = signals.inertial_acc_from_rocker(td)[5000:-5000]
    truth = td.channel("inertial_acc")[5000:-5000]
    assert np.sqrt(np.mean((derived - truth) ** 2)) < 0.01 * np.sqrt(np.mean(truth ** 2))


# -- force-displacement loops ---------------------------------------------------------------------


def test_loop_area_is_the_energy_dissipated_per_cycle(params):
    td = synthesize_test_data("force_displacement", "original", params=params)
    loop = force_loop(td)
    w = 2 * math.pi * loop.frequency_hz
    # Absorber between the fixed frame and the wheel: travel is its stroke, the inerter
    # stores and returns energy, so the area is pi cs w X^2.
    assert loop.energy_per_cycle_j == pytest.approx(math.pi * params.cs * w * loop.travel_amplitude_m ** 2,
                                                    rel=1e-3)
    assert loop.equivalent_damping_n_s_per_m == pytest.approx(params.cs, rel=1e-3)
    assert loop.cycles == 3 and len(loop.travel_m) == 30_000
    assert loop.travel_amplitude_m == pytest.approx(0.08, rel=0.02)  # 80 mm at the wheel through ku
    sb = force_loop(synthesize_test_data("force_displacement", "sbds", params=params))
    # In series with the SBDS the pair dissipates in cs and ch; it is not the cs loop any more.
    assert sb.energy_per_cycle_j > 0 and abs(sb.equivalent_damping_n_s_per_m / params.cs - 1) > 0.05


# -- duty sweep -----------------------------------------------------------------------------------


def test_duty_sweep_measured_against_model(params):
    td = synthesize_test_data("duty_sweep", "sbds", points=5, frequency_hz=2.0, velocity_amplitude_mps=0.2,
                                 params=params)
    res = duty_sweep(td)
    np.testing.assert_allclose(res.duty, [0.0, 0.25, 0.5, 0.75, 1.0])
    ds = load_datasheet()
    # Oracle: the circuit truth is the model's damping through the diodes' dead zone
    # (describing function), plus the friction c0 that the model has too.
    ratio = dead_zone_fundamental_ratio(diode_threshold_mps(ds), 0.2)
    expected = ds.c0 + (res.model_n_s_per_m - ds.c0) * ratio
    np.testing.assert_allclose(res.measured_n_s_per_m, expected, rtol=2e-3)
    np.testing.assert_allclose(res.velocity_amplitude_mps, 0.2, rtol=1e-3)
    print("duty sweep error vs model [%]:", np.round(res.error_pct, 2))
    assert res.error_pct[0] == pytest.approx(0.0, abs=1e-6) and np.all(res.error_pct[1:] < -5.0)


# -- frequency points -----------------------------------------------------------------------------


@pytest.mark.parametrize("conf", ["sbds", "original"])
def test_frequency_point_amplitudes_match_theory(conf, params):
    td = synthesize_test_data("frequency_point", conf, frequency_hz=5.0, params=params)
    fp = frequency_point(td, params)
    assert fp.exciter_velocity_amplitude_mps == pytest.approx(0.1, rel=1e-6)
    assert fp.stroke_probability == 1.0  # 0.1 m/s at 5 Hz stays inside the stroke
    for out, err in fp.error_pct.items():
        assert abs(err) < 0.1, out
    assert fp.transmissibility == pytest.approx(fp.transmissibility_theory, rel=1e-3)


# -- recordings, results ---------------------------------------------------------------------------


def test_testdata_rejects_malformed_recordings():
    with pytest.raises(RecordError, match="differ in length"):
        TestData("x", "replay", "sbds", {}, 1e4, {"a": np.zeros(3), "b": np.zeros(4)})
    with pytest.raises(RecordError, match="protocol 'road'"):
        results.analyse(TestData("x", "road", "sbds", {}, 1e4, {}))
    td = TestData("x", "replay", "sbds", {"settle_s": 1.0}, 1e4, {"sprung_acc": np.zeros(5000)})
    with pytest.raises(RecordError, match="nothing to analyse"):
        signals.rms(td)
    with pytest.raises(RecordError, match="no channel 'exciter_disp'"):
        key_frequencies(td, settle_s=0.0)


def test_synthesize_validates_like_a_campaign():
    with pytest.raises(ConfigError, match="unknown protocol"):
        synthesize_test_data("nope", "sbds")
    with pytest.raises(ConfigError, match="road"):
        synthesize_test_data("random_road", "sbds", road="Q")
    with pytest.raises(ConfigError, match="not allowed for sbds_characterisation"):
        synthesize_test_data("sbds_characterisation", "original")


def test_results_json_schema(e40, params):
    tests = [*e40.values(), synthesize_test_data("sbds_characterisation", "sbds", params=params),
             synthesize_test_data("frequency_point", "sbds", frequency_hz=10.0, settle_s=0.5, params=params)]
    res = results.results_json(tests, params)
    json.dumps(res, allow_nan=False)
    road, _, char, point = res["tests"]
    required = {"name", "protocol", "configuration", "road", "speed_kmh", "rms", "key_frequencies_hz"}
    assert required <= set(road) and "identified" not in road and "frequency_hz" not in road
    assert set(road["rms"]) == {"sprung_acc", "dynamic_load", "deflection", "inertial_acc", "absorber_force"}
    assert set(road["key_frequencies_hz"]) == {"test", "theory"}
    assert len(road["key_frequencies_hz"]["test"]) == 2 == len(road["key_frequencies_hz"]["theory"])
    assert (road["road"], road["speed_kmh"]) == ("E", 40.0)
    assert set(char["identified"]) == {"k_n_per_m", "c_ns_per_m"} and "rms" not in char
    assert char["frequency_hz"] == 1.0 and "key_frequencies_hz" not in char
    assert point["frequency_hz"] == 10.0 and "rms" in point and "road" not in point
    assert set(res) == {"tests"}


def test_procedure_names_match_the_recording_model():
    assert set(PROCEDURE_NAMES) == {"sbds_characterisation", "force_displacement", "frequency_point",
                                    "random_road", "duty_sweep", "replay"}
