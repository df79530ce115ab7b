"""Road excitation: ISO 8608 spectra of both generators, velocity consistency, seeds,
sine points, replay of files, and a one-line ConfigError for every bad input."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal
from scipy.integrate import cumulative_trapezoid
from scipy.signal import periodogram, welch

from firmware_sim.physics.roads import (
    GD_N0_M3,
    ISO_N_HIGH_PER_M,
    ISO_N_LOW_PER_M,
    MIN_SAMPLES_PER_CYCLE,
    RoadProfile,
    RoadSpec,
    displacement_psd_spatial,
    displacement_psd_temporal,
    generate_road,
    load_time_history,
    sine_profile,
    velocity_psd,
)
from protocols.errors import ConfigError

#: PSD acceptance band of the brief: every band average within +-10 % of ISO 8608.
PSD_TOLERANCE = 0.10

#: Record length in periods of the lowest test frequency, per method. Over 30 seeds the
#: worst octave scatters by 2.3 % (harmonic) and 1.7 % (filtered noise, whose lowest octave
#: also sits 3.2 % low from the filter corner); worst of 30 seeds 5.5 % and 6.4 %. So the
#: +-10 % check holds about 4 sigma clear for any seed, not only for the fixed one.
RECORD_CYCLES = {"harmonic": 250.0, "filtered_noise": 4000.0}

#: Lowest test frequency over the claimed band's bottom: the harmonic spectrum stops dead
#: at f_low, so stay 2.5 Welch bins clear of the edge; filtered noise rolls off smoothly.
EDGE_FACTOR = {"harmonic": 1.25, "filtered_noise": 1.0}

#: Bench roads (PHYSICS.md) plus B: every class B, D, E, F and speed 20, 40, 60 km/h.
ROAD_CASES = [("B", 20.0), ("D", 60.0), ("E", 40.0), ("F", 20.0)]


def octave_psd_ratios(profile: RoadProfile, edge_factor: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Welch PSD over target, averaged in octave bins across the claimed band.

    Returns the bin edges and the displacement and velocity ratios per bin.
    """
    assert profile.spec is not None and profile.valid_band_hz is not None
    spec = profile.spec
    lo_hz, hi_hz = profile.valid_band_hz
    f_a = lo_hz * edge_factor
    fs = profile.rate_hz
    # Resolution f_a / 10 keeps the Hann kernel's smoothing of the f^-2 slope below 1 %.
    nperseg = 1 << math.ceil(math.log2(10 * fs / f_a))
    f, pz = welch(profile.zr_m, fs=fs, nperseg=nperseg)
    _, pv = welch(profile.vr_mps, fs=fs, nperseg=nperseg)
    f_b = hi_hz - 3 * fs / nperseg
    edges = np.geomspace(f_a, f_b, math.ceil(math.log2(f_b / f_a)) + 1)
    rz, rv = [], []
    gv = velocity_psd(spec.road_class, spec.speed_mps)
    for a, b in zip(edges[:-1], edges[1:]):
        m = (f >= a) & (f < b)
        assert m.sum() >= 5, "too few Welch bins in a band"
        rz.append(pz[m].mean() / displacement_psd_temporal(spec.road_class, spec.speed_mps, f[m]).mean())
        rv.append(pv[m].mean() / gv)
    return edges, np.array(rz), np.array(rv)


def test_iso_table_and_laws() -> None:
    assert [GD_N0_M3[c] / 1e-6 for c in "ABCDEFGH"] == [16, 64, 256, 1024, 4096, 16384, 65536, 262144]
    assert displacement_psd_spatial("C", 0.1) == pytest.approx(256e-6)
    assert displacement_psd_spatial("C", 0.2) == pytest.approx(64e-6)  # waviness 2: /4 per octave
    u = 40 / 3.6
    f = np.array([0.5, 1.0, 8.0])
    assert_allclose(displacement_psd_temporal("E", u, f), 4096e-6 * 0.1 ** 2 * u / f ** 2, rtol=1e-12)
    assert_allclose(displacement_psd_temporal("E", u, f), displacement_psd_spatial("E", f / u) / u, rtol=1e-12)
    assert velocity_psd("E", u) == pytest.approx((2 * math.pi * 0.1) ** 2 * 4096e-6 * u)
    assert_allclose((2 * np.pi * f) ** 2 * displacement_psd_temporal("E", u, f), velocity_psd("E", u))


