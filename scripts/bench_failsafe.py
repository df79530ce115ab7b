#!/usr/bin/env python3
"""Controller-loss trials against the 60 ms target (RELIABILITY.md tests 1, 2; 6 with --fuzz).

On each bus (the loopback bridge always; SocketCAN vcan0 where it exists, e.g. inside
``scripts/uml-vcan.sh``) one HIL runs (real time; lockstep for socketcan on a single CPU,
see ``--clock``); the firmware keeps running through all trials and only the controller
is replaced:

- kill trials: SIGKILL the active controller; time to PASSIVE = mono(firmware
  ``event=watchdog``) - mono(kill); the actuator must stay PASSIVE (every ActuatorStatus
  from the first latched one on is PASSIVE + latched, no unlatch without a controller);
  a fresh controller is started and the trial ends when the ECU has unlatched and the
  actuator is active again;
- freeze trials: SIGSTOP the active controller for --hold-s, SIGCONT; the trip must fall
  inside the freeze and the unlatch come after SIGCONT, on fresh counters (>= 3 commands).

``--fuzz N`` adds, per bus, a live fuzz of N hostile frames (each failing a check by
construction, tests/faultkit.py): one run with the firmware's npz log for the "nothing
forged applied" verdict, one without (the log grows by design) for the RSS of both daemons.

Prints one line per trial and a summary per bus and kind (min/median/p99/max vs the
target, functional PASS/FAIL, timing PASS/FAIL); exit code 1 if anything failed. A trial
over the target, or failed, leaves its evidence in ``--keep DIR`` (default
out/bench_failsafe), one folder per trial: the trial line with its times, the
firmware's watchdog and unlatch events of the trial (``silent_ms``: how long after the
last sample a command answered the ECU tripped, so a late firmware and a lagging
controller tell apart), the firmware and controller logs, and the monitor's frames.

    python scripts/bench_failsafe.py [--trials 100] [--bus all|remote|socketcan] [--fuzz 100000]
    scripts/uml-vcan.sh python scripts/bench_failsafe.py --trials 100
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import logging
import shutil
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.launch import BusChoice, Hil  # noqa: E402
from runtime.cli import ArgumentParser, add_debug_argument, run_main  # noqa: E402
from tests import faultkit as fk  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="bench_failsafe.py", description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=100, help="kill and freeze trials each (default 100)")
    p.add_argument("--kill-trials", type=int, help="kill trials (default --trials)")
    p.add_argument("--freeze-trials", type=int, help="freeze trials (default --trials)")
    p.add_argument("--bus", choices=("all", "remote", "socketcan"), default="all",
                   help="all: the bridge, and vcan0 where it exists (default)")
    p.add_argument("--clock", choices=("auto", "realtime", "lockstep"), default="auto",
                   help="daemons' clock; auto: real time, lockstep for socketcan on one CPU (user-mode Linux)")
    p.add_argument("--hold-s", type=float, default=fk.FREEZE_HOLD_S, help="SIGSTOP hold [s] (default 0.2)")
    p.add_argument("--target-ms", type=float, default=fk.PASSIVE_TARGET_S * 1e3,
                   help="time-to-PASSIVE target [ms] (default 60)")
    p.add_argument("--npz", action="store_true",
                   help="also keep the firmware's per-step log and check PASSIVE at every plant step "
                        "between trip and unlatch (memory: ~100 MB per minute of plant time)")
    p.add_argument("--fuzz", type=int, default=0, metavar="N", help="also fuzz each bus with N frames (e.g. 100000)")
    p.add_argument("--workdir", help="where the daemons' logs go (default: a temporary directory)")
    p.add_argument("--keep", default="out/bench_failsafe", metavar="DIR",
                   help="where the logs of each trial over the target (or failed) are kept (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="fuzz seed")
    add_debug_argument(p)
    return p


def report(kind: str, bus: str, trials: Sequence[fk.Trial], target_s: float) -> bool:
    """Summary lines of one bus and trial kind; True when all passed and met the target."""
    times = fk.summary(t.time_to_passive_s for t in trials)
    functional = all(t.passed for t in trials)
    timing = times.n == len(trials) and times.max <= target_s
    stayed = sum(t.stayed_passive for t in trials)
    frames = fk.summary(t.frames_to_passive for t in trials if t.frames_to_passive >= 0)
    print(f"== {bus} {kind}: {len(trials)} trials; time to PASSIVE {times.line()} vs target "
          f"{target_s * 1e3:.0f} ms; within target {sum(t.time_to_passive_s <= target_s for t in trials)}"
          f"/{len(trials)}")
    if frames.n:
        print(f"== {bus} {kind}: SensorFrames from the last answered sample to the first latched status "
              f"{frames.line(scale=1.0, unit='frames')}")
    extra = ""
    if kind == "freeze":
        fresh = fk.summary(t.fresh_commands for t in trials)
        extra = (f"; unlatched after SIGCONT on fresh counters {sum(t.fresh_counters for t in trials)}"
                 f"/{len(trials)} (commands to unlatch min {fresh.min:.0f} max {fresh.max:.0f})")
    print(f"== {bus} {kind}: never left PASSIVE {stayed}/{len(trials)}{extra}; "
          f"function {'PASS' if functional else 'FAIL'}, timing {'PASS' if timing else 'FAIL'}")
    for t in trials:
        if not t.passed:
            print(f"   failed: {t.line()}")
    return functional and timing


def npz_check(path: Path, spans: Sequence[tuple[float, float]]) -> bool:
    log = dict(np.load(path))
    bad = 0
    for start, end in spans:
        steps, not_passive = fk.passive_between(log, start, end)
        bad += not_passive or not steps
    print(f"   npz: {len(spans)} trip-to-unlatch stretches, {bad} with a non-PASSIVE step "
          f"{'PASS' if not bad else 'FAIL'}")
    return not bad


def keep_evidence(keep: Path, label: str, trial: fk.Trial, hil: Hil, watch: fk.BusWatch, fw_log: fk.LogTail) -> Path:
    """Copy what a slow or failed trial leaves (see the module docstring) to ``keep/label``."""
    out = keep / label
    out.mkdir(parents=True, exist_ok=True)
    events = [e for e in fw_log.all("watchdog") + fw_log.all("unlatch") if fk.mono(e) > trial.signal_s - fk.SETTLE_S]
    lines = [trial.line(), f"signal mono {trial.signal_s:.6f}"]
    lines += [" ".join(f"{k}={v}" for k, v in sorted(e.items())) for e in sorted(events, key=fk.mono)]
    (out / "trial.txt").write_text("\n".join(lines) + "\n")
    for child in hil.children.values():
        shutil.copyfile(child.log_path, out / child.log_path.name)
    with (out / "frames.csv").open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["rx_mono_s", "bus_stamp_s", "name", "counter", "sensors_before", "signals"])
        for f in watch.frames:
            writer.writerow([f"{f.rx_s:.6f}", f"{f.bus_s:.6f}", f.name, f.counter, f.sensors_before,
                             " ".join(f"{k}={v}" for k, v in f.signals.items())])
    return out


#: Trials per HIL (and per bridge): a fresh HIL per batch keeps every trial in the same
#: conditions. (The lag that once grew over long sessions was the bridge keeping the queue
#: of each killed controller, fixed in runtime/bus.py; the batches stay as a bound.)
BATCH_TRIALS = 20


def run_trials(bus: str, args: argparse.Namespace, root: Path) -> bool:
    """All kill and freeze trials of one bus, in batches of :data:`BATCH_TRIALS` per HIL."""
    results: dict[str, list[fk.Trial]] = {"kill": [], "freeze": []}
    ok = True
    for kind, total in (("kill", args.kill_trials), ("freeze", args.freeze_trials)):
        for start in range(0, total, BATCH_TRIALS):
            n = min(BATCH_TRIALS, total - start)
            with fk.bench_bus(bus) as (choice, _bridge):
                part, part_ok = run_batch(bus, choice, root / f"{kind}-{start}", args,
                                          n if kind == "kill" else 0, n if kind == "freeze" else 0, start)
            ok &= part_ok
            for k, trials in part.items():
                results[k].extend(trials)
    for kind, trials in results.items():
        if trials:
            ok &= report(kind, bus, trials, args.target_ms / 1e3)
    return ok


def run_batch(bus: str, choice: BusChoice, workdir: Path, args: argparse.Namespace, kills: int, freezes: int,
              offset: int) -> tuple[dict[str, list[fk.Trial]], bool]:
    clock = fk.trial_clock(bus, args.clock)
    fw_args = [*fk.trial_clock(bus, args.clock, "firmware", tight=True), *(["--log-npz", "fw.npz"] if args.npz else [])]
    spans: list[tuple[float, float]] = []
    results: dict[str, list[fk.Trial]] = {"kill": [], "freeze": []}
    t_start = time.monotonic()
    with Hil(workdir, bus=choice, firmware_args=fw_args,
             controller_args=[*fk.trial_clock(bus, args.clock, "controller"), *fk.TOLERANT_CONTROLLER]) as hil:
        print(f"{bus}: HIL up in {time.monotonic() - t_start:.1f} s ({' '.join(hil.bus_args)}, {' '.join(clock)}); "
              f"logs in {workdir}")
        hil.filter_monitor(fk.TRIAL_STREAMS)
        watch = fk.BusWatch(hil.monitor, streams=fk.TRIAL_STREAMS)
        fw_log = fk.LogTail(hil.children["firmware"].log_path)
        target_s = args.target_ms / 1e3

        def keep_if_slow(kind: str, n: int, trial: fk.Trial) -> None:
            if not trial.passed or not trial.time_to_passive_s <= target_s:
                where = keep_evidence(Path(args.keep), f"{bus}-{kind}-{n:03d}", trial, hil, watch, fw_log)
                print(f"   kept: {where}", flush=True)

        for i in range(kills):
            trial = fk.kill_trial(hil, watch, fw_log)
            results["kill"].append(trial)
            keep_if_slow("kill", offset + i + 1, trial)  # before the restart: the dead one's log
            t0 = time.monotonic()
            end = fk.restart_controller(hil, watch, fw_log)
            spans.append((trial.trip_plant_time_s, end))
            print(f"{bus} kill   {offset + i + 1:3d}/{args.kill_trials}: {trial.line()} "
                  f"(back in {time.monotonic() - t0:.2f} s)", flush=True)
            watch.clear()  # a trial looks only at what follows its signal
            fw_log.forget()
        for i in range(freezes):
            trial = fk.freeze_trial(hil, watch, fw_log, hold_s=args.hold_s)
            results["freeze"].append(trial)
            keep_if_slow("freeze", offset + i + 1, trial)
            spans.append((trial.trip_plant_time_s, trial.unlatch_plant_time_s))
            print(f"{bus} freeze {offset + i + 1:3d}/{args.freeze_trials}: {trial.line()}", flush=True)
            watch.clear()
            fw_log.forget()
        codes = hil.stop()
    ok = codes.get("firmware") == 0
    print(f"{bus}: batch exit codes {codes}; {time.monotonic() - t_start:.0f} s")
    if args.npz and spans:
        ok &= npz_check(workdir / "fw.npz", spans)
    return results, ok


def run_fuzz(bus: str, choice: BusChoice, workdir: Path, args: argparse.Namespace) -> bool:
    ok = True
    step = max(1000, args.fuzz // 10)

    def progress(n: int) -> None:
        if n % step == 0:
            print(f"   {n}/{args.fuzz} frames", flush=True)
    clock = fk.trial_clock(bus, args.clock)
    print(f"{bus} fuzz: {args.fuzz} frames, firmware npz log on (verdict), {' '.join(clock)}", flush=True)
    with Hil(workdir / "fuzz", bus=choice, firmware_args=[*fk.trial_clock(bus, args.clock, "firmware", tight=True), "--log-npz",
                                                          "fw.npz"],
             controller_args=[*fk.trial_clock(bus, args.clock, "controller"), *fk.TOLERANT_CONTROLLER]) as hil:
        watch = fk.BusWatch(hil.monitor)
        run = fk.fuzz_run(hil, watch, args.fuzz, seed=args.seed, progress=progress)
        codes = hil.stop()
    verdict = fk.fuzz_verdict(dict(np.load(workdir / "fuzz" / "fw.npz")), watch)
    survived = codes == {"controller": 0, "firmware": 0}
    print(f"{bus} fuzz: {sum(run.sent.values())} frames at {run.rate_per_s:.0f}/s {run.sent}; refused {run.refused}")
    print(f"{bus} fuzz: {verdict.line()}; ECU unlatched in {run.unlatched_share * 100:.0f} % of the statuses "
          f"during the fuzz; exit codes {codes}: {'PASS' if verdict.passed and survived else 'FAIL'}")
    for name in ("firmware", "controller"):
        print(f"   {name} codec {fk.codec_counters(fk.stop_fields(workdir / 'fuzz' / f'{name}.log'))}")
    ok &= verdict.passed and survived
    print(f"{bus} fuzz: {args.fuzz} frames, no npz log (RSS), 1 in 2000 an error frame", flush=True)
    warmup = min(4000, max(1, args.fuzz // 5))
    with Hil(workdir / "fuzz-rss", bus=choice, firmware_args=fk.trial_clock(bus, args.clock, "firmware", tight=True),
             controller_args=[*fk.trial_clock(bus, args.clock, "controller"), *fk.TOLERANT_CONTROLLER]) as hil:
        watch = fk.BusWatch(hil.monitor)
        run = fk.fuzz_run(hil, watch, args.fuzz, seed=args.seed + 1, warmup=warmup, error_share=0.0005,
                          progress=progress)
        codes = hil.stop()
    growth = max(run.rss_after_kib[n] - run.rss_before_kib[n] for n in run.rss_before_kib)
    flat = growth < 4 * 1024 and codes == {"controller": 0, "firmware": 0}
    print(f"{bus} fuzz: {'; '.join(run.rss_lines())} over {args.fuzz} frames at {run.rate_per_s:.0f}/s "
          f"(after {warmup} warm-up); exit codes {codes}: {'PASS' if flat else 'FAIL'} (growth < 4 MiB)")
    return ok and flat


def _body(args: argparse.Namespace) -> int:
    args.kill_trials = args.trials if args.kill_trials is None else args.kill_trials
    args.freeze_trials = args.trials if args.freeze_trials is None else args.freeze_trials
    logging.basicConfig(level=logging.ERROR)  # the monitor codec's rate-limited warnings are not output
    t0 = time.monotonic()
    ok = True
    with contextlib.ExitStack() as stack:
        root = Path(args.workdir) if args.workdir else Path(stack.enter_context(tempfile.TemporaryDirectory()))
        for bus in fk.bench_buses(args.bus):
            if args.kill_trials or args.freeze_trials:
                ok &= run_trials(bus, args, root / bus)
            if args.fuzz:
                with fk.bench_bus(bus) as (choice, _bridge):
                    ok &= run_fuzz(bus, choice, root / bus, args)
    print(f"bench_failsafe: {'PASS' if ok else 'FAIL'} in {time.monotonic() - t0:.0f} s")
    return 0 if ok else 1


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: ``python scripts/bench_failsafe.py``."""
    return run_main(_body, build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
