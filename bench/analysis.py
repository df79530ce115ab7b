"""Analysis of bench recordings: RMS, PSDs, key frequencies, loops, identified parameters.

Every test's recording is a :class:`TestData` (the HIL runner and the DAQ recorder build
it; :func:`synthesize_test_data` builds the same shape straight from the firmware_sim
physics, so analysis and reports can be developed and tested without the HIL). Each
analysis returns a plain dataclass; :func:`results_json` turns a list of them into the
run's ``results.json``.

Spectra (Welch, ``scipy.signal.welch``): Hann window, segments of ``WELCH_SEGMENT_S`` =
5 s (frequency resolution 0.2 Hz), 50 % overlap: on a 20 s road with ~2 s of settling,
6 averages. Shorter records use one segment of their whole length (coarser resolution,
stated in the results). Samples in DAQ gaps (NaN) never enter a segment.

Key frequencies (first and second main frequency) are read from the spectrum of the
sprung mass acceleration per unit road velocity, ``|H1|^2 = |G_vy / G_vv|^2`` (y the
sprung mass acceleration, v the exciter velocity), the same quantity the theory curves
are (output per unit road velocity). Why not the bare acceleration PSD: a 20 s record of
a random road has a ragged road spectrum (6 averages: about +-40 % per bin), and the
acceleration PSD carries that raggedness; dividing by the measured road spectrum removes
it. The cross-spectral form (H1) also keeps only the part of the response coherent with
the road, which matters with the SBDS: on E 40 km/h its stroke (Mh = 39.5 mm calibrated)
is exceeded about 270 times in 20 s and the end-stop impacts add broadband, road-incoherent
energy above 20 Hz. The curve is put on a log-frequency grid and smoothed with a Gaussian
of ``KEY_SMOOTHING_OCTAVES`` = 1/8 octave (on the log amplitude), then
:func:`firmware_sim.physics.frequency.peak_frequencies` is applied within a factor
``MODE_PAIRING_FACTOR`` = 1.2 of each theory frequency (a peak is paired with the mode it
belongs to; a missing peak is reported as not found, never replaced), inside the band the
exciter actually excites. The two most prominent peaks of the bare PSD and of the
transmissibility are reported too, unpaired.

How these settings were chosen (synthesized roads: ``simulate`` with the end stops and the
derived settling time; seeds 0-7 on E 40 km/h, 0-3 on D 60 and F 20, 20 s each), error
of test against theory:

============  =================  ===============  =================  ================
road          original f1        original f2      SBDS f1            SBDS f2
============  =================  ===============  =================  ================
E 40          -5.0 .. +3.8 %     +0.0 .. +0.1 %   -5.7 .. +1.1 %     +1.4 .. +6.1 %
D 60          -3.7 .. +2.9 %     +0.0 .. +0.1 %   -2.9 .. +2.3 %     -0.4 .. +0.5 %
F 20          -4.6 .. +4.4 %     +0.0 .. +0.1 %   -5.1 .. +0.3 %     not excited
============  =================  ===============  =================  ================

Seed 0 (the campaigns' default) on E 40: original +3.8 % / +0.1 %, SBDS -1.8 % / +2.8 %.
The spread of the first (body) mode between seeds is the statistical limit of a 20 s
record: the mode is broad (about 0.4 Hz at half power) and the body's memory (about
0.8 s) leaks input from outside each segment into bins where the segment's road
spectrum happens to be weak; longer segments (8-16 s), smoothing the cross-spectra
before dividing, or no smoothing all gave larger errors (up to 8-16 %). The bare
acceleration PSD puts the SBDS's second peak +10 .. +15 % high on E 40 (the end-stop
energy) and is reported beside, unpaired and paired. On F 20 km/h the road band ends at
15.7 Hz (2.83 cycle/m at 5.6 m/s), below the SBDS's wheel-hop mode (21.3 Hz): it is
not excited, so not found.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
import numpy.typing as npt
from scipy.ndimage import gaussian_filter1d
from scipy.signal import butter, csd, sosfiltfilt, welch

from bench.protocols import CONFIGURATIONS, DAQ_RATE_HZ, PROTOCOL_NAMES, protocol_class
from controller.damping import ActuatorModel, load_actuator_model
from firmware_sim.actuator.circuit import Actuator
from firmware_sim.actuator.datasheet import Datasheet, load_datasheet
from firmware_sim.physics import frequency as fr
from firmware_sim.physics.buffer import BufferSpecimen, load_buffer
from firmware_sim.physics.network import GROUND, build_network
from firmware_sim.physics.parameters import SuspensionParameters, load_parameters
from firmware_sim.physics.timedomain import Plant, simulate
from protocols.errors import RecordError
from protocols.value_tables import Mode
from runtime.config import from_mapping

FloatArray = npt.NDArray[np.float64]

#: Outputs whose RMS every suspension test reports (PHYSICS.md "Outputs").
OUTPUTS: tuple[str, ...] = ("sprung_acc", "dynamic_load", "deflection", "inertial_acc", "absorber_force")

#: Units of the outputs and DAQ channels.
UNITS: dict[str, str] = {
    "sprung_acc": "m/s^2", "dynamic_load": "-", "deflection": "m", "inertial_acc": "m/s^2",
    "absorber_force": "N", "sbds_deformation": "m", "sprung_disp": "m", "exciter_disp": "m",
    "exciter_force": "N", "rocker_angle": "rad", "motor_current": "A", "motor_voltage": "V",
    "buffer_disp": "m", "buffer_force": "N", "absorber_velocity": "m/s", "duty": "-",
}

#: Welch segment length [s] (0.2 Hz resolution; chosen as described in the module docstring).
WELCH_SEGMENT_S = 5.0
#: Welch segment overlap (fraction; 50 % is near-optimal for the Hann window).
WELCH_OVERLAP = 0.5
#: Welch window.
WELCH_WINDOW = "hann"

#: Gaussian smoothing of the key-frequency spectrum on the log-frequency axis [octaves].
KEY_SMOOTHING_OCTAVES = 1.0 / 8.0
#: Log-frequency grid density of the key-frequency spectrum [points per octave].
KEY_GRID_POINTS_PER_OCTAVE = 96
#: A test peak belongs to a theory mode when within this factor of its frequency.
MODE_PAIRING_FACTOR = 1.2
#: Widest band searched for key frequencies [Hz] (the study's band starts at 0.1 Hz; below
#: 0.5 Hz a 5 s segment holds fewer than 3 periods).
KEY_BAND_HZ: tuple[float, float] = (0.5, 60.0)
#: The excited band ends where the exciter velocity PSD falls below this fraction of its
#: 90th percentile over ``KEY_BAND_HZ`` (assumed: -20 dB; the harmonic roads drop by > 40 dB).
EXCITED_FRACTION = 0.01

#: Zero-phase low-pass of the characterisation channels, in multiples of the drive frequency
#: (assumed: at 20 f the 4th-order Butterworth passes the fundamental to 1 - 2e-11 and
#: cuts the 10 kHz sensor noise by sqrt(20 f / 5 kHz)).
BUFFER_LOWPASS_HARMONICS = 20.0
#: Zero-phase low-pass before differentiating the rocker angle twice [Hz] (assumed: ten
#: times the SBDS wheel-hop mode, far below the DAQ's Nyquist frequency).
ROCKER_LOWPASS_HZ = 200.0

#: Sensor noise of :func:`synthesize_test_data` with ``noise=True`` (RMS, SI units):
#: accelerometer and wire displacement as ``firmware_sim.sensors`` (assumed there), load
#: cells 5 N (assumed: 0.025 % of a 20 kN cell).
SYNTH_NOISE_RMS: dict[str, float] = {
    "sprung_acc": 0.02, "sprung_disp": 20e-6, "exciter_disp": 20e-6, "exciter_force": 5.0,
    "buffer_disp": 20e-6, "buffer_force": 5.0,
}


# -- the recording ------------------------------------------------------------------------------


@dataclasses.dataclass
class TestData:
    """One test's recording, as the HIL runner and the DAQ recorder produce it.

    Attributes
    ----------
    name : str
        Unique test name (``random_road_E40_sbds``).
    protocol : str
        One of :data:`bench.protocols.PROTOCOL_NAMES`.
    configuration : {'sbds', 'original'}
    meta : dict
        Protocol parameters and run settings (``frequency_hz``, ``amplitude_m``, ``road``,
        ``speed_kmh``, ``duration_s``, ``seed``, ``duty``, ``damping_n_s_per_m``,
        ``control_law``, ``settle_s`` ...).
    rate_hz : float
        Sample rate of every channel [Hz].
    channels : dict
        Channel name -> samples, SI units (DAQ: ``sprung_acc``, ``sprung_disp``,
        ``exciter_disp``, ``exciter_force`` (compression positive), ``rocker_angle``,
        ``motor_current``, ``motor_voltage``; truth the firmware streams: ``dynamic_load``,
        ``deflection``, ``inertial_acc``, ``absorber_force``, ``sbds_deformation``;
        characterisation: ``buffer_disp``, ``buffer_force``; duty sweep:
        ``absorber_velocity``, ``absorber_force``, ``duty``). NaN marks a DAQ gap.
    gaps : list of (float, float)
        ``(t_start_s, t_end_s)`` of the stretches the DAQ checker found missing.
    faults : list of str
        Faults seen during the test.

    Raises
    ------
    RecordError
        Unknown protocol or configuration, non-positive rate, channels of unequal length.
    """

    __test__: ClassVar[bool] = False  # not a pytest test class

    name: str
    protocol: str
    configuration: str
    meta: dict[str, Any]
    rate_hz: float
    channels: dict[str, FloatArray]
    gaps: list[tuple[float, float]] = dataclasses.field(default_factory=list)
    faults: list[str] = dataclasses.field(default_factory=list)

    def __post_init__(self) -> None:
        if self.protocol not in PROTOCOL_NAMES:
            raise RecordError(f"{self.name}: protocol {self.protocol!r} unknown; allowed: {', '.join(PROTOCOL_NAMES)}")
        if self.configuration not in CONFIGURATIONS:
            raise RecordError(f"{self.name}: configuration {self.configuration!r} unknown; allowed: "
                              f"{', '.join(CONFIGURATIONS)}")
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise RecordError(f"{self.name}: rate {self.rate_hz} Hz; allowed: finite, > 0")
        lengths = {k: len(v) for k, v in self.channels.items()}
        if len(set(lengths.values())) > 1:
            raise RecordError(f"{self.name}: channels differ in length: {lengths}")

    @property
    def n_samples(self) -> int:
        """Samples per channel."""
        return len(next(iter(self.channels.values()))) if self.channels else 0

    @property
    def duration_s(self) -> float:
        """Recorded time [s]."""
        return self.n_samples / self.rate_hz

    @property
    def t_s(self) -> FloatArray:
        """Sample times [s]."""
        return np.arange(self.n_samples) / self.rate_hz

    def channel(self, name: str) -> FloatArray:
        """Samples of channel ``name``.

        Raises
        ------
        RecordError
            The recording has no such channel.
        """
        if name not in self.channels:
            raise RecordError(f"{self.name}: no channel {name!r}; recorded: {', '.join(sorted(self.channels))}")
        return np.asarray(self.channels[name], dtype=float)

    def settle_s(self) -> float:
        """Time the analysis skips: ``meta['settle_s']`` (0 when absent) [s]."""
        return float(self.meta.get("settle_s", 0.0) or 0.0)


# -- result dataclasses -----------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Spectra:
    """One-sided Welch PSDs of a test's outputs.

    Attributes
    ----------
    freq_hz : ndarray
    psd : dict
        Channel -> PSD [unit^2/Hz].
    resolution_hz : float
        Bin spacing, 1 / segment length.
    nperseg : int
        Segment length [samples].
    segments : int
        Segments averaged.
    window : str
    overlap : float
        Segment overlap (fraction).
    """

    freq_hz: FloatArray
    psd: dict[str, FloatArray]
    resolution_hz: float
    nperseg: int
    segments: int
    window: str = WELCH_WINDOW
    overlap: float = WELCH_OVERLAP


@dataclasses.dataclass(frozen=True)
class KeyFrequencies:
    """First and second main frequencies, test against theory.

    Attributes
    ----------
    test_hz : tuple
        From the test's transmissibility (see the module docstring); None: not found.
    theory_hz : tuple
        ``frequency.main_frequencies`` of the same configuration.
    error_pct : tuple
        ``100 (test / theory - 1)``; None where the test has none.
    psd_paired_hz : tuple
        The same pairing on the bare sprung mass acceleration PSD.
    psd_peaks_hz, transmissibility_peaks_hz : tuple
        The two most prominent peaks of each spectrum in the band, unpaired.
    band_hz : tuple
        Band searched (the excited part of ``KEY_BAND_HZ``).
    resolution_hz : float
        Welch resolution.
    freq_hz, transmissibility, psd_smoothed : ndarray
        The smoothed curves on their log-frequency grid (for figures).
    """

    test_hz: tuple[float | None, ...]
    theory_hz: tuple[float, ...]
    error_pct: tuple[float | None, ...]
    psd_paired_hz: tuple[float | None, ...]
    psd_peaks_hz: tuple[float, ...]
    transmissibility_peaks_hz: tuple[float, ...]
    band_hz: tuple[float, float]
    resolution_hz: float
    freq_hz: FloatArray = dataclasses.field(repr=False, default_factory=lambda: np.zeros(0))
    transmissibility: FloatArray = dataclasses.field(repr=False, default_factory=lambda: np.zeros(0))
    psd_smoothed: FloatArray = dataclasses.field(repr=False, default_factory=lambda: np.zeros(0))


@dataclasses.dataclass(frozen=True)
class ForceLoop:
    """Absorber force against suspension travel over the last full cycles.

    Attributes
    ----------
    travel_m, force_n : ndarray
        The loop samples (travel ``zs - zu``, absorber force ``Fc``).
    cycles : int
        Whole cycles in the loop.
    frequency_hz : float
    travel_amplitude_m, force_amplitude_n : float
        Amplitudes of the fundamentals.
    energy_per_cycle_j : float
        Loop area ``(1/cycles) * closed integral of F dx``: energy dissipated per cycle [J].
    equivalent_damping_n_s_per_m : float
        ``E / (pi w X^2)``: the viscous damper dissipating the same energy at that travel.
    """

    travel_m: FloatArray
    force_n: FloatArray
    cycles: int
    frequency_hz: float
    travel_amplitude_m: float
    force_amplitude_n: float
    energy_per_cycle_j: float
    equivalent_damping_n_s_per_m: float


@dataclasses.dataclass(frozen=True)
class BufferIdentification:
    """SBDS buffer stiffness and damping identified from the characterisation.

    Attributes
    ----------
    k_n_per_m, c_ns_per_m : float
        Least squares on ``F = k x + c v + F0`` (buffer coordinate).
    offset_n : float
        ``F0`` (load cell zero).
    hb : float
        Conversion coefficient used.
    k_suspension_n_per_m, c_suspension_ns_per_m : float
        ``hb k`` and ``hb c`` (suspension coordinate).
    shipped_kb_n_per_m, shipped_cb_ns_per_m : float
        The specimen's shipped values (``buffer.toml``).
    k_error_pct, c_error_pct : float
        Identified against shipped [%].
    model_kh_n_per_m, model_ch_ns_per_m : float
        The suspension model's SBDS values (``suspension.toml``) to compare the converted ones with.
    residual_rms_n : float
        RMS of the fit residual.
    cycles : float
        Cycles fitted.
    """

    k_n_per_m: float
    c_ns_per_m: float
    offset_n: float
    hb: float
    k_suspension_n_per_m: float
    c_suspension_ns_per_m: float
    shipped_kb_n_per_m: float
    shipped_cb_ns_per_m: float
    k_error_pct: float
    c_error_pct: float
    model_kh_n_per_m: float
    model_ch_ns_per_m: float
    residual_rms_n: float
    cycles: float


@dataclasses.dataclass(frozen=True)
class DutySweepResult:
    """Damping coefficient against duty: measured (in-phase force over velocity) and model.

    Attributes
    ----------
    duty : ndarray
    measured_n_s_per_m, model_n_s_per_m : ndarray
        Measured on the rig, and ``controller.damping`` (eqs. 30-31).
    error_pct : ndarray
        ``100 (measured / model - 1)``.
    velocity_amplitude_mps : ndarray
        Measured absorber velocity amplitude per point.
    mode : str
        Actuator mode of the sweep.
    """

    duty: FloatArray
    measured_n_s_per_m: FloatArray
    model_n_s_per_m: FloatArray
    error_pct: FloatArray
    velocity_amplitude_mps: FloatArray
    mode: str = "ENERGY"


@dataclasses.dataclass(frozen=True)
class FrequencyPointResult:
    """Steady-state amplitudes at one sine frequency against theory.

    Attributes
    ----------
    frequency_hz : float
    exciter_velocity_amplitude_mps : float
        Measured V (fundamental of the exciter displacement times 2 pi f).
    amplitude : dict
        Output -> fundamental amplitude measured (SI units).
    theory : dict
        Output -> ``|H(f)| V`` (probability method where the SBDS stroke is exceeded).
    error_pct : dict
        Output -> ``100 (test / theory - 1)``.
    transmissibility, transmissibility_theory, transmissibility_error_pct : float
        ``|zs / zr|`` measured (wire / exciter displacement), theory, error [%].
    stroke_probability : float
        Probability method's P (1: the SBDS works the whole cycle; 1 for original).
    cycles : float
        Cycles fitted.
    """

    frequency_hz: float
    exciter_velocity_amplitude_mps: float
    amplitude: dict[str, float]
    theory: dict[str, float]
    error_pct: dict[str, float]
    transmissibility: float
    transmissibility_theory: float
    transmissibility_error_pct: float
    stroke_probability: float
    cycles: float


@dataclasses.dataclass
class TestAnalysis:
    """Everything measured in one test (fields that do not apply are None).

    Attributes
    ----------
    name, protocol, configuration : str
    meta : dict
        The recording's meta.
    settle_s : float
        Time skipped [s].
    rms : dict
        Output -> RMS after ``settle_s`` (suspension tests; empty for the buffer).
    spectra : Spectra or None
    key_frequencies : KeyFrequencies or None
    loop : ForceLoop or None
    identified : BufferIdentification or None
    duty_sweep : DutySweepResult or None
    frequency_point : FrequencyPointResult or None
    gaps : list of (float, float)
    faults : list of str
    notes : list of str
        What the analysis had to assume or could not do.
    """

    __test__: ClassVar[bool] = False  # not a pytest test class

    name: str
    protocol: str
    configuration: str
    meta: dict[str, Any]
    settle_s: float
    rms: dict[str, float] = dataclasses.field(default_factory=dict)
    spectra: Spectra | None = None
    key_frequencies: KeyFrequencies | None = None
    loop: ForceLoop | None = None
    identified: BufferIdentification | None = None
    duty_sweep: DutySweepResult | None = None
    frequency_point: FrequencyPointResult | None = None
    gaps: list[tuple[float, float]] = dataclasses.field(default_factory=list)
    faults: list[str] = dataclasses.field(default_factory=list)
    notes: list[str] = dataclasses.field(default_factory=list)


# -- helpers ---------------------------------------------------------------------------------


def _start_index(test: TestData, settle_s: float) -> int:
    i0 = int(round(settle_s * test.rate_hz))
    if i0 >= test.n_samples:
        raise RecordError(f"{test.name}: settle time {settle_s:g} s is not shorter than the "
                          f"{test.duration_s:g} s recorded; nothing to analyse")
    return i0


def _valid_runs(mask: npt.NDArray[np.bool_]) -> list[tuple[int, int]]:
    """Half-open (start, end) index runs where ``mask`` is True."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


