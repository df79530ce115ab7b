"""Actuator ECU: boot PASSIVE, watchdog, latch, and that bad frames are never applied."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from firmware_sim.actuator.datasheet import load_datasheet
from firmware_sim.ecu import UNLATCH_FRAMES
from firmware_sim.simulator import FirmwareSim
from protocols.can_codec import Codec
from protocols.errors import ConfigError
from protocols.e2e import E2EState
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


class QueueBus:
    """The firmware link's bus, in memory: frames put in are received in order."""

    def __init__(self) -> None:
        self.inbox: list = []
        self.sent: list = []

    def recv(self, timeout=None):
        return self.inbox.pop(0) if self.inbox else None

    def send(self, msg) -> None:
        self.sent.append(msg)


def test_an_invalid_command_stream_trips_the_ecu_at_once_not_after_the_timeout(rig):
    # Through the firmware's receive path: three corrupted commands in a row take the E2E
    # state VALID -> INVALID (max_error_valid 2 in a window of 8), 6 ms after the last
    # good one, far inside the 50 ms watchdog; the ECU must not wait for the watchdog.
    from firmware_sim.process import FirmwareLink

    sim, tx, _, clock = rig
    bus = QueueBus()
    link = FirmwareLink(sim, bus, Codec(receives=("ControllerCommand", "ControllerHeartbeat"), clock=clock))
    link.start()
    for _ in range(10):
        clock.work(0.002)
        bus.inbox.append(command(tx))
        link.drain(0.0)
    assert sim.ecu.mode is Mode.ENERGY and not sim.ecu.latched
    for i in range(3):
        clock.work(0.002)
        bad = command(tx)
        bad.data[3] ^= 0x10
        bus.inbox.append(bad)
        link.drain(0.0)
        if i < 2:  # two errors are within what a VALID stream tolerates
            assert not sim.ecu.latched and sim.ecu.mode is Mode.ENERGY
    assert link.codec.state("ControllerCommand") is not E2EState.VALID
    assert sim.ecu.latched and sim.ecu.mode is Mode.PASSIVE
    assert sim.ecu.latched_since_s == pytest.approx(clock.now_s) and clock.now_s - sim.ecu.last_valid_s < 0.05 / 2
    assert sim.ecu.counters.timeouts == 1
    # Only a VALID stream again (fresh counters) and UNLATCH_FRAMES usable commands reopen it.
    applied = []
    for _ in range(12):
        clock.work(0.002)
        bus.inbox.append(command(tx))
        applied.append(link.drain(0.0))
    assert sim.ecu.mode is Mode.ENERGY and not sim.ecu.latched
    assert applied.index(True) >= UNLATCH_FRAMES - 1


def test_stream_invalid_while_latched_changes_nothing(rig):
    sim, tx, rx, clock = rig
    for _ in range(10):
        feed(sim, rx, clock, command(tx))
    clock.work(0.001)
    sim.ecu.on_stream_invalid()
    trip_s = sim.ecu.latched_since_s
    assert sim.ecu.latched and trip_s == clock.now_s and sim.ecu.counters.timeouts == 1
    clock.work(0.02)
    sim.ecu.on_stream_invalid()  # still invalid: the latch and its time stay as they were
    assert sim.ecu.latched_since_s == trip_s and sim.ecu.counters.timeouts == 1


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


def eq31_damping(ds, mode: Mode, duty: float) -> float:
    """The study's eq. 31 from the datasheet: c = ke kt (i_g k_theta)^2 / (Rm + Rd) + c0,
    Rd = Rh / du in ENERGY, Rb in PASSIVE [N*s/m] (written out here, not the circuit's code)."""
    rd = ds.Rh / duty if mode is Mode.ENERGY else ds.Rb
    return ds.ke * ds.kt * (ds.i_g * ds.k_theta) ** 2 / (ds.Rm + rd) + ds.c0


def diode_drop_bound(ds, mode: Mode, duty: float) -> float:
    """Largest |F - c v| the two conducting diodes allow: their 2 Vd, seen as a force
    through Rm + Rd and the transmission [N] (inside the dead zone |ke w| < 2 Vd the
    shortfall is smaller still)."""
    rd = ds.Rh / duty if mode is Mode.ENERGY else ds.Rb
    return ds.kt * ds.i_g * ds.k_theta * 2.0 * ds.diode_drop_v / (ds.Rm + rd)


@pytest.mark.parametrize(("mode", "duty"), [(Mode.ENERGY, 0.2), (Mode.ENERGY, 0.5), (Mode.ENERGY, 0.8),
                                            (Mode.ENERGY, 1.0), (Mode.PASSIVE, 0.0)])
def test_commanded_mode_damps_the_plant_with_eq31_within_the_diode_drop(mode, duty):
    # The command goes through the ECU as from the bus (E2E stream to VALID, unlatch);
    # then a 2 Hz, 10 mm road runs for 1 s and every plant step's absorber force (the
    # circuit's, without the inerter's) is held to c(du) * v_rel.
    clock = FakeClock(0.0)
    t = np.arange(0, 1.0, 1e-4)
    sim = FirmwareSim(0.01 * np.sin(2 * np.pi * 2 * t), log=True, ecu_clock=clock, repeat=False)
    tx, rx = Codec(), Codec(receives=("ControllerCommand",), clock=clock)
    for _ in range(10):
        feed(sim, rx, clock, command(tx, mode=mode, duty=duty))
    assert sim.ecu.mode is mode and not sim.ecu.latched and sim.ecu.counters.applied > 0
    sim.advance(len(t) - 2)
    log = sim.log.arrays()
    assert np.all(log["mode"] == mode)
    np.testing.assert_allclose(log["duty"], duty, atol=2e-5)  # the DBC's duty resolution
    ds = sim.actuator.datasheet
    applied = float(log["duty"][0])
    c, bound = eq31_damping(ds, mode, applied), diode_drop_bound(ds, mode, applied)
    force = log["absorber_force"] - log["inertial_force"]
    miss = np.abs(force - c * log["v_rel"])
    print(f"{mode.name} du={duty}: c = {c:.0f} N*s/m, max|F| = {np.max(np.abs(force)):.0f} N, "
          f"max|F - c v| = {miss.max():.1f} N (diode bound {bound:.1f} N)")
    assert miss.max() <= bound * (1 + 1e-9) + 1e-9
    # Not vacuous: the force is many times the bound, and the diodes do show.
    assert np.max(np.abs(force)) > 10 * bound and miss.max() > 0.5 * bound


