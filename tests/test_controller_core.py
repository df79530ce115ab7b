"""Controller logic without a bus: estimator, laws, mode manager, control core, config.

Deterministic and fast: synthetic signals, no clock, no sleeps.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller import laws
from controller.config import ControllerConfig, ModeConfig, default_config_path, load_config
from controller.core import CommandOut, ControlCore, StepInputs, run_offline
from controller.damping import ActuatorModel, load_actuator_model
from controller.estimator import Estimate, Estimator, RoadPreview, SensorSample
from controller.modes import ActuatorStatus, ModeManager
from controller.scheduler import PeriodStats
from protocols.can_codec import Codec
from protocols.errors import ConfigError
from protocols.value_tables import (
    ALLOWED_EDGES,
    ActuatorFaultBits,
    ControllerFaultBits,
    ControllerState,
    Mode,
    edge_allowed,
)

DT_S = 0.002


@pytest.fixture(scope="module")
def model() -> ActuatorModel:
    return load_actuator_model()


def make_core(model: ActuatorModel, **overrides: object) -> ControlCore:
    """A core on ``model`` alone: a classical law (skyhook) unless told otherwise, as the
    model-based default needs a plant model these tests of the core do not build."""
    overrides.setdefault("law", "skyhook")
    return ControlCore(ControllerConfig(**overrides), model)  # type: ignore[arg-type]


def body_sample(k: int, freq_hz: float = 1.5) -> SensorSample:
    """A body bouncing at ``freq_hz`` with the wheel lagging behind."""
    w = 2 * math.pi * freq_hz
    t = k * DT_S
    return SensorSample(a_s=-0.02 * w * w * math.sin(w * t), x_rel=0.02 * math.sin(w * t) - 0.01 * math.sin(w * t - 1.0),
                        plant_step=k & 0xFFFF)


# --- estimator -------------------------------------------------------------------------

def _phasor(t: np.ndarray, y: np.ndarray, w: float) -> complex:
    m = np.column_stack([np.sin(w * t), np.cos(w * t)])
    s, c = np.linalg.lstsq(m, y, rcond=None)[0]
    return complex(s, c)


@pytest.mark.parametrize("freq_hz", [1.0, 2.0, 5.0, 10.0])
def test_estimator_sine_gain_and_phase(freq_hz: float) -> None:
    w = 2 * math.pi * freq_hz
    t = np.arange(0.0, 14.0, DT_S)
    z_s, z_u = 0.01 * np.sin(w * t), 0.004 * np.sin(w * t + 1.0)
    v_s, v_u = 0.01 * w * np.cos(w * t), 0.004 * w * np.cos(w * t + 1.0)
    est = Estimator()
    out = np.array([[e.v_s, e.v_rel, e.v_u] for e in
                    (est.update(SensorSample(-w * w * zs, zs - zu), DT_S) for zs, zu in zip(z_s, z_u))])
    settled = t > 10.0  # the 0.15 Hz leak's start transient (tau ~ 1.1 s) has died out
    phasors = {name: (_phasor(t[settled], out[settled, i], w), _phasor(t[settled], true[settled], w))
               for i, (name, true) in enumerate((("v_s", v_s), ("v_rel", v_s - v_u), ("v_u", v_u)))}
    ratio = {name: got / true for name, (got, true) in phasors.items()}
    # Stated bounds (estimator docstring): v_s within 1.5 %, lead <= 9 deg; v_rel within
    # 1 %, lag <= 8 deg.
    assert abs(abs(ratio["v_s"]) - 1) < 0.015
    assert 0.0 <= math.degrees(np.angle(ratio["v_s"])) <= 9.0
    assert abs(abs(ratio["v_rel"]) - 1) < 0.01
    assert -8.0 <= math.degrees(np.angle(ratio["v_rel"])) <= 0.0
    # Closed-form oracle of the leak: gain f / sqrt(f^2 + fc^2), lead atan(fc / f).
    fc = est.sprung_velocity_corner_hz
    assert abs(ratio["v_s"]) == pytest.approx(freq_hz / math.hypot(freq_hz, fc), abs=2e-3)
    assert math.degrees(np.angle(ratio["v_s"])) == pytest.approx(math.degrees(math.atan(fc / freq_hz)), abs=0.1)
    # v_u = v_s - v_rel carries both errors in absolute terms (relative to a small v_u
    # they can be large): |dV_u| <= 0.16 |V_s| + 0.14 |V_rel| (docstring).
    err_u = abs(phasors["v_u"][0] - phasors["v_u"][1])
    assert err_u <= 0.16 * abs(phasors["v_s"][1]) + 0.14 * abs(phasors["v_rel"][1])


def test_estimator_leak_bounds_accelerometer_bias() -> None:
    est = Estimator()
    bias = 0.05
    for _ in range(int(20.0 / DT_S)):
        e = est.update(SensorSample(bias, 0.0), DT_S)
    assert e.v_s == pytest.approx(bias / (2 * math.pi * est.sprung_velocity_corner_hz), rel=0.01)
    assert e.v_u == e.v_s - e.v_rel


def test_estimator_nan_resets_and_returns_nan() -> None:
    est = Estimator()
    for k in range(10):
        est.update(body_sample(k), DT_S)
    assert not est.update(SensorSample(math.nan, 0.0), DT_S).is_finite()
    assert not est.primed
    first = est.update(SensorSample(1.0, 0.01), DT_S)
    assert (first.v_s, first.v_rel) == (0.0, 0.0)  # restarted from rest, nothing poisoned
    assert not est.update(SensorSample(1.0, 0.01), 0.0).is_finite()  # dt <= 0 is as bad


def test_estimator_takes_the_absorber_velocity_and_sbds_deformation_from_the_absorber_frame() -> None:
    est = Estimator(motion_ratio_rad_per_m=100.0, k_theta_rad_per_m=2.0)
    est.update(SensorSample(0.0, 0.0), DT_S)
    # Travel 10 mm, stroke 0.01 rad / 2 = 5 mm: the SBDS is 5 mm deformed; the motor
    # speed gives the absorber velocity, the travel's derivative the travel rate.
    e = est.update(SensorSample(0.0, 0.01, motor_speed_rad_s=50.0, rocker_angle_rad=0.01), DT_S)
    assert e.v_abs == pytest.approx(0.5) and e.v_rel != e.v_abs
    assert e.sbds_deformation == pytest.approx(0.005)
    assert e.sbds_rate == pytest.approx(e.v_rel - e.v_abs)
    without = est.update(SensorSample(0.0, 0.01), DT_S)  # no AbsorberFrame: travel rate, no SBDS reading
    assert without.v_abs == without.v_rel and without.sbds_deformation == 0.0
    with pytest.raises(ValueError):
        Estimator(motion_ratio_rad_per_m=-1.0)
    with pytest.raises(ValueError):
        Estimator(sprung_velocity_corner_hz=0.0)


# --- laws ----------------------------------------------------------------------------------

C_MIN, C_MAX = 500.0, 40_000.0


def est(v_s: float = 0.0, v_rel: float = 0.0, v_u: float | None = None, a_s: float = 0.0) -> Estimate:
    return Estimate(v_s, v_rel, v_s - v_rel if v_u is None else v_u, a_s, 0.0, v_rel)


def bounded_law(name: str, **params: float) -> laws.Law:
    return laws.make_law(name, params, c_range=(C_MIN, C_MAX))


@pytest.mark.parametrize(("v_s", "v_rel", "expected"), [
    (0.2, 0.1, C_MAX), (-0.2, -0.1, C_MAX), (0.2, -0.1, C_MIN), (-0.2, 0.1, C_MIN), (0.0, 0.1, C_MIN)])
def test_skyhook_onoff_sign_cases(v_s: float, v_rel: float, expected: float) -> None:
    assert bounded_law("skyhook_onoff").target_damping(est(v_s, v_rel)) == expected


@pytest.mark.parametrize(("a_s", "v_rel", "expected"), [
    (3.0, 0.1, C_MAX), (-3.0, -0.1, C_MAX), (3.0, -0.1, C_MIN), (-3.0, 0.1, C_MIN)])
def test_add_sign_cases(a_s: float, v_rel: float, expected: float) -> None:
    assert bounded_law("add").target_damping(est(0.0, v_rel, a_s=a_s)) == expected


def test_skyhook_continuous_ratio_clipping_and_guard() -> None:
    law = bounded_law("skyhook", c_sky=10_000.0, v_guard_m_s=0.01)
    assert law.target_damping(est(0.1, 0.2)) == pytest.approx(5_000.0)   # c_sky * v_s / v_rel
    assert law.target_damping(est(0.1, 0.01)) == C_MAX                   # 100 kN*s/m clipped
    assert law.target_damping(est(0.001, 0.5)) == C_MIN                  # 20 N*s/m clipped up
    assert law.target_damping(est(-0.1, 0.2)) == C_MIN                   # force would push: off
    # Guard: |v_rel| below v_guard divides by v_guard, not by ~0.
    assert law.target_damping(est(0.002, 1e-9)) == pytest.approx(10_000.0 * 0.002 / 0.01)


def test_groundhook_sign_cases_and_ratio() -> None:
    law = bounded_law("groundhook", c_ground=10_000.0)
    # Force on the wheel is +c*v_rel: it damps v_u when v_u and v_rel have opposite signs.
    assert law.target_damping(est(0.0, 0.2, v_u=-0.1)) == pytest.approx(5_000.0)
    assert law.target_damping(est(0.0, -0.2, v_u=0.1)) == pytest.approx(5_000.0)
    assert law.target_damping(est(0.0, 0.2, v_u=0.1)) == C_MIN


def test_hybrid_blends_at_force_level() -> None:
    e = est(0.1, 0.2, v_u=-0.3)
    sky = bounded_law("skyhook", c_sky=8_000.0)
    ground = bounded_law("groundhook", c_ground=6_000.0)
    for alpha, ref in ((1.0, sky), (0.0, ground)):
        assert bounded_law("hybrid", alpha=alpha, c_sky=8_000.0, c_ground=6_000.0).target_damping(e) == \
            ref.target_damping(e)
    mid = bounded_law("hybrid", alpha=0.5, c_sky=8_000.0, c_ground=6_000.0).target_damping(e)
    assert mid == pytest.approx((0.5 * 8_000.0 * 0.1 + 0.5 * 6_000.0 * 0.3) / 0.2)


def test_fixed_law_ignores_state_and_range() -> None:
    law = laws.make_law("fixed", {"c": 9_000.0}, c_range=(C_MIN, C_MAX))
    assert law.target_damping(est(1.0, -1.0)) == 9_000.0 and law.bounds() == (9_000.0, 9_000.0)


@pytest.fixture(scope="module")
def plant():
    from controller.plant_model import load_plant_model

    return load_plant_model()


def lqr_law(plant, *, sbds: bool = True, **params: float) -> laws.ClippedLqr:
    law = laws.make_law("lqr", params, c_range=(C_MIN, C_MAX)).with_plant(plant, sbds=sbds)
    assert isinstance(law, laws.ClippedLqr)
    return law


@pytest.mark.parametrize("sbds", [True, False])
def test_lqr_gain_is_python_controls_lqr_of_the_plant_model(plant, sbds: bool) -> None:
    import control

    law = lqr_law(plant, sbds=sbds, q_load=30.0, q_deflection=5e3, q_sbds=2e4, r_force=3e-9, c_base=12_000.0)
    lin = plant.linear(sbds=sbds, c_base_n_s_per_m=12_000.0)
    rows = [lin.row(n) for n in ("sprung_acc", "dynamic_load", "deflection", "sbds_deformation")]
    c = np.array([r.state for r in rows])
    d = np.array([r.force for r in rows])
    w = np.diag([1.0, 30.0, 5e3, 2e4 if sbds else 0.0])
    q = c.T @ w @ c
    k, _, poles = control.lqr(lin.A, lin.b_force.reshape(-1, 1), 0.5 * (q + q.T), d @ w @ d + 3e-9,
                              (c.T @ w @ d).reshape(-1, 1))
    np.testing.assert_allclose(law.gain, np.asarray(k).ravel(), rtol=1e-6)
    assert np.all(np.real(poles) < 0)


def test_lqr_preview_state_gain_is_python_controls_discrete_lqr(plant) -> None:
    # Preview control: the road ahead adds gains on it and leaves the state gain as it is
    # without a preview, the discrete LQR of the plant at the control rate.
    import control

    weights = {"q_load": 30.0, "q_deflection": 5e3, "q_sbds": 2e4, "r_force": 3e-9, "c_base": 12_000.0}
    law = laws.make_law("lqr", {**weights, "preview_s": 0.1}, c_range=(C_MIN, C_MAX)).with_plant(
        plant, sbds=True, rate_hz=500.0)
    lin = plant.linear(sbds=True, c_base_n_s_per_m=12_000.0)
    ad, bf, _, _ = lin.zoh(1.0 / 500.0)
    rows = [lin.row(n) for n in ("sprung_acc", "dynamic_load", "deflection", "sbds_deformation")]
    c, d = np.array([r.state for r in rows]), np.array([r.force for r in rows])
    w = np.diag([1.0, 30.0, 5e3, 2e4])
    q = c.T @ w @ c
    k, _, poles = control.dlqr(ad, bf.reshape(-1, 1), 0.5 * (q + q.T), d @ w @ d + 3e-9, (c.T @ w @ d).reshape(-1, 1))
    np.testing.assert_allclose(law.gain, np.asarray(k).ravel(), rtol=1e-6)
    assert len(law.preview_gain) == 50 and np.all(np.abs(poles) < 1)


def test_lqr_preview_gains_are_the_optimal_control_over_the_previewed_road(plant) -> None:
    # An independent oracle: over the previewed periods the road is known, and after them
    # it is zero (its mean), where the cost to go from x is x'Px (the DARE without
    # preview). So the first control of the finite-horizon least-squares problem over the
    # preview, with that terminal cost, is the optimum: -(gain @ x + preview_gain @ w).
    import scipy.linalg

    law = laws.make_law("lqr", {"q_load": 30.0, "q_deflection": 5e3, "q_sbds": 2e4, "r_force": 3e-9,
                                "c_base": 12_000.0, "preview_s": 0.02}, c_range=(C_MIN, C_MAX)).with_plant(
        plant, sbds=True, rate_hz=500.0)
    lin = plant.linear(sbds=True, c_base_n_s_per_m=12_000.0)
    ad, bf, br, _ = lin.zoh(1.0 / 500.0)
    rows = [lin.row(n) for n in ("sprung_acc", "dynamic_load", "deflection", "sbds_deformation")]
    c, d, f = (np.array([getattr(r, k) for r in rows]) for k in ("state", "force", "road"))
    half_w = np.sqrt(np.diag([1.0, 30.0, 5e3, 2e4]))
    q = c.T @ half_w ** 2 @ c
    p = scipy.linalg.solve_discrete_are(ad, bf.reshape(-1, 1), 0.5 * (q + q.T), np.array([[d @ half_w ** 2 @ d
                                        + 3e-9]]), s=(c.T @ half_w ** 2 @ d).reshape(-1, 1))
    horizon, n = len(law.preview_gain), ad.shape[0]
    rng = np.random.default_rng(7)
    x0, w = rng.standard_normal(n) * 1e-3, rng.standard_normal(horizon) * 0.3
    # x_k = G_k [x0, w, u] (affine, stacked): rows of the least-squares problem in u.
    g = np.hstack([np.eye(n), np.zeros((n, 2 * horizon))])
    blocks, rhs = [], []
    for k in range(horizon):
        row = half_w @ (c @ g)
        row[:, n + horizon + k] += half_w @ d
        row[:, n + k] += half_w @ f
        blocks.append(row)
        rhs.append(np.zeros(4))
        blocks.append(np.eye(1, n + 2 * horizon, n + horizon + k) * np.sqrt(3e-9))
        rhs.append(np.zeros(1))
        nxt = ad @ g
        nxt[:, n + k] += br
        nxt[:, n + horizon + k] += bf
        g = nxt
    blocks.append(np.linalg.cholesky(p + 1e-30 * np.eye(n)).T @ g)
    rhs.append(np.zeros(n))
    a = np.vstack(blocks)
    known = np.concatenate([x0, w])
    u = np.linalg.lstsq(a[:, n + horizon:], -(a[:, :n + horizon] @ known), rcond=None)[0]
    np.testing.assert_allclose(-(law.gain @ x0 + law.preview_gain @ w), u[0], rtol=1e-6)


def test_lqr_preview_acts_on_the_road_ahead_and_refuses_a_bad_one(plant) -> None:
    law = laws.make_law("lqr", {"c_base": 12_000.0, "stop_margin": 10.0, "preview_s": 0.02},
                        c_range=(C_MIN, C_MAX)).with_plant(plant, sbds=True, rate_hz=500.0)
    x, v = np.zeros(6), 0.2
    none = law.target_damping(est_state(plant, x, v))
    ahead = np.full(10, 0.5)
    with_road = law.target_damping(Estimate(0.0, v, 0.0, 0.0, 0.0, v, state=x, road_preview=ahead))
    # The wanted force moves by the preview gains' sum times the road velocity, over v.
    expected = 12_000.0 - float(law.preview_gain @ ahead) / v
    assert with_road == pytest.approx(min(max(expected, C_MIN), C_MAX)) and with_road != none
    # A zero road ahead is no preview; a short one counts the rest as zero; NaN: c_max.
    assert law.target_damping(Estimate(0.0, v, 0.0, 0.0, 0.0, v, state=x, road_preview=np.zeros(10))) == none
    short = law.target_damping(Estimate(0.0, v, 0.0, 0.0, 0.0, v, state=x, road_preview=ahead[:3]))
    assert short == pytest.approx(min(max(12_000.0 - float(law.preview_gain[:3] @ ahead[:3]) / v, C_MIN), C_MAX))
    bad = Estimate(0.0, v, 0.0, 0.0, 0.0, v, state=x, road_preview=np.array([math.nan]))
    assert law.target_damping(bad) == C_MAX


def mpc_law(plant, **params: float) -> laws.RecedingHorizon:
    law = laws.make_law("mpc", params, c_range=(C_MIN, C_MAX)).with_plant(plant, sbds=True, rate_hz=500.0)
    assert isinstance(law, laws.RecedingHorizon)
    return law


def test_mpc_plans_from_the_state_and_the_road_ahead_and_forgets_its_plan_on_reset(plant) -> None:
    from controller import horizon

    law = mpc_law(plant)
    assert law.preview_periods == 50 and law.block == 2  # 0.1 s at 500 Hz; 1 ms design steps
    moving = np.zeros(6)
    moving[3:] = 0.05, 0.1, 0.12  # vs, vu, vh (after zs-zu, zu-zr, zh-zu): the absorber compressing
    ahead = 0.005 * np.sin(np.linspace(0.0, 6.0, law.preview_periods))  # [m/s]
    e = est_state(plant, moving, 0.05 - 0.12)._replace(road_preview=ahead)
    # The contract: the damping of the first period of horizon.plan's answer, from this
    # state over this road (each period's velocity held over its design steps), started
    # from the fixed start; the rest of the plan, shifted a period, is the next start.
    problem, work = law.work.problem, law.work
    start = work.start.copy()
    problem.x0[:] = moving
    problem.d.road_v[:] = 0.0  # beyond the preview: the road velocity's mean
    problem.d.road_v[:ahead.size * law.block] = np.repeat(ahead, law.block)
    expected = horizon.plan(problem, work.weights, start, law.iterations)
    first = law.target_damping(e)
    assert C_MIN < first < C_MAX
    assert first == C_MIN + float(expected.share[0]) * (C_MAX - C_MIN)
    assert np.array_equal(work.share, np.append(expected.share[1:], expected.share[-1]))
    warm = law.target_damping(e)  # from that start: another answer
    law.reset()
    assert np.array_equal(work.share, start) and law.target_damping(e) == first != warm
    assert mpc_law(plant).target_damping(e) == first  # a fresh law plans as a reset one
    # The road ahead enters the plan. The plant is linear and the force c v_abs odd, so
    # the whole motion mirrored (state and road) asks for the same damping; the state
    # alone mirrored does not.
    law.reset()
    assert law.target_damping(e._replace(road_preview=None)) != first
    law.reset()
    assert law.target_damping(e._replace(state=-moving, v_rel=0.07, v_abs=0.07, road_preview=-ahead)) == first
    law.reset()
    assert law.target_damping(e._replace(state=-moving, v_rel=0.07, v_abs=0.07)) != first
    # No state: the reference damping; a bad preview: c_max, as every law; a state the
    # model cannot follow (its plan's cost not finite): the reference damping.
    assert law.target_damping(est(0.1, 0.1)) == law.c_reference
    assert law.target_damping(e._replace(road_preview=np.array([math.nan]))) == C_MAX
    huge = est_state(plant, np.full(6, 1e200), 0.1)
    assert law.target_damping(huge) == law.c_reference and np.array_equal(work.share, start)


@settings(max_examples=50, deadline=None)
@given(state=st.lists(st.one_of(st.floats(-1.0, 1.0), st.floats(-1e300, 1e300)), min_size=6, max_size=6),
       v=st.floats(-10.0, 10.0),
       ahead=st.one_of(st.none(), st.lists(st.floats(-1e3, 1e3), min_size=0, max_size=200)))
def test_mpc_is_always_finite_and_within_bounds(plant, state: list[float], v: float, ahead) -> None:
    # On the law's own rule (under target_damping's clip and its non-finite guard).
    law = mpc_law(plant)
    road = None if ahead is None else np.array(ahead, dtype=float)
    c = law._damping(Estimate(0.0, v, 0.0, 0.0, 0.0, v, state=np.array(state), road_preview=road), C_MIN, C_MAX)
    assert math.isfinite(c) and C_MIN <= c <= C_MAX


def test_mpc_refuses_a_preview_past_its_window_and_a_plan_without_a_rate(plant) -> None:
    with pytest.raises(ConfigError, match="preview_s 0.5 s exceeds horizon_s 0.2 s; allowed"):
        laws.make_law("mpc", {"preview_s": 0.5}, c_range=(C_MIN, C_MAX))
    with pytest.raises(ConfigError, match="needs the control rate"):
        laws.make_law("mpc", c_range=(C_MIN, C_MAX)).with_plant(plant, sbds=True)


def test_road_preview_reads_the_road_ahead_at_the_times_it_was_given_for() -> None:
    # Lockstep: one height per period, given 5 periods ahead of its sample.
    period, ahead = 0.002, 5
    road = np.random.default_rng(3).normal(0.0, 0.01, 60)  # the road at the start of each period
    preview = RoadPreview(ahead, period, timeout_s=3 * period)
    got = []
    for k in range(40):
        preview.add(k * period, road[k + ahead], ahead * period)
        got.append(preview.velocities(k * period))
    # Filled: each period's mean velocity from the heights at its two ends (float time keys).
    for k in range(ahead, 40):
        np.testing.assert_allclose(got[k], np.diff(road[k:k + ahead + 1]) / period, rtol=1e-9, atol=1e-9)
    # Before it is filled, the stretch not yet seen counts as flat road.
    np.testing.assert_allclose(got[0], 0.0)
    # (at period 2 the heights from period 5 on were given: the periods from there are known)
    np.testing.assert_allclose(got[2][:3], 0.0, atol=1e-9)
    np.testing.assert_allclose(got[2][3:], np.diff(road[ahead:ahead + 3]) / period, rtol=1e-9)
    # A law that takes more than the rig gives: the far periods count as flat.
    short = RoadPreview(8, period, timeout_s=1.0)
    for k in range(20):
        short.add(k * period, road[k + ahead], ahead * period)
    far = short.velocities(19 * period)
    np.testing.assert_allclose(far[:ahead], np.diff(road[19:19 + ahead + 1]) / period, rtol=1e-9)
    np.testing.assert_allclose(far[ahead:], 0.0, atol=1e-9)
    # Silent past the timeout: no preview; non-finite or out-of-order heights are dropped.
    assert preview.velocities(39 * period + 4 * period) is None
    preview.add(50 * period, math.nan, ahead * period)
    assert preview.velocities(50 * period) is None
    preview.add(60 * period, 0.5, ahead * period)
    preview.add(59 * period, 9.0, ahead * period)  # for an earlier time than the last: dropped
    np.testing.assert_allclose(preview.velocities(60 * period), 0.0)  # the one height kept: flat
    with pytest.raises(ValueError, match="allowed: >= 1 period"):
        RoadPreview(0, period, 1.0)


def test_a_preview_law_in_the_core_reads_the_road_ahead_from_its_samples(model: ActuatorModel, plant,
                                                                          caplog) -> None:
    from controller.daemon import RECEIVES, receives

    config = load_config(None, environ={}, flags={"law": "lqr", "laws.lqr.preview_s": 0.02})
    core = ControlCore(config, model, plant)
    assert core.preview is not None and core.preview.periods == 10 and receives(core) == (*RECEIVES, "RoadPreview")
    assert receives(ControlCore(load_config(None, environ={}, flags={"law": "lqr"}), model, plant)) == RECEIVES
    # A road rising at 0.1 m/s, its height 0.02 s ahead of each sample.
    period = config.period_s
    samples = [SensorSample(0.0, 0.0, 0.0, False, k, 0.0, 0.1 * (k * period + 0.02), 0.02) for k in range(40)]
    run_offline(core, samples)
    np.testing.assert_allclose(core.preview.velocities(39 * period), 0.1, rtol=1e-9)
    assert "preview_missing" not in caplog.text
    # Samples without a preview: after the timeout there is none, and the log says so.
    run_offline(core, [s._replace(road_height_ahead_m=None, road_ahead_s=None) for s in samples[:20]],
                start_s=40 * period)
    assert core.preview.velocities(59 * period) is None and core.state is ControllerState.RUN
    assert "takes 0.020 s of road preview; no RoadPreview came" in caplog.text
    core.reset()
    assert core.preview.taken == 40 and core.preview.velocities(0.0) is None  # forgotten


@pytest.mark.parametrize("rate_hz", [1000.0, 500.0])
def test_the_law_sees_the_rigs_road_ahead_through_the_frames(model: ActuatorModel, plant, rate_hz: float) -> None:
    # Real time: the firmware's frames, a RoadPreview 0.05 s ahead with every other 1 ms
    # sample, into the controller's link and core. At 500 Hz the core steps on the samples
    # between (a phase-locked loop may see only those): each must still see the road
    # ahead, the heights keyed at the times they were given for, read off as the core's
    # contract says (linear between, then differenced per period).
    import can

    from controller.daemon import ControllerLink, receives
    from firmware_sim.physics.roads import RoadSpec, generate_road
    from firmware_sim.sensors import Sensors
    from firmware_sim.simulator import FirmwareSim

    zr = generate_road(RoadSpec("E", 40.0, 1.0, seed=4)).zr_m
    sim = FirmwareSim(zr, log=False, repeat=False, preview_s=0.05, sensors=Sensors(noise=False))
    config = load_config(None, environ={}, flags={"law": "lqr", "rate_hz": rate_hz, "laws.lqr.preview_s": 0.02})
    core = ControlCore(config, model, plant)
    now = [0.0]
    every, checked = round(1000.0 / rate_hz), 0
    with can.Bus(interface="virtual", channel=f"preview-{rate_hz}") as tx, \
            can.Bus(interface="virtual", channel=f"preview-{rate_hz}") as rx:
        sender = Codec()
        link = ControllerLink(rx, Codec(receives=receives(core), clock=lambda: now[0]), clock=lambda: now[0])
        link.start()
        for k in range(300):
            now[0] = k * 1e-3
            for name, signals in sim.sensor_frames(k, with_preview=k % 2 == 0).items():
                tx.send(sender.encode(name, signals, saturate=True))
            link.drain(0.0)
            if k % every == every - 1:
                core.step(link.inputs(now[0]), now[0])
            if k % every == every - 1 and k > 60:  # the heights 0.05 s ahead cover the next 0.02 s
                given = np.arange(0, k + 1, 2)  # the samples that sent one, and their heights
                heights = np.round(zr[np.minimum(given * 10 + 500, len(zr) - 1)] / 1e-5) * 1e-5
                at = np.interp(now[0] + np.arange(core.preview.periods + 1) * core.period_s, given * 1e-3 + 0.05,
                               heights)
                np.testing.assert_allclose(core.preview.velocities(now[0]), np.diff(at) / core.period_s, atol=1e-9)
                checked += 1
            sim.advance(10)
    assert checked > 100 and core.state is ControllerState.RUN


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_lqr_asks_for_the_damping_of_its_force_where_that_dissipates(plant, sign: float) -> None:
    # Mirrored (state and velocity negated) the plant asks for the mirrored force: the
    # same damping, so both signs of the velocity must give the same answers.
    law = lqr_law(plant, c_base=12_000.0, stop_margin=2.0)
    k = law.gain
    along = sign * k / (k @ k)  # K @ (t * along) = sign t: a state that asks for force sign (c_base |v| - t)
    v = sign * 0.2
    assert law.target_damping(est_state(plant, 0.0 * along, v)) == pytest.approx(12_000.0)
    assert law.target_damping(est_state(plant, -1000.0 * along, v)) == pytest.approx(12_000.0 + 1000.0 / 0.2)
    assert law.target_damping(est_state(plant, 2400.0 * along, v)) == C_MIN   # no force at all: c_min
    assert law.target_damping(est_state(plant, 5000.0 * along, v)) == C_MIN   # it would have to push
    assert law.target_damping(est_state(plant, -1e6 * along, v)) == C_MAX    # clipped
    assert law.target_damping(est(0.1, 0.2)) == 12_000.0                    # no state: its base damping


def est_state(plant, x: np.ndarray, v_abs: float) -> Estimate:
    return Estimate(0.0, v_abs, 0.0, 0.0, 0.0, v_abs, state=np.asarray(x, dtype=float))


@pytest.mark.parametrize(("deformation", "rate", "v_abs", "expected"), [
    (0.95, 0.1, -0.2, C_MAX),   # near +Mh, moving out; firm pulls the SBDS node back
    (0.95, 0.1, 0.2, C_MIN),    # ... a firm force would push it in: the least push
    (-0.95, -0.1, 0.2, C_MAX),  # the same at -Mh
    (-0.95, -0.1, -0.2, C_MIN),
    (0.95, -0.5, -0.2, None),   # moving back in: the optimum rules
    (0.5, 0.1, -0.2, None),     # far from the stop
])
def test_lqr_end_stop_rule_pulls_the_sbds_back_before_the_stop(plant, deformation: float, rate: float,
                                                               v_abs: float, expected: float | None) -> None:
    law = lqr_law(plant, c_base=12_000.0, stop_margin=0.9, stop_lookahead_s=0.01)
    # State with that SBDS deformation (share of Mh) and rate: zh - zu and vh - vu.
    x = np.zeros(6)
    x[2] = deformation * plant.Mh
    x[5] = rate
    c = law.target_damping(est_state(plant, x, v_abs))
    off = lqr_law(plant, c_base=12_000.0, stop_margin=10.0).target_damping(est_state(plant, x, v_abs))
    assert c == (off if expected is None else expected)
    # Without the SBDS there is no stop to mind.
    assert lqr_law(plant, sbds=False, stop_margin=0.9).stroke_m == math.inf


@pytest.mark.parametrize("name", ["skyhook", "add", "lqr"])
def test_harvest_weight_pulls_the_damping_toward_the_harvest_damping(name: str, model: ActuatorModel,
                                                                     plant) -> None:
    regen_top = model.damping_range(Mode.REGEN).max_n_s_per_m
    cores = {w: ControlCore(ControllerConfig(law=name, warmup_periods=0,
                                             laws=dataclasses.replace(ControllerConfig().laws, **{
                                                 name: dataclasses.replace(getattr(ControllerConfig().laws, name),
                                                                           harvest_weight=w)})), model, plant)
             for w in (0.0, 0.5, 1.0)}
    assert cores[1.0].law.harvest_n_s_per_m == pytest.approx(regen_top)  # the core fills it in
    e = est(0.1, -0.2, a_s=1.0)
    c = {w: core.law.target_damping(e) for w, core in cores.items()}
    assert c[1.0] == pytest.approx(regen_top)
    assert c[0.5] == pytest.approx(0.5 * (c[0.0] + regen_top))
    lo, hi = cores[0.5].law.bounds()
    assert lo <= cores[0.5].law.target_damping(est(math.nan)) <= hi


def test_make_law_errors_name_allowed_values() -> None:
    with pytest.raises(ConfigError, match="allowed: fixed, skyhook_onoff, skyhook, groundhook, hybrid, add, lqr"):
        laws.make_law("pid")
    with pytest.raises(ConfigError, match=r"laws\.skyhook\.gain: unknown key; allowed: c_max, c_min, c_sky"):
        laws.make_law("skyhook", {"gain": 1.0}, prefix="laws.skyhook")
    with pytest.raises(ConfigError, match="c_min 5000 exceeds c_max 100"):
        laws.make_law("add", {"c_min": 5_000.0, "c_max": 100.0})
    with pytest.raises(ConfigError, match="no actuator range"):
        laws.make_law("add")
    with pytest.raises(ConfigError, match="out of range"):
        laws.make_law("hybrid", {"alpha": 1.5}, c_range=(C_MIN, C_MAX))


ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True)


@settings(max_examples=300, deadline=None)
@given(name=st.sampled_from(laws.LAW_NAMES), v_s=ANY_FLOAT, v_rel=ANY_FLOAT, v_u=ANY_FLOAT, a_s=ANY_FLOAT)
def test_laws_always_finite_and_within_bounds(name: str, v_s: float, v_rel: float, v_u: float, a_s: float) -> None:
    law = laws.make_law(name, c_range=(C_MIN, C_MAX))
    lo, hi = law.bounds()
    e = Estimate(v_s, v_rel, v_u, a_s, 0.0, v_rel)
    c = law.target_damping(e)
    assert math.isfinite(c) and lo <= c <= hi
    if not e.is_finite():
        assert c == hi  # the documented safe value


# --- mode manager --------------------------------------------------------------------------

def status(soc: float = 0.5, mode: Mode = Mode.ENERGY, faults: int = 0) -> ActuatorStatus:
    return ActuatorStatus(mode=mode, soc=soc, fault_bits=faults)


@pytest.fixture
def manager(model: ActuatorModel) -> ModeManager:
    return ModeManager(ModeConfig(allow_regen=True), model)


def test_mode_values_are_the_dbc_value_table() -> None:
    assert [(m.name, int(m)) for m in Mode] == [("PASSIVE", 0), ("ENERGY", 1), ("REGEN", 2), ("OPEN", 3)]


def test_allowed_edges_agree_with_the_firmware() -> None:
    from firmware_sim.actuator import modes as fw  # tests may; the controller never does
    # One contract: both sides use the table in protocols.
    assert ALLOWED_EDGES is fw.ALLOWED_EDGES
    assert (Mode.ENERGY, Mode.OPEN) not in ALLOWED_EDGES and (Mode.OPEN, Mode.PASSIVE) in ALLOWED_EDGES
    assert edge_allowed(Mode.OPEN, Mode.PASSIVE) and not edge_allowed(Mode.OPEN, Mode.ENERGY)
    assert not edge_allowed(Mode.ENERGY, 7)


def test_regen_when_storage_can_take_it_and_target_in_range(manager: ModeManager, model: ActuatorModel) -> None:
    lo, hi = model.damping_range(Mode.REGEN).min_n_s_per_m, model.damping_range(Mode.REGEN).max_n_s_per_m
    target = 0.5 * (lo + hi)
    d = manager.decide(target, fault_active=False, status=status(0.5))
    assert d.mode is Mode.REGEN and 0.0 < d.duty < 1.0
    assert float(model.damping_n_s_per_m(d.duty, Mode.REGEN)) == pytest.approx(target, rel=1e-9)
    for outside in (0.5 * lo, 1.1 * hi):  # beyond the converter's range: ENERGY does it
        assert manager.decide(outside, fault_active=False, status=status(0.5)).mode is Mode.ENERGY


def test_energy_duty_inverts_the_model(manager: ModeManager, model: ActuatorModel) -> None:
    d = manager.decide(20_000.0, fault_active=False, status=None)  # no status: SOC unknown, no REGEN
    assert d.mode is Mode.ENERGY and d.clamped == 0
    assert float(model.damping_n_s_per_m(d.duty, Mode.ENERGY)) == pytest.approx(20_000.0, rel=1e-9)
    top = manager.decide(1e6, fault_active=False, status=None)
    assert (top.duty, top.clamped) == (1.0, 1)


def test_duty_makes_up_for_the_diode_drops_at_the_absorber_velocity(manager: ModeManager,
                                                                     model: ActuatorModel) -> None:
    plain = manager.decide(20_000.0, fault_active=False, status=None)
    d = manager.decide(20_000.0, fault_active=False, status=None, velocity_m_s=-0.08)
    assert d.mode is Mode.ENERGY and d.clamped == 0 and d.duty > plain.duty
    assert float(model.damping_n_s_per_m(d.duty, Mode.ENERGY, -0.08)) == pytest.approx(20_000.0, rel=1e-9)
    assert d.damping_n_s_per_m == pytest.approx(20_000.0, rel=1e-9)
    # A velocity that is no number is no velocity: eq. 31 alone.
    assert manager.decide(20_000.0, fault_active=False, status=None, velocity_m_s=math.nan) == plain


def test_regen_soc_hysteresis(manager: ModeManager, model: ActuatorModel) -> None:
    target = model.damping_range(Mode.REGEN).min_n_s_per_m * 2
    modes = [manager.decide(target, fault_active=False, status=status(soc)).mode
             for soc in (0.5, 0.96, 0.92, 0.89, 0.93, 0.95)]
    assert modes == [Mode.REGEN, Mode.ENERGY, Mode.ENERGY, Mode.REGEN, Mode.REGEN, Mode.ENERGY]


def test_no_regen_on_fault_full_storage_or_config(model: ActuatorModel) -> None:
    target = model.damping_range(Mode.REGEN).min_n_s_per_m * 2
    m = ModeManager(ModeConfig(allow_regen=True), model)
    assert m.decide(target, fault_active=True, status=status(0.1)) .mode is Mode.PASSIVE
    full = status(0.1, faults=ActuatorFaultBits.STORAGE_FULL)
    assert m.decide(target, fault_active=False, status=full).mode is Mode.ENERGY
    off = ModeManager(ModeConfig(allow_regen=False), model)
    assert off.decide(target, fault_active=False, status=status(0.1)).mode is Mode.ENERGY
    assert m.decide(math.nan, fault_active=False, status=status(0.1)).mode is Mode.PASSIVE


def test_disallowed_edge_routes_via_passive(manager: ModeManager) -> None:
    target = 45_000.0  # above the converter's range: ENERGY is wanted
    first = manager.decide(target, fault_active=False, status=status(mode=Mode.OPEN))
    assert (first.mode, first.desired, first.duty) == (Mode.PASSIVE, Mode.ENERGY, 0.0)
    assert manager.decide(target, fault_active=False, status=status(mode=Mode.PASSIVE)).mode is Mode.ENERGY


# --- control core --------------------------------------------------------------------------

def run_valid(core: ControlCore, n: int, start: int = 0, **extra: object) -> list[CommandOut]:
    return [core.step(StepInputs(body_sample(k), **extra), k * core.period_s)  # type: ignore[arg-type]
            for k in range(start, start + n)]


def test_core_warms_up_in_passive_then_runs(model: ActuatorModel) -> None:
    core = make_core(model, warmup_periods=25)
    out = run_offline(core, [body_sample(k) for k in range(200)])
    assert all(o.state is ControllerState.INIT and o.mode is Mode.PASSIVE for o in out[:25])
    assert all(o.state is ControllerState.RUN and o.mode is Mode.ENERGY for o in out[25:])
    assert {o.duty for o in out[25:]} != {out[25].duty}  # the law is acting
    assert out[42].plant_step == 42 and not out[42].faults
    core.reset()
    again = run_offline(core, [body_sample(k) for k in range(200)])
    assert again == out  # deterministic: the lockstep and the offline run may be compared


def test_sensor_missing_faults_in_the_timeout_period_and_recovers(model: ActuatorModel) -> None:
    core = make_core(model, warmup_periods=0, sensor_timeout_periods=5)
    run_valid(core, 10)
    stale = StepInputs(body_sample(9), sensor_new=False)
    out = [core.step(stale, k * core.period_s) for k in range(10, 16)]
    # Periods 10..13 (1..4 without a frame) hold; the 5th without one faults.
    assert [bool(o.faults & ControllerFaultBits.SENSOR_TIMEOUT) for o in out] == [False] * 4 + [True] * 2
    assert out[4].mode is Mode.PASSIVE and out[4].duty == 0.0 and out[4].state is ControllerState.FAULT
    back = run_valid(core, 3, start=16)
    assert back[0].faults == ControllerFaultBits(0) and back[-1].state is ControllerState.RUN


def test_a_stalled_loop_leaves_run_for_the_warm_up_with_its_reason_logged(model: ActuatorModel, caplog) -> None:
    # The loop itself stalled (no tick ran, so no period without a sample was seen): the
    # next sample comes 26 periods after the last one (the 5-period timeout is 10 ms). The gap would be differentiated as
    # a jump, so the estimator restarts and the core warms up in PASSIVE, with no fault.
    core = make_core(model, warmup_periods=25, sensor_timeout_periods=5)
    run_valid(core, 40)
    assert core.state is ControllerState.RUN and not core.departures
    with caplog.at_level("INFO", logger="controller.core"):
        out = run_valid(core, 30, start=65)
    assert all(o.state is ControllerState.PASSIVE and o.mode is Mode.PASSIVE and not o.faults for o in out[:25])
    assert out[25].state is ControllerState.RUN
    assert core.departures == {"estimator_restart": 1}
    line = next(r.getMessage() for r in caplog.records if "RUN -> PASSIVE" in r.getMessage())
    assert "estimator restart after 52.0 ms without a usable sample" in line and "10 ms" in line
    # A fault and the stop are departures too, each under its own name.
    core.step(StepInputs(body_sample(95), overrun=True), 95 * core.period_s)
    run_valid(core, 30, start=96)
    core.stop()
    run_valid(core, 1, start=126)
    assert core.departures == {"estimator_restart": 1, "OVERRUNS": 1, "stop": 1}


def test_no_sensor_from_start_faults_after_timeout(model: ActuatorModel) -> None:
    core = make_core(model)
    out = [core.step(StepInputs(None), k * core.period_s) for k in range(6)]
    assert [o.state for o in out[:5]] == [ControllerState.INIT] * 5
    assert out[5].faults == ControllerFaultBits.SENSOR_TIMEOUT and out[5].mode is Mode.PASSIVE


def test_sensor_invalid_after_valid_is_immediate(model: ActuatorModel) -> None:
    core = make_core(model, warmup_periods=3)
    run_valid(core, 10)
    out = core.step(StepInputs(body_sample(10), sensor_valid=False), 10 * core.period_s)
    assert out.faults == ControllerFaultBits.SENSOR_INVALID and out.mode is Mode.PASSIVE
    # Back to VALID: estimator restarted, PASSIVE (not INIT) while it warms up again.
    back = run_valid(core, 5, start=11)
    assert [o.state for o in back] == [ControllerState.PASSIVE] * 3 + [ControllerState.RUN] * 2


def test_sensor_init_state_is_not_a_fault_before_timeout(model: ActuatorModel) -> None:
    core = make_core(model)
    out = [core.step(StepInputs(body_sample(k), sensor_valid=False), k * core.period_s) for k in range(4)]
    assert all(o.faults == ControllerFaultBits(0) and o.state is ControllerState.INIT for o in out)


@pytest.mark.parametrize("bad", [SensorSample(math.nan, 0.0), SensorSample(0.0, math.inf),
                                 SensorSample(1.0, 0.01, sensor_fault=True)])
def test_bad_sample_is_sensor_invalid(model: ActuatorModel, bad: SensorSample) -> None:
    core = make_core(model, warmup_periods=0)
    run_valid(core, 5)
    out = core.step(StepInputs(bad), 5 * core.period_s)
    assert out.faults == ControllerFaultBits.SENSOR_INVALID and (out.mode, out.duty) == (Mode.PASSIVE, 0.0)


def test_overrun_flag_is_passive_in_the_same_period(model: ActuatorModel) -> None:
    core = make_core(model, warmup_periods=0)
    run_valid(core, 5)
    assert core.step(StepInputs(body_sample(5), overrun=True), 5 * core.period_s).faults == ControllerFaultBits.OVERRUNS
    assert run_valid(core, 1, start=6)[0].state is ControllerState.RUN


def test_bus_error_degrades_within_one_period_and_is_held(model: ActuatorModel) -> None:
    core = make_core(model, warmup_periods=0, bus_error_hold_periods=3)
    run_valid(core, 5)
    out = [core.step(StepInputs(body_sample(5), bus_error=True), 5 * core.period_s)] + run_valid(core, 4, start=6)
    assert [bool(o.faults & ControllerFaultBits.BUS_ERROR) for o in out] == [True, True, True, False, False]
    assert out[0].mode is Mode.PASSIVE and out[-1].state is ControllerState.RUN


def test_actuator_faults(model: ActuatorModel) -> None:
    core = make_core(model, warmup_periods=0)
    run_valid(core, 3)
    hot = status(faults=ActuatorFaultBits.OVER_CURRENT)
    assert core.step(StepInputs(body_sample(3), actuator=hot), 3 * core.period_s).faults == \
        ControllerFaultBits.ACTUATOR_STATUS_INVALID
    stale = StepInputs(body_sample(4), actuator=status(), actuator_age_s=1.0)
    assert core.step(stale, 4 * core.period_s).faults == ControllerFaultBits.ACTUATOR_STATUS_INVALID
    invalid = StepInputs(body_sample(5), actuator=status(), actuator_valid=False)
    assert core.step(invalid, 5 * core.period_s).mode is Mode.PASSIVE
    full = status(faults=ActuatorFaultBits.STORAGE_FULL | ActuatorFaultBits.COMMAND_TIMEOUT_LATCHED)
    assert core.step(StepInputs(body_sample(6), actuator=full), 6 * core.period_s).faults == ControllerFaultBits(0)


def test_extra_faults_and_stop(model: ActuatorModel) -> None:
    core = make_core(model, warmup_periods=0)
    run_valid(core, 3)
    cfg = core.step(StepInputs(body_sample(3), extra_faults=ControllerFaultBits.CONFIG_ERROR), 3 * core.period_s)
    assert cfg.faults == ControllerFaultBits.CONFIG_ERROR and cfg.mode is Mode.PASSIVE
    core.stop()
    out = run_valid(core, 2, start=4)
    assert all(o.state is ControllerState.STOPPING and o.mode is Mode.PASSIVE for o in out)


def test_regen_in_the_loop_with_a_status(model: ActuatorModel) -> None:
    core = make_core(model, warmup_periods=0, law="fixed", modes=ModeConfig(allow_regen=True))
    out = run_valid(core, 5, actuator=status(0.3))
    assert all(o.mode is Mode.REGEN for o in out)  # 12 kN*s/m is inside the converter's range
    # By default it regenerates too; without regeneration allowed it stays in ENERGY.
    default = run_valid(make_core(model, warmup_periods=0, law="fixed"), 5, actuator=status(0.3))
    assert all(o.mode is Mode.REGEN for o in default)
    off = run_valid(make_core(model, warmup_periods=0, law="fixed", modes=ModeConfig(allow_regen=False)), 5,
                    actuator=status(0.3))
    assert all(o.mode is Mode.ENERGY for o in off)
    assert out[-1].target_damping == pytest.approx(12_000.0, rel=1e-9)


SAMPLES = st.one_of(st.none(), st.builds(SensorSample, ANY_FLOAT, ANY_FLOAT, st.one_of(st.none(), ANY_FLOAT),
                                         st.booleans()))
STATUSES = st.one_of(st.none(), st.builds(ActuatorStatus, st.integers(-2, 5), ANY_FLOAT, st.integers(0, 63)))
INPUTS = st.builds(StepInputs, SAMPLES, st.booleans(), ANY_FLOAT, st.booleans(), STATUSES, st.booleans(),
                   ANY_FLOAT, st.booleans(), st.booleans())


@settings(max_examples=200, deadline=None)
@given(steps=st.lists(INPUTS, min_size=1, max_size=40))
def test_core_commands_are_always_safe(model: ActuatorModel, steps: list[StepInputs]) -> None:
    core = make_core(model, warmup_periods=0)
    run_valid(core, 3)
    for k, inputs in enumerate(steps, start=3):
        out = core.step(inputs, k * core.period_s)
        assert 0.0 <= out.duty <= 1.0 and math.isfinite(out.target_damping)
        assert 0.0 <= out.target_damping <= laws.C_LIMIT_N_S_PER_M
        assert out.mode in (Mode.PASSIVE, Mode.ENERGY, Mode.REGEN)
        if out.faults:
            assert (out.mode, out.duty) == (Mode.PASSIVE, 0.0)  # never REGEN with a fault


def absorber_sample(k: int, freq_hz: float = 1.5) -> SensorSample:
    """:func:`body_sample` with its AbsorberFrame: the SBDS takes a third of the travel."""
    base = body_sample(k, freq_hz)
    w = 2 * math.pi * freq_hz
    v_abs = (2.0 / 3.0) * w * (0.02 * math.cos(w * k * DT_S) - 0.01 * math.cos(w * k * DT_S - 1.0))
    return base._replace(motor_speed_rad_s=120.0 * v_abs, rocker_angle_rad=2.5 * (2.0 / 3.0) * base.x_rel)


def lqr_core(model: ActuatorModel, plant, **overrides: object) -> ControlCore:
    return ControlCore(ControllerConfig(law="lqr", **overrides), model, plant)  # type: ignore[arg-type]


def test_core_with_the_lqr_law_observes_and_acts(model: ActuatorModel, plant) -> None:
    core = lqr_core(model, plant, warmup_periods=5)
    out = run_offline(core, [absorber_sample(k) for k in range(300)])
    assert core.observer is not None and core._estimate is not None and core._estimate.state is not None
    lo, hi = core.law.bounds()
    assert all(o.state is ControllerState.RUN and o.mode is Mode.ENERGY for o in out[6:])
    assert all(lo * (1 - 1e-9) <= o.target_damping <= hi * (1 + 1e-9) for o in out)
    # The law is acting: its target follows the state (on this synthetic motion the tuned
    # weights mostly ask for the ends of the range, so the duty alone says less).
    assert len({round(o.target_damping) for o in out[6:]}) >= 10 and len({o.duty for o in out[6:]}) >= 2
    # A sample without its AbsorberFrame: no state, the design's base damping.
    cmd = core.step(StepInputs(body_sample(300)), 300 * core.period_s)
    assert core._estimate.state is None and cmd.target_damping == pytest.approx(core.law.c_base, rel=1e-6)
    core.reset()
    assert np.all(core.observer.state == 0.0)
    assert run_offline(core, [absorber_sample(k) for k in range(300)]) == out  # deterministic


def test_core_with_the_mpc_law_plans_and_forgets_the_plan_when_it_stops_asking(model: ActuatorModel,
                                                                              plant) -> None:
    # (No RoadPreview comes: the law itself acts, with a flat road ahead.)
    core = ControlCore(ControllerConfig(law="mpc", preview_fallback="", warmup_periods=5), model, plant)
    out = run_offline(core, [absorber_sample(k) for k in range(150)])
    lo, hi = core.law.bounds()
    work = core.law.work
    assert all(o.state is ControllerState.RUN for o in out[6:])
    assert all(lo * (1 - 1e-9) <= o.target_damping <= hi * (1 + 1e-9) for o in out)
    assert len({round(o.target_damping) for o in out[6:]}) >= 10
    assert not np.array_equal(work.share, work.start)
    core.reset()  # the warm start goes with the observer: the same run again
    assert np.array_equal(work.share, work.start)
    assert run_offline(core, [absorber_sample(k) for k in range(150)]) == out
    # A period the law is not asked (a sensor fault: PASSIVE) clears its plan too.
    cmd = core.step(StepInputs(absorber_sample(150)._replace(sensor_fault=True)), 150 * core.period_s)
    assert cmd.state is not ControllerState.RUN and np.array_equal(work.share, work.start)
    # So does an estimator restart (a gap past the sensor timeout), also where the law is
    # asked at once after it (no warm-up).
    core = ControlCore(ControllerConfig(law="mpc", preview_fallback="", warmup_periods=0), model, plant)
    run_offline(core, [absorber_sample(k) for k in range(20)])
    cleared = []
    reset = core.law.reset
    object.__setattr__(core.law, "reset", lambda: (cleared.append(True), reset()))
    cmd = core.step(StepInputs(absorber_sample(120)), 120 * core.period_s)  # 100 periods of silence
    assert cmd.state is ControllerState.RUN and cleared


def test_without_its_road_preview_the_preview_law_hands_over_to_the_fallback(model: ActuatorModel, plant,
                                                                             caplog) -> None:
    # The shipped config: mpc with 0.1 s of preview, lqr acting while no preview covers that.
    caplog.set_level(logging.INFO, logger="controller.core")

    def core(**flags: object) -> ControlCore:
        return ControlCore.from_config(load_config(None, environ={}, flags={"warmup_periods": 5, **flags}))

    shipped = core()
    assert shipped.config.law == "mpc" and isinstance(shipped.fallback, laws.ClippedLqr)
    assert shipped.fallback.preview_periods == 0 and shipped.law.preview_periods == 50
    plain = [absorber_sample(k) for k in range(100)]
    out = run_offline(shipped, plain)
    assert all(o.state is ControllerState.RUN for o in out[6:])
    assert shipped.acting is shipped.fallback and "law lqr acts until a preview covers it" in caplog.text
    # The fallback is the lqr law as shipped, to the bit (one observer, around lqr's base
    # damping); not the mpc law's damping with a flat road ahead, which acts with no fallback.
    assert out == run_offline(core(law="lqr"), plain)
    flat = run_offline(core(preview_fallback=""), plain)
    assert [o.target_damping for o in out[6:]] != [o.target_damping for o in flat[6:]]
    # The road ahead comes (a flat one): the fallback acts until the heights reach back to
    # now, 0.1 s (50 periods) after the first; then mpc, from a fresh plan.
    cleared = []
    reset = shipped.law.reset
    object.__setattr__(shipped.law, "reset", lambda: (cleared.append(True), reset()))
    period = shipped.period_s
    acting = []
    for k in range(100, 180):
        shipped.step(StepInputs(absorber_sample(k)._replace(road_height_ahead_m=0.0, road_ahead_s=0.1)), k * period)
        acting.append(shipped.acting is shipped.law)
    assert acting.index(True) in (49, 50, 51) and all(acting[acting.index(True):])
    assert cleared == [True] and "the road preview covers the next 0.100 s: law mpc acts" in caplog.text
    ran = sum(o.state is ControllerState.RUN for o in out)  # the periods the law was asked, first part
    assert shipped.acted == {"lqr (fallback)": ran + acting.index(True), "mpc": 80 - acting.index(True)}
    # A rig's start (a preview from the first sample): the fallback acts for the first 0.1 s,
    # and that is no warning.
    caplog.clear()
    fresh = core()
    run_offline(fresh, [absorber_sample(k)._replace(road_height_ahead_m=0.0, road_ahead_s=0.1) for k in range(80)])
    assert fresh.acted["lqr (fallback)"] > 0 and fresh.acting is fresh.law
    assert "it does not cover that yet" in caplog.text and all(r.levelno < logging.WARNING for r in caplog.records)
    # A law that takes no preview has no fallback; nor has a preview law with preview_fallback = "".
    assert core(law="lqr").fallback is None and core(preview_fallback="").fallback is None
    # The fallback takes no preview of its own, even where its table gives one.
    fallback = core(law="lqr", preview_fallback="lqr", **{"laws.lqr.preview_s": 0.3}).fallback
    assert fallback is not None and fallback.preview_periods == 0


def test_a_model_based_law_without_a_plant_model_is_a_config_error(model: ActuatorModel) -> None:
    with pytest.raises(ConfigError, match="plant_model: law 'lqr' needs the controller's plant model"):
        ControlCore(ControllerConfig(law="lqr"), model)
    assert ControlCore.from_config(ControllerConfig(law="lqr")).observer is not None
    assert ControlCore.from_config(ControllerConfig(law="skyhook")).observer is None


ABSORBER_SAMPLES = st.one_of(st.none(), st.builds(SensorSample, ANY_FLOAT, ANY_FLOAT, st.one_of(st.none(), ANY_FLOAT),
                                                  st.booleans(), st.none(), st.one_of(st.none(), ANY_FLOAT)))


@settings(max_examples=100, deadline=None)
@given(steps=st.lists(st.builds(StepInputs, ABSORBER_SAMPLES, st.booleans(), ANY_FLOAT, st.booleans(), STATUSES),
                      min_size=1, max_size=40))
def test_lqr_core_commands_are_always_safe(model: ActuatorModel, plant, steps: list[StepInputs]) -> None:
    core = lqr_core(model, plant, warmup_periods=0)
    run_offline(core, [absorber_sample(k) for k in range(3)])
    for k, inputs in enumerate(steps, start=3):
        out = core.step(inputs, k * core.period_s)
        assert 0.0 <= out.duty <= 1.0 and math.isfinite(out.target_damping)
        assert 0.0 <= out.target_damping <= laws.C_LIMIT_N_S_PER_M
        if out.faults:
            assert (out.mode, out.duty) == (Mode.PASSIVE, 0.0)


def test_heartbeat_encodes_through_the_dbc(model: ActuatorModel) -> None:
    core = make_core(model, warmup_periods=0)
    run_valid(core, 3)
    stats = PeriodStats(window=10)
    for v in (10e-6, 20e-6, 0.5):  # 0.5 s saturates the 16-bit microsecond signal
        stats.record(v, overrun=True)
    hb = core.heartbeat(stats.snapshot())
    assert (hb.state, hb.period_error_p99_us, hb.period_error_max_us, hb.overruns, hb.fault_bits) == \
        (ControllerState.RUN, 65535, 65535, 3, 0)
    assert core.heartbeat().period_error_max_us == 0  # lockstep: no loop statistics
    Codec().encode("ControllerHeartbeat", hb.signals())  # names and ranges are the DBC's


# --- config --------------------------------------------------------------------------------

def test_default_toml_equals_dataclass_defaults() -> None:
    assert load_config(default_config_path(), environ={}) == ControllerConfig()


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "ctl.toml"
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.parametrize(("text", "key", "line", "fragment"), [
    ("rate_hz = 500.0\nrate_hzz = 1\n", "rate_hzz", 2, "unknown key"),
    ('rate_hz = "fast"\n', "rate_hz", 1, "expected a number"),
    ("rate_hz = 5000.0\n", "rate_hz", 1, "allowed: [50.0, 1000.0] Hz"),
    ('law = "pid"\n', "law", 1, "allowed: fixed, skyhook_onoff"),
    ('clock = "wall"\n', "clock", 1, "allowed: realtime, lockstep"),
    ("[laws.skyhook]\nc_min = 5.0\n[laws.add]\nc_min = 9000.0\nc_max = 10.0\n", "laws.add.c_min", 4, "exceeds"),
    ("[laws.hybrid]\nalpha = 1.0\nbeta = 2\n", "laws.hybrid.beta", 3, "unknown key"),
    ("[laws.pid]\nkp = 1.0\n", "laws.pid", 1, "unknown law table"),
    ("[modes]\nregen_soc_high = 0.5\nregen_soc_low = 0.6\n", "modes.regen_soc_low", 3, "hysteresis"),
    ("rate_hz = 100.0\n[estimator]\nrelative_velocity_bandwidth_hz = 80.0\n",
     "estimator.relative_velocity_bandwidth_hz", 3, "Nyquist"),
    ("sensor_timeout_periods = 2.5\n", "sensor_timeout_periods", 1, "expected an integer"),
])
def test_bad_config_file_is_one_line_naming_file_and_key(tmp_path: Path, text: str, key: str, line: int,
                                                         fragment: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_config(path, environ={})
    msg = str(info.value)
    assert "\n" not in msg and f"{path}:{line}: {key}: " in msg and fragment in msg, msg


def test_missing_config_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="file not found"):
        load_config(tmp_path / "nope.toml", environ={})


def test_precedence_flags_over_env_over_file(tmp_path: Path) -> None:
    path = write(tmp_path, 'rate_hz = 1000.0\nlaw = "add"\n[modes]\nallow_regen = true\n')
    env = {"SBDS_CONTROLLER_RATE_HZ": "800", "SBDS_CONTROLLER_MODES__ALLOW_REGEN": "false"}
    cfg = load_config(path, environ=env, flags={"rate_hz": 600.0, "law": None})
    assert (cfg.rate_hz, cfg.law, cfg.modes.allow_regen) == (600.0, "add", False)
    assert load_config(path, environ=env).rate_hz == 800.0
    assert load_config(path, environ={}).rate_hz == 1000.0
    assert load_config(None, environ={"SBDS_CONTROLLER_CONFIG": str(path)}).law == "add"


def test_env_and_flag_errors_name_their_source() -> None:
    with pytest.raises(ConfigError, match="SBDS_CONTROLLER_RATE: unknown variable.*allowed: rate_hz"):
        load_config(None, environ={"SBDS_CONTROLLER_RATE": "1"})
    with pytest.raises(ConfigError, match="SBDS_CONTROLLER_OVERRUN_LIMIT: 'five'"):
        load_config(None, environ={"SBDS_CONTROLLER_OVERRUN_LIMIT": "five"})
    with pytest.raises(ConfigError, match=r"^environment: rate_hz: 10000.0 Hz is out of range"):
        load_config(None, environ={"SBDS_CONTROLLER_RATE_HZ": "10000"})
    with pytest.raises(ConfigError, match=r"^command line: laws\.skyhook\.c_sky: "):
        load_config(None, environ={}, flags={"laws.skyhook.c_sky": -1.0})
    with pytest.raises(ConfigError, match="command line: modes.speed: unknown key"):
        load_config(None, environ={}, flags={"modes.speed": 1})
    # A law's bound plan (fields not set by the config) is neither settable nor offered.
    with pytest.raises(ConfigError, match=r"laws\.mpc\.work: unknown key.*allowed: [^;]*iterations$"):
        load_config(None, environ={}, flags={"laws.mpc.work": 1})
    # The empty choice (no fallback) is named as one.
    with pytest.raises(ConfigError, match=r"^environment: preview_fallback: 'x' is not allowed; allowed: \"\", fixed, "):
        load_config(None, environ={"SBDS_CONTROLLER_PREVIEW_FALLBACK": "x"})


def test_relative_actuator_model_is_next_to_the_config(tmp_path: Path) -> None:
    cfg = load_config(write(tmp_path, 'actuator_model = "act.toml"\n'), environ={})
    assert cfg.actuator_model_path() == tmp_path / "act.toml"
    assert ControllerConfig().actuator_model_path().name == "actuator_model.toml"


def test_law_bounds_outside_actuator_range_rejected(model: ActuatorModel) -> None:
    cfg = load_config(None, environ={}, flags={"law": "skyhook", "laws.skyhook.c_min": 90_000.0})
    with pytest.raises(ConfigError, match=r"laws\.skyhook\.c_min: .*actuator range"):
        ControlCore(cfg, model)
