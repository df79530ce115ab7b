"""Frame codec: every CAN frame of the project goes through the DBC and E2E here.

:class:`Codec` wraps the cantools database of ``protocols/suspension.dbc``:

- :meth:`Codec.encode` takes a message name and its application signals, encodes them
  with ``strict=True``, fills the alive counter of that message and the CRC
  (:class:`protocols.e2e.E2ESender`) and returns a :class:`can.Message`.
- :meth:`Codec.decode` takes any received :class:`can.Message` and never raises for a bad
  frame: error frames, remote frames, unknown IDs, wrong DLC and out-of-range signals are
  counted per reason in :attr:`Codec.counters`, logged at a rate limit and dropped
  (None). A frame on a known ID is checked by the message's
  :class:`protocols.e2e.E2EReceiver` and returned as a :class:`DecodedFrame`; apply it only
  when :attr:`DecodedFrame.usable`.

E2E data IDs (DBC attribute ``E2EDataID``, Profile 1, ``E2E_P01_DATAID_BOTH``):

=====================  ======  =======  ==========
message                CAN ID  data ID  cycle
=====================  ======  =======  ==========
ControllerCommand      0x100   0x5B01   control period (2 ms at 500 Hz)
SensorFrame            0x110   0x5B02   1 ms
AbsorberFrame          0x111   0x5B05   1 ms (just before the SensorFrame of its PlantStep)
RoadPreview            0x112   0x5B06   2 ms, only with a preview (just before the AbsorberFrame)
ActuatorStatus         0x120   0x5B03   10 ms
ControllerHeartbeat    0x180   0x5B04   100 ms
=====================  ======  =======  ==========

Quantisation: a decoded value differs from the encoded one by at most half of the
signal's scale (:func:`signal_resolutions`), e.g. Duty 2e-5, Travel 1e-5 m, SprungAcc
0.01 m/s^2, TargetDamping 2 N*s/m.
"""

from __future__ import annotations

import collections
import enum
import functools
import importlib.resources
import logging
import math
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import can
import cantools
import cantools.database
from cantools.database.can import Database, Message

from protocols.e2e import E2EConfig, E2EReceiver, E2EResult, E2ESender, E2EState, Status, is_usable
from protocols.errors import ConfigError, SbdsError
from protocols.ratelog import RateLimitedLog
from protocols.value_tables import ENUM_SIGNALS

logger = logging.getLogger(__name__)

#: The DBC shipped with the package (loaded through importlib.resources).
DBC_RESOURCE = "suspension.dbc"
#: Signals of the E2E header, filled by the codec, never by the caller.
HEADER_SIGNALS = ("E2E_CRC", "AliveCounter")
#: DBC message attribute holding the 16-bit E2E data ID.
DATA_ID_ATTRIBUTE = "E2EDataID"
#: Drop reasons counted in :attr:`Codec.counters` (besides the E2E statuses).
DROP_REASONS = ("error_frame", "remote_frame", "unknown_id", "wrong_dlc", "out_of_range", "ignored")


class FrameError(SbdsError, ValueError):
    """A frame cannot be encoded: unknown message, missing/unknown or out-of-range signal."""


#: Counter key of each E2E status.
_STATUS_KEYS: Mapping[Status, str] = {s: s.value for s in Status}


class DecodedFrame(NamedTuple):
    """A frame on a known ID with the right length, after the E2E check.

    ``signals`` is empty for WRONG_CRC (unauthenticated data is never decoded); it holds
    the application signals (no header) for every other status.
    """

    name: str
    signals: dict[str, Any]
    status: Status
    state: E2EState

    @property
    def usable(self) -> bool:
        """True when the frame may be applied: OK or OK_SOME_LOST in a VALID stream."""
        return is_usable(self.status, self.state)


@functools.lru_cache(maxsize=8)
def _load(path: str | None) -> Database:
    if path is None:
        text = importlib.resources.files("protocols").joinpath(DBC_RESOURCE).read_text(encoding="utf-8")
        db = cantools.database.load_string(text, database_format="dbc", strict=True)
    else:
        db = cantools.database.load_file(path, database_format="dbc", strict=True)
    assert isinstance(db, Database)
    return db


def load_database(path: str | Path | None = None) -> Database:
    """Load (and cache) the DBC; the packaged ``suspension.dbc`` when ``path`` is None.

    Raises
    ------
    ConfigError
        Missing file or a DBC cantools rejects.
    """
    try:
        return _load(None if path is None else str(path))
    except FileNotFoundError as exc:
        raise ConfigError("file not found (expected a DBC file)", file=str(path)) from exc
    except Exception as exc:  # cantools raises several parser error types
        raise ConfigError(f"not a valid DBC: {exc}".splitlines()[0], file=str(path or DBC_RESOURCE)) from exc


