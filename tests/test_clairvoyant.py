"""The design model over a horizon (controller/horizon.py: passes, adjoint, solver) and the
clairvoyant damper built on it (bench/clairvoyant.py: optimum, replay)."""

from __future__ import annotations

import numpy as np
import pytest

from bench import clairvoyant as cv
from bench import tuning
from controller import horizon
from protocols.errors import ConfigError

E40 = tuning.Road("E", 40.0)
DT_S = 1e-4
C_FIXED = 16_798.0


def road(seconds: float = 3.0, seed: int = 2) -> np.ndarray:
    return tuning._road_profile(E40, seed, seconds)


def rms(prob: horizon.Problem, u: np.ndarray) -> np.ndarray:
    counted = len(prob.d.road_v) - prob.d.first
    return np.sqrt(prob.sums(u) / counted)


@pytest.mark.parametrize("configuration", ["sbds", "original"])
def test_the_gradient_is_the_adjoint_of_the_design_model(configuration: str) -> None:
    # E 40 drives the SBDS into its stops within the first seconds, so the contact
    # blend's terms are in the gradient too.
    prob = horizon.Problem(cv.design(road(), DT_S, configuration=configuration))
    rng = np.random.default_rng(5)
    u = rng.uniform(0.0, prob.d.u_max, prob.periods)
    weights = rng.uniform(0.5, 2.0, prob.d.out_c.shape[1])
    prob.sums(u)
    grad = prob.gradient(u, weights)
    direction = rng.standard_normal(prob.periods) * 50.0
    eps = 1e-3
    numeric = (weights @ prob.sums(u + eps * direction) - weights @ prob.sums(u - eps * direction)) / (2 * eps)
    assert grad @ direction == pytest.approx(numeric, rel=1e-4)


