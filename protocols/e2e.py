"""AUTOSAR E2E Profile 1 protection: what the ``autosar-e2e`` package lacks.

The package computes and checks the CRC (CRC-8 SAE J1850, poly 0x1D, over the 16-bit
data ID and the payload; :func:`e2e.p01.e2e_p01_protect` / ``e2e_p01_check``). This module
adds the rest of the profile, pure and without I/O (the caller passes the time in):

- :class:`E2ESender`: owns the 4-bit alive counter (0..14, wraps 14 -> 0) of one message.
- :class:`E2EReceiver`: classifies each received payload (:class:`Status`) and feeds a
  windowed state machine (:class:`E2EState` INIT / VALID / INVALID) with the named
  thresholds of :class:`E2EConfig`, after AUTOSAR's E2E_SM.

Header layout (Profile 1, ``E2E_P01_DATAID_BOTH``): CRC in byte 0, counter in the low
nibble of byte 1; the DBC declares both as the signals ``E2E_CRC`` and ``AliveCounter``.
The data ID of each message is the DBC attribute ``E2EDataID`` (see protocols/can_codec).

Only a payload whose status is OK or OK_SOME_LOST while the state is VALID may be applied
(:attr:`E2EResult.usable`). A stuck or replayed counter yields REPEATED or WRONG_SEQUENCE,
neither of which counts as OK, so such a stream falls to INVALID and is never applied.
"""

from __future__ import annotations

import collections
import dataclasses
import enum
from collections.abc import Iterable
from typing import NamedTuple

import e2e.p01

from protocols.errors import ConfigError

#: Number of distinct alive-counter values in Profile 1 (0..14; 15 is never sent).
COUNTER_MODULO = 15
#: Bytes of the Profile 1 header (CRC + counter byte).
HEADER_BYTES = 2


class Status(enum.Enum):
    """Classification of one received payload (or of a missing one)."""

    OK = "ok"                          # counter advanced by exactly 1
    OK_SOME_LOST = "ok_some_lost"      # advanced by 2..max_delta_counter: frames lost
    REPEATED = "repeated"              # same counter as the previous good frame
    WRONG_SEQUENCE = "wrong_sequence"  # jumped further than max_delta_counter (or back)
    WRONG_CRC = "wrong_crc"            # CRC mismatch: corrupted, or another data ID
    NO_NEW_DATA = "no_new_data"        # nothing arrived within no_data_timeout_s


class E2EState(enum.Enum):
    """Receive state of one protected stream."""

    INIT = "init"        # not enough evidence yet (start, or after reset())
    VALID = "valid"      # enough recent OK frames, few enough errors
    INVALID = "invalid"  # the stream must not be used


#: Statuses that count as a good frame in the window.
OK_STATUSES = frozenset({Status.OK, Status.OK_SOME_LOST})
#: Statuses that count as an error in the window. REPEATED and NO_NEW_DATA count as
#: neither: they only push good frames out of the window (AUTOSAR E2E_SM does the same).
ERROR_STATUSES = frozenset({Status.WRONG_CRC, Status.WRONG_SEQUENCE})


#: Allowed range of each E2EConfig threshold (inclusive; no_data_timeout_s must be > 0).
_CONFIG_RANGES: dict[str, tuple[float, float]] = {
    "max_delta_counter": (1, COUNTER_MODULO - 1), "window_size": (1, 64), "min_ok_init": (1, 64),
    "max_error_init": (0, 64), "min_ok_valid": (1, 64), "max_error_valid": (0, 64), "min_ok_invalid": (1, 64),
    "max_error_invalid": (0, 64), "no_data_timeout_s": (0.0, float("inf")),
}


@dataclasses.dataclass(frozen=True)
class E2EConfig:
    """Thresholds of the receive classification and state machine (AUTOSAR names in brackets).

    The window holds the statuses of the last ``window_size`` checks; in each state the
    stream is (or becomes) VALID only while the window holds at least the state's
    ``min_ok_*`` good statuses and at most its ``max_error_*`` errors.

    Attributes
    ----------
    max_delta_counter : int
        Largest counter step still OK_SOME_LOST [MaxDeltaCounter].
    window_size : int
        Statuses kept for the decision [WindowSize].
    min_ok_init, max_error_init : int
        OKs to leave INIT for VALID, errors tolerated there [MinOkStateInit, MaxErrorStateInit].
    min_ok_valid, max_error_valid : int
        OKs needed to stay VALID, errors tolerated [MinOkStateValid, MaxErrorStateValid].
    min_ok_invalid, max_error_invalid : int
        OKs to leave INVALID, errors tolerated [MinOkStateInvalid, MaxErrorStateInvalid].
    no_data_timeout_s : float
        Silence after which :meth:`E2EReceiver.poll` reports NO_NEW_DATA [s].

    Raises
    ------
    ConfigError
        A value out of its range, or a ``min_ok_*`` / ``max_error_*`` threshold larger than
        ``window_size``.
    """

    max_delta_counter: int = 2
    window_size: int = 8
    min_ok_init: int = 3
    max_error_init: int = 0
    min_ok_valid: int = 3
    max_error_valid: int = 2
    min_ok_invalid: int = 5
    max_error_invalid: int = 0
    no_data_timeout_s: float = 0.05

    def __post_init__(self) -> None:
        for name, (lo, hi) in _CONFIG_RANGES.items():
            value = getattr(self, name)
            open_low = name == "no_data_timeout_s"
            if not ((value > lo if open_low else value >= lo) and value <= hi):
                low = f"({lo:g}" if open_low else f"[{lo:g}"
                raise ConfigError(f"{value} is out of range; allowed: {low}, {hi:g}]", key=name)
        for name in ("min_ok_init", "min_ok_valid", "min_ok_invalid",
                     "max_error_init", "max_error_valid", "max_error_invalid"):
            if getattr(self, name) > self.window_size:
                raise ConfigError(f"{getattr(self, name)} exceeds window_size {self.window_size}; "
                                  f"allowed: 0..window_size", key=name)