def signal_resolutions(db: Database | None = None) -> dict[str, dict[str, float]]:
    """Quantisation step (the scale) of every application signal, per message.

    A value survives encode/decode within half its step.

    Parameters
    ----------
    db : Database, optional
        Defaults to the packaged DBC.

    Returns
    -------
    dict
        ``{message: {signal: step}}`` in the signal's unit.
    """
    db = db or load_database()
    return {m.name: {s.name: float(s.scale) for s in m.signals if s.name not in HEADER_SIGNALS}
            for m in db.messages}


def _signal_limits(message: Message) -> list[tuple[str, float, float, float, float, dict[int, Any] | None]]:
    """Per application signal of ``message``: name, accepted low/high (half a step of slack:
    raw * scale can miss a limit by a rounding ulp), clamp low/high, and for an enum
    signal its members by value (None otherwise)."""
    out = []
    for sig in message.signals:
        if sig.name in HEADER_SIGNALS:
            continue
        half_step = abs(float(sig.scale)) / 2.0
        lo = -math.inf if sig.minimum is None else float(sig.minimum)
        hi = math.inf if sig.maximum is None else float(sig.maximum)
        enum_type = ENUM_SIGNALS.get(sig.name)
        members = {int(m): m for m in enum_type} if enum_type is not None else None
        out.append((sig.name, lo - half_step, hi + half_step, lo, hi, members))
    return out