@pytest.mark.parametrize("method", ["harmonic", "filtered_noise"])
@pytest.mark.parametrize(("road_class", "speed_kmh"), ROAD_CASES)
def test_welch_psd_matches_iso_over_band(road_class: str, speed_kmh: float, method: str) -> None:
    u = speed_kmh / 3.6
    rate_hz = math.ceil(MIN_SAMPLES_PER_CYCLE * ISO_N_HIGH_PER_M * u)  # the lowest rate allowed
    f_low_hz = ISO_N_LOW_PER_M * u
    # Harmonic: the whole band; filtered noise: above f0 sqrt(19), where its model is within 5 %.
    claimed_lo_hz = f_low_hz if method == "harmonic" else f_low_hz * math.sqrt(19.0)
    duration_s = RECORD_CYCLES[method] / (claimed_lo_hz * EDGE_FACTOR[method])
    profile = generate_road(RoadSpec(road_class, speed_kmh, duration_s, rate_hz=rate_hz, seed=7,
                                     method=method))  # type: ignore[arg-type]
    assert profile.valid_band_hz is not None
    assert profile.valid_band_hz[0] == pytest.approx(claimed_lo_hz, abs=1 / duration_s)
    assert profile.valid_band_hz[1] == pytest.approx(ISO_N_HIGH_PER_M * u, abs=1 / duration_s)
    edges, rz, rv = octave_psd_ratios(profile, EDGE_FACTOR[method])
    assert edges[-1] / edges[0] > 8  # the check spans at least three octaves of the band
    worst_z, worst_v = np.max(np.abs(rz - 1)), np.max(np.abs(rv - 1))
    assert worst_z < PSD_TOLERANCE, f"displacement PSD off by {worst_z:.1%}: {np.round(rz, 3)}"
    assert worst_v < PSD_TOLERANCE, f"velocity PSD off by {worst_v:.1%}: {np.round(rv, 3)}"


def test_harmonic_periodogram_is_exactly_the_target() -> None:
    # Deterministic amplitudes on the record's own FFT grid: the boxcar periodogram of the
    # whole record reproduces the ISO spectrum bin by bin, and nothing outside the band.
    spec = RoadSpec("D", 30.0, 40.0, rate_hz=500.0, seed=3)
    p = generate_road(spec)
    f, pz = periodogram(p.zr_m, fs=p.rate_hz, window="boxcar", detrend=False)
    lo, hi = p.valid_band_hz  # type: ignore[misc]
    inside = (f >= lo) & (f <= hi)
    assert lo == pytest.approx(max(spec.f_low_hz, 1 / spec.duration_s), abs=1 / spec.duration_s)
    assert_allclose(pz[inside], displacement_psd_temporal("D", spec.speed_mps, f[inside]), rtol=1e-9)
    assert np.all(pz[~inside] < 1e-20 * pz[inside].min())


def test_filtered_noise_variance_is_stationary_from_the_start() -> None:
    # Started from the stationary distribution: early samples spread like late ones.
    spec = RoadSpec("E", 40.0, 0.05, rate_hz=1000.0, method="filtered_noise")
    f0 = spec.f_low_hz
    expected_var = math.pi * 0.1 ** 2 * 4096e-6 * spec.speed_mps / (2 * f0)
    first = np.array([generate_road(RoadSpec("E", 40.0, 0.05, rate_hz=1000.0, seed=s,
                                             method="filtered_noise")).zr_m[0] for s in range(2000)])
    assert np.var(first) == pytest.approx(expected_var, rel=0.1)  # 2000 draws: 3 % scatter


@pytest.mark.parametrize("method", ["harmonic", "filtered_noise"])
def test_class_scales_amplitude_only(method: str) -> None:
    # Same seed, class F over E: Gd(n0) x 4, so the very same road x 2.
    e = generate_road(RoadSpec("E", 40.0, 5.0, rate_hz=2000.0, seed=11, method=method))  # type: ignore[arg-type]
    f = generate_road(RoadSpec("F", 40.0, 5.0, rate_hz=2000.0, seed=11, method=method))  # type: ignore[arg-type]
    assert_allclose(f.zr_m, 2 * e.zr_m, rtol=1e-12, atol=0)
    assert_allclose(f.vr_mps, 2 * e.vr_mps, rtol=1e-12, atol=1e-15)


def test_harmonic_velocity_is_the_derivative() -> None:
    p = generate_road(RoadSpec("E", 20.0, 20.0, rate_hz=10_000.0, seed=5))
    dt = 1 / p.rate_hz
    central = (p.zr_m[2:] - p.zr_m[:-2]) / (2 * dt)
    # Central difference error is (w dt)^2 / 6 of each wave: < 2e-5 at the 15.7 Hz top.
    assert np.sqrt(np.mean((central - p.vr_mps[1:-1]) ** 2)) < 2e-5 * np.std(p.vr_mps)
    z_again = p.zr_m[0] + cumulative_trapezoid(p.vr_mps, dx=dt, initial=0)
    assert np.max(np.abs(z_again - p.zr_m)) < 1e-5 * np.std(p.zr_m)


