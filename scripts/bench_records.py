#!/usr/bin/env python3
"""What a test's CAN log costs the bench: recording its frames, reading them back, converting to BLF.

The bench records every frame of a test crash-safe (:class:`bench.recorder.CanLogger`, one
record a frame) and converts the log to BLF after the test (:func:`bench.recorder.can_log_to_blf`),
on the campaign's critical path; the paper campaign logs about 500 000 frames. This times,
per frame, on a synthetic log of ``--frames`` frames shaped like a lockstep test's (its
frame ids in turn, 8-byte payloads, five frames a 2 ms period):

- **decode**: :func:`protocols.records.unpack_payload` of one frame's record;
- **append**: one frame into a :class:`protocols.records.RecordWriter` (what the receive
  thread pays);
- **read**: :func:`protocols.records.read_records` of the whole log;
- **to BLF**: :func:`bench.recorder.can_log_to_blf` of the whole log.

Each figure is the best of ``--rounds`` rounds (CPU time of this thread).

    python scripts/bench_records.py [--frames 33000] [--rounds 5]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import can  # noqa: E402

from bench.recorder import CAN_LOG_FORMAT, _message_record, can_log_to_blf  # noqa: E402
from protocols.errors import ConfigError  # noqa: E402
from protocols.records import FORMAT_VERSION, RecordWriter, pack_payload, read_records, unpack_payload  # noqa: E402
from runtime.cli import ArgumentParser, add_debug_argument, run_main  # noqa: E402

#: Arbitration ids cycled through, as a lockstep period sends them (assumed: the DBC's main frames).
FRAME_IDS = (0x101, 0x102, 0x110, 0x120, 0x130)


def frames(n: int) -> list[can.Message]:
    """``n`` frames of a lockstep test: ids in turn, 8 bytes each, five a 2 ms period."""
    return [can.Message(timestamp=1000.0 + 0.002 * (i // len(FRAME_IDS)), arbitration_id=FRAME_IDS[i % len(FRAME_IDS)],
                        is_extended_id=False, dlc=8, data=bytes((i + j) & 0xFF for j in range(8)), channel="sbds",
                        is_rx=True) for i in range(n)]


def best_us(fn: Callable[[], object], count: int, rounds: int) -> float:
    """Best of ``rounds`` runs of ``fn``, in microseconds of thread CPU per one of ``count``."""
    best = float("inf")
    for _ in range(rounds):
        t0 = time.thread_time()
        fn()
        best = min(best, time.thread_time() - t0)
    return best / count * 1e6


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=33_000,
                   help="frames in the log (default 33 000, about what a 10 s random-road test logs)")
    p.add_argument("--rounds", type=int, default=5, help="rounds per figure, the best kept (default 5)")
    add_debug_argument(p)
    return p


def _main(args: argparse.Namespace) -> int:
    if not 100 <= args.frames <= 10_000_000:
        raise ConfigError(f"--frames {args.frames}; allowed: 100..10000000", key="--frames")
    if not 1 <= args.rounds <= 100:
        raise ConfigError(f"--rounds {args.rounds}; allowed: 1..100", key="--rounds")
    msgs = frames(args.frames)
    records = [_message_record(m) for m in msgs]
    payloads = [pack_payload(r) for r in records]
    header = {"type": "header", "format": CAN_LOG_FORMAT, "version": FORMAT_VERSION, "channel_info": "bench",
              "started_unix_s": 0.0}
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "test.can.partial"

        def append() -> None:
            log.unlink(missing_ok=True)
            with RecordWriter(log, 10.0) as writer:
                writer.append(header)
                for rec in records:
                    writer.append(rec)

        figures = {"decode": best_us(lambda: [unpack_payload(p) for p in payloads], len(payloads), args.rounds),
                   "append": best_us(append, len(records), args.rounds),
                   "read": best_us(lambda: read_records(log), len(records), args.rounds),
                   "to BLF": best_us(lambda: can_log_to_blf(log, Path(tmp) / "test.blf"), len(records), args.rounds)}
    print(f"bench_records: {args.frames} frames, best of {args.rounds} rounds, CPU per frame")
    for name, us in figures.items():
        print(f"  {name:7s} {us:6.2f} us")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(_main, build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
