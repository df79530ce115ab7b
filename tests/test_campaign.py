"""Campaign files and procedure definitions: validation, expansion, shipped campaigns, drives."""

from __future__ import annotations

import datetime
import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from bench import campaign as cp
from bench import procedures
from bench.procedures import base
from bench.procedures.duty_sweep import DutySweep
from bench.procedures.force_displacement import ForceDisplacement
from bench.procedures.frequency_point import PAPER_FREQUENCIES_HZ, FrequencyPoint
from bench.procedures.random_road import RandomRoad
from bench.procedures.replay import REPLAY_EXAMPLE_PATH, write_replay_example
from bench.procedures.sbds_characterisation import SbdsCharacterisation
from firmware_sim.physics.buffer import default_buffer_path, load_buffer
from firmware_sim.physics.parameters import load_parameters
from protocols.errors import ConfigError
from protocols.rig_wire import EXCITER_STROKE_M, RigSetup, Specimen, SprungMass

CAMPAIGNS = Path(cp.__file__).with_name("campaigns")

BASE = """\
[campaign]
name = "t"
out = "{out}/{name}_{timestamp}"

[campaign.defaults]
seed = 3

[[test]]
protocol = "random_road"
road = "E"
speed_kmh = 40.0
duration_s = 4.0

[[test]]
protocol = "frequency_point"
frequency_hz = [5.0, 10.0]
settle_s = 0.5
"""


@pytest.fixture(scope="module")
def params():
    return load_parameters()


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "camp.toml"
    p.write_text(text.replace("{out}", str(tmp_path / "runs")), encoding="utf-8")
    return p


def _line(path: Path, marker: str) -> int:
    return next(i for i, line in enumerate(path.read_text().splitlines(), start=1) if marker in line)


# -- shipped campaigns -----------------------------------------------------------------------------


def test_paper_campaign_runs_every_procedure_with_and_without_sbds():
    c = cp.load_campaign(CAMPAIGNS / "paper.toml")
    names = [t.name for t in c.tests]
    assert len(names) == len(set(names))
    names_run = {t.procedure_name for t in c.tests}
    assert names_run == set(procedures.PROCEDURE_NAMES)
    for name in procedures.PROCEDURE_NAMES:
        confs = {t.configuration for t in c.tests if t.procedure_name == name}
        # The buffer specimen is the SBDS itself; every other protocol runs both ways.
        assert confs == ({"sbds"} if name == "sbds_characterisation" else {"sbds", "original"})
    roads = {(t.procedure.road, t.procedure.speed_kmh, t.procedure.duration_s) for t in c.tests
             if isinstance(t.procedure, RandomRoad)}
    assert roads == {("D", 60.0, 20.0), ("E", 40.0, 20.0), ("F", 20.0, 20.0)}
    freqs = sorted({t.procedure.frequency_hz for t in c.tests if isinstance(t.procedure, FrequencyPoint)})
    assert freqs == list(PAPER_FREQUENCIES_HZ)
    assert "random_road_E40_sbds" in names and "frequency_point_30Hz_original" in names
    replay = c.test("replay_example_sbds").procedure
    assert Path(replay.path).is_file() and Path(replay.path).is_absolute()
    assert c.header.defaults.clock == "lockstep"


def test_quick_campaign_is_small(params):
    c = cp.load_campaign(CAMPAIGNS / "quick.toml")
    assert {t.procedure_name for t in c.tests} == {"random_road", "frequency_point", "sbds_characterisation",
                                                   "duty_sweep"}
    plant_time_s = sum(t.drive(params).duration_s for t in c.tests)
    assert plant_time_s < 30.0
    duty = next(t for t in c.tests if t.procedure_name == "duty_sweep")
    assert duty.procedure.points == 5


def test_shipped_replay_example_is_regenerated_exactly(tmp_path):
    fresh = write_replay_example(tmp_path / "r.csv")
    assert fresh.read_bytes() == REPLAY_EXAMPLE_PATH.read_bytes()


# -- expansion and naming -------------------------------------------------------------------------