def _welch_runs(x: FloatArray, y: FloatArray | None, rate_hz: float, nperseg: int
                ) -> tuple[FloatArray, FloatArray, int]:
    """Welch (cross) spectrum averaged over the NaN-free runs of ``x`` (and ``y``).

    Returns the frequency grid, the spectrum and the number of segments averaged.
    """
    ok = np.isfinite(x) if y is None else np.isfinite(x) & np.isfinite(y)
    noverlap = int(nperseg * WELCH_OVERLAP)
    step = nperseg - noverlap
    acc: FloatArray | None = None
    freq = np.fft.rfftfreq(nperseg, 1.0 / rate_hz)
    total = 0
    for a, b in _valid_runs(ok):
        if b - a < nperseg:
            continue
        n_seg = 1 + (b - a - nperseg) // step
        kw = dict(fs=rate_hz, window=WELCH_WINDOW, nperseg=nperseg, noverlap=noverlap)
        s = welch(x[a:b], **kw)[1] if y is None else csd(x[a:b], y[a:b], **kw)[1]
        acc = s * n_seg if acc is None else acc + s * n_seg
        total += n_seg
    if acc is None:
        return freq, np.full(len(freq), np.nan), 0
    return freq, acc / total, total


def _nperseg(test: TestData, i0: int, channel: str) -> int:
    """Segment length: WELCH_SEGMENT_S, or the longest gap-free stretch when shorter."""
    x = test.channel(channel)[i0:]
    runs = _valid_runs(np.isfinite(x))
    longest = max((b - a for a, b in runs), default=0)
    return max(2, min(int(round(WELCH_SEGMENT_S * test.rate_hz)), longest))


