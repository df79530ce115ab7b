"""``sbds-controller``: the controller daemon on the CAN bus.

Real time: one :meth:`~controller.core.ControlCore.step` per tick of a
:class:`~controller.scheduler.LoopScheduler` on absolute deadlines, with the latest
sensor frame. Lockstep (:class:`LockstepController`): one step per SensorFrame,
answering its PlantStep, on the plant's clock; when no frame comes for
:data:`LOCKSTEP_GRACE_S` the core steps once per period of wall time, so a vanished plant
is a SENSOR_TIMEOUT within ``sensor_timeout_periods`` and the commands turn PASSIVE.

SIGTERM/SIGINT: the core is told to stop, a PASSIVE command goes out, exit code 0.
"""

from __future__ import annotations

if __name__ == "__main__":
    from runtime.lean_start import keep_asammdf_out

    keep_asammdf_out()  # before anything imports can

import argparse
import array
import gc
import math
import os
import sys
import time
import tomllib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import can
import numpy as np

from controller.config import CLOCKS, ControllerConfig, load_config
from controller.core import CommandOut, ControlCore, StepInputs
from controller.estimator import SensorSample
from controller.laws import LAW_NAMES
from controller.modes import ActuatorStatus
from controller.scheduler import LoopScheduler, PhaseLock, Tick
from protocols.can_codec import Codec
from protocols.e2e import OK_STATUSES, E2EConfig, E2EState
from protocols.errors import ConfigError
from runtime.bus import add_bus_arguments, open_bus
from runtime.cli import (ArgumentParser, StopFlag, add_debug_argument, add_parent_watch_argument, run_main,
                         stop_on_signals, watch_parent)
from runtime.logfmt import get_logger, install_logging
from runtime.realtime import realtime_setup, startup_heap_frozen

log = get_logger("controller")

#: Largest TargetDamping the DBC carries [N*s/m].
MAX_TARGET_DAMPING = 100000.0
#: PlantStep sent while no SensorFrame has been seen.
NO_PLANT_STEP = 0xFFFF
#: Lockstep: the plant is the time master and may run slower than real time; only after
#: this much wall-clock silence is it gone and the controller steps on its own clock (once
#: a period), so a vanished plant faults within this grace + ``sensor_timeout_periods``
#: periods [s] (assumed: far beyond what a loaded machine delays a process, as the
#: firmware's LOCKSTEP_LOST_S; the fault trials set it tight).
LOCKSTEP_GRACE_S = 2.0
#: A bus stamp older than this, or ahead of the clock by more than ARRIVAL_AHEAD_S, is
#: not taken as a frame's arrival time (not on this machine's wall clock) [s] (assumed).
ARRIVAL_PLAUSIBLE_S = 1.0
ARRIVAL_AHEAD_S = 0.01


#: The messages the controller consumes (and RoadPreview when its law takes a preview:
#: :func:`receives`).
RECEIVES = ("SensorFrame", "AbsorberFrame", "ActuatorStatus")
#: The message of a rig's road preview.
PREVIEW_MESSAGE = "RoadPreview"
#: A RoadPreview serves the SensorFrames up to this many samples after its own (assumed:
#: its 2 ms cycle is two 1 ms samples; a lost frame or two still leave the road ahead known).
PREVIEW_LAG_SAMPLES = 4


def receives(core: ControlCore) -> tuple[str, ...]:
    """The messages a controller with ``core`` consumes: a law without a preview ignores
    a rig's RoadPreview frames."""
    return (*RECEIVES, PREVIEW_MESSAGE) if core.preview is not None else RECEIVES