def test_sweeps_and_configurations_expand_to_unique_names(tmp_path):
    c = cp.load_campaign(_write(tmp_path, BASE))
    assert [t.name for t in c.tests] == [
        "random_road_E40_sbds", "random_road_E40_original",
        "frequency_point_5Hz_sbds", "frequency_point_5Hz_original",
        "frequency_point_10Hz_sbds", "frequency_point_10Hz_original"]
    road = c.tests[0]
    assert road.procedure.seed == 3  # the campaign default reaches the procedure
    assert road.control_law == "fixed" and road.clock == "lockstep" and road.rate_hz == 10_000.0
    assert road.line == _line(tmp_path / "camp.toml", "[[test]]")


def test_frequency_point_without_frequency_takes_the_paper_points(tmp_path, params):
    c = cp.load_campaign(_write(tmp_path, BASE + '\n[[test]]\nprotocol = "frequency_point"\nname = "fp"\n'
                                                  'configurations = ["original"]\n'), params=params)
    fp = [t.name for t in c.tests if t.name.startswith("fp_")]
    assert fp == [f"fp_{f:g}Hz_original" for f in PAPER_FREQUENCIES_HZ]


def test_meta_carries_procedure_parameters_and_settling(tmp_path, params):
    t = cp.load_campaign(_write(tmp_path, BASE)).tests[2]
    drive = t.drive(params)
    meta = t.meta(drive)
    assert meta["frequency_hz"] == 5.0 and meta["configuration"] == "sbds"
    assert meta["amplitude_m"] == pytest.approx(0.1 / (2 * math.pi * 5.0))
    assert meta["settle_s"] == pytest.approx(drive.settle_s) and meta["duration_s"] == pytest.approx(drive.duration_s)


def test_run_directory_is_created_only_on_request(tmp_path):
    c = cp.load_campaign(_write(tmp_path, BASE))
    assert not (tmp_path / "runs").exists()  # loading writes nothing
    now = datetime.datetime(2024, 5, 1, 12, 30, 0)
    run = cp.create_run_dir(c, now=now)
    assert run == tmp_path / "runs" / "t_20240501T123000"
    assert (run / "campaign.toml").read_text() == c.text
    with pytest.raises(FileExistsError):  # a run is never overwritten
        cp.create_run_dir(c, now=now)


MATRIX = """
[campaign]
name = "m"

[[test]]
protocol = "random_road"
duration_s = 4.0
settle_s = 1.0
configurations = ["sbds"]

[test.matrix]
roads = [{road = "D", speed_kmh = 60.0}, {road = "E", speed_kmh = 40.0}]
kh = {factors = [0.5, 2.0]}
seed = [1, 2]
control_law = ["fixed", "skyhook"]
"""


def test_matrix_expands_every_combination_with_names_that_tell_them_apart(tmp_path, params):
    c = cp.load_campaign(_write(tmp_path, MATRIX), params=params)
    assert len(c.tests) == 2 * 2 * 2 * 2
    assert c.tests[0].name == "random_road_D60_kh0.5x_seed1_fixed_sbds"
    assert c.tests[-1].name == "random_road_E40_kh2x_seed2_skyhook_sbds"
    t = next(t for t in c.tests if t.name == "random_road_E40_kh2x_seed1_skyhook_sbds")
    assert (t.procedure.road, t.procedure.speed_kmh, t.procedure.seed, t.control_law) == ("E", 40.0, 1, "skyhook")
    assert t.parameters == (("kh", "factor", 2.0),)
    # The factor applies to the run's value, and the recording says what the test ran with.
    assert t.suspension(params).kh == pytest.approx(2.0 * params.kh)
    assert t.suspension(params).ch == params.ch
    meta = t.meta(t.drive(params), params)
    assert meta["parameters"] == {"kh": {"factor": 2.0, "value": pytest.approx(2.0 * params.kh)}}


