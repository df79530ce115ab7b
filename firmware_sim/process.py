"""``sbds-firmware``: the rig + actuator ECU + physics as one process on the CAN bus.

Two clocks (SYSTEM.md):

- ``lockstep`` (default for tests and campaigns): the plant is time master
  (:class:`LockstepPlant`). Each control period it sends the SensorFrame of period k and
  advances only when the command for k arrives. The ECU's watchdog and the E2E checks run
  on the plant's clock there, so a slow or descheduled controller changes nothing; one
  that leaves a sample unanswered for :data:`LOCKSTEP_LOST_S` of wall time is gone: the
  ECU trips to PASSIVE and the plant goes on at wall-clock pace until a controller answers.
- ``realtime``: the plant runs at wall-clock speed; SensorFrames go out every 1 ms and the
  latest valid command applies; the watchdog runs on the wall clock (50 ms command
  timeout -> PASSIVE latched).

Rig mode (``--rig-port`` and/or ``--daq-port``): the process is the rig as an instrument
(SYSTEM.md): the exciter's SCPI server and the DAQ's block server on ``--rig-host``
(127.0.0.1), their bound ports printed on stdout as one line ``rig=HOST:PORT daq=HOST:PORT``.
The rig waits IDLE with the plant at rest, still sending SensorFrames (the controller sees
a VALID stream), idle periods paced at wall-clock speed; START plays the uploaded drive in
the chosen clock and streams DAQ blocks as a new test (in lockstep PlantStep restarts at 0,
see :class:`LockstepPlant`); the drive's end is DONE. It runs until SIGTERM.

``--load-box DUTY``: no controller; the ECU holds ENERGY at a fixed duty (the study's
load-resistance box) and ignores the bus, so in lockstep the plant runs free, as fast as
it can; the same plant and actuator code as with a controller.
"""

from __future__ import annotations

if __name__ == "__main__":
    from runtime.lean_start import keep_asammdf_out

    keep_asammdf_out()  # before anything imports can

import argparse
import array
import contextlib
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from firmware_sim.actuator.datasheet import load_datasheet
from firmware_sim.exciter import Exciter
from firmware_sim.instruments import RigStation
from firmware_sim.physics.parameters import load_parameters
from firmware_sim.physics.roads import RoadSpec, generate_road, load_time_history
from firmware_sim.sensors import Sensors
from firmware_sim.simulator import MAX_PREVIEW_S, FirmwareSim
from protocols.can_codec import Codec
from protocols.e2e import E2EConfig, E2EState
from protocols.errors import ConfigError
from protocols.value_tables import Mode
from runtime.bus import add_bus_arguments, open_bus
from runtime.cli import (ArgumentParser, StopFlag, add_debug_argument, add_parent_watch_argument, run_main,
                         stop_on_signals, watch_parent)
from runtime.logfmt import get_logger, install_logging
from runtime.realtime import FIRMWARE_FIFO_PRIORITY, realtime_setup, startup_heap_frozen

#: ActuatorStatus period [s] (DBC cycle time).
STATUS_PERIOD_S = 0.01
#: SensorFrame period in real time [s] (DBC cycle time).
SENSOR_PERIOD_S = 0.001
#: Real time: a rig with a preview sends its RoadPreview with every this many samples
#: (its DBC cycle time, 2 ms: at 1 ms it would take the bus past half its bitrate at 1 kHz).
PREVIEW_EVERY = 2
#: Lockstep: a controller that leaves a sample of a running plant unanswered this long
#: (wall clock) is gone, not slow: the ECU trips to PASSIVE [s] (assumed: far beyond what
#: a loaded machine delays a process, short enough that a lost controller does not stall
#: a campaign; the fault trials set it tight with --lockstep-lost-ms).
LOCKSTEP_LOST_S = 2.0
#: Lockstep without a rig: how long the first sample waits for a controller to announce
#: itself (its heartbeat), so that the run starts with the controller listening [s]
#: (assumed: a cold Python start on a loaded machine).
LOCKSTEP_STARTUP_S = 30.0
#: Smallest plant step ``--dt-s`` takes [s] (assumed: the road generator's 1 MHz limit;
#: the default 1e-4 s is the physics' own, firmware_sim.physics.timedomain.DEFAULT_DT_S).
MIN_DT_S = 1e-6