class ControllerLink:
    """The controller's CAN side: keeps the latest sensor and status frames, sends commands.

    Parameters
    ----------
    bus : can.BusABC
        Opened by the entry point and passed in.
    codec : Codec, optional
        Receives :data:`RECEIVES` (and RoadPreview for a preview law: :func:`receives`).
    clock : callable
        Monotonic clock [s].
    """

    def __init__(self, bus: can.BusABC, codec: Codec | None = None, clock=time.monotonic) -> None:
        self.bus = bus
        self.clock = clock
        self.codec = codec or Codec(receives=RECEIVES, clock=clock)
        self.sample: SensorSample | None = None
        self.sample_s = -math.inf
        self.sample_new = False
        #: When the newest usable SensorFrame arrived, on :attr:`clock` [s]: its bus stamp
        #: (kernel receive time on SocketCAN, the bridge's relay time over the bridge),
        #: NaN when the stamp is not on this machine's wall clock (a replay, another host).
        self.sample_arrival_s = math.nan
        #: Wall clock minus :attr:`clock`, to put bus stamps on the loop's clock [s].
        self.epoch_offset_s = time.time() - clock()
        #: The latest usable AbsorberFrame: (PlantStep, rocker angle [rad], motor speed
        #: [rad/s]); a SensorFrame takes them only when its PlantStep matches.
        self.absorber: tuple[int, float, float] | None = None
        #: The latest usable RoadPreview: (PlantStep, road height [m], ahead [s]). Every
        #: SensorFrame up to :data:`PREVIEW_LAG_SAMPLES` samples later takes it, its ahead
        #: shortened by the samples between (a rig sends it with every other sample in real
        #: time, and a 500 Hz loop may see only the ones between).
        self.road_preview_frame: tuple[int, float, float] | None = None
        self.status: ActuatorStatus | None = None
        self.status_s = -math.inf
        self.bus_error = False
        self.frames = 0
        self.commands_sent = 0
        self._plant_step_base = 0
        self._last_plant_step: int | None = None
        self._run_plant_step: int | None = None
        self.plant_period_index = -1
        #: Set when the plant (re)starts (see :meth:`_plant_run`).
        self.plant_restarted = False
        #: The newest SensorFrame had a fresh E2E counter (OK or OK_SOME_LOST, any state).
        self.sample_fresh = False
        #: The newest fresh SensorFrame carried the PlantStep of the one before (sent again).
        self.sample_repeated = False
        #: Lockstep: frames are stamped in plant time (period index x this) instead of the
        #: wall clock, so frame ages mean the same however fast the plant runs.
        self.plant_period_s: float | None = None

    def _stamp(self) -> float:
        if self.plant_period_s is not None:
            return max(self.plant_period_index, 0) * self.plant_period_s
        return self.clock()

    def start(self) -> None:
        """Start the receive streams' clocks now (start-up time is not a silent bus)."""
        self.codec.reset_receivers(self.clock())
        self.sync_clocks()

    def sync_clocks(self) -> None:
        """Re-read the wall-clock offset (NTP may slew the wall clock; call now and then)."""
        self.epoch_offset_s = time.time() - self.clock()

    def _arrival(self, msg: can.Message) -> float:
        stamp = msg.timestamp - self.epoch_offset_s
        now = self.clock()
        # A stamp off this machine's wall clock (replayed log, remote host) is not an arrival.
        return stamp if now - ARRIVAL_PLAUSIBLE_S <= stamp <= now + ARRIVAL_AHEAD_S else math.nan

    def _handle(self, msg: can.Message) -> bool:
        """Decode one frame; True when a SensorFrame with an intact CRC arrived.

        Its PlantStep is what a lockstep command answers, usable or not (while the stream
        is still INIT the answer is PASSIVE, but the plant must not wait for it); only a
        usable frame becomes the sample the core acts on.
        """
        self.frames += 1
        if msg.is_error_frame:
            self.bus_error = True
        frame = self.codec.decode(msg)
        if frame is None:
            return False
        if frame.name == "SensorFrame":
            if not frame.signals:
                return False  # WRONG_CRC: not even its PlantStep can be trusted
            s = frame.signals
            step = int(s["PlantStep"])
            self._last_plant_step = step
            # Fresh (INIT included): a replayed or out-of-order frame says nothing of the run.
            self.sample_fresh = frame.status in OK_STATUSES
            if self.sample_fresh and self._plant_run(step) and self.plant_period_s is not None:
                # Lockstep: a new plant run's receive streams start with its first frame,
                # whatever came before it (how long this controller listened to an idle rig).
                self.codec.reset_receivers(self.codec.clock())
                frame = self.codec.decode(msg)
                if frame is None:
                    return False
            if frame.usable:
                angle = speed = height = ahead = None
                if self.absorber is not None and self.absorber[0] == step:
                    _, angle, speed = self.absorber
                if self.road_preview_frame is not None:
                    height, ahead = self._preview_for(step)
                self.sample = SensorSample(float(s["SprungAcc"]), float(s["Travel"]), speed,
                                           bool(s["SensorFault"]), step, angle, height, ahead)
                self.sample_s = self._stamp()
                self.sample_new = True
                if self.plant_period_s is None:
                    self.sample_arrival_s = self._arrival(msg)
            return True
        if frame.name == "AbsorberFrame":
            s = frame.signals
            # A clipped reading is a wrong value: better none than a wrong one.
            clipped = frame.usable and (s["AngleClipped"] or s["SpeedClipped"])
            self.absorber = ((int(s["PlantStep"]), float(s["RockerAngle"]), float(s["MotorSpeed"]))
                             if frame.usable and not clipped else None)
            return False
        if frame.name == PREVIEW_MESSAGE:
            s = frame.signals
            # A clipped height is a wrong one: better none.
            self.road_preview_frame = ((int(s["PlantStep"]), float(s["RoadHeight"]), float(s["Ahead"]))
                                       if frame.usable and not s["HeightClipped"] else None)
            return False
        if frame.name == "ActuatorStatus" and frame.usable:
            s = frame.signals
            self.status = ActuatorStatus(int(s["Mode"]), float(s["StorageSoc"]), int(s["FaultBits"]),
                                         float(s["AppliedDuty"]), float(s["MotorSpeed"]))
            self.status_s = self._stamp()
        return False

    def _preview_for(self, step: int) -> tuple[float | None, float | None]:
        """The latest RoadPreview as seen from the sample of ``step``: its height and how far
        ahead of this sample that is, or (None, None) when it is older than
        :data:`PREVIEW_LAG_SAMPLES` samples (or from a later one)."""
        assert self.road_preview_frame is not None
        sent, height, ahead = self.road_preview_frame
        lag = (step - sent) & 0xFFFF
        if lag > PREVIEW_LAG_SAMPLES:
            return None, None
        sample_period = self.plant_period_s or self.codec.cycle_time_s("SensorFrame")
        return height, ahead - lag * sample_period

    def _plant_run(self, step: int) -> bool:
        """Follow the plant's run by the PlantStep of a fresh SensorFrame.

        The plant sends one sample per period with PlantStep + 1 (16 bits, wrapping): the
        next period; the same PlantStep again: the same sample resent; anything else: a
        new plant run (a first frame, a restarted firmware, a drive's START at PlantStep
        0), which starts :attr:`plant_period_index` at its PlantStep and, in lockstep,
        forgets the last run's sample, absorber frame and actuator status. (A real-time
        plant skips periods when late: lockstep restarts the core on :attr:`plant_restarted`,
        real time only forgets the road preview.)

        Returns
        -------
        bool
            Whether a new plant run began.
        """
        last = self._run_plant_step
        self._run_plant_step = step
        self.sample_repeated = step == last
        if self.sample_repeated:
            return False
        restart = last is None or step != (last + 1) & 0xFFFF
        if restart:
            self._plant_step_base = 0
            self.plant_restarted = True
            if self.plant_period_s is not None:  # lockstep: the last run's frames are the past
                self.status, self.status_s = None, -math.inf
                self.sample, self.sample_s = None, -math.inf
                self.absorber = None
            self.road_preview_frame = None  # the road ahead of the last run is not this one's
        elif step == 0:
            self._plant_step_base += 0x10000
        self.plant_period_index = self._plant_step_base + step
        return restart

    def drain(self, timeout_s: float = 0.0, *, until_sample: bool = False) -> bool:
        """Read frames for up to ``timeout_s``; stop early at a new sample if asked."""
        deadline = self.clock() + max(0.0, timeout_s)
        got = False
        while True:
            remaining = deadline - self.clock()
            msg = self.bus.recv(timeout=max(0.0, remaining))
            if msg is None:
                break
            if self._handle(msg):
                got = True
                if until_sample:
                    break
            if remaining <= 0:
                # Non-blocking pass: keep reading what is already queued, then stop.
                continue
        self.codec.poll()
        return got

    def inputs(self, now_s: float, *, overrun: bool = False) -> StepInputs:
        """What the core needs this period; consumes the bus-error and new-sample flags.

        ``now_s`` is on the clock frames are stamped with: the wall clock, or plant time
        in lockstep (:attr:`plant_period_s`).
        """
        inputs = StepInputs(
            sample=self.sample,
            sensor_valid=self.codec.state("SensorFrame") is E2EState.VALID,
            sensor_age_s=now_s - self.sample_s if self.sample is not None else math.inf,
            sensor_new=self.sample_new,
            actuator=self.status,
            actuator_valid=self.codec.state("ActuatorStatus") is E2EState.VALID,
            actuator_age_s=now_s - self.status_s if self.status is not None else math.inf,
            bus_error=self.bus_error,
            overrun=overrun,
        )
        self.sample_new = False
        self.bus_error = False
        return inputs

    def send_command(self, cmd: CommandOut) -> None:
        """Send ``cmd``, answering the latest PlantStep seen (lockstep pairing)."""
        target = cmd.target_damping if math.isfinite(cmd.target_damping) else 0.0
        # Before any plant frame the command answers no step: 0xFFFF, which lockstep plants
        # only expect at period 65535 of a run (and then it is a real answer).
        step = self._last_plant_step if self._last_plant_step is not None else NO_PLANT_STEP
        signals = {"RequestedMode": cmd.mode, "ControllerFault": int(bool(cmd.faults)), "Duty": cmd.duty,
                   "TargetDamping": min(max(target, 0.0), MAX_TARGET_DAMPING), "PlantStep": step & 0xFFFF}
        self.bus.send(self.codec.encode("ControllerCommand", signals))
        self.commands_sent += 1

    def send_heartbeat(self, core: ControlCore, scheduler: LoopScheduler | None) -> None:
        stats = scheduler.stats.snapshot() if scheduler is not None else None
        self.bus.send(self.codec.encode("ControllerHeartbeat", core.heartbeat(stats).signals(), saturate=True))


