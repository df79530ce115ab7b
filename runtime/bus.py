"""Bus factory: python-can conventions, one clear line when a bus is not there.

Which bus (precedence: flags > environment > file > defaults):

1. command-line flags from :func:`add_bus_arguments` (python-can's own group: ``-i/--interface``,
   ``-c/--channel``, ``-b/--bitrate``, ``--bus-kwargs`` ...) or keyword overrides;
2. environment ``CAN_INTERFACE``, ``CAN_CHANNEL``, ``CAN_BITRATE``, ``CAN_CONFIG`` (JSON);
3. the python-can config file (``~/.canrc``, ``~/.can``, ``/etc/can.conf``, section
   ``[default]``);
4. ``socketcan`` on ``vcan0`` (the channel default applies only to socketcan).

Each key is resolved on its own (as :func:`can.util.load_config` does), so
``-c vcan1`` with ``CAN_INTERFACE=socketcan`` in the environment opens socketcan vcan1.

Without SocketCAN (these build machines) use the loopback bridge: :class:`RemoteBridge`
starts a python-can-remote protocol server on 127.0.0.1 in a child process (the one-thread
relay of :mod:`runtime.relay`, or python-can-remote's own server with a ``virtual`` bus);
every process connects with ``-i remote -c ws://127.0.0.1:PORT/``.

``receive_own_messages`` (both buses, python-can semantics): a bus never receives the
frames it sent itself unless opened with ``receive_own_messages=True``; every *other* bus
on the same vcan0 or the same bridge receives them. Over the bridge the flag travels in the
client's bus request and is applied to that client's virtual bus inside the server.
"""

from __future__ import annotations

import argparse
import os
import selectors
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import can
import can.cli
import can.typechecking
import can.util

from protocols.errors import BusUnavailableError, ConfigError

DEFAULT_INTERFACE = "socketcan"
DEFAULT_CHANNEL = "vcan0"
#: Keys of the namespace that python-can's argument group fills.
_NAMESPACE_KEYS = ("interface", "channel", "bitrate", "fd", "data_bitrate", "timing", "bus_kwargs")
_HINT = "run scripts/setup-vcan.sh (or scripts/uml-vcan.sh CMD) or use -i remote -c ws://127.0.0.1:PORT/"
_IFF_UP = 0x1


def add_bus_arguments(parser: argparse.ArgumentParser, *, prefix: str | None = None) -> None:
    """Add python-can's bus argument group (``-i``, ``-c``, ``-b`` ...) to ``parser``.

    Parameters
    ----------
    parser : argparse.ArgumentParser
        The tool's parser.
    prefix : str, optional
        For a tool with several buses: ``--PREFIX-interface`` etc.
    """
    title = f"CAN bus{f' ({prefix})' if prefix else ''}: flags > env CAN_INTERFACE/CAN_CHANNEL > ~/.canrc > " \
            f"{DEFAULT_INTERFACE} {DEFAULT_CHANNEL}"
    can.cli.add_bus_arguments(parser, filter_arg=False, prefix=prefix, group_title=title)


def _from_namespace(args: argparse.Namespace | None, prefix: str | None) -> dict[str, Any]:
    given: dict[str, Any] = {}
    if args is None:
        return given
    for key in _NAMESPACE_KEYS:
        attr = f"{prefix}_{key}" if prefix else key
        if hasattr(args, attr) and getattr(args, attr) is not None:
            if key == "bus_kwargs":
                given.update(getattr(args, attr))
            else:
                given[key] = getattr(args, attr)
    return given


def resolve_bus_config(args: argparse.Namespace | None = None, *, prefix: str | None = None,
                       config_path: str | Path | None = None, context: str | None = None,
                       **overrides: Any) -> dict[str, Any]:
    """The bus configuration after applying the precedence flags > env > file > defaults.

    Parameters
    ----------
    args : argparse.Namespace, optional
        Parsed arguments of a parser set up with :func:`add_bus_arguments`.
    prefix : str, optional
        The prefix given to :func:`add_bus_arguments`.
    config_path : str or Path, optional
        A python-can config file instead of the default locations.
    context : str, optional
        python-can context: env ``CAN_INTERFACE_<context>`` and file section ``[<context>]``
        are tried before the plain ones.
    **overrides
        Keyword values ranking with the flags (None values are ignored).

    Returns
    -------
    dict
        Keyword arguments for :func:`can.Bus` (``interface``, ``channel``, ...).

    Raises
    ------
    BusUnavailableError
        Unknown interface name.
    """
    given = _from_namespace(args, prefix)
    given.update({k: v for k, v in overrides.items() if v is not None})
    sources: list[Mapping[str, Any]] = [given]
    if context:
        sources.append(can.util.load_environment_config(context))
    sources.append(can.util.load_environment_config())
    if context:
        sources.append(can.util.load_file_config(config_path, context))
    sources.append(can.util.load_file_config(config_path))
    merged: dict[str, Any] = {}
    for source in sources:
        for key, value in source.items():
            key = "interface" if key == "bustype" else key
            if key not in merged and value not in (None, ""):
                merged[key] = can.util.cast_from_string(value) if isinstance(value, str) else value
    merged.setdefault("interface", DEFAULT_INTERFACE)
    if merged["interface"] == DEFAULT_INTERFACE:
        merged.setdefault("channel", DEFAULT_CHANNEL)
    if merged["interface"] not in can.VALID_INTERFACES:
        raise BusUnavailableError(f"unknown CAN interface {merged['interface']!r}; allowed: "
                                  f"{', '.join(sorted(can.VALID_INTERFACES))}")
    if isinstance(merged.get("channel"), (int, float)) and merged["interface"] in ("socketcan", "remote"):
        merged["channel"] = str(merged["channel"])
    return merged


