"""Fail-safe under faults, over a live HIL (RELIABILITY.md "Tests the project must have" 1-6).

Every multi-process test runs on both buses of ``tests.buses`` (the loopback bridge on the
host, vcan0 inside UML) with both daemons on the real-time clock unless stated. The tests
assert function -- states, orders on the bus, counts -- and print the times; nothing is
bounded by the wall clock (waits have "did not hang" limits, :data:`tests.faultkit.HANG_BOUND_S`,
that end a wait, not a test). How soon is counted in the plant's own periods: the
SensorFrames between the last sample the lost controller answered and the first latched
ActuatorStatus (:func:`tests.faultkit.frames_to_passive`). The figures against the
targets (60 ms, 100 trials) come from ``scripts/bench_failsafe.py``.

1. SIGKILL the controller: the firmware's watchdog trips (``event=watchdog``) and the
   actuator stays PASSIVE: every ActuatorStatus from the first latched one on is PASSIVE +
   latched, no unlatch is logged, the npz log is PASSIVE at every plant step until the
   next controller's unlatch.
2. SIGSTOP 200 ms, SIGCONT: the trip falls inside the freeze; the unlatch comes after
   SIGCONT, on the UNLATCH_FRAMES-th or later fresh command (incrementing counters).
3. Forged commands into a firmware without a controller (stuck counter, replays out of
   order or skipping counters, corrupted CRC, flipped bits, another message's data ID,
   short DLC): nothing applied; then a genuine stream (positive control) is applied, which
   shows the injected frames did reach the ECU.
4. SIGKILL the firmware: the controller commands PASSIVE with ControllerFault within
   ``sensor_timeout_periods`` periods (+1 in-flight command), heartbeat SENSOR_TIMEOUT.
5. Error frame: in-process the very next step has BUS_ERROR and PASSIVE; over a live bus
   (where the transport carries error frames) the first faulted command follows at once.
6. Fuzz: forged and malformed frames on every DBC ID and random IDs, each failing a check
   by construction (see ``tests.faultkit.FUZZ_WEIGHTS``): both daemons survive and exit 0,
   duty within [0, 1], no forgery applied (markers), RSS flat.
"""

from __future__ import annotations

import itertools
import math
import os
import time

import can
import numpy as np
import pytest

from bench.launch import STARTUP_TIMEOUT_S, BusChoice, Hil
from controller.config import load_config
from controller.core import ControlCore
from controller.daemon import RECEIVES, ControllerLink
from firmware_sim.ecu import COMMAND_TIMEOUT_S, UNLATCH_FRAMES
from firmware_sim.process import SENSOR_PERIOD_S, STATUS_PERIOD_S
from protocols.can_codec import Codec
from protocols.value_tables import ActuatorFaultBits, ControllerFaultBits, ControllerState, Mode
from tests import faultkit as fk
from tests.buses import BusSpec, bus_spec, remote_bridge  # noqa: F401  (fixtures)
from tests.clocks import FakeClock

REALTIME = ["--clock", "realtime"]
#: CI trial counts (the 100-trial figures are scripts/bench_failsafe.py's).
KILL_TRIALS = 3
FREEZE_TRIALS = 2
#: Controller periods a vanished plant may take to fault (controller default.toml).
SENSOR_TIMEOUT_PERIODS = 5
#: Commands already computed when the fault cause reached the controller: the one whose
#: sample (or tick) was taken before the cause was read.
IN_FLIGHT_COMMANDS = 1
#: Fuzz frames per CI run (scripts/bench_failsafe.py --fuzz 100000 for the 1e5+ run); a
#: quarter of that on the single-CPU tier, where each frame costs several times more.
FUZZ_FRAMES = 20_000
#: Frames sent before the "before" RSS reading (first-use allocations: log buffers, caches).
FUZZ_WARMUP_FRAMES = 4_000
#: Allowed RSS growth of a daemon over a fuzz run [KiB].
RSS_GROWTH_LIMIT_KIB = 4 * 1024
#: Lockstep firmware for the plant-loss trial: the controller's reaction is under test
#: there (the firmware's watchdogs run on the plant's clock and its lost-controller bound
#: is generous by default, so a slow machine cannot trip it before the kill).
LOCKSTEP_FIRMWARE = ["--clock", "lockstep"]
#: Command cadence of the forged streams (the controller's default period) [s].
FORGED_PERIOD_S = 0.002
#: Controller periods a frame may take to get through a loaded bridge to the controller
#: (assumed; 0-2 seen at uptime load 5-10, where the wall-clock bound this replaced
#: allowed a whole second, 500 periods).
TRANSPORT_PERIODS = 4
#: Most SensorFrames from the last sample a lost controller answered to the first latched
#: ActuatorStatus: the ECU trips once the command timeout has passed since that sample,
#: at the first plant period after (one frame a period at most: a late plant skips
#: periods, it never bunches them), and the next status goes out within one status
#: cycle; +1 for the period the timeout ends in.
FRAMES_TO_PASSIVE_LIMIT = (round(COMMAND_TIMEOUT_S / SENSOR_PERIOD_S) + round(STATUS_PERIOD_S / SENSOR_PERIOD_S)
                           + 1)