class TimingTrace:
    """Per-tick loop timing for benchmarks (``--timing-npz``): cheap appends, saved at exit.

    Columns: ``period_error_s`` (release minus the first due deadline, as the heartbeat's
    statistics), ``missed`` (periods skipped), ``overrun`` (flag), ``compute_s`` (release
    to command sent), ``fresh`` (a new sample was used), ``phase_error_s`` (phase lock's
    error this tick, NaN without one), ``waited_s`` (time spent waiting for a late sample,
    ``sample_wait_s``; 0 when it did not wait), ``release_s`` (the tick's release on the
    scheduler's clock, ``time.monotonic``: one clock for the processes of a machine, so a
    benchmark can keep the ticks of its own measured window).
    """

    def __init__(self) -> None:
        self.error = array.array("d")
        self.missed = array.array("q")
        self.overrun = array.array("b")
        self.compute = array.array("d")
        self.fresh = array.array("b")
        self.phase = array.array("d")
        self.waited = array.array("d")
        self.release = array.array("d")

    def add(self, tick: Tick, sent_s: float, period_s: float, *, fresh: bool = False,
            phase_error_s: float = math.nan, waited_s: float = 0.0) -> None:
        self.error.append(tick.late_s + tick.missed * period_s)
        self.missed.append(tick.missed)
        self.overrun.append(tick.overrun)
        self.compute.append(sent_s - tick.now)
        self.fresh.append(fresh)
        self.phase.append(phase_error_s)
        self.waited.append(waited_s)
        self.release.append(tick.now)

    def save(self, path: str | Path) -> None:
        np.savez(path, period_error_s=np.frombuffer(self.error, dtype=float),
                 missed=np.frombuffer(self.missed, dtype=np.int64),
                 overrun=np.frombuffer(self.overrun, dtype=np.int8).astype(bool),
                 compute_s=np.frombuffer(self.compute, dtype=float),
                 fresh=np.frombuffer(self.fresh, dtype=np.int8).astype(bool),
                 phase_error_s=np.frombuffer(self.phase, dtype=float),
                 waited_s=np.frombuffer(self.waited, dtype=float),
                 release_s=np.frombuffer(self.release, dtype=float))


