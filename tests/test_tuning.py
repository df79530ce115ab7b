"""Tuning and baselines (bench/tuning.py, sbds-theory tune): objective, optimiser, runs, CLI."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bench import tuning
from bench.theory import main as theory_main
from protocols.errors import ConfigError

E40 = tuning.Road("E", 40.0)


def fig(a: float, load: float = 1.0, defl: float = 0.03, stops: float = 10.0) -> tuning.RoadFigures:
    return tuning.RoadFigures(a, load, defl, stops)


def test_roads_parse_and_an_empty_set_is_one_line() -> None:
    assert tuning.parse_roads("D60, e40,F20") == (tuning.Road("D", 60.0), E40, tuning.Road("F", 20.0))
    assert E40.label == "E40"
    for bad, fragment in ((",", "is empty"), ("", "is empty"), ("Z40", "class A-H"), ("E", "expected CLASS")):
        with pytest.raises(ConfigError, match=fragment) as info:
            tuning.parse_roads(bad)
        assert "\n" not in str(info.value)


def test_the_constraints_allow_the_slack_and_no_more_stop_engagements() -> None:
    at = {"sprung_acc": -20.0, "dynamic_load": 5.0, "deflection": 5.0, "stop_engagements": 0}
    assert tuning.meets_constraints(at)
    assert not tuning.meets_constraints({**at, "dynamic_load": 5.01})
    assert not tuning.meets_constraints({**at, "deflection": 5.01})
    assert not tuning.meets_constraints({**at, "stop_engagements": 1})


def test_score_is_the_mean_ratio_plus_penalties_per_excess() -> None:
    ref = {"D60": fig(6.0), "E40": fig(12.0)}
    # 10 % better on both, constraints met (load +5 % is allowed, not more).
    good = tuning.score({"D60": fig(5.4, load=1.05), "E40": fig(10.8, defl=0.0315)}, ref)
    assert good.feasible and good.objective == pytest.approx(0.9)
    assert good.change_pct["D60"]["sprung_acc"] == pytest.approx(-10.0)
    # Deflection 10 % up on E40 (5 % over) and two more end-stop engagements on D60 (20 %).
    bad = tuning.score({"D60": fig(5.4, stops=12.0), "E40": fig(10.8, defl=0.033)}, ref)
    assert not bad.feasible
    assert bad.objective == pytest.approx(0.9 + tuning.PENALTY * (0.05 + 0.2))
    assert tuning.score({"D60": fig(5.4, stops=12.0)}, {"D60": fig(6.0)}, constrained=False).objective == \
        pytest.approx(0.9)


@settings(max_examples=200, deadline=None)
@given(u=st.floats(0.0, 1.0), name=st.sampled_from([s for specs in tuning.TUNABLE.values() for s in specs]))
def test_gain_box_round_trips(u: float, name: tuning.GainSpec) -> None:
    value = name.from_unit(u)
    assert name.lo * (1 - 1e-12) <= value <= name.hi * (1 + 1e-12)
    assert name.to_unit(value) == pytest.approx(u, abs=1e-9)


def test_a_start_outside_the_box_starts_at_its_nearer_end() -> None:
    # A start of 0 on a log-scale box (the active bound's q_load once shipped as 0) starts
    # the search at the box's low end: it raised a math domain error on log10(0).
    spec = next(s for s in tuning.TUNABLE["active"] if s.name == "q_load")
    assert spec.log and spec.lo > 0.0
    assert spec.to_unit(0.0) == 0.0 and spec.to_unit(spec.lo / 10) == 0.0 and spec.to_unit(spec.hi * 10) == 1.0
    assert all(0.0 <= s.to_unit(tuning.shipped_gains("active")[s.name]) <= 1.0 for s in tuning.TUNABLE["active"])


def test_tunable_gains_are_the_laws_fields_and_start_from_the_shipped_config() -> None:
    import dataclasses

    from controller.config import ControllerConfig
    from controller.laws import LAWS

    for law, specs in tuning.TUNABLE.items():
        base = tuning.IDEAL.get(law) or tuning.VARIANTS.get(law, (law,))[0]
        fields = {f.name for f in dataclasses.fields(LAWS[base])}
        assert {s.name for s in specs} <= fields, law
        start = tuning.shipped_gains(law)
        assert set(start) == {s.name for s in specs}
    assert tuning.shipped_gains("lqr")["c_base"] == ControllerConfig().laws.lqr.c_base
    with pytest.raises(ConfigError, match="allowed: fixed"):
        tuning.shipped_gains("pid")


class FakeEvaluator(tuning.Evaluator):
    """Figures from a closed form of the gains: the optimiser's wiring, not the plant."""

    def __init__(self, form) -> None:
        super().__init__(tuning.Settings((E40,), seeds=(1,), duration_s=3.0), say=lambda _msg: None)
        self.form = form
        self.calls = 0

    def figures(self, law, gains, *, regen=False):
        self.calls += 1
        return {"E40": self.form(law, gains)}