def test_filtered_noise_velocity_is_the_exact_forward_difference() -> None:
    p = generate_road(RoadSpec("D", 60.0, 2.0, rate_hz=10_000.0, seed=5, method="filtered_noise"))
    assert_allclose(p.zr_m[1:], p.zr_m[:-1] + p.vr_mps[:-1] / p.rate_hz, rtol=0, atol=1e-12 * p.rms_m)
    z_again = p.zr_m[0] + np.concatenate([[0.0], np.cumsum(p.vr_mps[:-1]) / p.rate_hz])
    assert np.max(np.abs(z_again - p.zr_m)) < 1e-9 * p.rms_m


@pytest.mark.parametrize("method", ["harmonic", "filtered_noise"])
def test_seed_reproduces_and_distinguishes(method: str) -> None:
    spec = RoadSpec("E", 30.0, 20.0, seed=42, method=method)  # type: ignore[arg-type]
    np.random.seed(1)
    a = generate_road(spec)
    np.random.seed(2)  # the global random state must not matter
    b = generate_road(spec)
    assert_array_equal(a.zr_m, b.zr_m)
    assert_array_equal(a.vr_mps, b.vr_mps)
    other = generate_road(RoadSpec("E", 30.0, 20.0, seed=43, method=method))  # type: ignore[arg-type]
    assert abs(np.corrcoef(a.zr_m, other.zr_m)[0, 1]) < 0.5
    assert a.n_samples == 200_000 and a.t_s[1] == pytest.approx(1e-4) and a.duration_s == pytest.approx(20.0)
    with pytest.raises(ValueError):
        a.zr_m[0] = 1.0  # read-only: a consumer cannot corrupt a shared road


def test_sine_profile_ramps_in_smoothly() -> None:
    p = sine_profile(0.03, 2.0, 5.0, rate_hz=10_000.0, ramp_cycles=3.0)
    assert p.steady_from_s == pytest.approx(1.5)
    assert p.zr_m[0] == 0.0 and p.vr_mps[0] == 0.0
    steady = p.t_s >= p.steady_from_s
    assert np.max(np.abs(p.zr_m[steady])) == pytest.approx(0.03, rel=1e-6)
    assert np.max(np.abs(p.zr_m[~steady])) < 0.03
    assert_allclose(p.zr_m[steady], 0.03 * np.sin(2 * np.pi * 2.0 * p.t_s[steady]), atol=1e-15)
    central = (p.zr_m[2:] - p.zr_m[:-2]) * p.rate_hz / 2
    assert np.max(np.abs(central - p.vr_mps[1:-1])) < 1e-5 * 0.03 * 2 * np.pi * 2.0
    assert np.max(np.abs(np.diff(p.vr_mps))) < 2 * np.pi * 2.0 * 0.03 * 2e-3  # no velocity step
    assert sine_profile(0.03, 2.0, 5.0, rate_hz=1000.0, ramp_cycles=0).vr_mps[0] == pytest.approx(0.03 * 4 * np.pi)


@pytest.mark.parametrize("suffix", [".csv", ".npy"])
def test_replay_round_trip(tmp_path: Path, suffix: str) -> None:
    p = generate_road(RoadSpec("E", 40.0, 2.0, rate_hz=1000.0, seed=9))
    back = load_time_history(p.save(tmp_path / f"road{suffix}"))
    assert back.rate_hz == pytest.approx(1000.0)
    assert back.n_samples == p.n_samples
    assert_allclose(back.zr_m, p.zr_m, rtol=0, atol=1e-12 * p.rms_m)
    assert_allclose(back.vr_mps, np.gradient(p.zr_m, 1e-3, edge_order=2), rtol=0, atol=1e-9)
    assert back.source.endswith(f"road{suffix}")


