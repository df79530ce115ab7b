"""sbds-bench end to end: a small campaign on the HIL, resume, export, and bad campaign files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bench.cli import main
from tests.test_mdf4 import assert_can_mf4_matches_log, assert_mf4_matches_recording

SMALL = """
[campaign]
name = "small"

[campaign.defaults]
clock = "lockstep"

[[test]]
protocol = "random_road"
road = "E"
speed_kmh = 40.0
duration_s = 1.5
settle_s = 0.5
configurations = ["sbds", "original"]

[[test]]
protocol = "sbds_characterisation"
cycles = 2
configurations = ["sbds"]
"""


def run_cli(argv, capsys):
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code
    cap = capsys.readouterr()
    return code, cap.out, cap.err.strip()


BAD = {
    "unknown_key": ('[campaign]\nname = "x"\ncolour = "red"\n', "colour"),
    "wrong_type": ('[campaign]\nname = "x"\n\n[[test]]\nprotocol = "random_road"\nduration_s = "long"\n',
                   "duration_s"),
    "road_class": ('[campaign]\nname = "x"\n\n[[test]]\nprotocol = "random_road"\nroad = "Q"\n', "road"),
    "negative_duration": ('[campaign]\nname = "x"\n\n[[test]]\nprotocol = "random_road"\nduration_s = -2.0\n',
                          "duration_s"),
    "missing_file": ('[campaign]\nname = "x"\n\n[[test]]\nprotocol = "replay"\npath = "nowhere.csv"\n', "path"),
    "unknown_protocol": ('[campaign]\nname = "x"\n\n[[test]]\nprotocol = "crash_test"\n', "protocol"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_campaign_is_one_line_exit_2_and_writes_nothing(case, tmp_path, capsys):
    text, key = BAD[case]
    f = tmp_path / f"{case}.toml"
    f.write_text(text)
    out = tmp_path / "run"
    code, _, err = run_cli(["run", str(f), "--out", str(out)], capsys)
    assert code == 2 and len(err.splitlines()) == 1, err
    assert str(f) in err and key in err
    assert not out.exists()


def test_missing_campaign_file(tmp_path, capsys):
    code, _, err = run_cli(["run", str(tmp_path / "none.toml"), "--out", str(tmp_path / "r")], capsys)
    assert code == 2 and "none.toml" in err and not (tmp_path / "r").exists()


def test_list_names_every_protocol(capsys):
    code, out, _ = run_cli(["list"], capsys)
    for name in ("sbds_characterisation", "force_displacement", "frequency_point", "random_road", "duty_sweep",
                 "replay"):
        assert name in out
    assert code == 0


@pytest.mark.slow
def test_campaign_runs_reports_resumes_and_exports(tmp_path, capsys, monkeypatch):
    camp = tmp_path / "small.toml"
    camp.write_text(SMALL)
    run = tmp_path / "run"
    # A relative --out, as in the README (the daemons run in their own directory).
    monkeypatch.chdir(tmp_path)
    code, out, err = run_cli(["run", str(camp), "--out", "run"], capsys)
    assert code == 0, err
    assert "report: run/report.md" in out
    results = json.loads((run / "results.json").read_text())
    names = {t["name"] for t in results["tests"]}
    assert names == {"random_road_E40_sbds", "random_road_E40_original", "sbds_characterisation_sbds"}
    char = next(t for t in results["tests"] if t["protocol"] == "sbds_characterisation")
    assert char["identified"]["k_n_per_m"] == pytest.approx(386e3, rel=0.02)
    assert char["identified"]["c_ns_per_m"] == pytest.approx(603, rel=0.02)
    road = next(t for t in results["tests"] if t["name"] == "random_road_E40_sbds")
    assert road["road"] == "E" and road["speed_kmh"] == 40 and road["rms"]["sprung_acc"] > 0
    html = (run / "report.html").read_text()
    assert "data:image/png;base64," in html and "http" not in html
    assert sorted(p.suffix for p in (run / "tests").glob("random_road_E40_sbds.*")) == [".blf", ".json", ".rec"]
    # Resume: nothing left to do; a test whose marker is gone runs again, alone.
    code, out, _ = run_cli(["run", str(camp), "--out", str(run)], capsys)
    assert code == 0 and "ran 0, skipped 3" in out
    (run / "tests" / "random_road_E40_original.done.json").unlink()
    code, out, _ = run_cli(["run", str(camp), "--out", str(run)], capsys)
    assert code == 0 and "ran 1, skipped 2" in out
    # Another campaign into the same run directory is refused.
    other = tmp_path / "other.toml"
    other.write_text(SMALL.replace('name = "small"', 'name = "other"'))
    code, _, err = run_cli(["run", str(other), "--out", str(run)], capsys)
    assert code == 2 and "another campaign" in err
    code, out, _ = run_cli(["export", str(run), "--csv", "--test", "sbds_characterisation_sbds"], capsys)
    csv = run / "csv" / "sbds_characterisation_sbds.csv"
    assert code == 0 and csv.read_text().splitlines()[0].startswith("t_s,valid,")
    # MDF4 of a real run: equal to its own recording and CAN log (tests/test_mdf4.py checks).
    code, out, _ = run_cli(["export", str(run), "--mf4", "--test", "random_road_E40_sbds"], capsys)
    assert code == 0
    tests_dir, mf4 = run / "tests", run / "mf4"
    assert_mf4_matches_recording(tests_dir / "random_road_E40_sbds.rec", mf4 / "random_road_E40_sbds.mf4")
    assert assert_can_mf4_matches_log(tests_dir / "random_road_E40_sbds.blf", mf4 / "random_road_E40_sbds.can.mf4") > 0
    code, out, _ = run_cli(["report", str(run)], capsys)
    assert code == 0 and Path(run / "report.md").exists()
