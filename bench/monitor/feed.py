"""What the live monitor knows: every frame on the bus, decoded through the DBC, as time series.

A :class:`BusFeed` listens on a bus it cannot send on (:class:`runtime.bus.ListenOnlyBus`),
decodes every frame with the project's :class:`~protocols.can_codec.Codec` (one E2E receiver
per stream) in a receive thread, and keeps the last ``history_s`` of each stream's signals
in a :class:`Table` on the frames' bus stamps. It adds what the bus does not carry but its
frames give (:data:`DERIVED_COLUMNS`), and an event log of what a rig engineer must not miss
(mode and state changes, fault bits set and cleared, E2E state changes and errors).
The page (:mod:`bench.monitor.page`) only reads from it.
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import math
import threading
import time
from collections.abc import Callable, Mapping
from types import TracebackType
from typing import Any

import can
import numpy as np

from controller.damping import ActuatorModel, load_actuator_model
from protocols.can_codec import DROP_REASONS, Codec
from protocols.e2e import E2EConfig, E2EState, Status
from protocols.errors import BusUnavailableError
from protocols.value_tables import ActuatorFaultBits, ControllerFaultBits, ControllerState, Mode
from runtime.bus import ListenOnlyBus

#: The streams the monitor decodes, with the signals it keeps of each (DBC names).
STREAM_COLUMNS: Mapping[str, tuple[str, ...]] = {
    "SensorFrame": ("SprungAcc", "Travel"),
    "AbsorberFrame": ("RockerAngle", "MotorSpeed"),
    "ControllerCommand": ("RequestedMode", "Duty", "TargetDamping", "ControllerFault"),
    "ActuatorStatus": ("Mode", "AppliedDuty", "MotorSpeed", "MotorCurrent", "DcVoltage", "StorageSoc", "FaultBits"),
    "ControllerHeartbeat": ("State", "PeriodErrorP99Us", "PeriodErrorMaxUs", "Overruns", "FaultBits"),
}
#: Columns worked out from the frames, per table (``Latency`` is a table of its own: one
#: row per command that answers a SensorFrame seen on the bus).
DERIVED_COLUMNS: Mapping[str, tuple[str, ...]] = {
    "ActuatorStatus": ("DeliveredDamping", "HarvestedPower"),
    "Latency": ("LatencyUs",),
}
#: Every table the feed keeps: the streams and ``Latency``.
TABLES: tuple[str, ...] = (*STREAM_COLUMNS, "Latency")

#: Seconds of every table kept for the page (its longest window) (assumed).
HISTORY_S = 60.0
#: Rows kept per second of history, as a multiple of the stream's DBC cycle: lockstep runs
#: the plant faster than real time (assumed).
RATE_HEADROOM = 2.0
#: A stream is NO_NEW_DATA after this many of its DBC cycles of silence, and never sooner
#: than the E2E default (50 ms): the 100 ms heartbeat must not look lost between two
#: frames (assumed).
NO_DATA_CYCLES = 3.0
#: How often the receive thread feeds the silence check (NO_NEW_DATA) [s] (assumed).
POLL_INTERVAL_S = 0.01
#: Below this motor speed the delivered damping is not worked out: MotorCurrent's 0.5 A
#: step makes it +-(i_g k_theta)^2 kt 0.25 A / |w|, about 5 % of 10 kN*s/m here [rad/s]
#: (derived from the DBC resolution and the actuator model).
MIN_DAMPING_SPEED_RAD_S = 10.0
#: Sensor samples remembered for pairing commands with (about 1 s at 1 kHz; PlantStep
#: wraps after 65536) (assumed).
PAIRING_DEPTH = 1024
#: Events kept for the page's log (assumed).
EVENT_DEPTH = 500
#: How often E2E errors and dropped frames are summed up into one event [s] (assumed).
ERROR_REPORT_INTERVAL_S = 1.0
#: Receive timeout per ``recv`` of the thread: bounds how fast :meth:`BusFeed.stop` returns [s].
RECV_TIMEOUT_S = 0.01


class Table:
    """A ring of rows ``(t, column values...)`` in float64, oldest overwritten first.

    Parameters
    ----------
    columns : sequence of str
        Column names besides the time.
    capacity : int
        Rows kept.
    """

    def __init__(self, columns: tuple[str, ...], capacity: int) -> None:
        self.columns = tuple(columns)
        self.capacity = int(capacity)
        self._rows = np.full((self.capacity, 1 + len(self.columns)), np.nan)
        self._next = 0
        self.count = 0

    def append(self, t_s: float, values: tuple[float, ...]) -> None:
        """Add one row (``values`` in :attr:`columns` order)."""
        self._rows[self._next, 0] = t_s
        self._rows[self._next, 1:] = values
        self._next = (self._next + 1) % self.capacity
        self.count += 1

    def since(self, t0_s: float) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Rows stamped after ``t0_s``, oldest first: their times and each column (copies).

        Only those rows are copied: the ring's two sorted runs are searched in place (the
        page asks ten times a second per session, for a small tail of a large history).
        """
        n = min(self.count, self.capacity)
        runs = [self._rows[:n]] if self.count <= self.capacity else [self._rows[self._next:], self._rows[:self._next]]
        parts = [run[np.searchsorted(run[:, 0], t0_s, side="right"):] for run in runs]
        rows = parts[0].copy() if len(parts) == 1 else np.concatenate(parts)
        return rows[:, 0], {c: rows[:, i + 1] for i, c in enumerate(self.columns)}

    def last(self) -> dict[str, float] | None:
        """The newest row as ``{"t": ..., column: ...}``, None while empty."""
        if not self.count:
            return None
        row = self._rows[(self._next - 1) % self.capacity]
        return {"t": float(row[0]), **{c: float(row[i + 1]) for i, c in enumerate(self.columns)}}


