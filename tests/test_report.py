"""The run report: report.md, self-contained report.html and results.json."""

from __future__ import annotations

import base64
import json
import re
from pathlib import Path

import numpy as np
import pytest

from bench import report as rp
from bench.campaign import load_campaign
from bench.results import analyse_all
from firmware_sim.physics.parameters import load_parameters
from tests.synthetic import synthesize_test_data

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def recordings():
    p = load_parameters()
    tests = []
    for conf in ("sbds", "original"):
        tests.append(synthesize_test_data("random_road", conf, road="E", speed_kmh=40.0, duration_s=6.0,
                                             params=p))
        tests.append(synthesize_test_data("frequency_point", conf, frequency_hz=10.0, settle_s=0.5, params=p))
        tests.append(synthesize_test_data("force_displacement", conf, cycles=2, params=p))
    tests.append(synthesize_test_data("sbds_characterisation", "sbds", cycles=2, params=p))
    tests.append(synthesize_test_data("duty_sweep", "sbds", points=3, cycles=2, settle_cycles=1,
                                         frequency_hz=4.0, params=p))
    return tests, analyse_all(tests, p)


@pytest.fixture(scope="module")
def written(recordings, tmp_path_factory):
    tests, analyses = recordings
    run = tmp_path_factory.mktemp("run")
    tests[0].faults.append("SENSOR_TIMEOUT at 2.5 s")
    tests[0].gaps.append((2.5, 2.52))
    analyses[0].faults[:] = tests[0].faults
    analyses[0].gaps[:] = tests[0].gaps
    campaign = load_campaign(Path(rp.__file__).with_name("campaigns") / "quick.toml", drives=False)
    timing = {"period_error_us": {"p50": 3.5, "p99": 48.0, "max": 212.0}, "overruns": 2, "latency_us": 120.0}
    paths = rp.write_report(run, tests, analyses, campaign=campaign, timing=timing, faults=["bus-off at 4.0 s"])
    return run, paths, tests, analyses


def test_writes_the_three_files_in_the_run_directory(written):
    run, (md, html_path, js), _, _ = written
    assert (md, html_path, js) == (run / "report.md", run / "report.html", run / "results.json")
    assert all(p.is_file() and p.stat().st_size > 0 for p in (md, html_path, js))


def test_results_json_schema(written):
    _, (_, _, js), tests, _ = written
    res = json.loads(js.read_text())
    assert [t["name"] for t in res["tests"]] == [t.name for t in tests]
    required = {"name", "protocol", "configuration"}
    for entry in res["tests"]:
        assert required <= set(entry)
        if "rms" in entry:
            assert set(entry["rms"]) == {"sprung_acc", "dynamic_load", "deflection", "inertial_acc", "absorber_force"}
        if "key_frequencies_hz" in entry:
            assert set(entry["key_frequencies_hz"]) == {"test", "theory"}
        if "identified" in entry:
            assert set(entry["identified"]) == {"k_n_per_m", "c_ns_per_m"}
    road = res["tests"][0]
    assert road["road"] == "E" and road["speed_kmh"] == 40.0 and "key_frequencies_hz" in road
    assert road["faults"] == ["SENSOR_TIMEOUT at 2.5 s"] and road["gaps"] == [[2.5, 2.52]]
    assert res["faults"] == ["bus-off at 4.0 s"] and res["timing"]["overruns"] == 2
    assert res["campaign"]["name"] == "quick"


def test_html_is_self_contained_with_embedded_figures(written):
    run, (_, html_path, _), _, _ = written
    text = html_path.read_text()
    assert "http" not in text.lower()
    assert not re.search(r"<(script|link)\b", text) and "@import" not in text and "url(" not in text
    sources = re.findall(r'src="([^"]*)"', text)
    pngs = sorted((run / rp.FIGURES_DIR).glob("*.png"))
    assert len(sources) == len(pngs) >= 6
    for src in sources:
        assert src.startswith("data:image/png;base64,")
        data = base64.b64decode("".join(src.split(",", 1)[1].split()), validate=True)
        assert data.startswith(PNG_SIGNATURE)
    # Every figure file is embedded byte for byte.
    embedded = {base64.b64decode("".join(s.split(",", 1)[1].split())) for s in sources}
    assert embedded == {p.read_bytes() for p in pngs}


def test_markdown_links_the_figures_and_compares_configurations(written):
    run, (md, _, _), _, analyses = written
    text = md.read_text()
    for link in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text):
        assert (run / link).is_file()
    by = {a.name: a for a in analyses}
    s, o = by["random_road_E40_sbds"].rms["sprung_acc"], by["random_road_E40_original"].rms["sprung_acc"]
    assert f"{100 * (s / o - 1):+.2f}" in text  # the percent change of the comparison table
    for heading in ("## With against without SBDS", "## Random roads: key frequencies and spectra",
                    "### Key frequencies", "## Force-displacement loops", "## SBDS buffer characterisation",
                    "## Damping against duty", "## Loop timing", "## Faults and DAQ gaps"):
        assert f"{heading}" in text
    # Each procedure's section, in registry order.
    order = [text.index(h) for h in ("## SBDS buffer", "## Force-displacement", "## Frequency points",
                                     "## Random roads", "## Damping against duty")]
    assert order == sorted(order)
    assert "period_error_us.p99 | 48" in text and "overruns | 2" in text
    assert "run: bus-off at 4.0 s" in text and "random_road_E40_sbds: fault: SENSOR_TIMEOUT at 2.5 s" in text
    assert "DAQ gap 2.5000 s .. 2.5200 s (20.0 ms)" in text
    # A markdown table cell never carries an unescaped pipe (|zs/zr| header).
    assert "\\|zs/zr\\|" in text


def test_empty_faults_and_no_timing_say_so(recordings, tmp_path):
    tests, analyses = recordings
    clean = [t for t in tests if not t.faults and not t.gaps][:2]
    md, html_path, _ = rp.write_report(tmp_path, clean, [a for a in analyses if a.name in {t.name for t in clean}])
    text = md.read_text()
    section = text.split("## Faults and DAQ gaps", 1)[1].split("##", 1)[0]
    assert section.strip() == "none"
    assert "No timing figures were given for this run." in text
    assert "<p>none</p>" in html_path.read_text()


def test_report_analyses_when_not_given(recordings, tmp_path):
    tests, analyses = recordings
    _, _, js = rp.write_report(tmp_path, tests[-2:])
    res = json.loads(js.read_text())
    ident = res["tests"][0]["identified"]
    want = next(a for a in analyses if a.name == tests[-2].name).result
    assert ident["k_n_per_m"] == pytest.approx(want.k_n_per_m, rel=1e-12)
    assert np.isfinite(res["tests"][1]["duty_sweep"]["measured_n_s_per_m"]).all()