def _fundamental(t_s: FloatArray, x: FloatArray, freq_hz: float) -> tuple[float, float]:
    """Amplitude and phase of the fundamental at ``freq_hz`` (least squares with offset)."""
    w = 2.0 * math.pi * freq_hz
    ok = np.isfinite(x)
    basis = np.column_stack([np.cos(w * t_s[ok]), np.sin(w * t_s[ok]), np.ones(int(ok.sum()))])
    coef, *_ = np.linalg.lstsq(basis, x[ok], rcond=None)
    return float(np.hypot(coef[0], coef[1])), float(np.arctan2(coef[0], coef[1]))


def _lowpass(x: FloatArray, cutoff_hz: float, rate_hz: float) -> FloatArray:
    """Zero-phase 4th-order Butterworth low-pass (no lag: x, v and F stay aligned)."""
    sos = butter(4, min(cutoff_hz, 0.4 * rate_hz), fs=rate_hz, output="sos")
    return sosfiltfilt(sos, x)


def _pct(test: float | None, ref: float | None) -> float | None:
    if test is None or ref is None or not math.isfinite(test) or not ref:
        return None
    return 100.0 * (test / ref - 1.0)


def _output(test: TestData, name: str) -> FloatArray:
    """An output channel; the inertial mass acceleration derived from the rocker angle if not streamed."""
    if name == "inertial_acc" and name not in test.channels and "rocker_angle" in test.channels:
        return inertial_acc_from_rocker(test)
    return test.channel(name)


