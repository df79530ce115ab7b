"""The energy ledger of a recording (bench/energy.py) and the report's control section (bench/control_section.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench import control_section as cs
from bench import tuning
from bench.energy import LEDGER_CHANNELS, energy_ledger
from bench.procedures.base import SectionInput
from bench.testdata import TestAnalysis, TestData
from firmware_sim.physics.parameters import load_parameters
from firmware_sim.physics.roads import RoadSpec, generate_road

PARAMS = load_parameters()
RATE_HZ = 10_000.0


def ledger_channels(n: int, *, work_w: float, stored_w: float, rh_w: float, rb_w: float = 0.0,
                    rm_w: float = 0.0) -> dict[str, np.ndarray]:
    t = np.arange(n) / RATE_HZ
    heat = work_w - stored_w
    return {"energy_in": work_w * t, "energy_stored": stored_w * t, "heat_total": heat * t, "heat_rh": rh_w * t,
            "heat_rb": rb_w * t, "heat_rm": rm_w * t}


def test_a_recordings_ledger_is_what_its_cumulative_channels_gained() -> None:
    n = 20_001  # 2 s at 10 kHz
    ch = ledger_channels(n, work_w=1000.0, stored_w=600.0, rh_w=300.0, rm_w=50.0)
    ch["energy_stored"][5000:5100] = np.nan  # a DAQ gap changes nothing: the channels are cumulative
    led = energy_ledger(TestData("t", "random_road", "sbds", {}, RATE_HZ, ch))
    assert led is not None
    assert led.energy_in_j == pytest.approx(2000.0) and led.stored_j == pytest.approx(1200.0)
    assert led.heat_rh_j == pytest.approx(600.0) and led.heat_rm_j == pytest.approx(100.0)
    assert led.harvested_power_w == pytest.approx(1200.0 / (n / RATE_HZ))
    assert led.residual_pct == pytest.approx(0.0, abs=1e-9)
    ch["heat_total"] *= 0.99  # 1 % of the heat missing from the books: the residual shows it
    assert energy_ledger(TestData("t", "random_road", "sbds", {}, RATE_HZ, ch)).residual_pct == \
        pytest.approx(0.4, rel=1e-6)
    assert energy_ledger(TestData("t", "random_road", "sbds", {}, RATE_HZ, {"sprung_acc": np.zeros(3)})) is None
    assert set(LEDGER_CHANNELS) == set(ch)


def _road_test(name: str, law: str, *, seed: int, regen: bool = False, harvest: float = 0.0, a_s: float,
               load: float = 1.5, defl: float = 0.03, power_w: float = 0.0, conf: str = "sbds",
               with_drive: bool = False) -> tuple[TestAnalysis, TestData]:
    meta = {"road": "E", "speed_kmh": 40.0, "seed": seed, "control_law": law, "regen": regen,
            "harvest_weight": harvest, "loop_rate_hz": 500.0}
    n = 30_000
    channels = {"sbds_deformation": np.zeros(n), **ledger_channels(n, work_w=3000.0, stored_w=power_w,
                                                                   rh_w=3000.0 - power_w)}
    if with_drive:
        channels["exciter_disp"] = generate_road(RoadSpec("E", 40.0, n / RATE_HZ, seed=seed)).zr_m
    test = TestData(name, "random_road", conf, meta, RATE_HZ, channels)
    a = TestAnalysis(name, "random_road", conf, meta, 1.0,
                     rms={"sprung_acc": a_s, "dynamic_load": load, "deflection": defl})
    a.energy = energy_ledger(test)
    return a, test


def _section(tmp_path, pairs) -> SectionInput:
    analyses = [a for a, _ in pairs]
    return SectionInput(analyses, {t.name: t for _, t in pairs}, PARAMS, tmp_path / "figures")


def _table(blocks, first_header: str):
    return next(b for b in blocks if b.kind == "table" and b.header[0] == first_header
                and "law" in b.header and "meets" in b.header)


def test_laws_are_compared_with_the_fixed_damper_of_their_group(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(tuning, "active_run", lambda *a, **k: pytest.fail("no active bound for regen groups"))
    pairs = [_road_test(f"fixed{s}", "fixed", seed=s, regen=True, a_s=a, power_w=2000.0) for s, a in ((1, 10.0), (2, 12.0))]
    pairs += [_road_test(f"lqr{s}", "lqr", seed=s, regen=True, a_s=a, defl=d, power_w=1500.0)
              for s, a, d in ((1, 9.0, 0.03), (2, 10.8, 0.03), (3, 9.9, 0.034))]
    section = _section(tmp_path, pairs)
    assert cs.varies_control(section.analyses)
    rows = {r[3]: r for r in _table(cs.control_section(section), "road").rows}
    # Means over seeds: fixed 11.0, lqr 9.9 -> -10 %; deflection (0.03, 0.03, 0.034) / 0.03 -> +4.44 %.
    assert rows["fixed"][6] == "+0.00" and rows["lqr"][6] == "-10.00"
    assert rows["lqr"][8] == f"{100 * (np.mean([0.03, 0.03, 0.034]) / 0.03 - 1):+.2f}" and rows["lqr"][11] == "yes"
    assert rows["lqr"][10] == "1500" and rows["fixed"][10] == "2000"
    assert rows["lqr"][4] == "3" and "active bound" not in rows


def test_a_law_with_a_road_preview_or_its_own_gains_gets_a_row_of_its_own(tmp_path) -> None:
    pairs = [_road_test("fixed1", "fixed", seed=1, regen=True, a_s=10.0), _road_test("lqr1", "lqr", seed=1, regen=True,
                                                                                    a_s=9.0)]
    pairs.append(_road_test("lqr_pv1", "lqr", seed=1, regen=True, a_s=8.0))
    pairs[-1][0].meta.update(preview_s=0.3, gains={"q_load": 1.78564})
    rows = {r[3]: r for r in _table(cs.control_section(_section(tmp_path, pairs)), "road").rows}
    assert rows["lqr"][6] == "-10.00" and rows["lqr[q_load=1.78564]+preview0.3s"][6] == "-20.00"
    assert cs.law_label({"control_law": "lqr", "preview_s": 0.3}) == "lqr+preview0.3s"


def test_the_active_bound_runs_on_the_fixed_tests_drives_once(tmp_path, monkeypatch) -> None:
    pairs = [_road_test("fixed1", "fixed", seed=1, a_s=12.0, with_drive=True),
             _road_test("lqr1", "lqr", seed=1, a_s=11.0, defl=0.04, with_drive=True)]
    section = _section(tmp_path, pairs)
    rows = {r[3]: r for r in _table(cs.control_section(section), "road").rows}
    assert "active bound" in rows and rows["lqr"][11] == "no"  # deflection +33 %: constraint broken
    # The bound is the firmware's plant under the ideal actuator on the recorded drive.
    log = tuning.active_run(dict(tuning.ACTIVE_WEIGHTS), pairs[0][1].channels["exciter_disp"])
    keep = log["t_s"] >= 1.0
    assert rows["active bound"][5] == f"{float(np.sqrt(np.mean(log['sprung_acc'][keep] ** 2))):.4g}"
    assert (section.fig_dir / "active_bound.json").is_file()
    monkeypatch.setattr(tuning, "active_run", lambda *a, **k: pytest.fail("recomputed despite the cache"))
    cs.control_section(section)  # from the cache


def test_the_harvest_sweep_gives_a_pareto_figure_per_road(tmp_path) -> None:
    pairs = [_road_test("fixed1", "fixed", seed=1, regen=True, a_s=11.0, power_w=2000.0),
             _road_test("lqr_off", "lqr", seed=1, regen=False, a_s=10.0),
             _road_test("fixed_off", "fixed", seed=1, regen=False, a_s=11.0)]
    pairs += [_road_test(f"lqr_h{w}", "lqr", seed=1, regen=True, harvest=w, a_s=10.0 + w, power_w=1000.0 + 2000.0 * w)
              for w in (0.0, 0.5, 1.0)]
    blocks = cs.control_section(_section(tmp_path, pairs))
    figures = [b for b in blocks if b.kind == "img"]
    assert len(figures) == 1 and figures[0].path.name == "pareto_lqr_E40_sbds.png" and figures[0].path.exists()


def test_a_run_of_one_law_without_regeneration_has_no_control_section() -> None:
    a, _ = _road_test("fixed1", "fixed", seed=1, a_s=1.0)
    assert not cs.varies_control([a])
    assert math.isfinite(a.energy.harvested_power_w)


def test_the_verdict_judges_the_law_against_the_fixed_damper_and_every_ledger() -> None:
    from bench.campaign import CampaignTargets
    from bench.verdict import FAIL, PASS, judge

    pairs = [_road_test(f"fixed{s}", "fixed", seed=s, a_s=10.0) for s in (1, 2)]
    pairs += [_road_test(f"lqr{s}", "lqr", seed=s, a_s=a, defl=0.031) for s, a in ((1, 8.8), (2, 9.2))]
    analyses = [a for a, _ in pairs]
    strict = judge(analyses, CampaignTargets(law="lqr", law_sprung_acc_change_pct=-15.0,
                                             law_deflection_change_pct=5.0, ledger_residual_pct=0.5))
    assert strict.result == FAIL
    acc = next(f for f in strict.figures if f.what.startswith("sprung_acc RMS change, lqr"))
    assert acc.value_pct == pytest.approx(-10.0) and acc.holds is False and acc.test == "E40 sbds"
    assert all(f.holds for f in strict.figures if f.what.startswith("deflection"))  # +3.3 %
    assert sum(f.what == "energy ledger residual" for f in strict.figures) == 4
    met = judge(analyses, CampaignTargets(law="lqr", law_sprung_acc_change_pct=-5.0, ledger_residual_pct=0.5))
    assert met.result == PASS, met.summary()
    # A control target in a run with no law to judge is not checked, and fails the verdict.
    alone = judge(analyses[:2], CampaignTargets(law="lqr", law_sprung_acc_change_pct=-15.0))
    assert alone.result == FAIL and alone.unchecked == ["law_sprung_acc_change_pct = -15"]


def test_the_verdict_judges_each_setting_of_the_law_a_road_preview_included() -> None:
    # The preview campaign judges mpc, whose tests run with a road preview: its group is
    # "mpc+preview0.3s", judged and named as such.
    from bench.campaign import CampaignTargets
    from bench.verdict import PASS, judge

    pairs = [_road_test(f"fixed{s}", "fixed", seed=s, a_s=10.0) for s in (1, 2)]
    pairs += [_road_test(f"mpc{s}", "mpc", seed=s, a_s=7.5) for s in (1, 2)]
    for a, _ in pairs[2:]:
        a.meta.update(preview_s=0.3)
    verdict = judge([a for a, _ in pairs], CampaignTargets(law="mpc", law_sprung_acc_change_pct=-15.0))
    acc = next(f for f in verdict.figures if f.what.startswith("sprung_acc RMS change"))
    assert acc.what == "sprung_acc RMS change, mpc+preview0.3s against fixed" and acc.value_pct == pytest.approx(-25.0)
    assert verdict.result == PASS and acc.holds, verdict.summary()