def test_long_sets_of_runs_report_their_progress(monkeypatch) -> None:
    # Each fake run takes 40 s on a fake clock: past a minute the set reports how many
    # runs are done and an ETA, at most every PROGRESS_EVERY_S; a short set says nothing.
    now = [0.0]

    def run(job):
        now[0] += 40.0
        return tuning.RunMetrics(1.0, 1.0, 0.03, 0)

    monkeypatch.setattr(tuning, "run_job", run)
    said: list[str] = []
    settings = tuning.Settings((E40, tuning.Road("F", 20.0)), seeds=(1, 2, 3), duration_s=3.0)
    ev = tuning.Evaluator(settings, say=said.append, clock=lambda: now[0])
    figs = ev.figures("fixed", {"c": 1.0})
    assert set(figs) == {"E40", "F20"}
    assert said == ["    fixed: 2/6 runs, elapsed 1.3 min, ETA 2.7 min",
                    "    fixed: 3/6 runs, elapsed 2.0 min, ETA 2.0 min",
                    "    fixed: 4/6 runs, elapsed 2.7 min, ETA 1.3 min",
                    "    fixed: 5/6 runs, elapsed 3.3 min, ETA 0.7 min"]
    said.clear()
    monkeypatch.setattr(tuning, "run_job", lambda job: tuning.RunMetrics(1.0, 1.0, 0.03, 0))
    ev.figures("fixed", {"c": 1.0})
    assert said == []


def test_the_optimiser_finds_a_known_minimum_and_keeps_to_its_budget() -> None:
    def form(law, gains):
        if law == "fixed" and "c" in gains:
            return fig(10.0 + (math.log(gains["c"] / 17_000.0)) ** 2)
        return fig(10.0)

    ev = FakeEvaluator(form)
    tuned = tuning.optimise("fixed", ev, None, maxfev=30)
    assert tuned.gains["c"] == pytest.approx(17_000.0, rel=0.02)
    assert tuned.evaluations <= 30

    # Two gains, the optimum inside the box but against a constraint the penalty enforces.
    def form2(law, gains):
        a = 10.0 + (math.log10(gains["c_sky"]) - 4.5) ** 2 - 0.5 * math.log10(gains["c_min"] / 150.0)
        return fig(a, defl=0.03 * (1.0 + 0.02 * math.log10(gains["c_min"] / 150.0) ** 2))

    ev2 = FakeEvaluator(form2)
    ref = {"E40": fig(10.0)}
    tuned2 = tuning.optimise("skyhook", ev2, ref, maxfev=120)
    assert tuned2.score.feasible and tuned2.gains["c_sky"] == pytest.approx(10 ** 4.5, rel=0.1)
    assert tuned2.score.change_pct["E40"]["deflection"] <= 100 * tuning.CONSTRAINT_SLACK + 0.5


def test_settings_reject_what_no_run_can_do() -> None:
    with pytest.raises(ConfigError, match="--roads is empty"):
        tuning.Settings(())
    with pytest.raises(ConfigError, match="--seeds"):
        tuning.Settings((E40,), seeds=())
    with pytest.raises(ConfigError, match="--duration-s 1; allowed"):
        tuning.Settings((E40,), duration_s=1.0)
    with pytest.raises(ConfigError, match="--configuration"):
        tuning.Settings((E40,), configuration="hydraulic")


