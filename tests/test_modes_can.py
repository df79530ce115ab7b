"""Mode switching over CAN, end to end: requests through the ECU, refusals, storage full.

Runs on every bus of ``tests.buses`` (the loopback bridge on the host, vcan0 inside UML).
Lockstep throughout, so what the plant did is deterministic and read from its log.
"""

from __future__ import annotations

import numpy as np
import pytest

from bench.launch import BusChoice, Hil
from controller.damping import load_actuator_model
from protocols.value_tables import ControllerState, Mode
from tests import faultkit as fk
from tests.buses import bridge_spec, bus_spec, remote_bridge  # noqa: F401  (fixtures)

pytestmark = pytest.mark.slow

#: Wall-clock safety nets for a loaded machine (the watchdogs run on the wall clock).
WIDE_FW = ["--command-timeout-ms", "5000", "--no-data-timeout-s", "5"]
WIDE_CT = ["--lockstep-grace-s", "5", "--no-data-timeout-s", "5"]
MODEL = load_actuator_model()
#: An on-off law between a damping inside the REGEN range and one above it: with
#: regeneration allowed the manager swaps REGEN and ENERGY along their direct edge.
REGEN_LO = MODEL.damping_range(Mode.REGEN).min_n_s_per_m
SWITCHING = ["--law", "skyhook_onoff", "--set", f"laws.skyhook_onoff.c_min={2 * REGEN_LO:.0f}",
             "--set", "laws.skyhook_onoff.c_max=40000"]


def closed_loop(tmp_path, bus_spec, controller_args, *, soc: float = 0.5, seconds: float = 3.0):  # noqa: F811
    fw_args = ["--clock", "lockstep", "--run-s", str(seconds), "--log-npz", "fw.npz", "--road", "E",
               "--speed-kmh", "40", "--road-duration-s", str(seconds), "--seed", "2", "--once", "--soc", str(soc),
               *WIDE_FW]
    with Hil(tmp_path, bus=BusChoice(bus_spec.interface, bus_spec.channel), firmware_args=fw_args,
             controller_args=["--clock", "lockstep", *controller_args, *WIDE_CT]) as hil:
        assert hil.wait("firmware", timeout_s=300) == 0
        assert hil.stop() == {"controller": 0, "firmware": 0}
    return np.load(tmp_path / "fw.npz"), fk.stop_fields(tmp_path / "firmware.log")


def test_energy_regen_and_passive_requested_through_the_ecu(bus_spec, tmp_path):  # noqa: F811
    log, stop = closed_loop(tmp_path, bus_spec, [*SWITCHING, "--set", "modes.allow_regen=true"])
    mode = log["mode"].astype(int)
    # Boot in PASSIVE until the command stream is VALID, then the controller's requests.
    assert mode[0] == Mode.PASSIVE
    running = mode[np.argmax(mode != Mode.PASSIVE):]
    assert {Mode.ENERGY, Mode.REGEN} <= set(running.tolist())
    switches = np.count_nonzero(np.diff(running) != 0)
    assert switches > 20, switches  # swapped back and forth along the direct edge
    assert not np.any(running == Mode.PASSIVE)  # never routed via PASSIVE: the edge is allowed
    assert log["soc"][-1] > log["soc"][0]  # the storage took charge
    assert int(stop["refused"]) == 0  # the manager plans along the allowed edges


# The next two are the mode manager's rules, which the frames of the test above carry
# on both buses: the bridge alone runs them.
def test_without_regeneration_allowed_it_stays_in_energy(bridge_spec, tmp_path):  # noqa: F811
    log, stop = closed_loop(tmp_path, bridge_spec, [*SWITCHING, "--set", "modes.allow_regen=false"])
    running = log["mode"].astype(int)[np.argmax(log["mode"] != Mode.PASSIVE):]
    assert set(running.tolist()) == {Mode.ENERGY}
    assert log["soc"][-1] == log["soc"][0] and int(stop["refused"]) == 0


