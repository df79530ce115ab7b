#!/usr/bin/env python3
"""Soak: firmware and controller in real time at 1 kHz on the bridge for a long run (issue 15 item 4).

One real-time HIL on the loopback bridge runs ``--duration-s`` (default 30 minutes). Each
``--window-s`` (default one minute) it prints one line:

- RSS of the firmware, the controller and the bridge (/proc, KiB);
- overruns and missed periods in the window, and the period error p99 of the
  controller's statistics window, from its ``event=loop_stats`` lines
  (``sbds-controller --stats-every-s``: counters only, nothing per tick is kept, so the
  daemon's memory is what is measured);
- sensor-to-command latency p50/p99 in the window: for each SensorFrame, the first
  ControllerCommand answering its PlantStep, both by the bridge's relay stamps as a
  monitor client sees them (the monitor is this process; the daemons keep no latency log
  that would grow);
- E2E errors in the window: what the monitor's receivers classified as not OK on all four
  streams, and what the controller's own codec counted (its loop_stats); the firmware's
  totals come from its stop line at the end;
- departures of the controller from RUN (issue 15 item 3), by reason.

At the end, for each figure, whether it is flat: the mean of the second half of the
windows against the first half, the first window left out (start-up: imports, caches,
the streams coming up); the tolerances are printed beside each verdict. Also printed
first: a full garbage collection of a heap the size of both daemons' imports, whole and
with the start-up heap frozen (runtime.realtime.startup_heap_frozen), the scale the
loops' full collections are read against.

    python scripts/bench_soak.py [--duration-s 1800] [--window-s 60] [--rate-hz 1000]
        [--no-realtime-setup] [--idle-poll on|off] [--workdir DIR] [--json FILE]

The defaults run the daemons as scripts/bench_loop.py does (SCHED_FIFO where permitted,
idle polling on). Exit code 0 unless the run failed to happen; the verdicts are printed.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import logging
import math
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_loop import _rt_throttle, latencies, pct  # noqa: E402  (scripts/ is this script's path)

from bench.launch import Hil  # noqa: E402
from protocols.can_codec import Codec  # noqa: E402
from protocols.e2e import Status  # noqa: E402
from protocols.errors import ConfigError  # noqa: E402
from runtime.cli import ArgumentParser, add_debug_argument, run_main  # noqa: E402
from runtime.idle_poll import IdlePoll  # noqa: E402
from runtime.realtime import BRIDGE_FIFO_PRIORITY, startup_heap_frozen  # noqa: E402
from tests import faultkit as fk  # noqa: E402

#: Streams the monitor takes (it decodes them all: their E2E classifications are counted).
STREAMS = ("SensorFrame", "ControllerCommand", "ActuatorStatus", "ControllerHeartbeat")
#: E2E classifications counted as errors: every one but OK (OK_SOME_LOST included: frames
#: were lost on the way).
E2E_ERRORS = tuple(s.value for s in Status if s is not Status.OK)
#: Flatness tolerances, second half of the windows against the first (mean per window):
#: RSS may grow by this much per process [KiB] (a leak of 16 B per 1 kHz frame is
#: ~940 KiB a minute); overruns by this many per window plus this share; latency p99 and
#: period error p99 by this many us plus this share; E2E errors by this many per window.
RSS_TOLERANCE_KIB = 1024
OVERRUN_TOLERANCE = (5.0, 0.5)
P99_TOLERANCE_US = (100.0, 0.2)
E2E_TOLERANCE = 2.0


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="bench_soak.py", description=__doc__.splitlines()[0])
    p.add_argument("--duration-s", type=float, default=1800.0, help="soak length [s] (default 1800)")
    p.add_argument("--window-s", type=float, default=60.0, help="one printed line per window [s] (default 60)")
    p.add_argument("--rate-hz", type=float, default=1000.0, help="controller rate [Hz] (default 1000)")
    p.add_argument("--no-realtime-setup", action="store_true",
                   help="daemons without SCHED_FIFO/mlockall/gc.freeze (default: with them, as bench_loop.py)")
    p.add_argument("--idle-poll", choices=("on", "off"), default="on",
                   help="on (default): a SCHED_IDLE spinner per CPU during the run (runtime/idle_poll.py)")
    p.add_argument("--workdir", help="where the daemons' logs go (default: a temporary directory)")
    p.add_argument("--json", metavar="FILE", help="also write the windows and verdicts here")
    add_debug_argument(p)
    return p


def gc_reference_ms() -> tuple[int, float, float]:
    """Objects tracked after both daemons' imports, and a full collection of them: whole
    and with the start-up heap frozen [ms, best of 3]."""
    import controller.daemon  # noqa: F401  (the imports are the heap measured)
    import firmware_sim.process  # noqa: F401

    def full_ms() -> float:
        best = math.inf
        for _ in range(3):
            t = time.perf_counter()
            gc.collect()
            best = min(best, time.perf_counter() - t)
        return best * 1e3

    whole = full_ms()
    with startup_heap_frozen() as frozen:
        return frozen, whole, full_ms()


def flat(values: Sequence[float], abs_tol: float, rel_tol: float = 0.0) -> tuple[bool | None, float, float]:
    """Second half's mean within ``abs_tol + rel_tol * first`` of the first half's (windows
    after the first); (verdict, first mean, second mean), verdict None with fewer than two
    such windows."""
    data = np.asarray(values[1:], dtype=float)
    data = data[np.isfinite(data)]
    if data.size < 2:
        return None, math.nan, math.nan
    half = data.size // 2
    a, b = float(data[:half].mean()), float(data[half:].mean())
    return b <= a + abs_tol + rel_tol * abs(a), a, b


def _loop_stats(log: fk.LogTail, after: float) -> dict[str, str] | None:
    stats = log.all("loop_stats", after)
    return stats[-1] if stats else None


def _e2e_errors(counters: dict[str, int]) -> int:
    return sum(counters.get(k, 0) for k in E2E_ERRORS)


def run(args: argparse.Namespace, workdir: Path) -> dict:
    rate = f"{args.rate_hz:g}"
    window_s = args.window_s
    ct_args = ["--clock", "realtime", "--rate-hz", rate, "--stats-every-s", f"{window_s:g}"]
    windows: list[dict] = []
    with fk.bench_bus("remote", 0 if args.no_realtime_setup else BRIDGE_FIFO_PRIORITY) as (choice, bridge), \
            Hil(workdir, bus=choice, firmware_args=["--clock", "realtime"], controller_args=ct_args,
                realtime_setup=not args.no_realtime_setup, monitor_messages=STREAMS) as hil:
        pids = {name: child.proc.pid for name, child in hil.children.items()}
        if bridge is not None and bridge.pid is not None:
            pids["bridge"] = bridge.pid
        codec = Codec(receives=STREAMS)
        names = {codec.message(n).frame_id: n for n in STREAMS}
        ct_log = fk.LogTail(hil.children["controller"].log_path)
        t0 = time.monotonic()
        last_stats: dict[str, str] | None = None
        e2e_seen_before = 0
        n_windows = max(1, round(args.duration_s / window_s))
        for k in range(n_windows):
            frames: list[tuple[float, int, bytes]] = []
            end = t0 + (k + 1) * window_s
            while (now := time.monotonic()) < end:
                msg = hil.monitor.recv(timeout=min(0.05, max(end - now, 0.0)))
                for _ in range(10_000):  # bounded: the window's end must come round
                    if msg is None:
                        break
                    if not msg.is_error_frame and msg.arbitration_id in names:
                        frames.append((msg.timestamp, msg.arbitration_id, bytes(msg.data)))
                        codec.decode(msg)
                    msg = hil.monitor.recv(timeout=0.0)
                hil.check_children()
            # The controller logs its counters at the first heartbeat after each window's end.
            deadline = time.monotonic() + 1.0
            stats = _loop_stats(ct_log, end - window_s)
            while (stats is None or stats is last_stats) and time.monotonic() < deadline:
                hil.monitor.recv(timeout=0.05)
                stats = _loop_stats(ct_log, end - window_s)
            lat = latencies(frames, codec)
            seen_errors = _e2e_errors(codec.counters)
            row = {"t_s": round(time.monotonic() - t0, 1),
                   "rss_kib": {name: fk.rss_kib(pid) for name, pid in pids.items()},
                   "latency_us": {"n": int(lat.size), "p50": pct(lat, 50) * 1e6, "p99": pct(lat, 99) * 1e6},
                   "e2e_errors_seen": seen_errors - e2e_seen_before}
            e2e_seen_before = seen_errors
            if stats is not None:
                prev = last_stats or {"overruns": "0", "missed": "0", "codec": "{}"}
                row.update(overruns=int(stats["overruns"]) - int(prev["overruns"]),
                           missed=int(stats["missed"]) - int(prev["missed"]),
                           period_error_p99_us=float(stats["p99_us"]),
                           e2e_errors_controller=_e2e_errors(fk.counts_field(stats, "codec"))
                           - _e2e_errors(fk.counts_field(prev, "codec")),
                           departures=fk.counts_field(stats, "departures"))
                last_stats = stats
            windows.append(row)
            print_window(k + 1, n_windows, row)
        codes = hil.stop()
    ends = {name: fk.stop_fields(workdir / f"{name}.log") for name in ("firmware", "controller")}
    return {"windows": windows, "exit_codes": codes,
            "firmware_stop": {k: ends["firmware"].get(k) for k in ("commands", "rejected", "stale", "timeouts", "codec")},
            "controller_stop": {k: ends["controller"].get(k) for k in ("commands", "overruns", "codec", "departures")}}


def print_window(k: int, n: int, row: dict) -> None:
    rss = ", ".join(f"{name} {kib}" for name, kib in row["rss_kib"].items())
    lat = row["latency_us"]
    loop = (f"overruns {row['overruns']}, missed {row['missed']}, period error p99 {row['period_error_p99_us']:.0f} us"
            if "overruns" in row else "no loop_stats line")
    e2e = f"E2E errors seen {row['e2e_errors_seen']}, controller {row.get('e2e_errors_controller', 'n/a')}"
    print(f"window {k:3d}/{n} at {row['t_s']:7.1f} s: RSS KiB {rss}; {loop}; latency p50 {lat['p50']:.0f} "
          f"p99 {lat['p99']:.0f} us ({lat['n']}); {e2e}; departures since start {row.get('departures', {})}",
          flush=True)


def verdicts(windows: list[dict]) -> list[tuple[str, bool | None, str]]:
    out = []
    for name in windows[0]["rss_kib"]:
        ok, a, b = flat([w["rss_kib"][name] for w in windows], RSS_TOLERANCE_KIB)
        out.append((f"RSS {name}", ok, f"{a:.0f} -> {b:.0f} KiB (tolerance +{RSS_TOLERANCE_KIB} KiB)"))
    for key, label, (abs_tol, rel) in (("overruns", "overruns per window", OVERRUN_TOLERANCE),
                                       ("period_error_p99_us", "period error p99 [us]", P99_TOLERANCE_US)):
        ok, a, b = flat([w.get(key, math.nan) for w in windows], abs_tol, rel)
        out.append((label, ok, f"{a:.1f} -> {b:.1f} (tolerance +{abs_tol:g} + {rel * 100:.0f} %)"))
    ok, a, b = flat([w["latency_us"]["p99"] for w in windows], *P99_TOLERANCE_US)
    tolerance = f"+{P99_TOLERANCE_US[0]:g} + {P99_TOLERANCE_US[1] * 100:.0f} %"
    out.append(("latency p99 [us]", ok, f"{a:.0f} -> {b:.0f} (tolerance {tolerance})"))
    for key, label in (("e2e_errors_seen", "E2E errors per window (monitor)"),
                       ("e2e_errors_controller", "E2E errors per window (controller)")):
        ok, a, b = flat([w.get(key, math.nan) for w in windows], E2E_TOLERANCE)
        out.append((label, ok, f"{a:.1f} -> {b:.1f} (tolerance +{E2E_TOLERANCE:g})"))
    return out


def _body(args: argparse.Namespace) -> int:
    if not 10 <= args.window_s <= 3600:
        raise ConfigError(f"--window-s {args.window_s}; allowed: 10..3600 s")
    if not 2 * args.window_s <= args.duration_s <= 86400:
        raise ConfigError(f"--duration-s {args.duration_s}; allowed: 2 windows .. 86400 s")
    if not 50 <= args.rate_hz <= 1000:
        raise ConfigError(f"--rate-hz {args.rate_hz}; allowed: 50..1000 Hz")
    logging.basicConfig(level=logging.ERROR)  # the monitor codec's rate-limited warnings are not output
    frozen, whole_ms, frozen_ms = gc_reference_ms()
    print(f"bench_soak: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f} at start; {_rt_throttle()}")
    print(f"bench_soak: a full collection of both daemons' imports ({frozen} objects): {whole_ms:.2f} ms; with the "
          f"start-up heap frozen {frozen_ms * 1e3:.1f} us (the daemons loop frozen)")
    print(f"bench_soak: {args.duration_s:g} s at {args.rate_hz:g} Hz on the bridge, one line per {args.window_s:g} s; "
          f"real-time setup {'off' if args.no_realtime_setup else 'on'}, idle poll {args.idle_poll}", flush=True)
    with contextlib.ExitStack() as stack:
        if args.idle_poll == "on":
            print(f"bench_soak: {stack.enter_context(IdlePoll()).describe()}")
        root = Path(args.workdir) if args.workdir else Path(stack.enter_context(tempfile.TemporaryDirectory()))
        result = run(args, root)
    print(f"bench_soak: exit codes {result['exit_codes']}; load average {os.getloadavg()[0]:.2f} at the end")
    print(f"bench_soak: firmware at stop {result['firmware_stop']}")
    print(f"bench_soak: controller at stop {result['controller_stop']}")
    result["verdicts"] = []
    for label, ok, detail in verdicts(result["windows"]):
        word = "n/a (fewer than 3 windows)" if ok is None else "flat" if ok else "NOT FLAT"
        print(f"bench_soak: {label}: {word} ({detail}; first window left out)")
        result["verdicts"].append({"figure": label, "flat": ok, "detail": detail})
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: ``python scripts/bench_soak.py``."""
    return run_main(_body, build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