def _usable_cpus() -> int:
    """CPUs this process may run on (its affinity where the OS tells it)."""
    affinity = getattr(os, "sched_getaffinity", None)
    return len(affinity(0)) if affinity is not None else (os.cpu_count() or 1)


def _sample_late(link: ControllerLink, expected_s: float, frame_period_s: float) -> bool:
    """True when the SensorFrame due at ``expected_s`` has not come in a VALID stream (the
    newest arrival is nearer the frame before it); False when arrivals are not on this
    machine's clock (nothing to judge lateness by)."""
    return (link.codec.state("SensorFrame") is E2EState.VALID
            and link.sample_arrival_s < expected_s - 0.5 * frame_period_s)


#: The heartbeat goes out in a tick that leaves room for it before the next deadline:
#: its own cost (a running mean of what it took, this share of a period until measured)
#: plus this share of a period; at the latest this late [s] (a tenth of its 100 ms cycle).
HEARTBEAT_FIRST_COST_FRACTION = 0.6
HEARTBEAT_MARGIN = 0.1
HEARTBEAT_MAX_DELAY_S = 0.01
#: Every this many heartbeats the collector runs over all generations, the young ones at
#: every heartbeat (10 s and 0.1 s at the default heartbeat period). The full one is cheap
#: only because the daemon's loops run with the start-up heap frozen
#: (:func:`runtime.realtime.startup_heap_frozen`); over the whole heap it outlasted the
#: sensor timeout and restarted the estimator every 10 s.
FULL_GC_EVERY = 100


