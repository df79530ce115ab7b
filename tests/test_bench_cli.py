"""sbds-bench end to end: a small campaign on the HIL, resume, export, and bad campaign files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bench.cli import main
from tests.test_campaign import CAMPAIGNS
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


def _fake_run(tmp_path: Path, tests: tuple[str, ...] = ("random_road_E40_sbds",)) -> Path:
    """A directory shaped like a run: its campaign file and one empty recording per test."""
    from protocols.records import RecordWriter

    run = tmp_path / "run"
    (run / "tests").mkdir(parents=True)
    (run / "campaign.toml").write_text(SMALL)
    for name in tests:
        RecordWriter(run / "tests" / f"{name}.rec", background_flush=False).close()
    return run


@pytest.mark.parametrize("command", ["report", "export"])
def test_report_and_export_of_a_directory_that_is_not_a_run(command, tmp_path, capsys):
    # report needs the run's campaign, export only its recordings (tests/test_mdf4.py has
    # export's other cases): each line names what the directory lacks.
    plain = tmp_path / "plain"
    plain.mkdir()
    argv = [command, str(plain)] + (["--csv"] if command == "export" else [])
    code, _, err = run_cli(argv, capsys)
    assert code == 2 and len(err.splitlines()) == 1, err
    lacks = "not a run directory (no campaign.toml)" if command == "report" else "no recordings (tests/*.rec)"
    assert str(plain) in err and lacks in err
    assert list(plain.iterdir()) == []  # nothing written into it


def test_export_of_an_unknown_test_names_the_tests_there(tmp_path, capsys):
    run = _fake_run(tmp_path, ("random_road_E40_sbds", "sbds_characterisation_sbds"))
    code, _, err = run_cli(["export", str(run), "--csv", "--test", "nosuch"], capsys)
    assert code == 2 and len(err.splitlines()) == 1, err
    assert "'nosuch'" in err and "allowed: random_road_E40_sbds, sbds_characterisation_sbds" in err
    assert not (run / "csv").exists()


def test_replay_of_a_missing_file(tmp_path, capsys):
    out = tmp_path / "replay"
    code, _, err = run_cli(["replay", str(tmp_path / "road.csv"), "--out", str(out)], capsys)
    assert code == 2 and len(err.splitlines()) == 1, err
    assert "road.csv" in err and "file not found" in err and "t_s,zr_m or .npy" in err
    assert not out.exists()


@pytest.mark.parametrize("command", ["run", "replay"])
def test_a_bogus_interface_is_refused_before_anything_is_written(command, tmp_path, capsys):
    if command == "run":
        source = tmp_path / "small.toml"
        source.write_text(SMALL)
    else:
        source = tmp_path / "road.csv"
        source.write_text("t_s,zr_m\n0.0,0.0\n0.001,0.0\n")
    out = tmp_path / "out"
    code, _, err = run_cli([command, str(source), "--out", str(out), "--interface", "bogus"], capsys)
    assert code == 2 and len(err.splitlines()) == 1, err
    assert "interface 'bogus'" in err and "allowed:" in err and "socketcan" in err and "remote" in err
    assert not out.exists()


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


def test_live_hil_launcher_with_a_bogus_interface_is_one_line_and_restores_handlers(tmp_path, capsys):
    # The launcher's SIGTERM flag is installed before the HIL comes up; a bus that fails
    # to open must neither print a traceback nor leave the handler (the conftest check).
    from bench.launch import main as launch_main

    code = launch_main(["--interface", "bogus", "--workdir", str(tmp_path / "hil"), "--run-s", "1"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "'bogus'" in err and "socketcan" in err, err


def test_hil_faults_name_the_watchdog_and_leave_out_planned_restarts(tmp_path):
    """The run's fault list (results.json, the report): every watchdog trip the firmware
    logged, with how long it waited and why, except those inside a planned controller
    restart (and up to 1 s after it)."""
    from bench.runner import hil_faults

    hil = tmp_path / "hil"
    hil.mkdir()
    (hil / "restarts.jsonl").write_text(json.dumps({"from_mono": 100.0, "to_mono": 100.5, "args": []}) + "\n")
    (hil / "firmware.log").write_text(
        "ts=1 mono=100.2 proc=firmware level=warning event=watchdog mode=PASSIVE latched=True "
        "plant_time_s=19.9999 silent_ms=52\n"
        "ts=2 mono=150.0 proc=firmware level=warning event=watchdog mode=PASSIVE latched=True "
        "plant_time_s=14.7815 silent_ms=2000.4 reason=\"no answer\"\n"
        "ts=3 mono=160.0 proc=firmware level=warning event=watchdog mode=PASSIVE latched=True "
        "plant_time_s=3.9999 silent_ms=51\n")
    assert hil_faults(tmp_path) == [
        "firmware: watchdog tripped to PASSIVE at plant time 14.7815 s (no command for 2000.4 ms, no answer)",
        "firmware: watchdog tripped to PASSIVE at plant time 3.9999 s (no command for 51 ms)",
    ]


@pytest.mark.parametrize("name, words", [("bogus", ()), ("random_road_D60_sbds,duty_sweep_sbds", ("no comma list",))])
def test_an_unknown_only_test_is_refused_before_anything_is_written(name, words, tmp_path, capsys):
    """``--only`` with a name the campaign lacks used to run nothing and write an empty
    report, exit 0."""
    out = tmp_path / "out"
    code, _, err = run_cli(["run", str(CAMPAIGNS / "paper.toml"), "--out", str(out), "--only", "force_displacement_sbds",
                            "--only", name], capsys)
    assert code == 2 and len(err.splitlines()) == 1, err
    assert "--only" in err and repr(name) in err and "allowed:" in err and "random_road_E40_original" in err
    assert all(w in err for w in words)
    assert not out.exists()
