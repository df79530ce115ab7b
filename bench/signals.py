"""Signal helpers the procedures' analyses share: RMS, Welch spectra over gap-free runs, fundamentals.

Every helper reads a :class:`~bench.testdata.TestData` after its settling time and leaves
NaN samples (DAQ gaps) out. Spectra use ``scipy.signal.welch``/``csd`` on each gap-free
run with a common segment length and average the runs by their segment counts; a record
shorter than one ``WELCH_SEGMENT_S`` segment gets one segment of its longest gap-free run.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
from scipy.signal import butter, csd, sosfiltfilt, welch

from bench.testdata import FloatArray, TestData
from controller.damping import load_actuator_model
from protocols.errors import RecordError

#: Outputs whose RMS every test on the suspension reports (PHYSICS.md "Outputs").
OUTPUTS: tuple[str, ...] = ("sprung_acc", "dynamic_load", "deflection", "inertial_acc", "absorber_force")

#: Welch segment length [s] (tuned: 0.2 Hz resolution; on a 20 s road with ~2 s of settling,
#: 6 averages; longer segments gave larger key-frequency errors, see the README's benchmarks).
WELCH_SEGMENT_S = 5.0
#: Welch segment overlap (fraction; assumed: 50 %, near-optimal for the Hann window).
WELCH_OVERLAP = 0.5
#: Welch window (assumed).
WELCH_WINDOW = "hann"

#: Zero-phase low-pass before differentiating the rocker angle twice [Hz] (assumed: ten
#: times the SBDS wheel-hop mode, far below the DAQ's Nyquist frequency).
ROCKER_LOWPASS_HZ = 200.0


@dataclasses.dataclass(frozen=True)
class Spectra:
    """One-sided Welch PSDs of a test's outputs.

    Attributes
    ----------
    freq_hz : ndarray
        Frequency grid [Hz].
    psd : dict
        Channel -> PSD [unit^2/Hz].
    resolution_hz : float
        Bin spacing, 1 / segment length.
    nperseg : int
        Segment length [samples].
    segments : int
        Segments averaged.
    window : str
        Window of each segment.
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


def start_index(test: TestData, settle_s: float | None) -> int:
    """First sample after ``settle_s`` (default: the test's own settling time).

    Raises
    ------
    RecordError
        Nothing is left after the settling time.
    """
    s = test.settle_s() if settle_s is None else settle_s
    i0 = int(round(s * test.rate_hz))
    if i0 >= test.n_samples:
        raise RecordError(f"{test.name}: settle time {s:g} s is not shorter than the "
                          f"{test.duration_s:g} s recorded; nothing to analyse")
    return i0


def _valid_runs(mask: npt.NDArray[np.bool_]) -> list[tuple[int, int]]:
    """Half-open (start, end) index runs where ``mask`` is True."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


def welch_runs(x: FloatArray, y: FloatArray | None, rate_hz: float, nperseg: int
               ) -> tuple[FloatArray, FloatArray, int]:
    """Welch (cross) spectrum averaged over the NaN-free runs of ``x`` (and ``y``).

    Returns
    -------
    tuple
        The frequency grid, the spectrum (NaN where no run holds a segment) and the
        number of segments averaged.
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


def segment_length(test: TestData, i0: int, channel: str) -> int:
    """Welch segment length [samples]: WELCH_SEGMENT_S, or the longest gap-free stretch when shorter."""
    x = test.channel(channel)[i0:]
    longest = max((b - a for a, b in _valid_runs(np.isfinite(x))), default=0)
    return max(2, min(int(round(WELCH_SEGMENT_S * test.rate_hz)), longest))


def fundamental(t_s: FloatArray, x: FloatArray, freq_hz: float) -> tuple[float, float]:
    """Amplitude and phase of the fundamental at ``freq_hz`` (least squares with offset)."""
    w = 2.0 * math.pi * freq_hz
    ok = np.isfinite(x)
    basis = np.column_stack([np.cos(w * t_s[ok]), np.sin(w * t_s[ok]), np.ones(int(ok.sum()))])
    coef, *_ = np.linalg.lstsq(basis, x[ok], rcond=None)
    return float(np.hypot(coef[0], coef[1])), float(np.arctan2(coef[0], coef[1]))


