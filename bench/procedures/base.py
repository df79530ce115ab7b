"""The base of every bench procedure, and what procedures share: the drive, settling, drive files.

A procedure is a frozen dataclass of its parameters (``runtime.config.bounded`` fields:
units, allowed ranges, provenance) that subclasses :class:`Procedure`. Its template
methods do what every procedure does the same way and call the hooks a subclass fills:

- :meth:`Procedure.drive` checks the configuration, then ``_drive`` builds what the rig
  plays (:class:`Drive`: the exciter displacement, the rig set-up, the settling time);
- :meth:`Procedure.analyse` skips the settling, takes the RMS of ``rms_outputs``, then
  ``_measure`` computes the procedure's own result;
- :meth:`Procedure.result_entry` writes one ``results.json`` entry around the result's
  ``json_fields()``;
- :meth:`Procedure.report_section` is the procedure's part of the run report.

Settling: unless a procedure's ``settle_s`` is given, it is derived from the rig's own
dynamics: ``SETTLE_TIME_CONSTANTS`` time constants of its slowest mode (the smallest
decay rate ``-Re(lambda)`` of the linear network in the rig set-up), so that the start
transient has decayed to ``exp(-3) = 5 %``; a sine adds its ramp-in.
"""

from __future__ import annotations

import dataclasses
import math
import types
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from bench.document import Block
from bench.energy import energy_ledger
from bench.signals import rms
from bench.testdata import FloatArray, TestAnalysis, TestData
from firmware_sim.physics.network import build_network
from firmware_sim.physics.parameters import SuspensionParameters, load_parameters
from firmware_sim.physics.timedomain import continuous_model
from protocols.errors import ConfigError
from protocols.rig_wire import CONFIGURATIONS, EXCITER_STROKE_M, RigSetup

#: DAQ and plant rate [Hz] (paper: the DH5929N at 10 kHz; plant step 1e-4 s).
DAQ_RATE_HZ = 10_000.0

#: Time constants of the slowest rig mode skipped before analysis (assumed: the start
#: transient is down to exp(-3) = 5 % of its initial size).
SETTLE_TIME_CONSTANTS = 3.0

#: Drive files of roads and replays are high-passed here before upload, as rig drive files
#: are: the exciter cannot follow the road's sub-hertz undulation within its stroke, and the
#: suspension moves rigidly there anyway (assumed 0.3 Hz, 2nd-order Butterworth run forwards
#: and backwards: 0.4 % attenuation at the 1.2 Hz body mode, none above).
DRIVE_HIGHPASS_HZ = 0.3
#: Cosine fade at both ends of a prepared drive, so it starts and ends at rest [s] (assumed).
DRIVE_FADE_S = 0.5


@dataclasses.dataclass(frozen=True)
class DutySegment:
    """A stretch of a duty sweep during which the controller holds one duty.

    Attributes
    ----------
    t_start_s, t_end_s : float
        Start and end of the stretch [s].
    duty : float
        Duty held, in [0, 1].
    analyse_from_s : float
        Where the analysis of this stretch starts (after its settling cycles) [s].
    """

    t_start_s: float
    t_end_s: float
    duty: float
    analyse_from_s: float


@dataclasses.dataclass(frozen=True, eq=False)
class Drive:
    """What the rig plays for one test run.

    Attributes
    ----------
    zr_m : ndarray
        Exciter displacement at ``rate_hz`` from t = 0 [m].
    rate_hz : float
        Sample rate of ``zr_m`` (the DAQ and plant rate) [Hz].
    rig : RigSetup
        The rig set-up the drive is played in.
    settle_s : float
        Time the analysis skips at the start [s].
    duty_schedule : tuple of DutySegment
        Duties to hold (duty sweep only; empty otherwise: the campaign's control law acts).
    source : str
        Where the excitation came from (road spec, sine, file).
    """

    zr_m: FloatArray
    rate_hz: float
    rig: RigSetup
    settle_s: float
    duty_schedule: tuple[DutySegment, ...] = ()
    source: str = ""

    @property
    def duration_s(self) -> float:
        """Time the drive lasts when played [s]."""
        return len(self.zr_m) / self.rate_hz


def slowest_decay_rate_per_s(params: SuspensionParameters, configuration: str, *, sprung_fixed: bool = False,
                             torsion_bar: bool = True) -> float:
    """Smallest decay rate ``-Re(lambda)`` of the linear rig network [1/s].

    Raises
    ------
    ConfigError
        Unknown configuration, or a network with an undamped or unstable mode.
    """
    net = build_network(params, configuration, sprung_fixed=sprung_fixed, torsion_bar=torsion_bar)
    rates = -np.linalg.eigvals(continuous_model(net).A).real
    if not np.all(rates > 0):
        raise ConfigError(f"the {net.name} rig has an undamped mode; give settle_s explicitly", key="settle_s")
    return float(np.min(rates))