def test_replay_displacement_only_and_resampling(tmp_path: Path) -> None:
    sine = sine_profile(0.02, 1.0, 4.0, rate_hz=1000.0, ramp_cycles=0)
    np.save(tmp_path / "z.npy", np.asarray(sine.zr_m))
    (tmp_path / "z.csv").write_text("zr_m\n" + "\n".join(f"{z:.17g}" for z in sine.zr_m) + "\n")
    for name in ("z.npy", "z.csv"):
        same = load_time_history(tmp_path / name, rate_hz=1000.0)  # the file's own rate
        assert_allclose(same.zr_m, sine.zr_m, atol=1e-15)
    up = load_time_history(tmp_path / "z.npy", rate_hz=10_000.0, file_rate_hz=1000.0)
    assert up.rate_hz == 10_000.0 and up.t_s[-1] == pytest.approx(sine.t_s[-1])
    # Linear interpolation error of a sine: at most A (w dt)^2 / 8 between file samples.
    bound = 0.02 * (2 * np.pi * 1e-3) ** 2 / 8
    assert np.max(np.abs(up.zr_m - 0.02 * np.sin(2 * np.pi * up.t_s))) <= bound * 1.01
    assert np.max(np.abs(up.zr_m - 0.02 * np.sin(2 * np.pi * up.t_s))) > bound * 0.5  # really resampled
    # Jittered, offset time column: shifted to 0, resampled on a uniform grid.
    t = 5.0 + np.arange(400) * 0.01 + np.random.default_rng(0).uniform(-1e-3, 1e-3, 400)
    np.save(tmp_path / "tz.npy", np.column_stack([t, np.sin(t)]))
    jit = load_time_history(tmp_path / "tz.npy", rate_hz=200.0)
    assert jit.t_s[0] == 0.0 and jit.rate_hz == 200.0
    assert_allclose(jit.zr_m, np.interp(jit.t_s + t[0], t, np.sin(t)), atol=1e-15)


BAD_SPECS = [
    (dict(road_class="Z"), "road class 'Z' unknown; allowed: A-H"),
    (dict(road_class="e"), "allowed: A-H"),
    (dict(road_class=4), "allowed: A-H"),
    (dict(speed_kmh=0.0), "speed_kmh: 0 is out of range"),
    (dict(speed_kmh=-5.0), "speed_kmh"),
    (dict(speed_kmh=500.0), "allowed: (0, 150] km/h"),
    (dict(speed_kmh=float("nan")), "not a finite number"),
    (dict(speed_kmh="40"), "expected a number"),
    (dict(duration_s=0.0), "duration_s"),
    (dict(duration_s=float("inf")), "duration_s"),
    (dict(duration_s=1e6), "samples; allowed"),
    (dict(duration_s=0.01), "holds no wave of the band"),
    (dict(rate_hz=0.0), "rate_hz"),
    (dict(rate_hz=100.0), "too low for the band's top"),
    (dict(seed=-1), "seed -1 is not allowed"),
    (dict(seed=1.5), "seed"),
    (dict(seed=True), "seed"),
    (dict(method="spline"), "method 'spline' unknown; allowed: harmonic, filtered_noise"),
    (dict(n_low_per_m=0.0), "n_low_per_m"),
    (dict(n_low_per_m=3.0), "allowed: n_low_per_m < n_high_per_m"),
    (dict(n_high_per_m=-1.0), "n_high_per_m"),
]


@pytest.mark.parametrize(("override", "message"), BAD_SPECS)
def test_bad_spec_is_one_line_config_error(override: dict, message: str) -> None:
    kwargs = dict(road_class="E", speed_kmh=40.0, duration_s=20.0) | override
    with pytest.raises(ConfigError) as info:
        RoadSpec(**kwargs)
    assert message in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize(("call", "message"), [
    (lambda: displacement_psd_temporal("Q", 10.0, 1.0), "allowed: A-H"),
    (lambda: displacement_psd_temporal("E", 0.0, 1.0), "speed_mps"),
    (lambda: displacement_psd_temporal("E", 10.0, [1.0, 0.0]), "frequency must be finite and > 0"),
    (lambda: displacement_psd_temporal("E", 10.0, float("nan")), "frequency must be finite and > 0"),
    (lambda: displacement_psd_spatial("E", -0.1), "spatial frequency must be finite and > 0"),
    (lambda: velocity_psd("I", 10.0), "allowed: A-H"),
    (lambda: velocity_psd("E", float("inf")), "speed_mps"),
    (lambda: generate_road({"road_class": "E"}), "expected a RoadSpec"),  # type: ignore[arg-type]
    (lambda: sine_profile(0.0, 1.0, 5.0), "amplitude_m"),
    (lambda: sine_profile(2.0, 1.0, 5.0), "amplitude_m: 2 is out of range; allowed: (0, 1] m"),
    (lambda: sine_profile(0.01, 0.0, 5.0), "freq_hz"),
    (lambda: sine_profile(0.01, 200.0, 5.0, rate_hz=1000.0), "allowed: (0, 100] Hz"),
    (lambda: sine_profile(0.01, 1.0, 3.5), "shorter than the ramp"),
    (lambda: sine_profile(0.01, 1.0, 5.0, ramp_cycles=-1.0), "ramp_cycles"),
    (lambda: sine_profile(0.01, 1.0, 5.0, rate_hz=float("nan")), "rate_hz"),
    (lambda: sine_profile(0.01, 1.0, 1e5), "samples; allowed"),
])
def test_bad_function_input_is_one_line_config_error(call, message: str) -> None:
    with pytest.raises(ConfigError) as info:
        call()
    assert message in str(info.value) and "\n" not in str(info.value)