@pytest.mark.slow
def test_one_run_is_deterministic_and_counts_the_end_stops() -> None:
    first = tuning.evaluate("fixed", {"c": 15_000.0}, E40, 4, duration_s=3.0)
    again = tuning.evaluate("fixed", {"c": 15_000.0}, E40, 4, duration_s=3.0)
    assert (first.sprung_acc, first.stop_engagements) == (again.sprung_acc, again.stop_engagements)
    assert first.stop_engagements > 0  # E 40 drives the SBDS into its stops
    assert tuning.stop_engagements(np.array([0.0, 0.05, 0.05, 0.0, -0.05, 0.0, 0.05]), 0.04) == 3


@pytest.mark.parametrize("configuration", ["sbds", "original"])
def test_the_active_bound_acts_on_the_plant_models_state(configuration: str) -> None:
    from controller.plant_model import load_plant_model
    from firmware_sim.physics.network import build_network
    from firmware_sim.physics.parameters import load_parameters

    nodes = build_network(load_parameters(), configuration).nodes
    rel, road_col = tuning.relative_state_map(nodes, configuration == "sbds")
    x = np.arange(1.0, 2 * len(nodes) + 1.0)
    z = dict(zip(nodes, x[:len(nodes)]))
    v = dict(zip(nodes, x[len(nodes):]))
    zr = 0.25
    expected = [z["s"] - z["u"], z["u"] - zr] + ([z["h"] - z["u"]] if "h" in nodes else []) + \
        [v[n] for n in ("s", "u", "h") if n in nodes]
    np.testing.assert_array_equal(rel @ x + road_col * zr, expected)
    assert len(expected) == len(load_plant_model().linear(sbds=configuration == "sbds").states)


@pytest.mark.slow
def test_the_active_bound_without_force_is_the_undamped_plant() -> None:
    # An LQR whose force costs everything asks for (almost) none: the run is then the
    # firmware plant with no damper at all, which timedomain.simulate gives independently.
    from firmware_sim.physics.parameters import load_parameters
    from firmware_sim.physics.timedomain import Plant, simulate

    run = tuning.evaluate_ideal("active", {"q_load": 0.0, "q_deflection": 0.0, "q_sbds": 0.0, "r_force": 1.0},
                                E40, 2, duration_s=3.0)
    zr = tuning._road_profile(E40, 2, 3.0)
    ref = simulate(Plant.from_parameters(load_parameters().replace(cs=0.0), "sbds"), zr)
    keep = ref.t_s >= tuning.SETTLE_S
    assert run.sprung_acc == pytest.approx(float(np.sqrt(np.mean(ref.channels["sprung_acc"][keep] ** 2))), rel=2e-3)
    counted = tuning.stop_engagements(ref.channels["sbds_deformation"][keep], load_parameters().Mh)
    assert counted > 0 and run.stop_engagements == pytest.approx(counted, abs=2)
    with pytest.raises(ConfigError, match="allowed: q_load"):
        tuning.evaluate_ideal("active", {"c_base": 1.0}, E40, 2, duration_s=3.0)


def test_the_exact_state_reference_is_the_lqr_law_through_an_ideal_damper() -> None:
    # An lqr whose force costs everything asks for its c_base alone (the end-stop rule out
    # of reach): through an ideal damper that is the plant's own passive damper at c_base,
    # which timedomain.simulate gives independently; the reach only trims the slowest
    # moments (the rectifier's dead zone), so the figures agree to 0.2 %.
    from firmware_sim.physics.parameters import load_parameters
    from firmware_sim.physics.timedomain import Plant, simulate

    gains = {"q_deflection": 1.0, "q_sbds": 1.0, "r_force": 1.0, "c_base": 9_000.0, "stop_margin": 10.0}
    run = tuning.evaluate_ideal("lqr_exact", gains, E40, 2, duration_s=3.0)
    zr = tuning._road_profile(E40, 2, 3.0)
    ref = simulate(Plant.from_parameters(load_parameters().replace(cs=9_000.0), "sbds"), zr)
    keep = ref.t_s >= tuning.SETTLE_S
    for name in tuning.METRICS:
        rms = float(np.sqrt(np.mean(ref.channels[name][keep] ** 2)))
        assert getattr(run, name) == pytest.approx(rms, rel=2e-3), name
    with pytest.raises(ConfigError, match="needs no state"):
        tuning.exact_state_run("fixed", {}, zr)
    with pytest.raises(ConfigError, match="allowed: active, active_preview, lqr_exact, lqr_preview_exact, clairvoyant"):
        tuning.evaluate_ideal("lqr", {}, E40, 2, duration_s=3.0)


