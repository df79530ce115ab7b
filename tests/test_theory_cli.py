"""sbds-theory: JSON shapes, files written, and one-line errors with exit code 2."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bench.theory import main

KEYS = {"ms", "mu", "mr", "ks", "cs", "ku", "cu", "kh", "ch", "mh", "Mh"}
OUTS = {"sprung_acc", "dynamic_load", "deflection", "inertial_acc"}


def run_json(capsys, *argv):
    assert main([*argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_params_json(capsys, tmp_path):
    data = run_json(capsys, "params", "--out", str(tmp_path))
    assert set(data) == KEYS
    assert data["mr"] == {"value": 526.0, "unit": "kg", "source": "paper"}
    assert all(v["source"] in ("paper", "derived", "calibrated", "assumed") for v in data.values())


def test_freq_json_and_figures(capsys, tmp_path):
    data = run_json(capsys, "freq", "--out", str(tmp_path))
    n = len(data["freq_hz"])
    assert n > 100 and data["freq_hz"][0] == pytest.approx(0.1) and data["freq_hz"][-1] == pytest.approx(100)
    for s in ("ideal", "original", "sbds"):
        assert set(data[s]) == OUTS and all(len(v) == n for v in data[s].values())
        f1, f2 = data["main_frequencies_hz"][s]
        assert f1 < f2
    for name in OUTS:
        assert (tmp_path / f"freq_{name}.png").stat().st_size > 1000
        assert (tmp_path / f"freq_{name}.csv").read_text().startswith("freq_hz,ideal,original,sbds")


def test_table_json_reacts_to_velocity_amplitude(capsys, tmp_path):
    a = run_json(capsys, "table", "--out", str(tmp_path), "--velocity-amplitude", "0.05")
    b = run_json(capsys, "table", "--out", str(tmp_path), "--velocity-amplitude", "1000")
    assert a["velocity_amplitude_mps"] == 0.05 and set(a["outputs"]) == OUTS
    assert set(a["outputs"]["deflection"]) == {"sbds_vs_original_pct", "sbds_vs_ideal_pct"}
    # A huge excitation keeps the SBDS locked for most of each cycle: nearly the original.
    for out in OUTS:
        assert abs(b["outputs"][out]["sbds_vs_original_pct"]) < 5.0
        assert abs(a["outputs"][out]["sbds_vs_original_pct"]) > abs(b["outputs"][out]["sbds_vs_original_pct"])


def test_sweep_json(capsys, tmp_path):
    data = run_json(capsys, "sweep", "--param", "kh_ratio", "--values", "1,3", "--out", str(tmp_path))
    assert data["param"] == "kh_ratio" and [r["value"] for r in data["rows"]] == [1.0, 3.0]
    assert set(data["rows"][0]["outputs"]) == OUTS
    assert data["rows"][0]["outputs"] != data["rows"][1]["outputs"]
    assert (tmp_path / "sweep_kh_ratio_sprung_acc.png").exists()


def test_simulate_json(capsys, tmp_path):
    data = run_json(capsys, "simulate", "--road", "E", "--speed-kmh", "30", "--duration-s", "2", "--seed", "3",
                    "--out", str(tmp_path))
    assert set(data["rms"]) == {"ideal", "original", "sbds"}
    for s, r in data["rms"].items():
        assert set(r) == {"inertial_force", "sprung_acc", "dynamic_load", "deflection"}
        assert all(np.isfinite(v) and v > 0 for v in r.values()) or s == "ideal"
    assert data["rms"]["ideal"]["inertial_force"] == 0.0
    assert data["rms"]["sbds"]["inertial_force"] < data["rms"]["original"]["inertial_force"]
    assert (tmp_path / "psd_sprung_acc.png").exists()


def test_calibrate_check_lists_every_target(capsys, tmp_path):
    data = run_json(capsys, "calibrate", "--check", "--out", str(tmp_path))
    names = [t["name"] for t in data["targets"]]
    assert len(names) == 10 and any("fz" in n for n in names) and any("RMS" in n for n in names)
    assert data["max_abs_residual"] == max(abs(t["residual"]) for t in data["targets"])


#: Bad input -> what the one line must name: the flag (or file) and what is allowed.
BAD = {
    "freq velocity -1": (["freq", "--velocity-amplitude", "-1"], ["--velocity-amplitude", "finite number > 0", "'-1'"]),
    "freq velocity nan": (["freq", "--velocity-amplitude", "nan"], ["--velocity-amplitude", "finite number > 0"]),
    "table params missing": (["table", "--params", "/nonexistent/params.toml"],
                             ["/nonexistent/params.toml", "not found", "TOML"]),
    "sweep param": (["sweep", "--param", "stiffness", "--values", "1"], ["--param", "'stiffness'", "'kh_ratio'"]),
    "sweep values words": (["sweep", "--param", "Mh", "--values", "a,b"], ["--values", "numbers", "'a,b'"]),
    "sweep values negative": (["sweep", "--param", "Mh", "--values", "-0.01"], ["--values", "positive", "'-0.01'"]),
    "simulate road": (["simulate", "--road", "Z"], ["--road", "'Z'", "'E'"]),
    "simulate speed": (["simulate", "--speed-kmh", "0"], ["--speed-kmh", "> 0", "'0'"]),
    "simulate duration": (["simulate", "--duration-s", "-3"], ["--duration-s", "> 0", "'-3'"]),
    "simulate seed": (["simulate", "--seed", "x"], ["--seed", "int", "'x'"]),
    "calibrate maxiter words": (["calibrate", "--maxiter", "many"], ["--maxiter", "integer in 1..100000", "'many'"]),
    "calibrate maxiter 0": (["calibrate", "--maxiter", "0"], ["--maxiter", "integer in 1..100000", "'0'"]),
    "calibrate seed": (["calibrate", "--seed", "-1"], ["--seed", "integer in 0..4294967295", "'-1'"]),
    "calibrate velocity": (["calibrate", "--velocity-amplitude", "0"], ["--velocity-amplitude", "> 0", "'0'"]),
    "report velocity": (["report", "--velocity-amplitude", "0"], ["--velocity-amplitude", "> 0", "'0'"]),
    "duty-sweep freq": (["duty-sweep", "--freq-hz", "-2"], ["--freq-hz", "> 0", "'-2'"]),
    "duty-sweep points": (["duty-sweep", "--points", "1"], ["--points 1", "allowed: 2..1001"]),
    "no such command": (["nosuchcommand"], ["command", "'nosuchcommand'", "'calibrate'"]),
    "no command": ([], ["command", "required"]),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_inputs_give_one_line_naming_flag_and_allowed_and_exit_2(case, capsys, tmp_path):
    argv, expected = BAD[case]
    if argv[:1] == ["calibrate"]:
        # Should the check ever let one through, the fit must not rewrite the shipped files.
        argv = [*argv, "--write-to", str(tmp_path / "calibrated")]
    with pytest.raises(SystemExit) as ex:
        code = main(argv + ["--out", str(tmp_path)] if argv and argv[0] != "nosuchcommand" else argv)
        raise SystemExit(code)
    assert ex.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err and len(err.splitlines()) == 1, err
    missing = [text for text in expected if text not in err]
    assert not missing, f"{missing} not in: {err}"


def test_calibrate_refuses_a_write_to_that_is_a_file_before_fitting(capsys, tmp_path, monkeypatch):
    from firmware_sim.physics import calibration

    def no_fit(*args, **kwargs):
        raise AssertionError("the fit ran before --write-to was checked")
    monkeypatch.setattr(calibration, "calibrate", no_fit)
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["calibrate", "--write-to", str(f), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(f) in err and "--write-to must be a directory" in err, err


def test_bad_parameter_file_is_one_line(capsys, tmp_path):
    bad = tmp_path / "p.toml"
    bad.write_text("[ms]\nvalue = -5\nunit = \"kg\"\nsource = \"paper\"\n")
    assert main(["table", "--params", str(bad), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "ms" in err and "allowed" in err


def test_out_must_be_a_directory(capsys, tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["table", "--out", str(f)]) == 2
    assert "--out" in capsys.readouterr().err


def test_duty_sweep_json_model_and_truth(capsys, tmp_path):
    data = run_json(capsys, "duty-sweep", "--points", "6", "--out", str(tmp_path))
    assert set(data) >= {"duty", "model_c", "measured_c", "c_passive", "c0"}
    duty, model, measured = (np.asarray(data[k]) for k in ("duty", "model_c", "measured_c"))
    assert duty[0] == 0 and duty[-1] == 1 and len(measured) == 6
    assert model[0] == pytest.approx(data["c0"]) and np.all(np.diff(model) > 0)
    # Real diodes: the truth gives less damping than the model, never more.
    assert np.all(measured[1:] < model[1:]) and np.all(measured[1:] > 0.8 * model[1:])
    ideal = run_json(capsys, "duty-sweep", "--points", "6", "--ideal-diodes", "--out", str(tmp_path))
    np.testing.assert_allclose(ideal["measured_c"], ideal["model_c"], rtol=0.01)
    assert (tmp_path / "duty_sweep.png").exists()


def test_report_writes_markdown_with_every_section(capsys, tmp_path):
    assert main(["report", "--out", str(tmp_path), "--duration-s", "2"]) == 0
    text = (tmp_path / "report.md").read_text()
    for heading in ("## Parameters", "## Frequency response", "Table 6", "## Sweep", "## Time domain",
                    "## Calibration targets"):
        assert heading in text
    for link in ("freq_sprung_acc.png", "psd_sprung_acc.png"):
        assert f"({link})" in text and (tmp_path / link).exists()
    assert json.loads((tmp_path / "results.json").read_text())["rms"]["original"]["inertial_force"] > 0