def test_a_run_split_in_two_windows_is_the_run_in_one() -> None:
    # The receding-horizon use: a window started from the state the last one left gives
    # what one run over both gives (each judged output's sum over its own steps).
    d = cv.design(road(), DT_S)._replace(first=0)
    u = np.random.default_rng(3).uniform(0.0, d.u_max, -(-len(d.road_v) // d.block))
    half = (len(u) // 2) * d.block
    whole = horizon.Problem(d).sums(u)
    head = horizon.Problem(d._replace(road_v=d.road_v[:half]))
    first_half = head.sums(u[:half // d.block])
    tail = horizon.Problem(d._replace(road_v=d.road_v[half:]), x0=head.final_state)
    np.testing.assert_allclose(first_half + tail.sums(u[half // d.block:]), whole, rtol=1e-9)
    assert np.any(head.final_state != 0.0)


def test_the_solver_reaches_the_optimum_of_a_window_and_stays_in_the_box() -> None:
    # The receding-horizon law's solver, on a window of E 40 with the outputs weighted over
    # the fixed damper's mean squares: more steps end lower (the search is non-monotone,
    # so not each step), and many steps reach what scipy's L-BFGS-B finds from the same
    # start (a local optimum of a non-convex cost). The law takes a few steps a period,
    # warm-started.
    import scipy.optimize

    d = cv.design(road(1.5), 1e-3)._replace(first=0)
    prob = horizon.Problem(d)
    weights = np.array([1.0, 0.0, 0.5, 1.0]) / cv.fixed_damper_sums(d, C_FIXED)

    def cost(share: np.ndarray) -> float:
        return float(weights @ prob.sums(share * d.u_max))

    start = np.full(prob.periods, 0.3)
    best = scipy.optimize.minimize(lambda s: (cost(s), prob.gradient(s * d.u_max, weights) * d.u_max), start,
                                   jac=True, method="L-BFGS-B", bounds=[(0.0, 1.0)] * prob.periods).fun
    costs = [cost(start)]
    for iterations in (5, 30, 300):
        found = horizon.plan(prob, weights, start, iterations)
        share = found.share
        assert 0.0 <= share.min() and share.max() <= 1.0 and horizon.MIN_STEP <= found.step <= horizon.MAX_STEP
        assert found.cost == pytest.approx(cost(share), rel=1e-12)
        costs.append(cost(share))
    assert costs == sorted(costs, reverse=True) and costs[1] < costs[0] - 0.3 * (costs[0] - best)
    assert costs[-1] == pytest.approx(best, rel=0.02)


def test_a_failed_line_search_shortens_the_next_step_and_goes_on() -> None:
    # From the optimum with the longest spectral step, every trial (1, 1/2, 1/4) goes
    # uphill: one solver step keeps the start and hands back a step 2**LINE_TRIALS shorter,
    # and the next steps go on from there (a search that gave up would keep the start).
    # Near the optimum the shorter step may fail as well (on some machines: rounding); each
    # failure shortens the step again, so four steps must get below the start.
    d = cv.design(road(1.5), 1e-3)._replace(first=0)
    prob = horizon.Problem(d)
    weights = np.array([1.0, 0.0, 0.5, 1.0]) / cv.fixed_damper_sums(d, C_FIXED)
    best = horizon.plan(prob, weights, np.full(prob.periods, 0.3), 300).share
    at_best = float(weights @ prob.sums(best * d.u_max))
    kept = horizon.plan(prob, weights, best, 1, step=horizon.MAX_STEP)
    assert np.array_equal(kept.share, best) and kept.cost == at_best
    assert kept.step == horizon.MAX_STEP * 0.5 ** horizon.LINE_TRIALS
    assert horizon.plan(prob, weights, best, 4, step=horizon.MAX_STEP).cost < at_best


def test_the_design_model_at_a_fixed_damping_is_the_firmware_plants_passive_damper() -> None:
    # The design model (the controller's linear plant, contact blended) against the
    # firmware's plant with its own damper at the same c, simulated independently.
    from firmware_sim.physics.parameters import load_parameters
    from firmware_sim.physics.timedomain import Plant, simulate

    zr = road()
    d = cv.design(zr, DT_S)
    linear = horizon.Problem(d._replace(c0=C_FIXED, dead_v=0.0))  # F = C_FIXED * v: no electromagnetic part
    model = rms(linear, np.zeros(linear.periods))
    ref = simulate(Plant.from_parameters(load_parameters().replace(cs=C_FIXED), "sbds"), zr)
    keep = ref.t_s >= tuning.SETTLE_S
    for i, name in enumerate(tuning.METRICS):
        truth = float(np.sqrt(np.mean(ref.channels[name][keep] ** 2)))
        assert model[i] == pytest.approx(truth, rel=0.01), name


def test_the_force_law_is_the_actuator_models_damping() -> None:
    # The design's force through the dead band is the ActuatorModel's damping at that
    # speed: c0 + delivery(v) * u.
    from controller.damping import load_actuator_model

    model = load_actuator_model()
    d = cv.design(road(1.5), DT_S)
    for u in (0.0, 5_000.0, 30_000.0):
        for v in (-0.5, -0.05, -0.005, 0.003, 0.02, 0.3):
            force = horizon._force(u, v, d.c0, d.dead_v, d.f_cap)[0]
            assert force == pytest.approx((model.c0 + model.delivery(v) * u) * v, rel=1e-12, abs=1e-12)
    # Past the current cap the electromagnetic force stops growing: no gradient in u.
    assert horizon._force(d.u_max, 10.0, d.c0, d.dead_v, d.f_cap) == pytest.approx((d.c0 * 10.0 + d.f_cap, d.c0, 0.0))


def test_the_replay_applies_each_period_where_the_design_model_does() -> None:
    # Without the SBDS (no contact, so the design model is exact but for its output
    # instant) a random schedule gives the same RMS in the model as replayed on the
    # firmware's plant; a schedule one period late does not.
    zr = road()
    d = cv.design(zr, DT_S, configuration="original")
    prob = horizon.Problem(d)
    schedule = np.random.default_rng(3).uniform(0.0, d.u_max, prob.periods)
    model = rms(prob, schedule)
    run = tuning.run_metrics(cv.replay(zr, schedule, d, configuration="original"), np.inf)
    for i, name in enumerate(tuning.METRICS):
        assert getattr(run, name) == pytest.approx(model[i], rel=2e-3), name
    with pytest.raises(ValueError, match="shorter than the run's control ticks"):
        cv.replay(zr, schedule[:-1], d, configuration="original")


def test_the_optimum_beats_the_fixed_damper_within_the_constraints() -> None:
    schedule, d = cv.optimal_damping(road(), DT_S, C_FIXED)
    prob = horizon.Problem(d)
    fixed = horizon.Problem(d._replace(c0=C_FIXED, dead_v=0.0))
    ratio = rms(prob, schedule) / rms(fixed, np.zeros(fixed.periods))
    assert ratio[0] < 0.9
    assert np.all(ratio[1:] <= 1.0 + tuning.CONSTRAINT_SLACK + 1e-3), ratio
    assert 0.0 <= schedule.min() and schedule.max() <= d.u_max


@pytest.mark.slow
def test_the_replay_on_the_firmware_plant_keeps_the_gain_and_the_constraints() -> None:
    from firmware_sim.physics.parameters import load_parameters
    from firmware_sim.physics.timedomain import Plant, simulate

    run = tuning.evaluate_ideal("clairvoyant", {"c": C_FIXED}, E40, 2, duration_s=3.0)
    ref = simulate(Plant.from_parameters(load_parameters().replace(cs=C_FIXED), "sbds"), road())
    keep = ref.t_s >= tuning.SETTLE_S
    fixed = {name: float(np.sqrt(np.mean(ref.channels[name][keep] ** 2))) for name in tuning.METRICS}
    assert run.sprung_acc < 0.92 * fixed["sprung_acc"]
    for name in ("dynamic_load", "deflection"):
        assert getattr(run, name) <= (1.0 + tuning.CONSTRAINT_SLACK) * fixed[name], name
    # Its cost weighs the SBDS deformation, not the engagements it counts on the firmware's
    # hard stops: over these 3 s one machine's rounding gave 20 against the fixed damper's 19,
    # another's fewer. Within one of the fixed damper's (the campaigns judge 20 s runs).
    stroke = load_parameters().Mh
    assert run.stop_engagements <= tuning.stop_engagements(ref.channels["sbds_deformation"][keep], stroke) + 1


def test_bad_input_names_what_is_allowed() -> None:
    zr = road(1.5)
    with pytest.raises(ConfigError, match="fixed damping 1e\\+06 N\\*s/m; allowed"):
        cv.optimal_damping(zr, DT_S, 1e6)
    with pytest.raises(ConfigError, match="--rate-hz 300; allowed: a whole number"):
        cv.design(zr, DT_S, rate_hz=300.0)
    with pytest.raises(ConfigError, match="allowed: longer than the settle time"):
        cv.design(road(1.0), DT_S)
    with pytest.raises(ConfigError, match="allowed: c"):
        tuning.evaluate_ideal("clairvoyant", {"c_min": 1.0}, E40, 2, duration_s=3.0)
