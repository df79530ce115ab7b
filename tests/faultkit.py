"""Fault injection around a live HIL (RELIABILITY.md tests 1-6).

Shared by ``tests/test_faults.py`` (few trials, CI) and ``scripts/bench_failsafe.py``
(100 trials, figures). Nothing here asserts timing: the trials return what they saw
(times on CLOCK_MONOTONIC, frame orders on the bus) and the caller decides.

Pieces:

- :class:`LogTail` reads a child's logfmt log incrementally (also after the launcher has
  closed it), so a trial polls for ``event=watchdog`` / ``event=unlatch`` without sleeping.
- :class:`BusWatch` drains the monitor bus and decodes the four DBC streams in arrival
  order; every fault check is an order on the bus, not a wall-clock guess.
- :func:`kill_trial`, :func:`freeze_trial`, :func:`restart_controller` and
  :func:`wait_active`: the controller-loss trials, reusable back to back on one firmware.
- :func:`plant_loss`: kill the firmware, count controller periods to the fault.
- :class:`Forger` and :class:`Fuzzer`: frames that must each fail one receive check.
- :func:`rss_kib`, :func:`cpu_s`, :func:`summary`: process figures and statistics.

Markers (how a forged frame that got through would show): every forged ControllerCommand
requests OPEN (the controller never does: its core sends PASSIVE, ENERGY or REGEN only)
with a duty from :data:`MARKER_DUTIES`; every forged SensorFrame carries a PlantStep from
:data:`MARKER_PLANT_STEPS` (a real-time plant reaches 0xF000 only after 61 s).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import random
import signal
import subprocess
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import can
import e2e.p01
import numpy as np

from bench.launch import BusChoice, Hil
from firmware_sim.ecu import UNLATCH_FRAMES
from protocols.can_codec import Codec
from protocols.e2e import COUNTER_MODULO, crc_ok
from protocols.value_tables import ActuatorFaultBits, ControllerFaultBits, Mode
from runtime.bus import RemoteBridge
from runtime.logfmt import parse_line

#: RELIABILITY.md target: the actuator is PASSIVE this soon after the controller stops [s].
PASSIVE_TARGET_S = 0.060
#: Loose "did not hang" bound on a fault reaction (never a timing assertion) [s].
HANG_BOUND_S = 1.0
#: How long a frozen controller stays stopped (RELIABILITY.md test 2) [s].
FREEZE_HOLD_S = 0.2
#: How long the actuator is watched after a trip for leaving PASSIVE [s].
WATCH_AFTER_TRIP_S = 0.2
#: Bound on the HIL coming back between trials (controller start-up, unlatch) [s].
RECOVER_TIMEOUT_S = 30.0
#: How long the actuator must stay active with no watchdog trip before a trial's signal [s]:
#: a controller just (re)started answers old samples for up to ~1 s while the bridge works
#: off the backlog its start-up caused (monitor view, 3 restarts: command lag up to 113 ms
#: in the first second, 6-7 ms median after), and the trials are about a controller lost
#: in steady state.
SETTLE_S = 1.0
#: Bound on the wait for a signalled child to be reaped [s].
REAP_TIMEOUT_S = 5.0
#: Monitor poll granularity: a recv timeout, not a sleep [s].
POLL_S = 0.005
#: The four streams of the DBC, as the monitor decodes them.
STREAMS = ("SensorFrame", "ControllerCommand", "ActuatorStatus", "ControllerHeartbeat")
#: What the controller-loss trials look at: without the 1 kHz SensorFrames a monitor on a
#: loaded machine decodes a third of the traffic and never falls behind the bus.
TRIAL_STREAMS = ("ControllerCommand", "ActuatorStatus", "ControllerHeartbeat")
#: Duties only forged commands carry (raw values of the 2e-5 scale, odd and off any round number).
MARKER_DUTIES = tuple(raw * 2e-5 for raw in (12_347, 23_459, 34_561, 45_673))
#: PlantSteps only forged SensorFrames carry.
MARKER_PLANT_STEPS = range(0xF000, 0xFFFF)
#: Controller settings for trials whose subject is not the controller's own timeouts: on a
#: loaded 2-core machine the real-time plant runs late now and then, and the default
#: sensor/status timeouts and overrun limit would keep the controller out of RUN (the
#: defaults are what the plant-loss trial checks).
TOLERANT_CONTROLLER = ("--set", "sensor_timeout_periods=100", "--set", "actuator_status_timeout_s=0.5",
                       "--set", "overrun_limit=1000")
#: Largest CAN ID of each kind.
MAX_STD_ID, MAX_EXT_ID = 0x7FF, 0x1FFFFFFF


#: Lockstep trials judge a silent peer lost as soon as a real-time watchdog would: the
#: firmware a controller after the command timeout, the controller a plant after the E2E
#: no-data timeout (the defaults are generous, for deterministic campaigns on loaded
#: machines).
LOCKSTEP_TRIAL_FLAGS = {"firmware": ("--lockstep-lost-ms", "50"), "controller": ("--lockstep-grace-s", "0.05")}
#: On one CPU (the socketcan tier in user-mode Linux) a live controller can wait longer than
#: 50 ms for the CPU it shares with the plant, the monitor and pytest (a 51 ms wait was seen
#: at a start-up there, and CI's UML runs several times slower than this machine's), which
#: would trip the firmware while nothing is lost: there the firmware's bound is this [ms]
#: (assumed: 5x the real-time bound; a killed or frozen controller trips it just the same).
SINGLE_CPU_LOST_MS = 250.0


def single_cpu_tier(bus_kind: str) -> bool:
    """Whether ``bus_kind`` is the socketcan tier on one CPU (user-mode Linux), where both
    daemons, the monitor and pytest share one slow core: trials run in lockstep there, with
    the looser :data:`SINGLE_CPU_LOST_MS`, and fewer of them (:func:`trial_count`)."""
    return bus_kind == "socketcan" and (os.cpu_count() or 1) < 2


def trial_count(bus_kind: str, count: int) -> int:
    """``count`` trials, or one on the single-CPU tier: each one there costs a controller
    start-up on a slow core, and the repeated trials' figures are scripts/bench_failsafe.py's."""
    return 1 if single_cpu_tier(bus_kind) else count


def freeze_hold_s(bus_kind: str) -> float:
    """How long a freeze trial holds the controller: :data:`FREEZE_HOLD_S`, or twice the
    firmware's lost bound on the single-CPU tier (the trip must fall inside the freeze)."""
    return 2 * SINGLE_CPU_LOST_MS / 1e3 if single_cpu_tier(bus_kind) else FREEZE_HOLD_S