def test_the_preview_reference_is_given_the_road_ahead() -> None:
    # The lqr law at its shipped weights, on the true state, without a preview (its
    # continuous design) and designed for and given 0.3 s of the road ahead (discrete):
    # the road ahead is worth several percent of sprung acceleration (fed a zero road
    # instead, the preview design does not pass this).
    exact = tuning.evaluate_ideal("lqr_exact", {}, E40, 2, duration_s=3.0)
    preview = tuning.evaluate_ideal("lqr_preview_exact", {}, E40, 2, duration_s=3.0)
    assert preview.sprung_acc < 0.95 * exact.sprung_acc
    # The upper bound too: the same weights given the road ahead.
    active = tuning.evaluate_ideal("active", dict(tuning.ACTIVE_WEIGHTS), E40, 2, duration_s=3.0)
    active_preview = tuning.evaluate_ideal("active_preview", dict(tuning.ACTIVE_WEIGHTS), E40, 2, duration_s=3.0)
    assert active_preview.sprung_acc < 0.9 * active.sprung_acc
    assert tuning.PREVIEW_S == 0.3 and tuning.IDEAL["lqr_preview_exact"] == "lqr"


def test_the_closed_loop_preview_variant_runs_on_a_rig_that_gives_the_preview(monkeypatch) -> None:
    from bench import reference_loop

    seen = {}

    def fake_loop(zr, **kwargs):
        seen.update(kwargs)
        raise RuntimeError("stop here")

    monkeypatch.setattr(reference_loop, "run_reference_loop", fake_loop)
    with pytest.raises(RuntimeError, match="stop here"):
        tuning.evaluate("lqr_preview", dict(tuning.PREVIEW_GAINS), E40, 1, duration_s=3.0)
    assert seen["law"] == "lqr" and seen["preview_s"] == tuning.PREVIEW_S
    assert seen["flags"]["laws.lqr.preview_s"] == tuning.PREVIEW_S and seen["flags"]["laws.lqr.q_load"] == 1.78564
    # A law whose own default takes a preview gets it from the rig too, as do its gains'.
    for gains, preview in (({}, 0.1), ({"preview_s": 0.2}, 0.2)):
        seen.clear()
        with pytest.raises(RuntimeError, match="stop here"):
            tuning.evaluate("mpc", gains, E40, 1, duration_s=3.0)
        assert seen["law"] == "mpc" and seen["preview_s"] == preview
    # Its tuned gains are the lqr law's; the preview is left to the rig (commented).
    tuned = tuning.Tuned("lqr_preview", {"q_load": 2.0}, {}, tuning.Score(0.8, True, {}), 1)
    assert tuning.toml_snippet(tuned, "CMD").splitlines() == [
        "[laws.lqr]  # tuned: CMD", "q_load = 2", "# preview_s = 0.3  # lqr_preview: with a rig that gives it"]


@pytest.mark.parametrize("argv", [
    ["tune"],
    ["tune", "--law", "pid"],
    ["tune", "--law", "lqr", "--roads", ","],
    ["tune", "--law", "lqr", "--seeds", "x"],
    ["tune", "--law", "lqr", "--duration-s", "1"],
    ["tune", "--check", "--laws", "lqr,pid"],
    ["tune", "--law", "lqr", "--check"],
    ["tune", "--pareto"],
    ["tune", "--pareto", "--law", "fixed", "--roads", "E40"],
    ["tune", "--pareto", "--law", "lqr", "--weights", "0,2"],
    ["tune", "--check", "--fixed-c", "1", "--roads", "E40"],
    ["tune", "--check", "--laws", "lqr_exact"],
    ["tune", "--pareto", "--law", "lqr_exact", "--roads", "E40"],
    ["tune", "--law", "lqr", "--clairvoyant"],
], ids=" ".join)
def test_bad_tuning_input_is_one_line_and_exit_2(argv: list[str], tmp_path, capsys) -> None:
    try:
        code = theory_main([*argv, "--out", str(tmp_path)])
    except SystemExit as exc:
        code = exc.code
    err = capsys.readouterr().err.strip()
    assert code == 2 and err and len(err.splitlines()) == 1, err