def inertial_acc_from_rocker(test: TestData, k_theta_rad_per_m: float | None = None) -> FloatArray:
    """Inertial mass acceleration from the rocker angle: ``d2(theta)/dt2 / k_theta`` [m/s^2].

    The angle is low-passed (zero phase, ``ROCKER_LOWPASS_HZ``) before the two central
    differences, which would otherwise amplify the sensor noise by ``(rate / pi)^2``.

    Parameters
    ----------
    test : TestData
    k_theta_rad_per_m : float, optional
        Rocker angle per absorber stroke (default: the actuator datasheet's).

    Raises
    ------
    RecordError
        No ``rocker_angle`` channel.
    """
    k = k_theta_rad_per_m if k_theta_rad_per_m is not None else load_datasheet().k_theta
    theta = _lowpass(test.channel("rocker_angle"), ROCKER_LOWPASS_HZ, test.rate_hz)
    dt = 1.0 / test.rate_hz
    return np.gradient(np.gradient(theta, dt), dt) / k


# -- analyses --------------------------------------------------------------------------------


def rms(test: TestData, settle_s: float | None = None, names: Sequence[str] = OUTPUTS) -> dict[str, float]:
    """RMS about zero of each output after ``settle_s`` (NaN gap samples left out).

    Parameters
    ----------
    test : TestData
    settle_s : float, optional
        Time skipped [s]; default ``test.settle_s()``.
    names : sequence of str
        Outputs.

    Raises
    ------
    RecordError
        A channel is missing, or the settling time covers the whole record.
    """
    i0 = _start_index(test, test.settle_s() if settle_s is None else settle_s)
    out = {}
    for n in names:
        x = _output(test, n)[i0:]
        out[n] = float(np.sqrt(np.nanmean(x ** 2)))
    return out


def spectra(test: TestData, settle_s: float | None = None, names: Sequence[str] = OUTPUTS) -> Spectra:
    """Welch PSDs of the outputs after ``settle_s`` (settings: module constants).

    Raises
    ------
    RecordError
        A channel is missing, or nothing is left after the settling time.
    """
    i0 = _start_index(test, test.settle_s() if settle_s is None else settle_s)
    nperseg = _nperseg(test, i0, names[0])
    psd: dict[str, FloatArray] = {}
    freq, segments = np.zeros(0), 0
    for n in names:
        freq, p, seg = _welch_runs(_output(test, n)[i0:], None, test.rate_hz, nperseg)
        psd[n] = p.real
        segments = max(segments, seg)
    return Spectra(freq, psd, test.rate_hz / nperseg, nperseg, segments)


def _log_smooth(freq_hz: FloatArray, values: FloatArray, band_hz: tuple[float, float]
                ) -> tuple[FloatArray, FloatArray]:
    lo, hi = band_hz
    n = max(8, int(math.ceil(math.log2(hi / lo) * KEY_GRID_POINTS_PER_OCTAVE)) + 1)
    grid = np.geomspace(lo, hi, n)
    keep = (freq_hz > 0) & np.isfinite(values) & (values > 0)
    logv = np.interp(np.log(grid), np.log(freq_hz[keep]), np.log(values[keep]))
    sigma = KEY_SMOOTHING_OCTAVES * KEY_GRID_POINTS_PER_OCTAVE
    return grid, np.exp(gaussian_filter1d(logv, sigma, mode="nearest"))


def _paired(grid: FloatArray, curve: FloatArray, theory_hz: Sequence[float]) -> tuple[float | None, ...]:
    out: list[float | None] = []
    for f in theory_hz:
        m = (grid >= f / MODE_PAIRING_FACTOR) & (grid <= f * MODE_PAIRING_FACTOR)
        peaks = fr.peak_frequencies(grid[m], curve[m], count=1) if m.sum() >= 5 else []
        out.append(peaks[0] if peaks else None)
    return tuple(out)


def excited_band_hz(freq_hz: FloatArray, exciter_velocity_psd: FloatArray) -> tuple[float, float]:
    """The part of ``KEY_BAND_HZ`` the exciter excites [Hz].

    The band ends at the last bin whose exciter velocity PSD reaches ``EXCITED_FRACTION``
    of its 90th percentile over ``KEY_BAND_HZ``: a percentile, not the median, because a
    slow road may excite only the lowest quarter of the band (F 20 km/h: up to 15.7 Hz);
    the last strong bin, not the first weak one, because a one-segment estimate has deep
    random notches inside the band.
    """
    lo, hi = KEY_BAND_HZ
    inside = (freq_hz >= lo) & (freq_hz <= hi) & np.isfinite(exciter_velocity_psd)
    if not inside.any():
        return lo, hi
    level = float(np.percentile(exciter_velocity_psd[inside], 90))
    strong = np.flatnonzero(inside & (exciter_velocity_psd >= EXCITED_FRACTION * level))
    top = float(freq_hz[strong[-1]]) if strong.size else hi
    return lo, max(min(top, hi), 2.0 * lo)


