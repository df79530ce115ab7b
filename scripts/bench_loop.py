#!/usr/bin/env python3
"""Real-time loop across processes: period error, overruns, latency, frames/s, CPU (issue 4).

For each bus (the loopback bridge always; SocketCAN vcan0 where it exists, e.g. inside
``scripts/uml-vcan.sh``) and each rate, one real-time HIL runs for ``--duration-s``:
firmware (plant, actuator, ECU; sensors every 1 ms) and controller at the rate, both on
the wall clock. Figures:

- period error (release minus due deadline, cyclictest style) p50/p99/max and overruns,
  from the controller's own per-tick trace (``sbds-controller --timing-npz``);
- sensor-to-command latency p50/p99, measured where it matters, at the actuator ECU
  (``sbds-firmware --latency-npz``): for the first command answering each SensorFrame
  (by PlantStep), the command's bus stamp (the bridge's relay time / the kernel's
  receive time at the ECU's socket) minus the frame's send time; it includes the
  frame's way to the controller, the wait for its next tick, the step and the way back;
- frames per second sent by the daemons (their own counts). With ``--monitor`` a third
  client also stores every raw frame, and the latency is also given as both frames'
  bus stamps seen there (the earlier method; the monitor costs CPU and bridge fan-out);
- CPU per process (user + system over the run, % of one core).

With ``--live-monitor`` each rate runs twice, back to back: without, then with ``sbds-monitor``
attached to the bus and its page open in headless Chromium (where Debian's chromium and
chromium-driver are installed; else the monitor alone, and it says so; ``--page none``: the
monitor alone, as when the page is watched from another computer), and a last line per
rate gives the change of period error p99, latency p99 and overruns: what watching the run
costs the HIL (issue 16). ``--pairs N`` repeats the pair and, from 3 pairs on, prints each
cost figure's median and range without and with the monitor.

    python scripts/bench_loop.py [--duration-s 60] [--rates 500,1000] [--bus all|remote|socketcan]
    python scripts/bench_loop.py --rates 1000 --live-monitor
    scripts/uml-vcan.sh python scripts/bench_loop.py --bus socketcan

The targets (issue 4, idle machine): 1 kHz with p99 period error <= 200 us and overruns
<= 0.1 %; latency p99 <= 1 ms. The script prints what it measures and PASS/MISS beside
each target; its exit code is 0 unless a run failed to happen.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.launch import BusChoice, Hil  # noqa: E402
from controller.config import load_config  # noqa: E402
from controller.daemon import parse_set_flags  # noqa: E402
from controller.laws import LAW_NAMES, MAX_LAW_PREVIEW_S, PREVIEW_LAWS, preview_flags  # noqa: E402
from protocols.can_codec import Codec  # noqa: E402
from protocols.errors import ConfigError  # noqa: E402
from runtime.bus import BRIDGE_SERVERS, RemoteBridge  # noqa: E402
from runtime.cli import ArgumentParser, add_debug_argument, run_main  # noqa: E402
from runtime.idle_poll import IdlePoll  # noqa: E402
from runtime.realtime import BRIDGE_FIFO_PRIORITY  # noqa: E402
from tests import faultkit as fk  # noqa: E402
from tests.browser import chromium_problem, headless_chromium  # noqa: E402

#: Issue-4 targets.
P99_TARGET_S = 200e-6
OVERRUN_TARGET = 0.001
LATENCY_P99_TARGET_S = 1e-3
#: Time dropped after the first tick with a sample (start-up: imports warm, phase lock).
WARMUP_S = 1.0
#: Bound on the HIL coming up (imports from hostfs inside UML take tens of seconds) [s].
STARTUP_S = 180.0

#: The daemons whose CPU is split by thread, user/system time and context switches.
SPLIT_CPU_OF = ("firmware", "controller")
#: ``--pin``: the CPU (index into this process's allowed CPUs) each process's threads get.
PIN_CPU = {"firmware": 0, "controller": -1, "bridge": -1}


def pin_threads(pid: int, index: int) -> None:
    """Pin every thread of ``pid`` to the ``index``-th CPU this process may use (affinity is
    per thread: pinning the process id alone leaves its other threads free)."""
    cpu = sorted(os.sched_getaffinity(0))[index]
    for task in Path(f"/proc/{pid}/task").iterdir():
        with contextlib.suppress(OSError):  # a thread that ended meanwhile
            os.sched_setaffinity(int(task.name), {cpu})


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="bench_loop.py", description=__doc__.splitlines()[0])
    p.add_argument("--duration-s", type=float, default=60.0, help="measured time per run [s] (default 60)")
    p.add_argument("--rates", default="500,1000", help="controller rates [Hz], comma-separated (default 500,1000)")
    p.add_argument("--bus", choices=("all", "remote", "socketcan"), default="all",
                   help="all: the bridge, and vcan0 where it exists (default)")
    p.add_argument("--no-realtime-setup", action="store_true",
                   help="daemons without SCHED_FIFO/mlockall/gc.freeze (the launcher's default is with them)")
    p.add_argument("--bridge-server", choices=BRIDGE_SERVERS, default=BRIDGE_SERVERS[0],
                   help="server of the loopback bridge (default relay; can-remote: python-can-remote's own)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a controller config value, handed to sbds-controller --set (repeatable)")
    p.add_argument("--monitor", action="store_true",
                   help="also record every frame in a monitor client (latency from its bus stamps, frames/s seen)")
    p.add_argument("--live-monitor", action="store_true",
                   help="run each rate twice, back to back: without, then with sbds-monitor attached and its page "
                        "open in headless Chromium; print what it changed")
    p.add_argument("--page", choices=("chromium", "none"), default="chromium",
                   help="with --live-monitor: open the monitor's page in headless Chromium on this machine "
                        "(default), or not (the page watched from another computer: the monitor's own cost)")
    p.add_argument("--pairs", type=int, default=1,
                   help="with --live-monitor: back-to-back pairs per rate (default 1); from 3 on, also a "
                        "summary of each figure's spread without and with the monitor")
    p.add_argument("--no-rt-throttle", action="store_true",
                   help="root: turn the kernel's real-time throttling off for the run (sched_rt_runtime_us -1, "
                        "as on a dedicated rig), restored afterwards")
    p.add_argument("--idle-poll", choices=("on", "off"), default="on",
                   help="on (default): a SCHED_IDLE spinner per CPU during the runs, so no vCPU halts between "
                        "ticks (runtime/idle_poll.py); off: CPUs idle as they will")
    p.add_argument("--pin", action="store_true",
                   help="pin the firmware to the first CPU and the controller and bridge to the last (so the "
                        "controller's and bridge's higher priorities never preempt the firmware)")
    p.add_argument("--law", choices=LAW_NAMES, help="the controller's law, taking the rig's preview (--preview-s) "
                                                    "where it takes one (default: as shipped, with its own preview "
                                                    "and fallback)")
    p.add_argument("--preview-s", type=float, default=0.0, metavar="S",
                   help="the rig sends a road preview this far ahead (default 0: none)")
    p.add_argument("--json", metavar="FILE", help="also write the figures here")
    p.add_argument("--workdir", help="where the daemons' logs go (default: a temporary directory)")
    add_debug_argument(p)
    return p


def rates(text: str) -> list[float]:
    try:
        out = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ConfigError(f"--rates {text!r}: expected comma-separated numbers; allowed: 50..2000 Hz") from None
    if not out or any(not 50 <= r <= 2000 for r in out):
        raise ConfigError(f"--rates {text!r}; allowed: 50..2000 Hz each")
    return out


def pct(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q, method="inverted_cdf")) if values.size else float("nan")


def latencies(frames: list[tuple[float, int, bytes]], codec: Codec) -> np.ndarray:
    """Bus time from each answered SensorFrame to the first command answering it [s]."""
    sensor_id = codec.message("SensorFrame").frame_id
    command_id = codec.message("ControllerCommand").frame_id
    sensor_msg, command_msg = codec.message("SensorFrame"), codec.message("ControllerCommand")
    last_sensor: dict[int, float] = {}
    answered: set[tuple[int, float]] = set()
    out = []
    for stamp, arb_id, data in frames:
        if arb_id == sensor_id:
            last_sensor[int(sensor_msg.decode(data, decode_choices=False)["PlantStep"])] = stamp
        elif arb_id == command_id:
            step = int(command_msg.decode(data, decode_choices=False)["PlantStep"])
            sent = last_sensor.get(step)
            if sent is not None and (step, sent) not in answered:
                answered.add((step, sent))
                out.append(stamp - sent)
    return np.asarray(out)


#: Time the page gets to load and start streaming before the measured window [s].
PAGE_LOAD_S = 10.0


@contextlib.contextmanager
def monitor_page(url: str | None):
    """Headless Chromium showing ``url``, loaded (yields the selenium driver; its
    chromedriver's pid is ``driver.service.process.pid``), or None where chromium is not
    installed or no URL is given."""
    if url is None or chromium_problem():
        yield None
        return
    with headless_chromium() as driver:
        driver.get(url)
        time.sleep(PAGE_LOAD_S)  # a benchmark's settling time, not a test's wait
        yield driver


def tree_cpu_s(pid: int) -> float:
    """CPU time of a process and all its descendants so far [s] (0 for those gone)."""
    import psutil

    try:
        procs = [psutil.Process(pid), *psutil.Process(pid).children(recursive=True)]
    except psutil.Error:
        return 0.0
    total = 0.0
    for proc in procs:
        try:
            times = proc.cpu_times()
            total += times.user + times.system
        except psutil.Error:
            pass
    return total


def law_flags(args: argparse.Namespace) -> dict[str, object]:
    """The controller's law flags: ``--law``'s, which takes the rig's preview; none: as shipped."""
    return {"law": args.law, **preview_flags(args.law, args.preview_s)} if args.law else {}


def run_one(bus: str, choice: BusChoice, bridge: RemoteBridge | None, rate_hz: float, workdir: Path,
            args: argparse.Namespace, live_monitor: bool = False) -> dict:
    workdir.mkdir(parents=True, exist_ok=True)
    trace_path = workdir / "timing.npz"
    latency_path = workdir / "latency.npz"
    rate = f"{rate_hz:g}"
    fw_args = ["--clock", "realtime", "--rate-hz", rate, "--latency-npz", str(latency_path)]
    ct_args = ["--clock", "realtime", "--rate-hz", rate, "--timing-npz", str(trace_path)]
    if args.preview_s:
        fw_args += ["--preview-s", f"{args.preview_s!r}"]
    flags = law_flags(args)
    if flags:
        ct_args += ["--law", str(flags.pop("law")), *(f"--set={k}={v!r}" for k, v in flags.items())]
    for item in args.set:
        ct_args += ["--set", item]
    print(f"{bus} {rate} Hz{' with sbds-monitor' if live_monitor else ''}: {args.duration_s:g} s ...", flush=True)
    frames: list[tuple[float, int, bytes]] = []
    with Hil(workdir, bus=choice, firmware_args=fw_args, controller_args=ct_args,
             realtime_setup=not args.no_realtime_setup, startup_timeout_s=STARTUP_S,
             live_monitor=live_monitor) as hil, \
            monitor_page(hil.live_monitor_url if args.page == "chromium" else None) as page:
        pids = {name: child.proc.pid for name, child in hil.children.items()}
        if bridge is not None and bridge.pid is not None:
            pids["bridge"] = bridge.pid
        if args.monitor:
            pids["monitor (this)"] = os.getpid()
        else:
            hil.close_monitor()  # it was needed to see the streams VALID; now only the daemons run
        if args.pin:
            for name, pid in pids.items():
                if name in PIN_CPU:
                    pin_threads(pid, PIN_CPU[name])
        cpu0 = {name: fk.cpu_s(pid) for name, pid in pids.items()}
        split0 = {name: fk.cpu_split(pids[name]) for name in SPLIT_CPU_OF}
        if page is not None:
            pids["chromium (page)"] = page.service.process.pid
            cpu0["chromium (page)"] = tree_cpu_s(pids["chromium (page)"])
        t0, t0_wall = time.monotonic(), time.time()
        next_progress = t0 + 10.0
        recv = hil.monitor.recv if args.monitor else (lambda timeout: time.sleep(timeout))
        while (now := time.monotonic()) - t0 < args.duration_s:
            msg = recv(timeout=0.05)
            for _ in range(10_000):  # bounded: the duration check must come round
                if msg is None:
                    break
                if not msg.is_error_frame:
                    frames.append((msg.timestamp, msg.arbitration_id, bytes(msg.data)))
                msg = recv(timeout=0.0)
            if now >= next_progress:
                print(f"   {now - t0:.0f}/{args.duration_s:g} s, {len(frames)} frames", flush=True)
                next_progress += 10.0
            hil.check_children()
        elapsed = time.monotonic() - t0
        cpu = {name: ((tree_cpu_s(pid) if name == "chromium (page)" else fk.cpu_s(pid)) - cpu0[name]) / elapsed
               for name, pid in pids.items()}
        split = {}
        for name in SPLIT_CPU_OF:
            now_split = fk.cpu_split(pids[name])
            # Times and switch counts as rates over the window; the thread count as it is now.
            split[name] = {k: v if k == "threads" else (v - split0[name][k]) / elapsed for k, v in now_split.items()}
        codes = hil.stop()
    trace = dict(np.load(trace_path))
    # The measured window only, after its warm-up, as the latencies below: the trace runs
    # from the controller's start (before the plant's stream is VALID, and before a page
    # has loaded) to its stop. The release stamps are on this process's monotonic clock.
    in_window = (trace["release_s"] >= t0 + WARMUP_S) & (trace["release_s"] <= t0 + elapsed)
    err, over, missed = trace["period_error_s"][in_window], trace["overrun"][in_window], trace["missed"][in_window]
    fresh, phase = trace["fresh"][in_window], trace["phase_error_s"][in_window]
    phase = phase[np.isfinite(phase)]
    ecu = dict(np.load(latency_path))
    window = ecu["stamp_s"] >= t0_wall + WARMUP_S  # the measured window, after its warm-up
    lat = ecu["latency_s"][window]
    run_s = float(ecu["run_wall_s"])
    periods = over.size + int(missed.sum())
    sent = {"SensorFrame": int(ecu["sensors_sent"]) / run_s, "ActuatorStatus": int(ecu["status_sent"]) / run_s,
            "ControllerCommand": over.size / (periods / rate_hz),
            **({"RoadPreview": int(ecu["previews_sent"]) / run_s} if int(ecu["previews_sent"]) else {})}
    seen: dict[str, float] = {}
    lat_monitor = np.asarray([])
    if args.monitor:
        codec = Codec()
        lat_monitor = latencies(frames, codec)
        names = {codec.message(n).frame_id: n for n in ("SensorFrame", "ControllerCommand", "ActuatorStatus",
                                                          "ControllerHeartbeat")}
        for _, arb_id, _ in frames:
            key = names.get(arb_id, hex(arb_id))
            seen[key] = seen.get(key, 0) + 1 / elapsed
    return {
        "live_monitor": ("with page" if page is not None else "without a page (--page none)" if args.page == "none"
                         else "without a page (no chromium)") if live_monitor else "",
        "bus": bus, "rate_hz": rate_hz, "realtime_setup": _setup_lines(workdir), "duration_s": elapsed, "exit_codes": codes, "ticks": int(err.size),
        "period_error_us": {"p50": pct(err, 50) * 1e6, "p99": pct(err, 99) * 1e6, "max": float(err.max()) * 1e6},
        "overruns": int(over.sum()), "overrun_share": float(over.mean()), "missed_periods": int(missed.sum()),
        "fresh_share": float(fresh.mean()) if fresh.size else float("nan"),
        "phase_error_us": {"n": int(phase.size), "p1": pct(phase, 1) * 1e6, "p50": pct(phase, 50) * 1e6,
                           "p99": pct(phase, 99) * 1e6},
        "compute_us": {"p50": pct(trace["compute_s"][in_window], 50) * 1e6, "p99": pct(trace["compute_s"][in_window], 99) * 1e6},
        "latency_us": {"n": int(lat.size), "p50": pct(lat, 50) * 1e6, "p99": pct(lat, 99) * 1e6,
                       "max": float(lat.max()) * 1e6 if lat.size else float("nan")},
        "monitor_latency_us": {"n": int(lat_monitor.size), "p50": pct(lat_monitor, 50) * 1e6,
                               "p99": pct(lat_monitor, 99) * 1e6},
        "frames_per_s": sent, "frames_per_s_seen": dict(sorted(seen.items())),
        "cpu_pct": {k: 100.0 * v for k, v in cpu.items()},
        "cpu_split": split, "pinned": bool(args.pin),
    }


def _setup_lines(workdir: Path) -> dict[str, list[str]]:
    """What --realtime-setup did in each daemon, from their logs."""
    out: dict[str, list[str]] = {}
    for name in ("controller", "firmware"):
        path = workdir / f"{name}.log"
        lines = path.read_text(errors="replace").splitlines() if path.exists() else []
        out[name] = [ln.split("detail=", 1)[1].strip('"') for ln in lines if "event=realtime_setup" in ln]
    return out


def reference_step_us(n: int = 2000, sleep_s: float = 0.0) -> float:
    """This machine's speed now: one in-process decode + control step + encode [us, median].

    The same work the controller does per tick, on a virtual bus: back to back (hot), or
    each after sleeping ``sleep_s`` as a loop's tick does. A figure to read the loop's
    compute times against (a busy host shows up here too); the ratio of the two is what
    a wake-up from idle costs on this machine (on a VM it can double the work's time).
    The law is ``lqr`` whatever the default, so the figure compares across versions.
    """
    import can

    from controller.config import load_config
    from controller.core import ControlCore
    from controller.daemon import ControllerLink

    tx = Codec()
    signals = {name: 0 for name in tx.signal_names("SensorFrame")}
    frames = [tx.encode("SensorFrame", {**signals, "PlantStep": k & 0xFFFF}, saturate=True) for k in range(n)]
    core = ControlCore.from_config(load_config(None, environ={}, flags={"rate_hz": 1000.0, "law": "lqr"}))
    times = []
    with can.Bus(interface="virtual", channel="bench-loop-reference") as bus:
        link = ControllerLink(bus)
        link.start()
        for msg in frames:
            if sleep_s:
                time.sleep(sleep_s)
            t = time.perf_counter()
            link._handle(msg)
            now = time.monotonic()
            link.send_command(core.step(link.inputs(now), now))
            times.append(time.perf_counter() - t)
    return float(np.median(times)) * 1e6


_RT_RUNTIME = Path("/proc/sys/kernel/sched_rt_runtime_us")


@contextlib.contextmanager
def rt_throttle_off(wanted: bool):
    """Within the block, no real-time throttling (when ``wanted``); the old value is restored."""
    if not wanted:
        yield
        return
    try:
        old = _RT_RUNTIME.read_text().strip()
        _RT_RUNTIME.write_text("-1")
    except OSError as exc:
        raise ConfigError(f"--no-rt-throttle: cannot write {_RT_RUNTIME} ({exc.strerror}); "
                          f"allowed: as root on Linux") from None
    try:
        yield
    finally:
        _RT_RUNTIME.write_text(old)


def _rt_throttle() -> str:
    """The kernel's real-time throttling, which stalls SCHED_FIFO tasks when they hog a CPU."""
    try:
        runtime = int(_RT_RUNTIME.read_text())
        period = int(_RT_RUNTIME.with_name("sched_rt_period_us").read_text())
    except (OSError, ValueError):
        return "real-time throttling unknown"
    if runtime < 0:
        return "real-time throttling off"
    return (f"real-time throttling {runtime} of every {period} us (SCHED_FIFO tasks that take a CPU beyond it "
            f"stall up to {(period - runtime) / 1e3:g} ms)")


def verdict(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def print_result(r: dict) -> None:
    pe, lat = r["period_error_us"], r["latency_us"]
    head = f"== {r['bus']} {r['rate_hz']:g} Hz"
    if r["live_monitor"]:
        head += f" with sbds-monitor {r['live_monitor']}"
    print(f"{head}: {r['ticks']} ticks over {r['duration_s']:.1f} s; exit codes {r['exit_codes']}")
    target = r["rate_hz"] >= 1000
    p99_note = f" [target <= {P99_TARGET_S * 1e6:.0f}: {verdict(pe['p99'] <= P99_TARGET_S * 1e6)}]" if target else ""
    ov_note = f" [target <= 0.1 %: {verdict(r['overrun_share'] <= OVERRUN_TARGET)}]" if target else ""
    print(f"{head}: period error p50 {pe['p50']:.1f} us, p99 {pe['p99']:.1f} us{p99_note}, max {pe['max']:.1f} us")
    print(f"{head}: overruns {r['overruns']} ({r['overrun_share'] * 100:.3f} %){ov_note}, missed periods "
          f"{r['missed_periods']}; step compute p50 {r['compute_us']['p50']:.0f} us p99 {r['compute_us']['p99']:.0f} us")
    print(f"{head}: sensor-to-command latency at the ECU p50 {lat['p50']:.0f} us, p99 {lat['p99']:.0f} us, "
          f"max {lat['max']:.0f} us over {lat['n']} samples answered "
          f"[target p99 <= 1000: {verdict(lat['p99'] <= LATENCY_P99_TARGET_S * 1e6)}]")
    mon = r["monitor_latency_us"]
    if mon["n"]:
        print(f"{head}: ... from the monitor's bus stamps p50 {mon['p50']:.0f} us, p99 {mon['p99']:.0f} us "
              f"over {mon['n']} commands")
    print(f"{head}: frames/s sent " + ", ".join(f"{k} {v:.0f}" for k, v in r["frames_per_s"].items()))
    if r["frames_per_s_seen"]:
        print(f"{head}: frames/s seen by the monitor " + ", ".join(
            f"{k} {v:.0f}" for k, v in r["frames_per_s_seen"].items())
              + f" (total {sum(r['frames_per_s_seen'].values()):.0f})")
    ph = r["phase_error_us"]
    lock = (f"phase lock error p1 {ph['p1']:.0f} / p50 {ph['p50']:.0f} / p99 {ph['p99']:.0f} us over {ph['n']} ticks"
            if ph["n"] else "phase lock off")
    print(f"{head}: ticks with a fresh sample {r['fresh_share'] * 100:.1f} %; {lock}")
    for name, lines in r["realtime_setup"].items():
        print(f"{head}: {name} real-time setup: {'; '.join(lines) if lines else 'none'}")
    print(f"{head}: CPU % of one core " + ", ".join(f"{k} {v:.0f}" for k, v in r["cpu_pct"].items())
          + (" (pinned: the firmware's threads on one CPU, the controller's and bridge's on the other; "
             "the rest, spinners included, on either)" if r.get("pinned") else ""))
    for name, sp in r["cpu_split"].items():
        print(f"{head}: {name} CPU split: user {100 * sp['user_s']:.1f} %, system {100 * sp['system_s']:.1f} %; "
              f"main thread {100 * sp['main_thread_s']:.1f} %, the other {sp['threads'] - 1:.0f} threads "
              f"{100 * (sp['threads_s'] - sp['main_thread_s']):.1f} %; context switches per s: voluntary "
              f"{sp['voluntary_switches']:.0f}, involuntary {sp['involuntary_switches']:.0f}")


def print_monitor_cost(without: dict, with_monitor: dict) -> None:
    """One line: what attaching sbds-monitor changed, back to back (read against the
    run-to-run noise of the same figures)."""
    a, b = without, with_monitor
    print(f"== monitor cost {a['bus']} {a['rate_hz']:g} Hz ({b['live_monitor']}): period error p99 "
          f"{a['period_error_us']['p99']:.1f} -> {b['period_error_us']['p99']:.1f} us, latency p99 "
          f"{a['latency_us']['p99']:.0f} -> {b['latency_us']['p99']:.0f} us, overruns {a['overruns']} -> "
          f"{b['overruns']}; monitor CPU {b['cpu_pct'].get('live_monitor', float('nan')):.0f} % of a core"
          + (f", page {b['cpu_pct']['chromium (page)']:.0f} %" if "chromium (page)" in b["cpu_pct"] else ""))


#: The figures the monitor's cost is judged on (issue 16): (label, result key, statistic).
MONITOR_COST_FIGURES = (("period error p99", "period_error_us", "p99"), ("latency p99", "latency_us", "p99"),
                        ("latency p50", "latency_us", "p50"))


def print_monitor_summary(pairs: Sequence[tuple[dict, dict]]) -> None:
    """Over back-to-back pairs: each figure's median and range without and with the
    monitor. "within noise" when the median with it lies inside the range of the runs
    without it (this machine's run-to-run spread, measured in the same minutes)."""
    head = f"== monitor cost over {len(pairs)} pairs {pairs[0][0]['bus']} {pairs[0][0]['rate_hz']:g} Hz " \
           f"({pairs[0][1]['live_monitor']})"
    for label, key, stat in MONITOR_COST_FIGURES:
        without = [a[key][stat] for a, _ in pairs]
        with_monitor = [b[key][stat] for _, b in pairs]
        inside = min(without) <= statistics.median(with_monitor) <= max(without)
        print(f"{head}: {label} without median {statistics.median(without):.1f} us "
              f"(range {min(without):.1f}-{max(without):.1f}), with median {statistics.median(with_monitor):.1f} us "
              f"(range {min(with_monitor):.1f}-{max(with_monitor):.1f}): "
              f"{'within noise' if inside else 'OUTSIDE the spread without it'}")


def _body(args: argparse.Namespace) -> int:
    wanted = rates(args.rates)
    if not 1 <= args.duration_s <= 3600:
        raise ConfigError(f"--duration-s {args.duration_s}; allowed: 1..3600 s")
    if not 0.0 <= args.preview_s <= MAX_LAW_PREVIEW_S:
        raise ConfigError(f"--preview-s {args.preview_s}; allowed: 0 (none) .. {MAX_LAW_PREVIEW_S:g} s (a law's)")
    if args.preview_s and args.law and args.law not in PREVIEW_LAWS:
        raise ConfigError(f"--preview-s with --law {args.law}; allowed: a law that takes a preview "
                          f"({', '.join(PREVIEW_LAWS)})", key="--law")
    if not 1 <= args.pairs <= 20 or args.pairs > 1 and not args.live_monitor:
        raise ConfigError(f"--pairs {args.pairs}; allowed: 1..20, more than 1 only with --live-monitor")
    if args.pin and len(os.sched_getaffinity(0)) < 2:
        raise ConfigError(f"--pin with {len(os.sched_getaffinity(0))} CPU; allowed: two CPUs or more", key="--pin")
    extra = parse_set_flags(args.set)
    own = [key for key in extra if key in ("law", "rate_hz", "clock") or key.endswith(".preview_s")]
    if own:
        raise ConfigError(f"{own[0]} is this benchmark's own; allowed: --law, --rates, --preview-s for it",
                          key="--set")
    # The flags as run_one hands them to the controller: a bad key or value is told before any HIL starts.
    load_config(None, environ={}, flags={**extra, **law_flags(args)})
    logging.basicConfig(level=logging.ERROR)
    os.environ["SBDS_BRIDGE_SERVER"] = args.bridge_server
    print(f"bench_loop: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f} at start; "
          f"bridge server {args.bridge_server}; {_rt_throttle()}")
    hot, slept = reference_step_us(), reference_step_us(1000, 1e-3)
    with IdlePoll() as poll:
        polled = reference_step_us(1000, 1e-3) if poll.reason is None else math.nan
    print(f"bench_loop: reference (this machine now): decode + control step + encode in one process, hot, "
          f"{hot:.0f} us median; after sleeping 1 ms each, {slept:.0f} us ({polled:.0f} us with idle polling)")
    results = []
    with contextlib.ExitStack() as stack:
        if args.idle_poll == "on":
            poll = stack.enter_context(IdlePoll())
            print(f"bench_loop: {poll.describe()}")
        else:
            print("bench_loop: idle poll off (--idle-poll off)")
        stack.enter_context(rt_throttle_off(args.no_rt_throttle))
        if args.no_rt_throttle:
            print(f"bench_loop: for this run {_rt_throttle()} (restored at the end)")
        root = Path(args.workdir) if args.workdir else Path(stack.enter_context(tempfile.TemporaryDirectory()))
        for bus in fk.bench_buses(args.bus):
            with fk.bench_bus(bus, 0 if args.no_realtime_setup else BRIDGE_FIFO_PRIORITY) as (choice, bridge):
                for rate_hz in wanted:
                    pairs = []
                    for k in range(args.pairs):
                        tag = f"{bus}-{rate_hz:g}" + (f"-{k + 1}" if args.pairs > 1 else "")
                        r = run_one(bus, choice, bridge, rate_hz, root / tag, args)
                        print_result(r)
                        results.append(r)
                        if args.live_monitor:
                            m = run_one(bus, choice, bridge, rate_hz, root / f"{tag}-monitor", args, True)
                            print_result(m)
                            results.append(m)
                            print_monitor_cost(r, m)
                            pairs.append((r, m))
                    if len(pairs) >= 3:
                        print_monitor_summary(pairs)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: ``python scripts/bench_loop.py``."""
    return run_main(_body, build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
