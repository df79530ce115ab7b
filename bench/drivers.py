"""Instrument drivers of the bench: the rig (MTS exciter) and the DAQ (DH5929N).

Both open their link with :func:`serial.serial_for_url`, so a TCP instrument
(``socket://127.0.0.1:PORT``, what ``sbds-firmware --rig-port/--daq-port`` serves), a real
serial port (``/dev/ttyUSB0``) and pyserial's ``loop://`` all work. Every wait is bounded
by a named timeout; a dead or silent peer ends in one :class:`~protocols.errors.StreamError`
line naming the link.

The DAQ driver passes every received block through a :class:`~protocols.daq_wire.BlockChecker`
sharing one :class:`~protocols.daq_wire.StreamReport` with the frame decoder: damaged
frames (CRC), missing blocks (gaps) and repeats (duplicates) are counted there and never
used; :meth:`DaqDriver.assembled` lays the accepted blocks on one grid with NaN where
data is missing.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from types import TracebackType
from typing import Any, Self

import serial

from protocols.daq_wire import (READ_BYTES, AssembledSamples, BlockChecker, ControlMessage, Frame, FrameDecoder,
                                SampleBlock, StreamEventKind, StreamReport, assemble_blocks, encode_frame,
                                read_available)
from protocols.errors import StreamError
from protocols.rig_wire import RigClient, RigSetup, RigState, ScpiErrorEntry, Specimen, SprungMass

#: Longest wait for one rig reply [s] (a query is answered within one simulation period).
RIG_REPLY_TIMEOUT_S = 5.0
#: Seconds between ``STAT?`` polls in :meth:`RigDriver.wait_done` without a progress callback.
DONE_POLL_INTERVAL_S = 0.05
#: Longest wait for the first byte of one DAQ read [s] (bounds :meth:`DaqDriver.poll`).
DAQ_READ_TIMEOUT_S = 0.05
#: Longest wait for a DAQ reply (ack, status, error) [s].
DAQ_REPLY_TIMEOUT_S = 5.0
#: Longest a write may block on a peer that does not read [s] (pyserial ``write_timeout``).
WRITE_TIMEOUT_S = 5.0


class RigError(StreamError):
    """The rig reported errors (its SCPI error queue) or ended a drive in ERROR.

    Parameters
    ----------
    message : str
        One line.
    entries : list of ScpiErrorEntry
        The queued errors.
    """

    def __init__(self, message: str, entries: Sequence[ScpiErrorEntry] = ()) -> None:
        super().__init__(message)
        self.entries = list(entries)


def open_port(url: str, timeout_s: float, what: str) -> Any:
    """Open a pyserial URL with a read timeout (writes bounded by :data:`WRITE_TIMEOUT_S`).

    Raises
    ------
    StreamError
        The port or host is not there (wraps pyserial's SerialException and OSError).
    """
    try:
        return serial.serial_for_url(url, timeout=timeout_s, write_timeout=WRITE_TIMEOUT_S)
    except (serial.SerialException, OSError, ValueError) as exc:
        raise StreamError(f"{what} link {url}: cannot open: {str(exc).splitlines()[0] if str(exc) else exc!r}") \
            from exc


class _Link:
    """A driver's pyserial link: opened on construction, closed once, a context manager."""

    def __init__(self, url: str, timeout_s: float, what: str) -> None:
        self.url = url
        self.what = what
        self.port = open_port(url, timeout_s, what)

    def close(self) -> None:
        """Close the link (idempotent)."""
        self.port.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def _failure(self, exc: BaseException, doing: str = "") -> StreamError:
        text = str(exc).splitlines()[0] if str(exc) else repr(exc)
        return StreamError(f"{self.what} link {self.url}: {doing}{text}")

    def _write(self, data: bytes) -> None:
        try:
            self.port.write(data)
            self.port.flush()
        except (serial.SerialException, OSError) as exc:
            raise self._failure(exc, "write failed: ") from exc


class RigDriver(_Link):
    """The exciter over its SCPI link.

    Parameters
    ----------
    url : str
        pyserial URL (``socket://127.0.0.1:PORT``, a device, ``loop://``).
    reply_timeout_s : float
        Longest wait for each reply.

    Raises
    ------
    StreamError
        The link cannot be opened.
    """

    def __init__(self, url: str, *, reply_timeout_s: float = RIG_REPLY_TIMEOUT_S) -> None:
        super().__init__(url, reply_timeout_s, "rig")
        self.reply_timeout_s = reply_timeout_s
        self.client = RigClient(self.port)

    def identify(self) -> str:
        """The rig's ``*IDN?`` reply.

        Raises
        ------
        StreamError
            No reply within the timeout.
        """
        return self.client.identify()

    def reset(self) -> None:
        """``*RST`` (stop, default set-up, no drive) and ``*CLS``; then check nothing queued.

        Raises
        ------
        RigError
            The rig queued errors.
        """
        self.client.reset()
        self.client.write("*CLS")
        self.check()

    def errors(self) -> list[ScpiErrorEntry]:
        """Drain the rig's error queue."""
        return self.client.errors()

    def check(self) -> None:
        """Raise if the rig has queued errors (draining the queue).

        Raises
        ------
        RigError
            Naming every queued error.
        """
        entries = self.client.errors()
        if entries:
            raise RigError(f"rig {self.url} reported: " + "; ".join(e.format() for e in entries), entries)

    def configure(self, *, sbds: bool | None = None, sprung: SprungMass | str | None = None,
                  tbar: bool | None = None, specimen: Specimen | str | None = None) -> None:
        """Set up the rig (None leaves a setting alone); only while IDLE.

        Parameters
        ----------
        sbds : bool, optional
            SBDS fitted.
        sprung : {'FIXED', 'FREE'}, optional
        tbar : bool, optional
            Torsion bar connected.
        specimen : {'SUSP', 'BUFFER'}, optional
            The station, or the buffer alone.

        Raises
        ------
        ValueError
            An unknown sprung-mass or specimen value (nothing is sent).
        RigError
            The rig refused (e.g. ``-221`` while RUNNING or DONE: STOP first).
        """
        self.client.configure(sbds=sbds, sprung=sprung, tbar=tbar, specimen=specimen)
        self.check()

    def set_up(self, setup: RigSetup) -> None:
        """Build the rig as ``setup`` says (every ``CONF`` command); only while IDLE.

        Raises
        ------
        RigError
            The rig refused (e.g. ``-221`` while RUNNING or DONE: STOP first).
        """
        self.client.set_up(setup)
        self.check()

    def upload_drive(self, displacement_m: Any, rate_hz: float) -> None:
        """Send a drive file (exciter displacement [m]) and its rate [Hz].

        Raises
        ------
        ValueError
            Not a non-empty 1-D array of finite numbers.
        RigError
            The rig refused it (not IDLE, out of range).
        """
        self.client.upload_drive(displacement_m, rate_hz)
        self.check()

    def start(self) -> None:
        """START the drive.

        Raises
        ------
        RigError
            Not IDLE, or no drive loaded.
        """
        self.client.start()
        self.check()

    def stop(self) -> None:
        """STOP (back to IDLE from any state)."""
        self.client.stop()
        self.check()

    def state(self) -> RigState:
        """``STAT?``."""
        return self.client.state()

    def wait_done(self, timeout_s: float, progress: Callable[[RigState, float], None] | None = None, *,
                  poll_interval_s: float = DONE_POLL_INTERVAL_S) -> RigState:
        """Wait until the drive has played (DONE).

        Parameters
        ----------
        timeout_s : float
            Longest wait (wall clock) [s].
        progress : callable, optional
            Called after every ``STAT?`` with the state and the seconds waited; the place to
            read the DAQ meanwhile (e.g. ``lambda *_: daq.poll()``), whose own bounded
            read then paces the polling.
        poll_interval_s : float
            Least time between two ``STAT?`` queries [s].

        Returns
        -------
        RigState
            DONE.

        Raises
        ------
        RigError
            The rig ended in ERROR (with its queued errors) or went IDLE before the end.
        StreamError
            Not DONE within ``timeout_s``, or the link failed.
        """
        start = time.monotonic()
        pause = threading.Event()  # never set: a bounded wait between polls
        while True:
            polled = time.monotonic()
            state = self.state()
            elapsed_s = polled - start
            if progress is not None:
                progress(state, elapsed_s)
            if state is RigState.DONE:
                return state
            if state is RigState.ERROR:
                entries = self.client.errors()
                raise RigError(f"rig {self.url} ended the drive in ERROR: "
                               + ("; ".join(e.format() for e in entries) or "no error queued"), entries)
            if state is RigState.IDLE:
                raise RigError(f"rig {self.url} is IDLE: the drive was stopped or never started")
            if elapsed_s > timeout_s:
                raise StreamError(f"rig {self.url}: drive not DONE within {timeout_s:g} s (state {state})")
            rest_s = poll_interval_s - (time.monotonic() - polled)
            if rest_s > 0:
                pause.wait(rest_s)


class DaqDriver(_Link):
    """The DAQ over its block link: configure, start, read checked blocks, stop.

    Parameters
    ----------
    url : str
        pyserial URL (``socket://127.0.0.1:PORT``, a device, ``loop://``).
    read_timeout_s : float
        Longest wait for the first byte of one read (bounds :meth:`poll`).
    reply_timeout_s : float
        Longest wait for a reply to a control message.
    read_bytes : int
        Bytes asked of the link per read.
    on_block : callable, optional
        Called with every accepted block, in order (a recorder's ``add_block``).

    Attributes
    ----------
    report : StreamReport
        Damage (decoder) and sequence problems (checker) of this link, all acquisitions.
    blocks : list of SampleBlock
        Blocks accepted since the last :meth:`start`.

    Raises
    ------
    StreamError
        The link cannot be opened.
    """

    def __init__(self, url: str, *, read_timeout_s: float = DAQ_READ_TIMEOUT_S,
                 reply_timeout_s: float = DAQ_REPLY_TIMEOUT_S, read_bytes: int = READ_BYTES,
                 on_block: Callable[[SampleBlock], None] | None = None) -> None:
        super().__init__(url, read_timeout_s, "DAQ")
        self.read_timeout_s = read_timeout_s
        self.reply_timeout_s = reply_timeout_s
        self.read_bytes = read_bytes
        self.on_block = on_block
        self.report = StreamReport()
        self.decoder = FrameDecoder(self.report)
        self.checker = BlockChecker(self.report)
        self.blocks: list[SampleBlock] = []
        self._replies: list[ControlMessage] = []

    # -- link --------------------------------------------------------------------------------
    def _read(self, wait_s: float) -> bytes:
        try:
            return read_available(self.port, self.read_bytes, wait_s)
        except StreamError as exc:
            raise self._failure(exc.__cause__ or exc) from exc

    def _take(self, frames: list[Frame]) -> list[SampleBlock]:
        accepted = []
        for frame in frames:
            if isinstance(frame, SampleBlock):
                if self.checker.check(frame):
                    accepted.append(frame)
                    self.blocks.append(frame)
                    if self.on_block is not None:
                        self.on_block(frame)
            else:
                self._replies.append(frame)
        return accepted

    def poll(self, wait_s: float | None = None) -> list[SampleBlock]:
        """Read what has arrived (waiting at most ``wait_s``, default the read timeout).

        Returns
        -------
        list of SampleBlock
            The blocks accepted by this read (damaged, missing and repeated ones are in
            :attr:`report`, never here).

        Raises
        ------
        StreamError
            The link failed or the peer closed it.
        """
        data = self._read(self.read_timeout_s if wait_s is None else wait_s)
        return self._take(self.decoder.feed(data)) if data else []

    def _request(self, kind: str, **fields: Any) -> ControlMessage:
        self._write(encode_frame(ControlMessage(kind, fields)))
        deadline = time.monotonic() + self.reply_timeout_s
        while True:
            for i, reply in enumerate(self._replies):
                if (reply.kind == "ack" and reply.fields.get("of") == kind) or reply.kind in ("error", "status"):
                    del self._replies[:i + 1]
                    if reply.kind == "error":
                        raise StreamError(f"DAQ {self.url} refused {kind}: {reply.fields.get('message')} "
                                          f"(code {reply.fields.get('code')})")
                    return reply
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise StreamError(f"DAQ {self.url}: no reply to {kind} within {self.reply_timeout_s:g} s "
                                  f"({self.report.summary()})")
            self.poll(min(remaining, self.read_timeout_s))

    # -- requests ----------------------------------------------------------------------------
    def configure(self, channels: Sequence[str], rate_hz: float = 10_000.0, block_samples: int | None = None) -> None:
        """Select channels, sample rate (10 kHz or an integer divisor) and block size.

        Raises
        ------
        StreamError
            The DAQ refused (unknown channel, bad rate, acquiring) or did not answer.
        """
        fields: dict[str, Any] = {"channels": list(channels), "rate_hz": float(rate_hz)}
        if block_samples is not None:
            fields["block_samples"] = int(block_samples)
        self._request("configure", **fields)

    def start(self) -> None:
        """Start an acquisition (sequence numbers restart; :attr:`blocks` is emptied).

        Raises
        ------
        StreamError
            No ack.
        """
        self.checker.reset()
        self.blocks = []
        self._request("start")

    def stop(self) -> list[SampleBlock]:
        """Stop acquiring; the last, shorter block arrives before the ack.

        Returns
        -------
        list of SampleBlock
            Every block accepted in this acquisition.

        Raises
        ------
        StreamError
            No ack.
        """
        ack = self._request("stop")
        sent = ack.fields.get("next_seq")
        last = self.blocks[-1].seq if self.blocks else -1
        if isinstance(sent, int) and sent - 1 > last:
            # Lost at the very end: no later block reveals this gap to the checker.
            self.report.add(StreamEventKind.GAP, f"blocks {last + 1}..{sent - 1} missing at the end", seq=sent - 1)
            self.report.counts["missing_blocks"] += sent - 1 - last
        return self.blocks

    def status(self) -> dict[str, Any]:
        """The DAQ's ``status`` fields (state, channels, rate_hz, next_seq, counters...)."""
        return dict(self._request("status").fields)

    def assembled(self) -> AssembledSamples:
        """The accepted blocks of this acquisition on one grid, NaN where blocks are missing.

        Raises
        ------
        StreamError
            No blocks.
        """
        return assemble_blocks(self.blocks)
