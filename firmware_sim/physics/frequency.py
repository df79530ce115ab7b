"""Frequency domain: responses per unit road velocity, probability method, key figures.

Every response is solved from the network's complex dynamic stiffness matrix
(PHYSICS.md "Frequency response"); nothing is a hand-expanded polynomial.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import numpy as np

from firmware_sim.physics.network import ROAD, Network, build_network
from firmware_sim.physics.parameters import SuspensionParameters
from protocols.errors import ConfigError

#: Outputs compared in the study's Table 6, in its order.
TABLE_OUTPUTS: tuple[str, ...] = ("sprung_acc", "dynamic_load", "deflection", "inertial_acc")

#: Frequency band of the study's mean characteristic amplitude [Hz] (paper).
BAND_HZ: tuple[float, float] = (0.1, 100.0)

#: Default uniform grid step over the band [Hz] (assumed; the mean changes < 0.1 % at half the step).
GRID_STEP_HZ = 0.01

#: Default road velocity amplitude of the probability method [m/s] (calibrated, see suspension.toml
#: companion ``calibration.toml``; overridden by ``--velocity-amplitude``).
DEFAULT_VELOCITY_AMPLITUDE_MPS = 0.1


def uniform_grid(step_hz: float = GRID_STEP_HZ, band_hz: tuple[float, float] = BAND_HZ) -> np.ndarray:
    """The uniform frequency grid of the mean-amplitude table [Hz]."""
    lo, hi = band_hz
    if not (step_hz > 0 and 0 < lo < hi):
        raise ConfigError(f"grid step {step_hz} Hz over {lo}-{hi} Hz; allowed: step > 0, 0 < low < high")
    n = int(round((hi - lo) / step_hz)) + 1
    return np.linspace(lo, hi, n)


def log_grid(n: int = 2000, band_hz: tuple[float, float] = BAND_HZ) -> np.ndarray:
    """A logarithmic grid over the band, for plots and peak finding [Hz]."""
    return np.geomspace(band_hz[0], band_hz[1], n)


def node_response(net: Network, freq_hz: np.ndarray) -> dict[str, np.ndarray]:
    """Complex displacement of every node per unit road velocity.

    Solves ``Z_ff(w) X_f = -Z_fr(w) X_r`` with ``X_r = 1/(j w)`` (unit road velocity).

    Parameters
    ----------
    net : Network
    freq_hz : array_like
        Frequencies [Hz], all positive.

    Returns
    -------
    dict
        Node name (free nodes and ``r``) -> complex array like ``freq_hz`` [m per m/s].
    """
    f = np.atleast_1d(np.asarray(freq_hz, dtype=float))
    if np.any(~np.isfinite(f)) or np.any(f <= 0):
        raise ConfigError("frequencies must be finite and positive")
    mats = net.matrices()
    n = len(net.nodes)
    w = 2 * np.pi * f
    jw = 1j * w
    z = (-(w**2)[:, None, None] * mats["M"] + jw[:, None, None] * mats["C"] + mats["K"])
    xr = 1.0 / jw
    rhs = -z[:, :n, n] * xr[:, None]
    xf = np.linalg.solve(z[:, :n, :n], rhs[..., None])[..., 0]
    out = {node: xf[:, i] for i, node in enumerate(net.nodes)}
    out[ROAD] = xr
    return out


def frequency_response(net: Network, freq_hz: np.ndarray, outputs: Sequence[str] | None = None
                       ) -> dict[str, np.ndarray]:
    """Complex response of each output per unit road velocity.

    Parameters
    ----------
    net : Network
    freq_hz : array_like
        Frequencies [Hz].
    outputs : sequence of str, optional
        Output names (default: all the network defines).

    Returns
    -------
    dict
        Output name -> complex array (units: output unit per m/s of road velocity).
    """
    x = node_response(net, freq_hz)
    jw = 2j * np.pi * np.atleast_1d(np.asarray(freq_hz, dtype=float))
    names = list(net.outputs) if outputs is None else list(outputs)
    res = {}
    for name in names:
        if name not in net.outputs:
            raise ConfigError(f"output {name!r} not in {net.name}; allowed: {', '.join(net.outputs)}")
        acc = np.zeros_like(jw)
        for t in net.outputs[name]:
            acc = acc + net.term_coefficient(t) * jw**t.order * x[t.node]
        res[name] = acc
    return res


def stroke_probability(sbds_deformation_per_v: np.ndarray, stroke_m: float,
                       velocity_amplitude_mps: float | np.ndarray) -> np.ndarray:
    """Probability that the SBDS works inside its stroke over a cycle (probability method).

    ``Sh = |H_zh-zu| V``; ``P = 1`` when ``Sh <= Mh``, else ``(2/pi) arcsin(Mh/Sh)``.

    Parameters
    ----------
    sbds_deformation_per_v : array_like
        Complex (or absolute) SBDS deformation per unit road velocity [m/(m/s)].
    stroke_m : float
        Stroke limit Mh [m] (``inf`` allowed).
    velocity_amplitude_mps : float or array_like
        Road velocity amplitude V of the excitation analysed [m/s].
    """
    v = np.asarray(velocity_amplitude_mps, dtype=float)
    if np.any(~np.isfinite(v)) or np.any(v < 0):
        raise ConfigError(f"velocity amplitude {velocity_amplitude_mps} m/s; allowed: finite, >= 0")
    if not stroke_m >= 0:
        raise ConfigError(f"stroke {stroke_m} m; allowed: >= 0")
    sh = np.abs(sbds_deformation_per_v) * v
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(sh > 0, stroke_m / sh, np.inf)
    return np.where(ratio >= 1.0, 1.0, (2.0 / np.pi) * np.arcsin(np.clip(ratio, 0.0, 1.0)))


@dataclasses.dataclass(frozen=True)
class AmplitudeResponse:
    """Amplitude-frequency curves of the three suspensions compared in the study.

    Attributes
    ----------
    freq_hz : ndarray
    amplitude : dict
        Suspension (``ideal``, ``original``, ``sbds``) -> output -> |Y| per unit road velocity.
    probability : ndarray
        P(f) of the stroke-limited SBDS (1 where it works the whole cycle).
    velocity_amplitude_mps : float
        V used by the probability method.
    """

    freq_hz: np.ndarray
    amplitude: dict[str, dict[str, np.ndarray]]
    probability: np.ndarray
    velocity_amplitude_mps: float


def amplitude_response(params: SuspensionParameters, freq_hz: np.ndarray,
                       velocity_amplitude_mps: float = DEFAULT_VELOCITY_AMPLITUDE_MPS,
                       outputs: Sequence[str] = TABLE_OUTPUTS, sbds_configuration: str = "sbds"
                       ) -> AmplitudeResponse:
    """Amplitudes of ideal, original and stroke-limited SBDS suspensions.

    The SBDS curve is ``P |Y_sbds| + (1 - P) |Y_original|`` (probability method).
    """
    f = np.asarray(freq_hz, dtype=float)
    ideal = frequency_response(build_network(params, "ideal"), f, outputs)
    orig = frequency_response(build_network(params, "original"), f, outputs)
    sb_net = build_network(params, sbds_configuration)
    sb = frequency_response(sb_net, f, list(outputs) + ["sbds_deformation"])
    prob = stroke_probability(sb["sbds_deformation"], params.Mh, velocity_amplitude_mps)
    amp = {
        "ideal": {k: np.abs(v) for k, v in ideal.items()},
        "original": {k: np.abs(v) for k, v in orig.items()},
        "sbds": {k: prob * np.abs(sb[k]) + (1 - prob) * np.abs(orig[k]) for k in outputs},
    }
    return AmplitudeResponse(f, amp, prob, float(velocity_amplitude_mps))


def mean_amplitude_table(params: SuspensionParameters,
                         velocity_amplitude_mps: float = DEFAULT_VELOCITY_AMPLITUDE_MPS,
                         step_hz: float = GRID_STEP_HZ) -> dict[str, dict[str, float]]:
    """The study's Table 6: mean amplitude over a uniform 0.1-100 Hz grid, percent change.

    Returns
    -------
    dict
        Output -> ``{"sbds_vs_original_pct": x, "sbds_vs_ideal_pct": y}``.
    """
    resp = amplitude_response(params, uniform_grid(step_hz), velocity_amplitude_mps)
    table = {}
    for name in TABLE_OUTPUTS:
        m = {k: float(np.mean(resp.amplitude[k][name])) for k in ("ideal", "original", "sbds")}
        table[name] = {
            "sbds_vs_original_pct": 100.0 * (m["sbds"] - m["original"]) / m["original"],
            "sbds_vs_ideal_pct": 100.0 * (m["sbds"] - m["ideal"]) / m["ideal"],
        }
    return table


def peak_frequencies(freq_hz: np.ndarray, amplitude: np.ndarray, count: int = 2,
                     min_prominence: float = 0.02) -> list[float]:
    """Frequencies of the ``count`` most prominent local maxima of a curve, ascending [Hz].

    Prominence is measured on the log amplitude, so a resonance counts by how far it
    stands out of its neighbouring minima, not by its height; a peak must stand out by
    ``min_prominence`` (relative), which discards numerical ripples and shoulders. The
    location is refined by a parabola through the three grid points around the maximum
    (on a log-frequency axis).
    """
    from scipy.signal import find_peaks

    a = np.asarray(amplitude, dtype=float)
    loga = np.log(np.maximum(a, 1e-300))
    idx, props = find_peaks(loga, prominence=np.log1p(min_prominence))
    chosen = sorted(idx[np.argsort(props["prominences"])[::-1][:count]])
    out = []
    lf = np.log(freq_hz)
    for i in chosen:
        if 0 < i < len(a) - 1:
            y0, y1, y2 = loga[i - 1:i + 2]
            x1, x2 = lf[i], lf[i + 1]
            denom = (y0 - 2 * y1 + y2)
            shift = 0.5 * (y0 - y2) / denom if denom != 0 else 0.0
            out.append(float(np.exp(x1 + shift * (x2 - x1))))
        else:
            out.append(float(freq_hz[i]))
    return out


def main_frequencies(params: SuspensionParameters, configuration: str, n: int = 4000,
                     output: str = "sprung_acc") -> list[float]:
    """First and second main frequencies: the two lowest resonance peaks [Hz].

    Taken from the sprung mass acceleration per unit road velocity (the curve whose
    PSD the bench measures on a random road). Where the curve shows fewer than two
    peaks, the missing one comes from the dynamic load curve (the wheel-hop mode).
    """
    f = log_grid(n)
    net = build_network(params, configuration)
    resp = frequency_response(net, f, [output, "dynamic_load"])
    peaks = peak_frequencies(f, np.abs(resp[output]))
    if len(peaks) < 2:
        extra = [p for p in peak_frequencies(f, np.abs(resp["dynamic_load"]), count=3)
                 if all(abs(p / q - 1) > 0.1 for q in peaks)]
        peaks = sorted(peaks + extra)[:2]
    return peaks


def crossing_frequencies(freq_hz: np.ndarray, a: np.ndarray, b: np.ndarray) -> list[float]:
    """Frequencies where curves ``a`` and ``b`` cross (log-linear interpolation) [Hz]."""
    d = np.log(np.maximum(a, 1e-300)) - np.log(np.maximum(b, 1e-300))
    s = np.sign(d)
    idx = np.nonzero(s[:-1] * s[1:] < 0)[0]
    out = []
    for i in idx:
        t = d[i] / (d[i] - d[i + 1])
        out.append(float(np.exp(np.log(freq_hz[i]) + t * (np.log(freq_hz[i + 1]) - np.log(freq_hz[i])))))
    return out


def turning_frequency(params: SuspensionParameters, n: int = 4000) -> float:
    """fz: where the original's sprung mass acceleration crosses the ideal's, going up [Hz].

    Below it the inertial mass lowers the acceleration versus ideal, above it raises it.
    Returns NaN when the curves do not cross that way in 0.1-100 Hz.
    """
    f = log_grid(n)
    ideal = np.abs(frequency_response(build_network(params, "ideal"), f, ["sprung_acc"])["sprung_acc"])
    orig = np.abs(frequency_response(build_network(params, "original"), f, ["sprung_acc"])["sprung_acc"])
    d = np.log(orig) - np.log(ideal)
    for fc in crossing_frequencies(f, orig, ideal):
        i = int(np.searchsorted(f, fc))
        if 0 < i < len(f) and d[i - 1] < 0 < d[i]:
            return fc
    return float("nan")


def response_table(resp: Mapping[str, np.ndarray]) -> dict[str, list[float]]:
    """Absolute values as lists (for JSON)."""
    return {k: np.abs(v).tolist() for k, v in resp.items()}
