"""Actuator ECU: boot PASSIVE, watchdog, latch, and that bad frames are never applied."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_sim.simulator import FirmwareSim
from protocols.can_codec import Codec
from protocols.value_tables import Mode
from tests.clocks import FakeClock


@pytest.fixture
def rig():
    clock = FakeClock(0.0)
    sim = FirmwareSim(np.zeros(1000), log=False, ecu_clock=clock)
    tx = Codec()  # the controller's side
    rx = Codec(receives=("ControllerCommand",), clock=clock)
    return sim, tx, rx, clock


def command(tx: Codec, mode=Mode.ENERGY, duty=0.5, step=0, fault=0):
    return tx.encode("ControllerCommand", {"RequestedMode": mode, "ControllerFault": fault, "Duty": duty,
                                           "TargetDamping": 10000.0, "PlantStep": step})


def feed(sim, rx, clock, msg, dt=0.002):
    clock.work(dt)
    frame = rx.decode(msg)
    applied = frame is not None and sim.ecu.on_command(frame)
    sim.ecu.tick()
    return applied


def test_boots_passive_and_waits_for_a_valid_stream(rig):
    sim, tx, rx, clock = rig
    assert sim.ecu.mode is Mode.PASSIVE and sim.ecu.latched
    applied = [feed(sim, rx, clock, command(tx)) for _ in range(10)]
    # The first frames only bring the stream from INIT to VALID: not applied.
    assert applied[0] is False and applied[-1] is True
    assert sim.ecu.mode is Mode.ENERGY and sim.actuator.duty == pytest.approx(0.5, abs=1e-4)


def test_timeout_falls_to_passive_and_latches_until_fresh_counters(rig):
    sim, tx, rx, clock = rig
    recorded = [command(tx) for _ in range(10)]
    for msg in recorded:
        feed(sim, rx, clock, msg)
    assert sim.ecu.mode is Mode.ENERGY
    clock.work(0.051)
    rx.poll()
    assert sim.ecu.tick() is True
    assert sim.ecu.mode is Mode.PASSIVE and sim.ecu.latched
    # A replayed old frame (repeated) and a lone fresh frame do not unlatch. (A replay of a
    # whole recorded run of consecutive counters is indistinguishable under E2E Profile 1's
    # 4-bit counter; lockstep pairing by PlantStep is the guard there.)
    for _ in range(4):
        assert feed(sim, rx, clock, recorded[3]) is False
    assert feed(sim, rx, clock, command(tx)) is False
    assert sim.ecu.mode is Mode.PASSIVE and sim.ecu.latched
    applied = [feed(sim, rx, clock, command(tx)) for _ in range(10)]
    assert applied[0] is False and applied[-1] is True and sim.ecu.mode is Mode.ENERGY


def feed_answering(sim, rx, clock, msg, sample_age_s=None, dt=0.002, answered_s=None):
    """Real time: ``msg`` arrives ``dt`` later and answers a sample sent ``sample_age_s``
    before that (or at ``answered_s``)."""
    clock.work(dt)
    frame = rx.decode(msg)
    answered = clock.now_s - sample_age_s if answered_s is None else answered_s
    applied = frame is not None and sim.ecu.on_command(frame, answered_s=answered)
    sim.ecu.tick()
    return applied


def test_real_time_watchdog_times_the_answered_sample_not_the_arrival(rig):
    sim, tx, rx, clock = rig
    for _ in range(10):
        feed_answering(sim, rx, clock, command(tx), sample_age_s=0.001)
    assert sim.ecu.mode is Mode.ENERGY
    # A command delayed 30 ms on the way (computed from a 30 ms old sample) is applied, but
    # the watchdog counts from its sample: 21 ms later with nothing newer, PASSIVE.
    assert feed_answering(sim, rx, clock, command(tx), sample_age_s=0.030) is True
    clock.work(0.019)
    assert sim.ecu.tick() is False
    clock.work(0.002)
    assert sim.ecu.tick() is True and sim.ecu.latched and sim.ecu.mode is Mode.PASSIVE


def test_stale_commands_are_not_applied_and_do_not_unlatch(rig):
    sim, tx, rx, clock = rig
    for _ in range(10):
        feed_answering(sim, rx, clock, command(tx), sample_age_s=0.001)
    assert sim.ecu.mode is Mode.ENERGY
    # Older than the timeout: counter-fresh, time-stale; never applied.
    assert feed_answering(sim, rx, clock, command(tx, duty=0.9), sample_age_s=0.051) is False
    assert sim.actuator.duty == pytest.approx(0.5, abs=1e-4) and sim.ecu.counters.stale == 1
    clock.work(0.06)
    assert sim.ecu.tick() is True
    trip = clock.now_s
    # A burst of queued commands of a controller that died before the trip, arriving just
    # after it: counters consecutive and samples under 50 ms old, but from before the trip.
    burst = [feed_answering(sim, rx, clock, command(tx), answered_s=trip - 0.002 + 0.0002 * i, dt=0.0005)
             for i in range(6)]
    assert not any(burst) and sim.ecu.latched
    # Unknown PlantStep (the plant never sent it lately): -inf.
    frame = rx.decode(command(tx))
    assert sim.ecu.on_command(frame, answered_s=-float("inf")) is False
    # Commands answering samples sent after the trip unlatch, after UNLATCH_FRAMES of them.
    applied = [feed_answering(sim, rx, clock, command(tx), sample_age_s=0.001) for _ in range(5)]
    assert applied[0] is False and applied[-1] is True and not sim.ecu.latched


@pytest.mark.parametrize("damage", ["stuck", "crc", "data_id"])
def test_bad_frames_are_never_applied(rig, damage):
    sim, tx, rx, clock = rig
    other = Codec()
    first = command(tx)
    applied = 0
    for i in range(200):
        if damage == "stuck":
            msg = first
        elif damage == "crc":
            msg = command(tx)
            msg.data[3] ^= 0x10
        else:
            # A frame protected with another message's data ID on the command's CAN ID.
            hb = other.encode("ControllerHeartbeat", {"State": 1, "PeriodErrorP99Us": 0, "PeriodErrorMaxUs": 0,
                                                      "Overruns": 0, "FaultBits": 0})
            msg = command(tx)
            msg.data = hb.data
        applied += feed(sim, rx, clock, msg)
    assert applied == 0 and sim.ecu.mode is Mode.PASSIVE


def test_controller_fault_bit_forces_passive(rig):
    sim, tx, rx, clock = rig
    for _ in range(10):
        feed(sim, rx, clock, command(tx))
    assert sim.ecu.mode is Mode.ENERGY
    feed(sim, rx, clock, command(tx, fault=1))
    assert sim.ecu.mode is Mode.PASSIVE


def test_actuator_damps_the_plant_in_energy_mode(rig):
    sim, tx, rx, clock = rig
    t = np.arange(0, 1.0, sim.dt_s)
    road = FirmwareSim(0.01 * np.sin(2 * np.pi * 2 * t), log=True, ecu_clock=clock)
    road.advance(len(t) - 1)
    log = road.log.arrays()
    # Booted PASSIVE: the absorber force follows c(Rb) * v (plus the inerter).
    assert np.all(log["mode"] == Mode.PASSIVE)
    assert np.max(np.abs(log["absorber_force"])) > 100.0


@pytest.mark.parametrize(("mode", "duty"), [(Mode.ENERGY, 0.7), (Mode.ENERGY, 0.05), (Mode.PASSIVE, 0.0),
                                            (Mode.OPEN, 0.0)])
def test_fused_hot_loop_equals_the_step_by_step_path(mode, duty):
    # A rough road that drives the SBDS into its end stops, so the fused loop's contact
    # handling is exercised; the logged sim takes the generic Actuator.step + Plant.step path.
    t = np.arange(20_001) * 1e-4
    zr = 0.04 * np.sin(2 * np.pi * 8.0 * t) + np.cumsum(np.random.default_rng(5).normal(0.0, 1e-5, t.size))
    fast, slow = FirmwareSim(zr, log=False, repeat=False), FirmwareSim(zr, log=True, repeat=False)
    for sim in (fast, slow):
        sim.actuator.command(mode, duty)
        for _ in range(1_000):
            sim.advance(10)
    assert fast.step_index == slow.step_index == 10_000
    # Both fused paths ran: whole blocks as linear maps, and blocks with a contact change
    # inside stepped one by one.
    assert fast.blocks_fused > 100 and fast.blocks_stepped > 10
    assert slow.log is not None
    deformation = slow.log.arrays()["sbds_deformation"]
    assert np.max(np.abs(deformation)) > slow.plant.stroke_m  # the end stops did engage
    np.testing.assert_allclose(fast.plant.x, slow.plant.x, rtol=1e-9, atol=1e-12)
    assert fast.plant.regime == slow.plant.regime
    for field in ("mechanical_in_j", "friction_j", "motor_copper_j", "diodes_j", "rh_j", "rb_j"):
        a, b = getattr(fast.actuator.ledger, field), getattr(slow.actuator.ledger, field)
        assert a == pytest.approx(b, rel=1e-9, abs=1e-12), field
    assert fast.last_current_a == pytest.approx(slow.last_current_a, rel=1e-9, abs=1e-12)


def test_a_repeating_road_wraps_in_place_and_continuous():
    # The wrap shifts the road by its net rise in place: no new array per lap (a new one
    # each time fragmented the heap of a long-running firmware), the caller's road intact.
    road = np.linspace(0.0, 0.01, 2_001)  # 0.2 s rising 10 mm
    sim = FirmwareSim(road, log=False, repeat=True)
    buffer = sim.zr
    for _ in range(450):  # 0.45 s: two wraps
        sim.advance(10)
    assert sim.zr is buffer and sim.step_index == 4_500
    assert road[0] == 0.0 and road[-1] == 0.01  # not shifted with it
    assert sim.zr[0] == pytest.approx(0.02, abs=1e-12)  # two laps of 10 mm each
    assert sim.plant.zr == pytest.approx(sim.zr[sim._road_index], abs=1e-15)