log = get_logger("firmware")


def _road(args: argparse.Namespace) -> np.ndarray:
    if args.road_file:
        return load_time_history(args.road_file, rate_hz=1.0 / args.dt_s).zr_m
    spec = RoadSpec(road_class=args.road, speed_kmh=args.speed_kmh, duration_s=args.road_duration_s,
                    rate_hz=1.0 / args.dt_s, seed=args.seed)
    return generate_road(spec).zr_m


def build_sim(args: argparse.Namespace) -> FirmwareSim:
    """The rig of the command line (parameters, road, sensors)."""
    params = load_parameters(args.params)
    sensors = Sensors(rate_hz=1.0 / SENSOR_PERIOD_S, seed=args.seed, noise=not args.no_noise)
    # In rig mode the exciter loads the drive on START; until then the plant rests at zr = 0.
    road = np.zeros(2) if rig_mode(args) else _road(args)
    # The ECU's trip limits: the datasheet's, or the bench's own (a prototype protected lower).
    limits = {k: v for k, v in (("max_current_a", args.max_current_a),
                                ("max_dc_link_voltage_v", args.max_dc_link_v)) if v is not None}
    datasheet = load_datasheet().replace(**limits)
    return FirmwareSim(road, params=params, configuration=args.suspension, dt_s=args.dt_s,
                       repeat=not args.once, sensors=sensors, log=bool(args.log_npz), soc0=args.soc,
                       command_timeout_s=args.command_timeout_ms / 1000.0, datasheet=datasheet,
                       preview_s=args.preview_s)


def rig_mode(args: argparse.Namespace) -> bool:
    """True when the rig's instrument servers are asked for."""
    return getattr(args, "rig_port", None) is not None or getattr(args, "daq_port", None) is not None


def apply_load_box(sim: FirmwareSim, duty: float) -> None:
    """ENERGY at a fixed duty, set locally: the load-resistance box instead of a controller."""
    sim.actuator.command(Mode.ENERGY, duty)


