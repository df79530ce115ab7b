"""Normal running: over several road laps the controller leaves the mode its law commands
only for a reason it logs (issue 15 item 3).

The default live HIL once dropped to PASSIVE for 50 ms every ~10 s with nothing logged: a
full garbage collection over the start-up heap stalled the real-time loop for longer than
the sensor timeout, the estimator restarted and the core warmed up in PASSIVE. Here the
controller runs with its default configuration (its own timeouts and limits, not the fault
trials' tolerant ones) in real time and in lockstep for three laps of a short road
(:data:`LAP_S`); the monitor sees every ControllerCommand. Each departure from the commanded mode on the bus
(a PASSIVE command after an ENERGY one: the default configuration has no REGEN, so RUN
commands ENERGY) must be one the controller counted with its reason (the stop line's
``departures``). A loaded machine may well cause departures (overruns, sensor timeouts);
they are fine as long as they are explained.
"""

from __future__ import annotations

import itertools

import pytest

from bench.launch import BusChoice, Hil
from controller.config import ControllerConfig
from controller.daemon import NO_PLANT_STEP
from firmware_sim.process import SENSOR_PERIOD_S
from protocols.value_tables import Mode
from tests import faultkit as fk
from tests.buses import BusSpec, bus_spec, remote_bridge  # noqa: F401  (fixtures)

pytestmark = pytest.mark.slow

#: Road lap per clock and laps driven [s]: in real time three laps span more than the
#: controller's every-10-s full collection (FULL_GC_EVERY heartbeats), which the first
#: would not; lockstep has no wall-clock deadline to miss, and its shorter laps keep the
#: single-CPU socketcan tier's run near a minute.
LAP_S = {"realtime": 4.0, "lockstep": 2.0}
LAPS = 3
#: Bound on the run (a hang guard, not a timing assertion) [s].
RUN_TIMEOUT_S = 300.0
#: Reasons the core gives (controller/core.py ControlCore.departures).
NON_FAULT_REASONS = {"estimator_restart", "stop"}


def departures_on_the_bus(commands: list[fk.Seen]) -> int:
    """PASSIVE commands that follow a non-PASSIVE one (leaving what the law commanded)."""
    modes = [int(c.signals["RequestedMode"]) for c in commands if c.signals]
    return sum(1 for a, b in itertools.pairwise(modes) if a != Mode.PASSIVE and b == Mode.PASSIVE)


@pytest.mark.parametrize("clock", ["realtime", "lockstep"])
def test_several_laps_leave_the_commanded_mode_only_for_a_logged_reason(bus_spec, clock, tmp_path):  # noqa: F811
    if clock == "realtime" and fk.trial_clock(bus_spec.kind) != ["--clock", "realtime"]:
        pytest.skip(f"{bus_spec.kind} on one CPU: a real-time plant does not keep real time there "
                    "(tests/faultkit.py trial_clock); the lockstep run covers this bus")
    plant_period_s = SENSOR_PERIOD_S if clock == "realtime" else ControllerConfig().period_s
    lap_s = LAP_S[clock]
    last_step = int(LAPS * lap_s / plant_period_s)
    assert last_step < 0x10000  # PlantStep does not wrap within the run
    road = ["--road", "E", "--speed-kmh", "40", "--road-duration-s", str(lap_s), "--seed", "1"]
    # Real time with the default timeouts needs the loop on its deadlines, as on a rig: on
    # a loaded 2-core machine that takes SCHED_FIFO where permitted (without it, on a VM
    # half as fast as usual, the controller overran 800 of 6700 ticks and never left FAULT).
    with Hil(tmp_path, bus=BusChoice(bus_spec.interface, bus_spec.channel),
             firmware_args=["--clock", clock, *road], controller_args=["--clock", clock],
             monitor_messages=("ControllerCommand",), realtime_setup=clock == "realtime") as hil:
        watch = fk.BusWatch(hil.monitor, streams=("ControllerCommand",))

        def laps_done() -> bool:
            hil.check_children()
            return any(c.signals and last_step <= int(c.signals["PlantStep"]) != NO_PLANT_STEP
                       for c in watch.frames[-50:])
        assert watch.pump(laps_done, timeout_s=RUN_TIMEOUT_S), f"{LAPS} laps not driven in {RUN_TIMEOUT_S:g} s"
        assert hil.terminate("controller") == 0
        watch.pump(timeout_s=0.5)  # the controller's last commands, still on their way
        codes = hil.stop()
    assert codes["firmware"] == 0
    logged = fk.counts_field(fk.stop_fields(tmp_path / "controller.log"), "departures")
    seen = departures_on_the_bus(watch.of("ControllerCommand"))
    commands = len(watch.of("ControllerCommand"))
    print(f"{bus_spec.kind} {clock}: {commands} commands over {LAPS} laps of {lap_s:g} s; departures from the "
          f"commanded mode on the bus {seen}, logged {sum(logged.values())} {logged}")
    assert any(int(c.signals["RequestedMode"]) == Mode.ENERGY for c in watch.of("ControllerCommand")
               if c.signals), "the law never commanded ENERGY"
    assert seen <= sum(logged.values()), f"{seen - sum(logged.values())} departure(s) without a logged reason"
    # The reasons are the core's own: fault names or the two others, never an empty one.
    assert all(reason and (reason in NON_FAULT_REASONS or reason.replace("|", "").isupper())
               for reason in logged), logged