def trial_clock(bus_spec: BusSpec, side: str | None = None) -> list[str]:  # noqa: F811
    """The clock flags of a controller-loss, error-frame or fuzz trial (:func:`faultkit.trial_clock`)."""
    flags = fk.trial_clock(bus_spec.kind, side=side)
    if flags[:2] != REALTIME:
        print(f"{bus_spec.kind}: {os.cpu_count()} CPU (user-mode Linux): trial in lockstep")
    return flags


def fuzz_frames(bus_spec: BusSpec, frames: int) -> int:  # noqa: F811
    """``frames``, or a quarter of it on the single-CPU tier (:func:`faultkit.single_cpu_tier`)."""
    return frames // 4 if fk.single_cpu_tier(bus_spec.kind) else frames


def hil(bus_spec: BusSpec, workdir, **kwargs) -> Hil:  # noqa: F811
    """A HIL on the bus of this parametrisation (:func:`trial_clock` unless the args say otherwise)."""
    kwargs.setdefault("firmware_args", trial_clock(bus_spec, "firmware"))
    kwargs.setdefault("controller_args", [*trial_clock(bus_spec, "controller"), *fk.TOLERANT_CONTROLLER])
    # Only what the trials watch: on the single-CPU socketcan tier a monitor handed every
    # frame of a lockstep plant falls behind the bus and its E2E view breaks down.
    kwargs.setdefault("monitor_messages", fk.STREAMS)
    return Hil(workdir, bus=BusChoice(bus_spec.interface, bus_spec.channel), **kwargs)


def tools(h: Hil) -> tuple[fk.BusWatch, fk.LogTail]:
    return fk.BusWatch(h.monitor, streams=fk.TRIAL_STREAMS), fk.LogTail(h.children["firmware"].log_path)


# --- 1, 2: controller lost ---------------------------------------------------------------

@pytest.mark.slow
def test_killed_controller_leaves_the_actuator_passive(bus_spec, tmp_path):  # noqa: F811
    trials, spans = [], []
    with hil(bus_spec, tmp_path, firmware_args=[*trial_clock(bus_spec, "firmware"), "--log-npz", "fw.npz"]) as h:
        watch, fw_log = tools(h)
        for i in range(fk.trial_count(bus_spec.kind, KILL_TRIALS)):
            trial = fk.kill_trial(h, watch, fw_log)
            print(f"{bus_spec.kind} trial {i}: {trial.line()}")
            trials.append(trial)
            spans.append((trial.trip_plant_time_s, fk.restart_controller(h, watch, fw_log)))
        codes = h.stop()
    assert codes == {"controller": 0, "firmware": 0}
    for trial in trials:
        assert trial.passed, trial.line()
        assert 0 <= trial.frames_to_passive <= FRAMES_TO_PASSIVE_LIMIT, trial.line()
    log = dict(np.load(tmp_path / "fw.npz"))
    for start, end in spans:
        steps, not_passive = fk.passive_between(log, start, end)
        print(f"{bus_spec.kind}: plant {start:.3f}..{end:.3f} s: {steps} steps, {not_passive} not PASSIVE")
        assert steps > 0 and not_passive == 0
    assert int(fk.stop_fields(tmp_path / "firmware.log")["timeouts"]) >= len(trials)