def derived_settle_s(params: SuspensionParameters, rig: RigSetup) -> float:
    """Settling time of a rig set-up: ``SETTLE_TIME_CONSTANTS`` over its slowest decay rate [s].

    Raises
    ------
    ConfigError
        The rig network has an undamped or unstable mode.
    """
    rate = slowest_decay_rate_per_s(params, rig.configuration, sprung_fixed=rig.sprung_fixed,
                                    torsion_bar=rig.torsion_bar)
    return SETTLE_TIME_CONSTANTS / rate


def prepare_drive(zr_m: FloatArray, rate_hz: float, *, highpass_hz: float = DRIVE_HIGHPASS_HZ,
                  fade_s: float = DRIVE_FADE_S) -> FloatArray:
    """A road or time history made playable: mean and sub-``highpass_hz`` content removed,
    faded in and out.

    Raises
    ------
    ConfigError
        The prepared drive still exceeds the exciter stroke (``protocols.rig_wire.EXCITER_STROKE_M``).
    """
    from scipy.signal import butter, sosfiltfilt

    z = np.asarray(zr_m, dtype=float) - float(np.mean(zr_m))
    if len(z) > 30:
        sos = butter(2, highpass_hz, btype="highpass", fs=rate_hz, output="sos")
        z = sosfiltfilt(sos, z)
    n_fade = min(int(fade_s * rate_hz), len(z) // 4)
    if n_fade > 1:
        ramp = 0.5 - 0.5 * np.cos(np.linspace(0.0, np.pi, n_fade))
        z[:n_fade] *= ramp
        z[-n_fade:] *= ramp[::-1]
    peak = float(np.max(np.abs(z))) if len(z) else 0.0
    if peak > EXCITER_STROKE_M:
        raise ConfigError(f"drive reaches {peak:.3g} m after the {highpass_hz:g} Hz high-pass; allowed: "
                          f"+-{EXCITER_STROKE_M:g} m (exciter stroke): a milder road class or lower speed",
                          key="road")
    return z


def sine_duration_s(freq_hz: float, ramp_cycles: float, settle_s: float, cycles: int) -> float:
    """Length of a sine drive: its ramp-in, the settling time and the analysed cycles [s]."""
    return ramp_cycles / freq_hz + settle_s + cycles / freq_hz


def json_number(x: Any) -> float | None:
    """A JSON number, or None for missing, NaN and inf (JSON has no NaN)."""
    if x is None:
        return None
    v = float(x)
    return v if math.isfinite(v) else None


@dataclasses.dataclass(frozen=True)
class SectionInput:
    """What a procedure's report section is made from.

    Attributes
    ----------
    analyses : sequence of TestAnalysis
        The analyses of this procedure's tests, in run order.
    tests : mapping
        Every recording of the run by test name.
    params : SuspensionParameters
        The theory parameters.
    fig_dir : Path
        Where figures go.
    """

    analyses: Sequence[TestAnalysis]
    tests: Mapping[str, TestData]
    params: SuspensionParameters
    fig_dir: Path


class Procedure:
    """Base of every procedure dataclass (subclasses add their parameters as fields).

    Attributes
    ----------
    name : str
        Registry name (the campaign's ``protocol`` value).
    allowed_configurations : tuple of str
        Configurations the procedure can run in.
    default_configurations : tuple of str
        Configurations a campaign test runs when it names none.
    sweep_keys : mapping
        Parameters a campaign may give as a list (one test per value) -> the values used
        when the campaign leaves the parameter out.
    rms_outputs : tuple of str
        Outputs whose RMS the analysis reports (the procedures on the whole suspension).
    label_keys : tuple of str
        Parameters :meth:`label` shows (a campaign matrix over them needs no name suffix).
    """

    name: ClassVar[str] = ""
    allowed_configurations: ClassVar[tuple[str, ...]] = CONFIGURATIONS
    default_configurations: ClassVar[tuple[str, ...]] = CONFIGURATIONS
    sweep_keys: ClassVar[Mapping[str, tuple[Any, ...]]] = types.MappingProxyType({})
    rms_outputs: ClassVar[tuple[str, ...]] = ()
    label_keys: ClassVar[tuple[str, ...]] = ()

    # -- parameters ------------------------------------------------------------------------------
    def label(self) -> str:
        """Test name stem, unique within a campaign for distinct parameters (e.g. ``random_road_E40``)."""
        return self.name

    def meta(self) -> dict[str, Any]:
        """The procedure's parameters as recorded in ``TestData.meta``."""
        return dataclasses.asdict(self)  # type: ignore[call-overload]

    def check(self, rate_hz: float) -> None:
        """Checks a campaign makes before anything runs, beyond each field's range (none by default).

        Raises
        ------
        ConfigError
            The parameters cannot make a drive at ``rate_hz``.
        """

    def resolve_paths(self, base_dir: Path) -> Procedure:
        """This procedure with relative file parameters made relative to ``base_dir`` (none by default).

        Raises
        ------
        ConfigError
            A named file does not exist.
        """
        return self

    # -- the drive -------------------------------------------------------------------------------
    def drive(self, params: SuspensionParameters, *, configuration: str = "sbds",
              rate_hz: float = DAQ_RATE_HZ) -> Drive:
        """The exciter displacement and rig set-up of one run.

        Parameters
        ----------
        params : SuspensionParameters
            The suspension on the rig (settling times derive from it).
        configuration : {'sbds', 'original'}
            SBDS fitted or removed.
        rate_hz : float
            DAQ and plant rate [Hz].

        Raises
        ------
        ConfigError
            Configuration not allowed for the procedure, or a drive the rig cannot play.
        """
        if configuration not in self.allowed_configurations:
            raise ConfigError(f"configuration {configuration!r} is not allowed for {self.name}; allowed: "
                              f"{', '.join(self.allowed_configurations)}", key="configurations")
        return self._drive(params, configuration, rate_hz)

    def _drive(self, params: SuspensionParameters, configuration: str, rate_hz: float) -> Drive:
        raise NotImplementedError

    # -- the analysis ----------------------------------------------------------------------------
    @classmethod
    def analyse(cls, test: TestData, params: SuspensionParameters | None = None, *,
                settle_s: float | None = None) -> TestAnalysis:
        """Everything this procedure measures in one recording.

        Parameters
        ----------
        test : TestData
            A recording of this procedure.
        params : SuspensionParameters, optional
            Theory parameters (default: shipped).
        settle_s : float, optional
            Time skipped [s]; default ``test.settle_s()``.

        Raises
        ------
        RecordError
            A channel the procedure needs is missing, or nothing is left after settling.
        """
        p = test.suspension(params or load_parameters())
        s = test.settle_s() if settle_s is None else float(settle_s)
        out = TestAnalysis(test.name, test.protocol, test.configuration, test.meta, s, gaps=list(test.gaps),
                           faults=list(test.faults))
        if cls.rms_outputs:
            out.rms = rms(test, s, cls.rms_outputs)
        out.result = cls._measure(test, p, s, out.notes)
        out.energy = energy_ledger(test)
        if test.gaps:
            out.notes.append(f"{test.name}: {len(test.gaps)} DAQ gap(s); gap samples are left out of RMS and spectra")
        return out

    @classmethod
    def _measure(cls, test: TestData, params: SuspensionParameters, settle_s: float, notes: list[str]) -> Any:
        """The procedure's own result (None: RMS only), with a ``json_fields()`` method giving its
        ``results.json`` fields; may append to ``notes``."""
        return None

    # -- results.json ----------------------------------------------------------------------------
    @classmethod
    def result_entry(cls, a: TestAnalysis) -> dict[str, Any]:
        """One entry of ``results.json`` (the schema of ``bench.results.results_json``)."""
        entry: dict[str, Any] = {"name": a.name, "protocol": a.protocol, "configuration": a.configuration}
        entry.update(cls._identity_fields(a.meta))
        if a.meta.get("parameters"):  # set by a campaign matrix: the values this test ran with
            entry["parameters"] = {k: json_number(v.get("value")) for k, v in a.meta["parameters"].items()}
        if a.rms:
            entry["rms"] = {k: json_number(a.rms.get(k)) for k in cls.rms_outputs}
        if a.result is not None:
            entry.update(a.result.json_fields())
        if a.energy is not None:
            entry["energy"] = a.energy.json_fields()
        entry["settle_s"] = json_number(a.settle_s)
        entry["gaps"] = [[json_number(g0), json_number(g1)] for g0, g1 in a.gaps]
        entry["faults"] = list(a.faults)
        return entry

    @classmethod
    def _identity_fields(cls, meta: Mapping[str, Any]) -> dict[str, Any]:
        """What tells the entry apart from others of its procedure: ``frequency_hz`` where the meta has one."""
        return {"frequency_hz": json_number(meta["frequency_hz"])} if "frequency_hz" in meta else {}

    # -- the report ------------------------------------------------------------------------------
    @classmethod
    def report_section(cls, section: SectionInput) -> list[Block]:
        """This procedure's part of the run report (nothing by default).

        Raises
        ------
        RecordError
            A recording lacks a channel the section plots.
        """
        return []


__all__ = ["DAQ_RATE_HZ", "DRIVE_FADE_S", "DRIVE_HIGHPASS_HZ", "Drive", "DutySegment", "Procedure",
           "SETTLE_TIME_CONSTANTS", "SectionInput", "derived_settle_s", "json_number", "prepare_drive",
           "sine_duration_s", "slowest_decay_rate_per_s"]
