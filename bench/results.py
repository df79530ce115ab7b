"""Analyse a run's recordings, each by its own procedure, and write them as ``results.json``."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from bench.procedures import PROCEDURE_NAMES, procedure_class
from bench.procedures.base import Procedure
from bench.testdata import TestAnalysis, TestData
from firmware_sim.physics.parameters import SuspensionParameters, load_parameters
from protocols.errors import ConfigError, RecordError


def procedure_of(test: TestData | TestAnalysis) -> type[Procedure]:
    """The procedure a recording (or its analysis) names.

    Raises
    ------
    RecordError
        It names no registered procedure.
    """
    try:
        return procedure_class(test.protocol)
    except ConfigError:
        raise RecordError(f"{test.name}: protocol {test.protocol!r} unknown; allowed: "
                          f"{', '.join(PROCEDURE_NAMES)}") from None


def analyse(test: TestData, params: SuspensionParameters | None = None, *,
            settle_s: float | None = None) -> TestAnalysis:
    """Everything the test's procedure measures in its recording (:meth:`Procedure.analyse`).

    Raises
    ------
    RecordError
        Unknown procedure, a channel the procedure needs is missing, or nothing is left
        after settling.
    """
    return procedure_of(test).analyse(test, params, settle_s=settle_s)


def analyse_all(tests: Sequence[TestData], params: SuspensionParameters | None = None) -> list[TestAnalysis]:
    """:func:`analyse` every test with the same parameters."""
    p = params or load_parameters()
    return [analyse(t, p) for t in tests]


def results_json(tests: Sequence[TestAnalysis | TestData], params: SuspensionParameters | None = None
                 ) -> dict[str, Any]:
    """The run's results in the ``results.json`` schema.

    ``{"tests": [{"name", "protocol", "configuration", "frequency_hz", "road", "speed_kmh",
    "rms": {sprung_acc, dynamic_load, deflection, inertial_acc, absorber_force},
    "key_frequencies_hz": {"test": [f1, f2], "theory": [f1, f2]},
    "identified": {"k_n_per_m", "c_ns_per_m"}}]}``; fields that do not apply are left out,
    a key frequency not found is null, and further results stand under additional keys
    (``key_frequencies_error_pct``, ``identified_suspension``, ``force_loop``,
    ``frequency_point``, ``duty_sweep``, ``settle_s``, ``gaps``, ``faults``). Each entry is
    its procedure's :meth:`Procedure.result_entry`.

    Parameters
    ----------
    tests : sequence of TestAnalysis or TestData
        Analyses (recordings are analysed first with ``params``).
    params : SuspensionParameters, optional
        Theory parameters for recordings given unanalysed.

    Raises
    ------
    RecordError
        A recording given unanalysed cannot be analysed.
    """
    p = params
    out = []
    for t in tests:
        if isinstance(t, TestData):
            p = p or load_parameters()
            t = analyse(t, p)
        out.append(procedure_of(t).result_entry(t))
    return {"tests": out}


__all__ = ["analyse", "analyse_all", "procedure_of", "results_json"]