class FirmwareLink:
    """The firmware's CAN side: decode commands into the ECU, send sensors and status.

    With ``load_box_duty`` set the ECU takes no commands: received frames are read and
    discarded (so no queue grows) and the watchdog is not run.
    """

    def __init__(self, sim: FirmwareSim, bus: Any, codec: Codec | None = None,
                 load_box_duty: float | None = None) -> None:
        self.sim = sim
        self.bus = bus
        self.codec = codec or Codec(receives=("ControllerCommand", "ControllerHeartbeat"))
        self.last_command_step: int | None = None
        self.commands = 0
        self.load_box_duty = load_box_duty
        #: Real time: when the SensorFrame of each 16-bit PlantStep last went out [s, wall
        #: clock]; the ECU times a command from the sample it answers (firmware_sim.ecu).
        self.sent_s = array.array("d", [-math.inf]) * 0x10000  # preallocated: no growth
        self.realtime = False
        #: Benchmarks (``--latency-npz``): for the first command answering each SensorFrame,
        #: pairs of (its bus stamp, bus stamp minus the frame's send time) on the wall clock
        #: [s]: the sensor-to-command latency; None: not recorded.
        self.latency: array.array | None = None
        self.sensors_sent = 0
        self.previews_sent = 0
        self.status_sent = 0
        #: Authentic ControllerHeartbeats received (a lockstep controller announces itself so).
        self.heartbeats = 0
        self._first_command_pending = False
        self._latency_step = -1
        self._epoch_offset_s = time.time() - time.monotonic()

    def start(self) -> None:
        """Start the receive streams' clocks now (start-up time is not a silent bus)."""
        self.codec.reset_receivers(self.codec.clock(), ("ControllerCommand", "ControllerHeartbeat"))

    def new_test(self, seed: np.random.SeedSequence) -> None:
        """A test begins: the rig from its defined state (:meth:`FirmwareSim.new_test`,
        the sensors seeded with ``seed``).

        The command stream's E2E check starts again with the test's first command (its
        answer to the test's first sample, :meth:`drain`), so what came before (another
        controller's counters, late answers to idle samples still queued) cannot decide
        when this test's commands count; a load box takes the actuator again.
        """
        self.sim.new_test(seed)
        self._first_command_pending = True
        if self.load_box_duty is not None:
            apply_load_box(self.sim, self.load_box_duty)

    def wait_for_controller(self, timeout_s: float, stop: StopFlag) -> bool:
        """Receive until a controller's heartbeat came (at most ``timeout_s``): whether one did."""
        deadline = time.monotonic() + timeout_s
        while not self.heartbeats and not stop.requested and time.monotonic() < deadline:
            self.drain(min(0.05, deadline - time.monotonic()), expect_step=-1)
        return self.heartbeats > 0

    def controller_lost(self, waited_s: float) -> None:
        """Lockstep: no answer to a sample for ``waited_s`` of wall time: fail safe at once."""
        ecu = self.sim.ecu
        if ecu.latched:
            return
        ecu.trip(ecu.clock())
        log.warning("watchdog", mode="PASSIVE", latched=True, plant_time_s=round(self.sim.time_s, 4),
                    silent_ms=round(waited_s * 1e3, 2), reason="no answer")

    def drain(self, timeout_s: float, expect_step: int | None = None) -> bool:
        """Receive frames until ``timeout_s`` passes or a command arrives.

        Without ``expect_step`` (real time) it returns True at the first applied command.
        With ``expect_step`` (lockstep) only the command answering that PlantStep counts:
        it returns True when that command arrived authentic, applied or not (while the ECU
        is latched the controller's answer still ends the wait, so a latch never stalls
        the plant); other commands feed the E2E check but do not act on the plant.
        """
        deadline = time.monotonic() + max(timeout_s, 0.0)
        if self.load_box_duty is not None:
            while self.bus.recv(timeout=max(deadline - time.monotonic(), 0.0)) is not None:
                if time.monotonic() >= deadline:
                    break
            return False
        got = False
        while True:
            remaining = deadline - time.monotonic()
            msg = self.bus.recv(timeout=max(remaining, 0.0)) if remaining > 0 else self.bus.recv(timeout=0.0)
            if msg is None:
                break
            frame = self.codec.decode(msg)
            if frame is not None and frame.name == "ControllerHeartbeat" and frame.signals:
                self.heartbeats += 1
            if frame is None or frame.name != "ControllerCommand":
                continue
            if (expect_step is not None and frame.signals
                    and int(frame.signals.get("PlantStep", -1)) != expect_step):
                continue
            if self._first_command_pending and frame.signals:
                # A test's first command: its stream's check starts from it, afresh.
                self._first_command_pending = False
                self.codec.reset_receivers(self.codec.clock(), ("ControllerCommand",))
                frame = self.codec.decode(msg)
                if frame is None:
                    continue
            was_latched = self.sim.ecu.latched
            answered = None
            if self.realtime and frame.signals:
                step = int(frame.signals["PlantStep"]) & 0xFFFF
                answered = self.sent_s[step]
                if self.latency is not None and step != self._latency_step and math.isfinite(answered):
                    self._latency_step = step
                    self.latency.append(msg.timestamp)
                    self.latency.append(msg.timestamp - (answered + self._epoch_offset_s))
            if self.sim.ecu.on_command(frame, answered_s=answered):
                if was_latched:
                    log.info("unlatch", plant_time_s=round(self.sim.time_s, 4),
                             counter=int(msg.data[1] & 0x0F), plant_step=int(frame.signals["PlantStep"]))
                self.commands += 1
                self.last_command_step = int(frame.signals["PlantStep"])
                got = True
                break
            if frame.state is not E2EState.VALID:
                self.sim.ecu.on_stream_invalid()
            if expect_step is not None and frame.signals:
                got = True  # the answer came; the ECU decided not to apply it
                break
        for name, result in self.codec.poll().items():
            if name == "ControllerCommand" and result.state is not E2EState.VALID:
                self.sim.ecu.on_stream_invalid()
        if self.sim.ecu.tick():
            ecu = self.sim.ecu
            silent = ecu.last_valid_s
            log.warning("watchdog", mode="PASSIVE", latched=True, plant_time_s=round(self.sim.time_s, 4),
                        silent_ms=round((ecu.passive_since_s - silent) * 1e3, 2) if silent is not None else "n/a")
        return got

    def send_sensors(self, plant_step: int) -> None:
        """Sample the sensors and send the frames of ``plant_step``: its RoadPreview (a rig
        with a preview; in real time every :data:`PREVIEW_EVERY` samples), AbsorberFrame
        and SensorFrame."""
        frames = self.sim.sensor_frames(plant_step, with_preview=not self.realtime or plant_step % PREVIEW_EVERY == 0)
        if "RoadPreview" in frames:
            self.bus.send(self.codec.encode("RoadPreview", frames["RoadPreview"], saturate=True))
            self.previews_sent += 1
        absorber = self.codec.encode("AbsorberFrame", frames["AbsorberFrame"], saturate=True)
        sensor = self.codec.encode("SensorFrame", frames["SensorFrame"], saturate=True)
        # The AbsorberFrame first: the SensorFrame is what a controller answers, and by
        # then the rest of the sample is there.
        self.bus.send(absorber)
        if self.realtime:  # lockstep times the pending request instead (a clock read saved)
            # Stamped before the send: stamped after, a firmware preempted between the two
            # could stamp its sample later than the controller's answer reached the bus.
            self.sent_s[plant_step & 0xFFFF] = time.monotonic()
        self.bus.send(sensor)
        self.sensors_sent += 1

    def send_status(self) -> None:
        self.bus.send(self.codec.encode("ActuatorStatus", self.sim.status_signals(self.codec.counters),
                                        saturate=True))
        self.status_sent += 1


