"""The ECU's power-stage protection over CAN, end to end: a drive that really pushes the
circuit's current (or DC-link voltage) over the ECU's trip limit, not an injected bit.

The firmware runs with a trip limit below what the drive needs (``--max-current-a``,
``--max-dc-link-v``: a bench protecting a prototype lower than its datasheet), while the
controller believes the datasheet and asks for what it would normally ask. Lockstep on
every bus of ``tests.buses``, so what the plant did is read from its log.
"""

from __future__ import annotations

import numpy as np
import pytest

from bench.launch import BusChoice, Hil
from firmware_sim.protection import CURRENT_DEBOUNCE_ADVANCES, LOCKOUT_TRIPS
from protocols.value_tables import ActuatorFaultBits, Mode
from tests import faultkit as fk
from tests.buses import bus_spec, remote_bridge  # noqa: F401  (fixtures)

pytestmark = pytest.mark.slow

#: Wall-clock safety nets for a loaded machine (as tests/test_modes_can.py).
WIDE_FW = ["--command-timeout-ms", "5000", "--no-data-timeout-s", "5"]
WIDE_CT = ["--lockstep-grace-s", "5", "--no-data-timeout-s", "5"]
RATE_HZ = 500.0
STEPS_PER_ADVANCE = 20  # 1e-4 s plant steps per 500 Hz control period

CASES = {
    # Firm fixed damping on E40: the current passes 40 A within the first second.
    "over-current": (["--max-current-a", "40"], ["--law", "fixed", "--set", "laws.fixed.c=30000"],
                     "current_a", 40.0, ActuatorFaultBits.OVER_CURRENT),
    # Soft damping: little current, so the DC link sees nearly the open-circuit EMF.
    "over-voltage": (["--max-dc-link-v", "60"], ["--law", "fixed", "--set", "laws.fixed.c=2000"],
                     None, 60.0, ActuatorFaultBits.OVER_VOLTAGE),
}


@pytest.mark.parametrize("case", list(CASES))
def test_a_drive_over_the_limit_trips_the_ecu_to_passive_and_the_controller_follows(case, bus_spec,  # noqa: F811
                                                                                     tmp_path):
    if case == "over-voltage" and bus_spec.kind == "socketcan":
        pytest.skip("the trip is the ECU's, the same for either limit: the socketcan tier runs the over-current case")
    fw_limit, law, channel, limit, bit = CASES[case]
    seconds = 3.0
    fw_args = ["--clock", "lockstep", "--rate-hz", f"{RATE_HZ:g}", "--run-s", str(seconds), "--log-npz", "fw.npz",
               "--road", "E", "--speed-kmh", "40", "--road-duration-s", str(seconds), "--seed", "2", "--once",
               *fw_limit, *WIDE_FW]
    with Hil(tmp_path, bus=BusChoice(bus_spec.interface, bus_spec.channel), firmware_args=fw_args,
             controller_args=["--clock", "lockstep", "--rate-hz", f"{RATE_HZ:g}", *law, *WIDE_CT]) as hil:
        assert hil.monitor is not None
        watch = fk.BusWatch(hil.monitor, streams=("ActuatorStatus",))
        assert watch.pump(lambda: not hil.children["firmware"].alive(), timeout_s=300)
        assert hil.wait("firmware", timeout_s=60) == 0
        assert hil.stop() == {"controller": 0, "firmware": 0}
    log = np.load(tmp_path / "fw.npz")
    fw_stop = fk.stop_fields(tmp_path / "firmware.log")
    ct_stop = fk.stop_fields(tmp_path / "controller.log")
    trips = int(fw_stop["power_trips"])
    # It tripped, and no more often than the lockout allows (then PASSIVE until restart).
    assert 1 <= trips <= LOCKOUT_TRIPS, fw_stop
    mode = log["mode"].astype(int)
    running = int(np.argmax(mode != Mode.PASSIVE))
    assert running > 0  # the controller's law ran before the trip
    first_passive = running + int(np.argmax(mode[running:] == Mode.PASSIVE))
    assert first_passive > running
    if channel is not None:
        # The trip follows the current: over the limit in the advances just before PASSIVE.
        window = log[channel][first_passive - CURRENT_DEBOUNCE_ADVANCES * STEPS_PER_ADVANCE:first_passive]
        assert np.max(np.abs(window)) > limit
    # The bit went out in ActuatorStatus, and with it the ECU held PASSIVE.
    flagged = [f for f in watch.frames if int(f.signals["FaultBits"]) & bit]
    assert flagged, "no ActuatorStatus carried the fault bit"
    assert all(Mode(int(f.signals["Mode"])) is Mode.PASSIVE for f in flagged)
    # The controller saw a blocking actuator fault and left RUN for it (counted, logged).
    assert fk.counts_field(ct_stop, "departures").get("ACTUATOR_STATUS_INVALID", 0) >= 1, ct_stop