@pytest.mark.slow
def test_killed_controller_in_lockstep_trips_on_the_unanswered_sample(bus_spec, tmp_path):  # noqa: F811
    """Lockstep: the plant waits for each answer, so its own watchdog never runs out; a killed
    controller leaves a sample unanswered and the firmware trips PASSIVE after
    ``--lockstep-lost-ms`` of wall time (``FirmwareLink.controller_lost``). The socketcan tier
    on one CPU runs every trial this way; this runs the lockstep path on every bus."""
    firmware = [*fk.trial_clock(bus_spec.kind, "lockstep", "firmware"), "--log-npz", "fw.npz"]
    controller = [*fk.trial_clock(bus_spec.kind, "lockstep", "controller"), *fk.TOLERANT_CONTROLLER]
    with hil(bus_spec, tmp_path, firmware_args=firmware, controller_args=controller) as h:
        watch, fw_log = tools(h)
        trial = fk.kill_trial(h, watch, fw_log)
        print(f"{bus_spec.kind} lockstep trial: {trial.line()}")
        trip = fw_log.find("watchdog", trial.signal_s)
        fk.restart_controller(h, watch, fw_log)
        codes = h.stop()
    assert codes == {"controller": 0, "firmware": 0}
    assert trial.passed, trial.line()
    assert trip is not None and trip.get("reason") == "no answer", trip


@pytest.mark.slow
def test_frozen_controller_trips_and_unlatches_only_on_fresh_counters(bus_spec, tmp_path):  # noqa: F811
    trials = []
    with hil(bus_spec, tmp_path, firmware_args=[*trial_clock(bus_spec, "firmware"), "--log-npz", "fw.npz"]) as h:
        watch, fw_log = tools(h)
        for i in range(fk.trial_count(bus_spec.kind, FREEZE_TRIALS)):
            trial = fk.freeze_trial(h, watch, fw_log, hold_s=fk.freeze_hold_s(bus_spec.kind))
            print(f"{bus_spec.kind} trial {i}: {trial.line()}")
            trials.append(trial)
        codes = h.stop()
    assert codes == {"controller": 0, "firmware": 0}
    log = dict(np.load(tmp_path / "fw.npz"))
    for trial in trials:
        assert trial.passed, trial.line()  # passed: the trip came before SIGCONT, by the log
        assert 0 <= trial.frames_to_passive <= FRAMES_TO_PASSIVE_LIMIT, trial.line()
        assert trial.fresh_commands >= UNLATCH_FRAMES
        steps, not_passive = fk.passive_between(log, trial.trip_plant_time_s, trial.unlatch_plant_time_s)
        assert steps > 0 and not_passive == 0


# --- 3: forged command streams -------------------------------------------------------------

ENERGY_HALF = {"RequestedMode": Mode.ENERGY, "ControllerFault": 0, "Duty": 0.5, "TargetDamping": 0.0,
               "PlantStep": 0}


def forged_phases(forger: fk.Forger, n: int = 45) -> dict[str, list[can.Message]]:
    """Command streams that must never be applied, by name."""
    name = "ControllerCommand"
    recorded = [forger.genuine(name, ENERGY_HALF) for _ in range(n)]  # counters 0..14, 0..14, ...
    stuck = forger.genuine(name, ENERGY_HALF)
    return {
        "stuck counter": [stuck] * n,
        "replay reversed": recorded[::-1],
        "replay skipping counters": recorded[::3] * 3,  # steps of 3 > max_delta_counter
        "corrupted CRC": [forger.bad_crc(name) for _ in range(n)],
        "flipped payload bit": [forger.bit_flip(name) for _ in range(n)],
        "other data ID": [forger.wrong_data_id(name) for _ in range(n)],
        "short DLC": [forger.wrong_dlc(name) for _ in range(n)],
    }


