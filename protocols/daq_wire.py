"""The DAQ link: DH5929N-style sample blocks and control messages as framed msgpack.

Every frame is :data:`SYNC_MARKER` followed by one record in the layout of
:mod:`protocols.records` (length, CRC32 of the length, msgpack payload, CRC32 of the
payload). The payload is a map with a ``"type"``:

- ``"block"``: ``seq`` (int), ``t0`` (s, first sample), ``rate_hz``, ``channels`` (names) and
  ``data``: float32 little-endian samples, ``n_samples x n_channels`` in sample-major order;
- control: ``"configure"`` (``channels``, ``rate_hz``), ``"start"``, ``"stop"``, ``"status"``
  (request, or reply with e.g. ``state``), ``"ack"`` (``of``: the kind acknowledged) and
  ``"error"`` (``code``, ``message``). Other keys are carried along untouched.

The sync marker lets :class:`FrameDecoder` resynchronise after any damage: a frame whose
header or payload CRC fails is counted in a :class:`StreamReport` and skipped, and decoding
resumes at the next marker. Damaged frames are never returned. :class:`BlockChecker` then
finds missing, repeated and out-of-order sequence numbers, and :func:`assemble_blocks`
lays accepted blocks on one sample grid with NaN where blocks are missing.

Any byte stream works: a pyserial port (``serial_for_url``: a real port, ``socket://``,
``loop://``) or a socket file, read with :func:`read_available`. The bench's client of the
link is ``bench.drivers.DaqDriver``; the rig's server is ``firmware_sim.instruments``.
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import math
import numbers
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from protocols.errors import StreamError
from protocols.records import (RECORD_HEADER, RECORD_OVERHEAD_BYTES, UnpackLimits, frame_payload,
                               pack_payload, parse_record_header, payload_crc_ok, unpack_payload)

SYNC_MARKER = b"\xa5\x5aDQ"
#: Largest payload a frame may announce; a 0.1 s block of 64 channels at 10 kHz is 256 KiB.
MAX_FRAME_BYTES = 4 * 1024 * 1024
MAX_CHANNELS = 256
MAX_CHANNEL_NAME_CHARS = 64
#: Highest sample rate a block or configure message may state.
MAX_RATE_HZ = 1.0e6
#: Events kept in a report (counts are never capped).
MAX_EVENTS = 1000
#: Most bytes a client asks of the link per read (:func:`read_available`'s ``max_bytes``).
READ_BYTES = 1024 * 1024
#: Longest assembled recording, in samples per channel (1 h at 10 kHz).
MAX_ASSEMBLED_SAMPLES = 36_000_000
CONTROL_KINDS = ("configure", "start", "stop", "status", "ack", "error")
#: Bytes a frame adds around its payload.
FRAME_OVERHEAD_BYTES = len(SYNC_MARKER) + RECORD_OVERHEAD_BYTES
_SAMPLE_DTYPE = np.dtype("<f4")
DAQ_LIMITS = UnpackLimits(max_buffer_size=MAX_FRAME_BYTES, max_str_len=4096, max_bin_len=MAX_FRAME_BYTES,
                          max_array_len=4096, max_map_len=64, max_ext_len=0, max_depth=8)


class StreamEventKind(enum.StrEnum):
    """What went wrong on a stream."""

    HEADER_ERROR = "header_error"      #: frame header CRC mismatch (resynchronised)
    OVERSIZE = "oversize"              #: frame announced more than the cap (resynchronised)
    CRC_ERROR = "crc_error"            #: payload CRC mismatch (resynchronised)
    UNDECODABLE = "undecodable"        #: CRC fine but not msgpack within the limits
    INVALID_FRAME = "invalid_frame"    #: decodable but not a valid block or control message
    GAP = "gap"                        #: sequence numbers missing
    DUPLICATE = "duplicate"            #: the same sequence number again
    OUT_OF_ORDER = "out_of_order"      #: a sequence number older than the last one
    LAYOUT_CHANGE = "layout_change"    #: channels or rate differ from the first block
    TIME_JUMP = "time_jump"            #: t0 does not follow the previous block


@dataclasses.dataclass(frozen=True)
class StreamEvent:
    """One reported problem.

    Attributes
    ----------
    kind : StreamEventKind
        What went wrong.
    detail : str
        Human-readable specifics.
    offset : int or None
        Stream byte offset of the damaged frame (decoder events).
    seq : int or None
        Sequence number concerned (checker events).
    """

    kind: StreamEventKind
    detail: str
    offset: int | None = None
    seq: int | None = None


class StreamReport:
    """Counts and recent events of everything that went wrong on one stream.

    A :class:`FrameDecoder` and a :class:`BlockChecker` may share one report.

    Parameters
    ----------
    max_events : int
        Events kept (oldest dropped first); counts are complete regardless.

    Attributes
    ----------
    counts : collections.Counter
        Events per :class:`StreamEventKind`, and ``missing_blocks`` (blocks lost in gaps).
    events : collections.deque of StreamEvent
    """

    def __init__(self, max_events: int = MAX_EVENTS) -> None:
        self.counts: collections.Counter[str] = collections.Counter()
        self.events: collections.deque[StreamEvent] = collections.deque(maxlen=max_events)

    def add(self, kind: StreamEventKind, detail: str, *, offset: int | None = None,
            seq: int | None = None) -> None:
        """Count and keep one event."""
        self.counts[kind] += 1
        self.events.append(StreamEvent(kind, detail, offset, seq))

    @property
    def clean(self) -> bool:
        """True if nothing was reported."""
        return not any(self.counts[k] for k in StreamEventKind)

    def summary(self) -> str:
        """One line: the non-zero counts, or ``"clean"``."""
        parts = [f"{k}={n}" for k, n in sorted(self.counts.items()) if n]
        return ", ".join(parts) if parts else "clean"


def _check_channels(channels: Any) -> tuple[str, ...]:
    if not isinstance(channels, (list, tuple)) or not 1 <= len(channels) <= MAX_CHANNELS:
        raise StreamError(f"channels must be a list of 1..{MAX_CHANNELS} names")
    if not all(isinstance(c, str) and 1 <= len(c) <= MAX_CHANNEL_NAME_CHARS for c in channels):
        raise StreamError(f"channel names must be strings of 1..{MAX_CHANNEL_NAME_CHARS} characters")
    if len(set(channels)) != len(channels):
        raise StreamError(f"channel names must be unique, got {list(channels)}")
    return tuple(channels)


def _is_int(value: Any) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))


def _is_finite_number(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_)) and math.isfinite(value)


def _check_rate(rate_hz: Any) -> float:
    if not (_is_finite_number(rate_hz) and 0 < rate_hz <= MAX_RATE_HZ):
        raise StreamError(f"rate_hz={rate_hz!r}; allowed: a number in (0, {MAX_RATE_HZ:g}]")
    return float(rate_hz)


@dataclasses.dataclass(frozen=True, eq=False)
class SampleBlock:
    """A block of samples of every channel.

    Attributes
    ----------
    seq : int
        Block sequence number (>= 0), incremented per block from START.
    t0_s : float
        Time of the first sample, in seconds of the acquisition clock.
    rate_hz : float
        Sample rate.
    channels : tuple of str
        Channel names, in column order.
    samples : numpy.ndarray
        float32, shape ``(n_samples, n_channels)``, n_samples >= 1; read-only when decoded.

    Raises
    ------
    StreamError
        On construction, when any field is outside what the wire allows.
    """

    seq: int
    t0_s: float
    rate_hz: float
    channels: tuple[str, ...]
    samples: np.ndarray

    def __post_init__(self) -> None:
        if not _is_int(self.seq) or not 0 <= self.seq < 2**63:
            raise StreamError(f"seq={self.seq!r}; allowed: an integer in [0, 2**63)")
        if not _is_finite_number(self.t0_s):
            raise StreamError(f"t0={self.t0_s!r}; allowed: a finite number of seconds")
        # Builtin types from here on, whatever numpy scalars the producer used.
        object.__setattr__(self, "seq", int(self.seq))
        object.__setattr__(self, "t0_s", float(self.t0_s))
        object.__setattr__(self, "rate_hz", _check_rate(self.rate_hz))
        object.__setattr__(self, "channels", _check_channels(self.channels))
        samples = np.asarray(self.samples)
        if samples.ndim != 2 or samples.shape[0] < 1 or samples.shape[1] != len(self.channels):
            raise StreamError(f"samples of shape {samples.shape}; expected (n_samples >= 1, "
                              f"{len(self.channels)} channels)")
        object.__setattr__(self, "samples", samples.astype(_SAMPLE_DTYPE, copy=False))

    @property
    def n_samples(self) -> int:
        """Samples per channel in this block."""
        return int(self.samples.shape[0])

    def to_wire(self) -> dict[str, Any]:
        """The msgpack map this block travels as."""
        return {"type": "block", "seq": self.seq, "t0": self.t0_s, "rate_hz": self.rate_hz,
                "channels": list(self.channels),
                "data": self.samples.tobytes()}

    @classmethod
    def from_wire(cls, msg: Mapping[str, Any]) -> SampleBlock:
        """Build and validate a block from its decoded map.

        Raises
        ------
        StreamError
            A field is missing or invalid, or ``data`` does not fit ``channels``.
        """
        try:
            channels = _check_channels(msg["channels"])
            data, seq, t0, rate = msg["data"], msg["seq"], msg["t0"], msg["rate_hz"]
        except KeyError as exc:
            raise StreamError(f"block lacks field {exc.args[0]!r}") from exc
        row_bytes = _SAMPLE_DTYPE.itemsize * len(channels)
        if not isinstance(data, bytes) or not data or len(data) % row_bytes:
            raise StreamError(f"block data must be n x {len(channels)} float32 samples "
                              f"(a non-zero multiple of {row_bytes} bytes)")
        samples = np.frombuffer(data, dtype=_SAMPLE_DTYPE).reshape(-1, len(channels))
        return cls(seq=seq, t0_s=t0, rate_hz=rate, channels=channels, samples=samples)


@dataclasses.dataclass(frozen=True)
class ControlMessage:
    """A control or reply message on the DAQ link.

    Attributes
    ----------
    kind : str
        One of :data:`CONTROL_KINDS`.
    fields : dict
        The other keys. ``configure`` needs ``channels`` and ``rate_hz``, ``ack`` needs
        ``of``, ``error`` needs ``code`` (int) and ``message`` (str).

    Raises
    ------
    StreamError
        Unknown kind or missing/invalid required field.
    """

    kind: str
    fields: dict[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in CONTROL_KINDS:
            raise StreamError(f"control message type {self.kind!r}; allowed: {', '.join(CONTROL_KINDS)}")
        f = self.fields
        if "type" in f:
            raise StreamError("control message fields must not contain 'type'")
        if self.kind == "configure":
            _check_channels(f.get("channels"))
            _check_rate(f.get("rate_hz"))
        elif self.kind == "ack" and f.get("of") not in CONTROL_KINDS:
            raise StreamError(f"ack of {f.get('of')!r}; allowed: {', '.join(CONTROL_KINDS)}")
        elif self.kind == "error" and not (_is_int(f.get("code")) and isinstance(f.get("message"), str)):
            raise StreamError("error message needs an integer 'code' and a string 'message'")

    def to_wire(self) -> dict[str, Any]:
        """The msgpack map this message travels as."""
        return {"type": self.kind, **self.fields}


Frame = SampleBlock | ControlMessage


def frame_from_wire(msg: Any) -> Frame:
    """Validate one decoded payload into a :class:`SampleBlock` or :class:`ControlMessage`.

    Raises
    ------
    StreamError
        Not a map with a known ``type`` and valid fields.
    """
    if not isinstance(msg, dict) or not isinstance(msg.get("type"), str):
        raise StreamError("a frame must be a map with a string 'type'")
    kind = msg["type"]
    if kind == "block":
        return SampleBlock.from_wire(msg)
    return ControlMessage(kind, {k: v for k, v in msg.items() if k != "type"})


def encode_frame(obj: Frame | Mapping[str, Any]) -> bytes:
    """Encode a block, a control message or a raw map as one frame on the wire.

    Parameters
    ----------
    obj : SampleBlock, ControlMessage or mapping
        A mapping is sent as is (for tests and forward-compatible peers).

    Returns
    -------
    bytes
        Sync marker, record header, msgpack payload, CRC32.

    Raises
    ------
    StreamError
        The payload exceeds :data:`MAX_FRAME_BYTES`.
    TypeError
        A mapping holds something msgpack cannot carry.
    """
    wire = obj.to_wire() if isinstance(obj, (SampleBlock, ControlMessage)) else dict(obj)
    payload = pack_payload(wire)
    if len(payload) > MAX_FRAME_BYTES:
        raise StreamError(f"frame of {len(payload)} bytes exceeds MAX_FRAME_BYTES={MAX_FRAME_BYTES}; "
                          "send smaller blocks")
    return SYNC_MARKER + frame_payload(payload)


class FrameDecoder:
    """Split a byte stream into validated frames, skipping and counting damage.

    Memory stays bounded by ``max_frame_bytes`` plus one fed chunk: bytes without a sync
    marker are dropped as they come, and a frame is only awaited once its header (which
    carries its own CRC) has announced a length within the cap.

    Parameters
    ----------
    report : StreamReport, optional
        Where damage is counted (a new one by default; share it with a BlockChecker).
    max_frame_bytes : int
        Largest payload accepted.
    limits : UnpackLimits
        msgpack limits for each payload.
    """

    def __init__(self, report: StreamReport | None = None, *, max_frame_bytes: int = MAX_FRAME_BYTES,
                 limits: UnpackLimits = DAQ_LIMITS) -> None:
        self.report = report if report is not None else StreamReport()
        self.max_frame_bytes = max_frame_bytes
        self.limits = limits
        self.frames_ok = 0
        self._buf = bytearray()
        self._buf_offset = 0  # stream offset of _buf[0]
        self._frame_bytes = 0  # bytes of CRC-intact frames consumed

    @property
    def skipped_bytes(self) -> int:
        """Bytes consumed that were not part of an intact frame (noise, damaged frames)."""
        return self._buf_offset - self._frame_bytes

    @property
    def pending_bytes(self) -> int:
        """Bytes held back waiting for the rest of a frame."""
        return len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """Add bytes from the stream; return every frame they complete, in order."""
        buf = self._buf
        buf += data
        frames: list[Frame] = []
        pos = 0
        while True:
            start = buf.find(SYNC_MARKER, pos)
            if start < 0:
                # Keep a tail that may be the beginning of a marker split across feeds.
                pos = max(pos, len(buf) - (len(SYNC_MARKER) - 1))
                break
            head = start + len(SYNC_MARKER)
            if len(buf) < head + RECORD_HEADER.size:
                pos = start
                break
            offset = self._buf_offset + start
            length = parse_record_header(buf, head)
            if length is None:
                self.report.add(StreamEventKind.HEADER_ERROR, "frame header CRC mismatch", offset=offset)
                pos = start + 1
                continue
            if length > self.max_frame_bytes:
                self.report.add(StreamEventKind.OVERSIZE, f"frame announces {length} bytes, cap "
                                f"{self.max_frame_bytes}", offset=offset)
                pos = start + 1
                continue
            body = head + RECORD_HEADER.size
            end = body + length + 4  # payload CRC32
            if len(buf) < end:
                pos = start
                break
            payload = bytes(buf[body:body + length])
            if not payload_crc_ok(payload, buf[body + length:end]):
                # Resume right after this marker, not after the claimed length: if bytes
                # were lost, the next frame's marker lies inside this one.
                self.report.add(StreamEventKind.CRC_ERROR, "frame payload CRC mismatch", offset=offset)
                pos = start + 1
                continue
            pos = end
            self._frame_bytes += end - start
            frame = self._decode(payload, offset)
            if frame is not None:
                frames.append(frame)
        del buf[:pos]
        self._buf_offset += pos
        return frames

    def _decode(self, payload: bytes, offset: int) -> Frame | None:
        try:
            msg = unpack_payload(payload, self.limits)
        except ValueError as exc:
            self.report.add(StreamEventKind.UNDECODABLE, str(exc), offset=offset)
            return None
        try:
            frame = frame_from_wire(msg)
        except StreamError as exc:
            self.report.add(StreamEventKind.INVALID_FRAME, str(exc), offset=offset)
            return None
        self.frames_ok += 1
        return frame


class BlockChecker:
    """Accept sample blocks in sequence; report gaps, duplicates and inconsistencies.

    A block is accepted (``check`` returns True) when its sequence number is newer than the
    last accepted one and its channels and rate match the first block. Missing sequence
    numbers are reported as a gap (the following block is still accepted). Call
    :meth:`reset` when a new acquisition starts (sequence numbers restart).

    Parameters
    ----------
    report : StreamReport, optional
        Where problems are counted (share the decoder's to have one report per stream).
    """

    def __init__(self, report: StreamReport | None = None) -> None:
        self.report = report if report is not None else StreamReport()
        self.blocks_accepted = 0
        self.reset()

    def reset(self) -> None:
        """Forget the sequence and layout (a new acquisition starts); counts are kept."""
        self._last: SampleBlock | None = None

    def check(self, block: SampleBlock) -> bool:
        """True if ``block`` is new and consistent and may be used as data."""
        last = self._last
        if last is not None:
            if (block.channels, block.rate_hz) != (last.channels, last.rate_hz):
                self.report.add(StreamEventKind.LAYOUT_CHANGE, f"channels {list(block.channels)} at "
                                f"{block.rate_hz:g} Hz, expected {list(last.channels)} at "
                                f"{last.rate_hz:g} Hz", seq=block.seq)
                return False
            if block.seq == last.seq:
                self.report.add(StreamEventKind.DUPLICATE, f"block {block.seq} again", seq=block.seq)
                return False
            if block.seq < last.seq:
                self.report.add(StreamEventKind.OUT_OF_ORDER, f"block {block.seq} after {last.seq}",
                                seq=block.seq)
                return False
            missing = block.seq - last.seq - 1
            if missing:
                self.report.add(StreamEventKind.GAP, f"blocks {last.seq + 1}..{block.seq - 1} missing",
                                seq=block.seq)
                self.report.counts["missing_blocks"] += missing
            else:
                expected_t0_s = last.t0_s + last.n_samples / last.rate_hz
                if abs(block.t0_s - expected_t0_s) * block.rate_hz > 0.5:
                    self.report.add(StreamEventKind.TIME_JUMP, f"t0={block.t0_s:.9g} s, expected "
                                    f"{expected_t0_s:.9g} s", seq=block.seq)
        self._last = block
        self.blocks_accepted += 1
        return True

    def accept(self, frames: Iterable[Frame]) -> list[SampleBlock]:
        """The blocks among ``frames`` that :meth:`check` accepts (control messages skipped)."""
        return [f for f in frames if isinstance(f, SampleBlock) and self.check(f)]


@dataclasses.dataclass(frozen=True)
class AssembledSamples:
    """Accepted blocks laid on one sample grid.

    Attributes
    ----------
    t0_s : float
        Time of sample 0.
    rate_hz : float
    channels : tuple of str
    data : dict of str to numpy.ndarray
        Per channel, contiguous float32 arrays of equal length; NaN where no block arrived.
    valid : numpy.ndarray
        bool, True where a sample was received (a received NaN stays distinguishable).
    gaps : list of (int, int)
        ``(first missing sample index, number of missing samples)``, in order.
    """

    t0_s: float
    rate_hz: float
    channels: tuple[str, ...]
    data: dict[str, np.ndarray]
    valid: np.ndarray
    gaps: list[tuple[int, int]]

    @property
    def time_s(self) -> np.ndarray:
        """Sample times in seconds."""
        return self.t0_s + np.arange(self.valid.size) / self.rate_hz


def assemble_blocks(blocks: Iterable[SampleBlock], *,
                    max_samples: int = MAX_ASSEMBLED_SAMPLES) -> AssembledSamples:
    """Place blocks on one grid by their ``t0`` and fill what is missing with NaN.

    Each block's first sample index is ``round((t0 - t0_first) * rate_hz)``, so a gap is as
    long as the samples that were lost whatever the block sizes. Gaps are filled with NaN,
    not split into segments, so every channel stays one array aligned with ``time_s``.

    Parameters
    ----------
    blocks : iterable of SampleBlock
        Accepted blocks (see :class:`BlockChecker`), in any order.
    max_samples : int
        Refuse a grid longer than this (a wild ``t0`` must not allocate gigabytes).

    Returns
    -------
    AssembledSamples

    Raises
    ------
    StreamError
        No blocks, blocks of different channels or rate, overlapping blocks, or a grid longer
        than ``max_samples``.
    """
    ordered = sorted(blocks, key=lambda b: b.t0_s)
    if not ordered:
        raise StreamError("no sample blocks to assemble")
    first = ordered[0]
    starts = []
    for block in ordered:
        if (block.channels, block.rate_hz) != (first.channels, first.rate_hz):
            raise StreamError(f"block {block.seq} has channels {list(block.channels)} at "
                              f"{block.rate_hz:g} Hz; expected {list(first.channels)} at {first.rate_hz:g} Hz")
        starts.append(round((block.t0_s - first.t0_s) * first.rate_hz))
    n_total = starts[-1] + ordered[-1].n_samples
    if n_total > max_samples:
        raise StreamError(f"blocks span {n_total} samples; allowed at most {max_samples} (max_samples)")
    grid = np.full((len(first.channels), n_total), np.nan, dtype=_SAMPLE_DTYPE)
    valid = np.zeros(n_total, dtype=bool)
    gaps: list[tuple[int, int]] = []
    filled_to = 0
    for block, start in zip(ordered, starts):
        if start < filled_to:
            raise StreamError(f"block {block.seq} overlaps the previous block at sample {start}")
        if start > filled_to:
            gaps.append((filled_to, start - filled_to))
        stop = start + block.n_samples
        grid[:, start:stop] = block.samples.T
        valid[start:stop] = True
        filled_to = stop
    data = {name: grid[i] for i, name in enumerate(first.channels)}
    return AssembledSamples(first.t0_s, first.rate_hz, first.channels, data, valid, gaps)


def read_available(port: Any, max_bytes: int, timeout_s: float | None = None) -> bytes:
    """Read what a port has, waiting only for the first byte.

    A pyserial port waits up to ``timeout_s`` (default: its own timeout) for one byte
    (``b""`` then means nothing came), then takes what else has already arrived without
    waiting (timeout 0), in reads of up to ``max_bytes`` in all, until a read comes back
    short; the port's timeout is restored. ``in_waiting`` cannot size the read: over
    ``socket://`` it only says 0 or 1. Other streams (socket files) return what one ``read``
    gives; for them ``b""`` is the end of the stream, and a socket timeout gives ``b""`` too.

    Parameters
    ----------
    port : pyserial port or binary socket file
    max_bytes : int
        Most bytes returned.
    timeout_s : float, optional
        Longest wait for the first byte (pyserial ports; a socket file's own timeout rules).

    Raises
    ------
    StreamError
        The transport failed or the peer closed the link (wraps OSError and pyserial's
        SerialException, which is one). Bytes that came before the end are returned
        first; the next call raises.
    """
    try:
        if hasattr(port, "in_waiting"):  # pyserial
            return _read_burst(port, max_bytes, timeout_s)
        data = port.read(max_bytes)
    except TimeoutError:  # a socket file's timeout
        return b""
    except OSError as exc:
        raise StreamError(f"link read failed: {exc}") from exc
    if not data:
        raise StreamError("link closed by the peer (end of stream)")
    return bytes(data)


def _read_burst(port: Any, max_bytes: int, timeout_s: float | None) -> bytes:
    own_timeout_s = port.timeout
    try:
        if timeout_s is not None:
            port.timeout = timeout_s
        data = bytearray(port.read(1))
        if not data:
            return b""
        port.timeout = 0
        while len(data) < max_bytes:
            want = max_bytes - len(data)
            try:
                chunk = port.read(want)
            except OSError:
                break  # the peer went away after these bytes: the next call reports it
            data += chunk
            if len(chunk) < want:
                break
        return bytes(data)
    finally:
        if port.timeout != own_timeout_s:
            port.timeout = own_timeout_s
