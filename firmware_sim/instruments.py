"""The rig's two instruments on TCP: the exciter's SCPI link and the DAQ's block stream.

:class:`RigServer` and :class:`DaqServer` each listen on one address (127.0.0.1 unless
the user names another; port 0 picks a free port, :attr:`InstrumentServer.address` tells
which) and serve one client at a time: a second connection is closed at once, as a busy
instrument refuses it. Each has one thread that only moves bytes (accept, receive, send,
through a selector with a wake-up socket). Everything the bytes mean is decided in the
simulation loop's thread, which calls :meth:`RigStation.period` once per period:

- :meth:`RigServer.service` parses the received bytes (``protocols.rig_wire``; faults go
  to the SCPI error queue that ``SYST:ERR?`` reads) and has the :class:`Exciter` carry
  out each command; replies go back through the server thread;
- the exciter plays the drive, the :class:`~firmware_sim.daq.Acquisition` samples the
  rows the plant wrote after every step;
- :meth:`DaqServer.service` handles control messages (``configure``, ``start``, ``stop``,
  ``status``; ``protocols.daq_wire`` framing, bounded msgpack) and :meth:`DaqServer.flush`
  sends the finished blocks.

So the plant, the exciter and the acquisition are touched by one thread only; the
hand-over is a locked queue of received bytes each way.

Fault injection (tests and demonstrations): a :class:`FaultInjection` given to
:class:`DaqServer` drops, corrupts or repeats chosen blocks on the wire, so the bench's
gap, CRC and duplicate detection can be shown to work end to end.
"""

from __future__ import annotations

import collections
import dataclasses
import selectors
import socket
import threading
import time
from collections.abc import Callable
from types import TracebackType
from typing import Any

from firmware_sim.daq import ERR_BAD_REQUEST, Acquisition, DaqRequestError
from firmware_sim.exciter import Exciter
from protocols.daq_wire import ControlMessage, FrameDecoder, SampleBlock, encode_frame
from protocols.errors import SbdsError
from protocols.rig_wire import MAX_DRIVE_BYTES, RigCommandParser, format_reply
from runtime.logfmt import get_logger

#: Default address every server binds (RELIABILITY.md "Security").
DEFAULT_HOST = "127.0.0.1"
#: Bytes received but not yet serviced before the server stops reading (TCP then pushes
#: back on the client): one largest drive file plus room for its command lines.
MAX_INBOX_BYTES = MAX_DRIVE_BYTES + 1024 * 1024
#: Bytes queued for a client before the DAQ applies its overflow policy (80 s of the 13
#: station channels at 10 kHz; a bench that reads at all keeps far below).
MAX_OUTBOX_BYTES = 64 * 1024 * 1024
#: Longest wait for outbox room under the ``block`` policy before a block is dropped [s]:
#: a stuck bench must not freeze the rig (and its CAN stream) for good.
DAQ_STALL_TIMEOUT_S = 2.0
#: Bytes asked of the socket per receive.
RECV_BYTES = 256 * 1024

log = get_logger("instruments")


class ListenError(SbdsError, OSError):
    """A server cannot listen on its address (in use, not this host's, not permitted)."""


@dataclasses.dataclass
class _Inbox:
    """What the server thread hands to the simulation thread, in arrival order."""

    events: collections.deque[tuple[str, int, bytes]] = dataclasses.field(default_factory=collections.deque)
    nbytes: int = 0