def crc_ok(data: bytes | bytearray, data_id: int) -> bool:
    """Whether the Profile 1 CRC in byte 0 of ``data`` matches ``data_id`` and the payload.

    Parameters
    ----------
    data : bytes
        The whole frame payload (at least :data:`HEADER_BYTES`).
    data_id : int
        16-bit data ID of the message.

    Returns
    -------
    bool
        False also for a payload too short to hold the header.
    """
    if len(data) < HEADER_BYTES:
        return False
    # The package insists on a mutable buffer even for checking.
    return bool(e2e.p01.e2e_p01_check(bytearray(data), data_id))


def counter_of(data: bytes | bytearray) -> int:
    """The alive counter (low nibble of byte 1) of a Profile 1 payload."""
    return data[1] & 0x0F


class E2ESender:
    """Alive counter and CRC of one transmitted message.

    Parameters
    ----------
    data_id : int
        16-bit data ID of the message (0..65535).
    first_counter : int
        Counter of the first protected frame (0..14).

    Raises
    ------
    ConfigError
        Data ID or first counter out of range.
    """

    def __init__(self, data_id: int, *, first_counter: int = 0) -> None:
        if not 0 <= data_id <= 0xFFFF:
            raise ConfigError(f"data ID {data_id} out of range; allowed: 0..65535")
        if not 0 <= first_counter < COUNTER_MODULO:
            raise ConfigError(f"counter {first_counter} out of range; allowed: 0..{COUNTER_MODULO - 1}")
        self.data_id = data_id
        self.counter = first_counter

    def protect(self, data: bytearray) -> None:
        """Write the current counter and the CRC into ``data`` in place, then advance.

        Parameters
        ----------
        data : bytearray
            The frame payload (at least :data:`HEADER_BYTES`); byte 0 and the low nibble
            of byte 1 are overwritten.
        """
        data[1] = (data[1] & 0xF0) | self.counter
        # The counter is ours (deterministic first value); the package only does the CRC.
        e2e.p01.e2e_p01_protect(data, self.data_id, increment_counter=False)
        self.counter = (self.counter + 1) % COUNTER_MODULO


def is_usable(status: Status, state: E2EState) -> bool:
    """Whether a payload of ``status`` may be applied in a stream in ``state``: a good
    status (OK, OK_SOME_LOST) in a VALID stream."""
    return status in OK_STATUSES and state is E2EState.VALID


class E2EResult(NamedTuple):
    """Outcome of one :meth:`E2EReceiver.check` or :meth:`E2EReceiver.poll` (a named
    tuple: one is made for every received frame, on the control loop's path)."""

    status: Status
    state: E2EState

    @property
    def usable(self) -> bool:
        """True when this payload may be applied (:func:`is_usable`)."""
        return is_usable(self.status, self.state)