def test_pareto_sweeps_the_harvest_weight_with_regeneration(tmp_path) -> None:
    class Fake(FakeEvaluator):
        def figures(self, law, gains, *, regen=False):
            w = gains.get("harvest_weight", 0.0)
            return {"E40": tuning.RoadFigures(10.0 + w, 1.0, 0.03, 1.0, 1000.0 * w if regen else 0.0)}

    payload = tuning.pareto("lqr", Fake(None), tmp_path, weights=(0.0, 0.5, 1.0))
    pts = payload["points"]["E40"]
    assert [p["weight"] for p in pts] == [0.0, 0.5, 1.0]
    assert [p["harvested_power_w"] for p in pts] == [0.0, 500.0, 1000.0]
    assert payload["without_regen"]["E40"]["harvested_power_w"] == 0.0
    assert (tmp_path / "pareto_lqr_E40.png").exists() and (tmp_path / "pareto_lqr.json").exists()


def test_check_judges_every_law_against_the_fixed_damper_and_the_active_bound(tmp_path) -> None:
    a_s = {"fixed": 10.0, "active": 7.0, "active_preview": 5.0, "clairvoyant": 6.0, "lqr_exact": 8.2,
           "lqr_preview_exact": 7.9, "lqr_preview": 8.0, "lqr": 8.5, "add": 9.5}
    asked = {}

    class Fake(FakeEvaluator):
        def figures(self, law, gains, *, regen=False):
            asked[law] = dict(gains)
            return {"E40": tuning.RoadFigures(a_s[law], 1.0, 0.03, 10.0)}

    payload = tuning.check(["lqr", "add"], Fake(None), tmp_path, fixed_c=17_000.0)
    assert payload["baseline"]["gains"] == {"c": 17_000.0}
    rows = {r[0]: r for r in tuning.check_table(payload)}
    assert rows["lqr"][2] == pytest.approx(-15.0) and rows["add"][2] == pytest.approx(-5.0)
    # Share of the active bound's improvement (-30 %) each law reaches.
    assert rows["lqr"][6] == pytest.approx(50.0) and rows["active"][6] == pytest.approx(100.0)
    # With lqr among the laws, its exact-state and preview references are judged too; the
    # clairvoyant damper only when asked for.
    assert rows["lqr_exact"][2] == pytest.approx(-18.0) and rows["lqr_preview_exact"][2] == pytest.approx(-21.0)
    assert rows["active_preview"][2] == pytest.approx(-50.0) and asked["active_preview"] == asked["active"]
    # ... and the lqr law with the road preview in the closed loop, at the preview gains.
    assert rows["lqr_preview"][2] == pytest.approx(-20.0) and asked["lqr_preview"] == dict(tuning.PREVIEW_GAINS)
    assert "clairvoyant" not in rows and math.isnan(rows["lqr"][7])
    assert (tmp_path / "check.json").is_file() and (tmp_path / "check.png").is_file()
    # Asked for, it is held to the fixed damper judged against, and each law's share of
    # its improvement (-40 %) is given.
    rows = {r[0]: r for r in tuning.check_table(tuning.check(["lqr"], Fake(None), tmp_path, fixed_c=17_000.0,
                                                             clairvoyant=True))}
    assert asked["clairvoyant"] == {"c": 17_000.0}
    assert rows["clairvoyant"][2] == pytest.approx(-40.0) and rows["lqr"][7] == pytest.approx(37.5)


def test_law_flags_keep_an_integer_gain_an_integer() -> None:
    # The controller's config refuses 3.0 for an integer parameter (the mpc law's iterations).
    from controller.config import load_config

    flags = tuning.law_flags("mpc", {"iterations": 3, "w_load": np.float64(2.0)}, configuration="sbds", regen=False)
    assert flags["laws.mpc.iterations"] == 3 and type(flags["laws.mpc.w_load"]) is float
    assert load_config(None, environ={}, flags={"law": "mpc", **flags}).laws.mpc.iterations == 3