def _more(sim: FirmwareSim, run_s: float, station: RigStation | None) -> bool:
    # A rig serves drive after drive until SIGTERM; a plain run ends with its road or run_s.
    return station is not None or (sim.time_s < run_s and not sim.finished)


#: PlantSteps an idle or holding rig does not send: a drive's first sample (PlantStep 0)
#: must read as a new run to the controller, never as the one after the sample before it
#: (0xFFFF) nor as that sample again (0).
_RESERVED_IDLE_STEPS = (0x0000, 0xFFFF)


class LockstepPlant:
    """The firmware's side of one lockstep period, written once: sample k out, command k
    in, the plant advances one period.

    The daemon waits for each command (:func:`run_lockstep`); the one-process reference
    loop (``bench.reference_loop``) calls the same three steps with the controller's
    answer already on its in-process bus. The ECU's watchdog and the command stream's
    E2E checks run on :meth:`clock` (the plant's clock: periods since the start), so what
    happens in a period depends only on the frames of that period.

    With a ``station`` (rig mode) the period plays the exciter's drive and streams the
    DAQ. A START does not play at once: the rig holds (samples of the plant at rest, no
    step) until a controller has answered one (:meth:`begin_test`); then the test begins
    from its defined state (:meth:`FirmwareLink.new_test`) and PlantStep restarts at 0,
    which the controller takes for a new plant run. Idle and held samples never carry
    PlantStep 0 or 0xFFFF, so the restart is unambiguous.

    Parameters
    ----------
    link : FirmwareLink
    period_s : float
        Control period [s].
    station : RigStation, optional
        The rig's exciter and servers.
    """

    def __init__(self, link: FirmwareLink, period_s: float, station: RigStation | None = None) -> None:
        self.link = link
        self.sim = link.sim
        self.station = station
        self.period_s = period_s
        self.steps = max(1, round(period_s / self.sim.dt_s))
        self.status_every = max(1, round(STATUS_PERIOD_S / period_s))
        #: Period of the plant run (PlantStep: its low 16 bits).
        self.k = 0
        #: Periods since the start: the plant's clock (:meth:`clock`).
        self.periods = 0
        #: Rig mode: the drive STARTed plays (a test began, :meth:`begin_test`).
        self.begun = False
        self._starts = station.starts if station is not None else 0
        link.codec.clock = self.clock
        self.sim.ecu.clock = self.clock
        link.start()  # the receive streams' clocks, now on the plant's

    def clock(self) -> float:
        """The plant's clock [s]: one period per period run, whatever the wall clock did."""
        return self.periods * self.period_s

    @property
    def plant_step(self) -> int:
        """The PlantStep of this period's sample (and of the command it waits for)."""
        return self.k & 0xFFFF

    @property
    def running(self) -> bool:
        """True when the plant moves this period (a plain run, or a drive playing)."""
        return self.station is None or (self.begun and self.station.running)

    @property
    def holding(self) -> bool:
        """Rig mode: a drive was STARTed and waits for a controller to answer (:meth:`begin_test`)."""
        return self.station is not None and self.station.running and not self.begun

    def send_sample(self) -> None:
        """Sample the sensors and send this period's frames (and the status every 10 ms)."""
        self.link.send_sensors(self.k)
        if self.k % self.status_every == 0:
            self.link.send_status()

    def take_command(self, timeout_s: float) -> bool:
        """Receive until the command answering this period's sample came (at most ``timeout_s``)."""
        if self.link.load_box_duty is not None:
            self.link.drain(timeout_s)
            return False
        return self.link.drain(timeout_s, expect_step=self.plant_step)

    def begin_test(self) -> None:
        """The STARTed drive plays from the next period on, as a new test from PlantStep 0."""
        assert self.station is not None
        self.link.new_test(self.station.exciter.test_seed)
        self.begun = True
        self.k = 0

    def advance(self) -> int:
        """End the period: the plant advances one period (or the rig plays it, unless it
        holds); returns the plant steps run."""
        if self.station is None:
            ran = self.sim.advance(self.steps)
        else:
            ran = self.station.period(self.steps if self.running else 0)
            if self.station.starts != self._starts or not self.station.running:
                self._starts = self.station.starts
                self.begun = False  # a new START holds; a drive that ended or stopped idles
        self.periods += 1
        self.k += 1
        if not self.running:
            while self.k & 0xFFFF in _RESERVED_IDLE_STEPS:
                self.k += 1
        return ran


