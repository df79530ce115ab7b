"""The report's verdict: the run's headline figures, and PASS/FAIL against the campaign's targets.

What a reader needs in ten seconds, first in report.md / report.html and in results.json:

- the RMS change with against without the SBDS, ``100 (SBDS / original - 1)``, of sprung
  acceleration, dynamic load and deflection for every road (random roads and replayed
  ones) run both ways; the other procedures' comparisons follow in their own sections;
- every key frequency a road test finds, against theory, ``100 (test / theory - 1)``; one
  it cannot find (a road that does not excite that mode) is shown and left unchecked;
- each figure beside the target the campaign file states for it (``[campaign.targets]``,
  :class:`bench.campaign.CampaignTargets`) and whether it holds; the verdict is PASS when
  every target has figures and all of them hold, FAIL when one misses, and "no targets"
  when the campaign states none (the figures still lead the report).

A target without a single figure to check (say a key-frequency target in a campaign
without road tests) is reported as not checked and makes the verdict FAIL: a claim the
run cannot support is not passed.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

from bench.campaign import CampaignTargets
from bench.document import Block, change_pct, pairs, signed_pct
from bench.testdata import TestAnalysis

#: Procedures whose with/without comparison heads the report: the roads.
ROAD_PROCEDURES = frozenset({"random_road", "replay"})
#: Outputs compared with against without the SBDS in the headline, with their target field.
HEADLINE_OUTPUTS: tuple[tuple[str, str], ...] = (
    ("sprung_acc", "sprung_acc_change_pct"), ("dynamic_load", "dynamic_load_change_pct"),
    ("deflection", "deflection_change_pct"))
PASS, FAIL, NO_TARGETS = "PASS", "FAIL", "no targets"


@dataclasses.dataclass(frozen=True)
class Figure:
    """One headline figure.

    Attributes
    ----------
    what : str
        E.g. ``"sprung_acc RMS change"``, ``"key frequency f1 error"``.
    test : str
        The test (stem for a with/without pair).
    value_pct : float
        The figure [%] (NaN when it could not be formed).
    target : str
        The bound as stated (``"<= -5 %"``), or "" without one.
    holds : bool or None
        Whether it meets the target (None: no target).
    """

    what: str
    test: str
    value_pct: float
    target: str
    holds: bool | None


@dataclasses.dataclass(frozen=True)
class Verdict:
    """The verdict on a run.

    Attributes
    ----------
    result : str
        ``PASS``, ``FAIL`` or ``no targets``.
    figures : list of Figure
    unchecked : list of str
        Targets stated without a figure in this run to check them against.
    """

    result: str
    figures: list[Figure]
    unchecked: list[str]

    @property
    def checked(self) -> list[Figure]:
        """The figures that have a target."""
        return [f for f in self.figures if f.holds is not None]

    def summary(self) -> str:
        """One sentence: the verdict and what it rests on."""
        checked = self.checked
        if self.result == NO_TARGETS:
            return ("No targets: the campaign file states none ([campaign.targets]); the headline figures follow "
                    "without a verdict.")
        missed = [f for f in checked if not f.holds]
        text = f"{self.result}: {len(checked) - len(missed)} of {len(checked)} figures meet their targets"
        if missed:
            text += "; missed: " + ", ".join(f"{f.test} {f.what} {signed_pct(f.value_pct)} % (target {f.target})"
                                             for f in missed)
        if self.unchecked:
            text += "; not checked (no figure in this run): " + ", ".join(self.unchecked)
        return text + "."

    def json(self) -> dict[str, Any]:
        """For ``results.json``."""
        return {"result": self.result, "summary": self.summary(), "unchecked": list(self.unchecked),
                "figures": [{"what": f.what, "test": f.test,
                             "value_pct": f.value_pct if math.isfinite(f.value_pct) else None,
                             "target": f.target or None, "holds": f.holds} for f in self.figures]}


def _check(value: float, bound: float | None, *, absolute: bool = False) -> tuple[str, bool | None]:
    if bound is None:
        return "", None
    shown = f"|error| <= {bound:g} %" if absolute else f"<= {bound:+g} %"
    if not math.isfinite(value):
        return shown, False
    return shown, (abs(value) if absolute else value) <= bound


def judge(analyses: Sequence[TestAnalysis], targets: CampaignTargets | None) -> Verdict:
    """The headline figures of ``analyses`` and the verdict against ``targets``.

    Parameters
    ----------
    analyses : sequence of TestAnalysis
        Every analysed test of the run.
    targets : CampaignTargets, optional
        The campaign's targets (None: none stated).

    Returns
    -------
    Verdict
    """
    targets = targets or CampaignTargets()
    figures: list[Figure] = []
    for stem, sbds, original in pairs([a for a in analyses if a.protocol in ROAD_PROCEDURES]):
        if sbds is None or original is None or not sbds.rms or not original.rms:
            continue
        for output, field in HEADLINE_OUTPUTS:
            if output not in sbds.rms or output not in original.rms:
                continue
            value = change_pct(sbds.rms[output], original.rms[output])
            value = math.nan if value is None else float(value)
            shown, holds = _check(value, getattr(targets, field))
            figures.append(Figure(f"{output} RMS change", stem, value, shown, holds))
    for a in analyses:
        key = getattr(a.result, "key_frequencies", None)
        if key is None:
            continue
        for i, (err, theory) in enumerate(zip(key.error_pct, key.theory_hz, strict=False), start=1):
            value = math.nan if err is None else float(err)
            shown, holds = _check(value, targets.key_frequency_error_pct, absolute=True)
            holds = None if err is None else holds  # not found: no evidence either way
            figures.append(Figure(f"key frequency f{i} error (theory {theory:.2f} Hz)", a.name, value, shown,
                                  holds))
    used = {field for output, field in HEADLINE_OUTPUTS
            if any(f.what == f"{output} RMS change" and f.holds is not None for f in figures)}
    if any(f.what.startswith("key frequency") and f.holds is not None for f in figures):
        used.add("key_frequency_error_pct")
    used |= _control_figures(analyses, targets, figures)
    stated = {f.name: getattr(targets, f.name) for f in dataclasses.fields(CampaignTargets)
              if f.name != "law" and getattr(targets, f.name) is not None}
    unchecked = [f"{name} = {bound:g}" for name, bound in stated.items() if name not in used]
    if not stated:
        result = NO_TARGETS
    elif unchecked or any(f.holds is False for f in figures):
        result = FAIL
    else:
        result = PASS
    return Verdict(result, figures, unchecked)


#: Control outputs of the headline (a law against the fixed damper), with their target field.
CONTROL_OUTPUTS: tuple[tuple[str, str], ...] = (
    ("sprung_acc", "law_sprung_acc_change_pct"), ("dynamic_load", "law_dynamic_load_change_pct"),
    ("deflection", "law_deflection_change_pct"))


def _control_figures(analyses: Sequence[TestAnalysis], targets: CampaignTargets, figures: list[Figure]) -> set[str]:
    """Add the control headline (the judged law against the fixed damper per road, and every
    test's energy ledger residual) to ``figures``; return the target fields they checked."""
    from bench.control_section import law_changes, varies_control  # lazy: it imports the procedures

    used: set[str] = set()
    if varies_control(analyses):
        law = targets.law or _default_law()
        fields = dict(CONTROL_OUTPUTS)
        for road, label, output, value in law_changes(analyses, law):
            shown, holds = _check(value, getattr(targets, fields[output]))
            figures.append(Figure(f"{output} RMS change, {label} against fixed", f"{road} sbds", value, shown, holds))
            used |= {fields[output]} if holds is not None else set()
    for a in analyses:
        energy = getattr(a, "energy", None)
        if energy is None:
            continue
        shown, holds = _check(energy.residual_pct, targets.ledger_residual_pct, absolute=True)
        figures.append(Figure("energy ledger residual", a.name, energy.residual_pct, shown, holds))
        used |= {"ledger_residual_pct"} if holds is not None else set()
    return used


def _default_law() -> str:
    from controller.config import ControllerConfig

    return ControllerConfig().law


def verdict_blocks(verdict: Verdict) -> list[Block]:
    """The report's first section: the verdict, then the headline figures."""
    blocks = [Block("h2", f"Verdict: {verdict.result}"), Block("p", verdict.summary())]
    if not verdict.figures:
        return blocks + [Block("p", "No headline figures: no test ran both with and without the SBDS, and no "
                                    "road test found a key frequency.")]
    rows = tuple((f.test, f.what, f"{signed_pct(f.value_pct)} %" if math.isfinite(f.value_pct) else "not found",
                  f.target or "-", ("not checked" if f.target else "-") if f.holds is None
                  else ("PASS" if f.holds else "FAIL"))
                 for f in verdict.figures)
    return blocks + [
        Block("p", "RMS change = 100 (SBDS / original - 1), negative: the SBDS lowers the output; a law against "
                   "fixed: 100 (law / fixed - 1), means over the seeds; key frequency error = 100 (test / theory - "
                   "1); energy ledger residual = work in minus stored minus heat, over the work in. Details "
                   "follow."),
        Block("table", header=("test", "figure", "value", "target", "result"), rows=rows)]


__all__ = ["CONTROL_OUTPUTS", "FAIL", "Figure", "HEADLINE_OUTPUTS", "NO_TARGETS", "PASS", "Verdict", "judge", "verdict_blocks"]
