"""The report's control section: every law's road tests against the fixed damper's, the
active upper bound on the same drives, and comfort against harvest.

For the road tests of a run that vary the control law, regeneration or the harvest weight
(``bench/campaigns/control.toml``): per road, configuration and regeneration setting, the
means over the seeds of each law's RMS sprung acceleration, dynamic load and deflection
after settling, against the ``fixed`` law's tests of the same group (the campaign's best
fixed damper), with the SBDS end-stop engagements and the mean harvested power (the
recordings' energy ledger). The acceptance target is 15 % lower sprung acceleration with
load and deflection at most 5 % higher (``bench.tuning.CONSTRAINT_SLACK``).

The upper bound: an ideal force actuator in the absorber's place
(:func:`bench.tuning.active_run`) on each fixed test's recorded exciter drive, skipping the
same settling; computed here (it needs no HIL) and cached beside the figures.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench import plots, tuning
from bench.document import Block, num, signed_pct
from bench.procedures.base import SectionInput
from bench.testdata import TestAnalysis

#: The acceptance target on RMS sprung acceleration against the best fixed damper [%] (issue 13).
TARGET_PCT = -15.0


def law_label(meta: Mapping[str, Any]) -> str:
    """A test's law as the report names it: with its road preview (``lqr+preview0.3s``)
    and its own gains (``lqr[q_load=1.78564,...]``), so that no two settings share a row."""
    law, preview = str(meta.get("control_law")), float(meta.get("preview_s") or 0.0)
    gains = meta.get("gains") or {}
    own = f"[{','.join(f'{k}={v:g}' for k, v in gains.items())}]" if gains else ""
    return f"{law}{own}+preview{preview:g}s" if preview else f"{law}{own}"


def varies_control(analyses: Sequence[TestAnalysis]) -> bool:
    """Whether the tests compare control laws or regeneration (a control campaign)."""
    laws = {law_label(a.meta) for a in analyses}
    return len(laws) > 1 or any(a.meta.get("regen") or a.meta.get("harvest_weight") for a in analyses)


def _road(a: TestAnalysis) -> str:
    return f"{a.meta.get('road')}{float(a.meta.get('speed_kmh', math.nan)):g}"


def _engagements(section: SectionInput, a: TestAnalysis) -> float:
    test = section.tests.get(a.name)
    if test is None or "sbds_deformation" not in test.channels or a.configuration != "sbds":
        return 0.0
    d = test.channels["sbds_deformation"][round(a.settle_s * test.rate_hz):]
    return float(tuning.stop_engagements(d[np.isfinite(d)], section.params.Mh))


def _figures(section: SectionInput, tests: Sequence[TestAnalysis]) -> dict[str, float]:
    """Means over the tests (their seeds) of what the comparison shows."""
    power = [a.energy.harvested_power_w for a in tests if a.energy is not None]
    return {"sprung_acc": float(np.mean([a.rms["sprung_acc"] for a in tests])),
            "dynamic_load": float(np.mean([a.rms["dynamic_load"] for a in tests])),
            "deflection": float(np.mean([a.rms["deflection"] for a in tests])),
            "stop_engagements": float(np.mean([_engagements(section, a) for a in tests])),
            "harvested_power_w": float(np.mean(power)) if power else math.nan, "seeds": float(len(tests))}


def _groups(analyses: Sequence[TestAnalysis]) -> dict[tuple[str, str, bool, float, str], list[TestAnalysis]]:
    out: dict[tuple[str, str, bool, float, str], list[TestAnalysis]] = {}
    for a in analyses:
        key = (_road(a), a.configuration, bool(a.meta.get("regen")), float(a.meta.get("harvest_weight") or 0.0),
               law_label(a.meta))
        out.setdefault(key, []).append(a)
    return out


def law_changes(analyses: Sequence[TestAnalysis], law: str) -> list[tuple[str, str, str, float]]:
    """``(road, label, output, change [%])`` of ``law`` against the fixed damper, means over
    the seeds, on every road run with the SBDS and without regeneration (the acceptance
    groups); one group per setting of the law (``label``: :func:`law_label`, its road
    preview and own gains)."""
    groups = _groups([a for a in analyses if a.rms])
    out = []
    for (road, conf, regen, harvest, label), tests in sorted(groups.items()):
        fixed = groups.get((road, conf, regen, harvest, "fixed"))
        if tests[0].meta.get("control_law") != law or conf != "sbds" or regen or harvest or not fixed:
            continue
        for output in tuning.METRICS:
            mine = float(np.mean([a.rms[output] for a in tests]))
            ref = float(np.mean([a.rms[output] for a in fixed]))
            out.append((road, label, output, 100.0 * (mine / ref - 1.0)))
    return out


def _active_bound(section: SectionInput, fixed: Sequence[TestAnalysis]) -> dict[str, float] | None:
    """The upper bound on the fixed tests' drives (means over them), cached in the figures' folder."""
    weights = dict(tuning.ACTIVE_WEIGHTS)
    cache_path = section.fig_dir / "active_bound.json"
    cache: dict[str, Any] = {}
    if cache_path.is_file():
        try:
            cache = json.loads(cache_path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            cache = {}
    runs = []
    for a in fixed:
        test = section.tests.get(a.name)
        if test is None or "exciter_disp" not in test.channels:
            return None
        key = f"{a.name}|{sorted(weights.items())}|{a.meta.get('loop_rate_hz', 500.0)}"
        if key not in cache:
            log = tuning.active_run(weights, test.channels["exciter_disp"], configuration=a.configuration,
                                    rate_hz=float(a.meta.get("loop_rate_hz", 500.0)))
            run = tuning.run_metrics(log, section.params.Mh if a.configuration == "sbds" else math.inf,
                                     settle_s=a.settle_s)
            cache[key] = {m: getattr(run, m) for m in (*tuning.METRICS, "stop_engagements")}
        runs.append(cache[key])
    section.fig_dir.mkdir(parents=True, exist_ok=True)
    cache_path.write_text(json.dumps(cache, indent=1), encoding="utf-8")
    return {k: float(np.mean([r[k] for r in runs])) for k in runs[0]} if runs else None


def _change(fig: Mapping[str, float], ref: Mapping[str, float], name: str) -> float:
    return 100.0 * (fig[name] / ref[name] - 1.0) if ref[name] else math.nan


def _meets(fig: Mapping[str, float], ref: Mapping[str, float]) -> bool:
    return tuning.meets_constraints({"dynamic_load": _change(fig, ref, "dynamic_load"),
                                     "deflection": _change(fig, ref, "deflection"),
                                     "stop_engagements": fig["stop_engagements"] - ref["stop_engagements"]})


def control_section(section: SectionInput) -> list[Block]:
    """The control section's blocks (module docstring)."""
    groups = _groups([a for a in section.analyses if a.rms])
    rows, share_rows = [], []
    cells: dict[tuple[str, str, bool], dict[str, dict[str, float]]] = {}
    for (road, conf, regen, harvest, law), tests in groups.items():
        if harvest == 0.0:
            cells.setdefault((road, conf, regen), {})[law] = _figures(section, tests)
    for (road, conf, regen), laws in sorted(cells.items()):
        ref = laws.get("fixed")
        if ref is None:
            continue
        fixed_tests = groups[(road, conf, regen, 0.0, "fixed")]
        bound = _active_bound(section, fixed_tests) if not regen else None
        entries = list(laws.items()) + ([("active bound", {**bound, "harvested_power_w": math.nan,
                                                           "seeds": float(len(fixed_tests))})] if bound else [])
        for law, fig in entries:
            rows.append((road, conf, "on" if regen else "off", law, f"{fig['seeds']:g}", num(fig["sprung_acc"]),
                         signed_pct(_change(fig, ref, "sprung_acc")), signed_pct(_change(fig, ref, "dynamic_load")),
                         signed_pct(_change(fig, ref, "deflection")), num(fig["stop_engagements"], 3),
                         num(fig["harvested_power_w"]), "yes" if law == "fixed" or _meets(fig, ref) else "no"))
        if bound:
            gap = _change(bound, ref, "sprung_acc")
            for law, fig in laws.items():
                if law != "fixed":
                    own = _change(fig, ref, "sprung_acc")
                    share_rows.append((road, conf, law, signed_pct(own), signed_pct(gap),
                                       num(100.0 * own / gap if gap < 0 else math.nan, 3)))
    blocks = [Block("h3", "Control laws against the best fixed damper"),
              Block("p", "Means over the seeds of each group's road tests, after settling; changes against the "
                         "fixed law's tests of the same road, configuration and regeneration setting (the campaign's "
                         f"best fixed damper). Target: RMS sprung acceleration {TARGET_PCT:g} % with dynamic load "
                         f"and deflection at most {100 * tuning.CONSTRAINT_SLACK:g} % higher and no more SBDS "
                         "end-stop engagements ('meets' says whether the constraints hold). The active bound: an "
                         "ideal force actuator in the absorber's place, limited to its largest force, LQR on the "
                         "true state (bench.tuning.active_run), on the fixed tests' recorded drives."),
              Block("table", header=("road", "configuration", "regen", "law", "seeds", "a_s [m/s^2]", "a_s [%]",
                                     "load [%]", "deflection [%]", "end stops", "harvested [W]", "meets"),
                    rows=tuple(rows))]
    if share_rows:
        blocks += [Block("p", "What each law reaches of the active bound's improvement of RMS sprung acceleration "
                              "(100 law / bound)."),
                   Block("table", header=("road", "configuration", "law", "law [%]", "active bound [%]",
                                          "share [%]"), rows=tuple(share_rows))]
    blocks += _pareto(section, groups)
    return blocks