@pytest.mark.parametrize(("mode", "duty"), [(Mode.ENERGY, 0.7), (Mode.ENERGY, 0.05), (Mode.PASSIVE, 0.0),
                                            (Mode.OPEN, 0.0), (Mode.REGEN, 0.6)])
def test_the_logged_path_is_the_real_time_path(mode, duty):
    # A rough road that drives the SBDS into its end stops; the unlogged sim advances in
    # periods of 10 steps (as the real-time firmware), the logged one in one call.
    t = np.arange(20_001) * 1e-4
    zr = 0.04 * np.sin(2 * np.pi * 8.0 * t) + np.cumsum(np.random.default_rng(5).normal(0.0, 1e-5, t.size))
    # The power stage's protection judges each advance, so it would see 1000 advances here
    # against one there: limits out of reach, this compares the step's arithmetic.
    ds = dataclasses.replace(load_datasheet(), max_current_a=1e5, max_dc_link_voltage_v=1e5)
    fast, slow = (FirmwareSim(zr, log=False, repeat=False, datasheet=ds),
                  FirmwareSim(zr, log=True, repeat=False, datasheet=ds))
    for sim in (fast, slow):
        sim.actuator.command(mode, duty)
    for _ in range(1_000):
        fast.advance(10)
    slow.advance(10_000)
    assert fast.step_index == slow.step_index == 10_000
    assert slow.log is not None
    log = slow.log.arrays()
    assert np.max(np.abs(log["sbds_deformation"])) > slow.plant.stroke_m  # the end stops did engage
    assert slow.plant.stop_engagements > 10
    # The same arithmetic: equal to the last bit, the ledger too.
    np.testing.assert_array_equal(fast.plant.x, slow.plant.x)
    assert fast.plant.regime == slow.plant.regime
    assert fast.actuator.ledger == slow.actuator.ledger
    assert fast.last_current_a == slow.last_current_a and fast.last_dc_voltage_v == slow.last_dc_voltage_v
    assert np.all(log["mode"] == mode) and log["current_a"][-1] == slow.last_current_a
    if mode is Mode.REGEN:
        assert slow.actuator.ledger.stored_j > 0


def test_each_advance_reports_the_peak_current_and_link_voltage_of_its_steps():
    t = np.arange(2_001) * 1e-4
    sim = FirmwareSim(0.02 * np.sin(2 * np.pi * 3.0 * t), log=True, repeat=False)
    sim.actuator.command(Mode.ENERGY, 0.8)
    peaks = []
    for _ in range(200):
        sim.advance(10)
        peaks.append((sim.peak_current_a, sim.peak_dc_voltage_v))
    log = sim.log.arrays()
    current = log["current_a"].reshape(200, 10)
    np.testing.assert_array_equal([p[0] for p in peaks], current.max(axis=1))
    assert sim.last_current_a == log["current_a"][-1] and len({p[0] for p in peaks}) > 100
    assert max(p[0] for p in peaks) == log["current_a"].max() > 0
    volts = np.array([p[1] for p in peaks])
    assert np.all(volts >= 0) and volts.max() > 0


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


def test_the_road_preview_is_the_road_ahead_across_the_wrap_and_held_past_the_end():
    road = np.linspace(0.0, 0.01, 2_001)  # 0.2 s rising 10 mm
    sim = FirmwareSim(road, log=False, repeat=True, preview_s=0.05)
    sim.advance(1_900)  # 0.19 s: 0.05 s ahead is 0.04 s into the next lap, shifted by its rise
    assert sim.road_ahead_m(0.05) == pytest.approx(0.01 + road[400], abs=1e-12)
    frames = sim.sensor_frames(7)
    assert list(frames) == ["RoadPreview", "AbsorberFrame", "SensorFrame"]
    preview = frames["RoadPreview"]
    assert preview["PlantStep"] == 7 and preview["Ahead"] == 0.05 and preview["HeightClipped"] == 0
    assert preview["RoadHeight"] == pytest.approx(0.01 + road[400], abs=1e-5)  # in the frame's 1e-5 m steps
    said = sim.road_ahead_m(0.05)
    sim.advance(500)  # across the wrap the preview saw coming: the plant's road is what it said
    assert sim.plant.zr == pytest.approx(said, abs=1e-15)
    assert list(sim.sensor_frames(8, with_preview=False)) == ["AbsorberFrame", "SensorFrame"]
    once = FirmwareSim(road, log=False, repeat=False, preview_s=0.05)
    once.advance(1_900)
    assert once.road_ahead_m(0.05) == road[-1]  # a road that ends: its last height, held
    assert list(FirmwareSim(road, log=False).sensor_frames(0)) == ["AbsorberFrame", "SensorFrame"]  # no preview
    with pytest.raises(ConfigError, match=r"preview 5.0 s; allowed: 0 \(none\) .. 4.095 s"):
        FirmwareSim(road, log=False, preview_s=5.0)
