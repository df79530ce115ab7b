"""The bench's data model: one test's recording (:class:`TestData`) and its analysis (:class:`TestAnalysis`).

The runner builds a TestData from the DAQ recording of each test; a procedure's analysis
(``bench.procedures``) turns it into a TestAnalysis; ``bench.results`` writes those as
``results.json`` and ``bench.report`` as the report.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar

import numpy as np
import numpy.typing as npt

from firmware_sim.physics.parameters import SuspensionParameters
from protocols.errors import RecordError
from protocols.rig_wire import CONFIGURATIONS

FloatArray = npt.NDArray[np.float64]


@dataclasses.dataclass
class TestIdentity:
    """What names one test run, in its recording and in its analysis.

    Attributes
    ----------
    name : str
        Unique test name (``random_road_E40_sbds``).
    protocol : str
        The registry name of its procedure (the campaign's ``protocol``); checked when it
        is analysed.
    configuration : {'sbds', 'original'}
        SBDS fitted or removed.
    meta : dict
        Procedure parameters and run settings (``frequency_hz``, ``amplitude_m``, ``road``,
        ``speed_kmh``, ``duration_s``, ``seed``, ``duty``, ``damping_n_s_per_m``,
        ``control_law``, ``settle_s`` ...).
    """

    __test__: ClassVar[bool] = False  # not a pytest test class

    name: str
    protocol: str
    configuration: str
    meta: dict[str, Any]


@dataclasses.dataclass
class TestData(TestIdentity):
    """One test's recording, as the HIL runner and the DAQ recorder produce it.

    Attributes
    ----------
    rate_hz : float
        Sample rate of every channel [Hz].
    channels : dict
        Channel name -> samples, SI units (the names of ``protocols.daq_channels``; the
        duty sweep's synthesized recordings add ``duty``). NaN marks a DAQ gap.
    gaps : list of (float, float)
        ``(t_start_s, t_end_s)`` of the stretches the DAQ checker found missing.
    faults : list of str
        Faults seen during the test.

    Raises
    ------
    RecordError
        Unknown configuration, non-positive rate, channels of unequal length.
    """

    rate_hz: float
    channels: dict[str, FloatArray]
    gaps: list[tuple[float, float]] = dataclasses.field(default_factory=list)
    faults: list[str] = dataclasses.field(default_factory=list)

    def __post_init__(self) -> None:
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

    def suspension(self, params: SuspensionParameters) -> SuspensionParameters:
        """The suspension this test ran: ``params`` with the values the recording says its
        campaign matrix set (``meta['parameters'][name]['value']``; none: ``params``)."""
        own = self.meta.get("parameters") or {}
        return params.replace(**{name: float(v["value"]) for name, v in own.items()}) if own else params


@dataclasses.dataclass
class TestAnalysis(TestIdentity):
    """Everything measured in one test.

    Attributes
    ----------
    settle_s : float
        Time skipped [s].
    rms : dict
        Output -> RMS after ``settle_s`` (procedures on the suspension; empty otherwise).
    result : object or None
        The procedure's own result (``RoadResult``, ``ForceLoop``, ``FrequencyPointResult``,
        ``BufferIdentification``, ``DutySweepResult``; see each procedure's module).
    gaps : list of (float, float)
        The recording's DAQ gaps, ``(t_start_s, t_end_s)``.
    faults : list of str
        The recording's faults.
    notes : list of str
        What the analysis had to assume or could not do.
    energy : object or None
        The absorber's energy ledger over the test (``bench.energy.EnergyLedger``); None
        when the recording has no ledger channels.
    """

    settle_s: float
    rms: dict[str, float] = dataclasses.field(default_factory=dict)
    result: Any = None
    gaps: list[tuple[float, float]] = dataclasses.field(default_factory=list)
    faults: list[str] = dataclasses.field(default_factory=list)
    notes: list[str] = dataclasses.field(default_factory=list)
    energy: Any = None


__all__ = ["FloatArray", "TestAnalysis", "TestData", "TestIdentity"]
