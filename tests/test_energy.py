"""Energy balance of the absorber over a 20 s random-road run on the plant, in every mode.

Mechanical energy into the absorber (its force times its relative velocity, inerter
included) = heat (friction, Rm, diodes, Rh or Rb, converter) + energy stored + change of
the rotor's kinetic energy (the plant's inerter mr), within 0.5 %.
"""

from __future__ import annotations

import numpy as np
import pytest

from firmware_sim.physics.roads import RoadSpec, generate_road
from firmware_sim.simulator import FirmwareSim
from protocols.value_tables import Mode

ROAD = generate_road(RoadSpec(road_class="E", speed_kmh=40.0, duration_s=20.0, seed=3)).zr_m


@pytest.mark.slow
@pytest.mark.parametrize("mode,duty,soc", [(Mode.ENERGY, 0.4, 0.5), (Mode.PASSIVE, 0.0, 0.5),
                                           (Mode.REGEN, 0.5, 0.0), (Mode.OPEN, 0.0, 0.5)])
def test_energy_balance_over_a_random_road(mode, duty, soc):
    sim = FirmwareSim(ROAD, repeat=False, soc0=soc)
    sim.actuator.command(Mode.PASSIVE, 0.0)
    sim.actuator.command(mode, duty)  # a load box: the mode held for the whole road
    assert sim.actuator.mode is mode
    mr = sim.params.mr
    v0 = sim.absorber_velocity()
    sim.advance(len(ROAD) - 1)
    log = sim.log.arrays()
    led = sim.actuator.ledger
    # Electromagnetic + friction work, with the force held over each step and the velocity
    # the actuator saw at the step's start, as the co-simulation applies it.
    em_in = float(np.sum((log["absorber_force"] - log["inertial_force"]) * log["v_rel"]) * sim.dt_s)
    d_ke = 0.5 * mr * (sim.absorber_velocity() ** 2 - v0**2)
    # The inerter's work, by the trapezoid rule on samples at the same instants (the logged
    # inertial force is at the end of each step, the logged velocity at its start) ...
    f_inertial = np.concatenate([[mr * 0.0], log["inertial_force"][:-1]])
    v_same_instant = log["v_rel"]
    power = f_inertial[1:] * v_same_instant[1:]
    trapezoid = 0.5 * (power[:-1] + power[1:]) * sim.dt_s
    # ... except across the intervals in which an end stop engages or lets go: the
    # inertial force jumps inside them, which samples cannot resolve (in OPEN, barely
    # damped and chaotic, those ~700 intervals alone made the sum wander by +-2 % with
    # the road shifted by 1e-15 m); there the inerter's work is its kinetic energy change.
    engaged = np.abs(np.concatenate([[0.0], log["sbds_deformation"][:-1]]))[1:] > sim.plant.stroke_m
    kinked = engaged[:-1] != engaged[1:]
    v = v_same_instant[1:]
    trapezoid[kinked] = 0.5 * mr * (v[1:] ** 2 - v[:-1] ** 2)[kinked]
    inertial_in = float(np.sum(trapezoid))
    mech_in = em_in + inertial_in
    out = led.heat_j + led.stored_j + d_ke
    print(f"{mode.name}: mechanical in {mech_in:.1f} J, heat {led.heat_j:.1f} J, stored {led.stored_j:.1f} J, "
          f"rotor KE change {d_ke:.2f} J, error {100 * (mech_in - out) / mech_in:+.4f} %")
    assert em_in == pytest.approx(led.mechanical_in_j, rel=1e-9)
    assert mech_in == pytest.approx(out, rel=5e-3)
    if mode is Mode.REGEN:
        assert led.stored_j > 0 and sim.actuator.soc > soc
    else:
        assert led.stored_j == 0.0


@pytest.mark.slow
def test_energy_balance_across_mode_switches_in_the_closed_loop():
    # The controller swaps ENERGY and REGEN many times a second (an on-off law between a
    # damping in the REGEN range and one above it); the ledger still balances the
    # mechanical work into the absorber within 0.5 %, and the storage's share is counted.
    from bench.reference_loop import run_reference_loop
    from controller.damping import load_actuator_model

    regen_lo = load_actuator_model().damping_range(Mode.REGEN).min_n_s_per_m
    road = generate_road(RoadSpec(road_class="E", speed_kmh=40.0, duration_s=4.0, seed=3)).zr_m
    run = run_reference_loop(road, law="skyhook_onoff", flags={
        "laws.skyhook_onoff.c_min": 2 * regen_lo, "laws.skyhook_onoff.c_max": 40_000.0, "modes.allow_regen": True})
    log, led = run.log, run.ledger
    mode = log["mode"].astype(int)
    assert np.count_nonzero(np.diff(mode[mode != Mode.PASSIVE]) != 0) > 50  # many switches
    dt = float(log["t_s"][1] - log["t_s"][0])
    from firmware_sim.physics.parameters import load_parameters

    mr = load_parameters().mr
    em_in = float(np.sum((log["absorber_force"] - log["inertial_force"]) * log["v_rel"]) * dt)
    f_inertial = np.concatenate([[0.0], log["inertial_force"][:-1]])
    inertial_in = float(np.trapezoid(f_inertial[1:] * log["v_rel"][1:], dx=dt))
    d_ke = 0.5 * mr * (log["v_rel"][-1] ** 2 - 0.0)
    out = led.heat_j + led.stored_j + d_ke
    print(f"switching: mechanical in {em_in + inertial_in:.1f} J, heat {led.heat_j:.1f} J, stored {led.stored_j:.1f} J, "
          f"error {100 * (em_in + inertial_in - out) / (em_in + inertial_in):+.4f} %")
    assert em_in == pytest.approx(led.mechanical_in_j, rel=1e-6)
    assert em_in + inertial_in == pytest.approx(out, rel=5e-3)
    assert led.stored_j > 0 and led.rh_j > 0