def run_lockstep(link: FirmwareLink, period_s: float, run_s: float, stop: StopFlag,
                 station: RigStation | None = None, lost_s: float = LOCKSTEP_LOST_S) -> None:
    """Plant as time master: sample k -> wait for command k -> advance one period.

    While the plant runs each command is waited for up to ``lost_s`` of wall time; past it
    the controller is gone: the ECU trips and the plant goes on at wall-clock pace
    (waiting a period for each command) until a controller answers again. Idle rig
    periods wait up to the command timeout and are paced at wall-clock speed; a STARTed
    drive holds until a controller answered a held sample (at most
    :data:`LOCKSTEP_STARTUP_S`; then it plays without one). Without a rig the
    first sample waits until a controller announced itself (:data:`LOCKSTEP_STARTUP_S`),
    so that it is there to hear it. With a load box nothing is awaited.
    """
    plant = LockstepPlant(link, period_s, station)
    if link.load_box_duty is not None:
        lost = False
    elif station is None:
        lost = not link.wait_for_controller(LOCKSTEP_STARTUP_S, stop)
    else:
        lost = False  # a rig idles first; each drive begins once a controller answers
    hold_since: float | None = None
    while not stop.requested and _more(link.sim, run_s, station):
        period_start = time.monotonic()
        plant.send_sample()
        if link.load_box_duty is not None:
            plant.take_command(0.0)
            answered = True
        elif plant.holding:
            answered = plant.take_command(lost_s)  # the plant stands: waiting costs nothing
        elif lost:
            answered = plant.take_command(period_s)  # at wall-clock pace; back when it answers
            lost = not answered
        elif plant.running:
            answered = plant.take_command(lost_s)
            if not answered and not stop.requested:
                link.controller_lost(time.monotonic() - period_start)
                lost = True
        else:
            # Idle: a slow controller gets the command timeout (its answers are not late at
            # a drive's START); a silent one leaves the rig at wall-clock pace, where the
            # watchdog, on the plant's clock, trips as soon as in real time.
            answered = plant.take_command(link.sim.ecu.command_timeout_s)
            lost = not answered
        ran = plant.advance()
        if plant.holding:
            # A STARTed drive plays once a controller answers (it then hears its first sample).
            hold_since = period_start if hold_since is None else hold_since
            if answered or period_start - hold_since >= LOCKSTEP_STARTUP_S:
                plant.begin_test()
                lost, hold_since = not answered, None
        if not ran and station is not None:
            while not stop.requested and time.monotonic() < period_start + period_s:
                link.drain(period_start + period_s - time.monotonic())