def run_realtime(core: ControlCore, link: ControllerLink, config: ControllerConfig, stop: StopFlag,
                 run_s: float = math.inf, trace: TimingTrace | None = None,
                 sleep: Callable[[float], object] = time.sleep, stats_every_s: float = math.inf) -> LoopScheduler:
    """Fixed-rate loop on absolute deadlines: drain, step, send; heartbeat every 100 ms.

    With ``config.phase_lock`` (and a loop period that is a whole multiple of the
    SensorFrame cycle time in the DBC) the deadlines are slewed to come
    ``config.phase_lead_s`` after the sensor frames' arrivals (:class:`PhaseLock`); a
    tick whose frame is late then waits for it up to ``config.sample_wait_s`` (at most
    half a period) past its deadline. The loop runs on ``link.clock`` and ``sleep``.
    The heartbeat waits for a tick with room for it (:data:`HEARTBEAT_MARGIN`), at most
    :data:`HEARTBEAT_MAX_DELAY_S`; the garbage collector is off in the loop and runs right
    after each heartbeat instead (:data:`FULL_GC_EVERY`). Every ``stats_every_s`` (a
    soak's window; default never) the heartbeat's tick also logs ``event=loop_stats``:
    ticks, overruns and missed periods since start, the period error of the statistics
    window, the codec's counters and the departures from RUN (counters only: no per-tick
    record grows, so a long run's memory stays what is measured).
    """
    sched = LoopScheduler(config.period_s, link.clock, sleep, overrun_limit=config.overrun_limit,
                          overrun_recovery_ticks=config.overrun_recovery_periods, stats_window=config.stats_window)
    frame_period = link.codec.cycle_time_s("SensorFrame")
    lock = (PhaseLock(frame_period, config.phase_lead_s)
            if config.phase_lock and frame_period > 0 and PhaseLock.applies(config.period_s, frame_period) else None)
    # Never more than half a period: the rest is the step's (an overrun otherwise).
    wait_s = min(config.sample_wait_s, 0.5 * config.period_s) if lock is not None else 0.0
    if wait_s > 0 and _usable_cpus() < 2:
        # The frame waited for needs a CPU of its own to arrive meanwhile: on one CPU a
        # wait only delays the firmware that sends it (user-mode Linux: 12 -> 36 % overruns).
        wait_s = 0.0
        log.info("sample_wait", detail="off: this process has one CPU")
    lead_s = lock.lead_s if lock is not None else 0.0
    hb_cost_s = HEARTBEAT_FIRST_COST_FRACTION * config.period_s
    heartbeats = 0
    # Collections would otherwise come wherever the allocation count trips (a young one
    # took 0.2-0.4 ms in the 1 kHz loop here, an old one over 1 ms: overruns); they run in
    # the heartbeat's room instead, where they find little to do (a few us hot).
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        sched.start()
        start = link.clock()
        next_hb = start
        next_stats = start + stats_every_s
        while not stop.requested and link.clock() - start < run_s:
            tick = sched.wait_next()
            link.drain(0.0)
            waited = 0.0
            if wait_s > 0 and _sample_late(link, tick.deadline - lead_s, frame_period):
                # This tick's frame is late: wait for it, a bounded time, rather than answer
                # the previous one (a period of extra latency for that frame). Polled, not
                # slept: a kernel with coarse timers (user-mode Linux: a jiffy) would turn a
                # 0.3 ms sleep into several ms, and a sleep's wake-up starts on cold caches.
                began = link.clock()
                end = tick.deadline + wait_s
                while not link.drain(0.0, until_sample=True) and link.clock() < end:
                    pass
                waited = link.clock() - began
            if link.plant_restarted:
                link.plant_restarted = False
                core.forget_road_preview()  # heights of the last run's road ahead, not this one's
            inputs = link.inputs(tick.now, overrun=sched.overrun_tripped)
            cmd = core.step(inputs, tick.now)
            link.send_command(cmd)
            if lock is not None and inputs.sensor_new:
                sched.shift(lock.correction(link.sample_arrival_s, tick.deadline))
            if trace is not None:
                trace.add(tick, link.clock(), config.period_s, fresh=inputs.sensor_new,
                          phase_error_s=lock.error_s if lock is not None and inputs.sensor_new else math.nan,
                          waited_s=waited)
            if tick.now < next_hb:
                continue
            # In a tick with room before the next deadline: the statistics, the frame and
            # the collection took 0.3-0.5 ms in the 1 kHz loop here, an overrun after a
            # long step.
            now = link.clock()
            room = sched.next_deadline() - now - HEARTBEAT_MARGIN * config.period_s
            if hb_cost_s <= room or tick.now >= next_hb + HEARTBEAT_MAX_DELAY_S:
                link.send_heartbeat(core, sched)
                link.sync_clocks()
                next_hb = tick.now + config.heartbeat_period_s
                if tick.now >= next_stats:
                    next_stats += stats_every_s
                    stats = sched.stats.snapshot()
                    log.info("loop_stats", ticks=stats.ticks, overruns=stats.overruns, missed=stats.missed,
                             p99_us=round(stats.p99_s * 1e6, 1), max_us=round(stats.max_s * 1e6, 1),
                             codec=dict(link.codec.counters), departures=dict(core.departures))
                gc.collect(2 if heartbeats % FULL_GC_EVERY == 0 else 1)
                heartbeats += 1
                hb_cost_s += 0.25 * (link.clock() - now - hb_cost_s)
    finally:
        if gc_was_enabled:
            gc.enable()
    return sched


