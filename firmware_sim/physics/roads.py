"""Road excitation: ISO 8608 random roads, sine points and replayed time histories.

Every excitation is a :class:`RoadProfile`: road displacement ``zr_m`` and velocity
``vr_mps`` sampled at ``rate_hz`` from t = 0, which the exciter plays and the plant reads.

Random roads follow ISO 8608 (PHYSICS.md, "Road excitation"): the spatial displacement PSD
is ``Gd(n) = Gd(n0) (n / n0)^-2`` with n0 = 0.1 cycle/m; driven at speed ``u`` it becomes
the one-sided temporal PSD ``Gd(f) = Gd(n0) n0^2 u / f^2`` and the road velocity is white,
``Gv = (2 pi n0)^2 Gd(n0) u``. Two generators, both reproducible from a seed:

``harmonic``
    Superposition of cosines on the FFT grid of the record (spacing 1 / duration) with
    deterministic amplitudes ``sqrt(2 Gd(f) df)`` and uniform random phases, summed by one
    inverse FFT (20 s at 10 kHz takes a few milliseconds). Band-limited to the spatial band
    ``[n_low, n_high]`` driven at the speed; the record is periodic in its duration.
    The velocity is the exact derivative of the same cosines (spectral derivative).
``filtered_noise``
    The first-order shaping filter of the literature,
    ``dzr/dt = -2 pi f0 zr + 2 pi n0 sqrt(Gd(n0) u) w(t)`` with ``f0 = n_low u`` and ``w``
    white noise of unit one-sided PSD (the normalisation under which the filter output has
    the PSD ``n0^2 Gd(n0) u / (f^2 + f0^2)`` that the literature states). Sampled exactly (an
    AR(1) recursion, started from its stationary distribution). Its PSD follows the ISO law
    only well above ``f0`` and has no upper band limit: the velocity is white up to the
    Nyquist frequency, so its RMS grows with the square root of the rate. The velocity is the
    exact forward difference, ``zr[k+1] = zr[k] + vr[k] / rate_hz`` (the convention the plant
    uses between steps).

The spatial band is the ISO 8608 one by default, 0.011 .. 2.83 cycle/m (wavelengths
90 m .. 0.35 m); in time it scales with speed (at 40 km/h: 0.12 .. 31 Hz). Speed-scaled
bands keep one road geometry for all speeds, which is how the standard defines roughness.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt

from protocols.errors import ConfigError
from runtime.config import QuantitySpec, check_quantity

FloatArray = npt.NDArray[np.float64]

# --- ISO 8608 (via PHYSICS.md "Road excitation") ----------------------------------------

#: Reference spatial frequency n0 [cycle/m] (ISO 8608).
N0_PER_M = 0.1

#: Waviness w: exponent of the spatial PSD, Gd(n) = Gd(n0) (n/n0)^-w (ISO 8608).
WAVINESS = 2.0

#: Geometric mean of Gd(n0) per road class [m^3] (ISO 8608 class table, via PHYSICS.md).
GD_N0_M3: dict[str, float] = {
    "A": 16e-6, "B": 64e-6, "C": 256e-6, "D": 1024e-6,
    "E": 4096e-6, "F": 16384e-6, "G": 65536e-6, "H": 262144e-6,
}

#: ISO 8608 spatial frequency range [cycle/m]: default band of generated roads.
ISO_N_LOW_PER_M = 0.011
ISO_N_HIGH_PER_M = 2.83

# --- generator limits (assumed: sanity bounds, not physics) -----------------------------

#: Highest vehicle speed accepted [km/h] (a tracked vehicle stays well below it).
MAX_SPEED_KMH = 150.0

#: Fewest samples per period of the highest frequency of an excitation: keeps the drive
#: file smooth for the exciter and the filtered-noise aliasing excess below 3 % at f_high.
MIN_SAMPLES_PER_CYCLE = 10

#: Most samples of one profile (2000 s at 10 kHz; 160 MB per array).
MAX_SAMPLES = 20_000_000

#: Tolerance on the filtered-noise model PSD against the ISO law that sets where the
#: method claims the ISO spectrum: ``f >= f0 sqrt((1 - tol) / tol)`` (4.36 f0 for 5 %).
FILTERED_NOISE_PSD_TOLERANCE = 0.05

#: Fewest samples in a replayed file (linear interpolation and a velocity need two).
MIN_FILE_SAMPLES = 2

#: Largest sine amplitude [m] (assumed: an exciter stroke, beyond any suspension travel).
MAX_SINE_AMPLITUDE_M = 1.0

Method = Literal["harmonic", "filtered_noise"]
METHODS: tuple[str, ...] = ("harmonic", "filtered_noise")

_SPEED = QuantitySpec("km/h", 0.0, MAX_SPEED_KMH)
_POSITIVE_S = QuantitySpec("s", 0.0, None)
_RATE = QuantitySpec("Hz", 0.0, 1e6)
_SPATIAL = QuantitySpec("cycle/m", 0.0, None)


def _gd_n0_m3(road_class: object) -> float:
    """Gd(n0) of ``road_class``; ConfigError naming the allowed classes."""
    if not isinstance(road_class, str) or road_class not in GD_N0_M3:
        raise ConfigError(f"road class {road_class!r} unknown; allowed: A-H", key="road_class")
    return GD_N0_M3[road_class]


def _positive_speed_mps(speed_mps: object) -> float:
    return check_quantity("speed_mps", speed_mps, QuantitySpec("m/s", 0.0, MAX_SPEED_KMH / 3.6))


# --- target spectra ---------------------------------------------------------------------

def displacement_psd_spatial(road_class: str, n_per_m: npt.ArrayLike) -> FloatArray:
    """ISO 8608 one-sided spatial displacement PSD Gd(n) [m^3].

    Parameters
    ----------
    road_class : str
        ISO 8608 class, ``"A"`` .. ``"H"``.
    n_per_m : array_like
        Spatial frequency [cycle/m], > 0.

    Returns
    -------
    ndarray
        ``Gd(n0) (n / n0)^-2``, same shape as ``n_per_m``.

    Raises
    ------
    ConfigError
        Unknown class, or a spatial frequency that is not finite and > 0.
    """
    gd = _gd_n0_m3(road_class)
    n = np.asarray(n_per_m, dtype=float)
    if not np.all(np.isfinite(n) & (n > 0)):
        raise ConfigError("spatial frequency must be finite and > 0 (the n^-2 law diverges at 0)",
                          key="n_per_m")
    return gd * (n / N0_PER_M) ** -WAVINESS


def displacement_psd_temporal(road_class: str, speed_mps: float, f_hz: npt.ArrayLike) -> FloatArray:
    """ISO 8608 one-sided temporal displacement PSD at a speed [m^2/Hz].

    Parameters
    ----------
    road_class : str
        ISO 8608 class, ``"A"`` .. ``"H"``.
    speed_mps : float
        Vehicle speed [m/s], > 0.
    f_hz : array_like
        Temporal frequency [Hz], > 0.

    Returns
    -------
    ndarray
        ``Gd(f) = Gd(n0) n0^2 u / f^2`` (= ``Gd(n = f/u) / u``), same shape as ``f_hz``.

    Raises
    ------
    ConfigError
        Unknown class, speed out of range, or a frequency that is not finite and > 0.
    """
    _gd_n0_m3(road_class)
    u = _positive_speed_mps(speed_mps)
    f = np.asarray(f_hz, dtype=float)
    if not np.all(np.isfinite(f) & (f > 0)):
        raise ConfigError("frequency must be finite and > 0 (the f^-2 law diverges at 0)", key="f_hz")
    return displacement_psd_spatial(road_class, f / u) / u


def velocity_psd(road_class: str, speed_mps: float) -> float:
    """One-sided PSD of the road velocity, white under the ISO law [(m/s)^2/Hz].

    Parameters
    ----------
    road_class : str
        ISO 8608 class, ``"A"`` .. ``"H"``.
    speed_mps : float
        Vehicle speed [m/s], > 0.

    Returns
    -------
    float
        ``Gv = (2 pi n0)^2 Gd(n0) u``.

    Raises
    ------
    ConfigError
        Unknown class or speed out of range.
    """
    return (2.0 * math.pi * N0_PER_M) ** 2 * _gd_n0_m3(road_class) * _positive_speed_mps(speed_mps)


# --- generated roads --------------------------------------------------------------------

def _harmonic_bins(n_samples: int, rate_hz: float, f_low_hz: float, f_high_hz: float) -> npt.NDArray[np.bool_]:
    """Mask of the rFFT bins of an ``n_samples`` record that lie in the band (DC excluded)."""
    f = np.fft.rfftfreq(n_samples, 1.0 / rate_hz)
    return (f >= f_low_hz) & (f <= f_high_hz) & (f > 0)


@dataclasses.dataclass(frozen=True)
class RoadSpec:
    """What random road to generate.

    Attributes
    ----------
    road_class : str
        ISO 8608 class ``"A"`` .. ``"H"``.
    speed_kmh : float
        Vehicle speed [km/h], in (0, 150].
    duration_s : float
        Record length [s], > 0.
    rate_hz : float
        Sample rate [Hz]; at least 10 samples per period of the band's top frequency.
    seed : int
        Seed of the random phases / noise, >= 0; the same spec gives the same profile.
    method : str
        ``"harmonic"`` or ``"filtered_noise"`` (see the module docstring).
    n_low_per_m, n_high_per_m : float
        Spatial band [cycle/m], ``0 < n_low < n_high`` (ISO 8608 range by default). For
        ``filtered_noise`` ``n_low`` sets the filter corner ``f0 = n_low u``, and ``n_high`` is
        only the top of the band in which the ISO spectrum is claimed.

    Raises
    ------
    ConfigError
        On construction, for any field of the wrong type or out of range, a sample rate too
        low for the band, too many samples, or (harmonic) a record too short to hold a wave
        of the band.
    """

    road_class: str
    speed_kmh: float
    duration_s: float
    rate_hz: float = 10_000.0
    seed: int = 0
    method: Method = "harmonic"
    n_low_per_m: float = ISO_N_LOW_PER_M
    n_high_per_m: float = ISO_N_HIGH_PER_M

    def __post_init__(self) -> None:
        _gd_n0_m3(self.road_class)
        for name, spec in (("speed_kmh", _SPEED), ("duration_s", _POSITIVE_S), ("rate_hz", _RATE),
                           ("n_low_per_m", _SPATIAL), ("n_high_per_m", _SPATIAL)):
            # Frozen: normalise ints to floats once, here.
            object.__setattr__(self, name, check_quantity(name, getattr(self, name), spec))
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"seed {self.seed!r} is not allowed; allowed: an integer >= 0", key="seed")
        if self.method not in METHODS:
            raise ConfigError(f"method {self.method!r} unknown; allowed: {', '.join(METHODS)}", key="method")
        if self.n_low_per_m >= self.n_high_per_m:
            raise ConfigError(f"band {self.n_low_per_m:g} .. {self.n_high_per_m:g} cycle/m is empty; "
                              "allowed: n_low_per_m < n_high_per_m", key="n_low_per_m")
        min_rate_hz = MIN_SAMPLES_PER_CYCLE * self.f_high_hz
        if self.rate_hz < min_rate_hz:
            raise ConfigError(f"{self.rate_hz:g} Hz is too low for the band's top {self.f_high_hz:.4g} Hz "
                              f"({self.n_high_per_m:g} cycle/m at {self.speed_kmh:g} km/h); allowed: "
                              f">= {min_rate_hz:.4g} Hz ({MIN_SAMPLES_PER_CYCLE} samples per cycle)",
                              key="rate_hz")
        n = self.n_samples
        if not MIN_FILE_SAMPLES <= n <= MAX_SAMPLES:
            raise ConfigError(f"{self.duration_s:g} s at {self.rate_hz:g} Hz is {n} samples; allowed: "
                              f"{MIN_FILE_SAMPLES} .. {MAX_SAMPLES}", key="duration_s")
        if self.method == "harmonic" and not _harmonic_bins(n, self.rate_hz, self.f_low_hz,
                                                            self.f_high_hz).any():
            raise ConfigError(f"{self.duration_s:g} s holds no wave of the band {self.f_low_hz:.4g} .. "
                              f"{self.f_high_hz:.4g} Hz; allowed: >= {1.0 / self.f_high_hz:.4g} s",
                              key="duration_s")

    @property
    def speed_mps(self) -> float:
        """Vehicle speed [m/s]."""
        return self.speed_kmh / 3.6

    @property
    def f_low_hz(self) -> float:
        """Bottom of the band in time, ``n_low u`` [Hz] (the filter corner f0 of filtered noise)."""
        return self.n_low_per_m * self.speed_mps

    @property
    def f_high_hz(self) -> float:
        """Top of the band in time, ``n_high u`` [Hz]."""
        return self.n_high_per_m * self.speed_mps

    @property
    def n_samples(self) -> int:
        """Samples of the generated profile, ``round(duration_s rate_hz)``."""
        return int(round(self.duration_s * self.rate_hz))


@dataclasses.dataclass(frozen=True, eq=False)
class RoadProfile:
    """A road excitation sampled at a fixed rate from t = 0 (arrays are read-only).

    Attributes
    ----------
    t_s : ndarray
        Sample times ``k / rate_hz`` [s].
    zr_m : ndarray
        Road displacement [m].
    vr_mps : ndarray
        Road velocity [m/s]: exact derivative (harmonic, sine), exact forward difference
        (filtered noise) or second-order central difference (replayed files).
    rate_hz : float
        Sample rate [Hz].
    spec : RoadSpec or None
        The spec of a generated random road; None for sine and replayed profiles.
    source : str
        Where it came from (``"iso8608 E 40 km/h harmonic seed 0"``, a file name, ...).
    valid_band_hz : tuple of float or None
        Band in which the profile claims the ISO 8608 spectrum (random roads only).
    steady_from_s : float
        Time from which the excitation is stationary (end of a sine's ramp-in) [s].

    Raises
    ------
    ValueError
        The three arrays differ in length (a programming error, not user input).
    """

    t_s: FloatArray
    zr_m: FloatArray
    vr_mps: FloatArray
    rate_hz: float
    spec: RoadSpec | None = None
    source: str = ""
    valid_band_hz: tuple[float, float] | None = None
    steady_from_s: float = 0.0

    def __post_init__(self) -> None:
        n = len(self.zr_m)
        if not (len(self.t_s) == len(self.vr_mps) == n):
            raise ValueError(f"t_s, zr_m and vr_mps differ in length ({len(self.t_s)}, {n}, {len(self.vr_mps)})")
        for arr in (self.t_s, self.zr_m, self.vr_mps):
            arr.setflags(write=False)  # shared by exciter, plant and analysis: nobody edits it

    @property
    def n_samples(self) -> int:
        """Number of samples."""
        return len(self.zr_m)

    @property
    def duration_s(self) -> float:
        """Time the profile covers when played, ``n_samples / rate_hz`` [s]."""
        return self.n_samples / self.rate_hz

    @property
    def rms_m(self) -> float:
        """RMS displacement about zero [m]."""
        return float(np.sqrt(np.mean(self.zr_m ** 2)))

    def save(self, path: str | Path) -> Path:
        """Write ``t_s, zr_m`` to ``.csv`` (header ``t_s,zr_m``) or ``.npy`` (shape (N, 2)).

        Values are written at full precision, so :func:`load_time_history` reads them back
        unchanged.

        Raises
        ------
        ConfigError
            The suffix is neither ``.csv`` nor ``.npy``.
        """
        p = Path(path)
        data = np.column_stack([self.t_s, self.zr_m])
        if p.suffix.lower() == ".csv":
            np.savetxt(p, data, fmt="%.17g", delimiter=",", header="t_s,zr_m", comments="")
        elif p.suffix.lower() == ".npy":
            np.save(p, data, allow_pickle=False)
        else:
            raise ConfigError(f"suffix {p.suffix!r} not supported; allowed: .csv, .npy", file=str(p))
        return p


def _profile(zr_m: FloatArray, vr_mps: FloatArray, rate_hz: float, **kwargs: object) -> RoadProfile:
    t_s = np.arange(len(zr_m)) / rate_hz
    return RoadProfile(t_s, np.ascontiguousarray(zr_m, dtype=float), np.ascontiguousarray(vr_mps, dtype=float),
                       rate_hz, **kwargs)  # type: ignore[arg-type]


def generate_road(spec: RoadSpec) -> RoadProfile:
    """Generate the random road of ``spec``.

    Parameters
    ----------
    spec : RoadSpec
        Class, speed, duration, rate, seed, method and band (validated on construction).

    Returns
    -------
    RoadProfile
        ``spec.n_samples`` samples; the same spec always gives the same arrays (the global
        NumPy random state is neither used nor changed).

    Raises
    ------
    ConfigError
        ``spec`` is not a :class:`RoadSpec`.
    """
    if not isinstance(spec, RoadSpec):
        raise ConfigError(f"expected a RoadSpec, got {type(spec).__name__}", key="spec")
    rng = np.random.default_rng(spec.seed)
    u = spec.speed_mps
    n = spec.n_samples
    fs = spec.rate_hz
    source = f"iso8608 {spec.road_class} {spec.speed_kmh:g} km/h {spec.method} seed {spec.seed}"
    if spec.method == "harmonic":
        mask = _harmonic_bins(n, fs, spec.f_low_hz, spec.f_high_hz)
        f = np.fft.rfftfreq(n, 1.0 / fs)[mask]
        amp_m = np.sqrt(2.0 * displacement_psd_temporal(spec.road_class, u, f) * fs / n)
        spectrum = np.zeros(n // 2 + 1, dtype=complex)
        # irfft divides by n and folds the conjugate half in: a cosine of amplitude A needs A n / 2.
        spectrum[mask] = 0.5 * n * amp_m * np.exp(1j * rng.uniform(0.0, 2.0 * math.pi, f.size))
        zr = np.fft.irfft(spectrum, n)
        spectrum[mask] *= 2j * math.pi * f
        vr = np.fft.irfft(spectrum, n)
        band = (float(f[0]), float(f[-1]))
    else:
        f0 = spec.f_low_hz
        c = N0_PER_M ** 2 * _gd_n0_m3(spec.road_class) * u  # Gd(f) = c / (f^2 + f0^2)
        var_m2 = c * math.pi / (2.0 * f0)  # integral of that one-sided PSD over f >= 0
        a = math.exp(-2.0 * math.pi * f0 / fs)
        e = rng.standard_normal(n + 1)
        e[0] *= math.sqrt(var_m2)  # start stationary: no run-in transient to discard
        e[1:] *= math.sqrt(var_m2 * (1.0 - a * a))
        # Imported here: scipy.signal costs every firmware start 0.8 s or more, and a rig's
        # drives come uploaded (scripts/bench_startup.py).
        from scipy.signal import lfilter

        z = lfilter([1.0], [1.0, -a], e)  # one extra sample so every vr[k] is a forward difference
        zr, vr = z[:-1], np.diff(z) * fs
        tol = FILTERED_NOISE_PSD_TOLERANCE
        band = (f0 * math.sqrt((1.0 - tol) / tol), spec.f_high_hz)
    return _profile(zr, vr, fs, spec=spec, source=source, valid_band_hz=band)


# --- sine points ------------------------------------------------------------------------

def sine_profile(amplitude_m: float, freq_hz: float, duration_s: float, rate_hz: float = 10_000.0,
                 ramp_cycles: float = 3.0) -> RoadProfile:
    """A sine road ``zr = A e(t) sin(2 pi f t)`` for the bench frequency points.

    The envelope ``e`` rises as a raised cosine over ``ramp_cycles`` periods, then stays 1.
    Displacement and velocity therefore start at zero and stay continuous (no velocity
    step for the exciter, little free transient in the plant); analyse from
    ``steady_from_s`` plus the plant's own settling time.

    Parameters
    ----------
    amplitude_m : float
        Amplitude A [m], in (0, 1].
    freq_hz : float
        Frequency [Hz], > 0, at most ``rate_hz / 10``.
    duration_s : float
        Length [s]; longer than the ramp plus one full-amplitude cycle.
    rate_hz : float
        Sample rate [Hz].
    ramp_cycles : float
        Ramp-in length in periods, >= 0 (0: start at full amplitude with a velocity step).

    Returns
    -------
    RoadProfile
        Exact analytic velocity; ``steady_from_s`` is the end of the ramp.

    Raises
    ------
    ConfigError
        Any argument not finite or out of range, or too many samples.
    """
    a_m = check_quantity("amplitude_m", amplitude_m, QuantitySpec("m", 0.0, MAX_SINE_AMPLITUDE_M))
    fs = check_quantity("rate_hz", rate_hz, _RATE)
    f = check_quantity("freq_hz", freq_hz, QuantitySpec("Hz", 0.0, fs / MIN_SAMPLES_PER_CYCLE))
    cycles = check_quantity("ramp_cycles", ramp_cycles, QuantitySpec("cycles", 0.0, None, lo_open=False))
    ramp_s = cycles / f
    t_min_s = ramp_s + 1.0 / f
    dur = check_quantity("duration_s", duration_s, QuantitySpec("s", 0.0, None))
    if dur < t_min_s:
        raise ConfigError(f"{dur:g} s is shorter than the ramp ({cycles:g} cycles at {f:g} Hz) plus one "
                          f"cycle; allowed: >= {t_min_s:.4g} s", key="duration_s")
    n = int(round(dur * fs))
    if n > MAX_SAMPLES:
        raise ConfigError(f"{dur:g} s at {fs:g} Hz is {n} samples; allowed: at most {MAX_SAMPLES}",
                          key="duration_s")
    t = np.arange(n) / fs
    w = 2.0 * math.pi * f
    env, denv = np.ones(n), np.zeros(n)
    if ramp_s > 0:
        on = t < ramp_s
        env[on] = 0.5 * (1.0 - np.cos(math.pi * t[on] / ramp_s))
        denv[on] = 0.5 * math.pi / ramp_s * np.sin(math.pi * t[on] / ramp_s)
    zr = a_m * env * np.sin(w * t)
    vr = a_m * (denv * np.sin(w * t) + env * w * np.cos(w * t))
    return _profile(zr, vr, fs, source=f"sine {a_m:g} m {f:g} Hz", steady_from_s=ramp_s)


# --- replayed time histories ------------------------------------------------------------

def _read_csv(p: Path) -> tuple[FloatArray | None, FloatArray]:
    """Columns of a CSV history: (time or None, displacement)."""
    with p.open(encoding="utf-8", errors="replace") as fh:
        header = fh.readline().strip()
    names = tuple(h.strip() for h in header.split(","))
    if names not in (("t_s", "zr_m"), ("zr_m",)):
        raise ConfigError(f"header {header!r} not allowed; allowed: 't_s,zr_m' or 'zr_m'", file=str(p), line=1)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "no data": reported below as too short
            data = np.loadtxt(p, delimiter=",", skiprows=1, ndmin=2, dtype=float)
    except ValueError as exc:
        # numpy names the row; keep its first clause only, so the message stays one line.
        raise ConfigError(f"unreadable value: {str(exc).splitlines()[0].split(';')[0]} (after the header)",
                          file=str(p)) from exc
    if data.size and data.shape[1] != len(names):
        raise ConfigError(f"{data.shape[1]} columns under header {header!r}; allowed: {len(names)}", file=str(p))
    data = data.reshape(-1, len(names))
    return (data[:, 0], data[:, 1]) if len(names) == 2 else (None, data[:, 0])


def _read_npy(p: Path) -> tuple[FloatArray | None, FloatArray]:
    """Columns of a .npy history: (time or None, displacement)."""
    try:
        arr = np.load(p, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise ConfigError(f"not a readable .npy array ({exc})".splitlines()[0], file=str(p)) from exc
    if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
        raise ConfigError(f"dtype {arr.dtype} not allowed; allowed: real numbers", file=str(p))
    arr = arr.astype(float)
    if arr.ndim == 1:
        return None, arr
    if arr.ndim == 2 and arr.shape[1] == 2:
        return arr[:, 0], arr[:, 1]
    raise ConfigError(f"shape {arr.shape} not allowed; allowed: (N,) displacement or (N, 2) [t_s, zr_m]",
                      file=str(p))


def _optional_rate(name: str, value: float | None, where: str) -> float | None:
    """A rate argument checked against the allowed range, or None; errors name the file."""
    if value is None:
        return None
    try:
        return check_quantity(name, value, _RATE)
    except ConfigError as exc:
        raise ConfigError(exc.message, file=where, key=name) from None


def load_time_history(path: str | Path, rate_hz: float | None = None, *,
                      file_rate_hz: float | None = None) -> RoadProfile:
    """Replay a road displacement history from a file, resampled to ``rate_hz``.

    Formats: ``.csv`` with the header ``t_s,zr_m`` (time [s], displacement [m]) or ``zr_m``
    (displacement only), and ``.npy`` holding shape (N, 2) ``[t_s, zr_m]`` or (N,)
    displacement. Time must increase strictly; it is shifted to start at 0. A history
    without a time column is sampled at ``file_rate_hz`` (default: ``rate_hz``). The output
    is the linear interpolation of the history at ``k / rate_hz`` up to its last time;
    the velocity is the second-order central difference of that output (one-sided at the
    ends).

    Parameters
    ----------
    path : str or Path
        The file.
    rate_hz : float, optional
        Output rate [Hz]; default the file's own rate (``file_rate_hz``, or the median
        sample spacing of the time column).
    file_rate_hz : float, optional
        Sample rate of a file without a time column [Hz]; not allowed with one.

    Returns
    -------
    RoadProfile
        ``source`` is the file name.

    Raises
    ------
    ConfigError
        Missing or unreadable file, unknown suffix or header, wrong shape, a non-finite
        value, time not strictly increasing, fewer than 2 samples, no rate for an untimed
        file, a rate out of range, or too many output samples. The message names the file.
    """
    p = Path(path)
    where = str(p)
    if not p.is_file():
        raise ConfigError("file not found (expected a .csv or .npy time history)", file=where)
    suffix = p.suffix.lower()
    if suffix == ".csv":
        t, z = _read_csv(p)
    elif suffix == ".npy":
        t, z = _read_npy(p)
    else:
        raise ConfigError(f"suffix {p.suffix!r} not supported; allowed: .csv, .npy", file=where)
    out_rate = _optional_rate("rate_hz", rate_hz, where)
    in_rate = _optional_rate("file_rate_hz", file_rate_hz, where)
    if len(z) < MIN_FILE_SAMPLES:
        raise ConfigError(f"{len(z)} sample(s); allowed: at least {MIN_FILE_SAMPLES}", file=where)
    bad = np.flatnonzero(~np.isfinite(z) if t is None else ~(np.isfinite(z) & np.isfinite(t)))
    if bad.size:
        raise ConfigError(f"non-finite value in sample {bad[0]} (0-based); allowed: finite numbers", file=where)
    if t is None:
        in_rate = in_rate if in_rate is not None else out_rate
        if in_rate is None:
            raise ConfigError("no time column: give rate_hz (or file_rate_hz), the file's sample rate", file=where)
        t = np.arange(len(z)) / in_rate
    else:
        if in_rate is not None:
            raise ConfigError("file_rate_hz given for a file with a time column; allowed: only for "
                              "displacement-only files", file=where)
        dt = np.diff(t)
        if np.any(dt <= 0):
            k = int(np.flatnonzero(dt <= 0)[0])
            raise ConfigError(f"time not strictly increasing at sample {k + 1} ({t[k + 1]:g} s after "
                              f"{t[k]:g} s)", file=where)
        t = t - t[0]
        in_rate = 1.0 / float(np.median(dt))
    fs = out_rate if out_rate is not None else in_rate
    # The relative slack keeps the last sample when t_end * fs is an integer up to rounding.
    n = int(math.floor(t[-1] * fs * (1.0 + 1e-12))) + 1
    if not MIN_FILE_SAMPLES <= n <= MAX_SAMPLES:
        raise ConfigError(f"{t[-1]:g} s at {fs:g} Hz is {n} output samples; allowed: {MIN_FILE_SAMPLES} .. "
                          f"{MAX_SAMPLES}", file=where)
    t_out = np.arange(n) / fs
    zr = np.interp(t_out, t, z)
    vr = np.gradient(zr, 1.0 / fs, edge_order=2) if n > 2 else np.gradient(zr, 1.0 / fs)
    return _profile(zr, vr, fs, source=where)