def test_matrix_of_values_sets_a_parameter(tmp_path, params):
    text = MATRIX.replace('kh = {factors = [0.5, 2.0]}', 'Mh = [0.03]').replace("seed = [1, 2]\n", "")
    c = cp.load_campaign(_write(tmp_path, text), params=params)
    assert {t.suspension(params).Mh for t in c.tests} == {0.03}
    assert c.tests[0].name == "random_road_D60_Mh0.03_fixed_sbds"


def test_the_shipped_sensitivity_campaign_sweeps_the_four_sbds_parameters(params):
    c = cp.load_campaign(Path(cp.__file__).with_name("campaigns") / "sensitivity.toml", params=params)
    swept = {t.parameters[0][0] for t in c.tests if t.parameters}
    assert swept == {"kh", "ch", "mh", "Mh"}
    plain = [t.name for t in c.tests if not t.parameters]
    assert sorted(plain) == sorted(f"random_road_{r}_{conf}" for r in ("D60", "E40", "F20")
                                   for conf in ("sbds", "original"))


BAD_MATRIX = {
    "unknown parameter": ("kh = {factors = [0.5, 2.0]}", "kx = [1.0]", "test[0].matrix.kx", "unknown key; allowed:"),
    "empty list": ("seed = [1, 2]", "seed = []", "test[0].matrix.seed", "an empty or missing value list"),
    "factors of a procedure field": ("seed = [1, 2]", "seed = {factors = [1]}", "test[0].matrix.seed",
                                     "must be {factors = [...]} of a suspension parameter"),
    "negative factor": ("{factors = [0.5, 2.0]}", "{factors = [-0.5]}", "test[0].matrix.kh", "numbers > 0"),
    "unknown key in a label's table": ('speed_kmh = 60.0}', 'sped = 60.0}', "test[0].matrix.roads",
                                       "sped is not allowed"),
}


@pytest.mark.parametrize("case", sorted(BAD_MATRIX))
def test_bad_matrix_names_the_key_and_what_is_allowed(tmp_path, case):
    old, new, key, words = BAD_MATRIX[case]
    assert old in MATRIX
    path = _write(tmp_path, MATRIX.replace(old, new, 1))
    with pytest.raises(ConfigError) as info:
        cp.load_campaign(path)
    assert info.value.key == key and words in str(info.value) and "\n" not in str(info.value)


# -- bad files: one ConfigError naming file, line and key; nothing written -------------------------


