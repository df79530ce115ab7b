"""The run report: ``report.md``, a self-contained ``report.html`` and ``results.json``.

What a person reads first after a campaign (SYSTEM.md "What a run leaves behind"): the
verdict (:mod:`bench.verdict`: headline figures, PASS/FAIL against the campaign's targets), the
comparison of the outputs with against without the SBDS, each procedure's own section
(asked of the procedure, ``Procedure.report_section``), the loop timing and every fault
and DAQ gap. Both documents are rendered from one list of blocks (``bench.document``).
"""

from __future__ import annotations

import datetime
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from bench.document import Block, change_pct, html_page, markdown, num, pairs, signed_pct
from bench.procedures import PROCEDURE_NAMES, procedure_class
from bench.procedures.base import SectionInput
from bench.results import analyse_all, results_json
from bench.signals import OUTPUTS
from bench.testdata import TestAnalysis, TestData
from bench.verdict import judge, verdict_blocks
from firmware_sim.physics.parameters import SuspensionParameters, load_parameters
from protocols.daq_channels import CHANNELS

#: Sub-folder of the run directory holding the PNG figures.
FIGURES_DIR = "figures"


# -- sections --------------------------------------------------------------------------------------


def _overview(analyses: Sequence[TestAnalysis], tests: Sequence[TestData]) -> list[Block]:
    duration = {t.name: t.duration_s for t in tests}
    rows = tuple((a.name, a.protocol, a.configuration, num(duration.get(a.name), 3), num(a.settle_s, 3),
                  str(len(a.faults)), str(len(a.gaps))) for a in analyses)
    return [Block("h2", "Tests"),
            Block("table", header=("test", "protocol", "configuration", "recorded [s]", "settle skipped [s]",
                                   "faults", "DAQ gaps"), rows=rows)]


def _comparison(analyses: Sequence[TestAnalysis]) -> list[Block]:
    """RMS of every output with against without the SBDS, for each test run both ways."""
    both = [(name, s, o) for name, s, o in pairs(analyses) if s is not None and o is not None and s.rms and o.rms]
    if not both:
        return [Block("h2", "With against without SBDS"),
                Block("p", "No test ran in both configurations.")]
    header = ["test"] + [f"{o} [{CHANNELS[o].unit}] sbds / original / change %" for o in OUTPUTS]
    rows = []
    for name, s, o in both:
        assert s is not None and o is not None
        cells = [name]
        for out in OUTPUTS:
            cells.append(f"{num(s.rms[out])} / {num(o.rms[out])} / {signed_pct(change_pct(s.rms[out], o.rms[out]))}")
        rows.append(tuple(cells))
    return [Block("h2", "With against without SBDS (RMS after settling)"),
            Block("p", "Percent change = 100 (SBDS / original - 1): negative means the SBDS lowers the output."),
            Block("table", header=tuple(header), rows=tuple(rows))]


def _procedure_sections(analyses: Sequence[TestAnalysis], tests: Sequence[TestData], params: SuspensionParameters,
                        fig_dir: Path) -> list[Block]:
    """Each procedure's own section, in registry order, for the procedures the run has."""
    by_name = {t.name: t for t in tests}
    blocks: list[Block] = []
    for name in PROCEDURE_NAMES:
        mine = [a for a in analyses if a.protocol == name]
        if mine:
            blocks += procedure_class(name).report_section(SectionInput(mine, by_name, params, fig_dir))
    return blocks


def _flatten(d: Mapping[str, Any], prefix: str = "") -> list[tuple[str, str]]:
    out: list[tuple[str, str]] = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out += _flatten(v, key + ".")
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            out.append((key, num(v, 5)))
        else:
            out.append((key, str(v)))
    return out


def _energy(analyses: Sequence[TestAnalysis]) -> list[Block]:
    """The absorber's energy ledger of every test whose recording has one (bench.energy)."""
    rows = [(a.name, num(a.energy.energy_in_j), num(a.energy.stored_j), num(a.energy.heat_rh_j),
             num(a.energy.heat_rb_j), num(a.energy.heat_rm_j), num(a.energy.harvested_power_w),
             num(a.energy.residual_pct, 3)) for a in analyses if a.energy is not None]
    if not rows:
        return []
    return [Block("h2", "Energy ledger"),
            Block("p", "What the absorber did with the work put into it over each test: into the storage "
                       "(regeneration), heat in Rh (energy-consumption mode), Rb (passive) and Rm (the motor); "
                       "mean harvested power = energy into the storage over the recorded time; residual = work in "
                       "minus stored minus all heat, over the work in."),
            Block("table", header=("test", "work in [J]", "stored [J]", "Rh [J]", "Rb [J]", "Rm [J]", "harvested [W]",
                                   "residual [%]"), rows=tuple(rows))]