def run_realtime(link: FirmwareLink, run_s: float, stop: StopFlag, station: RigStation | None = None) -> None:
    """Plant at wall-clock speed on absolute deadlines; sensors every 1 ms.

    At each deadline the sensors sample and their frame goes out at once, then the plant
    advances one period in the slack before the next deadline: a sensor frame leaves
    when its sample is due, not whenever the plant's compute happens to finish (the
    controller aligns its ticks to these arrivals, so their jitter is its latency).

    With a ``station`` (rig mode) each period plays the exciter's drive (when running) and
    streams the DAQ.
    """
    sim = link.sim
    link.realtime = True
    steps = max(1, int(round(SENSOR_PERIOD_S / sim.dt_s)))
    status_every = int(round(STATUS_PERIOD_S / SENSOR_PERIOD_S))
    start = time.monotonic()
    k = 0
    while not stop.requested and _more(sim, run_s, station):
        link.send_sensors(k)
        link.drain(0.0)
        if k % status_every == 0:
            link.send_status()  # after the drain: the mode of the latest command
        if station is None:
            sim.advance(steps)
        else:
            starts = station.starts
            station.period(steps)
            if station.starts != starts:
                link.new_test(station.exciter.test_seed)
        k += 1
        deadline = start + k * SENSOR_PERIOD_S
        now = time.monotonic()
        if now < deadline:
            # One wake-up per period: a command that comes meanwhile waits in the socket
            # and is read right after the deadline's SensorFrame, before the advance that
            # is the first to use it. Waking for each command too doubled the wake-ups,
            # and on a VM every wake-up from idle starts on cold caches.
            time.sleep(deadline - now)
        else:
            # Missed periods are skipped, not caught up: the plant keeps real time.
            k = max(k, int((now - start) / SENSOR_PERIOD_S))


def build_parser() -> argparse.ArgumentParser:
    """The ``sbds-firmware`` argument parser."""
    p = ArgumentParser(prog="sbds-firmware", description="actuator ECU + plant + rig on the CAN bus")
    add_bus_arguments(p)
    p.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime")
    p.add_argument("--rate-hz", type=float, default=500.0, help="control rate (lockstep period) [Hz]")
    p.add_argument("--suspension", choices=("sbds", "original"), default="sbds", help="SBDS fitted or removed")
    p.add_argument("--params", metavar="TOML", help="suspension parameters (default: shipped)")
    p.add_argument("--road", default="E", choices=tuple("ABCDEFGH"))
    p.add_argument("--speed-kmh", type=float, default=40.0)
    p.add_argument("--road-duration-s", type=float, default=20.0, help="length of the road before it repeats")
    p.add_argument("--road-file", help="displacement time history (CSV t_s,zr_m or .npy) instead of a road class")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--once", action="store_true", help="stop at the end of the road instead of repeating it")
    p.add_argument("--run-s", type=float, default=float("inf"), help="plant time to run [s] (default: forever)")
    p.add_argument("--dt-s", type=float, default=1e-4, help="plant step [s]")
    p.add_argument("--soc", type=float, default=0.5, help="initial storage state of charge")
    p.add_argument("--no-noise", action="store_true", help="ideal sensors (quantisation only)")
    p.add_argument("--command-timeout-ms", type=float, default=50.0)
    p.add_argument("--preview-s", type=float, default=0.0, metavar="S",
                   help="the rig's road preview: send the road height this far ahead (RoadPreview; default 0: none)")
    p.add_argument("--max-current-a", type=float, metavar="A",
                   help="the ECU's over-current trip limit (default: the datasheet's max_current_a)")
    p.add_argument("--max-dc-link-v", type=float, metavar="V",
                   help="the ECU's over-voltage trip limit (default: the datasheet's max_dc_link_voltage_v)")
    p.add_argument("--lockstep-lost-ms", type=float, default=LOCKSTEP_LOST_S * 1000.0,
                   help="lockstep: a command not come after this much wall time means the controller is gone")
    p.add_argument("--no-data-timeout-s", type=float, default=E2EConfig().no_data_timeout_s,
                   help="E2E: silence after which a receive stream counts NO_NEW_DATA [s]")
    p.add_argument("--log-npz", metavar="FILE", help="write the per-step channels here at exit")
    p.add_argument("--realtime-setup", action="store_true",
                   help="real time: try SCHED_FIFO (below the controller's priority) and gc.freeze")
    p.add_argument("--latency-npz", metavar="FILE",
                   help="real time: write each command's sensor-to-command latency and the frame counts here at exit")
    rig = p.add_argument_group("rig mode", "the exciter and the DAQ as TCP instruments (SYSTEM.md)")
    rig.add_argument("--rig-port", type=int, metavar="N", help="exciter SCPI server port (0: a free port)")
    rig.add_argument("--daq-port", type=int, metavar="N", help="DAQ block server port (0: a free port)")
    rig.add_argument("--rig-host", default="127.0.0.1", help="address both servers bind (default 127.0.0.1)")
    rig.add_argument("--buffer-noise", action="store_true", help="sensor noise on the buffer bench's channels")
    p.add_argument("--load-box", type=float, metavar="DUTY",
                   help="no controller: ENERGY at this fixed duty in [0, 1] (load-resistance box)")
    add_parent_watch_argument(p)
    add_debug_argument(p)
    return p


