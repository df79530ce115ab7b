"""Kill a recording process at random moments and read back what it left (RELIABILITY test 7).

Each run starts a child that appends records of varying size (up to 32 KiB) and prints
each index after appending it; the parent SIGKILLs it once a randomly drawn index has been
printed, then reads the file. Half the runs append flat out; the other half append small
records at random intervals with occasional pauses longer than the flush interval, so the
records sit in the writer's buffer and only the flush-when-due rule and the background
flush thread get them to the OS. The child acknowledges each record (its index and
append time) once ``append`` returned. A run passes when every recovered record is
complete and intact, in order from 0, the only damage is a torn tail, and no acknowledged
record older than one flush interval at the kill is lost (RELIABILITY.md: a killed
recorder loses at most the last flush interval), with ``--margin-s`` of scheduling slack.

``--fake-clock``: the child's writer runs on a fake clock (tests/clocks.py) that only its
appends and pauses move, without the background thread; then the bound holds exactly,
with no slack, against the newest acknowledged append: what the suite runs (10 kills),
deterministic on a loaded machine. The default, the real clock, is the benchmark (50).

Usage::

    python scripts/bench_recorder_kill.py [--runs 50] [--flush-interval-s 0.1] [--seed 0] [--fake-clock]

Prints one line per run and a summary; exit code 1 if any run failed.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from protocols.records import RecordWriter, TornTailError, read_records  # noqa: E402
from runtime.cli import ArgumentParser, add_debug_argument, run_main  # noqa: E402
from tests.clocks import FakeClock  # noqa: E402

MAX_SAMPLES_PER_RECORD = 4096
#: Paced runs write records small enough to stay in the writer's 8 KiB buffer.
PACED_MAX_SAMPLES = 64
#: Chance, per paced append, of a pause longer than the flush interval.
PAUSE_PROBABILITY = 0.02
#: Fake clock: time between two flat-out appends, drawn up to this [s] (the real clock
#: needs none: appends take what they take).
FAKE_BURST_STEP_S = 0.002
#: Fake clock: gap between two paced appends, drawn up to this share of the flush
#: interval: the records a writer's 8 KiB buffer holds then span many intervals, so a
#: writer that flushed only when its buffer filled would lose records older than the
#: bound at nearly every kill.
FAKE_PACED_STEP_SHARE = 1.0
#: Real clock: gap between two paced appends, drawn up to this [s].
PACED_STEP_S = 0.005
DEFAULT_MAX_TARGET_RECORDS = 500
DEFAULT_MARGIN_S = 0.05


def expected_samples(index: int, paced: bool) -> np.ndarray:
    """The array record ``index`` carries (sizes vary so kills land inside large writes)."""
    n = (index * 7919) % (PACED_MAX_SAMPLES if paced else MAX_SAMPLES_PER_RECORD)
    return np.arange(n, dtype=np.float64) + index


def child_main(path: str, flush_interval_s: float, seed: int, paced: bool, fake_clock: bool = False) -> None:
    """Append records to ``path`` until killed; acknowledge each (``index t_s``) once appended.

    With ``fake_clock`` the writer's clock moves only by the appends' drawn durations and
    the pauses, and its background flush thread is off: the flush-when-due rule alone.
    """
    rng = random.Random(seed)
    fake = FakeClock(0.0) if fake_clock else None
    clock = fake if fake is not None else time.monotonic
    pause = fake.work if fake is not None else time.sleep
    with RecordWriter(path, flush_interval_s=flush_interval_s, clock=clock, background_flush=fake is None) as writer:
        print(f"ready {clock()!r}", flush=True)
        index = 0
        while True:
            t_s = clock()
            writer.append({"i": index, "t_s": t_s, "x": expected_samples(index, paced)})
            print(index, repr(t_s), flush=True)
            index += 1
            if paced:
                long_pause = rng.random() < PAUSE_PROBABILITY
                step = FAKE_PACED_STEP_SHARE * flush_interval_s if fake is not None else PACED_STEP_S
                pause(rng.uniform(1.5, 3.0) * flush_interval_s if long_pause else rng.uniform(0, step))
            elif fake is not None:
                fake.work(rng.uniform(0.0, FAKE_BURST_STEP_S))


@dataclasses.dataclass(frozen=True)
class TrialResult:
    """What one kill left behind.

    Attributes
    ----------
    paced : bool
        The child appended small records at random intervals (else flat out).
    target_index : int
        The child was killed once it had printed this index (-1: right after start-up).
    appended_at_least : int
        Records the child acknowledged before the kill (its last printed index + 1).
    recovered : int
        Complete records read back.
    lost_acknowledged : int
        Acknowledged records not read back.
    oldest_lost_age_s : float
        Age of the oldest of those at the kill, on the writer's clock: the kill time minus
        its append time (fake clock: the newest acknowledged append time minus it); 0 when
        none was lost. At most the flush interval for a writer that keeps its promise.
    torn_tail : bool
        The file ended inside a record.
    intact : bool
        Every recovered record is the one written at its position, and any damage is a torn tail.
    loss_window_s : float
        Kill time minus the append time of the last recovered record (or of start-up).
    problem : str
        Why ``intact`` is False, else empty.
    """

    paced: bool
    target_index: int
    appended_at_least: int
    recovered: int
    torn_tail: bool
    intact: bool
    loss_window_s: float
    lost_acknowledged: int = 0
    oldest_lost_age_s: float = 0.0
    fake_clock: bool = False
    problem: str = ""


def run_trial(path: Path, rng: random.Random, *, flush_interval_s: float = 0.1,
              max_target_records: int = DEFAULT_MAX_TARGET_RECORDS, fake_clock: bool = False) -> TrialResult:
    """Start a recording child, SIGKILL it at a random record, check what the file holds.

    Raises
    ------
    RuntimeError
        The child ended on its own (its stderr is in the message).
    """
    paced = rng.random() < 0.5
    target = rng.randint(-1, max_target_records // 10 if paced else max_target_records)
    command = [sys.executable, __file__, "--child", str(path), "--flush-interval-s", repr(flush_interval_s),
               "--seed", str(rng.getrandbits(32))] + (["--paced"] if paced else []) \
        + (["--fake-clock"] if fake_clock else [])
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    acked: list[float] = []  # append time of each acknowledged record, by index
    try:
        assert proc.stdout is not None
        ready = proc.stdout.readline().split()
        if not ready or ready[0] != b"ready":
            raise RuntimeError(f"recorder child failed to start: {proc.communicate()[1].decode()[-500:]}")
        start_s = float(ready[1])
        while len(acked) <= target:
            line = proc.stdout.readline()
            if not line:
                raise RuntimeError(f"recorder child ended: {proc.communicate()[1].decode()[-500:]}")
            acked.append(float(line.split()[1]))
        kill_s = time.monotonic()
        os.kill(proc.pid, signal.SIGKILL)
        # Acknowledgements still in the pipe were appended before the kill too (read through
        # the buffered reader: communicate() would skip what it already holds).
        rest = proc.stdout.read().splitlines()
    finally:
        proc.kill()
        proc.communicate()
    # A line torn by the kill is no acknowledgement.
    acked += [float(parts[1]) for parts in (line.split() for line in rest) if len(parts) == 2]
    appended = len(acked)
    result = read_records(path)
    problem = ""
    if result.error is not None and not isinstance(result.error, TornTailError):
        problem = f"unexpected damage: {result.error}"
    for k, record in enumerate(result.records):
        if record["i"] != k or not np.array_equal(record["x"], expected_samples(k, paced)):
            problem = f"record {k} is not the one written"
            break
    last_s = result.records[-1]["t_s"] if result.records else start_s
    lost = acked[len(result.records):]
    # The kill's time on the writer's clock: the fake one stands at the newest append seen.
    reference_s = max(acked[-1] if acked else start_s, last_s) if fake_clock else kill_s
    return TrialResult(paced=paced, target_index=target, appended_at_least=appended, recovered=len(result.records),
                       torn_tail=isinstance(result.error, TornTailError), intact=not problem,
                       loss_window_s=reference_s - last_s,
                       lost_acknowledged=len(lost), oldest_lost_age_s=reference_s - lost[0] if lost else 0.0,
                       fake_clock=fake_clock, problem=problem)


def within_flush_bound(r: TrialResult, flush_interval_s: float, margin_s: float) -> bool:
    """Whether no acknowledged record older than a flush interval was lost: strictly on the
    fake clock (the rule is exact there), with ``margin_s`` of scheduling slack on the real one."""
    if r.fake_clock:
        return r.oldest_lost_age_s < flush_interval_s
    return r.oldest_lost_age_s <= flush_interval_s + margin_s


def _parser() -> ArgumentParser:
    parser = ArgumentParser(prog="bench_recorder_kill", description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=50, help="kills to perform (default 50)")
    parser.add_argument("--flush-interval-s", type=float, default=0.1, help="recorder flush interval")
    parser.add_argument("--margin-s", type=float, default=DEFAULT_MARGIN_S,
                        help="scheduling slack allowed beyond the flush interval")
    parser.add_argument("--max-target-records", type=int, default=DEFAULT_MAX_TARGET_RECORDS)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--fake-clock", action="store_true",
                        help="the writer on a fake clock moved only by the appends (the suite's deterministic form)")
    parser.add_argument("--child", metavar="PATH", help=argparse.SUPPRESS)  # internal: be the child
    parser.add_argument("--paced", action="store_true", help=argparse.SUPPRESS)
    add_debug_argument(parser)
    return parser


def _body(args: argparse.Namespace) -> int:
    if args.child:
        child_main(args.child, args.flush_interval_s, args.seed, args.paced, args.fake_clock)
        return 0
    rng = random.Random(args.seed)
    results: list[TrialResult] = []
    bound_s = args.flush_interval_s + (0.0 if args.fake_clock else args.margin_s)
    with tempfile.TemporaryDirectory(prefix="sbds-kill-") as tmp:
        for run in range(args.runs):
            r = run_trial(Path(tmp) / f"run{run:03d}.rec", rng, flush_interval_s=args.flush_interval_s,
                          max_target_records=args.max_target_records, fake_clock=args.fake_clock)
            results.append(r)
            ok = r.intact and within_flush_bound(r, args.flush_interval_s, args.margin_s)
            verdict = "ok" if ok else f"FAIL {r.problem or 'an acknowledged record older than the bound lost'}"
            print(f"run {run:3d} ({'paced' if r.paced else 'burst'}): killed after {r.appended_at_least:4d} "
                  f"acknowledged, recovered {r.recovered:4d}, torn tail {'yes' if r.torn_tail else 'no '}, "
                  f"lost {r.lost_acknowledged:3d} (oldest {r.oldest_lost_age_s * 1e3:6.1f} ms), "
                  f"loss window {r.loss_window_s * 1e3:6.1f} ms  {verdict}")
    windows_ms = np.array([r.loss_window_s for r in results]) * 1e3
    ages_ms = np.array([r.oldest_lost_age_s for r in results]) * 1e3
    lost = [r.lost_acknowledged for r in results]
    failed = [r for r in results if not r.intact or not within_flush_bound(r, args.flush_interval_s, args.margin_s)]
    clock = "fake clock (appends and pauses only)" if args.fake_clock else "real clock"
    print(f"\n{len(results)} kills, flush interval {args.flush_interval_s * 1e3:.0f} ms, {clock}: "
          f"{sum(r.torn_tail for r in results)} torn tails, all recovered records intact: "
          f"{all(r.intact for r in results)}")
    print(f"acknowledged records lost per kill: max {max(lost)}, mean {np.mean(lost):.1f}; oldest lost one's age "
          f"ms: max {ages_ms.max():.1f} (bound {bound_s * 1e3:.0f}{' exclusive' if args.fake_clock else ''})")
    print(f"loss window ms: min {windows_ms.min():.1f}, mean {windows_ms.mean():.1f}, "
          f"p95 {np.percentile(windows_ms, 95):.1f}, max {windows_ms.max():.1f}")
    print(f"{len(failed)} failed")
    return 1 if failed else 0


def main(argv: Sequence[str] | None = None) -> int:
    """Run the kill benchmark (or, with ``--child``, be the recording child)."""
    return run_main(_body, _parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
