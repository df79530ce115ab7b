"""``sbds-monitor``: watch the HIL's CAN bus live in a browser; it never sends a frame.

    sbds-monitor -i remote -c ws://127.0.0.1:PORT/ [--port 5007] [--window-s 10]
    python -m bench.monitor ...       (the same)

Bus flags are python-can's, as for the daemons (flags > env CAN_INTERFACE/CAN_CHANNEL >
~/.canrc > socketcan vcan0). It prints ``monitor url=http://127.0.0.1:PORT/`` once the page
is served, then runs until SIGTERM or Ctrl-C. ``--nice N`` lowers its CPU priority where
the HIL runs without real-time setup on a busy machine (the page then says when it falls
behind the bus).
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
from collections.abc import Sequence

from bench.monitor.feed import BusFeed
from bench.monitor.page import DEFAULT_WINDOW_S, WINDOWS_S
from bench.monitor.server import DEFAULT_ADDRESS, DEFAULT_PORT, MonitorServer
from protocols.errors import ConfigError
from runtime.bus import add_bus_arguments, open_listen_only_bus
from runtime.cli import (
    ArgumentParser,
    add_debug_argument,
    add_parent_watch_argument,
    run_main,
    stop_on_signals,
    watch_parent,
)
from runtime.logfmt import get_logger, install_logging

log = get_logger("monitor")

#: Niceness the monitor adds to itself by default: none. Measured on a loaded 2-core machine
#: (load 8), nice 10 left the page up to 6 s behind the bus, nice 0 kept up; the HIL's
#: timing is protected by its own real-time setup (SCHED_FIFO), not by starving its viewer.
DEFAULT_NICE = 0
#: How often the main thread looks at the stop flag and the feed's health [s].
WATCH_INTERVAL_S = 0.2
#: The line that tells a launcher where the page is (``monitor url=...``), on stdout.
URL_LINE_PREFIX = "monitor url="


def build_parser() -> argparse.ArgumentParser:
    """The ``sbds-monitor`` argument parser."""
    p = ArgumentParser(prog="sbds-monitor", description=__doc__.splitlines()[0])
    add_bus_arguments(p)
    p.add_argument("--address", default=DEFAULT_ADDRESS,
                   help=f"address to serve the page on (default {DEFAULT_ADDRESS}; never all interfaces unless named)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT,
                   help=f"TCP port (default {DEFAULT_PORT}; 0: any free port)")
    p.add_argument("--window-s", type=float, default=DEFAULT_WINDOW_S,
                   help=f"rolling window of a new page [s] (default {DEFAULT_WINDOW_S:g}; "
                        f"the page offers {', '.join(f'{w:g}' for w in WINDOWS_S)})")
    p.add_argument("--nice", type=int, default=DEFAULT_NICE,
                   help=f"niceness to add to this process, 0..19 (default {DEFAULT_NICE})")
    add_parent_watch_argument(p)
    add_debug_argument(p)
    return p


def _check(args: argparse.Namespace) -> None:
    if not 0 <= args.port <= 65535:
        raise ConfigError(f"--port {args.port}; allowed: 0..65535 (0 = any free port)")
    if not min(WINDOWS_S) <= args.window_s <= max(WINDOWS_S):
        raise ConfigError(f"--window-s {args.window_s:g}; allowed: {min(WINDOWS_S):g}..{max(WINDOWS_S):g} s")
    if not 0 <= args.nice <= 19:
        raise ConfigError(f"--nice {args.nice}; allowed: 0..19")


def _body(args: argparse.Namespace) -> int:
    _check(args)
    install_logging(log.proc)
    if args.nice:
        os.nice(args.nice)
    with stop_on_signals() as stop, open_listen_only_bus(args) as bus, BusFeed(bus) as feed, \
            MonitorServer(feed, address=args.address, port=args.port, bus_label=bus.channel_info,
                          window_s=args.window_s) as server:
        if args.exit_with_parent:
            watch_parent(stop)
        print(f"{URL_LINE_PREFIX}{server.url}", flush=True)
        log.info("start", url=server.url, bus=bus.channel_info)
        wait = threading.Event()
        while not stop.requested:
            feed.check()
            if not feed.running:
                break
            wait.wait(WATCH_INTERVAL_S)
    log.info("stop", frames=sum(feed.status().frames.values()))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``sbds-monitor`` and ``python -m bench.monitor``."""
    return run_main(_body, build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