def _check(args: argparse.Namespace) -> None:
    if not 50 <= args.rate_hz <= 1000:
        raise ConfigError(f"--rate-hz {args.rate_hz}; allowed: 50..1000 Hz")
    if not 0 < args.speed_kmh <= 150:
        raise ConfigError(f"--speed-kmh {args.speed_kmh}; allowed: (0, 150]")
    for flag, value in (("--max-current-a", args.max_current_a), ("--max-dc-link-v", args.max_dc_link_v)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise ConfigError(f"{flag} {value}; allowed: a finite number > 0")
    if not 0 < args.command_timeout_ms <= 10000:
        raise ConfigError(f"--command-timeout-ms {args.command_timeout_ms}; allowed: (0, 10000]")
    if not 0 < args.lockstep_lost_ms <= 60000:
        raise ConfigError(f"--lockstep-lost-ms {args.lockstep_lost_ms}; allowed: (0, 60000]")
    if not 0 < args.no_data_timeout_s <= 60:
        raise ConfigError(f"--no-data-timeout-s {args.no_data_timeout_s}; allowed: (0, 60]")
    if not 0 <= args.soc <= 1:
        raise ConfigError(f"--soc {args.soc}; allowed: [0, 1]")
    if not 0 <= args.preview_s <= MAX_PREVIEW_S:
        raise ConfigError(f"--preview-s {args.preview_s}; allowed: 0 (none) .. {MAX_PREVIEW_S:g} s")
    if not args.run_s > 0:
        raise ConfigError(f"--run-s {args.run_s}; allowed: > 0")
    if not MIN_DT_S <= args.dt_s <= SENSOR_PERIOD_S:
        raise ConfigError(f"--dt-s {args.dt_s}; allowed: [{MIN_DT_S:g}, {SENSOR_PERIOD_S:g}] s "
                          f"(at most the sensor period)")
    if not 0 < args.road_duration_s < math.inf:
        raise ConfigError(f"--road-duration-s {args.road_duration_s}; allowed: a finite number > 0 s")
    if args.seed < 0:
        raise ConfigError(f"--seed {args.seed}; allowed: an integer >= 0")
    if args.load_box is not None and not 0 <= args.load_box <= 1:
        raise ConfigError(f"--load-box {args.load_box}; allowed: a duty in [0, 1]")
    for flag, port in (("--rig-port", args.rig_port), ("--daq-port", args.daq_port)):
        if port is not None and not 0 <= port <= 65535:
            raise ConfigError(f"{flag} {port}; allowed: 0..65535 (0: a free port)")


def build_station(args: argparse.Namespace, sim: FirmwareSim) -> RigStation:
    """The rig's exciter and servers of the command line (not started)."""
    exciter = Exciter(sim, buffer_noise=args.buffer_noise, seed=args.seed)
    # Lockstep: the plant is time master and may wait for a slow bench; real time must not.
    overflow = "block" if args.clock == "lockstep" else "drop"
    return RigStation(exciter, host=args.rig_host, rig_port=args.rig_port, daq_port=args.daq_port,
                      daq_overflow=overflow)


def compile_kernel() -> float:
    """Compile the kernel entry points the daemon runs now (numba caches them on disk after
    the first time): on a fresh install a first call in the middle of a drive stalled the
    rig link past its reply timeout for the seconds of the compile. Only the rig step and
    its measurement: the buffer bench is plain Python, and the forced-plant and circuit-only
    entry points serve the theory tools, which compile them in their own processes. Returns
    the seconds."""
    t0 = time.monotonic()
    FirmwareSim(np.zeros(4), log=False, repeat=False).advance(2)  # advance_rig, measure
    return time.monotonic() - t0


def _body(args: argparse.Namespace) -> int:
    install_logging(log.proc)
    _check(args)
    sim = build_sim(args)
    if args.load_box is not None:
        apply_load_box(sim, args.load_box)
    with stop_on_signals() as stop:
        if args.exit_with_parent:
            watch_parent(stop)
        if args.realtime_setup and args.clock == "realtime":
            # No mlockall: the per-step log may grow for the whole run.
            for line in realtime_setup(fifo_priority=FIRMWARE_FIFO_PRIORITY, lock_memory=False).lines():
                log.info("realtime_setup", detail=line)
        station = build_station(args, sim) if rig_mode(args) else None
        with open_bus(args) as bus:
            # After the bus opened (a bad bus flag is one line, not a 7 s compile first),
            # before the rig servers start (a bench must not wait through it mid-drive).
            compile_s = compile_kernel()
            if compile_s > 1.0:
                log.info("kernel_compiled", seconds=round(compile_s, 2))
            with station or contextlib.nullcontext():
                _serve(args, sim, bus, station, stop)
    return 0


def _serve(args: argparse.Namespace, sim: FirmwareSim, bus: Any, station: RigStation | None,
           stop: StopFlag) -> None:
    """Run the link on an open bus (and the started rig servers) until the run ends."""
    codec = Codec(receives=("ControllerCommand", "ControllerHeartbeat"),
                  e2e_config=E2EConfig(no_data_timeout_s=args.no_data_timeout_s))
    link = FirmwareLink(sim, bus, codec, load_box_duty=args.load_box)
    if args.latency_npz:
        link.latency = array.array("d")
    link.start()
    if station is not None:
        print(station.ports_line(), flush=True)
    log.info("start", clock=args.clock, suspension=args.suspension, rate_hz=args.rate_hz,
             bus=f"{bus.channel_info}", rig=station.ports_line() if station else "off",
             load_box=args.load_box if args.load_box is not None else "off")
    run_start = time.monotonic()
    try:
        with startup_heap_frozen():
            if args.clock == "lockstep":
                run_lockstep(link, 1.0 / args.rate_hz, args.run_s, stop, station,
                             args.lockstep_lost_ms / 1000.0)
            else:
                run_realtime(link, args.run_s, stop, station)
    finally:
        # Fail safe on the way out too.
        sim.ecu.trip(time.monotonic(), timeout=False)
        if args.log_npz and sim.log is not None:
            path = Path(args.log_npz)
            tmp = path.with_suffix(".tmp.npz")
            np.savez(tmp, **sim.log.arrays(), counters=np.array([sim.ecu.counters.applied,
                                                                  sim.ecu.counters.rejected,
                                                                  sim.ecu.counters.timeouts]))
            tmp.replace(path)
        if args.latency_npz and link.latency is not None:
            pairs = np.frombuffer(link.latency, dtype=float).reshape(-1, 2)
            np.savez(args.latency_npz, stamp_s=pairs[:, 0], latency_s=pairs[:, 1],
                     sensors_sent=link.sensors_sent, previews_sent=link.previews_sent, status_sent=link.status_sent,
                     commands=link.commands,
                     run_wall_s=time.monotonic() - run_start)
        log.info("stop", plant_time_s=round(sim.time_s, 4), commands=link.commands,
                 rejected=sim.ecu.counters.rejected, refused=sim.ecu.counters.refused,
                 stale=sim.ecu.counters.stale,
                 timeouts=sim.ecu.counters.timeouts, power_trips=sim.ecu.counters.power_trips,
                 power_faults=sim.ecu.faults.name or "NONE", codec=dict(link.codec.counters))


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``sbds-firmware``."""
    return run_main(_body, build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
