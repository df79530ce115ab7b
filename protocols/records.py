"""Crash-safe, append-only record files, and the bounded msgpack decoding every stream shares.

File layout (all integers little-endian)::

    header : FILE_MAGIC (8 bytes) | format version (u32)
    record : length (u32) | CRC32 of the 4 length bytes (u32) | msgpack payload | CRC32 of payload (u32)

The length carries its own CRC (as TFRecord does) so that a flipped length bit is reported
as corruption, not mistaken for a torn tail, and so that a damaged length never makes the
reader allocate or wait for bytes that do not exist. Truncation can only ever produce a
short header or a short body: a :class:`TornTailError`. Any changed bit produces a CRC
mismatch: a :class:`CorruptRecordError`. Both carry the byte offset of the damaged record.

numpy arrays travel as msgpack ext type :data:`EXT_NDARRAY` holding
``[dtype.str, shape, raw bytes]``; numpy scalars are stored as Python numbers; tuples come
back as lists.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import struct
import threading
import time
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import msgpack
import numpy as np

from protocols.errors import RecordError

FILE_MAGIC = b"SBDSREC\n"
FORMAT_VERSION = 1
#: Largest payload one record may hold; checked before any allocation.
MAX_RECORD_BYTES = 16 * 1024 * 1024
#: Deepest container nesting a decoded payload may have (msgpack itself allows ~1024,
#: which is past what Python's recursive repr/== survive).
MAX_NESTING_DEPTH = 32
#: msgpack ext type code of a numpy array.
EXT_NDARRAY = 1
#: Default seconds between flushes; RELIABILITY.md asks for at least every 100 ms.
DEFAULT_FLUSH_INTERVAL_S = 0.1

_FILE_HEADER = struct.Struct("<8sI")
RECORD_HEADER = struct.Struct("<II")  # length, crc32(length bytes)
_CRC = struct.Struct("<I")
_LENGTH = struct.Struct("<I")
#: Bytes a record adds around its payload.
RECORD_OVERHEAD_BYTES = RECORD_HEADER.size + _CRC.size
# Array dtypes that may be rebuilt from raw bytes: bool, integers, floats, complex.
_NDARRAY_KINDS = frozenset("biufc")


class TornTailError(RecordError):
    """The data ends inside a record (the writer was killed mid-write, or a copy was cut short).

    Parameters
    ----------
    message : str
        What was found.
    offset : int
        Byte offset of the incomplete record's first byte.
    """

    def __init__(self, message: str, offset: int) -> None:
        super().__init__(message)
        self.offset = offset


class CorruptRecordError(RecordError):
    """A record's bytes are damaged (CRC mismatch, bad magic, undecodable payload).

    Parameters
    ----------
    message : str
        What was found.
    offset : int
        Byte offset of the damaged record's first byte (0 for the file header).
    """

    def __init__(self, message: str, offset: int) -> None:
        super().__init__(message)
        self.offset = offset


@dataclasses.dataclass(frozen=True)
class UnpackLimits:
    """Explicit msgpack limits for data that comes from outside the process.

    Each limit is additionally capped by the payload size where the payload is known, since
    every element costs at least one byte: a claimed 4-billion-element array is refused
    before anything is allocated.

    Attributes
    ----------
    max_buffer_size : int
        Longest payload decoded at all [bytes].
    max_str_len, max_bin_len, max_array_len, max_map_len, max_ext_len : int
        Passed to :func:`msgpack.unpackb`.
    max_depth : int
        Deepest container nesting accepted.
    strict_map_key : bool
        Only str/bytes map keys (msgpack's default); records allow any hashable key.
    """

    max_buffer_size: int = MAX_RECORD_BYTES
    max_str_len: int = 1024 * 1024
    max_bin_len: int = MAX_RECORD_BYTES
    max_array_len: int = 1_000_000
    max_map_len: int = 100_000
    max_ext_len: int = MAX_RECORD_BYTES
    max_depth: int = MAX_NESTING_DEPTH
    strict_map_key: bool = True

    def unpackb_limits(self, size_bytes: int) -> dict[str, int]:
        """The length limits for :func:`msgpack.unpackb`, each capped at ``size_bytes``, the
        size of the whole input."""
        return {"max_str_len": min(self.max_str_len, size_bytes), "max_bin_len": min(self.max_bin_len, size_bytes),
                "max_array_len": min(self.max_array_len, size_bytes),
                "max_map_len": min(self.max_map_len, size_bytes), "max_ext_len": min(self.max_ext_len, size_bytes)}


#: Limits used for record files.
RECORD_LIMITS = UnpackLimits(strict_map_key=False)
# The inside of an ndarray ext: [dtype str, shape list, raw bytes]; 32 dims like numpy.
_NDARRAY_LIMITS = UnpackLimits(max_str_len=64, max_array_len=32, max_map_len=0, max_ext_len=0,
                               max_depth=2)


def _check_depth(obj: Any, max_depth: int) -> None:
    # Iterative so a hostile payload cannot exhaust the Python stack here either.
    stack: list[tuple[Any, int]] = [(obj, 1)]
    while stack:
        item, depth = stack.pop()
        children = item.values() if isinstance(item, dict) else item
        for child in children:
            if isinstance(child, (list, dict)):
                if depth + 1 > max_depth:
                    raise ValueError(f"nesting deeper than {max_depth} levels")
                stack.append((child, depth + 1))


def _decode_ndarray(data: bytes) -> np.ndarray:
    fields = unpack_payload(data, _NDARRAY_LIMITS)
    if not (isinstance(fields, list) and len(fields) == 3):
        raise ValueError("ndarray ext must hold [dtype, shape, bytes]")
    dtype_str, shape, raw = fields
    if not isinstance(dtype_str, str) or not isinstance(raw, bytes) or not isinstance(shape, list):
        raise ValueError("ndarray ext must hold [dtype str, shape list, bytes]")
    try:
        dtype = np.dtype(dtype_str)
    except TypeError as exc:
        raise ValueError(f"ndarray dtype {dtype_str!r} not understood") from exc
    if dtype.kind not in _NDARRAY_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise ValueError(f"ndarray dtype {dtype_str!r} not allowed; allowed: bool, int, uint, float, complex")
    if not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape):
        raise ValueError(f"ndarray shape {shape!r} must be non-negative integers")
    # Exact Python-int product: a huge claimed shape cannot overflow into a match.
    if math.prod(shape) * dtype.itemsize != len(raw):
        raise ValueError(f"ndarray of shape {shape} and dtype {dtype_str} needs "
                         f"{math.prod(shape) * dtype.itemsize} bytes, has {len(raw)}")
    return np.frombuffer(raw, dtype=dtype).reshape(tuple(shape)).copy()


class _ExtError(ValueError):
    """A bad ext inside a payload (its message says what): passed on as it is."""


def _ext_hook(code: int, data: bytes) -> Any:
    if code != EXT_NDARRAY:
        raise _ExtError(f"unknown msgpack ext type {code} (allowed: {EXT_NDARRAY} = ndarray)")
    try:
        return _decode_ndarray(data)
    except ValueError as exc:
        raise _ExtError(str(exc)) from exc


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in _NDARRAY_KINDS or obj.dtype.fields is not None:
            raise TypeError(f"cannot record an ndarray of dtype {obj.dtype}; "
                            "allowed: bool, int, uint, float, complex")
        # tobytes() is C order whatever the strides; shape keeps 0-d arrays 0-d.
        body = msgpack.packb([obj.dtype.str, list(obj.shape), obj.tobytes()], use_bin_type=True)
        return msgpack.ExtType(EXT_NDARRAY, body)
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot record an object of type {type(obj).__name__}; allowed: None, bool, "
                    "int, float, str, bytes, list, tuple, dict, numpy arrays and scalars")


def pack_payload(obj: Any) -> bytes:
    """Encode ``obj`` as msgpack, numpy arrays as ext type :data:`EXT_NDARRAY`.

    Raises
    ------
    TypeError
        ``obj`` holds a type msgpack cannot carry (names the type and what is allowed).
    """
    return msgpack.packb(obj, default=_default, use_bin_type=True)


def unpack_payload(payload: bytes, limits: UnpackLimits = RECORD_LIMITS) -> Any:
    """Decode exactly one msgpack object that fills ``payload``, within ``limits``.

    Raises
    ------
    ValueError
        The payload is not one well-formed msgpack object within the limits (incomplete,
        trailing bytes, too large, too deep, unknown ext type, bad ndarray).
    """
    if len(payload) > limits.max_buffer_size:
        raise ValueError(f"msgpack payload of {len(payload)} bytes exceeds the cap of {limits.max_buffer_size}")
    # One msgpack.unpackb call, rather than an Unpacker built for each payload: the same
    # limits, a CAN log's frame decoded in 6.0-6.2 us against 8.4-14.4 (scripts/bench_records.py).
    try:
        obj = msgpack.unpackb(payload, ext_hook=_ext_hook, raw=False, strict_map_key=limits.strict_map_key,
                              **limits.unpackb_limits(len(payload)))
    except msgpack.ExtraData as exc:
        raise ValueError(f"{len(exc.extra)} bytes after the msgpack object") from exc
    except _ExtError as exc:
        raise ValueError(str(exc)) from exc
    except (ValueError, TypeError, msgpack.UnpackException) as exc:  # incomplete, over a limit, a bad byte or key
        raise ValueError(f"msgpack payload rejected: {type(exc).__name__} {exc}".strip()) from exc
    if isinstance(obj, (list, dict)):
        _check_depth(obj, limits.max_depth)
    return obj


def frame_payload(payload: bytes) -> bytes:
    """Wrap ``payload`` as one record: length, length CRC, payload, payload CRC."""
    length = _LENGTH.pack(len(payload))
    return b"".join((length, _CRC.pack(zlib.crc32(length)), payload, _CRC.pack(zlib.crc32(payload))))


def parse_record_header(header: bytes | bytearray | memoryview, offset: int = 0) -> int | None:
    """The payload length a record header announces, or None if its CRC does not match.

    Parameters
    ----------
    header : bytes-like
        At least ``offset + RECORD_HEADER.size`` bytes.
    offset : int
        Where the header starts in ``header``.
    """
    length, crc = RECORD_HEADER.unpack_from(header, offset)
    if zlib.crc32(_LENGTH.pack(length)) != crc:
        return None
    return int(length)


def payload_crc_ok(payload: bytes | bytearray | memoryview, crc_bytes: bytes | bytearray | memoryview) -> bool:
    """True if ``crc_bytes`` (4 bytes, little-endian) is the CRC32 of ``payload``."""
    return zlib.crc32(payload) == _CRC.unpack(crc_bytes)[0]


class RecordWriter(contextlib.AbstractContextManager["RecordWriter"]):
    """Append records to a new file; flushed at least every ``flush_interval_s``.

    A record is handed to the OS when an append finds a flush due, and a background thread
    flushes whatever is pending every ``flush_interval_s`` even when appends stop, so a
    killed process loses at most the records of the last flush interval.

    Parameters
    ----------
    path : str or Path
        The file to create.
    flush_interval_s : float
        Longest time a record stays in the process's buffer, in seconds (> 0).
    clock : callable
        Monotonic time in seconds, for deciding on append whether a flush is due.
    fsync : bool
        Also ``os.fsync`` after each flush (survives power loss, not only process death).
    background_flush : bool
        Run the flushing thread (turn off with a fake clock in tests).
    overwrite : bool
        Replace an existing file instead of refusing.

    Raises
    ------
    ValueError
        ``flush_interval_s`` is not a positive finite number.
    FileExistsError
        ``path`` exists and ``overwrite`` is False.

    Notes
    -----
    An error in the background flush (disk full) is kept and raised by the next
    :meth:`append`, :meth:`flush` or :meth:`close`.
    """

    def __init__(self, path: str | os.PathLike[str], flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
                 clock: Callable[[], float] = time.monotonic, *, fsync: bool = False,
                 background_flush: bool = True, overwrite: bool = False) -> None:
        if not (math.isfinite(flush_interval_s) and flush_interval_s > 0):
            raise ValueError(f"flush_interval_s={flush_interval_s!r}; allowed: a finite number > 0")
        self.path = Path(path)
        self.flush_interval_s = float(flush_interval_s)
        self._clock = clock
        self._fsync = fsync
        self._lock = threading.Lock()
        self._file: IO[bytes] | None = open(self.path, "wb" if overwrite else "xb")
        self._dirty = False
        self._error: BaseException | None = None
        self.records_written = 0
        try:
            self._file.write(_FILE_HEADER.pack(FILE_MAGIC, FORMAT_VERSION))
            self._flush_locked()  # a reader of a just-started recording sees a valid empty file
        except BaseException:
            self._file.close()
            raise
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if background_flush:
            self._thread = threading.Thread(target=self._flush_loop, daemon=True,
                                            name=f"RecordWriter-flush:{self.path.name}")
            self._thread.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        """True once :meth:`close` has run."""
        return self._file is None

    def append(self, obj: Any) -> None:
        """Append one record (any msgpack-able value; numpy arrays allowed).

        Raises
        ------
        TypeError
            ``obj`` holds a type that cannot be recorded.
        RecordError
            The encoded record is larger than :data:`MAX_RECORD_BYTES`.
        ValueError
            The writer is closed.
        OSError
            Writing or a previous background flush failed.
        """
        payload = pack_payload(obj)
        if len(payload) > MAX_RECORD_BYTES:
            raise RecordError(f"{self.path}: record of {len(payload)} bytes exceeds the cap of "
                              f"{MAX_RECORD_BYTES} bytes (MAX_RECORD_BYTES)")
        record = frame_payload(payload)
        with self._lock:
            file = self._open_file()
            file.write(record)
            self._dirty = True
            self.records_written += 1
            if self._clock() - self._last_flush_s >= self.flush_interval_s:
                self._flush_locked()

    def flush(self) -> None:
        """Hand every pending record to the OS now (and fsync if configured).

        Raises
        ------
        ValueError
            The writer is closed.
        OSError
            Flushing failed.
        """
        with self._lock:
            self._open_file()
            self._flush_locked()

    def close(self) -> None:
        """Stop the flush thread, flush, close. Idempotent.

        Raises
        ------
        OSError
            The final flush failed, or a background flush had failed.
        """
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        with self._lock:
            file, self._file = self._file, None
            if file is None:
                return
            try:
                if self._dirty:
                    file.flush()
                    if self._fsync:
                        os.fsync(file.fileno())
            finally:
                file.close()
            self._raise_kept_error()

    def _open_file(self) -> IO[bytes]:
        if self._file is None:
            raise ValueError(f"{self.path}: RecordWriter is closed")
        self._raise_kept_error()
        return self._file

    def _raise_kept_error(self) -> None:
        if self._error is not None:
            error, self._error = self._error, None
            raise error

    def _flush_locked(self) -> None:
        assert self._file is not None
        self._file.flush()
        if self._fsync:
            os.fsync(self._file.fileno())
        self._dirty = False
        self._last_flush_s = self._clock()

    def _flush_loop(self) -> None:
        while not self._stop.wait(self.flush_interval_s):
            with self._lock:
                if self._file is None or not self._dirty or self._error is not None:
                    continue
                try:
                    self._flush_locked()
                except OSError as exc:  # kept for the caller, never dropped
                    self._error = exc


@dataclasses.dataclass
class RecordReadResult:
    """What :func:`read_records` found.

    Attributes
    ----------
    records : list
        Every complete, intact record before the first damage, in order.
    error : RecordError or None
        The one damage found (:class:`TornTailError` or :class:`CorruptRecordError`), or None.
    valid_bytes : int
        Length of the intact prefix (header plus complete records).
    """

    records: list[Any]
    error: RecordError | None
    valid_bytes: int


class RecordReader(contextlib.AbstractContextManager["RecordReader"]):
    """Iterate over the records of a file; stops at the first damage.

    After iteration, :attr:`error` holds the damage (or None) and :attr:`valid_bytes` the
    intact prefix length. The reader reads only what the file holds, so it never waits.

    Parameters
    ----------
    source : str, Path or binary file
        A record file, or an open binary file positioned at its start.
    strict : bool
        Raise the damage error from the iteration instead of stopping quietly.
    max_record_bytes : int
        Refuse records announcing more payload than this.
    limits : UnpackLimits
        msgpack limits for each payload.

    Raises
    ------
    TornTailError, CorruptRecordError
        From iteration, only when ``strict``.
    """

    def __init__(self, source: str | os.PathLike[str] | IO[bytes], *, strict: bool = False,
                 max_record_bytes: int = MAX_RECORD_BYTES, limits: UnpackLimits = RECORD_LIMITS) -> None:
        if isinstance(source, (str, os.PathLike)):
            self.name = str(source)
            self._file: IO[bytes] = open(source, "rb")
            self._owns_file = True
        else:
            self.name = str(getattr(source, "name", "<stream>"))
            self._file = source
            self._owns_file = False
        self.strict = strict
        self.max_record_bytes = max_record_bytes
        self.limits = limits
        self.error: RecordError | None = None
        self.valid_bytes = 0

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        """Close the file if this reader opened it. Idempotent."""
        if self._owns_file:
            self._file.close()

    def __iter__(self) -> Iterator[Any]:
        try:
            self._read_file_header()
            while True:
                obj = self._read_one()
                if obj is _END:
                    return
                yield obj
        except RecordError as exc:
            self.error = exc
            if self.strict:
                raise

    def _damage(self, kind: type[TornTailError] | type[CorruptRecordError], what: str) -> RecordError:
        return kind(f"{self.name}: {what} at byte {self.valid_bytes}", self.valid_bytes)

    def _read_file_header(self) -> None:
        raw = self._file.read(_FILE_HEADER.size)
        if len(raw) < _FILE_HEADER.size:
            raise self._damage(TornTailError, f"file header cut short ({len(raw)} of {_FILE_HEADER.size} bytes)")
        magic, version = _FILE_HEADER.unpack(raw)
        if magic != FILE_MAGIC:
            raise self._damage(CorruptRecordError, f"not a record file (magic {magic!r}, expected {FILE_MAGIC!r})")
        if version != FORMAT_VERSION:
            raise self._damage(CorruptRecordError, f"format version {version} (supported: {FORMAT_VERSION})")
        self.valid_bytes = _FILE_HEADER.size

    def _read_one(self) -> Any:
        header = self._file.read(RECORD_HEADER.size)
        if not header:
            return _END
        if len(header) < RECORD_HEADER.size:
            raise self._damage(TornTailError, f"record header cut short ({len(header)} of {RECORD_HEADER.size} bytes)")
        length = parse_record_header(header)
        if length is None:
            raise self._damage(CorruptRecordError, "record header CRC mismatch")
        if length > self.max_record_bytes:
            raise self._damage(CorruptRecordError, f"record of {length} bytes exceeds the cap of "
                               f"{self.max_record_bytes} bytes")
        body = self._file.read(length + _CRC.size)
        if len(body) < length + _CRC.size:
            raise self._damage(TornTailError, f"record cut short ({len(body)} of {length + _CRC.size} bytes)")
        payload = body[:length]
        if not payload_crc_ok(payload, body[length:]):
            raise self._damage(CorruptRecordError, "record payload CRC mismatch")
        try:
            obj = unpack_payload(payload, self.limits)
        except ValueError as exc:
            raise self._damage(CorruptRecordError, f"record payload undecodable ({exc})") from exc
        self.valid_bytes += RECORD_HEADER.size + length + _CRC.size
        return obj


_END = object()


def read_records(source: str | os.PathLike[str] | IO[bytes], *, strict: bool = False,
                 max_record_bytes: int = MAX_RECORD_BYTES) -> RecordReadResult:
    """Read every complete record of a file, and the one damage that ended it, if any.

    Parameters
    ----------
    source : str, Path or binary file
        The record file.
    strict : bool
        Raise the damage error instead of returning it.
    max_record_bytes : int
        Refuse records announcing more payload than this.

    Returns
    -------
    RecordReadResult
        The intact records, the error (or None) and the intact prefix length.

    Raises
    ------
    TornTailError, CorruptRecordError
        Only when ``strict`` and the file is damaged.
    FileNotFoundError
        ``source`` does not exist.
    """
    with RecordReader(source, strict=strict, max_record_bytes=max_record_bytes) as reader:
        records = list(reader)
        return RecordReadResult(records=records, error=reader.error, valid_bytes=reader.valid_bytes)