class LockstepController:
    """The controller's side of one lockstep period, written once: on sample k, step the
    core on the plant's clock and send command k.

    The daemon waits for the samples (:func:`run_lockstep`); the one-process reference
    loop (``bench.reference_loop``) calls :meth:`on_sample` right after the plant sent one.
    Frames are stamped, and the receive streams' E2E checks run, on the plant's clock
    (:meth:`clock`: periods stepped), so what a step does depends only on the frames.

    Parameters
    ----------
    core : ControlCore
    link : ControllerLink
    config : ControllerConfig
    """

    def __init__(self, core: ControlCore, link: ControllerLink, config: ControllerConfig) -> None:
        self.core = core
        self.link = link
        self.period_s = config.period_s
        self.heartbeat_period_s = config.heartbeat_period_s
        #: Period on the plant's time axis the core steps at.
        self.index = 0
        #: Periods stepped since the start: the clock of the receive streams.
        self.periods = 0
        self._next_heartbeat_s = 0.0
        self._last: CommandOut | None = None
        link.plant_period_s = self.period_s
        link.codec.clock = self.clock
        link.codec.reset_receivers(self.clock())

    def clock(self) -> float:
        """The plant's clock as the controller counts it [s]."""
        return self.periods * self.period_s

    @property
    def seen_plant(self) -> bool:
        """Whether a plant has sent a sample yet."""
        return self.link.plant_period_index >= 0

    def on_sample(self) -> CommandOut | None:
        """A SensorFrame came (the link's drain said so): answer it.

        A new plant run starts the core afresh at its PlantStep (what the controller did
        before does not carry over); a sample sent again (already answered) and a replayed
        frame are not answered.
        """
        link = self.link
        if not link.sample_fresh or (link.sample_repeated and self._last is not None):
            return None
        if link.plant_restarted:
            link.plant_restarted = False
            self.core.reset()
            self.index = link.plant_period_index
            self._next_heartbeat_s = self.index * self.period_s
        else:
            self.index = max(self.index, link.plant_period_index)
        return self._step()

    def on_silence(self) -> CommandOut:
        """No sample for the grace: step on our own clock, so the core sees the silence."""
        self.index += 1
        return self._step()

    def _step(self) -> CommandOut:
        now_s = self.index * self.period_s
        cmd = self.core.step(self.link.inputs(now_s), now_s)
        self.link.send_command(cmd)
        self._last = cmd
        self.periods += 1
        if now_s >= self._next_heartbeat_s:
            self.link.send_heartbeat(self.core, None)
            self._next_heartbeat_s = now_s + self.heartbeat_period_s
        return cmd