class Severity(enum.Enum):
    """How an event is shown."""

    INFO = "info"
    WARNING = "warning"
    FAULT = "fault"


@dataclasses.dataclass(frozen=True)
class Event:
    """One line of the event log.

    Attributes
    ----------
    t_s : float
        Bus stamp of the frame that showed it (for a silence: :meth:`BusFeed.bus_time`).
    source : str
        The stream (DBC message name).
    text : str
    severity : Severity
    """

    t_s: float
    source: str
    text: str
    severity: Severity


@dataclasses.dataclass(frozen=True)
class FeedStatus:
    """The latest of everything the page shows outside the plots.

    Attributes
    ----------
    mode, requested_mode : Mode or None
        ActuatorStatus.Mode and ControllerCommand.RequestedMode (None before the first).
    controller_state : ControllerState or None
    actuator_faults : ActuatorFaultBits
    controller_faults : ControllerFaultBits
    controller_fault_flag : bool
        ControllerCommand.ControllerFault of the last command.
    e2e : dict
        E2E receive state of every stream.
    frames : dict
        Frames received per stream, and ``dropped`` (error frames, unknown IDs, wrong DLC ...).
    e2e_errors : dict
        Per stream, non-OK statuses counted so far (``{status: n}``).
    last_stamp_s : float
        Newest bus stamp (NaN before the first frame).
    lag_s : float
        Receive time minus bus stamp of the newest frame: how far behind the bus the
        monitor is (NaN before the first frame).
    """

    mode: Mode | None
    requested_mode: Mode | None
    controller_state: ControllerState | None
    actuator_faults: ActuatorFaultBits
    controller_faults: ControllerFaultBits
    controller_fault_flag: bool
    e2e: dict[str, E2EState]
    frames: dict[str, int]
    e2e_errors: dict[str, dict[str, int]]
    last_stamp_s: float
    lag_s: float


def delivered_damping(model: ActuatorModel, motor_current_a: float, motor_speed_rad_s: float) -> float:
    """The absorber's damping from one ActuatorStatus frame [N*s/m], NaN near standstill.

    The motor's torque ``kt i`` through the gear and rocker (motion ratio ``i_g k_theta``)
    is the force ``F = i_g k_theta kt i``; the absorber's velocity is ``w / (i_g k_theta)``;
    so ``c = c0 + (i_g k_theta)^2 kt i / |w|``, friction ``c0`` taken from the controller's
    actuator model (the bus does not carry it).

    Parameters
    ----------
    model : ActuatorModel
        Source of ``i_g``, ``k_theta``, ``kt`` and ``c0``.
    motor_current_a : float
        MotorCurrent (rectified DC current, >= 0).
    motor_speed_rad_s : float
        MotorSpeed of the same frame.

    Returns
    -------
    float
        NaN below :data:`MIN_DAMPING_SPEED_RAD_S`, where the current's resolution makes
        the quotient meaningless.
    """
    speed = abs(motor_speed_rad_s)
    if not speed >= MIN_DAMPING_SPEED_RAD_S:
        return math.nan
    ratio = model.i_g * model.k_theta
    return model.c0 + ratio * ratio * model.kt * motor_current_a / speed


def harvested_power(mode: Mode, dc_voltage_v: float, motor_current_a: float) -> float:
    """Power into the converter [W]: DcVoltage x MotorCurrent in REGEN, 0 in any other mode
    (there the energy heats Rh, Rb or nothing)."""
    return dc_voltage_v * motor_current_a if mode is Mode.REGEN else 0.0