def test_storage_full_makes_the_controller_fall_back_to_energy(bridge_spec, tmp_path):  # noqa: F811
    # A full storage: ActuatorStatus carries STORAGE_FULL (and a state of charge of 1)
    # from the first frame; the controller asks for ENERGY where it would regenerate, so
    # the ECU refuses nothing. (The STORAGE_FULL bit alone, at a lower state of charge:
    # test_controller_core.test_no_regen_on_fault_full_storage_or_config.)
    log, stop = closed_loop(tmp_path, bridge_spec, [*SWITCHING, "--set", "modes.allow_regen=true",
                                                    "--set", "modes.regen_soc_high=1.0",
                                                    "--set", "modes.regen_soc_low=0.99"], soc=1.0)
    running = log["mode"].astype(int)[np.argmax(log["mode"] != Mode.PASSIVE):]
    assert set(running.tolist()) == {Mode.ENERGY}
    assert np.all(log["soc"] == 1.0) and int(stop["refused"]) == 0


def test_refused_edges_are_counted_by_the_ecu(bus_spec, tmp_path):  # noqa: F811
    # The test is the controller: it answers each SensorFrame of a lockstep plant with a
    # scripted request. OPEN -> ENERGY is no edge; REGEN with ControllerFault is forbidden.
    plan = ([Mode.PASSIVE] * 10 + [Mode.OPEN] * 10 + [Mode.ENERGY] * 10 + [Mode.PASSIVE] * 10
            + [Mode.ENERGY] * 10 + [Mode.REGEN] * 10 + [Mode.PASSIVE] * 40)
    faulty = set(range(50, 60))
    refusals = 10 + 10  # every OPEN -> ENERGY request; every REGEN request with a fault
    periods = len(plan)  # the plant runs exactly this many periods (500 Hz)
    fw_args = ["--clock", "lockstep", "--run-s", f"{periods / 500.0:g}", "--log-npz", "fw.npz", "--road", "E",
               "--speed-kmh", "40", "--road-duration-s", "1", "--seed", "2", "--once", *WIDE_FW]
    forger = fk.Forger()
    with Hil(tmp_path, bus=BusChoice(bus_spec.interface, bus_spec.channel), firmware_args=fw_args,
             controller=False) as hil:
        watch = fk.BusWatch(hil.monitor, streams=("SensorFrame", "ActuatorStatus"))
        with bus_spec.open() as bus:
            # Announce a controller (its heartbeat), or the plant waits LOCKSTEP_STARTUP_S for
            # one before it plays without; until the firmware listens, say it again.
            for _ in range(300):
                bus.send(forger.genuine("ControllerHeartbeat", {
                    "State": int(ControllerState.RUN), "PeriodErrorP99Us": 0, "PeriodErrorMaxUs": 0, "Overruns": 0, "FaultBits": 0}))
                if watch.wait_for("SensorFrame", lambda s: int(s.signals["PlantStep"]) == 0, timeout_s=0.2):
                    break
            for k, mode in enumerate(plan):
                assert watch.wait_for("SensorFrame", lambda s, k=k: int(s.signals["PlantStep"]) == k,
                                      timeout_s=60), f"no SensorFrame {k}"
                bus.send(forger.genuine("ControllerCommand", {
                    "RequestedMode": int(mode), "ControllerFault": int(k in faulty), "Duty": 0.5,
                    "TargetDamping": 0.0, "PlantStep": k}))
            assert hil.wait("firmware", timeout_s=60) == 0
        statuses = [Mode(int(s.signals["Mode"])) for s in watch.statuses()]
        hil.stop()
    assert int(fk.stop_fields(tmp_path / "firmware.log")["refused"]) == refusals
    # What the plant ran in, period by period: the requests the ECU applied, and no other.
    mode = np.load(tmp_path / "fw.npz")["mode"].astype(int)
    per_period = mode.reshape(periods, -1)[:, 0]
    expected = []
    current = Mode.PASSIVE
    for k, want in enumerate(plan):
        if k >= 2 and (want is Mode.PASSIVE or (current, want) in {(Mode.PASSIVE, Mode.OPEN),
                                                                   (Mode.PASSIVE, Mode.ENERGY)}) \
                and not (k in faulty and want is not Mode.PASSIVE):
            current = want
        elif k in faulty:
            current = Mode.PASSIVE  # a controller fault forces PASSIVE
        expected.append(current)
    # The first three commands unlatch the ECU (booting PASSIVE); command k sets the mode the
    # plant runs period k in (lockstep: the plant advances once it has the answer).
    np.testing.assert_array_equal(per_period, [int(m) for m in expected])
    assert {Mode.PASSIVE, Mode.OPEN} <= set(statuses) and Mode.REGEN not in statuses
