"""Crash-safe recording of one bench test, its export, and the CAN log of a run.

A test recording is a :mod:`protocols.records` file (append-only, CRC-checked, flushed at
least every 100 ms, so a killed bench loses at most the last flush interval):

1. a header: ``{"type": "header", "format": "sbds-test-recording", "version", "test",
   "protocol", "configuration", "meta", "channels", "units", "rate_hz", "git_revision",
   "started_unix_s"}``;
2. one record per accepted DAQ block: ``{"type": "block", "seq", "t0", "samples"}``
   (float32, samples x channels);
3. a trailer: ``{"type": "trailer", "status": "complete"|"aborted", "blocks", "report"}``
   with the DAQ link's report (counts and events of gaps, CRC errors, duplicates...).

:func:`read_test_recording` gives back the header, the samples on one grid (NaN where a
block is missing), the report and the damage found (a torn tail after a crash).
:func:`to_csv` exports any recording. CSV and python-can log formats are written after
the run, never during it (RELIABILITY.md "Recording"): :class:`CanLogger` records the raw
CAN frames with a RecordWriter while the run lasts, :func:`can_log_to_blf` converts them
to ``.blf`` or ``.asc`` afterwards.
"""

from __future__ import annotations

import math
import os
import subprocess
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, NamedTuple

import can
import numpy as np

from protocols.daq_wire import AssembledSamples, SampleBlock, StreamReport, assemble_blocks
from protocols.errors import RecordError, StreamError
from protocols.records import DEFAULT_FLUSH_INTERVAL_S, RecordWriter, read_records

RECORDING_FORMAT = "sbds-test-recording"
CAN_LOG_FORMAT = "sbds-can-log"
FORMAT_VERSION = 1
#: Longest wait for ``git rev-parse`` [s]: a missing or slow git never delays a test.
GIT_TIMEOUT_S = 5.0
#: Seconds the CAN logger's receive thread waits per ``recv`` (bounds how fast it stops).
CAN_RECV_TIMEOUT_S = 0.05