def trial_clock(bus_kind: str, choice: str = "auto", side: str | None = None, *,
                tight: bool = False) -> list[str]:
    """Clock flags (``--clock ...``) of a fault trial on a bus of ``bus_kind``.

    ``auto`` is real time, except for socketcan on a single CPU (user-mode Linux, the
    socketcan tier): the plant, the controller and the monitor then share one core and a
    real-time plant runs at about a quarter of real time (scripts/bench_loop.py --bus
    socketcan measures it), so a real-time trial would test the machine. There the trials
    run in lockstep: the firmware, waiting for each command, takes a controller that does
    not answer within its lost bound of wall time as gone and trips the ECU, so a killed or
    frozen controller trips it just the same. With ``side`` (``firmware`` or ``controller``)
    the flags include that daemon's tight lockstep bound (:data:`LOCKSTEP_TRIAL_FLAGS`;
    :data:`SINGLE_CPU_LOST_MS` for the firmware on one CPU unless ``tight``: a benchmark
    measuring against the 60 ms target keeps the 50 ms bound everywhere).
    """
    if choice == "auto":
        choice = "lockstep" if single_cpu_tier(bus_kind) else "realtime"
    extra: tuple[str, ...] = ()
    if side is not None and choice == "lockstep":
        extra = LOCKSTEP_TRIAL_FLAGS[side]
        if side == "firmware" and single_cpu_tier(bus_kind) and not tight:
            extra = ("--lockstep-lost-ms", f"{SINGLE_CPU_LOST_MS:g}")
    return ["--clock", choice, *extra]


# --- logs ------------------------------------------------------------------------------

def mono(event: dict[str, str]) -> float:
    """CLOCK_MONOTONIC time of a logfmt event [s]."""
    return float(event["mono"])