class Codec:
    """Encode and decode every DBC message with E2E protection; drop bad frames.

    Parameters
    ----------
    dbc_path : str or Path, optional
        A DBC file; the packaged one when None.
    e2e_config : E2EConfig, optional
        Receive thresholds for every stream.
    receives : iterable of str, optional
        Messages this side consumes; frames of other known messages are counted as
        ``ignored`` and dropped (e.g. the controller's own commands). None: all.
    clock : callable
        Monotonic time in seconds, for the E2E timeout and the log rate limit.
    log_interval_s : float
        Minimum time between two log records of the same drop reason.

    Raises
    ------
    ConfigError
        Bad DBC, a message without a valid data ID, or an unknown name in ``receives``.
    """

    def __init__(self, dbc_path: str | Path | None = None, *, e2e_config: E2EConfig | None = None,
                 receives: Iterable[str] | None = None, clock: Callable[[], float] = time.monotonic,
                 log_interval_s: float = 1.0) -> None:
        self.db = load_database(dbc_path)
        self.clock = clock
        self.e2e_config = e2e_config or E2EConfig()
        self._by_name: dict[str, Message] = {m.name: m for m in self.db.messages}
        self._by_id: dict[int, Message] = {m.frame_id: m for m in self.db.messages if not m.is_extended_frame}
        self._limits = {m.name: _signal_limits(m) for m in self.db.messages}
        self._data_ids = {m.name: self._read_data_id(m) for m in self.db.messages}
        self._app_defs = {m.name: tuple(s for s in m.signals if s.name not in HEADER_SIGNALS)
                          for m in self.db.messages}
        self._app_signals = {name: tuple(s.name for s in defs) for name, defs in self._app_defs.items()}
        self._app_set = {name: frozenset(sigs) for name, sigs in self._app_signals.items()}
        wanted = set(self._by_name) if receives is None else set(receives)
        unknown = wanted - set(self._by_name)
        if unknown:
            raise ConfigError(f"unknown message {sorted(unknown)[0]!r}; allowed: {', '.join(self._by_name)}",
                              key="receives")
        self.receives = frozenset(wanted)
        self._senders: dict[str, E2ESender] = {}
        now = clock()
        self._receivers = {n: E2EReceiver(self._data_ids[n], self.e2e_config, now_s=now) for n in sorted(wanted)}
        self.counters: collections.Counter[str] = collections.Counter()
        self.ratelog = RateLimitedLog(logger, interval_s=log_interval_s, clock=clock)

    @staticmethod
    def _read_data_id(message: Message) -> int:
        attr = (message.dbc.attributes if message.dbc else {}).get(DATA_ID_ATTRIBUTE)
        value = getattr(attr, "value", None)
        if not isinstance(value, int) or not 0 < value <= 0xFFFF:
            raise ConfigError(f"message {message.name} lacks a {DATA_ID_ATTRIBUTE} attribute in 1..65535",
                              key=message.name)
        return value

    # --- the contract -----------------------------------------------------------------

    @property
    def names(self) -> tuple[str, ...]:
        """All message names of the DBC."""
        return tuple(self._by_name)

    def message(self, name: str) -> Message:
        """The cantools message ``name``.

        Raises
        ------
        FrameError
            Unknown message name.
        """
        try:
            return self._by_name[name]
        except KeyError:
            raise FrameError(f"unknown message {name!r}; allowed: {', '.join(self._by_name)}") from None

    def frame_id(self, name: str) -> int:
        """11-bit CAN ID of message ``name``."""
        return int(self.message(name).frame_id)

    def data_id(self, name: str) -> int:
        """E2E data ID of message ``name``."""
        self.message(name)
        return self._data_ids[name]

    def cycle_time_s(self, name: str) -> float:
        """Nominal cycle time of message ``name`` (DBC GenMsgCycleTime)."""
        return float(self.message(name).cycle_time or 0) / 1000.0

    def signal_names(self, name: str) -> tuple[str, ...]:
        """Application signals of ``name`` (what :meth:`encode` needs; no header)."""
        self.message(name)
        return self._app_signals[name]

    def sender(self, name: str) -> E2ESender:
        """The E2E sender (alive counter) of message ``name``, created on first use."""
        if name not in self._senders:
            self._senders[name] = E2ESender(self.data_id(name))
        return self._senders[name]

    def receiver(self, name: str) -> E2EReceiver:
        """The E2E receiver of message ``name``.

        Raises
        ------
        FrameError
            ``name`` is not among the messages this codec receives.
        """
        try:
            return self._receivers[name]
        except KeyError:
            raise FrameError(f"message {name!r} is not received here; allowed: "
                             f"{', '.join(sorted(self._receivers))}") from None

    def reset_receivers(self, now_s: float, names: Iterable[str] | None = None) -> None:
        """Start the receive streams ``names`` (default: every one this codec checks) afresh
        at ``now_s``: E2E state INIT, no counter history (a restart, a new test or run).

        Raises
        ------
        FrameError
            A name among those not received here.
        """
        for name in (tuple(self._receivers) if names is None else names):
            self.receiver(name).reset(now_s)

    # --- send side ----------------------------------------------------------------------

    def encode(self, name: str, signals: Mapping[str, Any], *, saturate: bool = False) -> can.Message:
        """Encode, protect and wrap one frame of message ``name``.

        Parameters
        ----------
        name : str
            Message name from the DBC.
        signals : mapping
            Every application signal of the message (no E2E_CRC / AliveCounter), in
            DBC units; enum signals accept the IntEnum members.
        saturate : bool
            Clip values to the DBC range instead of raising (a saturating sensor).

        Returns
        -------
        can.Message
            11-bit, classic CAN, with this message's next alive counter and its CRC.

        Raises
        ------
        FrameError
            Unknown message, missing or unknown signal, non-finite or out-of-range value.
        """
        message = self.message(name)
        if signals.keys() != self._app_set[name]:
            wanted = self._app_signals[name]
            extra = set(signals) - set(wanted)
            if extra:
                raise FrameError(f"{name}: unknown signal {sorted(extra)[0]!r}; allowed: {', '.join(wanted)}")
            missing = [s for s in wanted if s not in signals]
            raise FrameError(f"{name}: missing signal(s) {', '.join(missing)}")
        # The header is written by protect() below (its bits start at 0).
        values = {"E2E_CRC": 0, "AliveCounter": 0}
        for sig in self._app_defs[name]:
            values[sig.name] = self._checked(name, sig, signals[sig.name], saturate)
        try:
            # Not strict: _checked above is the range check (cantools' strict one repeats it,
            # at a third of this call's CPU); every DBC signal has a range its bits hold
            # (tests/test_dbc.py), so nothing can wrap.
            data = bytearray(message.encode(values, strict=False))
        except Exception as exc:  # cantools EncodeError and friends: a contract bug
            raise FrameError(f"{name}: cannot encode: {exc}") from exc
        self.sender(name).protect(data)
        return can.Message(arbitration_id=message.frame_id, data=data, is_extended_id=False)

    @staticmethod
    def _checked(name: str, sig: Any, value: Any, saturate: bool) -> Any:
        if isinstance(value, bool):
            value = int(value)  # 1-bit flags
        if not isinstance(value, (int, float)):
            raise FrameError(f"{name}.{sig.name}: expected a number, got {type(value).__name__}")
        if not math.isfinite(value):
            raise FrameError(f"{name}.{sig.name}: {value} is not finite")
        lo, hi = sig.minimum, sig.maximum
        if lo is not None and value < lo or hi is not None and value > hi:
            if not saturate:
                unit = f" {sig.unit}" if sig.unit else ""
                raise FrameError(f"{name}.{sig.name} = {value}{unit} is out of range; "
                                 f"allowed: [{lo}, {hi}]{unit}")
            value = min(max(value, lo), hi)
        return int(value) if isinstance(value, enum.IntEnum) else value

    # --- receive side -------------------------------------------------------------------

    def decode(self, msg: can.Message, now_s: float | None = None) -> DecodedFrame | None:
        """Check and decode one received frame; never raises for a bad frame.

        Parameters
        ----------
        msg : can.Message
            Anything a bus delivered.
        now_s : float, optional
            Receive time in the codec's clock; ``clock()`` when None.

        Returns
        -------
        DecodedFrame or None
            None when the frame was dropped (see :data:`DROP_REASONS`, counted in
            :attr:`counters`); otherwise the E2E verdict, with signals unless WRONG_CRC.
        """
        # Error frames pass every filter: branch on them before anything else.
        if msg.is_error_frame:
            return self._drop("error_frame", "error frame received (id 0x%X)", msg.arbitration_id)
        if msg.is_remote_frame:
            return self._drop("remote_frame", "remote frame 0x%X dropped", msg.arbitration_id)
        message = None if msg.is_extended_id else self._by_id.get(msg.arbitration_id)
        if message is None:
            return self._drop("unknown_id", "unknown id 0x%X (extended=%s) dropped", msg.arbitration_id,
                              msg.is_extended_id)
        name = message.name
        if name not in self._receivers:
            self.counters["ignored"] += 1
            return None
        data = bytes(msg.data)
        if msg.is_fd or len(data) != message.length or msg.dlc != message.length:
            return self._drop("wrong_dlc", "%s with %d bytes (dlc %d, fd=%s) dropped; expected %d", name,
                              len(data), msg.dlc, msg.is_fd, message.length)
        now = self.clock() if now_s is None else now_s
        receiver = self._receivers[name]
        status = receiver.classify(data)
        if status is Status.WRONG_CRC:
            result = receiver.check(data, now, status)
            self.counters[_STATUS_KEYS[result.status]] += 1
            self.ratelog("wrong_crc", logging.WARNING, "%s: E2E CRC mismatch, frame not applied", name)
            return DecodedFrame(name, {}, result.status, result.state)
        signals = self._decode_signals(message, data, name)
        if signals is None:
            # Authentic but outside the contract: a sender bug; like a lost frame to E2E.
            return self._drop("out_of_range", "%s: signal out of DBC range, frame dropped", name)
        result = receiver.check(data, now, status)
        self.counters[_STATUS_KEYS[result.status]] += 1
        if result.status in (Status.REPEATED, Status.WRONG_SEQUENCE):
            self.ratelog(result.status.value, logging.WARNING, "%s: E2E %s (counter %d)", name,
                         result.status.value, data[1] & 0x0F)
        return DecodedFrame(name, signals, result.status, result.state)

    def _decode_signals(self, message: Message, data: bytes, name: str) -> dict[str, Any] | None:
        try:
            raw = message.decode(data, decode_choices=False, scaling=True)
        except Exception:  # a DBC/cantools mismatch must not escape the receive path
            return None
        out: dict[str, Any] = {}
        for name, lo_ok, hi_ok, lo, hi, members in self._limits[name]:
            value = raw[name]
            if not lo <= value <= hi:
                if not lo_ok <= value <= hi_ok:  # NaN fails here too
                    return None
                value = lo if value < lo else hi
            if members is not None:
                value = members.get(int(value))
                if value is None:  # a raw value the value table does not name
                    return None
            out[name] = value
        return out

    def poll(self, now_s: float | None = None) -> dict[str, E2EResult]:
        """Feed NO_NEW_DATA into every received stream that has been silent too long.

        Parameters
        ----------
        now_s : float, optional
            Current time in the codec's clock; ``clock()`` when None.

        Returns
        -------
        dict
            ``{message: result}`` for the streams that timed out in this call.
        """
        now = self.clock() if now_s is None else now_s
        out: dict[str, E2EResult] = {}
        for name, receiver in self._receivers.items():
            result = receiver.poll(now)
            if result is not None:
                self.counters[_STATUS_KEYS[result.status]] += 1
                out[name] = result
        return out

    def state(self, name: str) -> E2EState:
        """Current E2E receive state of message ``name``.

        Raises
        ------
        FrameError
            ``name`` is not received by this codec.
        """
        return self.receiver(name).state

    def _drop(self, reason: str, msg: str, *args: Any) -> None:
        self.counters[reason] += 1
        self.ratelog(reason, logging.WARNING, msg, *args)
        return None