def socketcan_problem(channel: str = DEFAULT_CHANNEL) -> str | None:
    """Why SocketCAN ``channel`` cannot be used here, or None when it can.

    Parameters
    ----------
    channel : str
        Network interface name, e.g. ``vcan0``.

    Returns
    -------
    str or None
        A short reason (no SocketCAN in the kernel, no such device, interface down).
    """
    if not hasattr(socket, "AF_CAN"):
        return "this platform has no SocketCAN (AF_CAN)"
    try:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return f"the kernel has no SocketCAN ({exc.strerror or exc})"
    try:
        sock.bind((channel,))
    except OSError as exc:
        return f"{exc.strerror or exc}"
    finally:
        sock.close()
    try:
        flags = int(Path(f"/sys/class/net/{channel}/flags").read_text(), 16)
    except (OSError, ValueError):
        return None  # bound fine; no sysfs to tell more
    return None if flags & _IFF_UP else f"{channel} is down (ip link set up {channel})"


def socketcan_available(channel: str = DEFAULT_CHANNEL) -> bool:
    """Whether a SocketCAN raw socket can be bound to ``channel`` and it is up."""
    return socketcan_problem(channel) is None


def open_bus(args: argparse.Namespace | None = None, *, prefix: str | None = None,
             config_path: str | Path | None = None, context: str | None = None,
             **overrides: Any) -> can.BusABC:
    """Open the CAN bus selected by flags, environment, config file or defaults.

    Parameters are those of :func:`resolve_bus_config`; ``overrides`` may also carry
    bus options such as ``receive_own_messages=True`` or ``can_filters``.

    Returns
    -------
    can.BusABC
        The open bus; the caller shuts it down (it is a context manager).

    Raises
    ------
    BusUnavailableError
        One line: which bus, why, and what to do instead.
    """
    config = resolve_bus_config(args, prefix=prefix, config_path=config_path, context=context, **overrides)
    interface, channel = config["interface"], config.get("channel")
    where = f"{interface} {channel}" if channel is not None else interface
    if interface == "socketcan":
        problem = socketcan_problem(str(channel))
        if problem is not None:
            raise BusUnavailableError(f"{where} not available: {problem}; {_HINT}")
    if interface == "remote" and not channel:
        raise BusUnavailableError("remote bus needs a channel; allowed: -c ws://127.0.0.1:PORT/ "
                                  "(the URL a RemoteBridge prints)")
    try:
        return can.Bus(**config)
    except Exception as exc:  # python-can backends raise CanError, OSError, ValueError, ...
        text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise BusUnavailableError(f"{where} not available: {text}; {_HINT}") from exc