class LogTail:
    """Incremental reader of one child's logfmt log.

    Reads the file by path, so it works while the child runs and after the launcher closed
    its handle; a truncated file (a restarted child's new log) is read from the start.

    Parameters
    ----------
    path : path
        The log file (``Hil.children[name].log_path``).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.events: list[dict[str, str]] = []
        self._offset = 0
        self._partial = b""

    def poll(self) -> list[dict[str, str]]:
        """Parse what was appended since the last call; return the new events."""
        try:
            size = self.path.stat().st_size
            if size < self._offset:
                self._offset, self._partial = 0, b""
            with self.path.open("rb") as fh:
                fh.seek(self._offset)
                chunk = fh.read()
        except FileNotFoundError:
            return []
        self._offset += len(chunk)
        lines = (self._partial + chunk).split(b"\n")
        self._partial = lines.pop()
        new = [e for e in (parse_line(ln.decode(errors="replace")) for ln in lines) if e and "mono" in e]
        self.events.extend(new)
        return new

    def forget(self) -> None:
        """Drop the events read so far (long benches: a trial looks only at later ones)."""
        self.poll()
        self.events = []

    def find(self, event: str, after: float = -math.inf, before: float = math.inf) -> dict[str, str] | None:
        """First ``event`` logged with ``after < mono < before`` (reads new lines first)."""
        self.poll()
        for e in self.events:
            if e.get("event") == event and after < mono(e) < before:
                return e
        return None

    def all(self, event: str, after: float = -math.inf, before: float = math.inf) -> list[dict[str, str]]:
        """Every ``event`` with ``after < mono < before``."""
        self.poll()
        return [e for e in self.events if e.get("event") == event and after < mono(e) < before]


def stop_fields(path: str | Path) -> dict[str, str]:
    """Fields of the last ``event=stop`` line of a log ({} when there is none)."""
    stops = LogTail(path).all("stop")
    return stops[-1] if stops else {}


def counts_field(fields: dict[str, str], key: str) -> dict[str, int]:
    """A ``KEY={...}`` field of a log line: a dict literal of str -> int ({} when absent)."""
    text = fields.get(key, "{}").strip("{}")
    out: dict[str, int] = {}
    for item in filter(None, (p.strip() for p in text.split(","))):
        name, _, value = item.rpartition(":")
        out[name.strip().strip("'\"")] = int(value)
    return out


def codec_counters(fields: dict[str, str]) -> dict[str, int]:
    """The ``codec={...}`` counters of a stop line."""
    return counts_field(fields, "codec")


# --- the monitor -----------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Seen:
    """One decoded frame as the monitor received it.

    Attributes
    ----------
    rx_s : float
        ``time.monotonic()`` when the monitor read it (includes the monitor's own delay).
    name : str
        DBC message name.
    signals : dict
        Application signals (empty for a WRONG_CRC frame).
    counter : int
        E2E alive counter.
    bus_s : float
        The bus's own receive stamp (``can.Message.timestamp``: the kernel's on SocketCAN,
        the bridge's on the remote bus; wall clock) [s]. Intervals between frames on it
        are free of the monitor's scheduling delays, which batch frames on a loaded machine.
    """

    rx_s: float
    name: str
    signals: dict[str, Any]
    counter: int
    bus_s: float = math.nan
    #: SensorFrames the monitor had read before this frame (an order on the bus, counted
    #: whatever ``streams`` holds, as long as the monitor receives them).
    sensors_before: int = 0


class BusWatch:
    """Drain a bus and keep the decoded DBC frames in arrival order.

    Parameters
    ----------
    bus : can.BusABC
        The monitor (it must be read continuously: a bridge client that stops reading
        slows the whole bridge down, a socket that stops reading drops frames).
    clock : callable
        Monotonic clock [s].
    streams : sequence of str
        The DBC messages kept (others are skipped before decoding).
    """

    def __init__(self, bus: can.BusABC, clock: Callable[[], float] = time.monotonic,
                 streams: Sequence[str] = STREAMS) -> None:
        self.bus = bus
        self.clock = clock
        self.codec = Codec(receives=tuple(streams))
        self._ids = frozenset(self.codec.message(n).frame_id for n in streams)
        self.frames: list[Seen] = []
        self.error_frames = 0
        self.last_counter: dict[str, int] = {}
        #: PlantStep of the newest SensorFrame on the bus, read raw whatever ``streams`` is:
        #: what a forged command answers so that a real-time ECU takes it as fresh.
        self.last_plant_step: int | None = None
        #: SensorFrames read so far, and the count when each PlantStep's frame was read
        #: (keyed by the 16-bit step, so bounded): frame counts between bus events.
        self.sensors_seen = 0
        self.sensors_at_step: dict[int, int] = {}
        #: PlantStep the newest ControllerCommand answered, read raw (kept by clear()).
        self.last_command_step: int | None = None
        sensor = self.codec.message("SensorFrame")
        step = sensor.get_signal_by_name("PlantStep")
        assert step.length == 16 and step.byte_order == "little_endian" and step.start % 8 == 0
        self._sensor_id, self._step_byte = sensor.frame_id, step.start // 8
        command = self.codec.message("ControllerCommand")
        step = command.get_signal_by_name("PlantStep")
        assert step.length == 16 and step.byte_order == "little_endian" and step.start % 8 == 0
        self._command_id, self._command_step_byte = command.frame_id, step.start // 8

    def clear(self) -> None:
        """Forget the frames seen so far (counters and E2E state stay)."""
        self.frames = []

    def _take(self, msg: can.Message) -> None:
        now = self.clock()
        if msg.is_error_frame:
            self.error_frames += 1
            return
        before = self.sensors_seen
        if msg.arbitration_id == self._sensor_id and len(msg.data) == 8:
            self.last_plant_step = int.from_bytes(msg.data[self._step_byte:self._step_byte + 2], "little")
            self.sensors_at_step[self.last_plant_step] = before
            self.sensors_seen += 1
        elif msg.arbitration_id == self._command_id and len(msg.data) == 8:
            self.last_command_step = int.from_bytes(
                msg.data[self._command_step_byte:self._command_step_byte + 2], "little")
        if msg.arbitration_id not in self._ids:
            return
        frame = self.codec.decode(msg)
        if frame is None:
            return
        counter = msg.data[1] & 0x0F
        self.frames.append(Seen(now, frame.name, frame.signals, counter, float(msg.timestamp), before))
        if frame.signals:
            self.last_counter[frame.name] = counter

    def pump(self, until: Callable[[], bool] | None = None, *, timeout_s: float) -> bool:
        """Read frames until ``until()`` holds (True) or ``timeout_s`` passes (False).

        Without ``until`` it reads for ``timeout_s`` and returns True.
        """
        deadline = self.clock() + timeout_s
        while True:
            if until is not None and until():
                return True
            remaining = deadline - self.clock()
            if remaining <= 0:
                return until is None
            msg = self.bus.recv(timeout=min(POLL_S, remaining))
            # Bounded: a monitor that reads slower than frames arrive must still time out.
            while msg is not None and self.clock() < deadline:
                self._take(msg)
                msg = self.bus.recv(timeout=0.0)
            if msg is not None:
                self._take(msg)

    def wait_for(self, name: str, predicate: Callable[[Seen], bool], *, timeout_s: float,
                 after: float = -math.inf, check: Callable[[], object] | None = None) -> Seen | None:
        """Read the bus until a frame of ``name`` read after ``after`` satisfies
        ``predicate`` (only authentic frames are offered); None after ``timeout_s``.

        Frames are looked at once each (no rescans of the growing record). ``check`` runs
        at every poll (e.g. ``hil.check_children``, which raises when a child died).
        """
        cursor = 0
        found: list[Seen] = []
        record = self.frames

        def seen() -> bool:
            nonlocal cursor, record
            if check is not None:
                check()
            if record is not self.frames:  # clear() in between: start on the new record
                record, cursor = self.frames, 0
            while cursor < len(record):
                frame = record[cursor]
                cursor += 1
                if frame.name == name and frame.signals and frame.rx_s > after and predicate(frame):
                    found.append(frame)
                    return True
            return False
        self.pump(seen, timeout_s=timeout_s)
        return found[0] if found else None

    def of(self, name: str, after: float = -math.inf) -> list[Seen]:
        """Frames of message ``name`` read after ``after``."""
        return [f for f in self.frames if f.name == name and f.rx_s > after]

    def statuses(self, after: float = -math.inf) -> list[Seen]:
        """Authentic ActuatorStatus frames read after ``after``."""
        return [f for f in self.of("ActuatorStatus", after) if f.signals]


def latched(status: Seen) -> bool:
    """Whether an ActuatorStatus reports the PASSIVE latch."""
    return bool(int(status.signals["FaultBits"]) & ActuatorFaultBits.COMMAND_TIMEOUT_LATCHED)


def active(status: Seen) -> bool:
    """Whether an ActuatorStatus shows the ECU unlatched in ENERGY or REGEN."""
    return not latched(status) and int(status.signals["Mode"]) in (Mode.ENERGY, Mode.REGEN)


def faulted_passive(command: Seen) -> bool:
    """Whether a ControllerCommand is PASSIVE with ControllerFault set."""
    return bool(command.signals) and int(command.signals["RequestedMode"]) == Mode.PASSIVE \
        and bool(command.signals["ControllerFault"])


# --- process helpers ---------------------------------------------------------------------

def _proc_fields(pid: int | str) -> list[str]:
    text = Path(f"/proc/{pid}/stat").read_text()
    return text[text.rindex(")") + 2:].split()  # fields after "pid (comm) "


def cpu_s(pid: int) -> float:
    """User + system CPU time of a process so far [s] (/proc/PID/stat utime + stime)."""
    fields = _proc_fields(pid)
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def cpu_split(pid: int) -> dict[str, float]:
    """Where a process's CPU time has gone so far: ``user_s`` and ``system_s``, the CPU
    time of its main thread ``main_thread_s`` and of all its threads ``threads_s`` (threads
    gone are not counted), the thread count, and the voluntary and involuntary context
    switches summed over its live threads (/proc/PID/stat, /proc/PID/task/*/stat and status:
    the switch counts in /proc/PID/status are the main thread's alone)."""
    tick = os.sysconf("SC_CLK_TCK")
    fields = _proc_fields(pid)
    per_thread: dict[int, float] = {}
    switches = {"voluntary_ctxt_switches": 0.0, "nonvoluntary_ctxt_switches": 0.0}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            f = _proc_fields(f"{pid}/task/{task.name}")
            status = (task / "status").read_text().splitlines()
        except OSError:
            continue  # the thread ended meanwhile
        per_thread[int(task.name)] = (int(f[11]) + int(f[12])) / tick
        for line in status:
            key, _, value = line.partition(":")
            if key in switches:
                switches[key] += float(value)
    return {"user_s": int(fields[11]) / tick, "system_s": int(fields[12]) / tick,
            "main_thread_s": per_thread.get(pid, 0.0), "threads_s": sum(per_thread.values()),
            "threads": float(len(per_thread)), "voluntary_switches": switches["voluntary_ctxt_switches"],
            "involuntary_switches": switches["nonvoluntary_ctxt_switches"]}


def rss_kib(pid: int) -> int:
    """Resident set size of a process [KiB] (/proc/PID/status VmRSS; 0 when gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def send_signal(proc: subprocess.Popen[bytes], signum: int) -> float:
    """Send ``signum`` to a child; return the CLOCK_MONOTONIC time just before it [s]."""
    t = time.monotonic()
    os.kill(proc.pid, signum)
    return t


# --- statistics ----------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Summary:
    """min / median / p99 (nearest rank, an observed value) / max of a sample."""

    n: int
    min: float
    median: float
    p99: float
    max: float

    def line(self, scale: float = 1e3, unit: str = "ms") -> str:
        """``n=.. min=.. median=.. p99=.. max=..`` in ``unit`` (values times ``scale``)."""
        if not self.n:
            return "n=0"
        return (f"n={self.n} min={self.min * scale:.1f} median={self.median * scale:.1f} "
                f"p99={self.p99 * scale:.1f} max={self.max * scale:.1f} {unit}")


def summary(values: Iterable[float]) -> Summary:
    """Summary of ``values`` (all NaN for an empty sample)."""
    data = np.asarray([v for v in values if math.isfinite(v)], dtype=float)
    if data.size == 0:
        return Summary(0, math.nan, math.nan, math.nan, math.nan)
    return Summary(int(data.size), float(data.min()), float(np.median(data)),
                   float(np.percentile(data, 99.0, method="inverted_cdf")), float(data.max()))


# --- controller-loss trials --------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Trial:
    """What one kill or freeze trial saw.

    Attributes
    ----------
    kind : str
        ``kill`` (SIGKILL) or ``freeze`` (SIGSTOP, hold, SIGCONT).
    time_to_passive_s : float
        ``mono(event=watchdog) - mono(signal)``; NaN when no trip was logged [s].
    trip_plant_time_s : float
        Plant time of the trip (firmware log), for the npz check; NaN without a trip.
    statuses_after_trip : int
        ActuatorStatus frames from the first latched one on (until SIGCONT / the end).
    stayed_passive : bool
        Every one of those was PASSIVE and latched, and no unlatch was logged meanwhile.
    fresh_commands : int
        Freeze: commands the monitor saw after SIGCONT up to the one the ECU unlatched on
        (-1 for a kill trial).
    fresh_counters : bool
        Freeze: the last :data:`UNLATCH_FRAMES` of those had incrementing counters, and
        the unlatch came after SIGCONT (True for a kill trial).
    detail : str
        What went wrong, for the report ("" when nothing did).
    unlatch_plant_time_s : float
        Freeze: plant time of the unlatch after SIGCONT (NaN otherwise) [s].
    frames_to_passive : int
        SensorFrames the plant sent after the newest one the lost controller answered, up
        to the first latched ActuatorStatus, in bus order (-1 when the monitor does not
        receive SensorFrames): the time to PASSIVE counted in the plant's own periods,
        whatever the machine's load (:func:`frames_to_passive`).
    signal_s : float
        CLOCK_MONOTONIC time of the SIGKILL / SIGSTOP [s].
    """

    kind: str
    time_to_passive_s: float
    trip_plant_time_s: float
    statuses_after_trip: int
    stayed_passive: bool
    fresh_commands: int = -1
    fresh_counters: bool = True
    detail: str = ""
    unlatch_plant_time_s: float = math.nan
    frames_to_passive: int = -1
    signal_s: float = math.nan

    @property
    def passed(self) -> bool:
        """Tripped, stayed PASSIVE, (freeze) left it only on fresh counters."""
        return (math.isfinite(self.time_to_passive_s) and self.statuses_after_trip > 0 and self.stayed_passive
                and self.fresh_counters and not self.detail)

    def line(self) -> str:
        """One human-readable line."""
        ttp = f"{self.time_to_passive_s * 1e3:6.1f} ms" if math.isfinite(self.time_to_passive_s) else "   none  "
        extra = f" fresh_commands={self.fresh_commands}" if self.kind == "freeze" else ""
        if self.frames_to_passive >= 0:
            ttp += f" ({self.frames_to_passive} SensorFrames)"
        return (f"{self.kind:6s} to PASSIVE {ttp} statuses_after_trip={self.statuses_after_trip} "
                f"stayed_passive={self.stayed_passive}{extra} {'PASS' if self.passed else 'FAIL ' + self.detail}")


def wait_active(watch: BusWatch, timeout_s: float = RECOVER_TIMEOUT_S, after: float = -math.inf,
                hil: Hil | None = None) -> bool:
    """Read the bus until an ActuatorStatus (read after ``after``) shows the actuator active.

    With ``hil`` a child that died meanwhile raises :class:`bench.launch.HilError`.
    """
    check = hil.check_children if hil is not None else None
    return watch.wait_for("ActuatorStatus", active, timeout_s=timeout_s, after=after, check=check) is not None


def frames_to_passive(watch: BusWatch, answered_step: int | None, after: float = -math.inf) -> int:
    """SensorFrames from the one of PlantStep ``answered_step`` (exclusive) to the first
    latched ActuatorStatus read after ``after``; -1 when either is unknown to the monitor.

    The newest command a lost controller sent (``answered_step``: its PlantStep, read
    before the trial's signal, or a later one still in flight) bounds what the ECU can
    have applied; the ECU trips one command timeout after that sample went out, so the
    count is the timeout in sensor periods plus the status cycle, on any load (a stalled
    plant sends fewer frames, never more).
    """
    first = next((st for st in watch.statuses(after) if latched(st)), None)
    if first is None or answered_step is None:
        return -1
    step = answered_step
    for frame in watch.of("ControllerCommand", after):
        if frame.rx_s > first.rx_s:
            break
        if frame.signals:
            step = int(frame.signals["PlantStep"])
    sent = watch.sensors_at_step.get(step)
    return -1 if sent is None else first.sensors_before - sent - 1


def _passive_run(statuses: Sequence[Seen]) -> tuple[int, bool]:
    """From the first latched status on: how many, and were they all PASSIVE + latched."""
    first = next((i for i, s in enumerate(statuses) if latched(s)), None)
    if first is None:
        return 0, False
    run = statuses[first:]
    return len(run), all(latched(s) and int(s.signals["Mode"]) == Mode.PASSIVE for s in run)


def _signal_active_controller(hil: Hil, watch: BusWatch, fw_log: LogTail, signum: int,
                              what: str) -> tuple[subprocess.Popen[bytes], float]:
    """Wait until the loop is steady (the actuator active, no watchdog trip for
    :data:`SETTLE_S`), forget what was read, signal the controller; return it and the
    CLOCK_MONOTONIC time of the signal."""
    from bench.launch import HilError
    deadline = time.monotonic() + RECOVER_TIMEOUT_S
    while True:
        if not wait_active(watch, max(deadline - time.monotonic(), 0.0), hil=hil):
            raise HilError(f"actuator never active before the {what}")
        t_settle = time.monotonic()
        watch.pump(timeout_s=SETTLE_S)
        if fw_log.find("watchdog", t_settle) is None and wait_active(watch, HANG_BOUND_S, after=t_settle, hil=hil):
            break
        if time.monotonic() > deadline:
            raise HilError(f"loop not steady for {SETTLE_S:g} s before the {what} within {RECOVER_TIMEOUT_S:g} s")
    watch.clear()  # a trial looks only at what follows its signal
    proc = hil.children["controller"].proc
    return proc, send_signal(proc, signum)


def kill_trial(hil: Hil, watch: BusWatch, fw_log: LogTail, *, watch_s: float = WATCH_AFTER_TRIP_S) -> Trial:
    """SIGKILL the (active) controller; see the watchdog trip and the actuator stay PASSIVE.

    The controller is left dead; :func:`restart_controller` brings the next one.

    Raises
    ------
    bench.launch.HilError
        The actuator did not become active first, or the firmware died.
    """
    proc, t_kill = _signal_active_controller(hil, watch, fw_log, signal.SIGKILL, "kill")
    answered = watch.last_command_step  # read before the kill (nothing pumped since)
    proc.wait(REAP_TIMEOUT_S)
    watch.pump(lambda: fw_log.find("watchdog", t_kill) is not None, timeout_s=HANG_BOUND_S)
    watch.pump(timeout_s=watch_s)
    _check_firmware(hil)
    trip = fw_log.find("watchdog", t_kill)
    count, passive = _passive_run(watch.statuses(t_kill))
    unlatched = fw_log.find("unlatch", t_kill)
    detail = "" if trip else "no watchdog event"
    if unlatched:
        detail += f" unlatch at mono {mono(unlatched):.4f} with no controller"
    return Trial("kill", mono(trip) - t_kill if trip else math.nan,
                 float(trip["plant_time_s"]) if trip else math.nan, count, passive and not unlatched,
                 detail=detail.strip(), frames_to_passive=frames_to_passive(watch, answered, t_kill),
                 signal_s=t_kill)


def freeze_trial(hil: Hil, watch: BusWatch, fw_log: LogTail, *, hold_s: float = FREEZE_HOLD_S,
                 watch_s: float = WATCH_AFTER_TRIP_S) -> Trial:
    """SIGSTOP the (active) controller for ``hold_s``, SIGCONT; see PASSIVE during the
    freeze and the unlatch only after fresh commands following SIGCONT.

    Raises
    ------
    bench.launch.HilError
        The actuator did not become active first, or a child died.
    """
    proc, t_stop = _signal_active_controller(hil, watch, fw_log, signal.SIGSTOP, "freeze")
    answered = watch.last_command_step  # read before the freeze (nothing pumped since)
    try:
        watch.pump(timeout_s=hold_s)  # the freeze itself: keep reading the bus meanwhile
    finally:
        t_cont = send_signal(proc, signal.SIGCONT)
    watch.pump(lambda: fw_log.find("unlatch", t_stop) is not None, timeout_s=RECOVER_TIMEOUT_S)
    watch.pump(timeout_s=watch_s)
    hil.check_children()
    trip = fw_log.find("watchdog", t_stop)
    unlatch = fw_log.find("unlatch", t_stop)
    details = []
    if trip is None:
        details.append("no watchdog event")
    elif mono(trip) > t_cont:
        details.append("tripped only after SIGCONT")
    frozen = [s for s in watch.statuses(t_stop) if s.rx_s <= t_cont]
    count, passive = _passive_run(frozen)
    fresh, fresh_ok = -1, False
    if unlatch is None:
        details.append("never unlatched after SIGCONT")
    elif mono(unlatch) < t_cont:
        details.append("unlatched while frozen")
    else:
        # The unlatching command by counter and PlantStep: the 4-bit counter alone repeats
        # within a backlog of answers (lockstep answers every queued SensorFrame).
        seen = [(c.counter, int(c.signals["PlantStep"])) for c in watch.of("ControllerCommand", t_cont)
                if c.signals]
        target = (int(unlatch["counter"]), int(unlatch["plant_step"]))
        if target in seen:
            fresh = seen.index(target) + 1
            tail = [c for c, _ in seen[fresh - UNLATCH_FRAMES:fresh]] if fresh >= UNLATCH_FRAMES else []
            fresh_ok = len(tail) == UNLATCH_FRAMES and all(
                (b - a) % COUNTER_MODULO == 1 for a, b in zip(tail, tail[1:]))
        else:
            details.append(f"unlatch command (counter, PlantStep) {target} not among the commands after SIGCONT")
    after_stop = watch.statuses(t_stop)
    first_latched = next((i for i, s in enumerate(after_stop) if latched(s)), None)
    if first_latched is not None:
        released = next((s for s in after_stop[first_latched:] if not latched(s)), None)
        if released is not None and released.rx_s < t_cont:
            details.append("left the latch before SIGCONT")
    return Trial("freeze", mono(trip) - t_stop if trip else math.nan,
                 float(trip["plant_time_s"]) if trip else math.nan, count, passive, fresh, fresh_ok,
                 "; ".join(details), float(unlatch["plant_time_s"]) if unlatch else math.nan,
                 frames_to_passive(watch, answered, t_stop), t_stop)


def _check_firmware(hil: Hil) -> None:
    from bench.launch import HilError
    fw = hil.children["firmware"]
    if fw.proc.poll() is not None:
        raise HilError(f"firmware exited with {fw.proc.returncode}: {fw.tail()}")


def restart_controller(hil: Hil, watch: BusWatch, fw_log: LogTail,
                       timeout_s: float = RECOVER_TIMEOUT_S) -> float:
    """Start a fresh controller after a kill; wait for the unlatch and an active actuator.

    Returns
    -------
    float
        Plant time of the unlatch [s] (the end of the trial's PASSIVE stretch).

    Raises
    ------
    bench.launch.HilError
        No unlatch or no active actuator within ``timeout_s``, or a child died.
    """
    from bench.launch import HilError
    t0 = time.monotonic()
    # Reaps the dead one and keeps its log (controller-N.log: a slow trial's evidence).
    hil.restart_controller(hil.controller_args, wait_valid=False)

    def unlatched() -> bool:
        hil.check_children()
        return fw_log.find("unlatch", t0) is not None
    if not watch.pump(unlatched, timeout_s=timeout_s):
        raise HilError(f"no unlatch within {timeout_s:g} s of the restart: {hil.children['controller'].tail()}")
    unlatch = fw_log.find("unlatch", t0)
    assert unlatch is not None
    if not wait_active(watch, timeout_s, after=mono(unlatch), hil=hil):
        raise HilError("actuator not active after the restart")
    return float(unlatch["plant_time_s"])


def passive_between(log: dict[str, np.ndarray], start_plant_s: float, end_plant_s: float) -> tuple[int, int]:
    """Plant steps with ``start < t_s <= end`` in a firmware npz log, and how many of them
    were not PASSIVE (mode != 0)."""
    t = np.asarray(log["t_s"])
    sel = (t > start_plant_s + 1e-9) & (t <= end_plant_s + 1e-9)
    return int(sel.sum()), int(np.count_nonzero(np.asarray(log["mode"])[sel] != Mode.PASSIVE))


# --- plant loss --------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class PlantLoss:
    """What the controller did after the firmware was killed (RELIABILITY.md test 4).

    Attributes
    ----------
    commands_after_last_sensor : int
        ControllerCommand frames from the first one answering the last SensorFrame's
        PlantStep (the controller has that last sample), up to and including the first
        PASSIVE + ControllerFault one (-1 when none came). Commands in between that still
        answer older steps were computed before the last sample reached the controller
        (transport lag), not periods of its timeout.
    wall_s : float
        Bus time (:attr:`Seen.bus_s`) from the last SensorFrame to that command [s].
    heartbeat_bits : int
        FaultBits of the first heartbeat after it (-1 when none came).
    """

    commands_after_last_sensor: int
    wall_s: float
    heartbeat_bits: int

    @property
    def periods_to_fault(self) -> int:
        """Periods from the command answering the last sample to the faulted one."""
        return self.commands_after_last_sensor - 1

    @property
    def sensor_timeout(self) -> bool:
        return self.heartbeat_bits >= 0 and bool(self.heartbeat_bits & ControllerFaultBits.SENSOR_TIMEOUT)


def plant_loss(hil: Hil, watch: BusWatch, *, timeout_s: float = HANG_BOUND_S) -> PlantLoss:
    """SIGKILL the firmware of a running HIL; count controller periods to the fault.

    Counting is by order on the monitor: the ControllerCommand frames after the last
    SensorFrame, up to the first PASSIVE + ControllerFault one.

    Raises
    ------
    bench.launch.HilError
        The controller never commanded without a fault first, or died.
    """
    from bench.launch import HilError
    # The watch must itself have seen a SensorFrame (the launcher's start-up wait reads the
    # first ones), then a fault-free command after it: only then is "the last SensorFrame" known.
    first = watch.wait_for("SensorFrame", lambda f: True, timeout_s=RECOVER_TIMEOUT_S, check=hil.check_children)
    if first is None:
        raise HilError("no SensorFrame seen on the monitor")
    if watch.wait_for("ControllerCommand", lambda c: not c.signals["ControllerFault"], after=first.rx_s,
                      timeout_s=RECOVER_TIMEOUT_S, check=hil.check_children) is None:
        raise HilError("controller never commanded without a fault")
    # No clear() here: frames already read may hold the last SensorFrame the plant ever
    # sent; the tracker rescans from the recent ones so it is never missed.
    tracker = _FaultAfterLastSensor(watch, start=max(0, len(watch.frames) - 64))
    proc = hil.children["firmware"].proc
    send_signal(proc, signal.SIGKILL)
    proc.wait(REAP_TIMEOUT_S)
    watch.pump(tracker.update, timeout_s=timeout_s)
    if tracker.fault is not None:
        # A heartbeat comes every 100 ms: read on until one follows the faulted command.
        fault_rx = tracker.fault.rx_s
        # The first heartbeat whose FaultBits name the sensor timeout (one sent in the same
        # period as the faulted command may still carry the bits of the period before).
        hb = watch.wait_for("ControllerHeartbeat", lambda f: f.rx_s >= fault_rx and bool(
            int(f.signals["FaultBits"]) & ControllerFaultBits.SENSOR_TIMEOUT), timeout_s=timeout_s,
            after=fault_rx - 1e-9)
    ctrl = hil.children["controller"].proc
    if ctrl.poll() is not None:
        raise HilError(f"controller exited with {ctrl.returncode} after the plant was lost")
    if tracker.fault is None or tracker.last_sensor is None:
        return PlantLoss(-1, math.nan, -1)
    return PlantLoss(tracker.commands, tracker.fault.bus_s - tracker.last_sensor.bus_s,
                     int(hb.signals["FaultBits"]) if hb is not None else -1)


class _FaultAfterLastSensor:
    """Incremental scan: commands since the last SensorFrame, and the first faulted one."""

    def __init__(self, watch: BusWatch, start: int = 0) -> None:
        self.watch = watch
        self.cursor = start
        self.last_sensor: Seen | None = None
        self.commands = 0
        self.answered = False
        self.fault: Seen | None = None

    def update(self) -> bool:
        frames = self.watch.frames
        while self.cursor < len(frames):
            frame = frames[self.cursor]
            self.cursor += 1
            if frame.name == "SensorFrame":
                self.last_sensor, self.commands, self.answered, self.fault = frame, 0, False, None
            elif frame.name == "ControllerCommand" and self.fault is None and self.last_sensor is not None:
                step = frame.signals.get("PlantStep")
                if not self.answered and step is not None and step == self.last_sensor.signals.get("PlantStep"):
                    self.answered = True
                if self.answered:
                    self.commands += 1
                if faulted_passive(frame):
                    self.fault = frame
                    self.commands = max(self.commands, 1)  # faulted before the last sample arrived
        # Done once a faulted command follows the last SensorFrame and the plant stayed
        # silent for a while (a late SensorFrame would restart the count).
        return self.fault is not None and self.watch.clock() - self.fault.rx_s > 0.05


# --- forged frames -----------------------------------------------------------------------

def marker_command(rng: random.Random) -> dict[str, Any]:
    """ControllerCommand signals a forgery carries: OPEN (never sent by the controller), a marker duty."""
    return {"RequestedMode": Mode.OPEN, "ControllerFault": 0, "Duty": rng.choice(MARKER_DUTIES),
            "TargetDamping": 0.0, "PlantStep": rng.randrange(0x10000)}


def marker_signals(codec: Codec, name: str, rng: random.Random) -> dict[str, Any]:
    """In-range signals of ``name`` with the markers of a forgery."""
    if name == "ControllerCommand":
        return marker_command(rng)
    out: dict[str, Any] = {}
    message = codec.message(name)
    for sig in message.signals:
        if sig.name in ("E2E_CRC", "AliveCounter"):
            continue
        lo, hi = float(sig.minimum), float(sig.maximum)
        out[sig.name] = rng.randint(int(lo), int(hi)) if sig.scale == 1 else rng.uniform(lo, hi)
    if name == "SensorFrame":
        out["PlantStep"] = rng.choice(MARKER_PLANT_STEPS)
        out["SensorFault"] = 0
    return out


class Forger:
    """Frames on a DBC message that fail exactly one receive check.

    Parameters
    ----------
    seed : int
        Random seed.
    """

    def __init__(self, seed: int = 0) -> None:
        self.rng = random.Random(seed)
        self.codec = Codec()  # a sender of every message with its own counters

    def genuine(self, name: str, signals: dict[str, Any] | None = None, counter: int | None = None) -> can.Message:
        """A frame that passes every check (marker signals unless given), next counter or ``counter``."""
        if counter is not None:
            self.codec.sender(name).counter = counter % COUNTER_MODULO
        return self.codec.encode(name, signals if signals is not None else marker_signals(self.codec, name, self.rng))

    def reprotect(self, msg: can.Message, data_id: int) -> can.Message:
        """The same payload with its CRC computed over ``data_id``."""
        data = bytearray(msg.data)
        e2e.p01.e2e_p01_protect(data, data_id, increment_counter=False)
        return can.Message(arbitration_id=msg.arbitration_id, data=data, is_extended_id=False)

    def bad_crc(self, name: str, counter: int | None = None) -> can.Message:
        """A genuine frame with its CRC byte corrupted."""
        msg = self.genuine(name, counter=counter)
        data = bytearray(msg.data)
        data[0] ^= self.rng.randint(1, 0xFF)
        return can.Message(arbitration_id=msg.arbitration_id, data=data, is_extended_id=False)

    def bit_flip(self, name: str, counter: int | None = None) -> can.Message:
        """A genuine frame with one payload bit (bytes 1..7) flipped after protection."""
        msg = self.genuine(name, counter=counter)
        data = bytearray(msg.data)
        bit = self.rng.randrange(8, 64)
        data[bit // 8] ^= 1 << (bit % 8)
        return can.Message(arbitration_id=msg.arbitration_id, data=data, is_extended_id=False)

    def wrong_data_id(self, name: str, counter: int | None = None) -> can.Message:
        """A frame protected with another message's data ID (never valid under its own)."""
        others = [self.codec.data_id(n) for n in self.codec.names if n != name]
        own = self.codec.data_id(name)
        while True:
            msg = self.reprotect(self.genuine(name, counter=counter), self.rng.choice(others))
            if not crc_ok(msg.data, own):  # 1 in 256 would be valid by chance: not a forgery then
                return msg
            counter = None

    def wrong_dlc(self, name: str, counter: int | None = None) -> can.Message:
        """A genuine frame cut short (classic CAN: 0..7 bytes)."""
        msg = self.genuine(name, counter=counter)
        n = self.rng.randrange(0, len(msg.data))
        return can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data[:n]), is_extended_id=False)

    def out_of_range(self, name: str, counter: int | None = None) -> can.Message:
        """A frame with a valid CRC and counter but one signal's raw value past its DBC range."""
        msg = self.genuine(name, counter=counter)
        message = self.codec.message(name)
        raw = message.decode(bytes(msg.data), decode_choices=False, scaling=False)
        candidates = []
        for sig in message.signals:
            if sig.name in ("E2E_CRC", "AliveCounter"):
                continue
            top = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
            hi_raw = round((float(sig.maximum) - sig.offset) / sig.scale)
            if top > hi_raw:
                candidates.append((sig, hi_raw + 1, top))
        sig, lo_bad, hi_bad = self.rng.choice(candidates)
        raw[sig.name] = self.rng.randint(lo_bad, hi_bad)
        data = bytearray(message.encode(raw, scaling=False, strict=False))
        data[1] = (data[1] & 0xF0) | (msg.data[1] & 0x0F)
        e2e.p01.e2e_p01_protect(data, self.codec.data_id(name), increment_counter=False)
        return can.Message(arbitration_id=msg.arbitration_id, data=data, is_extended_id=False)

    def as_extended(self, name: str, counter: int | None = None) -> can.Message:
        """A genuine frame (valid CRC, next counter) on the 29-bit ID of the same number."""
        msg = self.genuine(name, counter=counter)
        return can.Message(arbitration_id=msg.arbitration_id, data=msg.data, is_extended_id=True)


#: Kinds of :class:`Fuzzer` frames and their weights. Every kind fails a check by
#: construction; fully random payloads on a DBC ID are not among them: they pass the
#: 8-bit CRC with p = 1/256 and the counter check with p ~ 2/15, i.e. they are authentic by
#: the protocol's own definition (Profile 1's residual error rate), so ``bad_crc`` stands
#: for random content. E2E-visible errors (bad CRC, flipped bit, data ID: each a WRONG_CRC
#: in the receiver's window) are kept rare, so the genuine streams mostly stay VALID, where
#: a forgery that slipped through would be applied; more of them is a denial of service
#: that the fail-safe answers with PASSIVE (correct, but then nothing is tested). They are
#: spread over the streams in proportion to each stream's rate (DBC cycle time), so every
#: stream sees the same share of errors (the 10 ms ActuatorStatus would otherwise be the
#: first to turn INVALID).
FUZZ_WEIGHTS = {"bad_crc": 1, "bit_flip": 1, "wrong_data_id": 1, "out_of_range": 25, "wrong_dlc": 20,
                "as_extended": 12, "unknown_std": 15, "random_ext": 15, "remote": 10, "error": 0}
#: Kinds a receiver's E2E window counts as errors.
E2E_ERROR_KINDS = frozenset({"bad_crc", "bit_flip", "wrong_data_id"})


class Fuzzer:
    """A stream of hostile frames on every DBC ID and on random IDs, each failing a check.

    Forgeries on DBC IDs carry the markers (module docstring) and, where the frame is
    otherwise authentic, the counter the receiver expects next (from ``watch``), so a
    missing check would let it be applied.

    Parameters
    ----------
    seed : int
    watch : BusWatch, optional
        Where the genuine streams' latest counters come from.
    error_share : float
        Share of error frames (each makes the controller PASSIVE for a while; test 5).
    """

    def __init__(self, seed: int = 0, watch: BusWatch | None = None, error_share: float = 0.0) -> None:
        self.rng = random.Random(seed)
        self.forger = Forger(seed + 1)
        self.watch = watch
        self.names = list(STREAMS)
        self.rates = [1.0 / self.forger.codec.cycle_time_s(n) for n in self.names]
        self.dbc_ids = {self.forger.codec.frame_id(n) for n in self.names}
        weights = dict(FUZZ_WEIGHTS)
        total = sum(weights.values())
        weights["error"] = total * error_share / max(1e-9, 1.0 - error_share)
        self.kinds = list(weights)
        self.weights = [weights[k] for k in self.kinds]
        self.sent: dict[str, int] = {k: 0 for k in self.kinds}
        self.refused: dict[str, int] = {}

    def _next_counter(self, name: str) -> int | None:
        last = self.watch.last_counter.get(name) if self.watch is not None else None
        return None if last is None else (last + 1) % COUNTER_MODULO

    def frame(self) -> tuple[str, can.Message]:
        """One hostile frame and its kind."""
        kind = self.rng.choices(self.kinds, self.weights)[0]
        rng = self.rng
        name = rng.choices(self.names, self.rates)[0] if kind in E2E_ERROR_KINDS else rng.choice(self.names)
        if kind == "unknown_std":
            ident = rng.randint(0, MAX_STD_ID)
            while ident in self.dbc_ids:
                ident = rng.randint(0, MAX_STD_ID)
            return kind, can.Message(arbitration_id=ident, is_extended_id=False, data=rng.randbytes(rng.randint(0, 8)))
        if kind == "random_ext":
            return kind, can.Message(arbitration_id=rng.randint(0, MAX_EXT_ID), is_extended_id=True,
                                     data=rng.randbytes(rng.randint(0, 8)))
        if kind == "remote":
            return kind, can.Message(arbitration_id=self.forger.codec.frame_id(name), is_extended_id=False,
                                     is_remote_frame=True, dlc=rng.randint(0, 8))
        if kind == "error":
            return kind, can.Message(arbitration_id=0x40, is_error_frame=True, data=bytes(8))  # CAN_ERR_BUSOFF
        return kind, getattr(self.forger, kind)(name, counter=self._next_counter(name))

    def inject(self, bus: can.BusABC, n: int, *, burst: int = 20, pause_s: float = 0.002,
               progress: Callable[[int], None] | None = None) -> int:
        """Send ``n`` frames in bursts, reading the watch between bursts.

        ``pause_s`` paces the flood (a recv timeout on the watch, so the monitor keeps up);
        a frame the bus refuses (e.g. an error frame on a kernel that will not send one,
        or a full socket buffer) is counted in :attr:`refused` and not retried.

        Returns
        -------
        int
            Frames sent.
        """
        sent = 0
        for i in range(n):
            kind, msg = self.frame()
            try:
                bus.send(msg, timeout=0.05)
            except can.CanError as exc:
                key = f"{kind}: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
                self.refused[key] = self.refused.get(key, 0) + 1
            else:
                self.sent[kind] += 1
                sent += 1
            if (i + 1) % burst == 0:
                if self.watch is not None:
                    self.watch.pump(timeout_s=pause_s)
                if progress is not None:
                    progress(i + 1)
        return sent


# --- fuzz verdicts ---------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class FuzzVerdict:
    """Checks of a live fuzz run (see :func:`fuzz_verdict`)."""

    duty_min: float
    duty_max: float
    open_steps: int
    marker_duty_steps: int
    active_share: float
    marker_plant_steps: int
    commands_seen: int

    @property
    def passed(self) -> bool:
        return (0.0 <= self.duty_min and self.duty_max <= 1.0 and self.open_steps == 0
                and self.marker_duty_steps == 0 and self.marker_plant_steps == 0)

    def line(self) -> str:
        return (f"duty in [{self.duty_min:.4f}, {self.duty_max:.4f}], OPEN steps {self.open_steps}, "
                f"marker-duty steps {self.marker_duty_steps}, commands answering a forged PlantStep "
                f"{self.marker_plant_steps} of {self.commands_seen}, actuator active "
                f"{self.active_share * 100:.0f} % of the run")


def fuzz_verdict(log: dict[str, np.ndarray] | None, watch: BusWatch) -> FuzzVerdict:
    """Was any forged frame applied?

    - firmware side (npz log, every plant step): duty within [0, 1]; mode never OPEN (every
      forged command asks for OPEN, the controller never does); no marker duty unless a
      genuine command (on the monitor) carried it too;
    - controller side (monitor): no command answers a marker PlantStep that no genuine
      SensorFrame carried (a forged SensorFrame that was used would be answered).
    """
    genuine_duties = {float(c.signals["Duty"]) for c in watch.of("ControllerCommand") if c.signals}
    genuine_steps = {int(s.signals["PlantStep"]) for s in watch.of("SensorFrame") if s.signals}
    commands = [c for c in watch.of("ControllerCommand") if c.signals]
    forged_steps = [c for c in commands if int(c.signals["PlantStep"]) in MARKER_PLANT_STEPS
                    and int(c.signals["PlantStep"]) not in genuine_steps]
    if log is None:
        return FuzzVerdict(math.nan, math.nan, 0, 0, math.nan, len(forged_steps), len(commands))
    duty = np.asarray(log["duty"], dtype=float)
    mode = np.asarray(log["mode"], dtype=float)
    markers = [d for d in MARKER_DUTIES if d not in genuine_duties]
    marker_steps = int(np.isin(duty, markers).sum()) if markers else 0
    return FuzzVerdict(float(duty.min()) if duty.size else math.nan, float(duty.max()) if duty.size else math.nan,
                       int(np.count_nonzero(mode == Mode.OPEN)), marker_steps,
                       float(np.mean(mode != Mode.PASSIVE)) if mode.size else math.nan,
                       len(forged_steps), len(commands))


# --- a fuzz run on a live HIL --------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class FuzzRun:
    """What :func:`fuzz_run` did.

    Attributes
    ----------
    sent, refused : dict
        Frames sent per kind; frames the bus refused per kind and reason.
    rate_per_s : float
        Injection rate over the measured part [frames/s].
    rss_before_kib, rss_after_kib : dict
        RSS of each child after the warm-up and at the end [KiB].
    unlatched_share : float
        Share of the ActuatorStatus frames during the fuzz that show the ECU unlatched
        (how much of the run a forged command could have been applied in).
    t0, t1 : float
        CLOCK_MONOTONIC start and end of the measured part [s].
    """

    sent: dict[str, int]
    refused: dict[str, int]
    rate_per_s: float
    rss_before_kib: dict[str, int]
    rss_after_kib: dict[str, int]
    unlatched_share: float
    t0: float
    t1: float

    def rss_lines(self) -> list[str]:
        return [f"{name} RSS {self.rss_before_kib[name]} -> {self.rss_after_kib[name]} KiB "
                f"({self.rss_after_kib[name] - self.rss_before_kib[name]:+d} KiB)" for name in self.rss_before_kib]


def fuzz_run(hil: Hil, watch: BusWatch, frames: int, *, seed: int = 0, warmup: int = 0, error_share: float = 0.0,
             pause_s: float = 0.002, progress: Callable[[int], None] | None = None) -> FuzzRun:
    """Inject ``warmup`` then ``frames`` hostile frames into a running, active HIL.

    The RSS "before" is read after the warm-up (first-use allocations are not growth);
    the watch's record is cleared there too when ``warmup`` is given (the caller's own
    memory must not be what grows).

    Raises
    ------
    bench.launch.HilError
        The actuator never became active first, or a child died.
    """
    from bench.launch import HilError
    if not wait_active(watch, hil=hil):
        raise HilError("actuator never active before the fuzz")
    fuzzer = Fuzzer(seed, watch=watch, error_share=error_share)
    pids = {name: child.proc.pid for name, child in hil.children.items()}
    if warmup:
        fuzzer.inject(hil.monitor, warmup, pause_s=pause_s)
        watch.clear()
    before = {name: rss_kib(pid) for name, pid in pids.items()}
    t0 = time.monotonic()
    fuzzer.sent = {k: 0 for k in fuzzer.kinds}
    fuzzer.inject(hil.monitor, frames, pause_s=pause_s, progress=progress)
    t1 = time.monotonic()
    after = {name: rss_kib(pid) for name, pid in pids.items()}
    watch.pump(timeout_s=0.1)
    hil.check_children()
    during = [s for s in watch.statuses(t0) if s.rx_s < t1]
    unlatched = sum(not latched(s) for s in during) / len(during) if during else math.nan
    return FuzzRun(dict(fuzzer.sent), dict(fuzzer.refused), frames / max(t1 - t0, 1e-9), before, after,
                   unlatched, t0, t1)


# --- bench scripts: which buses, and a bridge that outlives the HILs on it ------------------

def bench_buses(choice: str) -> list[str]:
    """Buses of ``--bus all|remote|socketcan``: the bridge always; vcan0 where it exists.

    Raises
    ------
    protocols.errors.BusUnavailableError
        ``socketcan`` asked for explicitly and vcan0 is not there.
    """
    from protocols.errors import BusUnavailableError
    from runtime.bus import DEFAULT_CHANNEL, socketcan_problem
    out = ["remote"] if choice in ("all", "remote") else []
    if choice in ("all", "socketcan"):
        problem = socketcan_problem(DEFAULT_CHANNEL)
        if problem is None:
            out.append("socketcan")
        elif choice == "socketcan":
            raise BusUnavailableError(f"socketcan {DEFAULT_CHANNEL} not available ({problem}); "
                                      f"run under scripts/uml-vcan.sh")
        else:
            print(f"socketcan: skipped ({DEFAULT_CHANNEL} not available: {problem}; run under scripts/uml-vcan.sh)")
    return out


@contextlib.contextmanager
def bench_bus(kind: str, fifo_priority: int = 0) -> Iterator[tuple[BusChoice, RemoteBridge | None]]:
    """The bus of ``kind`` and, for ``remote``, the bridge serving it (SCHED_FIFO
    ``fifo_priority`` where permitted, 0: normal scheduling)."""
    from runtime.bus import DEFAULT_CHANNEL
    if kind == "remote":
        with RemoteBridge(fifo_priority=fifo_priority) as bridge:
            yield BusChoice("remote", bridge.url), bridge
    else:
        yield BusChoice("socketcan", DEFAULT_CHANNEL), None