def _timing(timing: Mapping[str, Any] | None) -> list[Block]:
    blocks = [Block("h2", "Loop timing")]
    if not timing:
        return blocks + [Block("p", "No timing figures were given for this run.")]
    return blocks + [Block("p", "Controller loop figures as recorded by the run (period error percentiles, "
                                "overruns, latency)."),
                     Block("table", header=("figure", "value"), rows=tuple(_flatten(timing)))]


def _faults(analyses: Sequence[TestAnalysis], faults: Sequence[str]) -> list[Block]:
    items = [f"run: {f}" for f in faults]
    for a in analyses:
        items += [f"{a.name}: fault: {f}" for f in a.faults]
        items += [f"{a.name}: DAQ gap {g0:.4f} s .. {g1:.4f} s ({(g1 - g0) * 1e3:.1f} ms)" for g0, g1 in a.gaps]
    blocks = [Block("h2", "Faults and DAQ gaps")]
    return blocks + ([Block("ul", items=tuple(items))] if items else [Block("p", "none")])


def _notes(analyses: Sequence[TestAnalysis], tests: Sequence[TestData]) -> list[Block]:
    items = [n for a in analyses for n in a.notes]
    synth = [t.name for t in tests if t.meta.get("synthesized")]
    if synth:
        items.insert(0, f"{len(synth)} test(s) were synthesized from the firmware_sim physics, not measured on "
                        f"the HIL: {', '.join(synth)}")
    engaged = [(t.name, t.meta["stop_engagements"]) for t in tests if t.meta.get("stop_engagements")]
    if engaged:
        items.append("SBDS end stops engaged (linear theory does not include them): "
                     + ", ".join(f"{n} {k}x" for n, k in engaged))
    return [Block("h2", "Notes"), Block("ul", items=tuple(items))] if items else []


# -- entry point -----------------------------------------------------------------------------------


def write_report(run_dir: str | Path, tests: Sequence[TestData], analyses: Sequence[TestAnalysis] | None = None, *,
                 campaign: Any = None, timing: Mapping[str, Any] | None = None, faults: Sequence[str] = (),
                 params: SuspensionParameters | None = None) -> tuple[Path, Path, Path]:
    """Write ``report.md``, ``report.html`` and ``results.json`` (figures in ``figures/``) into ``run_dir``.

    Parameters
    ----------
    run_dir : path
        The run directory (created if missing).
    tests : sequence of TestData
        The recordings.
    analyses : sequence of TestAnalysis, optional
        Their analyses, in the same order (computed when None).
    campaign : Campaign, optional
        The campaign run (its name and description head the report).
    timing : mapping, optional
        Loop timing figures (e.g. ``{"period_error_us": {"p50": .., "p99": .., "max": ..},
        "overruns": 0, "latency_us": {..}}``), shown as given; nested mappings flatten.
    faults : sequence of str
        Faults of the run as a whole (each test's own are in its recording).
    params : SuspensionParameters, optional
        Theory parameters (default: shipped).

    Returns
    -------
    tuple of Path
        ``(report.md, report.html, results.json)``.

    Raises
    ------
    RecordError
        A recording lacks a channel its procedure needs (when analyses are computed here).
    """
    run = Path(run_dir)
    fig_dir = run / FIGURES_DIR
    fig_dir.mkdir(parents=True, exist_ok=True)
    p = params or load_parameters()
    an = list(analyses) if analyses is not None else analyse_all(tests, p)
    title = f"SBDS bench report: {getattr(campaign, 'name', None) or run.name}"
    blocks = [Block("h1", title),
              Block("p", f"Generated {datetime.datetime.now().isoformat(timespec='seconds')}; run directory "
                         f"{run.name}; {len(an)} test run(s)."
                         + (f" {campaign.description}" if getattr(campaign, "description", "") else ""))]
    verdict = judge(an, getattr(getattr(campaign, "header", None), "targets", None))
    blocks += verdict_blocks(verdict)
    blocks += _overview(an, tests)
    blocks += _comparison(an)
    blocks += _procedure_sections(an, tests, p, fig_dir)
    blocks += _energy(an)
    blocks += _timing(timing)
    blocks += _faults(an, faults)
    blocks += _notes(an, tests)
    md_path, html_path, json_path = run / "report.md", run / "report.html", run / "results.json"
    md_path.write_text(markdown(blocks, run), encoding="utf-8")
    html_path.write_text(html_page(blocks, title), encoding="utf-8")
    results = results_json(an, p)
    results["campaign"] = {"name": getattr(campaign, "name", None),
                           "description": getattr(campaign, "description", None)}
    results["faults"] = list(faults)
    results["verdict"] = verdict.json()
    if timing:
        results["timing"] = json.loads(json.dumps(timing, default=float))
    json_path.write_text(json.dumps(results, indent=2, allow_nan=False), encoding="utf-8")
    return md_path, html_path, json_path


__all__ = ["FIGURES_DIR", "write_report"]