class ListenOnlyBus:
    """A bus that receives and cannot send: what a tool that only watches the bus opens.

    It wraps an open bus and offers only the receiving side of :class:`can.BusABC`
    (``recv``, ``set_filters``, ``channel_info``, ``shutdown``, context manager);
    :meth:`send` raises. Where the interface has a listen-only controller mode (python-can's
    ``BusState.PASSIVE``: PCAN, Kvaser, ...) it is switched on too, so the controller does
    not even acknowledge frames; SocketCAN and the loopback bridge have none, and this
    wrapper is what keeps the tool off the bus.

    Parameters
    ----------
    bus : can.BusABC
        The open bus; shut down with the wrapper.
    """

    def __init__(self, bus: can.BusABC) -> None:
        self._bus = bus
        try:
            bus.state = can.BusState.PASSIVE
            self.hardware_listen_only = True
        except (NotImplementedError, can.CanError, OSError, ValueError):
            self.hardware_listen_only = False

    @property
    def channel_info(self) -> str:
        """The wrapped bus's description."""
        return str(self._bus.channel_info)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """One received frame, or None after ``timeout`` seconds (python-can semantics)."""
        return self._bus.recv(timeout)

    def set_filters(self, filters: can.typechecking.CanFilters | None = None) -> None:
        """Receive filters, as :meth:`can.BusABC.set_filters`."""
        self._bus.set_filters(filters)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Never sends.

        Raises
        ------
        BusUnavailableError
            Always: the bus was opened listen-only.
        """
        raise BusUnavailableError(f"{self.channel_info} is open listen-only; this tool never sends a frame")

    def shutdown(self) -> None:
        """Shut the wrapped bus down (idempotent; a connection already gone is not an error:
        there is nothing left to close)."""
        try:
            self._bus.shutdown()
        except OSError:
            pass

    def __enter__(self) -> ListenOnlyBus:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.shutdown()


def open_listen_only_bus(args: argparse.Namespace | None = None, **kwargs: Any) -> ListenOnlyBus:
    """:func:`open_bus` wrapped in a :class:`ListenOnlyBus` (same parameters).

    Raises
    ------
    BusUnavailableError
        As :func:`open_bus`.
    """
    return ListenOnlyBus(open_bus(args, **kwargs))


# --- loopback bridge -------------------------------------------------------------------

#: The child process: a python-can-remote server on a ``virtual`` bus that stops when its
#: stdin closes (so it also stops when the parent dies).
_BRIDGE_CHILD = """
import os, sys, threading
from can_remote.server import RemoteServer, RemoteServerProtocol

# python-can-remote 0.2 leaks a client killed mid-stream: its relay thread dies on the send
# error before it shuts its virtual bus down, so that bus stays on the channel and queues
# every later frame for nobody (the bridge grew ~10 MB per killed client and lagged more
# with each). Shut the bus down whenever a client's session ends (idempotent).
_run = RemoteServerProtocol.run


def _run_then_close(self):
    try:
        _run(self)
    finally:
        self.bus.shutdown()


RemoteServerProtocol.run = _run_then_close
if int(sys.argv[4]) > 0:
    # Before any thread exists, so every relay thread inherits it (where permitted).
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(sys.argv[4])))
    except (OSError, AttributeError):
        pass