class InstrumentServer:
    """A TCP server for one client at a time whose thread only moves bytes.

    :meth:`service` (called from the simulation thread) hands what arrived to the
    subclass: :meth:`_on_open` for a new client, :meth:`_on_data` for its bytes,
    :meth:`_on_close` when it left; replies go out with :meth:`_send`.

    Parameters
    ----------
    host : str
        Address to bind (127.0.0.1 unless the user names another).
    port : int
        Port to bind; 0 picks a free one (see :attr:`address`).
    name : str
        For the thread name and log lines.
    input_event : threading.Event, optional
        Set whenever bytes arrive (a simulation loop waiting while idle wakes on it).
    max_inbox_bytes : int
        Received bytes held before the server stops reading (TCP back-pressure).
    recv_bytes : int
        Bytes asked of the socket per receive.

    Notes
    -----
    An unexpected error in the server thread is kept and raised by the next
    :meth:`service` or :meth:`stop` call, never only logged.
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = 0, *, name: str = "instrument",
                 input_event: threading.Event | None = None, max_inbox_bytes: int = MAX_INBOX_BYTES,
                 recv_bytes: int = RECV_BYTES) -> None:
        self.host = host
        self.port = port
        self.name = name
        self.input_event = input_event if input_event is not None else threading.Event()
        self.max_inbox_bytes = max_inbox_bytes
        self.recv_bytes = recv_bytes
        self.connections = 0
        self.refused_connections = 0
        self._lock = threading.Lock()
        self._room = threading.Condition(self._lock)
        self._inbox = _Inbox()
        self._outbox: collections.deque[memoryview] = collections.deque()
        self._outbox_bytes = 0
        self._conn_id = 0          # id of the connected client (0: none); guarded by _lock
        self._listener: socket.socket | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._error: BaseException | None = None
        self._serviced_conn = 0    # the client service() is talking to (simulation thread)
        self.address: tuple[str, int] | None = None

    # -- life cycle ------------------------------------------------------------------------
    def start(self) -> tuple[str, int]:
        """Bind, listen and start the thread (idempotent).

        Returns
        -------
        tuple of (str, int)
            The bound address.

        Raises
        ------
        ListenError
            The address cannot be bound (one line naming it).
        """
        if self._thread is not None:
            assert self.address is not None
            return self.address
        try:
            listener = socket.create_server((self.host, self.port), backlog=1)
        except OSError as exc:
            raise ListenError(f"{self.name} server: cannot listen on {self.host}:{self.port}: "
                              f"{exc.strerror or exc}") from exc
        listener.setblocking(False)
        self._wake_r, self._wake_w = socket.socketpair()
        for s in (self._wake_r, self._wake_w):
            s.setblocking(False)
        self._listener = listener
        self.address = (self.host, int(listener.getsockname()[1]))
        self._stopping.clear()
        self._thread = threading.Thread(target=self._run, name=f"{self.name}-server:{self.address[1]}",
                                        daemon=True)
        self._thread.start()
        return self.address

    def stop(self) -> None:
        """Close the client and the listener and join the thread (idempotent).

        Raises
        ------
        BaseException
            The error that ended the server thread, if one did.
        """
        self._stopping.set()
        self._wake()
        with self._room:
            self._room.notify_all()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        for s in (self._listener, self._wake_r, self._wake_w):
            if s is not None:
                s.close()
        self._listener = self._wake_r = self._wake_w = None
        self._raise_kept_error()

    def __enter__(self) -> InstrumentServer:
        self.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    @property
    def connected(self) -> bool:
        """True while a client is connected."""
        with self._lock:
            return self._conn_id != 0

    @property
    def outbox_bytes(self) -> int:
        """Bytes queued for the client, not yet sent."""
        with self._lock:
            return self._outbox_bytes

    def service(self) -> None:
        """Handle what arrived since the last call, in order (simulation thread).

        Raises
        ------
        BaseException
            The error that ended the server thread, if one did.
        """
        for kind, conn, data in self._take_input():
            if kind == "open":
                self._serviced_conn = conn
                self._on_open(conn)
            elif kind == "close":
                self._serviced_conn = 0
                self._on_close()
            elif conn == self._serviced_conn:
                self._on_data(conn, data)

    def _on_open(self, conn: int) -> None:
        """A client connected (its per-connection state starts here)."""

    def _on_close(self) -> None:
        """The client left."""

    def _on_data(self, conn: int, data: bytes) -> None:
        """Bytes from client ``conn``; subclasses say what they mean."""
        raise NotImplementedError

    # -- simulation-thread side ----------------------------------------------------------------
    def _raise_kept_error(self) -> None:
        if self._error is not None:
            error, self._error = self._error, None
            raise error

    def _take_input(self) -> list[tuple[str, int, bytes]]:
        """Events since the last call: ``("open"|"data"|"close", connection id, bytes)``."""
        self._raise_kept_error()
        with self._lock:
            if not self._inbox.events:
                return []
            events = list(self._inbox.events)
            self._inbox.events.clear()
            self._inbox.nbytes = 0
        self._wake()  # reading may resume if it had paused on a full inbox
        return events

    def _send(self, conn_id: int, data: bytes) -> bool:
        """Queue ``data`` for client ``conn_id``; False if that client is gone."""
        with self._lock:
            if conn_id != self._conn_id or conn_id == 0:
                return False
            self._outbox.append(memoryview(data))
            self._outbox_bytes += len(data)
        self._wake()
        return True

    def _wait_for_room(self, limit_bytes: int, timeout_s: float) -> bool:
        """Wait until fewer than ``limit_bytes`` are queued; False on timeout or stop."""
        deadline = time.monotonic() + timeout_s
        with self._room:
            while self._outbox_bytes >= limit_bytes and not self._stopping.is_set():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._room.wait(remaining)
            return self._outbox_bytes < limit_bytes

    def _wake(self) -> None:
        w = self._wake_w
        if w is None:
            return
        try:
            w.send(b"\0")
        except (BlockingIOError, OSError):
            pass  # a wake-up is already pending, or the server is closing

    # -- server thread -------------------------------------------------------------------------
    def _run(self) -> None:
        assert self._listener is not None and self._wake_r is not None
        sel = selectors.DefaultSelector()
        client: socket.socket | None = None
        try:
            sel.register(self._listener, selectors.EVENT_READ, "listen")
            sel.register(self._wake_r, selectors.EVENT_READ, "wake")
            while not self._stopping.is_set():
                for key, mask in sel.select():
                    if key.data == "wake":
                        self._drain_wake()
                    elif key.data == "listen":
                        client = self._accept(client)
                    elif client is not None:
                        if mask & selectors.EVENT_READ and not self._receive(client):
                            client = self._drop_client(sel, client)
                            continue
                        if mask & selectors.EVENT_WRITE and not self._transmit(client):
                            client = self._drop_client(sel, client)
                if client is not None:
                    self._watch(sel, client)
        except BaseException as exc:  # kept for the simulation thread, never dropped
            self._error = exc
            self.input_event.set()
        finally:
            if client is not None:
                self._drop_client(sel, client)
            sel.close()

    def _watch(self, sel: selectors.BaseSelector, conn: socket.socket) -> None:
        """Select the client for reading unless the inbox is full, for writing if bytes wait."""
        with self._lock:
            events = selectors.EVENT_WRITE if self._outbox else 0
            if self._inbox.nbytes < self.max_inbox_bytes:
                events |= selectors.EVENT_READ
        registered = conn in sel.get_map()
        if events and registered:
            sel.modify(conn, events, "client")
        elif events:
            sel.register(conn, events, "client")
        elif registered:
            # Nothing to write and no room to read: wait for the wake-up of _take_input.
            sel.unregister(conn)

    def _drain_wake(self) -> None:
        assert self._wake_r is not None
        try:
            while self._wake_r.recv(4096):
                pass
        except BlockingIOError:
            pass

    def _accept(self, client: socket.socket | None) -> socket.socket | None:
        assert self._listener is not None
        try:
            conn, peer = self._listener.accept()
        except BlockingIOError:
            return client
        if client is not None:
            # One client at a time, as an instrument: the newcomer is turned away at once.
            self.refused_connections += 1
            conn.close()
            return client
        conn.setblocking(False)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with self._lock:
            self.connections += 1
            self._conn_id = self.connections
            self._inbox.events.append(("open", self._conn_id, b""))
        self.input_event.set()
        log.info("client", server=self.name, peer=f"{peer[0]}:{peer[1]}")
        return conn

    def _receive(self, conn: socket.socket) -> bool:
        try:
            data = conn.recv(self.recv_bytes)
        except BlockingIOError:
            return True
        except OSError:
            return False
        if not data:
            return False
        with self._lock:
            self._inbox.events.append(("data", self._conn_id, data))
            self._inbox.nbytes += len(data)
        self.input_event.set()
        return True

    def _transmit(self, conn: socket.socket) -> bool:
        with self._lock:
            if not self._outbox:
                return True
            view = self._outbox[0]
        try:
            sent = conn.send(view)
        except BlockingIOError:
            return True
        except OSError:
            return False
        with self._room:
            if sent == len(view):
                self._outbox.popleft()
            else:
                self._outbox[0] = view[sent:]
            self._outbox_bytes -= sent
            self._room.notify_all()
        return True

    def _drop_client(self, sel: selectors.BaseSelector, conn: socket.socket) -> None:
        if conn in sel.get_map():
            sel.unregister(conn)
        conn.close()
        with self._room:
            self._inbox.events.append(("close", self._conn_id, b""))
            self._conn_id = 0
            self._outbox.clear()
            self._outbox_bytes = 0
            self._room.notify_all()
        self.input_event.set()
        return None


# -- the rig link -------------------------------------------------------------------------------

class RigServer(InstrumentServer):
    """The exciter's SCPI link on TCP.

    Parameters
    ----------
    exciter : Exciter
        Carries out the commands (in the simulation thread, from :meth:`service`).
    host, port, input_event
        See :class:`InstrumentServer`.
    """

    def __init__(self, exciter: Exciter, host: str = DEFAULT_HOST, port: int = 0, *,
                 input_event: threading.Event | None = None) -> None:
        super().__init__(host, port, name="rig", input_event=input_event)
        self.exciter = exciter
        self.commands = 0
        self._parser: RigCommandParser | None = None

    def _on_open(self, conn: int) -> None:
        # Framing state is per connection; the error queue is the instrument's.
        self._parser = RigCommandParser(self.exciter.errors)

    def _on_close(self) -> None:
        self._parser = None

    def _on_data(self, conn: int, data: bytes) -> None:
        """Parse the bytes and have the exciter carry the commands out; queue the replies."""
        assert self._parser is not None
        for command in self._parser.feed(data):
            self.commands += 1
            reply = self.exciter.execute(command)
            if reply is not None:
                self._send(conn, format_reply(reply))


# -- the DAQ link -------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class FaultInjection:
    """Blocks to damage on the wire, by sequence number (for tests and demonstrations).

    Attributes
    ----------
    drop : frozenset of int
        Never sent (the bench sees a gap).
    corrupt : frozenset of int
        Sent with one payload byte flipped (a CRC error, then a gap).
    duplicate : frozenset of int
        Sent twice (a duplicate).
    """

    drop: frozenset[int] = frozenset()
    corrupt: frozenset[int] = frozenset()
    duplicate: frozenset[int] = frozenset()

    def frames(self, block: SampleBlock) -> list[bytes]:
        """What goes on the wire for ``block``."""
        if block.seq in self.drop:
            return []
        frame = encode_frame(block)
        if block.seq in self.corrupt:
            damaged = bytearray(frame)
            damaged[len(damaged) // 2] ^= 0xFF  # inside the sample data: the payload CRC fails
            return [bytes(damaged)]
        return [frame, frame] if block.seq in self.duplicate else [frame]


class DaqServer(InstrumentServer):
    """The DAQ's control messages and block stream on TCP (``protocols.daq_wire`` framing).

    Control messages from the client: ``configure`` (``channels``, ``rate_hz``, optional
    ``block_samples``), ``start``, ``stop``, ``status``; each is answered by ``ack`` (with
    ``of``), ``status`` (the fields of :meth:`Acquisition.status` plus ``link`` counters)
    or ``error`` (``code``, ``message``). Anything else, damaged frames included, is
    counted; a valid frame that is not a request gets an ``error``. A disconnected client
    stops the acquisition.

    Parameters
    ----------
    acquisition : Acquisition
    source_channels : callable
        The mounted specimen's channels (used by ``start`` when none were configured).
    host, port, input_event
        See :class:`InstrumentServer`.
    faults : FaultInjection, optional
        Blocks to damage on the wire.
    overflow : {'block', 'drop'}
        With more than ``max_outbox_bytes`` queued: wait for room (lockstep: the plant is
        time master and may wait, up to ``stall_timeout_s``), or drop the block (real time).
    max_outbox_bytes : int
        See ``overflow``.
    stall_timeout_s : float
        Longest wait for room under ``block`` before the block is dropped.
    """

    def __init__(self, acquisition: Acquisition, source_channels: Callable[[], tuple[str, ...]],
                 host: str = DEFAULT_HOST, port: int = 0, *, input_event: threading.Event | None = None,
                 faults: FaultInjection | None = None, overflow: str = "block",
                 max_outbox_bytes: int = MAX_OUTBOX_BYTES, stall_timeout_s: float = DAQ_STALL_TIMEOUT_S) -> None:
        if overflow not in ("block", "drop"):
            raise ValueError(f"overflow={overflow!r}; allowed: 'block', 'drop'")
        super().__init__(host, port, name="daq", input_event=input_event)
        self.acquisition = acquisition
        self.source_channels = source_channels
        self.faults = faults or FaultInjection()
        self.overflow = overflow
        self.max_outbox_bytes = max_outbox_bytes
        self.stall_timeout_s = stall_timeout_s
        self.blocks_sent = 0
        self.blocks_dropped = 0
        self._decoder: FrameDecoder | None = None

    def _on_open(self, conn: int) -> None:
        self._decoder = FrameDecoder()  # bounded msgpack limits (DAQ_LIMITS) on all it reads

    def _on_close(self) -> None:
        self._decoder = None
        self.acquisition.stop()
        self.acquisition.take_blocks()  # nobody to send them to

    def _on_data(self, conn: int, data: bytes) -> None:
        """Answer every control message the bytes complete."""
        assert self._decoder is not None
        for frame in self._decoder.feed(data):
            self._send(conn, encode_frame(self._answer(frame)))

    def _answer(self, frame: Any) -> ControlMessage:
        acq = self.acquisition
        if not isinstance(frame, ControlMessage):
            return _error(ERR_BAD_REQUEST, "the DAQ takes control messages, not sample blocks")
        f = frame.fields
        try:
            if frame.kind == "configure":
                acq.configure(f["channels"], f["rate_hz"], f.get("block_samples"))
            elif frame.kind == "start":
                acq.start(self.source_channels())
            elif frame.kind == "stop":
                acq.stop()
                self.flush()  # the last, shorter block goes out before the ack
                # How many blocks there were: the bench can tell a lost last block too.
                return ControlMessage("ack", {"of": "stop", "next_seq": acq.next_seq})
            elif frame.kind == "status":
                report = self._decoder.report.summary() if self._decoder is not None else "clean"
                return ControlMessage("status", {**acq.status(), "blocks_sent": self.blocks_sent,
                                                 "blocks_dropped": self.blocks_dropped, "link": report})
            else:
                return _error(ERR_BAD_REQUEST, f"{frame.kind!r} is not a request; allowed: configure, start, "
                              "stop, status")
        except DaqRequestError as exc:
            return _error(exc.code, exc.message)
        return ControlMessage("ack", {"of": frame.kind})

    def flush(self) -> None:
        """Send the finished blocks (simulation thread), applying the overflow policy."""
        blocks = self.acquisition.take_blocks()
        if not blocks:
            return
        conn = self._serviced_conn
        for block in blocks:
            if self.outbox_bytes >= self.max_outbox_bytes and not (
                    self.overflow == "block" and self._wait_for_room(self.max_outbox_bytes, self.stall_timeout_s)):
                self.blocks_dropped += 1
                continue
            for frame in self.faults.frames(block):
                if self._send(conn, frame):
                    self.blocks_sent += 1


def _error(code: int, message: str) -> ControlMessage:
    return ControlMessage("error", {"code": int(code), "message": message})


# -- the station: exciter + servers, serviced by the plant loop ------------------------------------

class RigStation:
    """The exciter with its rig and DAQ servers, serviced from the simulation loop.

    Parameters
    ----------
    exciter : Exciter
    acquisition : Acquisition, optional
        Default: at the plant rate, default block size.
    host : str
        Address both servers bind.
    rig_port, daq_port : int or None
        Ports (0: a free one; None: no such server).
    daq_faults : FaultInjection, optional
    daq_overflow : {'block', 'drop'}
        See :class:`DaqServer` (``block`` in lockstep, ``drop`` in real time).
    """

    def __init__(self, exciter: Exciter, *, acquisition: Acquisition | None = None, host: str = DEFAULT_HOST,
                 rig_port: int | None = 0, daq_port: int | None = 0, daq_faults: FaultInjection | None = None,
                 daq_overflow: str = "block") -> None:
        self.exciter = exciter
        self.acquisition = acquisition or Acquisition(1.0 / exciter.sim.dt_s)
        self.input_event = threading.Event()
        self.rig = None if rig_port is None else RigServer(exciter, host, rig_port, input_event=self.input_event)
        self.daq = None if daq_port is None else DaqServer(
            self.acquisition, lambda: exciter.daq_channels, host, daq_port,
            input_event=self.input_event, faults=daq_faults, overflow=daq_overflow)

    @property
    def servers(self) -> list[InstrumentServer]:
        """The servers this station runs."""
        return [s for s in (self.rig, self.daq) if s is not None]

    def start(self) -> RigStation:
        """Start the servers (idempotent); a failure stops those already started.

        Raises
        ------
        ListenError
            An address cannot be bound.
        """
        try:
            for server in self.servers:
                server.start()
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        """Stop the servers (idempotent); the first kept server error is raised after all stop."""
        errors = []
        for server in self.servers:
            try:
                server.stop()
            except BaseException as exc:  # every server still stops
                errors.append(exc)
        if errors:
            raise errors[0]

    def __enter__(self) -> RigStation:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    def ports_line(self) -> str:
        """``rig=HOST:PORT daq=HOST:PORT`` (the servers started), for a launcher to read."""
        parts = [f"{name}={s.address[0]}:{s.address[1]}" for name, s in (("rig", self.rig), ("daq", self.daq))
                 if s is not None and s.address is not None]
        return " ".join(parts)

    @property
    def running(self) -> bool:
        """True while the exciter plays a drive."""
        return self.exciter.running

    @property
    def starts(self) -> int:
        """Drives STARTed so far (a change: a new test began in the last :meth:`period`)."""
        return self.exciter.runs

    def period(self, n_steps: int) -> int:
        """One period of the rig: apply commands, play up to ``n_steps`` steps, stream.

        A period that STARTs a drive plays none of it (:attr:`starts` counts the STARTs).

        Returns
        -------
        int
            Plant steps run (0 while the rig is not running).

        Raises
        ------
        BaseException
            An error that ended a server thread.
        """
        self.input_event.clear()
        was_running = self.exciter.running
        runs = self.exciter.runs
        if self.rig is not None:
            self.rig.service()
        if self.daq is not None:
            self.daq.service()
        # A drive STARTed now begins with the next period: its first sample goes out before
        # its first step, as every later one (the lockstep loop restarts PlantStep there).
        rows = self.exciter.advance(n_steps if self.exciter.runs == runs else 0)
        self.acquisition.take_rows(rows, self.exciter.daq_columns)
        if was_running and not self.exciter.running:
            self.acquisition.end_of_run()  # drive ended or stopped: nothing held back
        if self.daq is not None:
            self.daq.flush()
        return len(rows)

    def wait_for_input(self, timeout_s: float) -> bool:
        """Wait (idle loop) until a client sends something or ``timeout_s`` passes."""
        return self.input_event.wait(timeout_s)