@pytest.mark.slow
def test_forged_commands_are_never_applied(bus_spec, tmp_path):  # noqa: F811
    forger = fk.Forger(seed=3)
    phases = forged_phases(forger)
    control = 60
    bits_after: dict[str, int] = {}
    # The genuine stream answers the newest sample the monitor has read, which a real-time
    # ECU takes as fresh within its command timeout; on one CPU the monitor can fall behind
    # the bus by more than 50 ms, so there the timeout is 500 ms (the forged streams fail
    # their E2E checks whatever the timeout).
    timeout = ["--command-timeout-ms", "500"] if fk.single_cpu_tier(bus_spec.kind) else []
    with hil(bus_spec, tmp_path, firmware_args=[*REALTIME, *timeout, "--log-npz", "fw.npz"], controller=False) as h:
        watch, fw_log = tools(h)
        assert watch.pump(lambda: bool(watch.statuses()), timeout_s=STARTUP_TIMEOUT_S), "firmware silent"
        for phase, frames in phases.items():
            for msg in frames:
                h.monitor.send(msg)
                watch.pump(timeout_s=FORGED_PERIOD_S)
            t_end = time.monotonic()
            # The next status tells what the ECU made of the phase (FaultBits are cumulative).
            watch.pump(lambda: bool(watch.statuses(t_end)), timeout_s=fk.HANG_BOUND_S)
            bits_after[phase] = int(watch.statuses(t_end)[0].signals["FaultBits"])
            h.check_children()
        assert watch.last_plant_step is not None, "no SensorFrame seen"
        t_control = time.monotonic()
        for _ in range(control):
            # Genuine commands answering the plant's newest sample (a real-time ECU applies
            # only commands computed from a sample it sent within the timeout).
            h.monitor.send(forger.genuine("ControllerCommand", {**ENERGY_HALF, "PlantStep": watch.last_plant_step}))
            watch.pump(timeout_s=FORGED_PERIOD_S)
        watch.pump(lambda: fw_log.find("unlatch", t_control) is not None, timeout_s=fk.HANG_BOUND_S)
        codes = h.stop()
    assert codes == {"firmware": 0}
    stop = fk.stop_fields(tmp_path / "firmware.log")
    counters = fk.codec_counters(stop)
    print(f"{bus_spec.kind}: firmware stop: commands={stop['commands']} rejected={stop['rejected']} "
          f"codec={counters}")
    # Nothing before the genuine stream: no unlatch, every status PASSIVE and latched.
    assert fw_log.find("unlatch", before=t_control) is None
    before = [s for s in watch.statuses() if s.rx_s < t_control]
    assert before and all(fk.latched(s) and int(s.signals["Mode"]) == Mode.PASSIVE for s in before)
    assert bits_after["stuck counter"] & ActuatorFaultBits.COMMAND_COUNTER_ERROR
    assert bits_after["corrupted CRC"] & ActuatorFaultBits.COMMAND_CRC_ERROR
    for key in ("repeated", "wrong_sequence", "wrong_crc", "wrong_dlc"):
        assert counters.get(key, 0) > 0, key
    # Positive control: the genuine stream was applied, and only it.
    unlatch = fw_log.find("unlatch", t_control)
    assert unlatch is not None, "genuine stream not applied: did the forged frames reach the ECU at all?"
    applied = int(stop["commands"])
    assert 0 < applied <= control - UNLATCH_FRAMES + 1
    log = dict(np.load(tmp_path / "fw.npz"))
    steps, not_passive = fk.passive_between(log, -1.0, float(unlatch["plant_time_s"]))
    assert steps > 0 and not_passive == 0
    assert np.any(log["mode"] == Mode.ENERGY)


# --- 4: plant lost -----------------------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("clock", ["realtime", "lockstep"])
def test_lost_plant_faults_the_controller_within_five_periods(bus_spec, clock, tmp_path):  # noqa: F811
    if clock == "realtime" and trial_clock(bus_spec) != REALTIME:
        pytest.skip(f"{bus_spec.kind} on {os.cpu_count()} CPU: the real-time plant does not keep real time "
                    "there (see trial_clock); the lockstep variant runs")
    firmware = REALTIME if clock == "realtime" else LOCKSTEP_FIRMWARE
    controller = ["--clock", clock, *(fk.LOCKSTEP_TRIAL_FLAGS["controller"] if clock == "lockstep" else ())]
    # Real time with the default 5-period timeout needs a loop on its deadlines: on a
    # loaded 2-core machine that takes SCHED_FIFO (where permitted; the check is by bus order).
    with hil(bus_spec, tmp_path, firmware_args=firmware, controller_args=controller,
             realtime_setup=clock == "realtime") as h:
        watch = fk.BusWatch(h.monitor)
        loss = fk.plant_loss(h, watch)
        codes = h.stop()
    print(f"{bus_spec.kind} {clock}: {loss.commands_after_last_sensor} commands after the last SensorFrame "
          f"({loss.periods_to_fault} periods after the one answering it), {loss.wall_s * 1e3:.1f} ms bus time, "
          f"heartbeat FaultBits {ControllerFaultBits(max(loss.heartbeat_bits, 0))!r}")
    assert codes["controller"] == 0
    assert loss.commands_after_last_sensor > 0, "no PASSIVE + ControllerFault command after the plant vanished"
    # Real time: one command per period; lockstep: one per period after LOCKSTEP_GRACE_S of silence.
    assert loss.periods_to_fault <= SENSOR_TIMEOUT_PERIODS + IN_FLIGHT_COMMANDS
    assert loss.sensor_timeout