# Two threads per client relay every frame; with the default 5 ms GIL switch interval a
# woken relay thread can wait that long behind another, and at 1 kHz a client's queue
# then grows without bound. A short interval keeps each hop to well under a period.
sys.setswitchinterval(1e-4)
host, port, channel = sys.argv[1], int(sys.argv[2]), sys.argv[3]
server = RemoteServer(host, port, interface="virtual", channel=channel)
print(server.server_port, flush=True)
thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
thread.start()
sys.stdin.read()
server.shutdown()
server.server_close()
"""


#: Servers of the loopback bridge: the project's one-thread relay of python-can-remote's
#: protocol (runtime/relay.py, default: a fraction of the CPU per frame) or
#: python-can-remote's own server with a ``virtual`` bus.
BRIDGE_SERVERS = ("relay", "can-remote")
# The relay keeps asammdf out of its process, as the daemons do (runtime/lean_start.py).
_RELAY_CHILD = f"""
import sys
sys.path.insert(0, {str(Path(__file__).resolve().parents[1])!r})
from runtime.lean_start import keep_asammdf_out
keep_asammdf_out()
from runtime.relay import main
sys.exit(main())
"""


class RemoteBridge:
    """The loopback bridge: a python-can-remote protocol server on 127.0.0.1 in a child process.

    Every client connects with ``can.Bus(interface="remote", channel=bridge.url)`` (or
    ``-i remote -c URL``) and sees every other client's frames (see the module docstring
    for ``receive_own_messages``). Shut clients down before the bridge. The server is
    :mod:`runtime.relay` (one thread, frames written straight to the recipients) or,
    with ``server="can-remote"``, python-can-remote's own (two threads per client and a
    ``virtual`` bus); clients cannot tell them apart.

    Parameters
    ----------
    host : str
        Address to bind; 127.0.0.1 unless the user names another.
    port : int
        TCP port; 0 picks a free one.
    channel : str
        Name of the virtual bus inside the server.
    start_timeout_s : float
        Bound on the wait for the server to accept connections.
    stop_timeout_s : float
        Bound on the wait for a clean exit before the child is killed.
    fifo_priority : int
        SCHED_FIFO priority of the server and all its relay threads, where permitted
        (0: the normal scheduler).
    server : str
        One of :data:`BRIDGE_SERVERS` (default ``"relay"``; env ``SBDS_BRIDGE_SERVER``).
    """

    def __init__(self, *, host: str = "127.0.0.1", port: int = 0, channel: str = "sbds",
                 start_timeout_s: float = 20.0, stop_timeout_s: float = 5.0, fifo_priority: int = 0,
                 server: str | None = None) -> None:
        if not 0 <= port <= 65535:
            raise ConfigError(f"port {port} out of range; allowed: 0..65535 (0 = any free port)")
        server = server or os.environ.get("SBDS_BRIDGE_SERVER") or BRIDGE_SERVERS[0]
        if server not in BRIDGE_SERVERS:
            raise ConfigError(f"bridge server {server!r}; allowed: {', '.join(BRIDGE_SERVERS)}")
        self.server = server
        self.host = host
        self.port = port
        self.channel = channel
        self.start_timeout_s = start_timeout_s
        self.stop_timeout_s = stop_timeout_s
        if not 0 <= fifo_priority <= 99:
            raise ConfigError(f"fifo_priority {fifo_priority}; allowed: 0 (none) or 1..99")
        self.fifo_priority = fifo_priority
        self._proc: subprocess.Popen[bytes] | None = None
        self._stderr: IO[bytes] | None = None
        self._url: str | None = None

    @property
    def url(self) -> str:
        """``ws://HOST:PORT/`` of the running server.

        Raises
        ------
        BusUnavailableError
            The bridge is not running.
        """
        if self._url is None:
            raise BusUnavailableError("remote bridge is not running; call start() or use it as a context manager")
        return self._url

    @property
    def pid(self) -> int | None:
        """Process ID of the server child (None when not running)."""
        return self._proc.pid if self._proc is not None else None

    def bus_config(self) -> dict[str, str]:
        """``{"interface": "remote", "channel": url}`` for :func:`open_bus` or :func:`can.Bus`."""
        return {"interface": "remote", "channel": self.url}

    def cli_args(self) -> list[str]:
        """Bus flags for a child process: ``["-i", "remote", "-c", url]``."""
        return ["-i", "remote", "-c", self.url]

    def open(self, **kwargs: Any) -> can.BusABC:
        """Open one client bus on this bridge (keyword options as for :func:`open_bus`)."""
        return open_bus(**self.bus_config(), **kwargs)

    def start(self) -> str:
        """Start the server and wait (bounded) until it accepts connections.

        Returns
        -------
        str
            The URL clients connect to.

        Raises
        ------
        BusUnavailableError
            The server did not come up within ``start_timeout_s`` (with its first error line).
        """
        if self._proc is not None:
            return self.url
        self._stderr = tempfile.TemporaryFile()
        child = _RELAY_CHILD if self.server == "relay" else _BRIDGE_CHILD
        self._proc = subprocess.Popen(
            [sys.executable, "-c", child, self.host, str(self.port), self.channel, str(self.fifo_priority)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._stderr)
        try:
            port = self._read_port(time.monotonic() + self.start_timeout_s)
            self._wait_accepting(port, time.monotonic() + self.start_timeout_s)
        except BaseException:
            self.stop()
            raise
        self._url = f"ws://{self.host}:{port}/"
        return self._url

    def _read_port(self, deadline: float) -> int:
        assert self._proc is not None and self._proc.stdout is not None
        line = b""
        with selectors.DefaultSelector() as sel:
            sel.register(self._proc.stdout, selectors.EVENT_READ)
            while not line.endswith(b"\n"):
                remaining = deadline - time.monotonic()
                if remaining <= 0 or not sel.select(remaining):
                    raise BusUnavailableError(f"remote bridge did not start within {self.start_timeout_s} s")
                chunk = os.read(self._proc.stdout.fileno(), 64)
                if not chunk:
                    raise BusUnavailableError(f"remote bridge on {self.host}:{self.port} failed to start: "
                                              f"{self._child_error()}")
                line += chunk
        return int(line)

    def _wait_accepting(self, port: int, deadline: float) -> None:
        while True:
            try:
                with socket.create_connection((self.host, port), timeout=0.5):
                    return
            except OSError as exc:
                if time.monotonic() > deadline:
                    raise BusUnavailableError(f"remote bridge {self.host}:{port} not accepting: {exc}") from exc
                time.sleep(0.01)  # bounded poll of a local socket, not a test sleep

    def _child_error(self) -> str:
        if self._stderr is None:
            return "no output"
        self._stderr.seek(0)
        lines = [ln for ln in self._stderr.read().decode(errors="replace").splitlines() if ln.strip()]
        return lines[-1] if lines else "no output"

    def stop(self) -> None:
        """Stop the server (close its stdin, then terminate/kill if it hangs). Idempotent."""
        proc, self._proc, self._url = self._proc, None, None
        if proc is not None:
            try:
                if proc.stdin is not None:
                    proc.stdin.close()
                proc.wait(self.stop_timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(self.stop_timeout_s)
            finally:
                if proc.stdout is not None:
                    proc.stdout.close()
        if self._stderr is not None:
            self._stderr.close()
            self._stderr = None

    def __enter__(self) -> RemoteBridge:
        self.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()