def key_frequencies(test: TestData, params: SuspensionParameters | None = None, settle_s: float | None = None
                    ) -> KeyFrequencies:
    """First and second main frequencies of a road test against theory (see the module docstring).

    Parameters
    ----------
    test : TestData
        Needs ``sprung_acc`` and ``exciter_disp``.
    params : SuspensionParameters, optional
        For the theory (default: the shipped parameters).
    settle_s : float, optional
        Time skipped [s]; default ``test.settle_s()``.

    Raises
    ------
    RecordError
        A channel is missing, or nothing is left after the settling time.
    """
    p = params or load_parameters()
    i0 = _start_index(test, test.settle_s() if settle_s is None else settle_s)
    y = test.channel("sprung_acc")[i0:]
    v = np.gradient(test.channel("exciter_disp"), 1.0 / test.rate_hz)[i0:]
    nperseg = _nperseg(test, i0, "sprung_acc")
    freq, gvv, _ = _welch_runs(v, None, test.rate_hz, nperseg)
    _, gvy, _ = _welch_runs(v, y, test.rate_hz, nperseg)
    _, gyy, _ = _welch_runs(y, None, test.rate_hz, nperseg)
    band = excited_band_hz(freq, gvv.real)
    h2 = np.abs(gvy / np.where(gvv.real > 0, gvv.real, np.nan)) ** 2
    grid, trans = _log_smooth(freq, h2, band)
    _, psd_s = _log_smooth(freq, gyy.real, band)
    theory = tuple(fr.main_frequencies(p, test.configuration))
    test_hz = _paired(grid, trans, theory)
    return KeyFrequencies(test_hz, theory, tuple(_pct(a, b) for a, b in zip(test_hz, theory)),
                          _paired(grid, psd_s, theory), tuple(fr.peak_frequencies(grid, psd_s)),
                          tuple(fr.peak_frequencies(grid, trans)), band, test.rate_hz / nperseg, grid, trans, psd_s)