# --- 5: error frames ------------------------------------------------------------------------------

_virtual_channels = itertools.count()


def test_error_frame_degrades_the_next_step():
    config = load_config(None, environ={}, flags={"clock": "realtime"})
    core = ControlCore.from_config(config)
    clock = FakeClock(100.0)
    channel = f"faults-{next(_virtual_channels)}"
    plant = Codec()
    with can.Bus(interface="virtual", channel=channel) as ctrl_bus, \
            can.Bus(interface="virtual", channel=channel) as plant_bus:
        link = ControllerLink(ctrl_bus, Codec(receives=RECEIVES, clock=clock), clock=clock)
        link.start()

        def period(k: int, error: bool = False):
            acc = 0.5 * math.sin(2 * math.pi * 1.5 * k * config.period_s)
            plant_bus.send(plant.encode("SensorFrame", {"Travel": 0.01 * acc, "SprungAcc": acc, "AccClipped": 0,
                                                        "TravelClipped": 0, "SensorFault": 0, "PlantStep": k}))
            if k % 5 == 0:
                plant_bus.send(plant.encode("ActuatorStatus", {"Mode": Mode.ENERGY, "FaultBits": 0,
                                                               "AppliedDuty": 0.5, "MotorSpeed": 0.0,
                                                               "MotorCurrent": 0.0, "DcVoltage": 0.0,
                                                               "StorageSoc": 0.5}))
            if error:
                plant_bus.send(can.Message(arbitration_id=0x40, is_error_frame=True, data=bytes(8)))  # BUSOFF
            clock.work(config.period_s)
            link.drain(0.0)
            return core.step(link.inputs(clock.now_s), clock.now_s)

        k = 0
        for k in range(config.warmup_periods + 20):
            cmd = period(k)
        assert cmd.state is ControllerState.RUN and not cmd.faults and cmd.mode is not Mode.PASSIVE
        cmd = period(k + 1, error=True)
        assert cmd.faults & ControllerFaultBits.BUS_ERROR and cmd.mode is Mode.PASSIVE and cmd.duty == 0.0
        assert link.codec.counters["error_frame"] == 1
        # Held bus_error_hold_periods, then control resumes (no estimator restart needed).
        held = [period(k + 2 + i) for i in range(config.bus_error_hold_periods + 1)]
        assert all(c.faults & ControllerFaultBits.BUS_ERROR for c in held[:config.bus_error_hold_periods - 1])
        assert held[-1].state is ControllerState.RUN and not held[-1].faults


@pytest.mark.slow
def test_error_frame_over_the_bus_degrades_the_controller(bus_spec, tmp_path):  # noqa: F811
    # A hold longer than the heartbeat period, so the next heartbeat names the cause.
    ct_args = [*trial_clock(bus_spec, "controller"), *fk.TOLERANT_CONTROLLER, "--set", "bus_error_hold_periods=150"]
    with hil(bus_spec, tmp_path, controller_args=ct_args) as h, bus_spec.open() as probe:
        watch = fk.BusWatch(h.monitor)
        running = watch.wait_for("ControllerCommand", lambda c: not c.signals["ControllerFault"]
                                 and int(c.signals["RequestedMode"]) != Mode.PASSIVE,
                                 timeout_s=STARTUP_TIMEOUT_S, check=h.check_children)
        assert running is not None, "controller never in RUN"
        watch.clear()
        try:
            h.monitor.send(can.Message(arbitration_id=0x40, is_error_frame=True, data=bytes(8)))  # BUSOFF
        except can.CanError as exc:
            pytest.skip(f"{bus_spec.kind}: the bus refuses to send an error frame ({exc}); "
                        f"covered in-process by test_error_frame_degrades_the_next_step")
        delivered: list[float] = []  # bus stamps of the error frame at another bus end

        def read_probe() -> None:
            msg = probe.recv(timeout=0.0)
            while msg is not None:
                if msg.is_error_frame:
                    delivered.append(float(msg.timestamp))
                msg = probe.recv(timeout=0.0)
        fault = watch.wait_for("ControllerCommand", fk.faulted_passive, timeout_s=fk.HANG_BOUND_S,
                               check=read_probe)
        hb = None if fault is None else watch.wait_for(
            "ControllerHeartbeat", lambda f: True, timeout_s=fk.HANG_BOUND_S, after=fault.rx_s)
        read_probe()
        h.check_children()
    if not delivered and fault is None:
        pytest.skip(f"{bus_spec.kind}: the transport did not deliver the error frame to another bus end; "
                    f"covered in-process by test_error_frame_degrades_the_next_step")
    assert fault is not None, "error frame delivered but the controller did not degrade"
    bits = ControllerFaultBits(int(hb.signals["FaultBits"])) if hb is not None else None
    if delivered:
        # Commands that went on the bus after the error frame, before the degraded one: how
        # long the controller took to read it (transport delay + its next tick), in periods.
        late = [c for c in watch.of("ControllerCommand") if delivered[0] < c.bus_s < fault.bus_s]
        print(f"{bus_spec.kind}: error frame on the bus; {len(late)} command(s) after it before the first "
              f"PASSIVE + fault one, {(fault.bus_s - delivered[0]) * 1e3:.2f} ms bus time; next heartbeat "
              f"FaultBits {bits!r}")
        # RELIABILITY.md test 5 (degrade within one period) is the in-process test's; over a
        # bus the frame also has to reach the controller: the command in flight plus what
        # the transport's delay lets through.
        limit = IN_FLIGHT_COMMANDS + TRANSPORT_PERIODS
        assert len(late) <= limit, f"{len(late)} commands after the error frame before the fault (limit {limit})"
    assert bits is not None and bits & ControllerFaultBits.BUS_ERROR


