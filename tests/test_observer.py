"""The state observer (controller/observer.py): its own model, then the firmware's plant."""

from __future__ import annotations

import numpy as np
import pytest

from controller.config import EstimatorConfig
from controller.observer import MeasurementNoise, StateObserver
from controller.plant_model import load_plant_model

PLANT = load_plant_model()
DEFAULTS = EstimatorConfig()
NOISE = MeasurementNoise(DEFAULTS.travel_noise_m, DEFAULTS.stroke_noise_m, DEFAULTS.absorber_velocity_noise_m_s,
                         DEFAULTS.sprung_acc_noise_m_s2)
PERIOD_S = 0.002
C_BASE = 15_000.0


def make_observer(*, contact: bool = True, force_noise_n: float = DEFAULTS.model_force_noise_n,
                  sbds: bool = True) -> StateObserver:
    regimes = (0, 1, -1) if contact and sbds else (0,)
    plants = {r: PLANT.linear(sbds=sbds, c_base_n_s_per_m=C_BASE, regime=r) for r in regimes}
    return StateObserver(plants, PERIOD_S, NOISE, stroke_m=PLANT.Mh,
                         road_velocity_psd_m2_per_s=DEFAULTS.road_velocity_psd_m2_per_s,
                         model_force_noise_n=force_noise_n)


def test_on_its_own_model_the_error_stays_within_a_small_share_of_each_state() -> None:
    # The linear model driven by a white road velocity at the observer's own PSD, sampled
    # with the stated noise: every state is followed; the wheel's tyre deflection, seen
    # only through the travel's dynamics, least well.
    lin = PLANT.linear(c_base_n_s_per_m=C_BASE)
    ad, _, _, qd = lin.discretise(PERIOD_S)
    w, v = np.linalg.eigh(0.5 * DEFAULTS.road_velocity_psd_m2_per_s * qd)
    root = v @ np.diag(np.sqrt(np.clip(w, 0.0, None)))
    rng = np.random.default_rng(3)
    obs = make_observer(contact=False, force_noise_n=0.0)
    rows = {n: lin.row(n).state for n in ("deflection", "absorber_stroke", "absorber_velocity", "sprung_acc")}
    x = np.zeros(6)
    err, true = [], []
    for k in range(6000):
        y = {n: r @ x for n, r in rows.items()}
        est = obs.update(y["deflection"] + NOISE.travel_m * rng.standard_normal(),
                         y["sprung_acc"] + NOISE.sprung_acc_m_s2 * rng.standard_normal(), 0.0, 0.0,
                         stroke_m=y["absorber_stroke"] + NOISE.stroke_m * rng.standard_normal(),
                         absorber_velocity_m_s=y["absorber_velocity"]
                         + NOISE.absorber_velocity_m_s * rng.standard_normal())
        if k >= 1000:
            err.append(est - x)
            true.append(x.copy())
        x = ad @ x + root @ rng.standard_normal(6)
    share = np.sqrt(np.mean(np.square(err), axis=0)) / np.sqrt(np.mean(np.square(true), axis=0))
    assert np.all(share[[0, 2, 3, 4, 5]] < 0.03), share
    assert share[1] < 0.2, share