def git_revision(cwd: str | os.PathLike[str] | None = None) -> str | None:
    """The checkout's revision (``git describe --always --dirty``), or None without git."""
    try:
        done = subprocess.run(["git", "describe", "--always", "--dirty", "--abbrev=12"], cwd=cwd,
                              capture_output=True, text=True, timeout=GIT_TIMEOUT_S, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    if done.returncode != 0:
        return None
    return done.stdout.strip() or None


def report_to_dict(report: StreamReport) -> dict[str, Any]:
    """A stream report as plain values: ``summary``, ``clean``, ``counts``, ``events``."""
    return {"summary": report.summary(), "clean": report.clean,
            "counts": {str(k): int(n) for k, n in report.counts.items() if n},
            "events": [{"kind": str(e.kind), "detail": e.detail, "offset": e.offset, "seq": e.seq}
                       for e in report.events]}


class Recorder:
    """Write one test's recording: header now, a record per block, trailer at the end.

    Parameters
    ----------
    path : str or Path
        The file to create (refused if it exists).
    test : str
        Test name (e.g. ``"freq_5hz_sbds"``).
    protocol : str
        Bench protocol (PHYSICS.md "Bench protocols"), e.g. ``"frequency_points"``.
    configuration : mapping
        Rig set-up and parameters of the test (plain values).
    channels : sequence of str
        DAQ channels, in column order.
    rate_hz : float
        DAQ sample rate.
    meta : mapping, optional
        Anything else worth keeping (drive, seed, controller law ...).
    units : mapping, optional
        Channel -> unit.
    git_rev : str, optional
        Revision to record; by default :func:`git_revision` of the working directory.
    flush_interval_s : float
        Longest time a record stays unflushed.

    Raises
    ------
    FileExistsError
        ``path`` exists.
    TypeError
        ``configuration`` or ``meta`` holds something that cannot be recorded.
    """

    def __init__(self, path: str | os.PathLike[str], *, test: str, protocol: str,
                 configuration: Mapping[str, Any], channels: Sequence[str], rate_hz: float,
                 meta: Mapping[str, Any] | None = None, units: Mapping[str, str] | None = None,
                 git_rev: str | None = None, flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S) -> None:
        self.path = Path(path)
        self.channels = tuple(channels)
        self.rate_hz = float(rate_hz)
        self.blocks = 0
        self._writer = RecordWriter(self.path, flush_interval_s)
        self._finished = False
        try:
            self._writer.append({
                "type": "header", "format": RECORDING_FORMAT, "version": FORMAT_VERSION, "test": test,
                "protocol": protocol, "configuration": dict(configuration), "meta": dict(meta or {}),
                "channels": list(self.channels), "units": dict(units or {}), "rate_hz": self.rate_hz,
                "git_revision": git_rev if git_rev is not None else git_revision(),
                "started_unix_s": time.time()})
        except BaseException:
            self._writer.close()
            raise

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc is not None and not self._finished:
            self.finish(status="aborted", detail=f"{type(exc).__name__}: {exc}".splitlines()[0])
        self.close()

    def add_block(self, block: SampleBlock) -> None:
        """Record one accepted block.

        Raises
        ------
        StreamError
            Its channels or rate differ from the header's.
        """
        if block.channels != self.channels or block.rate_hz != self.rate_hz:
            raise StreamError(f"{self.path}: block {block.seq} has channels {list(block.channels)} at "
                              f"{block.rate_hz:g} Hz; the recording has {list(self.channels)} at {self.rate_hz:g} Hz")
        self._writer.append({"type": "block", "seq": block.seq, "t0": block.t0_s, "samples": block.samples})
        self.blocks += 1

    def finish(self, report: StreamReport | None = None, *, status: str = "complete", detail: str = "",
               **summary: Any) -> None:
        """Write the trailer and close (idempotent; a second call does nothing).

        Parameters
        ----------
        report : StreamReport, optional
            The DAQ link's report.
        status : {'complete', 'aborted'}
        detail : str
            Why it was aborted, or a note.
        **summary
            Further plain values (rig state, drive progress ...).
        """
        if self._finished:
            return
        self._finished = True
        self._writer.append({"type": "trailer", "status": status, "detail": detail, "blocks": self.blocks,
                             "report": report_to_dict(report) if report is not None else None,
                             "summary": summary, "ended_unix_s": time.time()})
        self.close()

    def close(self) -> None:
        """Close without a trailer if none was written (idempotent)."""
        self._writer.close()


class Recording(NamedTuple):
    """What :func:`read_test_recording` found.

    Attributes
    ----------
    header : dict
    samples : AssembledSamples or None
        Every recorded block on one grid (NaN in gaps); None without blocks.
    report : dict or None
        The trailer's link report; None without a trailer (the bench was killed).
    error : RecordError or None
        The damage that ended the file (a torn tail), if any.
    """

    header: dict[str, Any]
    samples: AssembledSamples | None
    report: dict[str, Any] | None
    error: RecordError | None


def _block_from_record(rec: Mapping[str, Any], header: Mapping[str, Any]) -> SampleBlock:
    return SampleBlock(seq=rec["seq"], t0_s=rec["t0"], rate_hz=header["rate_hz"],
                       channels=tuple(header["channels"]), samples=rec["samples"])


def read_test_recording(path: str | os.PathLike[str]) -> Recording:
    """Read a test recording back: header, samples, report, and any damage.

    Reading stops at the first damaged record (every intact one before it is used); the
    damage is returned, not raised, so a crashed test still yields its data.

    Raises
    ------
    RecordError
        The file holds no readable test header (not a recording, or cut inside it).
    FileNotFoundError
        ``path`` does not exist.
    """
    result = read_records(path)
    records = result.records
    if not records or not isinstance(records[0], dict) or records[0].get("format") != RECORDING_FORMAT:
        why = f" ({result.error})" if result.error is not None else ""
        raise RecordError(f"{path}: not a test recording: no {RECORDING_FORMAT} header{why}")
    header = records[0]
    if header.get("version") != FORMAT_VERSION:
        raise RecordError(f"{path}: recording version {header.get('version')!r}; supported: {FORMAT_VERSION}")
    blocks: list[SampleBlock] = []
    report: dict[str, Any] | None = None
    error = result.error
    for index, rec in enumerate(records[1:], start=1):
        kind = rec.get("type") if isinstance(rec, dict) else None
        try:
            if kind == "block":
                blocks.append(_block_from_record(rec, header))
            elif kind == "trailer":
                report = rec.get("report")
                break
            else:
                raise StreamError(f"unknown record type {kind!r}")
        except (StreamError, KeyError, TypeError) as exc:
            error = RecordError(f"{path}: record {index}: {exc}")
            break
    samples = assemble_blocks(blocks) if blocks else None
    return Recording(header, samples, report, error)


def to_csv(path: str | os.PathLike[str], out_csv: str | os.PathLike[str]) -> int:
    """Export a test recording as CSV: ``t_s``, ``valid`` (1/0) and one column per channel.

    Missing samples (gaps) are written as ``nan`` with ``valid`` 0, never filled in.

    Returns
    -------
    int
        Rows written.

    Raises
    ------
    RecordError
        Not a test recording.
    """
    rec = read_test_recording(path)
    channels = list(rec.header["channels"])
    out = Path(out_csv)
    tmp = out.with_name(out.name + ".tmp")
    with open(tmp, "w", encoding="ascii", newline="") as fh:
        fh.write(",".join(["t_s", "valid", *channels]) + "\n")
        if rec.samples is not None:
            s = rec.samples
            # t in float64 (%.10g keeps 0.1 ms over 10^5 s); samples as float32 recorded them.
            np.savetxt(fh, np.column_stack([s.time_s, s.valid.astype(float)]
                                           + [s.data[c].astype(float) for c in channels]),
                       fmt=["%.10g", "%d"] + ["%.9g"] * len(channels), delimiter=",")
    tmp.replace(out)
    return 0 if rec.samples is None else int(rec.samples.valid.size)


# -- CAN traffic --------------------------------------------------------------------------------

def _message_record(msg: can.Message) -> dict[str, Any]:
    channel = msg.channel if isinstance(msg.channel, (int, str)) else None
    return {"t": float(msg.timestamp), "id": int(msg.arbitration_id), "ext": bool(msg.is_extended_id),
            "rtr": bool(msg.is_remote_frame), "err": bool(msg.is_error_frame), "fd": bool(msg.is_fd),
            "brs": bool(msg.bitrate_switch), "esi": bool(msg.error_state_indicator), "rx": bool(msg.is_rx),
            "dlc": int(msg.dlc), "ch": channel, "data": bytes(msg.data)}


def _message_from_record(rec: Mapping[str, Any]) -> can.Message:
    return can.Message(timestamp=rec["t"], arbitration_id=rec["id"], is_extended_id=rec["ext"],
                       is_remote_frame=rec["rtr"], is_error_frame=rec["err"], is_fd=rec["fd"],
                       bitrate_switch=rec["brs"], error_state_indicator=rec["esi"], is_rx=rec["rx"],
                       dlc=rec["dlc"], channel=rec["ch"], data=rec["data"])


class CanLogger(can.Listener):
    """Record every frame of a python-can bus as raw records while a run lasts.

    A :class:`can.Notifier` thread receives; each frame becomes one record (timestamp, id,
    flags, dlc, channel, data) after a header record. Convert with :func:`can_log_to_blf`
    after the run. An error in the receive thread or the writer is kept and raised by
    :meth:`close`.

    Parameters
    ----------
    bus : can.BusABC
        Opened by the caller, who also shuts it down (after :meth:`close`).
    path : str or Path
        The record file to create.
    flush_interval_s : float
        Longest time a frame stays unflushed.
    """

    def __init__(self, bus: can.BusABC, path: str | os.PathLike[str], *,
                 flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S) -> None:
        self.bus = bus
        self.path = Path(path)
        self.messages = 0
        self._error: BaseException | None = None
        self._lock = threading.Lock()
        self._counted = threading.Condition(self._lock)
        self._writer = RecordWriter(self.path, flush_interval_s)
        self._writer.append({"type": "header", "format": CAN_LOG_FORMAT, "version": FORMAT_VERSION,
                             "channel_info": str(getattr(bus, "channel_info", "")),
                             "started_unix_s": time.time()})
        self._notifier: can.Notifier | None = None

    def start(self) -> CanLogger:
        """Start receiving (idempotent)."""
        if self._notifier is None:
            self._notifier = can.Notifier(self.bus, [self], timeout=CAN_RECV_TIMEOUT_S)
        return self

    def __enter__(self) -> CanLogger:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def on_message_received(self, msg: can.Message) -> None:
        """Record one frame (receive thread)."""
        with self._counted:
            if self._writer.closed:
                return
            self._writer.append(_message_record(msg))
            self.messages += 1
            self._counted.notify_all()

    def wait_for(self, count: int, timeout_s: float) -> bool:
        """Wait until ``count`` frames are recorded; False if ``timeout_s`` passes first."""
        with self._counted:
            return self._counted.wait_for(lambda: self.messages >= count or self._error is not None, timeout_s) \
                and self.messages >= count

    def on_error(self, exc: Exception) -> None:
        """Keep a receive-thread error for :meth:`close` (the Notifier stops that thread)."""
        with self._counted:
            self._error = self._error or exc
            self._counted.notify_all()

    def stop(self) -> None:
        """Flush and close the file (python-can's Listener hook; the Notifier calls it)."""
        with self._lock:
            self._writer.close()

    def close(self) -> None:
        """Stop the receive thread and close the file (idempotent).

        Raises
        ------
        Exception
            An error kept from the receive thread or the writer.
        """
        notifier, self._notifier = self._notifier, None
        if notifier is not None:
            notifier.stop()
        self.stop()
        if self._error is not None:
            error, self._error = self._error, None
            raise error


class CanLogConversion(NamedTuple):
    """What :func:`can_log_to_blf` did.

    Attributes
    ----------
    messages : int
        Frames written.
    error : RecordError or None
        Damage that ended the raw log (a torn tail after a crash): the frames before it
        were converted.
    """

    messages: int
    error: RecordError | None


def can_log_to_blf(records_path: str | os.PathLike[str], out_path: str | os.PathLike[str]) -> CanLogConversion:
    """Convert a :class:`CanLogger` file to a python-can log: ``.blf`` (BLFWriter) or ``.asc`` (ASCWriter).

    Raises
    ------
    ValueError
        ``out_path`` ends neither in ``.blf`` nor in ``.asc``.
    RecordError
        ``records_path`` is not a CAN log, or a frame record is malformed.
    """
    out = Path(out_path)
    writers = {".blf": can.BLFWriter, ".asc": can.ASCWriter}
    if out.suffix.lower() not in writers:
        raise ValueError(f"{out}: CAN log format {out.suffix!r}; allowed: .blf, .asc")
    result = read_records(records_path)
    records = result.records
    if not records or not isinstance(records[0], dict) or records[0].get("format") != CAN_LOG_FORMAT:
        raise RecordError(f"{records_path}: not a CAN log: no {CAN_LOG_FORMAT} header")
    messages = []
    for index, rec in enumerate(records[1:], start=1):
        try:
            msg = _message_from_record(rec)
        except (KeyError, TypeError, ValueError) as exc:
            raise RecordError(f"{records_path}: record {index} is not a CAN frame: {exc}") from exc
        if not math.isfinite(msg.timestamp):
            raise RecordError(f"{records_path}: record {index} has timestamp {msg.timestamp}")
        messages.append(msg)
    # Written to a temporary name first: a half-written log never takes the real name.
    tmp = out.with_name(out.name + ".tmp")
    writer = writers[out.suffix.lower()](tmp)
    try:
        for msg in messages:
            writer.on_message_received(msg)
    finally:
        writer.stop()
    tmp.replace(out)
    count = len(messages)
    return CanLogConversion(count, result.error)
