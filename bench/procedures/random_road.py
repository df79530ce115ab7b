"""Random roads: an ISO 8608 road played by the exciter; RMS, spectra and key frequencies against theory.

The key frequencies (first and second main frequency) are read from the sprung mass
acceleration per unit road velocity, ``|H1|^2 = |G_vy / G_vv|^2`` (y the sprung mass
acceleration, v the exciter velocity): the quantity the theory curves are. Dividing by the
measured road spectrum removes the raggedness a 20 s random road gives any PSD, and the
cross-spectrum keeps only the response coherent with the road (the SBDS end-stop impacts
are not). The curve is smoothed on a log-frequency axis and each peak is paired with the
theory mode within ``MODE_PAIRING_FACTOR`` of it, inside the band the exciter excites;
a mode without a peak there is reported as not found. :class:`RoadProcedure` holds this
analysis and its report section; replays (``bench.procedures.replay``) share them.
How these settings were chosen, and the errors they give, is in the README's benchmarks.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from scipy.ndimage import gaussian_filter1d

from bench import plots
from bench.document import Block, num, on_grid, pairs, signed_pct
from bench.procedures.base import (
    DAQ_RATE_HZ,
    DRIVE_FADE_S,
    DRIVE_HIGHPASS_HZ,
    Drive,
    Procedure,
    SectionInput,
    derived_settle_s,
    json_number,
    prepare_drive,
)
from bench.signals import (
    OUTPUTS,
    WELCH_OVERLAP,
    WELCH_SEGMENT_S,
    Spectra,
    error_pct,
    segment_length,
    spectra,
    start_index,
    welch_runs,
)
from bench.testdata import FloatArray, TestAnalysis, TestData
from firmware_sim.physics import frequency as fr
from firmware_sim.physics.network import build_network
from firmware_sim.physics.parameters import SuspensionParameters, load_parameters
from firmware_sim.physics.roads import GD_N0_M3, METHODS, RoadSpec, generate_road
from protocols.daq_channels import CHANNELS
from protocols.errors import ConfigError
from protocols.rig_wire import RigSetup
from runtime.config import bounded

#: Gaussian smoothing of the key-frequency spectrum on the log-frequency axis [octaves] (tuned).
KEY_SMOOTHING_OCTAVES = 1.0 / 8.0
#: Log-frequency grid density of the key-frequency spectrum [points per octave] (assumed).
KEY_GRID_POINTS_PER_OCTAVE = 96
#: A test peak belongs to a theory mode when within this factor of its frequency (tuned).
MODE_PAIRING_FACTOR = 1.2
#: Widest band searched for key frequencies [Hz] (derived: the study's band starts at 0.1 Hz;
#: below 0.5 Hz a 5 s segment holds fewer than 3 periods).
KEY_BAND_HZ: tuple[float, float] = (0.5, 60.0)
#: The excited band ends where the exciter velocity PSD falls below this fraction of its
#: 90th percentile over ``KEY_BAND_HZ`` (assumed: -20 dB; the harmonic roads drop by > 40 dB).
EXCITED_FRACTION = 0.01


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
class RoadResult:
    """What a road test measures beyond the RMS.

    Attributes
    ----------
    spectra : Spectra
        Welch PSDs of the outputs.
    key_frequencies : KeyFrequencies
    """

    spectra: Spectra
    key_frequencies: KeyFrequencies

    def json_fields(self) -> dict[str, Any]:
        """This result as ``results.json`` fields (the key frequencies; the spectra stay out)."""
        kf = self.key_frequencies
        return {"key_frequencies_hz": {"test": [json_number(f) for f in kf.test_hz],
                                       "theory": [json_number(f) for f in kf.theory_hz]},
                "key_frequencies_error_pct": [json_number(e) for e in kf.error_pct],
                "key_frequencies_psd_hz": [json_number(f) for f in kf.psd_paired_hz],
                "psd_resolution_hz": json_number(kf.resolution_hz)}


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
    i0 = start_index(test, settle_s)
    y = test.channel("sprung_acc")[i0:]
    v = np.gradient(test.channel("exciter_disp"), 1.0 / test.rate_hz)[i0:]
    nperseg = segment_length(test, i0, "sprung_acc")
    freq, gvv, _ = welch_runs(v, None, test.rate_hz, nperseg)
    _, gvy, _ = welch_runs(v, y, test.rate_hz, nperseg)
    _, gyy, _ = welch_runs(y, None, test.rate_hz, nperseg)
    band = excited_band_hz(freq, gvv.real)
    h2 = np.abs(gvy / np.where(gvv.real > 0, gvv.real, np.nan)) ** 2
    grid, trans = _log_smooth(freq, h2, band)
    _, psd_s = _log_smooth(freq, gyy.real, band)
    theory = tuple(fr.main_frequencies(p, test.configuration))
    test_hz = _paired(grid, trans, theory)
    return KeyFrequencies(test_hz, theory, tuple(error_pct(a, b) for a, b in zip(test_hz, theory)),
                          _paired(grid, psd_s, theory), tuple(fr.peak_frequencies(grid, psd_s)),
                          tuple(fr.peak_frequencies(grid, trans)), band, test.rate_hz / nperseg, grid, trans, psd_s)


class RoadProcedure(Procedure):
    """What a procedure playing a road (random or replayed) shares: its analysis and report section.

    Attributes
    ----------
    title : str
        What the report's section calls these tests.
    """

    rms_outputs: ClassVar[tuple[str, ...]] = OUTPUTS
    title: ClassVar[str] = ""

    @staticmethod
    def _road_drive(zr_m: FloatArray, source: str, rig: RigSetup, settle_s: float, rate_hz: float) -> Drive:
        """A road drive: high-passed and faded for the exciter, analysed from the end of its fade at least."""
        return Drive(prepare_drive(zr_m, rate_hz), rate_hz, rig, max(settle_s, DRIVE_FADE_S),
                     source=f"{source}, high-passed {DRIVE_HIGHPASS_HZ:g} Hz")

    @classmethod
    def _measure(cls, test: TestData, params: SuspensionParameters, settle_s: float, notes: list[str]) -> RoadResult:
        result = RoadResult(spectra(test, settle_s), key_frequencies(test, params, settle_s))
        if result.spectra.segments < 2:
            notes.append(f"{test.name}: record after settling shorter than two {WELCH_SEGMENT_S:g} s segments; "
                         f"PSD resolution {result.spectra.resolution_hz:.3g} Hz, one segment (no averaging)")
        return result

    @classmethod
    def report_section(cls, section: SectionInput) -> list[Block]:
        # Tests whose suspension a campaign matrix changed get sensitivity plots, not spectra.
        plain = [a for a in section.analyses if not a.meta.get("parameters")]
        blocks = [Block("h2", f"{cls.title}: key frequencies and spectra")] + _key_frequency_table(section.analyses)
        if plain:
            blocks += _spectra_figures(dataclasses.replace(section, analyses=plain))
        if len(plain) < len(section.analyses):
            blocks += _sensitivity_figures(section)
        from bench.control_section import control_section, varies_control  # lazy: it imports this package

        if varies_control(section.analyses):
            blocks += control_section(section)
        return blocks


def _key_frequency_table(analyses: Sequence[TestAnalysis]) -> list[Block]:
    rows = []
    for a in analyses:
        kf: KeyFrequencies = a.result.key_frequencies
        rows.append((a.name, num(kf.theory_hz[0]), num(kf.test_hz[0]), signed_pct(kf.error_pct[0]),
                     num(kf.theory_hz[1]), num(kf.test_hz[1]), signed_pct(kf.error_pct[1]),
                     " / ".join(num(x) for x in kf.psd_paired_hz), f"{kf.band_hz[0]:.3g}-{kf.band_hz[1]:.3g}",
                     num(kf.resolution_hz, 3)))
    return [Block("h3", "Key frequencies: test against theory"),
            Block("p", "Test: peaks of the sprung mass acceleration per unit road velocity (H1, Welch "
                       f"{WELCH_SEGMENT_S:g} s Hann segments, {WELCH_OVERLAP:.0%} overlap, smoothed 1/8 octave), "
                       f"each within a factor {MODE_PAIRING_FACTOR:g} of its theory mode; '-' = no peak there (e.g. "
                       "a mode above the road's band). Theory: frequency.main_frequencies of the same configuration "
                       "(linear: the SBDS end stops are not in it). Error = 100 (test / theory - 1). The bare-PSD "
                       "column applies the same pairing to the acceleration PSD itself."),
            Block("table", header=("test", "theory f1 [Hz]", "test f1 [Hz]", "error f1 %", "theory f2 [Hz]",
                                   "test f2 [Hz]", "error f2 %", "bare PSD f1 / f2 [Hz]", "band [Hz]",
                                   "resolution [Hz]"), rows=tuple(rows))]


def _spectra_figures(section: SectionInput) -> list[Block]:
    params = section.params
    blocks: list[Block] = [Block("h3", "Spectra")]
    for stem_name, s, o in pairs(section.analyses):
        present: dict[str, RoadResult] = {c: a.result for c, a in (("sbds", s), ("original", o)) if a is not None}
        first = next(iter(present.values()))
        f = first.spectra.freq_hz
        band = (f > 0.2) & (f <= 100.0)
        for out in ("sprung_acc", "inertial_acc"):
            # Records of unequal length have unequal Welch grids: show both on the first one's.
            series = {c: on_grid(f[band], r.spectra.freq_hz, r.spectra.psd[out]) for c, r in present.items()}
            marks = ({c: [x for x in r.key_frequencies.test_hz if x] for c, r in present.items()}
                     if out == "sprung_acc" else None)
            path = plots.curves(section.fig_dir / f"psd_{stem_name}_{out}.png", f[band], series,
                                title=f"PSD of {plots.LABELS[out]}, {stem_name}",
                                ylabel=f"PSD [({CHANNELS[out].unit})^2/Hz]", marks=marks)
            blocks.append(Block("img", f"{stem_name}: PSD of {plots.LABELS[out]}, SBDS against original "
                                       f"(Welch {first.spectra.resolution_hz:.3g} Hz, "
                                       f"{first.spectra.segments} segment(s))", path=path))
        # Transmissibility against theory: where the key frequencies are read.
        grid = first.key_frequencies.freq_hz
        if not len(grid):
            continue
        curves: dict[str, np.ndarray] = {}
        marks_tr: dict[str, list[float]] = {}
        for c, r in present.items():
            kf = r.key_frequencies
            curves[f"{c} test"] = on_grid(grid, kf.freq_hz, np.sqrt(kf.transmissibility))
            marks_tr[f"{c} test"] = [x for x in kf.test_hz if x]
        for c in present:
            h = fr.frequency_response(build_network(params, c), grid, ["sprung_acc"])["sprung_acc"]
            curves[f"{c} theory"] = np.abs(h)
            marks_tr[f"{c} theory"] = list(fr.main_frequencies(params, c))
        path = plots.curves(section.fig_dir / f"transmissibility_{stem_name}.png", grid, curves,
                            title=f"sprung mass acceleration per unit road velocity, {stem_name}",
                            ylabel="|H1| [(m/s^2)/(m/s)]", marks=marks_tr)
        blocks.append(Block("img", f"{stem_name}: |H1| = |G_vy / G_vv| smoothed 1/8 octave (test) against "
                                   "theory; dots: key frequencies", path=path))
    return blocks


#: Outputs a sensitivity figure shows (the study's three comfort / handling / stroke figures).
SENSITIVITY_OUTPUTS = ("sprung_acc", "dynamic_load", "deflection")


def _road_group(a: TestAnalysis) -> str:
    """The road a test played, whatever its matrix changed (``E40``, a replayed file's name)."""
    m = a.meta
    return f"{m['road']}{m['speed_kmh']:g}" if "road" in m else Path(str(m.get("path", a.name))).stem


def _sensitivity_figures(section: SectionInput) -> list[Block]:
    """Each output's RMS against each suspension parameter a campaign matrix swept, per road:
    the swept SBDS tests and the unswept SBDS test at the run's value (markers), the
    unswept original test as the reference without the SBDS (dashed)."""
    base = section.params
    swept: dict[str, list[TestAnalysis]] = {}
    for a in section.analyses:
        own = a.meta.get("parameters") or {}
        if len(own) == 1:
            swept.setdefault(next(iter(own)), []).append(a)
    plain = {(_road_group(a), a.configuration): a for a in section.analyses if not a.meta.get("parameters")}
    rows = []
    blocks: list[Block] = [Block("h3", "Sensitivity to the SBDS parameters"),
                           Block("p", "RMS of each output after settling against each parameter the campaign swept, "
                                      "as a factor of the run's value; markers: with the SBDS (the factor-1 point "
                                      "is the unswept test), dashed: the original suspension (no SBDS) on the "
                                      "same road.")]
    for name, tests in swept.items():
        ref_value = getattr(base, name)
        roads = sorted({_road_group(a) for a in tests})
        panel_data = []
        for out in SENSITIVITY_OUTPUTS:
            series, refs = {}, {}
            for road in roads:
                points = [(a.meta["parameters"][name]["value"] / ref_value, a.rms[out]) for a in tests
                          if _road_group(a) == road and a.configuration == "sbds"]
                if (road, "sbds") in plain:
                    points.append((1.0, plain[(road, "sbds")].rms[out]))
                points.sort()
                if points:
                    series[f"{road} SBDS"] = (np.array([p[0] for p in points]), np.array([p[1] for p in points]))
                    rows += [(name, road, out, f"{x:g}", num(y)) for x, y in points]
                if (road, "original") in plain:
                    refs[f"{road} original"] = plain[(road, "original")].rms[out]
            panel_data.append((f"RMS {plots.LABELS[out]} [{CHANNELS[out].unit}]", series, refs))
        path = plots.panels(section.fig_dir / f"sensitivity_{name}.png", panel_data,
                            title=f"Sensitivity to {name} (run value {ref_value:g})",
                            xlabel=f"{name} / {ref_value:g}")
        blocks.append(Block("img", f"RMS outputs against {name}", path=path))
    blocks.append(Block("table", header=("parameter", "road", "output", "factor", "RMS"), rows=tuple(rows)))
    return blocks


@dataclasses.dataclass(frozen=True)
class RandomRoad(RoadProcedure):
    """An ISO 8608 random road played by the exciter (PHYSICS.md: D 60, E 40, F 20 km/h).

    Attributes
    ----------
    road : str
        ISO 8608 class ``A`` .. ``H`` (paper bench roads: D, E, F).
    speed_kmh : float
        Vehicle speed [km/h] (paper: 60, 40, 20 with D, E, F).
    duration_s : float
        Record length [s] (paper: 20 s).
    seed : int
        Seed of the road's random phases (assumed; a campaign's default seed applies).
    method : str
        Road generator (``harmonic``: band-limited to the ISO range, see ``roads``).
    settle_s : float, optional
        Time skipped at the start [s]; None: derived from the suspension's slowest mode.
    """

    name: ClassVar[str] = "random_road"
    title: ClassVar[str] = "Random roads"

    road: str = bounded("E", choices=tuple(GD_N0_M3), doc="ISO 8608 class")
    speed_kmh: float = bounded(40.0, lo=0.0, hi=150.0, lo_open=True, unit="km/h", doc="paper bench road E 40")
    duration_s: float = bounded(20.0, lo=0.0, hi=2000.0, lo_open=True, unit="s", doc="paper: 20 s")
    seed: int = bounded(0, lo=0, hi=2**63 - 1, doc="assumed")
    method: str = bounded("harmonic", choices=METHODS, doc="road generator")
    settle_s: float | None = bounded(None, lo=0.0, hi=60.0, unit="s", doc="None: derived")

    def __post_init__(self) -> None:
        self.road_spec()  # validates rate, band and duration together, before any run

    label_keys: ClassVar[tuple[str, ...]] = ("road", "speed_kmh")

    def label(self) -> str:
        return f"{self.name}_{self.road}{self.speed_kmh:g}"

    def road_spec(self, rate_hz: float = DAQ_RATE_HZ) -> RoadSpec:
        """The road generator's spec for this test.

        Raises
        ------
        ConfigError
            A duration too short for the band, too many samples, a rate too low.
        """
        return RoadSpec(road_class=self.road, speed_kmh=self.speed_kmh, duration_s=self.duration_s,
                        rate_hz=rate_hz, seed=self.seed, method=self.method)  # type: ignore[arg-type]

    def check(self, rate_hz: float) -> None:
        self.road_spec(rate_hz)

    def _drive(self, params: SuspensionParameters, configuration: str, rate_hz: float) -> Drive:
        rig = RigSetup(sbds=configuration == "sbds")
        settle = self.settle_s if self.settle_s is not None else derived_settle_s(params, rig)
        if settle >= self.duration_s:
            raise ConfigError(f"settling {settle:.3g} s leaves nothing of {self.duration_s:g} s to analyse; "
                              f"allowed: duration_s > settle_s", key="duration_s")
        prof = generate_road(self.road_spec(rate_hz))
        return self._road_drive(prof.zr_m, prof.source, rig, settle, rate_hz)

    @classmethod
    def _identity_fields(cls, meta: Mapping[str, Any]) -> dict[str, Any]:
        return {"road": str(meta.get("road")), "speed_kmh": json_number(meta.get("speed_kmh"))}


__all__ = ["EXCITED_FRACTION", "KEY_BAND_HZ", "KEY_GRID_POINTS_PER_OCTAVE", "KEY_SMOOTHING_OCTAVES",
           "KeyFrequencies", "MODE_PAIRING_FACTOR", "RandomRoad", "RoadProcedure", "RoadResult", "excited_band_hz",
           "key_frequencies"]