def _pareto(section: SectionInput, groups: Mapping[tuple[str, str, bool, float, str], Sequence[TestAnalysis]]
            ) -> list[Block]:
    """Comfort against harvest per road: each law's tests with regeneration over its harvest weights."""
    sweeps: dict[tuple[str, str, str], list[tuple[float, dict[str, float]]]] = {}
    for (road, conf, regen, harvest, law), tests in groups.items():
        if regen and law != "fixed":
            sweeps.setdefault((road, conf, law), []).append((harvest, _figures(section, tests)))
    blocks: list[Block] = []
    for (road, conf, law), points in sorted(sweeps.items()):
        if len(points) < 2:
            continue
        points.sort()
        if any(math.isnan(p["harvested_power_w"]) for _, p in points):
            blocks.append(Block("p", f"{road} {conf} {law}: no harvest figure (the recordings have no energy ledger)."))
            continue
        without = groups.get((road, conf, False, 0.0, law))
        levels = {f"{law} without regeneration": _figures(section, without)["sprung_acc"]} if without else {}
        path = plots.trade_off(section.fig_dir / f"pareto_{law}_{road}_{conf}.png",
                               [p["harvested_power_w"] for _, p in points], [p["sprung_acc"] for _, p in points],
                               [f"w={w:g}" for w, _ in points], label=f"{law}, regeneration, harvest weight",
                               levels=levels, title=f"comfort against harvest, {road} {conf}",
                               xlabel="mean harvested power [W]", ylabel="RMS sprung acceleration [m/s^2]")
        blocks.append(Block("img", f"{road} {conf}: {law}'s RMS sprung acceleration against mean harvested power "
                                   "as its harvest weight rises (means over the seeds)", path=Path(path)))
    return ([Block("h3", "Comfort against harvest")] + blocks) if blocks else []


__all__ = ["TARGET_PCT", "control_section", "law_changes", "law_label", "varies_control"]