def run_lockstep(core: ControlCore, link: ControllerLink, config: ControllerConfig, stop: StopFlag,
                 run_s: float = math.inf, grace_s: float = LOCKSTEP_GRACE_S) -> None:
    """One step per SensorFrame (:class:`LockstepController`); after ``grace_s`` of wall-clock
    silence from a plant seen before, one step per period of wall time (a vanished plant
    faults). Before the first sample only a heartbeat every heartbeat period: no command,
    there is nothing to answer."""
    lockstep = LockstepController(core, link, config)
    start = link.clock()
    last_frame_s = start
    next_presence_s = start
    while not stop.requested and link.clock() - start < run_s:
        got = link.drain(config.period_s, until_sample=True)
        now_s = link.clock()
        if got:
            last_frame_s = now_s
            lockstep.on_sample()
        elif lockstep.seen_plant:
            if now_s - last_frame_s >= grace_s:
                lockstep.on_silence()
        elif now_s >= next_presence_s:
            # No plant yet: a heartbeat says we listen (a plain lockstep run starts on it).
            link.send_heartbeat(core, None)
            next_presence_s = now_s + config.heartbeat_period_s


def build_parser() -> argparse.ArgumentParser:
    """The ``sbds-controller`` argument parser."""
    p = ArgumentParser(prog="sbds-controller", description="semi-active suspension controller daemon")
    add_bus_arguments(p)
    p.add_argument("--config", metavar="TOML", help="controller config (default: built-in defaults)")
    p.add_argument("--law", choices=LAW_NAMES, help="control law")
    p.add_argument("--rate-hz", type=float, help="loop rate [Hz] (50..1000)")
    p.add_argument("--clock", choices=CLOCKS, help="realtime or lockstep")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="any config key, e.g. laws.fixed.c=7300 (repeatable)")
    p.add_argument("--run-s", type=float, default=math.inf, help="stop after this many seconds (wall clock)")
    p.add_argument("--realtime-setup", action="store_true", help="try SCHED_FIFO, mlockall, gc.freeze")
    p.add_argument("--timing-npz", metavar="FILE",
                   help="real time: write per-tick period error, overrun and compute time here at exit")
    p.add_argument("--lockstep-grace-s", type=float, default=LOCKSTEP_GRACE_S,
                   help="lockstep: wall-clock silence before stepping on its own clock [s]")
    p.add_argument("--no-data-timeout-s", type=float, default=E2EConfig().no_data_timeout_s,
                   help="E2E: silence after which a receive stream counts NO_NEW_DATA [s]")
    p.add_argument("--stats-every-s", type=float, default=math.inf, metavar="S",
                   help="real time: log the loop's counters (event=loop_stats) every S seconds (soak benchmarks)")
    add_parent_watch_argument(p)
    add_debug_argument(p)
    return p