BAD = {
    "unknown key": ("duration_s = 4.0", "duraton_s = 4.0", "test[0].duraton_s", "unknown key"),
    "wrong type": ("speed_kmh = 40.0", 'speed_kmh = "fast"', "test[0].speed_kmh", "wrong type"),
    "unknown road class": ('road = "E"', 'road = "Z"', "test[0].road", "allowed"),
    "negative duration": ("duration_s = 4.0", "duration_s = -4.0", "test[0].duration_s", "out of range"),
    "unknown protocol": ('protocol = "random_road"', 'protocol = "random_rod"', "test[0].protocol",
                         "unknown protocol"),
    "bad frequency in a sweep": ("frequency_hz = [5.0, 10.0]", "frequency_hz = [5.0, -10.0]",
                                 "test[1].frequency_hz", "out of range"),
    "unknown defaults key": ("seed = 3", "sed = 3", "campaign.defaults.sed", "unknown key"),
    "unknown control law": ("seed = 3", 'control_law = "magic"', "campaign.defaults.control_law", "allowed"),
    "unknown out field": ("{name}_{timestamp}", "{name}_{date}", "campaign.out", "unknown field"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_campaign_names_file_line_and_key(tmp_path, case, capsys):
    old, new, key, words = BAD[case]
    assert old in BASE
    path = _write(tmp_path, BASE.replace(old, new, 1))
    with pytest.raises(ConfigError) as info:
        cp.load_campaign(path)
    err = info.value
    assert err.file == str(path) and err.key == key and words in str(err)
    assert err.line == _line(path, "out =" if case == "unknown out field" else new)
    assert "\n" not in str(err)
    # The command line: one line, exit code 2, no run directory.
    assert cp.main(["check", str(path)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and key in lines[0]
    assert not (tmp_path / "runs").exists()


def test_missing_replay_file(tmp_path):
    path = _write(tmp_path, BASE + '\n[[test]]\nprotocol = "replay"\npath = "nowhere.csv"\n')
    with pytest.raises(ConfigError) as info:
        cp.load_campaign(path)
    assert info.value.key == "test[2].path" and info.value.line == _line(path, "nowhere.csv")
    assert "file not found" in str(info.value) and "nowhere.csv" in str(info.value)


def test_bad_replay_file_content_names_both_files(tmp_path):
    (tmp_path / "bad.csv").write_text("time,z\n0,0\n1,1\n")
    path = _write(tmp_path, BASE + '\n[[test]]\nprotocol = "replay"\npath = "bad.csv"\n')
    with pytest.raises(ConfigError) as info:
        cp.load_campaign(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}:{_line(path, 'bad.csv')}: test[2].path:") and "bad.csv" in msg and "header" in msg


def test_duplicate_test_names(tmp_path):
    path = _write(tmp_path, BASE + '\n[[test]]\nprotocol = "frequency_point"\nfrequency_hz = 10.0\n'
                                   "settle_s = 0.5\n")
    with pytest.raises(ConfigError) as info:
        cp.load_campaign(path)
    assert "duplicate test name 'frequency_point_10Hz_sbds'" in str(info.value)
    headers = [i for i, line in enumerate(path.read_text().splitlines(), start=1) if line == "[[test]]"]
    assert info.value.key == "test[2].name" and info.value.line == headers[2]  # the third table, no name key


def test_configuration_not_allowed_for_the_buffer(tmp_path):
    path = _write(tmp_path, BASE + '\n[[test]]\nprotocol = "sbds_characterisation"\n'
                                   'configurations = ["sbds", "original"]\n')
    with pytest.raises(ConfigError) as info:
        cp.load_campaign(path)
    assert info.value.key == "test[2].configurations" and "buffer specimen" in str(info.value)


def test_settling_longer_than_the_road_is_caught_before_output(tmp_path):
    path = _write(tmp_path, BASE.replace("duration_s = 4.0", "duration_s = 1.0"))
    with pytest.raises(ConfigError) as info:
        cp.load_campaign(path)
    assert info.value.key == "test[0].duration_s" and info.value.line == _line(path, "duration_s = 1.0")
    assert not (tmp_path / "runs").exists()


def test_missing_campaign_table_and_file(tmp_path):
    path = _write(tmp_path, BASE.split("[[test]]")[0].replace("[campaign]\n", "[campaing]\n"))
    with pytest.raises(ConfigError, match="unknown key; allowed: campaign, test"):
        cp.load_campaign(path)
    with pytest.raises(ConfigError, match="file not found"):
        cp.load_campaign(tmp_path / "none.toml")


# -- procedures -------------------------------------------------------------------------------------


def test_registry_is_read_only_and_names_its_procedures():
    with pytest.raises(TypeError):
        procedures.REGISTRY["x"] = ("bench.procedures.random_road", "RandomRoad")  # type: ignore[index]
    with pytest.raises(ConfigError, match="unknown protocol 'nope'; allowed: sbds_characterisation"):
        procedures.procedure_class("nope")
    for name, cls in zip(procedures.PROCEDURE_NAMES, procedures.procedure_classes()):
        assert cls.name == name and issubclass(cls, base.Procedure)


def test_frequency_point_amplitude_rule():
    w = 2 * math.pi
    assert FrequencyPoint(frequency_hz=1.0).played_amplitude_m == pytest.approx(0.1 / w)
    assert FrequencyPoint(frequency_hz=30.0).played_amplitude_m == pytest.approx(0.1 / (30 * w))
    # Displacement limited at low frequency, acceleration limited at high frequency.
    assert FrequencyPoint(frequency_hz=0.1).played_amplitude_m == pytest.approx(0.05)
    fast = FrequencyPoint(frequency_hz=30.0, velocity_amplitude_mps=1.0)
    assert fast.played_amplitude_m == pytest.approx(30.0 / (30 * w) ** 2)
    assert FrequencyPoint(frequency_hz=5.0, amplitude_m=0.002).played_amplitude_m == 0.002


def test_drives_set_up_the_rig(params):
    fd = ForceDisplacement().drive(params, configuration="original")
    assert fd.rig == RigSetup(sbds=False, sprung=SprungMass.FIXED, torsion_bar=False)
    assert np.max(np.abs(fd.zr_m)) == pytest.approx(0.08, rel=1e-6)
    road = RandomRoad(road="D", speed_kmh=60.0).drive(params)
    assert road.rig.sbds and not road.rig.sprung_fixed and len(road.zr_m) == 200_000
    # Derived settling: three time constants of the slowest mode (original: 1.29 1/s).
    orig = RandomRoad().drive(params, configuration="original")
    assert orig.settle_s == pytest.approx(3.0 / base.slowest_decay_rate_per_s(params, "original"))
    assert 2.0 < orig.settle_s < 2.6
    ch = SbdsCharacterisation().drive(params)
    assert ch.rig.specimen is Specimen.BUFFER and ch.settle_s == 1.0 and ch.duration_s == pytest.approx(6.0, abs=1e-3)
    with pytest.raises(ConfigError, match="not allowed for sbds_characterisation"):
        SbdsCharacterisation().drive(params, configuration="original")


def test_duty_sweep_schedule_covers_the_drive(params):
    proto = DutySweep(points=3, frequency_hz=2.0, cycles=2, settle_cycles=1)
    drive = proto.drive(params)
    sched = drive.duty_schedule
    assert [s.duty for s in sched] == [0.0, 0.5, 1.0]
    assert sched[0].t_start_s == pytest.approx(1.0)  # after the 2-cycle ramp at 2 Hz
    assert all(b.t_start_s == pytest.approx(a.t_end_s) for a, b in zip(sched, sched[1:]))
    assert all(s.analyse_from_s == pytest.approx(s.t_start_s + 0.5) for s in sched)
    assert drive.duration_s >= sched[-1].t_end_s
    assert np.max(np.abs(np.gradient(drive.zr_m, 1e-4))) == pytest.approx(0.2, rel=1e-3)


def test_buffer_parameters_with_provenance(tmp_path):
    b = load_buffer()
    assert (b.kb, b.cb, b.hb) == (386_000.0, 603.0, 0.61)
    assert b.k_suspension_n_per_m == pytest.approx(235_460.0)
    assert {k: q.source for k, q in b.provenance.items()} == {"kb": "paper", "cb": "paper", "hb": "paper",
                                                               "mb": "assumed"}
    bad = tmp_path / "buffer.toml"
    bad.write_text(default_buffer_path().read_text().replace('unit = "N/m"', 'unit = "N/mm"'))
    with pytest.raises(ConfigError) as info:
        load_buffer(bad)
    assert info.value.key == "kb" and info.value.file == str(bad) and info.value.line == 6


def test_drives_are_prepared_for_the_exciter_stroke():
    p = load_parameters()
    drive = RandomRoad(road="F", speed_kmh=20.0, duration_s=20.0).drive(p)
    assert np.max(np.abs(drive.zr_m)) <= EXCITER_STROKE_M
    assert drive.zr_m[0] == 0.0 and drive.zr_m[-1] == 0.0
    assert str(base.DRIVE_HIGHPASS_HZ) in drive.source
    with pytest.raises(ConfigError, match="exciter stroke"):
        RandomRoad(road="H", speed_kmh=20.0, duration_s=20.0).drive(p)


# -- the control campaign: laws, regeneration, harvest weight ----------------------------------------


def test_the_shipped_control_campaign_covers_laws_roads_configurations_and_regeneration(params):
    from bench.runner import CampaignRunner

    c = cp.load_campaign(CAMPAIGNS / "control.toml", params=params)
    roads = {f"{t.procedure.road}{t.procedure.speed_kmh:g}" for t in c.tests}
    assert roads == {"D60", "E40", "F20"}
    plain = [t for t in c.tests if not t.harvest_weight]
    assert {(t.control_law, t.configuration, t.regen) for t in plain} == {
        (law, conf, regen) for law in ("fixed", "lqr", "add") for conf in ("sbds", "original")
        for regen in (False, True)}
    assert {t.procedure.seed for t in c.tests} == {1, 2, 3}
    assert {t.harvest_weight for t in c.tests} == {0.0, 0.5, 1.0}
    assert all(t.regen and t.control_law == "lqr" for t in c.tests if t.harvest_weight)
    assert c.header.targets.law == "lqr"  # the default law, mpc, takes a preview: preview.toml judges it
    # The runner hands the controller what each test asks for.
    t = next(t for t in c.tests if t.name == "random_road_E40_seed2_lqr_regen_original")
    args = CampaignRunner._controller_args(type("R", (), {"params": params})(), t, None)
    assert args[args.index("--law") + 1] == "lqr"
    assert "modes.allow_regen=true" in args and "sbds=false" in args
    h = next(t for t in c.tests if t.name == "random_road_F20_seed1_harvest0.5_sbds")
    args = CampaignRunner._controller_args(type("R", (), {"params": params})(), h, None)
    assert "laws.lqr.harvest_weight=0.5" in args and "sbds=true" in args
    f = next(t for t in c.tests if t.name == "random_road_D60_seed1_fixed_noregen_sbds")
    args = CampaignRunner._controller_args(type("R", (), {"params": params})(), f, None)
    assert "modes.allow_regen=false" in args and f"laws.fixed.c={f.damping_n_s_per_m!r}" in args
    assert t.meta()["regen"] is True and h.meta()["harvest_weight"] == 0.5


@pytest.mark.parametrize(("line", "key", "words"), [
    ("regen = 1", "test[0].regen", "allowed: true or false"),
    ("harvest_weight = 1.5", "test[0].harvest_weight", "allowed: a number in [0, 1]"),
    ('harvest_weight = 0.5\ncontrol_law = "fixed"', "test[0].harvest_weight", "the fixed law has no harvest weight"),
    ("preview_s = 0.3", "test[0].preview_s", "the fixed law takes no road preview; allowed: 0 with control_law "
                                              "'fixed', a number in [0, 1] s with lqr"),
    ('preview_s = 2.0\ncontrol_law = "lqr"', "test[0].preview_s", "allowed: a number in [0, 1] s"),
    ('control_law = "lqr"\ngains = {r_force = -1.0}', "test[0].gains", "r_force: -1.0 (m/s^2/N)^2 is out of range"),
    ("gains = {q_load = 1.0}", "test[0].gains", "q_load: unknown key; allowed: c"),
    ('gains = {c = "firm"}', "test[0].gains", "c = 'firm' is not allowed; allowed: a table of the law's parameters"),
    ("gains = {c = 9000.0}", "test[0].gains", "c has a key of its own; allowed: damping_n_s_per_m instead"),
    ('control_law = "lqr"\ngains = {preview_s = 0.3}', "test[0].gains",
     "preview_s has a key of its own; allowed: preview_s instead"),
])
def test_bad_run_keys_name_the_key(tmp_path, line, key, words):
    text = BASE.replace("duration_s = 4.0\n", f"duration_s = 4.0\n{line}\n", 1)
    with pytest.raises(ConfigError) as info:
        cp.load_campaign(_write(tmp_path, text))
    assert info.value.key == key and words in str(info.value) and "\n" not in str(info.value)


def test_the_preview_campaign_runs_its_preview_tests_on_a_rig_with_the_preview(params):
    from bench.runner import CampaignRunner
    from bench.tuning import PREVIEW_GAINS

    c = cp.load_campaign(CAMPAIGNS / "preview.toml", params=params)
    preview = [t for t in c.tests if t.preview_s]
    assert len(c.tests) == 45 and len(preview) == 27 and {t.preview_s for t in preview} == {0.1, 0.3}
    assert {(t.control_law, t.preview_s) for t in c.tests} == {("fixed", 0.0), ("lqr", 0.0), ("lqr", 0.3),
                                                              ("mpc", 0.3), ("mpc", 0.1)}
    # Its verdict judges the mpc law against issue 13's targets.
    targets = c.header.targets
    assert (targets.law, targets.law_sprung_acc_change_pct, targets.law_dynamic_load_change_pct,
            targets.law_deflection_change_pct) == ("mpc", -15.0, 5.0, 5.0)
    t = c.test("random_road_E40_seed2_preview0.3s_sbds")
    # Its gains on top of the shipped lqr law's are PREVIEW_GAINS, every one of them.
    from controller.config import ControllerConfig
    shipped = ControllerConfig().laws.lqr
    assert {k: dict(t.gains).get(k, getattr(shipped, k)) for k in PREVIEW_GAINS} == dict(PREVIEW_GAINS)
    runner = type("R", (), {"params": params})()
    args = CampaignRunner._controller_args(runner, t, None)
    assert "laws.lqr.preview_s=0.3" in args and "laws.lqr.q_load=1.78564" in args
    plain = c.test("random_road_E40_seed2_lqr_sbds")
    plain_args = CampaignRunner._controller_args(runner, plain, None)  # a preview law takes the test's: none
    assert "laws.lqr.preview_s=0.0" in plain_args and not any("q_load" in a for a in plain_args)
    # The preview is the rig's: its tests need a HIL of their own.
    assert CampaignRunner.session_key_of(params, t) != CampaignRunner.session_key_of(params, plain)
    mpc = c.test("random_road_E40_seed2_mpc_preview0.3s_sbds")  # the same rig as lqr's preview tests
    assert CampaignRunner.session_key_of(params, mpc) == CampaignRunner.session_key_of(params, t)
    assert {"laws.mpc.preview_s=0.3", "laws.mpc.horizon_s=0.3", "laws.mpc.w_deflection=0.5"} <= set(
        CampaignRunner._controller_args(runner, mpc, None))
    short = c.test("random_road_E40_seed2_preview0.1s_sbds")  # a rig of its own: a shorter preview
    assert CampaignRunner.session_key_of(params, short) != CampaignRunner.session_key_of(params, mpc)
    short_args = CampaignRunner._controller_args(runner, short, None)  # the shipped mpc: the default law
    assert [a for a in short_args if a.startswith("laws.mpc.")] == ["laws.mpc.preview_s=0.1"]
    assert t.meta()["preview_s"] == 0.3 and t.meta()["gains"]["q_load"] == 1.78564 and "gains" not in plain.meta()


def test_a_cluster_gets_the_tests_grouped_by_hil_settings_as_the_serial_run(tmp_path, params, monkeypatch):
    """Workers take tests in submission order; the sensitivity campaign's file order changes
    the suspension at nearly every test (49 changes over 54 tests), and each change restarts
    a worker's HIL. Grouped, the order changes it once per distinct suspension."""
    from bench import executor
    from bench.runner import CampaignRunner

    submitted: list[str] = []

    def capture(cluster, campaign, params, todo, **kwargs):
        submitted.extend(t.name for t in todo)
        return {}

    monkeypatch.setattr(executor, "run_on_cluster", capture)
    c = cp.load_campaign(CAMPAIGNS / "sensitivity.toml")
    runner = CampaignRunner(c, tmp_path / "run", params, progress=lambda line: None)
    runner.run_distributed(cluster=None, resume=False)
    keys = [runner.session_key(c.test(name)) for name in submitted]
    changes = sum(a != b for a, b in itertools.pairwise(keys))
    assert sorted(submitted) == sorted(t.name for t in c.tests)
    assert changes + 1 == len(set(keys)) > 1, f"{changes} HIL settings changes for {len(set(keys))} settings"
    assert submitted == [t.name for t in runner.pending(resume=False)[0]]  # the serial run's order
