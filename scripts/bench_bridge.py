#!/usr/bin/env python3
"""Loopback bridge cost: CPU per relayed frame and relay lag, for each bridge server.

One sender and ``--receivers`` clients on a bridge; the sender paces ``--frames`` frames
at ``--rate-hz`` (the HIL's 1 kHz sensor stream plus commands is ~2000 frames/s); the
receivers read in the sender's process between sends. Figures per server:

- bridge CPU (user + system, from /proc) per frame sent, and as % of one core;
- relay lag: receive time at a client minus the bridge's stamp on the frame
  (``msg.timestamp``, the wall clock when the bridge took it), p50/p99.

    python scripts/bench_bridge.py [--rate-hz 2000] [--frames 10000] [--receivers 2]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import can
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from protocols.errors import ConfigError  # noqa: E402
from runtime.bus import BRIDGE_SERVERS, RemoteBridge  # noqa: E402
from runtime.cli import ArgumentParser, add_debug_argument, run_main  # noqa: E402


def _cpu_s(pid: int) -> tuple[float, float]:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    tck = os.sysconf("SC_CLK_TCK")
    return int(fields[11]) / tck, int(fields[12]) / tck


def measure(server: str, rate_hz: float, frames: int, receivers: int) -> dict[str, float]:
    """Run one server; returns CPU per frame [us], CPU share [%] and lag p50/p99 [us]."""
    lags: list[float] = []
    with RemoteBridge(server=server) as bridge:
        assert bridge.pid is not None
        tx = bridge.open()
        rx = [bridge.open() for _ in range(receivers)]
        try:
            msg = can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=False)
            user0, sys0 = _cpu_s(bridge.pid)
            t0 = time.monotonic()
            for i in range(frames):
                due = t0 + i / rate_hz
                while time.monotonic() < due:
                    for bus in rx:
                        while (got := bus.recv(0.0)) is not None:
                            lags.append(time.time() - got.timestamp)
                tx.send(msg)
            for bus in rx:
                while (got := bus.recv(0.5)) is not None:
                    lags.append(time.time() - got.timestamp)
            elapsed = time.monotonic() - t0
            user1, sys1 = _cpu_s(bridge.pid)
        finally:
            for bus in (tx, *rx):
                bus.shutdown()
    cpu = (user1 - user0) + (sys1 - sys0)
    lag = np.asarray(lags)
    return {"received": float(lag.size), "cpu_us_per_frame": cpu / frames * 1e6,
            "user_us": (user1 - user0) / frames * 1e6, "sys_us": (sys1 - sys0) / frames * 1e6,
            "cpu_pct": 100.0 * cpu / elapsed, "lag_p50_us": float(np.percentile(lag, 50)) * 1e6,
            "lag_p99_us": float(np.percentile(lag, 99)) * 1e6}


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="bench_bridge.py", description=__doc__.splitlines()[0])
    p.add_argument("--rate-hz", type=float, default=2000.0, help="frames per second sent (default 2000)")
    p.add_argument("--frames", type=int, default=10_000, help="frames sent per server (default 10000)")
    p.add_argument("--receivers", type=int, default=2, help="receiving clients (default 2)")
    p.add_argument("--server", choices=("all", *BRIDGE_SERVERS), default="all", help="which server (default all)")
    add_debug_argument(p)
    return p


def _body(args: argparse.Namespace) -> int:
    if not 10 <= args.rate_hz <= 20_000:
        raise ConfigError(f"--rate-hz {args.rate_hz}; allowed: 10..20000")
    if not 100 <= args.frames <= 10_000_000:
        raise ConfigError(f"--frames {args.frames}; allowed: 100..10000000")
    if not 1 <= args.receivers <= 16:
        raise ConfigError(f"--receivers {args.receivers}; allowed: 1..16")
    servers = BRIDGE_SERVERS if args.server == "all" else (args.server,)
    print(f"bench_bridge: {args.frames} frames at {args.rate_hz:g}/s to {args.receivers} receivers, "
          f"{os.cpu_count()} CPUs")
    for server in servers:
        r = measure(server, args.rate_hz, args.frames, args.receivers)
        print(f"{server:>10}: bridge CPU {r['cpu_us_per_frame']:.0f} us/frame (user {r['user_us']:.0f}, "
              f"system {r['sys_us']:.0f}), {r['cpu_pct']:.0f} % of a core; relay lag p50 {r['lag_p50_us']:.0f} "
              f"p99 {r['lag_p99_us']:.0f} us; {r['received']:.0f} frames received", flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: ``python scripts/bench_bridge.py``."""
    return run_main(_body, build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
