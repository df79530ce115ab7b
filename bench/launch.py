"""Bring up the HIL: bus, firmware and controller processes; wait until the streams are
VALID; run; tear everything down with nothing left behind, also when a child dies.

``python -m bench.launch`` runs a live HIL until Ctrl-C (print the bus URL, watch it with
``cantools monitor`` or ``python -m can.viewer``); tests and the bench use :class:`Hil`.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

from protocols.can_codec import Codec
from protocols.e2e import E2EState
from protocols.errors import ConfigError, SbdsError
from runtime.bus import DEFAULT_CHANNEL, RemoteBridge, open_bus, socketcan_available
from runtime.cli import ArgumentParser, add_debug_argument, run_main, stop_on_signals
from runtime.idle_poll import IdlePoll
from runtime.logfmt import parse_line
from runtime.realtime import BRIDGE_FIFO_PRIORITY

#: Streams that must be VALID before a run counts as up.
STREAMS = ("SensorFrame", "ControllerCommand", "ActuatorStatus")
#: How long the streams may take to become VALID once every child has logged its ``start``
#: line [s].
STARTUP_TIMEOUT_S = 30.0
#: How long a live child may take to log its ``start`` line [s]: a hang guard, not a timing
#: bound. Imports and the plant kernel's first compile take ~1-8 s on a 2-core host but
#: ~25 s (imports) plus ~35 s (a cold kernel compile) on UML's one vCPU, where the
#: single 30 s bound from spawn let a CI run time out with both daemons alive and working.
CHILD_START_TIMEOUT_S = 300.0
#: How long a child gets to exit after SIGTERM before SIGKILL [s].
TERM_TIMEOUT_S = 5.0
#: How often the start-up and exit waits look at the children's logs and exit codes [s]
#: (assumed: far below a start-up's seconds).
POLL_S = 0.05


class HilError(SbdsError, RuntimeError):
    """The HIL did not come up, or a process died."""


@dataclasses.dataclass
class BusChoice:
    """Which bus the HIL runs on.

    ``auto`` (default): socketcan vcan0 where it exists (the production default), else a
    loopback bridge; ``remote`` without a channel: a loopback bridge; anything else: that
    python-can interface and channel.
    """

    interface: str = "auto"
    channel: str | None = None

    def resolved(self) -> BusChoice:
        if self.interface != "auto":
            return self
        if socketcan_available(DEFAULT_CHANNEL):
            return BusChoice("socketcan", self.channel or DEFAULT_CHANNEL)
        return BusChoice("remote", None)

    def needs_bridge(self) -> bool:
        return self.interface == "remote" and not self.channel


@dataclasses.dataclass
class Child:
    """One child process with its log file."""

    name: str
    proc: subprocess.Popen[bytes]
    log_path: Path
    _fh: IO[bytes]

    def alive(self) -> bool:
        return self.proc.poll() is None

    def log_lines(self) -> list[str]:
        self._fh.flush()
        return self.log_path.read_text(errors="replace").splitlines()

    def events(self, event: str | None = None) -> list[dict[str, str]]:
        """Structured log lines (logfmt) of this child, optionally of one event."""
        out = [parse_line(line) for line in self.log_lines()]
        return [e for e in out if e and (event is None or e.get("event") == event)]

    def tail(self, n: int = 5) -> str:
        return " | ".join(self.log_lines()[-n:])


class Hil:
    """Bus + ``sbds-firmware`` + ``sbds-controller`` as child processes (a context manager).

    Parameters
    ----------
    workdir : path
        Where the children's logs (and anything they write) go.
    bus : BusChoice
    firmware_args, controller_args : sequence of str
        Extra arguments of each daemon (bus flags are added here).
    controller : bool
        False: firmware only (fault tests drive the bus themselves).
    startup_timeout_s : float
        Bound on the streams becoming VALID once both daemons have logged their start line
        (the wait for that line is :data:`CHILD_START_TIMEOUT_S`, a hang guard).
    wait_valid : bool
        Wait in :meth:`start` until every stream in :data:`STREAMS` is VALID.
    realtime_setup : bool
        Give real-time children ``--realtime-setup`` and the bridge SCHED_FIFO where
        permitted (controller 50 > bridge 45 > firmware 40): what keeps the control loop on
        its deadlines on a machine with few cores. Off by default: the real-time daemons
        then take nearly all CPU from ordinary processes (a monitor, the bench, pytest).
    idle_poll : bool
        Keep every CPU polling while the HIL runs (:mod:`runtime.idle_poll`): on a VM a
        halted vCPU wakes slowly, and each tick starts from one. Off by default: it holds
        every CPU at 100 %.
    monitor_messages : sequence of str, optional
        DBC messages :attr:`monitor` receives (the filter runs in the bridge or the
        kernel; see :meth:`filter_monitor`); None: every frame.
    live_monitor : bool
        Also start ``sbds-monitor`` (:mod:`bench.monitor`) on the bus, serving its page on
        127.0.0.1 (:attr:`live_monitor_url`).
    live_monitor_port : int
        Its port; 0 (default) picks a free one.
    """

    def __init__(self, workdir: str | Path, *, bus: BusChoice | None = None,
                 firmware_args: Sequence[str] = (), controller_args: Sequence[str] = (),
                 controller: bool = True, startup_timeout_s: float = STARTUP_TIMEOUT_S,
                 wait_valid: bool = True, realtime_setup: bool = False, idle_poll: bool = False,
                 monitor_messages: Sequence[str] | None = None, live_monitor: bool = False,
                 live_monitor_port: int = 0) -> None:
        self.workdir = Path(workdir)
        self.realtime_setup = realtime_setup
        self.idle_poll: IdlePoll | None = IdlePoll() if idle_poll else None
        self.bus = (bus or BusChoice()).resolved()
        self.firmware_args = list(firmware_args)
        self.controller_args = list(controller_args)
        self.with_controller = controller
        self.startup_timeout_s = startup_timeout_s
        self.wait_for_valid = wait_valid
        self.bridge: RemoteBridge | None = None
        self.children: dict[str, Child] = {}
        self.retired: list[Child] = []
        self.monitor: Any = None
        self.monitor_streams: tuple[str, ...] = STREAMS
        self.monitor_messages = None if monitor_messages is None else tuple(monitor_messages)
        self.bus_args: list[str] = []
        self.live_monitor = live_monitor
        self.live_monitor_port = live_monitor_port
        self.live_monitor_url: str | None = None

    # -- lifecycle ----------------------------------------------------------------------
    def __enter__(self) -> Hil:
        try:
            self.start()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        """Start the bus, the firmware, the controller; wait until the streams are VALID.

        Raises
        ------
        HilError
            A child exits during start-up or the streams do not become VALID in time.
        """
        self.workdir.mkdir(parents=True, exist_ok=True)
        if self.idle_poll is not None:
            self.idle_poll.start()
        if self.bus.needs_bridge():
            self.bridge = RemoteBridge(fifo_priority=BRIDGE_FIFO_PRIORITY if self.realtime_setup else 0)
            self.bridge.start()
            self.bus_args = self.bridge.cli_args()
        else:
            self.bus_args = ["-i", self.bus.interface] + (["-c", self.bus.channel] if self.bus.channel else [])
        self._open_monitor(self.monitor_messages)
        if self.live_monitor:
            self.start_live_monitor(self.live_monitor_port)
        self._spawn("firmware", "firmware_sim.process", self.firmware_args)
        if self.with_controller:
            self._spawn("controller", "controller.daemon", self.controller_args)
        if self.wait_for_valid and self.with_controller:
            self.wait_valid()

    def _spawn(self, name: str, module: str, args: Sequence[str], *, daemon: bool = True) -> Child:
        log_path = self.workdir / f"{name}.log"
        fh = log_path.open("wb")
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        # A Dask worker's nanny sets MALLOC_TRIM_THRESHOLD_=65536 for its own memory; the
        # daemons would inherit it and hand memory back to the kernel on nearly every free
        # (a serial paper subset: +2.3 s of system time, +4 % wall; in a loop a page fault
        # after each regrowth). Glibc's default suits a daemon that keeps its working set.
        env.pop("MALLOC_TRIM_THRESHOLD_", None)
        root = str(Path(__file__).resolve().parent.parent)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        args = list(args)
        # Real-time set-up is the daemons' (the monitor must not compete with the loop).
        if daemon and self.realtime_setup and _realtime(args) and "--realtime-setup" not in args:
            args.append("--realtime-setup")
        # A pipe on stdin that nobody writes: if this process dies, the child sees its end of
        # file and stops (--exit-with-parent) instead of running on as an orphan.
        proc = subprocess.Popen([sys.executable, "-m", module, *self.bus_args, *args, "--exit-with-parent"],
                                stdin=subprocess.PIPE, stdout=fh, stderr=subprocess.STDOUT, env=env, cwd=self.workdir)
        child = Child(name, proc, log_path, fh)
        self.children[name] = child
        return child

    def restart_controller(self, controller_args: Sequence[str], *, wait_valid: bool | None = None) -> None:
        """Replace the controller (new law or config; or a dead one): the old one's log is
        kept as ``controller-N.log``. Waits until the streams are VALID unless
        ``wait_valid`` is False (None: as the HIL was built); a caller that reads the
        monitor itself passes False, so no frame is taken from it."""
        if "controller" in self.children:
            self.terminate("controller")
            old = self.children.pop("controller")
            old.log_path.replace(old.log_path.with_name(f"controller-{len(self.retired) + 1}.log"))
            self.retired.append(old)
        self.controller_args = list(controller_args)
        self._spawn("controller", "controller.daemon", self.controller_args)
        self.with_controller = True
        if self.wait_for_valid if wait_valid is None else wait_valid:
            self.wait_valid()

    def _pause(self) -> None:
        """One poll interval of the waits below, reading the monitor meanwhile (a monitor
        nobody reads would fill its queue with the bus's frames)."""
        if self.monitor is not None:
            self.monitor.recv(timeout=POLL_S)
        else:
            time.sleep(POLL_S)

    def wait_started(self, names: Sequence[str] | None = None) -> None:
        """Wait until each child in ``names`` (default: the daemons) has logged its ``start``
        line: its imports, bus and (firmware) kernel compile are done. Bounded by
        :data:`CHILD_START_TIMEOUT_S`; a child that dies meanwhile raises at once.

        Raises
        ------
        HilError
            A child exits, or a live one logs no ``start`` in time.
        """
        names = [n for n in (names or ("firmware", "controller")) if n in self.children]
        deadline = time.monotonic() + CHILD_START_TIMEOUT_S
        waiting = list(names)
        while waiting:
            self.check_children()
            waiting = [n for n in waiting if not self.children[n].events("start")]
            if not waiting:
                return
            if time.monotonic() > deadline:
                raise HilError(f"{', '.join(waiting)} logged no start line within {CHILD_START_TIMEOUT_S:g} s "
                               f"({self.children[waiting[0]].tail(2)})")
            self._pause()

    def firmware_ports(self, timeout_s: float | None = None) -> dict[str, str]:
        """``{"rig": "127.0.0.1:PORT", "daq": ...}`` from the firmware's ports line (rig mode)."""
        self.wait_started(["firmware"])
        deadline = time.monotonic() + (timeout_s or self.startup_timeout_s)
        child = self.children["firmware"]
        while time.monotonic() < deadline:
            self.check_children()
            for line in child.log_lines():
                fields = dict(part.split("=", 1) for part in line.split() if "=" in part)
                if "rig" in fields and "event" not in fields:
                    return fields
            self._pause()
        raise HilError(f"firmware printed no rig/daq ports within {timeout_s or self.startup_timeout_s:g} s")

    def start_live_monitor(self, port: int = 0) -> str:
        """Start ``sbds-monitor`` on this HIL's bus and wait (bounded) for its page's URL.

        Raises
        ------
        HilError
            It exits, or prints no URL within the start-up timeout.
        """
        from bench.monitor.cli import URL_LINE_PREFIX

        child = self._spawn("live_monitor", "bench.monitor", ["--port", str(port)], daemon=False)
        deadline = time.monotonic() + self.startup_timeout_s
        while time.monotonic() < deadline:
            for line in child.log_lines():
                if line.startswith(URL_LINE_PREFIX):
                    self.live_monitor_url = line[len(URL_LINE_PREFIX):].strip()
                    return self.live_monitor_url
            if not child.alive():
                raise HilError(f"sbds-monitor exited with {child.proc.returncode}: {child.tail()}")
            self._pause()
        raise HilError(f"sbds-monitor printed no URL within {self.startup_timeout_s:g} s: {child.tail()}")

    def check_children(self) -> None:
        """Raise HilError when a child has died (with the end of its log).

        The live monitor is left out: a test run is not lost because its viewer stopped.
        """
        for child in self.children.values():
            if child.name == "live_monitor":
                continue
            code = child.proc.poll()
            if code is not None:
                raise HilError(f"{child.name} exited with {code}: {child.tail()}")

    def close_monitor(self) -> None:
        """Shut :attr:`monitor` down (a benchmark that wants only the daemons on the bus)."""
        if self.monitor is not None:
            self.monitor.shutdown()
            self.monitor = None

    def filter_monitor(self, names: Sequence[str]) -> None:
        """Reopen :attr:`monitor` receiving only the DBC messages ``names`` (and error frames).

        The filter runs in the bridge or the kernel, so a monitor in a busy process is not
        handed the 1 kHz SensorFrames it does not look at (it would fall behind the bus).
        :meth:`wait_valid` then checks only the streams the monitor still sees.
        """
        self._open_monitor(names)

    def _open_monitor(self, names: Sequence[str] | None) -> None:
        codec = Codec()
        filters = None if names is None else [{"can_id": codec.message(n).frame_id, "can_mask": 0x7FF,
                                               "extended": False} for n in names]
        old = self.monitor
        if self.bridge is not None:
            self.monitor = self.bridge.open(can_filters=filters)
        else:
            self.monitor = open_bus(interface=self.bus.interface, channel=self.bus.channel, can_filters=filters)
        if old is not None:
            old.shutdown()
        self.monitor_streams = STREAMS if names is None else tuple(s for s in STREAMS if s in names)

    def wait_valid(self, timeout_s: float | None = None) -> None:
        """Once the daemons have started (:meth:`wait_started`), watch the bus until every
        stream the monitor sees (:data:`STREAMS`) is VALID, within ``timeout_s`` (default
        :attr:`startup_timeout_s`)."""
        self.wait_started()
        streams = self.monitor_streams
        codec = Codec(receives=streams)
        deadline = time.monotonic() + (timeout_s or self.startup_timeout_s)
        while time.monotonic() < deadline:
            self.check_children()
            msg = self.monitor.recv(timeout=POLL_S)
            if msg is not None:
                codec.decode(msg)
            if all(codec.state(s) is E2EState.VALID for s in streams):
                return
        states = ", ".join(f"{s}={codec.state(s).name}" for s in streams)
        raise HilError(f"HIL not VALID after {timeout_s or self.startup_timeout_s:g} s ({states})")

    def wait(self, name: str, timeout_s: float) -> int:
        """Wait for child ``name`` to exit by itself; the other child dying first is an error."""
        deadline = time.monotonic() + timeout_s
        child = self.children[name]
        while time.monotonic() < deadline:
            code = child.proc.poll()
            if code is not None:
                return code
            for other in self.children.values():
                if other is child or other.name == "live_monitor":
                    continue
                if other.proc.poll() is not None and other.proc.returncode != 0:
                    raise HilError(f"{other.name} exited with {other.proc.returncode}: {other.tail()}")
            self._pause()
        raise HilError(f"{name} did not finish within {timeout_s:g} s: {child.tail()}")

    def terminate(self, name: str, timeout_s: float = TERM_TIMEOUT_S) -> int:
        """SIGTERM child ``name`` and wait; SIGKILL after ``timeout_s``."""
        child = self.children[name]
        if child.proc.poll() is None:
            child.proc.send_signal(signal.SIGTERM)
            try:
                child.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                child.proc.kill()
                child.proc.wait(timeout=timeout_s)
        if child.proc.stdin is not None:
            child.proc.stdin.close()
        child._fh.close()
        return int(child.proc.returncode)

    def stop(self) -> dict[str, int]:
        """Tear down: controller first (it commands PASSIVE), then firmware, bus, bridge."""
        codes = {}
        for name in ("controller", "firmware", "live_monitor"):
            if name in self.children:
                codes[name] = self.terminate(name)
        if self.monitor is not None:
            self.monitor.shutdown()
            self.monitor = None
        if self.bridge is not None:
            self.bridge.stop()
            self.bridge = None
        if self.idle_poll is not None:
            self.idle_poll.stop()
        return codes


def _realtime(args: Sequence[str]) -> bool:
    """Whether a daemon's arguments leave it on the wall clock (both default to real time)."""
    clock = "realtime"
    for i, arg in enumerate(args):
        if arg == "--clock" and i + 1 < len(args):
            clock = args[i + 1]
        elif arg.startswith("--clock="):
            clock = arg.partition("=")[2]
    return clock == "realtime"


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="python -m bench.launch", description="run a live HIL until Ctrl-C")
    p.add_argument("--interface", default="auto",
                   help="auto (vcan0 if it exists, else a loopback bridge), remote, or a python-can interface")
    p.add_argument("--channel", help="bus channel (socketcan: vcan0)")
    p.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime")
    p.add_argument("--law", help="control law (default: the controller config's, mpc; lqr acts for it while the "
                                 "rig sends no road preview)")
    p.add_argument("--preview-s", type=float, default=0.0, metavar="S",
                   help="the rig sends its road this far ahead (sbds-firmware --preview-s; the shipped law takes "
                        "0.1 s; default 0: none)")
    p.add_argument("--run-s", type=float, default=float("inf"), help="stop after this many seconds")
    p.add_argument("--workdir", default="out/hil", help="where the process logs go")
    p.add_argument("--realtime-setup", action="store_true",
                   help="SCHED_FIFO (where permitted) for the daemons and the bridge, as the benchmark runs them")
    p.add_argument("--idle-poll", action="store_true",
                   help="keep every CPU polling while the HIL runs (a VM's halted vCPUs wake slowly; "
                        "holds the CPUs at 100 %%)")
    p.add_argument("--monitor", action="store_true",
                   help="also start sbds-monitor on the bus and print the address of its page (127.0.0.1)")
    add_debug_argument(p)
    return p