def _write(path: Path, content: str | np.ndarray | None) -> Path:
    if isinstance(content, str):
        path.write_text(content)
    elif isinstance(content, np.ndarray):
        np.save(path, content, allow_pickle=True)
    return path


@pytest.mark.parametrize(("name", "content", "kwargs", "message"), [
    ("missing.csv", None, {}, "file not found"),
    ("road.txt", "t_s,zr_m\n0,0\n1,0\n", {}, "suffix '.txt' not supported; allowed: .csv, .npy"),
    ("empty.csv", "", {}, "header '' not allowed; allowed: 't_s,zr_m' or 'zr_m'"),
    ("units.csv", "t_ms,zr_mm\n0,0\n1,0\n", {}, "header 't_ms,zr_mm' not allowed"),
    ("text.csv", "t_s,zr_m\n0,0\n0.1,abc\n", {}, "unreadable value"),
    ("ragged.csv", "t_s,zr_m\n0,0\n0.1\n", {}, "unreadable value"),
    ("three.csv", "zr_m\n0,1,2\n0,1,2\n", {"rate_hz": 100.0}, "3 columns under header 'zr_m'; allowed: 1"),
    ("nan.csv", "t_s,zr_m\n0,0\n0.1,nan\n0.2,0\n", {}, "non-finite value in sample 1"),
    ("back.csv", "t_s,zr_m\n0,0\n0.2,0\n0.1,0\n", {}, "time not strictly increasing at sample 2"),
    ("dup.csv", "t_s,zr_m\n0,0\n0.1,0\n0.1,0\n", {}, "time not strictly increasing"),
    ("short.csv", "t_s,zr_m\n0,0\n", {}, "1 sample(s); allowed: at least 2"),
    ("header_only.csv", "zr_m\n", {"rate_hz": 100.0}, "0 sample(s)"),
    ("norate.csv", "zr_m\n0\n1\n2\n", {}, "no time column: give rate_hz"),
    ("conflict.csv", "t_s,zr_m\n0,0\n0.1,0\n", {"file_rate_hz": 10.0}, "file_rate_hz given for a file"),
    ("rate.csv", "t_s,zr_m\n0,0\n0.1,0\n", {"rate_hz": -1.0}, "rate_hz: -1 is out of range"),
    ("huge.csv", "t_s,zr_m\n0,0\n1e6,0\n", {"rate_hz": 1000.0}, "output samples; allowed"),
    ("cube.npy", np.zeros((4, 2, 2)), {}, "shape (4, 2, 2) not allowed"),
    ("wide.npy", np.zeros((4, 3)), {}, "shape (4, 3) not allowed"),
    ("objects.npy", np.array([{"a": 1}, None], dtype=object), {}, "not a readable .npy array"),
    ("complex.npy", np.ones(4, dtype=complex), {"rate_hz": 10.0}, "dtype complex128 not allowed"),
    ("inf.npy", np.array([0.0, np.inf, 0.0]), {"rate_hz": 10.0}, "non-finite value in sample 1"),
    ("norate.npy", np.zeros(10), {}, "no time column"),
])
def test_bad_time_history_is_one_line_config_error_naming_the_file(
        tmp_path: Path, name: str, content: str | np.ndarray | None, kwargs: dict, message: str) -> None:
    path = _write(tmp_path / name, content)
    with pytest.raises(ConfigError) as info:
        load_time_history(path, **kwargs)
    text = str(info.value)
    assert message in text and str(path) in text and "\n" not in text


def test_corrupt_npy_and_directory_are_config_errors(tmp_path: Path) -> None:
    (tmp_path / "torn.npy").write_bytes(b"\x93NUMPY\x01\x00garbage")
    (tmp_path / "dir.csv").mkdir()
    for path in (tmp_path / "torn.npy", tmp_path / "dir.csv"):
        with pytest.raises(ConfigError, match="torn.npy|dir.csv"):
            load_time_history(path, rate_hz=100.0)
    with pytest.raises(ConfigError, match="suffix '.bin' not supported"):
        generate_road(RoadSpec("E", 40.0, 1.0, rate_hz=1000.0)).save(tmp_path / "road.bin")
