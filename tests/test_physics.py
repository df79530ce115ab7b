"""Physics core: network builder against hand-derived equations, limits, time domain."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim.physics import frequency as fr
from firmware_sim.physics.network import build_network
from firmware_sim.physics.parameters import load_parameters
from firmware_sim.physics.timedomain import Plant, simulate, steady_state_amplitude
from protocols.errors import ConfigError
from runtime.plant_params import GRAVITY_MPS2

P = load_parameters()
F = np.geomspace(0.1, 100, 400)


def hand_matrices(p, configuration):
    """M, C, K (free nodes) and road coupling written out by hand from PHYSICS.md."""
    if configuration in ("ideal", "original"):
        mr = 0.0 if configuration == "ideal" else p.mr
        m = np.array([[p.ms + mr, -mr], [-mr, p.mu + mr]])
        c = np.array([[p.cs, -p.cs], [-p.cs, p.cs + p.cu]])
        k = np.array([[p.ks, -p.ks], [-p.ks, p.ks + p.ku]])
        kr, cr = np.array([0, p.ku]), np.array([0, p.cu])
        return m, c, k, kr, cr
    # configuration 1: ks s-u, absorber (cs, mr) s-h, SBDS (kh, ch) h-u; nodes s, u, h
    m = np.array([[p.ms + p.mr, 0, -p.mr], [0, p.mu, 0], [-p.mr, 0, p.mh + p.mr]])
    c = np.array([[p.cs, 0, -p.cs], [0, p.ch + p.cu, -p.ch], [-p.cs, -p.ch, p.cs + p.ch]])
    k = np.array([[p.ks, -p.ks, 0], [-p.ks, p.ks + p.kh + p.ku, -p.kh], [0, -p.kh, p.kh]])
    kr, cr = np.array([0, p.ku, 0]), np.array([0, p.cu, 0])
    return m, c, k, kr, cr


@pytest.mark.parametrize("configuration", ["ideal", "original", "sbds"])
def test_network_matches_python_control_of_hand_equations(configuration):
    control = pytest.importorskip("control")
    m, c, k, kr, cr = hand_matrices(P, configuration)
    n = len(m)
    mi = np.linalg.inv(m)
    a = np.block([[np.zeros((n, n)), np.eye(n)], [-mi @ k, -mi @ c]])
    # Input: road velocity vr; the road displacement is its integral (an extra state).
    a = np.block([[a, np.concatenate([np.zeros(n), mi @ kr])[:, None]], [np.zeros((1, 2 * n + 1))]])
    b = np.concatenate([np.zeros(n), mi @ cr, [1.0]])[:, None]
    acc_s = np.concatenate([a[n]])  # sprung acceleration row
    cmat = np.vstack([acc_s, np.eye(2 * n + 1)[0] - np.eye(2 * n + 1)[1]])
    dmat = np.vstack([b[n], [0.0]])
    sys = control.ss(a, b, cmat, dmat)
    h = sys(2j * np.pi * F)  # shape (outputs, inputs, freqs)
    net = frequency_response = fr.frequency_response(build_network(P, configuration), F,
                                                     ["sprung_acc", "deflection"])
    np.testing.assert_allclose(net["sprung_acc"], h[0, 0], rtol=1e-9)
    np.testing.assert_allclose(frequency_response["deflection"], h[1, 0], rtol=1e-9)


def test_ideal_matches_closed_form_quarter_car():
    p = P
    w = 2 * np.pi * F
    jw = 1j * w
    # Cramer's rule on the 2-DOF quarter car (road displacement per unit road velocity 1/(jw)).
    z11 = -w**2 * p.ms + jw * p.cs + p.ks
    z12 = -(jw * p.cs + p.ks)
    z22 = -w**2 * p.mu + jw * (p.cs + p.cu) + p.ks + p.ku
    f2 = (p.ku + jw * p.cu) / jw
    det = z11 * z22 - z12 * z12
    zs = -z12 * f2 / det
    zu = z11 * f2 / det
    resp = fr.frequency_response(build_network(p, "ideal"), F)
    np.testing.assert_allclose(resp["sprung_acc"], -w**2 * zs, rtol=1e-9)
    np.testing.assert_allclose(resp["deflection"], zs - zu, rtol=1e-9)
    load = (p.ku * (zu - 1 / jw) + p.cu * (jw * zu - 1)) / ((p.ms + p.mu) * GRAVITY_MPS2)
    np.testing.assert_allclose(resp["dynamic_load"], load, rtol=1e-9)


@pytest.mark.parametrize("configuration", ["original", "sbds"])
@pytest.mark.parametrize("freq_hz", [1.0, 5.0, 20.0])
def test_frequency_response_agrees_with_time_domain_sine(configuration, freq_hz):
    amp_m = 2e-3 if freq_hz < 10 else 2e-4  # small enough that no end stop engages
    plant = Plant.from_parameters(P, configuration)
    duration = max(6.0, 60.0 / freq_hz)
    t = np.arange(0.0, duration, plant.dt_s)
    res = simulate(plant, amp_m * np.sin(2 * np.pi * freq_hz * t))
    assert res.stop_engagements == 0
    h = fr.frequency_response(build_network(P, configuration), np.array([freq_hz]))
    v_amp = 2 * np.pi * freq_hz * amp_m
    for out in ("sprung_acc", "dynamic_load", "deflection", "inertial_acc"):
        expected = abs(h[out][0]) * v_amp
        got = steady_state_amplitude(res, out, freq_hz)
        assert got == pytest.approx(expected, rel=0.01), out


def test_no_inertial_mass_equals_ideal():
    q = P.replace(mr=0.0)
    a = fr.frequency_response(build_network(q, "original"), F)
    b = fr.frequency_response(build_network(q, "ideal"), F)
    for k in ("sprung_acc", "dynamic_load", "deflection", "inertial_acc"):
        np.testing.assert_allclose(a[k], b[k], rtol=1e-12)


def test_stiff_sbds_approaches_original():
    orig = fr.frequency_response(build_network(P, "original"), F)
    errors = []
    for factor in (1e2, 1e4, 1e6):
        stiff = P.replace(kh=P.kh * factor, mh=1e-3)
        s = fr.frequency_response(build_network(stiff, "sbds"), F)
        errors.append(max(np.max(np.abs(s[k] - orig[k]) / np.abs(orig[k]))
                          for k in ("sprung_acc", "deflection", "inertial_acc")))
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 1e-3


def test_probability_limits():
    huge = fr.amplitude_response(P.replace(Mh=1.0), F, velocity_amplitude_mps=1e-6)
    assert np.all(huge.probability == 1.0)
    lin = fr.frequency_response(build_network(P, "sbds"), F)
    np.testing.assert_allclose(huge.amplitude["sbds"]["sprung_acc"], np.abs(lin["sprung_acc"]), rtol=1e-12)
    tiny = fr.amplitude_response(P.replace(Mh=1e-12), F, velocity_amplitude_mps=1.0)
    assert np.all(tiny.probability < 1e-6)
    np.testing.assert_allclose(tiny.amplitude["sbds"]["deflection"], tiny.amplitude["original"]["deflection"],
                               rtol=1e-5)


@settings(max_examples=60, deadline=None)
@given(st.floats(1e-4, 10.0), st.floats(1e-3, 1.0))
def test_probability_is_a_probability_and_monotone_in_stroke(stroke, v):
    h = np.abs(fr.frequency_response(build_network(P, "sbds"), F, ["sbds_deformation"])["sbds_deformation"])
    p1 = fr.stroke_probability(h, stroke, v)
    p2 = fr.stroke_probability(h, stroke * 2, v)
    assert np.all((0 <= p1) & (p1 <= 1))
    assert np.all(p2 >= p1)


def test_end_stops_limit_the_stroke():
    q = P.replace(Mh=0.015)
    plant = Plant.from_parameters(q, "sbds")
    t = np.arange(0, 3.0, plant.dt_s)
    res = simulate(plant, 0.05 * np.sin(2 * np.pi * 8.0 * t))
    assert res.stop_engagements > 0
    d = res.channels["sbds_deformation"]
    free = Plant.from_parameters(q, "sbds", end_stops=False)
    d_free = simulate(free, 0.05 * np.sin(2 * np.pi * 8.0 * t)).channels["sbds_deformation"]
    assert np.max(np.abs(d_free)) > 2 * q.Mh
    # Past the stroke the contact spring (stop_k) holds the penetration to a fraction of
    # what the free buffer would travel past Mh.
    assert np.max(np.abs(d)) - q.Mh < 0.25 * (np.max(np.abs(d_free)) - q.Mh)
    assert set(np.unique(res.channels["contact"])) <= {-1, 0, 1}


def test_step_and_block_simulation_agree_with_stops_and_varying_damping():
    plant = Plant.from_parameters(P, "sbds")
    t = np.arange(0, 0.6, plant.dt_s)
    zr = 0.04 * np.sin(2 * np.pi * 6.0 * t)
    cs = np.where((t * 50).astype(int) % 2 == 0, P.cs, 0.3 * P.cs)
    force = 500.0 * np.sin(2 * np.pi * 3 * t)
    res = simulate(plant, zr, cs=cs, force_n=force)
    stepper = Plant.from_parameters(P, "sbds")
    stepper.reset(zr[0])
    zs = [stepper.node("s")]
    for k in range(1, len(zr)):
        stepper.step(zr[k], force_n=force[k - 1], cs=cs[k - 1])
        zs.append(stepper.node("s"))
    assert res.stop_engagements > 0
    np.testing.assert_allclose(res.channels["z_s"], zs, atol=1e-9)


def test_static_equilibrium_on_raised_road():
    plant = Plant.from_parameters(P, "sbds")
    res = simulate(plant, np.full(1000, 0.01))
    np.testing.assert_allclose(res.channels["z_s"], 0.01, atol=1e-12)
    np.testing.assert_allclose(res.channels["sprung_acc"], 0.0, atol=1e-9)


@pytest.mark.parametrize("key,value", [("ms", 0.0), ("mu", -1.0), ("ks", 0.0), ("kh", -5.0),
                                       ("cs", float("nan")), ("Mh", float("inf"))])
def test_bad_parameter_values_name_key_and_range(key, value):
    with pytest.raises(ConfigError) as err:
        P.replace(**{key: value})
    assert key in str(err.value) and "allowed" in str(err.value)


def test_bad_parameter_files(tmp_path):
    from firmware_sim.physics.parameters import default_parameters_path, load_parameters as load
    text = default_parameters_path().read_text()
    cases = {
        "unknown": text + "\n[spring_rate]\nvalue = 1.0\nunit = \"N/m\"\nsource = \"paper\"\n",
        "nan": text.replace("value = 526.0", "value = nan"),
        "unit": text.replace('unit = "kg"', 'unit = "t"', 1),
        "source": text.replace('source = "paper"', 'source = "guess"', 1),
        "missing": text.replace("[mu]", "[mu_removed]"),
    }
    for name, body in cases.items():
        f = tmp_path / f"{name}.toml"
        f.write_text(body)
        with pytest.raises(ConfigError) as err:
            load(f)
        msg = str(err.value)
        assert str(f) in msg and "\n" not in msg, name
        assert "allowed" in msg or "missing" in msg, name


def test_unknown_configuration_and_frequencies():
    with pytest.raises(ConfigError, match="allowed"):
        build_network(P, "active")
    with pytest.raises(ConfigError):
        fr.frequency_response(build_network(P, "ideal"), np.array([0.0, 1.0]))


def test_main_frequencies_and_turning_frequency_are_ordered():
    for s in ("ideal", "original", "sbds"):
        f1, f2 = fr.main_frequencies(P, s)
        assert 0.3 < f1 < f2 < 40
    fz = fr.turning_frequency(P)
    assert 1.0 < fz < 10.0


def test_peak_frequencies_pick_the_most_prominent_resonances():
    f = np.geomspace(0.1, 100, 3000)

    def resonance(fn, zeta):
        r = f / fn
        return 1.0 / np.sqrt((1 - r**2) ** 2 + (2 * zeta * r) ** 2)

    # Two sharp resonances and a shallow bump between them.
    curve = resonance(1.3, 0.1) + resonance(20.0, 0.05) + 0.3 * resonance(4.0, 0.6)
    f1, f2 = fr.peak_frequencies(f, curve)
    assert f1 == pytest.approx(1.3, rel=0.02) and f2 == pytest.approx(20.0, rel=0.02)


def test_rig_variants_clamped_sprung_mass_and_disconnected_torsion_bar():
    free = build_network(P, "sbds")
    fixed = build_network(P, "sbds", sprung_fixed=True, torsion_bar=False)
    assert "s" not in fixed.nodes and all(e.name != "ks" for e in fixed.elements)
    resp = fr.frequency_response(fixed, F)
    np.testing.assert_allclose(resp["sprung_acc"], 0.0)
    # With the sprung mass clamped, deflection is -zu: the wheel follows the exciter at low frequency.
    low = fr.frequency_response(fixed, np.array([0.1]))
    zr = 1 / (2j * np.pi * 0.1)
    assert abs(low["deflection"][0] / zr + 1) < 0.05
    assert not np.allclose(np.abs(resp["absorber_force"]), np.abs(fr.frequency_response(free, F)["absorber_force"]))
    plant = Plant.from_parameters(P, "original", sprung_fixed=True, torsion_bar=False)
    t = np.arange(0, 2.0, plant.dt_s)
    res = simulate(plant, 0.08 * np.sin(2 * np.pi * t))
    # Clamped sprung mass: the absorber force is c * v plus the inerter; travel = -zu.
    np.testing.assert_allclose(res.channels["deflection"], -res.channels["z_u"])
    assert np.max(np.abs(res.channels["absorber_force"])) > P.cs * 0.3


# --- the shipped calibration against the study (issue 15 item 6) ----------------------------
# The targets are PHYSICS.md's "Facts from the study", typed here from the spec (not read
# from the calibration code, whose own copy is what the fit uses). The bounds are what the
# physics work's closing note (stop 6) documented for the shipped defaults: Table-6
# residuals at most 6.14 points (the sprung-acceleration pair cannot be met together
# within the plausible bounds; the minimax fit spreads that miss), fz +1.54 % (held to
# 2 %), RMS inertial force -0.25 % (held to 1 %).
STUDY_TABLE6_PCT = {"inertial_acc": (-82.14, -94.63), "sprung_acc": (-69.45, -31.25),
                    "dynamic_load": (-11.93, 21.70), "deflection": (17.14, 1.23)}
STUDY_FZ_HZ = 4.06
STUDY_RMS_INERTIAL_FORCE_N = 34_763.0
TABLE6_RESIDUAL_POINTS = 6.14
FZ_TOLERANCE = 0.02
RMS_TOLERANCE = 0.01


def test_shipped_parameters_hold_the_studys_table_6_within_the_documented_residual():
    from firmware_sim.physics.calibration import load_velocity_amplitude

    table = fr.mean_amplitude_table(P, load_velocity_amplitude())
    for out, published in STUDY_TABLE6_PCT.items():
        for key, target in zip(("sbds_vs_original_pct", "sbds_vs_ideal_pct"), published):
            model = table[out][key]
            print(f"{out} {key}: study {target:+.2f} %, shipped {model:+.2f} %, residual {model - target:+.3f} points")
            assert abs(model - target) <= TABLE6_RESIDUAL_POINTS, (out, key, model, target)


def test_shipped_parameters_turn_at_the_studys_fz_within_two_percent():
    # The original's sprung mass acceleration crosses the ideal's going up inside
    # fz +- 2 %: below the band the inertial mass still lowers it, above it raises it.
    band = np.array([STUDY_FZ_HZ * (1 - FZ_TOLERANCE), STUDY_FZ_HZ * (1 + FZ_TOLERANCE)])
    ideal, orig = (np.abs(fr.frequency_response(build_network(P, c), band, ["sprung_acc"])["sprung_acc"])
                   for c in ("ideal", "original"))
    assert orig[0] < ideal[0] and orig[1] > ideal[1], (band, orig, ideal)
    assert abs(fr.turning_frequency(P) / STUDY_FZ_HZ - 1) <= FZ_TOLERANCE


def test_shipped_parameters_give_the_studys_rms_inertial_force_within_one_percent():
    from firmware_sim.physics.calibration import expected_rms

    rms = expected_rms(P, "original", "inertial_force", road_class="E", speed_kmh=30.0)
    print(f"RMS inertial force, original, E 30 km/h: {rms:.0f} N (study {STUDY_RMS_INERTIAL_FORCE_N:.0f} N)")
    assert abs(rms / STUDY_RMS_INERTIAL_FORCE_N - 1) <= RMS_TOLERANCE
