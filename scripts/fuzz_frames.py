#!/usr/bin/env python3
"""Fuzz the frame codec: 1e5+ random frames on every DBC ID and on random IDs.

Interleaves a genuine stream of every message (so the receivers are VALID and a forged
frame could be applied) with random frames: random data on each DBC ID, random standard
and extended IDs, random lengths, error, remote and FD frames. Prints the counts and the
resident memory before and after; exits 1 when anything raised or a frame that fails the
E2E check (or the DBC range) was applied.

    python scripts/fuzz_frames.py [--frames 200000] [--seed 1]
"""

from __future__ import annotations

import argparse
import random
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import can  # noqa: E402

from protocols.can_codec import HEADER_SIGNALS, Codec, load_database
from protocols.e2e import crc_ok  # noqa: E402
from protocols.value_tables import ENUM_SIGNALS  # noqa: E402
from runtime.cli import ArgumentParser, add_debug_argument, run_main  # noqa: E402


def rss_kib() -> int:
    """Resident set size of this process (KiB), from /proc; 0 where there is none."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def genuine_signals(name: str, rng: random.Random) -> dict[str, Any]:
    """Random in-range values for every application signal of ``name``."""
    out: dict[str, Any] = {}
    for sig in load_database().get_message_by_name(name).signals:
        if sig.name in HEADER_SIGNALS:
            continue
        if sig.name in ENUM_SIGNALS:
            out[sig.name] = rng.choice(list(ENUM_SIGNALS[sig.name]))
        elif sig.scale == 1:
            out[sig.name] = rng.randint(int(sig.minimum), int(sig.maximum))
        else:
            out[sig.name] = rng.uniform(sig.minimum, sig.maximum)
    return out


def random_frame(rng: random.Random, dbc_ids: list[int]) -> can.Message:
    """One hostile frame."""
    kind = rng.random()
    if kind < 0.6:  # random payload on a DBC ID, mostly the right length
        length = 8 if rng.random() < 0.8 else rng.randint(0, 8)
        return can.Message(arbitration_id=rng.choice(dbc_ids), is_extended_id=False, data=rng.randbytes(length))
    if kind < 0.8:
        return can.Message(arbitration_id=rng.randint(0, 0x7FF), is_extended_id=False,
                           data=rng.randbytes(rng.randint(0, 8)))
    if kind < 0.9:
        return can.Message(arbitration_id=rng.randint(0, 0x1FFFFFFF), is_extended_id=True,
                           data=rng.randbytes(rng.randint(0, 8)))
    if kind < 0.95:
        return can.Message(arbitration_id=rng.choice(dbc_ids), is_extended_id=False, is_error_frame=True,
                           data=rng.randbytes(8))
    if kind < 0.975:
        return can.Message(arbitration_id=rng.choice(dbc_ids), is_extended_id=False, is_remote_frame=True, dlc=8)
    return can.Message(arbitration_id=rng.choice(dbc_ids), is_extended_id=False, is_fd=True,
                       data=rng.randbytes(rng.choice([12, 16, 32, 64])))


def fuzz(frames: int, seed: int, genuine_per_random: int = 4) -> dict[str, int]:
    """Run the fuzz; return the counts (see the module docstring)."""
    rng = random.Random(seed)
    tx, rx = Codec(), Codec()
    db = load_database()
    dbc_ids = [m.frame_id for m in db.messages]
    names = list(tx.names)
    counts = {"frames": 0, "exceptions": 0, "applied_bad": 0, "applied_forged": 0, "applied_genuine": 0,
              "genuine": frames * genuine_per_random}
    rss_before = rss_kib()
    for i in range(frames):
        for j in range(genuine_per_random):
            name = names[(i * genuine_per_random + j) % len(names)]
            genuine = tx.encode(name, genuine_signals(name, rng))
            counts["applied_genuine"] += bool((v := rx.decode(genuine)) and v.usable)
        frame = random_frame(rng, dbc_ids)
        counts["frames"] += 1
        try:
            verdict = rx.decode(frame)
        except Exception:  # the point of the exercise: count, never stop
            counts["exceptions"] += 1
            continue
        if verdict is None or not verdict.usable:
            continue
        counts["applied_forged"] += 1  # authentic-looking by chance (1/256 CRC hits)
        message = db.get_message_by_frame_id(frame.arbitration_id)
        in_range = all(s.minimum <= verdict.signals[s.name] <= s.maximum
                       for s in message.signals if s.name in verdict.signals)
        if frame.is_error_frame or not crc_ok(frame.data, rx.data_id(verdict.name)) or not in_range:
            counts["applied_bad"] += 1
    counts["rss_before_kib"] = rss_before
    counts["rss_after_kib"] = rss_kib()
    counts.update({f"codec_{k}": v for k, v in sorted(rx.counters.items())})
    return counts


def main(argv: list[str] | None = None) -> int:
    """Command line: ``--frames N --seed S``; exit 1 on any exception or bad application."""
    parser = ArgumentParser(prog="fuzz_frames.py", description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200_000, help="random frames (default 200000)")
    parser.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    parser.add_argument("--genuine-per-random", type=int, default=4,
                        help="genuine frames between two random ones, keeping streams VALID (default 4)")
    add_debug_argument(parser)

    def body(args: argparse.Namespace) -> int:
        counts = fuzz(args.frames, args.seed, args.genuine_per_random)
        for key, value in counts.items():
            print(f"{key}={value}")
        return 0 if counts["exceptions"] == 0 and counts["applied_bad"] == 0 else 1

    return run_main(body, parser, argv)


if __name__ == "__main__":
    import logging
    logging.basicConfig(level=logging.ERROR)  # the codec's rate-limited warnings are not the output
    sys.exit(main())