def _firmware_run(observer: StateObserver, *, absorber_frame: bool, configuration: str = "sbds",
                  seconds: float = 4.0) -> np.ndarray:
    """The firmware's plant and circuit on road E 40 at a fixed duty (damping C_BASE),
    sampled by its noisy sensors at the observer's period; the observer fed as the core
    feeds it. Returns the estimate's relative RMS error per state after 1 s."""
    from controller.damping import load_actuator_model
    from firmware_sim.physics.roads import RoadSpec, generate_road
    from firmware_sim.sensors import Sensors
    from firmware_sim.simulator import FirmwareSim
    from protocols.value_tables import Mode

    model = load_actuator_model()
    road = generate_road(RoadSpec("E", 40.0, seconds, seed=5)).zr_m
    sim = FirmwareSim(road, repeat=False, log=False, sensors=Sensors(rate_hz=1000.0, seed=5),
                      configuration=configuration)
    duty = model.duty_for_damping(C_BASE).duty
    sim.actuator.command(Mode.ENERGY, duty)
    steps = round(PERIOD_S / sim.dt_s)
    nodes = sim.plant.net.nodes
    s, u = nodes.index("s"), nodes.index("u")
    h = nodes.index("h") if "h" in nodes else None
    n = len(nodes)

    def force(v: float) -> float:  # on top of the observer's base damping, as the core computes it
        return (model.damping_n_s_per_m(duty, Mode.ENERGY, v) - C_BASE) * v

    v_prev = 0.0
    err, true = [], []
    while not sim.finished and sim.step_index + steps < len(road) - 1:
        r = sim.read_sensors()
        v = r.motor_speed_rad_s / model.motion_ratio
        extra = ({"stroke_m": r.rocker_angle_rad / model.k_theta, "absorber_velocity_m_s": v}
                 if absorber_frame else {})
        est = observer.update(r.travel_m, r.sprung_acc_mps2, force(v), 0.5 * (force(v_prev) + force(v)), **extra)
        v_prev = v
        x = sim.plant.x
        if h is None:
            state = np.array([x[s] - x[u], x[u] - sim.plant.zr, x[n + s], x[n + u]])
        else:
            state = np.array([x[s] - x[u], x[u] - sim.plant.zr, x[h] - x[u], x[n + s], x[n + u], x[n + h]])
        if sim.time_s >= 1.0:
            err.append(est - state)
            true.append(state)
        sim.advance(steps)
    return np.sqrt(np.mean(np.square(err), axis=0)) / np.sqrt(np.mean(np.square(true), axis=0))


@pytest.mark.slow
def test_on_the_firmware_plant_it_follows_through_the_end_stops() -> None:
    # Road E 40 drives the SBDS into its stops many times a second; with the contact
    # regimes the observer keeps the travel, the SBDS deformation and every velocity
    # within a few percent of their RMS; without them the wheel's velocity is lost.
    with_contact = _firmware_run(make_observer(), absorber_frame=True)
    assert np.all(with_contact[[0, 2]] < 0.02), with_contact
    assert np.all(with_contact[[3, 4, 5]] < 0.08), with_contact
    free_only = _firmware_run(make_observer(contact=False), absorber_frame=True)
    assert free_only[4] > 2 * with_contact[4], (free_only, with_contact)


@pytest.mark.slow
def test_without_the_sbds_travel_and_acceleration_are_enough() -> None:
    # Without the SBDS there is no contact to tell, and the absorber's velocity is the
    # travel rate: the SensorFrame alone gives the state (with the SBDS the core hands a
    # model-based law no state for a sample without its AbsorberFrame: the contact regime
    # cannot be told from travel and acceleration alone).
    share = _firmware_run(make_observer(sbds=False), absorber_frame=False, configuration="original")
    assert share[0] < 0.02 and np.all(share[2:] < 0.08), share


def test_reset_returns_to_rest_and_bad_settings_are_rejected() -> None:
    obs = make_observer()
    obs.update(0.01, 1.0, 0.0, 0.0, stroke_m=0.005, absorber_velocity_m_s=0.1)
    assert np.any(obs.state != 0.0)
    obs.reset()
    assert np.all(obs.state == 0.0) and obs.regime == 0
    # Past the stroke the measured deformation selects a contact regime.
    obs.update(0.06, 0.0, 0.0, 0.0, stroke_m=0.06 - 1.2 * PLANT.Mh, absorber_velocity_m_s=0.0)
    assert obs.regime == 1
    plants = {0: PLANT.linear()}
    with pytest.raises(ValueError, match="period_s"):
        StateObserver(plants, 0.0, NOISE, stroke_m=PLANT.Mh, road_velocity_psd_m2_per_s=0.01,
                      model_force_noise_n=0.0)
    with pytest.raises(ValueError, match="model_force_noise_n"):
        StateObserver(plants, PERIOD_S, NOISE, stroke_m=PLANT.Mh, road_velocity_psd_m2_per_s=0.01,
                      model_force_noise_n=-1.0)
    with pytest.raises(ValueError, match="free regime"):
        StateObserver({1: PLANT.linear(regime=1)}, PERIOD_S, NOISE, stroke_m=PLANT.Mh,
                      road_velocity_psd_m2_per_s=0.01, model_force_noise_n=0.0)
