"""The rig link: SCPI-style text commands, the rig set-up they carry, the drive-file block, the error
queue, a client.

Commands are ASCII lines ended by ``\\n`` (a ``\\r`` before it is ignored). Headers are
case-insensitive, may start with ``:`` and accept SCPI long and short forms
(``CONFigure`` = ``CONF`` or ``CONFIGURE``):

=====================================  ==============================================
``*IDN?``, ``*RST``, ``*CLS``           identify, reset, clear the error queue
``CONF:SBDS ON|OFF``                    SBDS fitted or removed (also ``1|0``)
``CONF:SPRUNG FIXED|FREE``              sprung mass fixed or free
``CONF:TBAR ON|OFF``                    torsion bar connected
``CONF:SPEC BUFFer|SUSPension``         specimen: the buffer alone or the road-wheel station
``DRIVE:UPLOAD #<d><len><data>``        drive file: IEEE 488.2 definite-length block whose
                                        ``<len>`` bytes are float64 little-endian road
                                        displacements in metres (``<d>`` = digits of len)
``DRIVE:RATE <hz>``                     drive-file sample rate (optional unit ``HZ``)
``START``, ``STOP``                     play / stop the drive file
``STAT?``                               ``IDLE``, ``RUNNING``, ``DONE`` or ``ERROR``
``SYST:ERR?``                           oldest queued error, ``0,"No error"`` when empty
=====================================  ==============================================

The server side feeds received bytes to a :class:`RigCommandParser`, which returns parsed
:class:`RigCommand` values and pushes every malformed command to an :class:`ErrorQueue`
(what ``SYST:ERR?`` answers). The bench side uses :class:`RigClient`. Both only need an
object with ``write``/``read``/``readline``: a pyserial port (``serial_for_url``) or a
socket file. The transport and what a command does belong to the callers.
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import math
import re
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

from protocols.errors import StreamError

#: Longest command or reply line without a block, in bytes.
MAX_LINE_BYTES = 4096
#: Largest drive-file block (10 min at 10 kHz is 48 MB).
MAX_DRIVE_BYTES = 64 * 1024 * 1024
#: Allowed drive-file sample rates (inclusive), Hz.
DRIVE_RATE_RANGE_HZ = (1.0, 100_000.0)
#: Largest exciter displacement a drive may reach, each way [m] (assumed: the MTS actuator's
#: +-250 mm stroke, beyond the station's 0-400 mm travel around its static position); the rig
#: refuses a drive beyond it with ``-222``.
EXCITER_STROKE_M = 0.25
#: Errors the queue holds before it reports an overflow.
ERROR_QUEUE_CAPACITY = 16
_DRIVE_DTYPE = np.dtype("<f8")
_E = TypeVar("_E", bound=enum.StrEnum)
_NR3 = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?(\s*HZ)?", re.IGNORECASE)


class RigHeader(enum.StrEnum):
    """Canonical command headers (what :class:`RigCommand` carries, what the client sends)."""

    IDN = "*IDN?"
    RST = "*RST"
    CLS = "*CLS"
    SBDS = "CONF:SBDS"
    SPRUNG = "CONF:SPRUNG"
    TBAR = "CONF:TBAR"
    SPEC = "CONF:SPEC"
    UPLOAD = "DRIVE:UPLOAD"
    RATE = "DRIVE:RATE"
    START = "START"
    STOP = "STOP"
    STAT = "STAT?"
    ERR = "SYST:ERR?"

    @property
    def is_query(self) -> bool:
        """True if the command expects a reply line."""
        return self.endswith("?")


class RigState(enum.StrEnum):
    """What ``STAT?`` answers."""

    IDLE = "IDLE"
    RUNNING = "RUNNING"
    DONE = "DONE"
    ERROR = "ERROR"


class SprungMass(enum.StrEnum):
    """``CONF:SPRUNG`` values."""

    FIXED = "FIXED"
    FREE = "FREE"


class Specimen(enum.StrEnum):
    """``CONF:SPEC`` values: what is mounted on the exciter (long forms ``SUSPension``, ``BUFFer``)."""

    SUSPENSION = "SUSP"
    BUFFER = "BUFFER"


#: Suspension configurations a test runs in: the SBDS fitted (``CONF:SBDS ON``) or removed.
CONFIGURATIONS: tuple[str, ...] = ("sbds", "original")


@dataclasses.dataclass(frozen=True)
class RigSetup:
    """How the rig is built for a test: what the four ``CONF`` commands set.

    The defaults are the rig's after ``*RST``.

    Attributes
    ----------
    sbds : bool
        SBDS fitted (``CONF:SBDS``; plant configuration ``sbds``) or removed (``original``).
    sprung : SprungMass
        Sprung mass FIXED to the frame or FREE (``CONF:SPRUNG``).
    torsion_bar : bool
        Torsion bar connected (``CONF:TBAR``).
    specimen : Specimen
        The road-wheel station or the SBDS buffer alone (``CONF:SPEC``).
    """

    sbds: bool = True
    sprung: SprungMass = SprungMass.FREE
    torsion_bar: bool = True
    specimen: Specimen = Specimen.SUSPENSION

    @property
    def configuration(self) -> str:
        """Suspension configuration, one of :data:`CONFIGURATIONS`."""
        return CONFIGURATIONS[0] if self.sbds else CONFIGURATIONS[1]

    @property
    def sprung_fixed(self) -> bool:
        """True when the sprung mass is clamped to the frame."""
        return self.sprung is SprungMass.FIXED

    def as_dict(self) -> dict[str, Any]:
        """The set-up as plain values, keyed as :meth:`RigClient.configure` takes them (recordings, logs)."""
        return {"sbds": self.sbds, "sprung": str(self.sprung), "tbar": self.torsion_bar,
                "specimen": str(self.specimen)}


class ScpiCode(enum.IntEnum):
    """SCPI error numbers used on the rig link, with their standard messages."""

    NO_ERROR = 0
    COMMAND_ERROR = -100
    INVALID_CHARACTER = -101
    SYNTAX_ERROR = -102
    DATA_TYPE_ERROR = -104
    PARAMETER_NOT_ALLOWED = -108
    MISSING_PARAMETER = -109
    UNDEFINED_HEADER = -113
    NUMERIC_DATA_ERROR = -120
    INVALID_BLOCK_DATA = -161
    EXECUTION_ERROR = -200
    SETTINGS_CONFLICT = -221
    DATA_OUT_OF_RANGE = -222
    TOO_MUCH_DATA = -223
    ILLEGAL_PARAMETER_VALUE = -224
    QUEUE_OVERFLOW = -350

    @property
    def message(self) -> str:
        """The standard SCPI text, e.g. ``"Undefined header"``."""
        return "No error" if self is ScpiCode.NO_ERROR else self.name.replace("_", " ").capitalize()


@dataclasses.dataclass(frozen=True)
class ScpiErrorEntry:
    """One entry of the SCPI error queue.

    Attributes
    ----------
    code : int
        SCPI error number (0: no error).
    message : str
        Standard text, optionally ``;`` and specifics.
    """

    code: int
    message: str

    def format(self) -> str:
        """The ``SYST:ERR?`` reply, e.g. ``-113,"Undefined header;FOO"``."""
        return f'{self.code},"{self.message.replace(chr(34), chr(34) * 2)}"'

    @classmethod
    def parse(cls, reply: str) -> ScpiErrorEntry:
        """Parse a ``SYST:ERR?`` reply.

        Raises
        ------
        StreamError
            ``reply`` is not ``<int>,"<text>"``.
        """
        m = re.fullmatch(r'\s*([+-]?\d+)\s*,\s*"((?:[^"]|"")*)"\s*', reply)
        if not m:
            raise StreamError(f"SYST:ERR? reply {reply!r} is not <code>,\"<message>\"")
        return cls(int(m.group(1)), m.group(2).replace('""', '"'))


NO_ERROR = ScpiErrorEntry(0, "No error")


class ErrorQueue:
    """The SCPI error queue: first in, first out; a full queue ends in ``-350``.

    Parameters
    ----------
    capacity : int
        Entries held; when full, the newest is replaced by ``-350,"Queue overflow"`` and
        further errors are dropped until entries are read (as SCPI-1999 prescribes).
    """

    def __init__(self, capacity: int = ERROR_QUEUE_CAPACITY) -> None:
        self.capacity = capacity
        self._entries: collections.deque[ScpiErrorEntry] = collections.deque()

    def __len__(self) -> int:
        return len(self._entries)

    def push(self, code: ScpiCode, detail: str = "") -> None:
        """Queue an error; ``detail`` follows the standard text after ``;``."""
        if len(self._entries) >= self.capacity:
            self._entries[-1] = ScpiErrorEntry(ScpiCode.QUEUE_OVERFLOW, ScpiCode.QUEUE_OVERFLOW.message)
            return
        text = code.message + (f";{detail}" if detail else "")
        self._entries.append(ScpiErrorEntry(int(code), text))

    def pop(self) -> ScpiErrorEntry:
        """The oldest error, or :data:`NO_ERROR`."""
        return self._entries.popleft() if self._entries else NO_ERROR

    def clear(self) -> None:
        """Drop every entry (``*CLS``)."""
        self._entries.clear()


@dataclasses.dataclass(frozen=True, eq=False)
class RigCommand:
    """A parsed command.

    Attributes
    ----------
    header : RigHeader
    value : Any
        ``bool`` for CONF:SBDS and CONF:TBAR, :class:`SprungMass` for CONF:SPRUNG,
        :class:`Specimen` for CONF:SPEC, ``float`` Hz for DRIVE:RATE, a float64 array of displacements (m) for DRIVE:UPLOAD, else None.
    """

    header: RigHeader
    value: Any = None


class _Fault(Exception):
    def __init__(self, code: ScpiCode, detail: str = "") -> None:
        super().__init__(detail)
        self.code = code
        self.detail = detail


def _no_param(arg: str | None) -> None:
    if arg is not None:
        raise _Fault(ScpiCode.PARAMETER_NOT_ALLOWED, arg[:40])


def _bool_param(arg: str | None) -> bool:
    values = {"ON": True, "1": True, "OFF": False, "0": False}
    if arg is None:
        raise _Fault(ScpiCode.MISSING_PARAMETER, "expected ON or OFF")
    if arg.upper() not in values:
        raise _Fault(ScpiCode.ILLEGAL_PARAMETER_VALUE, f"{arg[:40]}; allowed: ON, OFF, 1, 0")
    return values[arg.upper()]


def _choice_param(patterns: dict[str, enum.StrEnum]) -> Callable[[str | None], enum.StrEnum]:
    """A parser of SCPI character data: each value by its mnemonic pattern (``SUSPension``)."""
    forms = {form: value for pattern, value in patterns.items()
             for form in (pattern.upper(), "".join(c for c in pattern if not c.islower()))}
    names = [str(value) for value in patterns.values()]

    def parse(arg: str | None) -> enum.StrEnum:
        if arg is None:
            raise _Fault(ScpiCode.MISSING_PARAMETER, f"expected {' or '.join(names)}")
        try:
            return forms[arg.upper()]
        except KeyError:
            raise _Fault(ScpiCode.ILLEGAL_PARAMETER_VALUE, f"{arg[:40]}; allowed: {', '.join(names)}") from None
    return parse


_sprung_param = _choice_param({"FIXED": SprungMass.FIXED, "FREE": SprungMass.FREE})
_specimen_param = _choice_param({"BUFFer": Specimen.BUFFER, "SUSPension": Specimen.SUSPENSION})


def _rate_param(arg: str | None) -> float:
    if arg is None:
        raise _Fault(ScpiCode.MISSING_PARAMETER, "expected a rate in Hz")
    m = _NR3.fullmatch(arg)
    if not m:
        raise _Fault(ScpiCode.NUMERIC_DATA_ERROR, f"{arg[:40]} is not a number")
    rate_hz = float(arg[:m.start(3)] if m.group(3) else arg)
    lo, hi = DRIVE_RATE_RANGE_HZ
    if not (math.isfinite(rate_hz) and lo <= rate_hz <= hi):
        raise _Fault(ScpiCode.DATA_OUT_OF_RANGE, f"{arg[:40]} Hz; allowed: {lo:g} to {hi:g} Hz")
    return rate_hz


def _drive_param(data: bytes) -> np.ndarray:
    if not data or len(data) % _DRIVE_DTYPE.itemsize:
        raise _Fault(ScpiCode.INVALID_BLOCK_DATA, f"{len(data)} bytes; drive data must be one or more "
                     "float64 samples (a multiple of 8 bytes)")
    displacement_m = np.frombuffer(data, dtype=_DRIVE_DTYPE).copy()
    if not np.isfinite(displacement_m).all():
        raise _Fault(ScpiCode.DATA_OUT_OF_RANGE, "drive displacements must be finite")
    return displacement_m


_BLOCK = object()  # parameter kind of DRIVE:UPLOAD, parsed by the stream state machine
# Header -> (SCPI mnemonic pattern: upper case is the short form, parameter parser).
_COMMANDS: dict[RigHeader, tuple[str, Any]] = {
    RigHeader.IDN: ("*IDN?", _no_param),
    RigHeader.RST: ("*RST", _no_param),
    RigHeader.CLS: ("*CLS", _no_param),
    RigHeader.SBDS: ("CONFigure:SBDS", _bool_param),
    RigHeader.SPRUNG: ("CONFigure:SPRung", _sprung_param),
    RigHeader.TBAR: ("CONFigure:TBAR", _bool_param),
    RigHeader.SPEC: ("CONFigure:SPECimen", _specimen_param),
    RigHeader.UPLOAD: ("DRIVe:UPLoad", _BLOCK),
    RigHeader.RATE: ("DRIVe:RATE", _rate_param),
    RigHeader.START: ("STARt", _no_param),
    RigHeader.STOP: ("STOP", _no_param),
    RigHeader.STAT: ("STATus?", _no_param),
    RigHeader.ERR: ("SYSTem:ERRor?", _no_param),
}


def _mnemonic_forms(pattern: str) -> list[tuple[str, str]]:
    return [(part.upper(), "".join(c for c in part if not c.islower()))
            for part in pattern.rstrip("?").split(":")]


_FORMS = {h: (_mnemonic_forms(p), p.endswith("?")) for h, (p, _) in _COMMANDS.items()}


def _match_header(text: str) -> RigHeader:
    query = text.endswith("?")
    words = text.lstrip(":").rstrip("?").upper().split(":")
    for header, (forms, is_query) in _FORMS.items():
        if is_query == query and len(forms) == len(words) and all(
                w in pair for w, pair in zip(words, forms)):
            return header
    raise _Fault(ScpiCode.UNDEFINED_HEADER, text[:40])


def _split_command(line: bytes) -> tuple[RigHeader, str | None]:
    try:
        text = line.decode("ascii").strip()
    except UnicodeDecodeError:
        raise _Fault(ScpiCode.INVALID_CHARACTER, "non-ASCII byte") from None
    if not text.isprintable():
        raise _Fault(ScpiCode.INVALID_CHARACTER, "control character")
    head, _, arg = text.partition(" ")
    arg = arg.strip()
    if "," in arg:
        raise _Fault(ScpiCode.PARAMETER_NOT_ALLOWED, f"{arg[:40]}; one parameter at most")
    return _match_header(head), (arg or None)


class RigCommandParser:
    """Server side: turn received bytes into commands; malformed ones go to the error queue.

    Memory is bounded: a line without a newline is refused beyond ``max_line_bytes``, and a
    block announcing more than ``max_block_bytes`` is refused (``-223``) and its bytes are
    skipped as they arrive, so the stream stays in step.

    Parameters
    ----------
    errors : ErrorQueue, optional
        Where faults are queued (the server answers ``SYST:ERR?`` from it).
    max_line_bytes : int
        Longest command line.
    max_block_bytes : int
        Largest drive-file block.
    """

    def __init__(self, errors: ErrorQueue | None = None, *, max_line_bytes: int = MAX_LINE_BYTES,
                 max_block_bytes: int = MAX_DRIVE_BYTES) -> None:
        self.errors = errors if errors is not None else ErrorQueue()
        self.max_line_bytes = max_line_bytes
        self.max_block_bytes = max_block_bytes
        self._buf = bytearray()
        self._block: tuple[bytes, int] | None = None  # (text before '#', data length) awaited
        self._discard = 0       # bytes of a refused block still to skip
        self._expect_eol = False  # a block ended: only whitespace may precede the newline
        self._held: RigCommand | None = None  # a block command, released by its newline
        self._skip_line = False   # after a fault: drop everything up to the next newline

    @property
    def pending_bytes(self) -> int:
        """Bytes held back waiting for the rest of a line or block."""
        return len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview) -> list[RigCommand]:
        """Add received bytes; return the commands they complete, in order."""
        self._buf += data
        commands: list[RigCommand] = []
        while self._step(commands):
            pass
        return commands

    def _fault(self, code: ScpiCode, detail: str) -> None:
        self.errors.push(code, detail)

    def _step(self, out: list[RigCommand]) -> bool:
        buf = self._buf
        if not buf:
            return False
        if self._discard:
            n = min(self._discard, len(buf))
            del buf[:n]
            self._discard -= n
            return True
        if self._block is not None:
            return self._finish_block()
        if self._skip_line or self._expect_eol:
            return self._to_eol(out)
        nl = buf.find(b"\n", 0, self.max_line_bytes + 1)
        hs = buf.find(b"#", 0, nl if nl >= 0 else self.max_line_bytes + 1)
        if hs >= 0:
            return self._start_block(hs)
        if nl < 0:
            if len(buf) > self.max_line_bytes:
                self._fault(ScpiCode.COMMAND_ERROR, f"line longer than {self.max_line_bytes} bytes")
                self._skip_line = True
                return True
            return False
        line = bytes(buf[:nl])
        del buf[:nl + 1]
        if line.strip():
            try:
                header, arg = _split_command(line)
                parse = _COMMANDS[header][1]
                if parse is _BLOCK:
                    raise _Fault(ScpiCode.MISSING_PARAMETER, "expected a block #<digits><length><data>")
                out.append(RigCommand(header, parse(arg)))
            except _Fault as fault:
                self._fault(fault.code, fault.detail)
        return True

    def _to_eol(self, out: list[RigCommand]) -> bool:
        buf = self._buf
        if self._skip_line:
            nl = buf.find(b"\n")
            del buf[:len(buf) if nl < 0 else nl + 1]
            self._skip_line = nl < 0
            return nl >= 0
        byte = buf[0]
        del buf[:1]
        if byte == ord("\n"):
            self._expect_eol = False
            if self._held is not None:
                out.append(self._held)
                self._held = None
        elif byte not in b" \t\r":
            self._expect_eol = False
            self._held = None  # a command is only complete with its terminator
            self._fault(ScpiCode.SYNTAX_ERROR, "data after the block")
            self._skip_line = True
        return True

    def _start_block(self, hs: int) -> bool:
        buf = self._buf
        if len(buf) < hs + 2:
            return False
        n_digits = buf[hs + 1] - ord("0")
        if not 1 <= n_digits <= 9:
            self._fault(ScpiCode.INVALID_BLOCK_DATA, "only definite-length blocks #<digits><length><data>")
            del buf[:hs + 1]
            self._skip_line = True
            return True
        if len(buf) < hs + 2 + n_digits:
            return False
        digits = bytes(buf[hs + 2:hs + 2 + n_digits])
        if not digits.isdigit():
            self._fault(ScpiCode.INVALID_BLOCK_DATA, f"block length {digits!r} is not {n_digits} digits")
            del buf[:hs + 2]
            self._skip_line = True
            return True
        length = int(digits)
        prefix = bytes(buf[:hs])
        del buf[:hs + 2 + n_digits]
        if length > self.max_block_bytes:
            self._fault(ScpiCode.TOO_MUCH_DATA, f"block of {length} bytes; allowed at most {self.max_block_bytes}")
            self._discard = length
            self._expect_eol = True
        else:
            self._block = (prefix, length)
        return True

    def _finish_block(self) -> bool:
        assert self._block is not None
        prefix, length = self._block
        if len(self._buf) < length:
            return False
        data = bytes(self._buf[:length])
        del self._buf[:length]
        self._block = None
        self._expect_eol = True
        try:
            header, arg = _split_command(prefix)
            if _COMMANDS[header][1] is not _BLOCK:
                raise _Fault(ScpiCode.DATA_TYPE_ERROR, f"{header} takes no block")
            if arg is not None:
                raise _Fault(ScpiCode.PARAMETER_NOT_ALLOWED, f"{arg[:40]} before the block")
            self._held = RigCommand(header, _drive_param(data))
        except _Fault as fault:
            self._fault(fault.code, fault.detail)
        return True


def format_block(data: bytes) -> bytes:
    """An IEEE 488.2 definite-length block: ``#<digits><length><data>``.

    Raises
    ------
    ValueError
        ``data`` is 1e9 bytes or more (the length must fit 9 digits).
    """
    length = str(len(data)).encode("ascii")
    if len(length) > 9:
        raise ValueError(f"block of {len(data)} bytes; allowed below 1e9 bytes")
    return b"#" + str(len(length)).encode("ascii") + length + data


def encode_drive(displacement_m: Any) -> bytes:
    """Drive-file bytes: float64 little-endian displacements in metres.

    Raises
    ------
    ValueError
        Not a non-empty 1-D sequence of finite numbers.
    """
    samples = np.asarray(displacement_m, dtype=_DRIVE_DTYPE)
    if samples.ndim != 1 or samples.size == 0 or not np.isfinite(samples).all():
        raise ValueError("drive displacement must be a non-empty 1-D array of finite numbers (m)")
    return samples.tobytes()


def format_command(header: RigHeader | str, value: Any = None) -> bytes:
    """One command line (with its block, if any), ready to write.

    Parameters
    ----------
    header : RigHeader or str
        A canonical header.
    value : bool, str, float, bytes or None
        ON/OFF for bools, text as is, numbers in shortest round-trip form, bytes as a block.

    Raises
    ------
    ValueError
        ``header`` is unknown or ``value`` contains a newline or non-ASCII text.
    """
    head = RigHeader(header)
    if value is None:
        arg = b""
    elif isinstance(value, bytes):
        arg = b" " + format_block(value)
    elif isinstance(value, bool):
        arg = b" ON" if value else b" OFF"
    elif isinstance(value, (int, float)):
        arg = b" " + repr(float(value)).encode("ascii")
    else:
        text = str(value)
        if not (text.isascii() and text.isprintable()):
            raise ValueError(f"parameter {text!r} must be printable ASCII on one line")
        arg = b" " + text.encode("ascii")
    return head.encode("ascii") + arg + b"\n"


def format_reply(text: str) -> bytes:
    """A reply line as the server writes it.

    Raises
    ------
    ValueError
        ``text`` is not printable ASCII on one line.
    """
    if not (text.isascii() and text.isprintable()):
        raise ValueError(f"reply {text!r} must be printable ASCII on one line")
    return text.encode("ascii") + b"\n"


def _member(kind: type[_E], value: _E | str, what: str) -> _E:
    try:
        return kind(str(value).upper())
    except ValueError:
        raise ValueError(f"{what} {value!r}; allowed: {', '.join(kind)}") from None


class RigClient:
    """Bench side of the rig link.

    Parameters
    ----------
    port : pyserial port or binary socket file
        Opened by the caller with a read timeout (``serial_for_url(url, timeout=...)`` or a
        socket with ``settimeout``); that timeout bounds every reply.
    max_reply_bytes : int
        Longest reply line accepted.
    """

    def __init__(self, port: Any, *, max_reply_bytes: int = MAX_LINE_BYTES) -> None:
        self.port = port
        self.max_reply_bytes = max_reply_bytes

    def write(self, header: RigHeader | str, value: Any = None) -> None:
        """Send one command without waiting for anything.

        Raises
        ------
        StreamError
            The transport failed.
        """
        self._send(format_command(header, value))

    def query(self, header: RigHeader | str, value: Any = None) -> str:
        """Send a query and return its reply line (without the newline).

        Raises
        ------
        StreamError
            No complete reply within the port timeout, an overlong or non-ASCII reply, or a
            transport failure.
        """
        line = format_command(header, value)
        self._send(line)
        try:
            reply = self.port.readline(self.max_reply_bytes + 1)
        except OSError as exc:  # socket timeouts and SerialException are OSErrors
            raise StreamError(f"rig link: no reply to {line.strip()!r}: {exc}") from exc
        if not reply.endswith(b"\n"):
            why = "reply too long" if len(reply) > self.max_reply_bytes else "no reply within the port timeout"
            raise StreamError(f"rig link: {why} to {line.strip()!r} (got {bytes(reply[:40])!r})")
        try:
            return reply.decode("ascii").rstrip("\r\n")
        except UnicodeDecodeError as exc:
            raise StreamError(f"rig link: non-ASCII reply to {line.strip()!r}") from exc

    def _send(self, data: bytes) -> None:
        try:
            self.port.write(data)
            flush: Callable[[], None] | None = getattr(self.port, "flush", None)
            if flush is not None:
                flush()
        except OSError as exc:
            raise StreamError(f"rig link write failed: {exc}") from exc

    def identify(self) -> str:
        """The ``*IDN?`` reply."""
        return self.query(RigHeader.IDN)

    def reset(self) -> None:
        """``*RST``."""
        self.write(RigHeader.RST)

    def configure(self, *, sbds: bool | None = None, sprung: SprungMass | str | None = None,
                  tbar: bool | None = None, specimen: Specimen | str | None = None) -> None:
        """Send the given CONF commands (None leaves a setting alone).

        ``sprung`` and ``specimen`` are checked (case-insensitively) before anything is sent.

        Raises
        ------
        ValueError
            ``sprung`` is not FIXED or FREE, or ``specimen`` not SUSP or BUFFER.
        StreamError
            The transport failed.
        """
        sprung_value = None if sprung is None else _member(SprungMass, sprung, "sprung")
        specimen_value = None if specimen is None else _member(Specimen, specimen, "specimen")
        if specimen_value is not None:
            self.write(RigHeader.SPEC, specimen_value)
        if sbds is not None:
            self.write(RigHeader.SBDS, sbds)
        if sprung_value is not None:
            self.write(RigHeader.SPRUNG, sprung_value)
        if tbar is not None:
            self.write(RigHeader.TBAR, tbar)

    def set_up(self, setup: RigSetup) -> None:
        """Send every ``CONF`` command of ``setup``.

        Raises
        ------
        StreamError
            The transport failed.
        """
        self.configure(**setup.as_dict())

    def upload_drive(self, displacement_m: Any, rate_hz: float) -> None:
        """Send the drive file and its rate.

        Raises
        ------
        ValueError
            The displacement is not a non-empty 1-D array of finite numbers.
        StreamError
            The transport failed.
        """
        self.write(RigHeader.UPLOAD, encode_drive(displacement_m))
        self.write(RigHeader.RATE, rate_hz)

    def start(self) -> None:
        """``START`` the drive file."""
        self.write(RigHeader.START)

    def stop(self) -> None:
        """``STOP``."""
        self.write(RigHeader.STOP)

    def state(self) -> RigState:
        """The ``STAT?`` reply.

        Raises
        ------
        StreamError
            No reply, or a reply that is not a :class:`RigState`.
        """
        reply = self.query(RigHeader.STAT)
        try:
            return RigState(reply.strip().upper())
        except ValueError:
            raise StreamError(f"STAT? reply {reply!r}; expected one of "
                              f"{', '.join(RigState)}") from None

    def errors(self, max_entries: int = ERROR_QUEUE_CAPACITY + 1) -> list[ScpiErrorEntry]:
        """Drain the rig's error queue (at most ``max_entries`` queries).

        Raises
        ------
        StreamError
            No reply or a malformed one.
        """
        entries = []
        for _ in range(max_entries):
            entry = ScpiErrorEntry.parse(self.query(RigHeader.ERR))
            if entry.code == 0:
                break
            entries.append(entry)
        return entries

    def check_errors(self) -> None:
        """Raise if the rig has queued errors.

        Raises
        ------
        StreamError
            Naming every queued error.
        """
        entries = self.errors()
        if entries:
            raise StreamError("rig reported: " + "; ".join(e.format() for e in entries))