class E2EReceiver:
    """Receive-side check of one protected stream: classification plus state machine.

    Parameters
    ----------
    data_id : int
        16-bit data ID the sender protects with.
    config : E2EConfig, optional
        Thresholds; defaults to ``E2EConfig()``.
    now_s : float
        Time of creation, in the caller's clock, for the first NO_NEW_DATA timeout.
    """

    def __init__(self, data_id: int, config: E2EConfig | None = None, *, now_s: float = 0.0) -> None:
        self.data_id = data_id
        self.config = config or E2EConfig()
        self._window: collections.deque[Status] = collections.deque(maxlen=self.config.window_size)
        self._window_ok = self._window_errors = 0
        self.state = E2EState.INIT
        self._last_counter: int | None = None
        self._last_rx_s = now_s
        self.counts: collections.Counter[Status] = collections.Counter()

    def reset(self, now_s: float) -> None:
        """Forget history: state INIT, next frame's counter accepted as the start."""
        self._window.clear()
        self._window_ok = self._window_errors = 0
        self.state = E2EState.INIT
        self._last_counter = None
        self._last_rx_s = now_s

    def classify(self, data: bytes | bytearray) -> Status:
        """Status of ``data`` against the previous good frame (no state change).

        Parameters
        ----------
        data : bytes
            The received payload.

        Returns
        -------
        Status
            WRONG_CRC, REPEATED, OK, OK_SOME_LOST or WRONG_SEQUENCE. The first good frame
            after start or :meth:`reset` is OK (there is nothing to compare it with).
        """
        if not crc_ok(data, self.data_id):
            return Status.WRONG_CRC
        counter = counter_of(data)  # never 15: the package's check rejects it
        if self._last_counter is None:
            return Status.OK
        delta = (counter - self._last_counter) % COUNTER_MODULO
        if delta == 0:
            return Status.REPEATED
        if delta == 1:
            return Status.OK
        if delta <= self.config.max_delta_counter:
            return Status.OK_SOME_LOST
        return Status.WRONG_SEQUENCE

    def check(self, data: bytes | bytearray, now_s: float, status: Status | None = None) -> E2EResult:
        """Classify one received payload and update the state machine.

        Parameters
        ----------
        data : bytes
            The received payload.
        now_s : float
            Receive time in the caller's clock (for :meth:`poll`'s timeout).
        status : Status, optional
            :meth:`classify` of ``data`` when the caller has just asked for it (nothing
            changed in between): it is not worked out again.

        Returns
        -------
        E2EResult
            The status of this payload and the state after it.
        """
        if status is None:
            status = self.classify(data)
        if status is not Status.WRONG_CRC:
            # Resynchronise on any authentic frame, so a stream that skipped ahead
            # recovers after one WRONG_SEQUENCE instead of never.
            self._last_counter = counter_of(data)
            self._last_rx_s = now_s
        return self._feed(status)

    def poll(self, now_s: float) -> E2EResult | None:
        """Report NO_NEW_DATA when nothing authentic arrived for ``no_data_timeout_s``.

        Call it once per consumer cycle; each call past the timeout feeds one NO_NEW_DATA
        into the window.

        Parameters
        ----------
        now_s : float
            Current time in the caller's clock.

        Returns
        -------
        E2EResult or None
            None while the stream is not silent, and while it has not started: a stream
            that never delivered a frame stays INIT (its consumer's own start-up timeout
            judges it), so when it starts it validates like a fresh one, whenever that is.
        """
        if self._last_counter is None and self.state is E2EState.INIT:
            return None
        if now_s - self._last_rx_s < self.config.no_data_timeout_s:
            return None
        return self._feed(Status.NO_NEW_DATA)

    def _feed(self, status: Status) -> E2EResult:
        self.counts[status] += 1
        # Running counts of the window (one look per frame, not a rescan of it).
        window = self._window
        if len(window) == window.maxlen:
            leaving = window[0]
            self._window_ok -= leaving in OK_STATUSES
            self._window_errors -= leaving in ERROR_STATUSES
        window.append(status)
        self._window_ok += status in OK_STATUSES
        self._window_errors += status in ERROR_STATUSES
        self.state = state_from_counts(self.state, self._window_ok, self._window_errors, self.config)
        return E2EResult(status, self.state)


def next_state(state: E2EState, window: Iterable[Status], config: E2EConfig) -> E2EState:
    """The E2E_SM transition: the state after looking at ``window`` in ``state``.

    Parameters
    ----------
    state : E2EState
        The current state.
    window : iterable of Status
        The most recent statuses (at most ``config.window_size``).
    config : E2EConfig
        The thresholds.

    Returns
    -------
    E2EState
        INIT stays INIT until it has ``min_ok_init`` OKs (-> VALID) or more than
        ``max_error_init`` errors (-> INVALID); VALID stays while it has at least
        ``min_ok_valid`` OKs and at most ``max_error_valid`` errors; INVALID becomes
        VALID with ``min_ok_invalid`` OKs and at most ``max_error_invalid`` errors.
    """
    statuses = list(window)
    ok = sum(s in OK_STATUSES for s in statuses)
    errors = sum(s in ERROR_STATUSES for s in statuses)
    return state_from_counts(state, ok, errors, config)


def state_from_counts(state: E2EState, ok: int, errors: int, config: E2EConfig) -> E2EState:
    """:func:`next_state` from the window's OK and error counts."""
    if state is E2EState.INIT:
        if errors > config.max_error_init:
            return E2EState.INVALID
        return E2EState.VALID if ok >= config.min_ok_init else E2EState.INIT
    if state is E2EState.VALID:
        good = ok >= config.min_ok_valid and errors <= config.max_error_valid
        return E2EState.VALID if good else E2EState.INVALID
    good = ok >= config.min_ok_invalid and errors <= config.max_error_invalid
    return E2EState.VALID if good else E2EState.INVALID
