"""The report leads with the verdict: headline figures and PASS/FAIL against the campaign's targets."""

from __future__ import annotations

import json
import math
import tomllib

import pytest

from bench import report as rp
from bench.campaign import CampaignTargets, parse_campaign
from bench.document import change_pct
from bench.results import analyse_all
from bench.verdict import FAIL, NO_TARGETS, PASS, judge
from firmware_sim.physics.parameters import load_parameters
from protocols.errors import ConfigError
from runtime.config import load_toml
from tests.synthetic import synthesize_test_data


@pytest.fixture(scope="module")
def road():
    p = load_parameters()
    tests = [synthesize_test_data("random_road", conf, road="E", speed_kmh=40.0, duration_s=6.0, params=p)
             for conf in ("sbds", "original")]
    tests.append(synthesize_test_data("sbds_characterisation", "sbds", cycles=2, params=p))
    return tests, analyse_all(tests, p)


def _acc_change(analyses) -> float:
    sbds = next(a for a in analyses if a.configuration == "sbds" and a.protocol == "random_road")
    original = next(a for a in analyses if a.configuration == "original")
    return change_pct(sbds.rms["sprung_acc"], original.rms["sprung_acc"])


def test_a_target_on_either_side_of_the_figure_passes_or_fails_naming_it(road):
    _, analyses = road
    value = _acc_change(analyses)
    met = judge(analyses, CampaignTargets(sprung_acc_change_pct=value + 1.0))
    assert met.result == PASS
    missed = judge(analyses, CampaignTargets(sprung_acc_change_pct=value - 1.0))
    assert missed.result == FAIL
    assert "sprung_acc RMS change" in missed.summary() and f"{value:+.2f} %" in missed.summary()
    acc = [f for f in missed.figures if f.what == "sprung_acc RMS change"]
    assert len(acc) == 1 and acc[0].holds is False and acc[0].value_pct == pytest.approx(value)


def test_key_frequencies_are_checked_against_theory_and_unfound_ones_left_unchecked(road):
    _, analyses = road
    keys = [f for f in judge(analyses, CampaignTargets(key_frequency_error_pct=1000.0)).figures
            if f.what.startswith("key frequency")]
    assert keys, "a road test has key frequencies"
    found = [f for f in keys if math.isfinite(f.value_pct)]
    assert found and all(f.holds for f in found)
    assert all(f.holds is None for f in keys if not math.isfinite(f.value_pct))
    worst = max(abs(f.value_pct) for f in found)
    assert judge(analyses, CampaignTargets(key_frequency_error_pct=worst / 2)).result == FAIL


def test_without_targets_the_figures_still_lead_and_a_target_without_figures_fails(road):
    tests, analyses = road
    none = judge(analyses, None)
    assert none.result == NO_TARGETS and none.figures and "states none" in none.summary()
    buffer_only = [a for a in analyses if a.protocol == "sbds_characterisation"]
    lonely = judge(buffer_only, CampaignTargets(key_frequency_error_pct=6.0))
    assert lonely.result == FAIL and lonely.unchecked == ["key_frequency_error_pct = 6"]


def test_the_report_opens_with_the_verdict_and_results_json_carries_it(road, tmp_path):
    tests, analyses = road
    value = _acc_change(analyses)
    text = (f'[campaign]\nname = "v"\ndescription = "verdict"\n\n[campaign.targets]\n'
            f'sprung_acc_change_pct = {value - 1.0!r}\n\n[[test]]\nprotocol = "random_road"\n')
    campaign = parse_campaign(_toml(text), file="v.toml", text=text)
    md, html, js = rp.write_report(tmp_path, tests, analyses, campaign=campaign)
    headings = [line for line in md.read_text().splitlines() if line.startswith("## ")]
    assert headings[0] == "## Verdict: FAIL"
    assert html.read_text().index("Verdict: FAIL") < html.read_text().index("With against without SBDS")
    verdict = json.loads(js.read_text())["verdict"]
    assert verdict["result"] == FAIL and any(f["holds"] is False for f in verdict["figures"])


def _toml(text: str) -> dict:
    return tomllib.loads(text)


@pytest.mark.parametrize(("body", "key"), [
    ("colour = 1.0", "campaign.targets.colour"),
    ("key_frequency_error_pct = -3.0", "campaign.targets.key_frequency_error_pct")])
def test_a_bad_target_is_one_error_naming_file_line_and_key(tmp_path, body, key):
    path = tmp_path / "bad.toml"
    path.write_text(f'[campaign]\nname = "x"\n\n[campaign.targets]\n{body}\n')
    data, text = load_toml(path)
    with pytest.raises(ConfigError) as err:
        parse_campaign(data, file=str(path), text=text)
    assert err.value.key == key and err.value.line == 5 and str(path) in str(err.value)


def test_a_key_frequency_the_road_does_not_excite_is_shown_not_failed():
    from types import SimpleNamespace

    from bench.testdata import TestAnalysis

    keys = SimpleNamespace(error_pct=(2.0, None), theory_hz=(1.2, 21.3))
    road = TestAnalysis("random_road_F20_sbds", "random_road", "sbds", {}, 1.0, {},
                        SimpleNamespace(key_frequencies=keys))
    verdict = judge([road], CampaignTargets(key_frequency_error_pct=6.0))
    assert verdict.result == PASS
    assert [(f.holds, math.isnan(f.value_pct)) for f in verdict.figures] == [(True, False), (None, True)]