def parse_set_flags(items: Sequence[str]) -> dict[str, Any]:
    """``KEY=VALUE`` pairs with TOML-typed values (``7300``, ``true``, ``"skyhook"``; bare words are strings).

    Raises
    ------
    ConfigError
        An item without ``=``.
    """
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE", file="command line", key=key or item)
        try:
            value = tomllib.loads(f"v = {raw.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw.strip()
        out[key.strip()] = value
    return out


def _flags(args: argparse.Namespace) -> dict[str, Any]:
    flags: dict[str, Any] = {"law": args.law, "rate_hz": args.rate_hz, "clock": args.clock}
    flags.update(parse_set_flags(args.set))
    return flags


def _check_args(args: argparse.Namespace) -> None:
    """The flags the config loader does not see, before anything is opened or installed.

    Raises
    ------
    ConfigError
        A flag out of its range (one line naming the flag and the range).
    """
    for name in ("lockstep_grace_s", "no_data_timeout_s"):
        if not 0 < getattr(args, name) <= 60:
            raise ConfigError(f"--{name.replace('_', '-')} {getattr(args, name)}; allowed: (0, 60] s")
    if not args.run_s > 0:  # NaN too
        raise ConfigError(f"--run-s {args.run_s}; allowed: > 0 s (default: until SIGTERM)")
    if not args.stats_every_s >= 1:
        raise ConfigError(f"--stats-every-s {args.stats_every_s}; allowed: >= 1 s (default: never)")


def _body(args: argparse.Namespace) -> int:
    _check_args(args)
    install_logging(log.proc)
    config = load_config(args.config, flags=_flags(args))
    core = ControlCore.from_config(config)
    with stop_on_signals() as stop:
        if args.exit_with_parent:
            watch_parent(stop)
        if args.realtime_setup:
            for line in realtime_setup().lines():
                log.info("realtime_setup", detail=line)
        e2e_config = E2EConfig(no_data_timeout_s=args.no_data_timeout_s)
        with open_bus(args) as bus:
            link = ControllerLink(bus, Codec(receives=receives(core), e2e_config=e2e_config))
            link.start()
            log.info("start", law=config.law, rate_hz=config.rate_hz, clock=config.clock, bus=bus.channel_info)
            sched = None
            try:
                with startup_heap_frozen():
                    if config.clock == "lockstep":
                        run_lockstep(core, link, config, stop, args.run_s, args.lockstep_grace_s)
                    else:
                        trace = TimingTrace() if args.timing_npz else None
                        try:
                            sched = run_realtime(core, link, config, stop, args.run_s, trace,
                                             stats_every_s=args.stats_every_s)
                        finally:
                            if trace is not None:
                                trace.save(args.timing_npz)
            finally:
                core.stop()
                # Fail safe on the way out: PASSIVE, answering the last plant step.
                cmd = core.step(link.inputs(link.clock()), link.clock())
                link.send_command(cmd)
                stats = sched.stats.snapshot() if sched is not None else None
                log.info("stop", mode=cmd.mode.name, commands=link.commands_sent, frames=link.frames,
                         codec=dict(link.codec.counters), departures=dict(core.departures),
                         **({"previews": core.preview.taken} if core.preview is not None else {}),
                         **({"acted": dict(core.acted)} if core.fallback is not None else {}),
                         **({"p99_us": round(stats.p99_s * 1e6, 1), "max_us": round(stats.max_s * 1e6, 1),
                             "overruns": stats.overruns} if stats else {}))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``sbds-controller``."""
    return run_main(_body, build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