def _changed_bits(kind: type[enum.IntFlag], old: int, new: int) -> list[tuple[str, bool]]:
    """``(name, set?)`` of every bit of ``kind`` that differs between ``old`` and ``new``."""
    out = []
    for bit in kind:
        if (old ^ new) & bit.value:
            out.append((str(bit.name), bool(new & bit.value)))
    return out


class BusFeed:
    """Decode a bus into the monitor's tables, status and events (see the module docstring).

    Parameters
    ----------
    bus : ListenOnlyBus
        Opened by the caller, who also shuts it down (after :meth:`stop`).
    model : ActuatorModel, optional
        Constants for :func:`delivered_damping`; the controller's shipped model when None.
    history_s : float
        Seconds of every table kept.
    e2e_config : E2EConfig, optional
        Receive thresholds; the no-data timeout is raised per stream to
        :data:`NO_DATA_CYCLES` of its cycle.
    clock : callable
        Monotonic time, for the summing of errors and the log's rate limit [s].
    wall_clock : callable
        Wall time: how long the bus has been silent, and the stamp of a frame that came
        without one [s].
    """

    def __init__(self, bus: ListenOnlyBus, *, model: ActuatorModel | None = None, history_s: float = HISTORY_S,
                 e2e_config: E2EConfig | None = None, clock: Callable[[], float] = time.monotonic,
                 wall_clock: Callable[[], float] = time.time) -> None:
        self.bus = bus
        self.model = model or load_actuator_model()
        self.clock = clock
        self.wall_clock = wall_clock
        base = e2e_config or E2EConfig()
        self._codecs: dict[int, Codec] = {}
        self._stream_codec: dict[str, Codec] = {}
        self.tables: dict[str, Table] = {}
        for name, columns in STREAM_COLUMNS.items():
            probe = Codec(receives=[name], clock=clock)
            cycle_s = probe.cycle_time_s(name)
            config = dataclasses.replace(base, no_data_timeout_s=max(base.no_data_timeout_s, NO_DATA_CYCLES * cycle_s))
            codec = Codec(receives=[name], e2e_config=config, clock=clock)
            self._codecs[codec.frame_id(name)] = codec
            self._stream_codec[name] = codec
            rows = max(16, int(history_s / max(cycle_s, 1e-4) * RATE_HEADROOM))
            self.tables[name] = Table(columns + DERIVED_COLUMNS.get(name, ()), rows)
        command_rows = self.tables["ControllerCommand"].capacity
        self.tables["Latency"] = Table(DERIVED_COLUMNS["Latency"], command_rows)
        # Error frames, unknown IDs and remote frames are counted by this one.
        self._fallback = self._stream_codec["SensorFrame"]
        self._lock = threading.Lock()
        self._events: collections.deque[Event] = collections.deque(maxlen=EVENT_DEPTH)
        self.events_total = 0
        self._sensor_stamps: collections.OrderedDict[int, float] = collections.OrderedDict()
        self._latest: dict[str, dict[str, Any]] = {}
        self._e2e_state = {name: E2EState.INIT for name in STREAM_COLUMNS}
        self._reported_errors: dict[str, int] = {}
        self._next_error_report = clock() + ERROR_REPORT_INTERVAL_S
        self._last_stamp = math.nan
        self._last_received = math.nan
        self._lag = math.nan
        self._frames = collections.Counter[str]()
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._error: BaseException | None = None

    # -- lifecycle -------------------------------------------------------------------------
    def start(self) -> BusFeed:
        """Start the receive thread (idempotent)."""
        if self._thread is None:
            self._stopping.clear()
            self._thread = threading.Thread(target=self._run, name="sbds-monitor-feed", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the receive thread (idempotent).

        Raises
        ------
        Exception
            An error the receive thread met (it stopped there).
        """
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stopping.set()
            thread.join()
        self.check()

    def check(self) -> None:
        """Raise the receive thread's error, if it met one (once).

        Raises
        ------
        Exception
            That error.
        """
        if self._error is not None:
            error, self._error = self._error, None
            raise error

    @property
    def running(self) -> bool:
        """Whether the receive thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    def __enter__(self) -> BusFeed:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    def _run(self) -> None:
        next_poll = self.clock()
        try:
            while not self._stopping.is_set():
                try:
                    msg = self.bus.recv(timeout=RECV_TIMEOUT_S)
                except Exception as exc:  # python-can backends raise CanError, OSError, their own
                    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                    raise BusUnavailableError(f"{self.bus.channel_info}: the bus went away ({text})") from exc
                if msg is not None:
                    self.handle(msg)
                now = self.clock()
                if now >= next_poll:
                    self.poll(drained=msg is None)
                    next_poll = now + POLL_INTERVAL_S
        except BaseException as exc:  # kept for stop()/check(), as python-can's Notifier does
            self._error = exc

    # -- decoding --------------------------------------------------------------------------
    def handle(self, msg: can.Message) -> None:
        """Decode one received frame into the tables, status and events.

        The E2E checks run on the frame's bus stamp, not on when the monitor got round to
        it: a monitor that fell behind judges the bus as it was.

        Parameters
        ----------
        msg : can.Message
            Anything the bus delivered (bad frames are counted, never raised).
        """
        codec = self._codecs.get(msg.arbitration_id, self._fallback)
        received_wall = self.wall_clock()
        stamp = float(msg.timestamp) if msg.timestamp and math.isfinite(msg.timestamp) else received_wall
        with self._lock:
            if not stamp <= self._last_stamp:
                self._last_stamp, self._last_received = stamp, received_wall
            self._lag = received_wall - stamp
            frame = codec.decode(msg, stamp)
            if frame is None:
                self._frames["dropped"] += 1
                return
            self._frames[frame.name] += 1
            self._note_state(frame.name, frame.state, stamp)
            if not frame.signals:  # WRONG_CRC: nothing authentic to show
                return
            values = frame.signals
            if frame.name == "SensorFrame":
                self._pair_sensor(int(values["PlantStep"]), stamp)
            elif frame.name == "ControllerCommand":
                self._pair_command(int(values["PlantStep"]), stamp)
            elif frame.name == "ActuatorStatus":
                current = values["MotorCurrent"]
                values = {**values, "DeliveredDamping": delivered_damping(self.model, current, values["MotorSpeed"]),
                          "HarvestedPower": harvested_power(values["Mode"], values["DcVoltage"], current)}
            self._note_changes(frame.name, values, stamp)
            table = self.tables[frame.name]
            table.append(stamp, tuple(float(values[c]) for c in table.columns))

    def bus_time(self, drained: bool) -> float:
        """Now, on the bus stamps' clock: the newest stamp, plus the wall time since it came
        when nothing is waiting in the receive queue (NaN before the first frame)."""
        if not drained:
            return self._last_stamp
        return self._last_stamp + max(0.0, self.wall_clock() - self._last_received)

    def poll(self, *, drained: bool = True, now_s: float | None = None) -> None:
        """Feed silence into the E2E checks (NO_NEW_DATA), and sum E2E errors into events.

        Parameters
        ----------
        drained : bool
            Whether the receive queue is empty (see :meth:`bus_time`).
        now_s : float, optional
            Now on the bus stamps' clock; :meth:`bus_time` when None.
        """
        with self._lock:
            now = self.bus_time(drained) if now_s is None else now_s
            if math.isfinite(now):
                for name, codec in self._stream_codec.items():
                    for result in codec.poll(now).values():
                        self._note_state(name, result.state, now)
            if self.clock() >= self._next_error_report:
                self._next_error_report = self.clock() + ERROR_REPORT_INTERVAL_S
                self._report_errors(now)

    def _pair_sensor(self, step: int, stamp: float) -> None:
        stamps = self._sensor_stamps
        stamps[step] = stamp
        stamps.move_to_end(step)
        if len(stamps) > PAIRING_DEPTH:
            stamps.popitem(last=False)

    def _pair_command(self, step: int, stamp: float) -> None:
        # Only the first command answering a sample counts: later ones repeat the answer.
        sent = self._sensor_stamps.pop(step, None)
        if sent is not None:
            self.tables["Latency"].append(stamp, ((stamp - sent) * 1e6,))

    def _event(self, t_s: float, source: str, text: str, severity: Severity) -> None:
        self._events.append(Event(t_s, source, text, severity))
        self.events_total += 1

    def _note_state(self, name: str, state: E2EState, t_s: float) -> None:
        old = self._e2e_state[name]
        if state is not old:
            self._e2e_state[name] = state
            severity = Severity.FAULT if state is E2EState.INVALID else Severity.INFO
            self._event(t_s, name, f"E2E {old.name} -> {state.name}", severity)

    def _note_changes(self, name: str, values: Mapping[str, Any], t_s: float) -> None:
        old = self._latest.get(name)
        self._latest[name] = dict(values)
        if name == "ActuatorStatus":
            self._note_enum(name, "mode", old["Mode"] if old else None, values["Mode"], t_s,
                            Severity.WARNING if values["Mode"] is Mode.PASSIVE else Severity.INFO)
            self._note_bits(name, ActuatorFaultBits, old["FaultBits"] if old else 0, values["FaultBits"], t_s)
        elif name == "ControllerCommand":
            self._note_enum(name, "requested mode", old["RequestedMode"] if old else None, values["RequestedMode"], t_s,
                            Severity.INFO)
            was = bool(old["ControllerFault"]) if old else False
            if bool(values["ControllerFault"]) != was:
                self._event(t_s, name, f"ControllerFault {'set' if not was else 'cleared'}",
                            Severity.FAULT if not was else Severity.INFO)
        elif name == "ControllerHeartbeat":
            state = values["State"]
            bad = state in (ControllerState.FAULT, ControllerState.PASSIVE)
            self._note_enum(name, "state", old["State"] if old else None, state, t_s,
                            Severity.WARNING if bad else Severity.INFO)
            self._note_bits(name, ControllerFaultBits, old["FaultBits"] if old else 0, values["FaultBits"], t_s)

    def _note_enum(self, name: str, what: str, old: Any, new: Any, t_s: float, severity: Severity) -> None:
        if old is None:
            self._event(t_s, name, f"{what} {new.name}", severity)
        elif new is not old:
            self._event(t_s, name, f"{what} {old.name} -> {new.name}", severity)

    def _note_bits(self, name: str, kind: type[enum.IntFlag], old: int, new: int, t_s: float) -> None:
        for bit, is_set in _changed_bits(kind, int(old), int(new)):
            self._event(t_s, name, f"fault {bit} {'set' if is_set else 'cleared'}",
                        Severity.FAULT if is_set else Severity.INFO)

    def _error_counts(self) -> dict[str, dict[str, int]]:
        out: dict[str, dict[str, int]] = {}
        for name, codec in self._stream_codec.items():
            # Silence is not an error of a frame: it shows as the stream's state (INVALID).
            counts = {s.value: codec.counters[s.value] for s in Status if s not in (Status.OK, Status.NO_NEW_DATA)}
            out[name] = {k: n for k, n in counts.items() if n}
        dropped = collections.Counter[str]()
        for codec in self._stream_codec.values():
            for reason in DROP_REASONS:
                dropped[reason] += codec.counters[reason]
        out["dropped"] = {k: n for k, n in dropped.items() if n and k != "ignored"}
        return out

    def _report_errors(self, t_s: float) -> None:
        for name, counts in self._error_counts().items():
            for status, n in counts.items():
                key = f"{name}.{status}"
                new = n - self._reported_errors.get(key, 0)
                if new > 0:
                    self._reported_errors[key] = n
                    severity = Severity.INFO if status == Status.OK_SOME_LOST.value else Severity.WARNING
                    what = "frames" if name == "dropped" else "E2E"
                    self._event(t_s, name, f"{what} {status} x{new}", severity)

    # -- what the page reads ---------------------------------------------------------------
    def since(self, table: str, t0_s: float) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Rows of ``table`` (one of :data:`TABLES`) stamped after ``t0_s``."""
        with self._lock:
            return self.tables[table].since(t0_s)

    def last(self, table: str) -> dict[str, float]:
        """The newest row of ``table`` as ``{"t": ..., column: ...}`` (empty before the first)."""
        with self._lock:
            return self.tables[table].last() or {}

    def events_since(self, total: int) -> tuple[list[Event], int]:
        """Events after the first ``total`` ever logged, and the new total."""
        with self._lock:
            fresh = min(self.events_total - total, len(self._events))
            return (list(self._events)[len(self._events) - fresh:] if fresh > 0 else []), self.events_total

    def status(self) -> FeedStatus:
        """The latest mode, states, faults and counts (a consistent copy)."""
        with self._lock:
            act = self._latest.get("ActuatorStatus", {})
            cmd = self._latest.get("ControllerCommand", {})
            beat = self._latest.get("ControllerHeartbeat", {})
            return FeedStatus(
                mode=act.get("Mode"), requested_mode=cmd.get("RequestedMode"), controller_state=beat.get("State"),
                actuator_faults=ActuatorFaultBits(int(act.get("FaultBits", 0))),
                controller_faults=ControllerFaultBits(int(beat.get("FaultBits", 0))),
                controller_fault_flag=bool(cmd.get("ControllerFault", 0)),
                e2e=dict(self._e2e_state), frames=dict(self._frames), e2e_errors=self._error_counts(),
                last_stamp_s=self._last_stamp, lag_s=self._lag)