# --- 6: fuzz -------------------------------------------------------------------------------------

def _fuzz_counters_reached(log_path, keys) -> dict[str, int]:
    counters = fk.codec_counters(fk.stop_fields(log_path))
    missing = [k for k in keys if counters.get(k, 0) == 0]
    assert not missing, f"{log_path.name}: no {missing} counted: the fuzz did not reach it ({counters})"
    return counters


@pytest.mark.slow
def test_fuzz_applies_no_forged_frame(bus_spec, tmp_path):  # noqa: F811
    with hil(bus_spec, tmp_path, firmware_args=[*trial_clock(bus_spec, "firmware"), "--log-npz", "fw.npz"]) as h:
        watch = fk.BusWatch(h.monitor)
        # No error frames: each is 100 ms of PASSIVE.
        run = fk.fuzz_run(h, watch, fuzz_frames(bus_spec, FUZZ_FRAMES), seed=6)
        codes = h.stop()
    assert codes == {"controller": 0, "firmware": 0}
    verdict = fk.fuzz_verdict(dict(np.load(tmp_path / "fw.npz")), watch)
    # unlatched_share: how much of the run a forged command could have been applied in
    # (load-dependent: a flood that starves the loops is answered with PASSIVE, correctly);
    # the controller-side check (PlantStep markers) does not depend on it.
    print(f"{bus_spec.kind}: {sum(run.sent.values())} frames at {run.rate_per_s:.0f}/s {run.sent}; "
          f"refused {run.refused}; {verdict.line()}; ECU unlatched in {run.unlatched_share * 100:.0f} % of "
          f"the statuses during the fuzz")
    assert verdict.passed, verdict.line()
    assert verdict.commands_seen > 0
    keys = ("wrong_crc", "wrong_dlc", "unknown_id", "out_of_range", "remote_frame")
    fw = _fuzz_counters_reached(tmp_path / "firmware.log", keys)
    ct = _fuzz_counters_reached(tmp_path / "controller.log", keys)
    print(f"{bus_spec.kind}: firmware codec {fw}; controller codec {ct}")


@pytest.mark.slow
def test_fuzz_keeps_memory_flat(bus_spec, tmp_path):  # noqa: F811
    with hil(bus_spec, tmp_path) as h:  # no npz log: it grows by design
        watch = fk.BusWatch(h.monitor)
        frames, warmup = fuzz_frames(bus_spec, FUZZ_FRAMES), fuzz_frames(bus_spec, FUZZ_WARMUP_FRAMES)
        run = fk.fuzz_run(h, watch, frames, seed=7, warmup=warmup, error_share=0.0005)
        codes = h.stop()
    assert codes == {"controller": 0, "firmware": 0}
    print(f"{bus_spec.kind}: {frames} frames (after {warmup} warm-up) incl. "
          f"{run.sent['error']} error frames, refused {run.refused}: {'; '.join(run.rss_lines())}")
    for name, before in run.rss_before_kib.items():
        assert before > 0
        assert run.rss_after_kib[name] - before < RSS_GROWTH_LIMIT_KIB, name