def _body(args: argparse.Namespace) -> int:
    from controller.laws import MAX_LAW_PREVIEW_S

    if not 0.0 <= args.preview_s <= MAX_LAW_PREVIEW_S:
        raise ConfigError(f"{args.preview_s:g} s; allowed: 0 (none) .. {MAX_LAW_PREVIEW_S:g} s (what a law takes)",
                          key="--preview-s")
    hil = Hil(args.workdir, bus=BusChoice(args.interface, args.channel),
              firmware_args=["--clock", args.clock, *(["--preview-s", repr(args.preview_s)] if args.preview_s else [])],
              controller_args=["--clock", args.clock, *(["--law", args.law] if args.law else [])],
              realtime_setup=args.realtime_setup, idle_poll=args.idle_poll, live_monitor=args.monitor)
    start = time.monotonic()
    # SIGTERM sets the flag; Ctrl-C stays a KeyboardInterrupt (the Hil tears down either way).
    with stop_on_signals((signal.SIGTERM,)) as stop:
        try:
            with hil:
                print(f"HIL up on {' '.join(hil.bus_args)}; logs in {args.workdir}; Ctrl-C stops", flush=True)
                if hil.idle_poll is not None:
                    print(hil.idle_poll.describe(), flush=True)
                if hil.live_monitor_url:
                    print(f"live monitor: {hil.live_monitor_url}", flush=True)
                while not stop.requested and time.monotonic() - start < args.run_s:
                    hil.check_children()
                    hil.monitor.recv(timeout=0.1)
        except KeyboardInterrupt:
            pass
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m bench.launch``."""
    return run_main(_body, build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