def _analysed_cycles(test: TestData, i0: int, freq_hz: float, max_cycles: int | None = None) -> tuple[int, int]:
    """Start index and count of the last whole cycles after ``i0``."""
    per = test.rate_hz / freq_hz
    cycles = int((test.n_samples - i0) // per)
    if cycles < 1:
        raise RecordError(f"{test.name}: less than one cycle at {freq_hz:g} Hz after the settling time")
    if max_cycles is not None:
        cycles = min(cycles, max_cycles)
    return test.n_samples - int(round(cycles * per)), cycles


def force_loop(test: TestData, settle_s: float | None = None, max_cycles: int = 3) -> ForceLoop:
    """Absorber force against travel over the last whole cycles (at most ``max_cycles``).

    Travel is the streamed ``deflection`` (``zs - zu``), or the rocker angle over k_theta
    when it is not streamed (then the absorber stroke, equal to the travel without SBDS).

    Raises
    ------
    RecordError
        Missing channels or ``frequency_hz`` in meta, or less than one cycle recorded.
    """
    if "frequency_hz" not in test.meta:
        raise RecordError(f"{test.name}: meta has no frequency_hz for the force-displacement loop")
    f = float(test.meta["frequency_hz"])
    i0 = _start_index(test, test.settle_s() if settle_s is None else settle_s)
    start, cycles = _analysed_cycles(test, i0, f, max_cycles)
    if "deflection" in test.channels:
        x = test.channel("deflection")[start:]
    else:
        x = test.channel("rocker_angle")[start:] / load_datasheet().k_theta
    force = test.channel("absorber_force")[start:]
    # Close the loop on the first sample of the next cycle, as near as the record allows.
    energy = float(np.trapezoid(force, x)) / cycles
    t = test.t_s[start:]
    xa, _ = _fundamental(t, x, f)
    fa, _ = _fundamental(t, force, f)
    c_eq = energy / (math.pi * 2.0 * math.pi * f * xa ** 2) if xa > 0 else float("nan")
    return ForceLoop(x, force, cycles, f, xa, fa, energy, c_eq)


def identify_buffer(test: TestData, buffer: BufferSpecimen | None = None,
                    params: SuspensionParameters | None = None, settle_s: float | None = None
                    ) -> BufferIdentification:
    """Stiffness and damping of the SBDS buffer by least squares on ``F = k x + c v + F0``.

    Displacement and force are low-passed with zero phase at ``BUFFER_LOWPASS_HARMONICS``
    times the drive frequency; the velocity is the central difference of the filtered
    displacement. The plate mass ``mb`` cannot be separated from ``k`` at one frequency:
    it biases ``k`` by ``-mb w^2`` (39 N/m at 1 Hz with the shipped 1 kg, 1e-4 of kb).

    Raises
    ------
    RecordError
        Missing ``buffer_disp``/``buffer_force`` or ``frequency_hz``, or too short a record.
    """
    b = buffer or load_buffer()
    p = params or load_parameters()
    f = float(test.meta.get("frequency_hz", 1.0))
    i0 = _start_index(test, test.settle_s() if settle_s is None else settle_s)
    cutoff = BUFFER_LOWPASS_HARMONICS * f
    x_all, f_all = test.channel("buffer_disp").copy(), test.channel("buffer_force").copy()
    if not (np.all(np.isfinite(x_all)) and np.all(np.isfinite(f_all))):
        # The filter cannot run across a gap: fill it linearly (the gap is listed in the report).
        t = test.t_s
        for arr in (x_all, f_all):
            bad = ~np.isfinite(arr)
            arr[bad] = np.interp(t[bad], t[~bad], arr[~bad])
    x = _lowpass(x_all, cutoff, test.rate_hz)
    force = _lowpass(f_all, cutoff, test.rate_hz)
    v = np.gradient(x, 1.0 / test.rate_hz)
    edge = int(round(test.rate_hz * 2.0 / cutoff))  # filter end transient
    sl = slice(i0, max(i0 + 3, test.n_samples - edge))
    a = np.column_stack([x[sl], v[sl], np.ones(sl.stop - sl.start)])
    coef, *_ = np.linalg.lstsq(a, force[sl], rcond=None)
    k, c, f0 = (float(q) for q in coef)
    resid = force[sl] - a @ coef
    return BufferIdentification(k, c, f0, b.hb, b.hb * k, b.hb * c, b.kb, b.cb, 100.0 * (k / b.kb - 1.0),
                                100.0 * (c / b.cb - 1.0) if b.cb else float("nan"), p.kh, p.ch,
                                float(np.sqrt(np.mean(resid ** 2))), (sl.stop - sl.start) * f / test.rate_hz)


def _duty_segments(test: TestData, settle_s: float) -> list[tuple[float, float, float]]:
    """(analyse_from_s, t_end_s, duty) of each constant-duty stretch."""
    sched = test.meta.get("duty_schedule")
    if sched:
        return [(float(s[3]), float(s[1]), float(s[2])) for s in sched]
    if "duty" in test.channels:
        d = test.channel("duty")
        runs = np.flatnonzero(np.diff(d) != 0) + 1
        edges = np.concatenate([[0], runs, [len(d)]])
        hold = float(test.meta.get("settle_s_per_point", 0.0))
        return [(max(a / test.rate_hz + hold, settle_s), b / test.rate_hz, float(d[a]))
                for a, b in zip(edges[:-1], edges[1:]) if b / test.rate_hz > settle_s]
    duty = test.meta.get("duty")
    if isinstance(duty, (int, float)):
        return [(settle_s, test.duration_s, float(duty))]
    raise RecordError(f"{test.name}: no duty schedule (meta duty_schedule), duty channel or meta duty")


def duty_sweep(test: TestData, model: ActuatorModel | None = None, settle_s: float | None = None
               ) -> DutySweepResult:
    """Damping per duty: in-phase absorber force over velocity, against the controller's model.

    Per stretch, least squares on ``F = c v + m dv/dt + F0``: over whole cycles of a sine
    the inertial and offset terms are orthogonal to v, so ``c`` is the in-phase force's
    fundamental over the velocity amplitude (the describing function of a dead zone
    included).

    Duty information, first found: ``meta['duty_schedule']`` (rows ``(t_start_s, t_end_s,
    duty, analyse_from_s)``, as :meth:`bench.protocols.DutySweep.meta` records them), a
    ``duty`` channel (each constant stretch, skipping ``meta['settle_s_per_point']`` after
    each change), or one scalar ``meta['duty']`` for the whole record after settling.
    The mode is ``meta['mode']`` (a Mode name; default ENERGY).

    Raises
    ------
    RecordError
        Missing ``absorber_velocity``/``absorber_force``, duty information, or an unknown mode.
    """
    m = model or load_actuator_model()
    s0 = test.settle_s() if settle_s is None else settle_s
    v_all, f_all = test.channel("absorber_velocity"), test.channel("absorber_force")
    dvdt = np.gradient(v_all, 1.0 / test.rate_hz)
    mode_name = str(test.meta.get("mode", "ENERGY"))
    if mode_name not in Mode.__members__:
        raise RecordError(f"{test.name}: meta mode {mode_name!r} unknown; allowed: {', '.join(Mode.__members__)}")
    mode = Mode[mode_name]
    duties, measured, amp = [], [], []
    for t0, t1, duty in _duty_segments(test, s0):
        sl = slice(int(round(t0 * test.rate_hz)), min(int(round(t1 * test.rate_hz)), test.n_samples))
        v, fc, a = v_all[sl], f_all[sl], dvdt[sl]
        ok = np.isfinite(v) & np.isfinite(fc) & np.isfinite(a)
        if ok.sum() < 10:
            continue
        basis = np.column_stack([v[ok], a[ok], np.ones(int(ok.sum()))])
        coef, *_ = np.linalg.lstsq(basis, fc[ok], rcond=None)
        duties.append(duty)
        measured.append(float(coef[0]))
        amp.append(float(np.sqrt(2.0 * np.mean(v[ok] ** 2))))
    d = np.asarray(duties)
    model_c = np.asarray(m.damping_n_s_per_m(d, mode), dtype=float)
    meas = np.asarray(measured)
    return DutySweepResult(d, meas, model_c, 100.0 * (meas / model_c - 1.0), np.asarray(amp), mode.name)


def frequency_point(test: TestData, params: SuspensionParameters | None = None, settle_s: float | None = None
                    ) -> FrequencyPointResult:
    """Fundamental amplitudes of the outputs at a sine point against ``|H(f)| V``.

    Theory uses the measured exciter velocity amplitude V; with the SBDS, where the
    predicted deformation ``|H_zh-zu| V`` exceeds the stroke Mh, the probability method
    (PHYSICS.md) mixes in the original suspension's amplitudes.

    Raises
    ------
    RecordError
        Missing channels or ``frequency_hz``, or less than one cycle after settling.
    """
    p = params or load_parameters()
    if "frequency_hz" not in test.meta:
        raise RecordError(f"{test.name}: meta has no frequency_hz")
    f = float(test.meta["frequency_hz"])
    i0 = _start_index(test, test.settle_s() if settle_s is None else settle_s)
    start, cycles = _analysed_cycles(test, i0, f)
    t = test.t_s[start:]
    zr_amp, _ = _fundamental(t, test.channel("exciter_disp")[start:], f)
    v_amp = 2.0 * math.pi * f * zr_amp
    names = list(OUTPUTS) + (["sbds_deformation"] if test.configuration == "sbds" else [])
    names = [n for n in names if n in test.channels or n == "inertial_acc"]
    amp = {n: _fundamental(t, _output(test, n)[start:], f)[0] for n in names}
    net = build_network(p, test.configuration)
    resp = fr.frequency_response(net, np.array([f]), names)
    theory = {n: float(abs(resp[n][0])) * v_amp for n in names}
    prob = 1.0
    nodes = fr.node_response(net, np.array([f]))
    trans_theory = float(abs(nodes["s"][0] / nodes["r"][0]))
    if test.configuration == "sbds":
        prob = float(fr.stroke_probability(resp["sbds_deformation"], p.Mh, v_amp)[0])
        if prob < 1.0:
            orig_net = build_network(p, "original")
            orig = fr.frequency_response(orig_net, np.array([f]), [n for n in names if n != "sbds_deformation"])
            for n, r in orig.items():
                theory[n] = prob * theory[n] + (1.0 - prob) * float(abs(r[0])) * v_amp
            on = fr.node_response(orig_net, np.array([f]))
            trans_theory = prob * trans_theory + (1.0 - prob) * float(abs(on["s"][0] / on["r"][0]))
    zs_amp, _ = _fundamental(t, test.channel("sprung_disp")[start:], f)
    trans = zs_amp / zr_amp if zr_amp > 0 else float("nan")
    err = {n: _pct(amp[n], theory[n]) for n in names}
    return FrequencyPointResult(f, v_amp, amp, theory, {k: v for k, v in err.items() if v is not None}, trans,
                                trans_theory, _pct(trans, trans_theory) or float("nan"), prob, float(cycles))


#: Protocols whose recordings have the suspension's outputs (RMS, spectra).
SUSPENSION_PROTOCOLS: tuple[str, ...] = ("force_displacement", "frequency_point", "random_road", "replay")


def analyse(test: TestData, params: SuspensionParameters | None = None, *, settle_s: float | None = None,
            buffer: BufferSpecimen | None = None, model: ActuatorModel | None = None) -> TestAnalysis:
    """Run every analysis that applies to the test's protocol.

    Parameters
    ----------
    test : TestData
    params : SuspensionParameters, optional
        Theory parameters (default: shipped).
    settle_s : float, optional
        Time skipped [s]; default ``test.settle_s()``.
    buffer : BufferSpecimen, optional
        Shipped buffer values to compare the identification with (default: ``buffer.toml``).
    model : ActuatorModel, optional
        Damping model for the duty sweep (default: the controller's).

    Raises
    ------
    RecordError
        A channel the protocol needs is missing, or nothing is left after settling.
    """
    p = params or load_parameters()
    s = test.settle_s() if settle_s is None else float(settle_s)
    out = TestAnalysis(test.name, test.protocol, test.configuration, test.meta, s, gaps=list(test.gaps),
                       faults=list(test.faults))
    if test.protocol in SUSPENSION_PROTOCOLS:
        out.rms = rms(test, s)
    if test.protocol in ("random_road", "replay"):
        out.spectra = spectra(test, s)
        out.key_frequencies = key_frequencies(test, p, s)
        if out.spectra.segments < 2:
            out.notes.append(f"{test.name}: record after settling shorter than two {WELCH_SEGMENT_S:g} s segments; "
                             f"PSD resolution {out.spectra.resolution_hz:.3g} Hz, one segment (no averaging)")
    if test.protocol == "force_displacement":
        out.loop = force_loop(test, s)
    if test.protocol == "frequency_point":
        out.frequency_point = frequency_point(test, p, s)
    if test.protocol == "sbds_characterisation":
        out.identified = identify_buffer(test, buffer, p, s)
    if test.protocol == "duty_sweep":
        out.duty_sweep = duty_sweep(test, model, s)
    if test.gaps:
        out.notes.append(f"{test.name}: {len(test.gaps)} DAQ gap(s); gap samples are left out of RMS and spectra")
    return out


def analyse_all(tests: Sequence[TestData], params: SuspensionParameters | None = None) -> list[TestAnalysis]:
    """:func:`analyse` every test with the same parameters."""
    p = params or load_parameters()
    return [analyse(t, p) for t in tests]


# -- results.json ------------------------------------------------------------------------------


def _num(x: Any) -> float | None:
    """A JSON number, or None for missing, NaN and inf (JSON has no NaN)."""
    if x is None:
        return None
    v = float(x)
    return v if math.isfinite(v) else None


def result_entry(a: TestAnalysis) -> dict[str, Any]:
    """One entry of ``results.json`` (the schema of :func:`results_json`)."""
    meta = a.meta
    entry: dict[str, Any] = {"name": a.name, "protocol": a.protocol, "configuration": a.configuration}
    if "frequency_hz" in meta and a.protocol != "random_road":
        entry["frequency_hz"] = _num(meta["frequency_hz"])
    if a.protocol == "random_road":
        entry["road"] = str(meta.get("road"))
        entry["speed_kmh"] = _num(meta.get("speed_kmh"))
    if a.rms:
        entry["rms"] = {k: _num(a.rms.get(k)) for k in OUTPUTS}
    if a.key_frequencies is not None:
        kf = a.key_frequencies
        entry["key_frequencies_hz"] = {"test": [_num(f) for f in kf.test_hz], "theory": [_num(f) for f in kf.theory_hz]}
        entry["key_frequencies_error_pct"] = [_num(e) for e in kf.error_pct]
        entry["key_frequencies_psd_hz"] = [_num(f) for f in kf.psd_paired_hz]
        entry["psd_resolution_hz"] = _num(kf.resolution_hz)
    if a.identified is not None:
        ib = a.identified
        entry["identified"] = {"k_n_per_m": _num(ib.k_n_per_m), "c_ns_per_m": _num(ib.c_ns_per_m)}
        entry["identified_suspension"] = {"hb": _num(ib.hb), "k_n_per_m": _num(ib.k_suspension_n_per_m),
                                          "c_ns_per_m": _num(ib.c_suspension_ns_per_m),
                                          "k_error_pct": _num(ib.k_error_pct), "c_error_pct": _num(ib.c_error_pct)}
    if a.loop is not None:
        lp = a.loop
        entry["force_loop"] = {"energy_per_cycle_j": _num(lp.energy_per_cycle_j),
                               "equivalent_damping_n_s_per_m": _num(lp.equivalent_damping_n_s_per_m),
                               "travel_amplitude_m": _num(lp.travel_amplitude_m),
                               "force_amplitude_n": _num(lp.force_amplitude_n), "cycles": lp.cycles}
    if a.frequency_point is not None:
        fp = a.frequency_point
        entry["frequency_point"] = {"amplitude": {k: _num(v) for k, v in fp.amplitude.items()},
                                    "theory": {k: _num(v) for k, v in fp.theory.items()},
                                    "error_pct": {k: _num(v) for k, v in fp.error_pct.items()},
                                    "transmissibility": _num(fp.transmissibility),
                                    "transmissibility_theory": _num(fp.transmissibility_theory),
                                    "stroke_probability": _num(fp.stroke_probability)}
    if a.duty_sweep is not None:
        ds = a.duty_sweep
        entry["duty_sweep"] = {"duty": [_num(x) for x in ds.duty], "measured_n_s_per_m": [_num(x) for x in
                                                                                        ds.measured_n_s_per_m],
                               "model_n_s_per_m": [_num(x) for x in ds.model_n_s_per_m],
                               "error_pct": [_num(x) for x in ds.error_pct], "mode": ds.mode}
    entry["settle_s"] = _num(a.settle_s)
    entry["gaps"] = [[_num(g0), _num(g1)] for g0, g1 in a.gaps]
    entry["faults"] = list(a.faults)
    return entry


def results_json(tests: Sequence[TestAnalysis | TestData], params: SuspensionParameters | None = None
                 ) -> dict[str, Any]:
    """The run's results in the ``results.json`` schema.

    ``{"tests": [{"name", "protocol", "configuration", "frequency_hz", "road", "speed_kmh",
    "rms": {sprung_acc, dynamic_load, deflection, inertial_acc, absorber_force},
    "key_frequencies_hz": {"test": [f1, f2], "theory": [f1, f2]},
    "identified": {"k_n_per_m", "c_ns_per_m"}}]}``; fields that do not apply are left out,
    a key frequency not found is null, and further results stand under additional keys
    (``key_frequencies_error_pct``, ``identified_suspension``, ``force_loop``,
    ``frequency_point``, ``duty_sweep``, ``settle_s``, ``gaps``, ``faults``).

    Parameters
    ----------
    tests : sequence of TestAnalysis or TestData
        Analyses (recordings are analysed first with ``params``).
    params : SuspensionParameters, optional
        Theory parameters for recordings given unanalysed.
    """
    p = params
    out = []
    for t in tests:
        if isinstance(t, TestData):
            p = p or load_parameters()
            t = analyse(t, p)
        out.append(result_entry(t))
    return {"tests": out}


# -- synthesized recordings ----------------------------------------------------------------------


def _noisy(channels: dict[str, FloatArray], seed: int) -> None:
    rng = np.random.default_rng(seed)
    for name, sigma in SYNTH_NOISE_RMS.items():
        if name in channels:
            channels[name] = channels[name] + rng.normal(0.0, sigma, len(channels[name]))


def synthesize_test_data(protocol: str, configuration: str = "sbds", **meta: Any) -> TestData:
    """A recording of the shape the HIL produces, built straight from the firmware_sim physics.

    Suspension protocols run :func:`~firmware_sim.physics.timedomain.simulate` (end stops
    included) with the absorber damping fixed at the parameters' ``cs``; the channels are
    derived from the simulated nodes: ``exciter_force = ku (zr - zu) + cu (vr - vu)``
    (compression positive), ``rocker_angle = k_theta`` times the absorber stroke,
    ``motor_current``/``motor_voltage`` from the actuator circuit in ENERGY mode at the duty
    the controller's model gives for ``cs``. The characterisation is the buffer alone under
    prescribed displacement: ``F = kb x + cb v + mb a`` (``buffer.toml``). The duty sweep
    excites the actuator circuit with the wheel's sine velocity at each scheduled duty;
    ``absorber_force`` adds the inertial force ``mr dv/dt``.

    Parameters
    ----------
    protocol : str
        A protocol name.
    configuration : {'sbds', 'original'}
    **meta
        Protocol parameters (validated as in a campaign), anything else to record in meta,
        and three controls that are not recorded: ``params`` (SuspensionParameters),
        ``noise`` (bool: add ``SYNTH_NOISE_RMS`` sensor noise), ``noise_seed`` (int).

    Returns
    -------
    TestData

    Raises
    ------
    ConfigError
        Unknown protocol, a parameter out of range, a configuration the protocol does not allow.
    """
    cls = protocol_class(protocol)
    params: SuspensionParameters = meta.pop("params", None) or load_parameters()
    noise = bool(meta.pop("noise", False))
    noise_seed = int(meta.pop("noise_seed", 0))
    rate = float(meta.pop("rate_hz", DAQ_RATE_HZ))
    name = meta.pop("name", None)
    fields = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    proto = from_mapping(cls, {k: v for k, v in meta.items() if k in fields}, prefix=protocol)
    extra = {k: v for k, v in meta.items() if k not in fields}
    drive = proto.drive(params, configuration=configuration, rate_hz=rate)
    dt = 1.0 / rate
    zr = drive.zr_m
    ds = load_datasheet()
    info: dict[str, Any] = {}
    if protocol == "sbds_characterisation":
        channels = _buffer_channels(zr, dt, load_buffer())
    elif protocol == "duty_sweep":
        channels = _duty_channels(zr, dt, drive, ds, params)
    else:
        channels, info = _suspension_channels(zr, dt, params, configuration, drive, ds)
    if noise:
        _noisy(channels, noise_seed)
    record = {**proto.meta(), **info, "configuration": configuration, "control_law": "fixed",
              "damping_n_s_per_m": params.cs, "settle_s": drive.settle_s, "duration_s": drive.duration_s,
              "rate_hz": rate, "synthesized": True, "noise": noise, **extra}
    return TestData(str(name or f"{proto.label()}_{configuration}"), protocol, configuration, record, rate, channels)


def _buffer_channels(x: FloatArray, dt: float, b: BufferSpecimen) -> dict[str, FloatArray]:
    v = np.gradient(x, dt, edge_order=2)
    a = np.gradient(v, dt, edge_order=2)
    force = b.kb * x + b.cb * v + b.mb * a
    return {"buffer_disp": x.copy(), "buffer_force": force, "exciter_disp": x.copy(), "exciter_force": force.copy()}


def _duty_channels(zr: FloatArray, dt: float, drive: Any, ds: Datasheet, params: SuspensionParameters
                   ) -> dict[str, FloatArray]:
    v = np.gradient(zr, dt, edge_order=2)
    force = np.zeros_like(v)
    duty = np.zeros_like(v)
    edges = [0] + [min(int(round(s.t_end_s / dt)), len(v)) for s in drive.duty_schedule]
    edges[-1] = len(v)
    for seg, (a, b) in zip(drive.duty_schedule, zip(edges[:-1], edges[1:])):
        # The averaged circuit is memoryless: one actuator per stretch is the same as one commanded.
        act = Actuator(ds, mode=Mode.ENERGY, duty=seg.duty)
        force[a:b] = act.run(v[a:b], dt).force_n
        duty[a:b] = seg.duty
    force += params.mr * np.gradient(v, dt, edge_order=2)
    return {"absorber_velocity": v, "absorber_force": force, "duty": duty, "exciter_disp": zr.copy()}


def _suspension_channels(zr: FloatArray, dt: float, params: SuspensionParameters, configuration: str, drive: Any,
                         ds: Datasheet) -> tuple[dict[str, FloatArray], dict[str, Any]]:
    rig = drive.rig
    plant = Plant.from_parameters(params, configuration, dt, sprung_fixed=rig.sprung_fixed,
                                  torsion_bar=rig.torsion_bar)
    res = simulate(plant, zr)
    ch = res.channels
    zeros = np.zeros_like(zr)

    def node(name: str, kind: str) -> FloatArray:
        return ch.get(f"{kind}_{name}", zeros) if name != GROUND else zeros

    upper, lower = plant.net.absorber
    stroke = node(upper, "z") - node(lower, "z")
    v_rel = node(upper, "v") - node(lower, "v")
    duty = float(load_actuator_model().duty_for_damping(params.cs).duty)
    act = Actuator(ds, mode=Mode.ENERGY, duty=duty).run(v_rel, dt)
    channels = {
        "sprung_acc": ch["sprung_acc"], "sprung_disp": node("s", "z"), "exciter_disp": zr.copy(),
        "exciter_force": params.ku * (zr - ch["z_u"]) + params.cu * (ch["vr"] - ch["v_u"]),
        "rocker_angle": ds.k_theta * stroke, "motor_current": np.asarray(act.current_a, dtype=float),
        "motor_voltage": np.asarray(act.dc_link_voltage_v, dtype=float),
        "dynamic_load": ch["dynamic_load"], "deflection": ch["deflection"], "inertial_acc": ch["inertial_acc"],
        "absorber_force": ch["absorber_force"], "sbds_deformation": ch.get("sbds_deformation", zeros),
    }
    return channels, {"duty": duty, "stop_engagements": res.stop_engagements}


__all__ = ["BufferIdentification", "DutySweepResult", "ForceLoop", "FrequencyPointResult", "KeyFrequencies",
           "OUTPUTS", "Spectra", "TestAnalysis", "TestData", "analyse", "analyse_all", "duty_sweep",
           "excited_band_hz", "force_loop", "frequency_point", "identify_buffer", "inertial_acc_from_rocker",
           "key_frequencies", "result_entry", "results_json", "rms", "spectra", "synthesize_test_data"]