def lowpass(x: FloatArray, cutoff_hz: float, rate_hz: float) -> FloatArray:
    """Zero-phase 4th-order Butterworth low-pass (no lag: x, v and F stay aligned)."""
    sos = butter(4, min(cutoff_hz, 0.4 * rate_hz), fs=rate_hz, output="sos")
    return sosfiltfilt(sos, x)


def error_pct(test: float | None, ref: float | None) -> float | None:
    """``100 (test / ref - 1)``; None where either is missing, ``test`` is not finite or ``ref`` is 0."""
    if test is None or ref is None or not math.isfinite(test) or not ref:
        return None
    return 100.0 * (test / ref - 1.0)


def analysed_cycles(test: TestData, i0: int, freq_hz: float, max_cycles: int | None = None) -> tuple[int, int]:
    """Start index and count of the last whole cycles after ``i0``.

    Raises
    ------
    RecordError
        Less than one cycle after ``i0``.
    """
    per = test.rate_hz / freq_hz
    cycles = int((test.n_samples - i0) // per)
    if cycles < 1:
        raise RecordError(f"{test.name}: less than one cycle at {freq_hz:g} Hz after the settling time")
    if max_cycles is not None:
        cycles = min(cycles, max_cycles)
    return test.n_samples - int(round(cycles * per)), cycles


def output(test: TestData, name: str) -> FloatArray:
    """An output channel; the inertial mass acceleration derived from the rocker angle if not streamed.

    Raises
    ------
    RecordError
        The recording has neither the channel nor what it is derived from.
    """
    if name == "inertial_acc" and name not in test.channels and "rocker_angle" in test.channels:
        return inertial_acc_from_rocker(test)
    return test.channel(name)


def k_theta_rad_per_m() -> float:
    """Rocker angle per absorber stroke [rad/m], as the controller's actuator model states it."""
    return load_actuator_model().k_theta


def inertial_acc_from_rocker(test: TestData, k_theta: float | None = None) -> FloatArray:
    """Inertial mass acceleration from the rocker angle: ``d2(theta)/dt2 / k_theta`` [m/s^2].

    The angle is low-passed (zero phase, ``ROCKER_LOWPASS_HZ``) before the two central
    differences, which would otherwise amplify the sensor noise by ``(rate / pi)^2``.

    Parameters
    ----------
    test : TestData
    k_theta : float, optional
        Rocker angle per absorber stroke [rad/m] (default: :func:`k_theta_rad_per_m`).

    Raises
    ------
    RecordError
        No ``rocker_angle`` channel.
    """
    k = k_theta if k_theta is not None else k_theta_rad_per_m()
    theta = lowpass(test.channel("rocker_angle"), ROCKER_LOWPASS_HZ, test.rate_hz)
    dt = 1.0 / test.rate_hz
    return np.gradient(np.gradient(theta, dt), dt) / k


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
    i0 = start_index(test, settle_s)
    out = {}
    for n in names:
        x = output(test, n)[i0:]
        out[n] = float(np.sqrt(np.nanmean(x ** 2)))
    return out


def spectra(test: TestData, settle_s: float | None = None, names: Sequence[str] = OUTPUTS) -> Spectra:
    """Welch PSDs of the outputs after ``settle_s`` (settings: module constants).

    Raises
    ------
    RecordError
        A channel is missing, or nothing is left after the settling time.
    """
    i0 = start_index(test, settle_s)
    nperseg = segment_length(test, i0, names[0])
    psd: dict[str, FloatArray] = {}
    freq, segments = np.zeros(0), 0
    for n in names:
        freq, p, seg = welch_runs(output(test, n)[i0:], None, test.rate_hz, nperseg)
        psd[n] = p.real
        segments = max(segments, seg)
    return Spectra(freq, psd, test.rate_hz / nperseg, nperseg, segments)


__all__ = ["OUTPUTS", "ROCKER_LOWPASS_HZ", "Spectra", "WELCH_OVERLAP", "WELCH_SEGMENT_S", "WELCH_WINDOW",
           "analysed_cycles", "error_pct", "fundamental", "inertial_acc_from_rocker", "k_theta_rad_per_m",
           "lowpass", "output", "rms", "segment_length", "spectra", "start_index", "welch_runs"]
