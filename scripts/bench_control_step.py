#!/usr/bin/env python3
"""CPU time of one control step per law: ``ControlCore.step`` on synthetic frames, no bus.

What a law adds to the loop's compute (the model-based law: its observer and its gain),
beside what the real-time benchmark (``scripts/bench_loop.py``) measures across processes.
Per law: the best batch (the hot step, as on a quiet machine) and the median batch of
``--batch`` consecutive steps over ``--steps`` steps, in microseconds per step.

    python scripts/bench_control_step.py [--laws skyhook,lqr] [--rate-hz 1000] [--steps 20000] [--batch 50]
        [--preview-s 0.1] [--set laws.mpc.horizon_s=0.3]

A law that takes a road preview (lqr, mpc) runs without one; with ``--preview-s`` it also
runs with that preview, its samples bringing the road height that far ahead (the
RoadPreview of a rig that sends one).
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controller.config import load_config  # noqa: E402
from controller.core import ControlCore, StepInputs  # noqa: E402
from controller.daemon import parse_set_flags  # noqa: E402
from controller.estimator import SensorSample  # noqa: E402
from controller.laws import LAW_NAMES, MAX_LAW_PREVIEW_S, PREVIEW_LAWS, preview_flags  # noqa: E402
from controller.modes import ActuatorStatus  # noqa: E402
from protocols.errors import ConfigError  # noqa: E402
from runtime.cli import ArgumentParser, add_debug_argument, run_main  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="bench_control_step.py", description=__doc__.splitlines()[0])
    p.add_argument("--laws", default=",".join(LAW_NAMES), help="comma-separated laws (default all)")
    p.add_argument("--rate-hz", type=float, default=1000.0, help="control rate (default 1000)")
    p.add_argument("--steps", type=int, default=20_000, help="steps per law (default 20000)")
    p.add_argument("--batch", type=int, default=50, help="steps per timed batch (default 50)")
    p.add_argument("--preview-s", type=float, default=0.0,
                   help="also the laws that take a preview with this much of the road ahead [s]")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a controller config value for every law (repeatable; e.g. laws.mpc.horizon_s=0.3)")
    add_debug_argument(p)
    return p


def frames(n: int, period_s: float, preview_s: float = 0.0) -> list[StepInputs]:
    """A body bouncing at 1.5 Hz and a wheel at 11 Hz, with their AbsorberFrame (and with
    ``preview_s`` a road rising 0.1 m/s, that far ahead)."""
    status = ActuatorStatus(1, 0.5)
    out = []
    for k in range(n):
        t = k * period_s
        travel = 0.02 * math.sin(2 * math.pi * 1.5 * t) + 0.004 * math.sin(2 * math.pi * 11.0 * t)
        speed = 120.0 * (0.19 * math.cos(2 * math.pi * 1.5 * t) + 0.18 * math.cos(2 * math.pi * 11.0 * t))
        ahead = (0.1 * (t + preview_s), preview_s) if preview_s else (None, None)
        out.append(StepInputs(SensorSample(-1.8 * math.sin(2 * math.pi * 1.5 * t), travel, speed, False, k & 0xFFFF,
                                           2.5 * 0.7 * travel, *ahead), actuator=status))
    return out


def _body(args: argparse.Namespace) -> int:
    laws = [x.strip() for x in args.laws.split(",") if x.strip()]
    unknown = [x for x in laws if x not in LAW_NAMES]
    if unknown or not laws:
        raise ConfigError(f"--laws: unknown {unknown[0] if unknown else '(none given)'!r}; allowed: "
                          f"{', '.join(LAW_NAMES)}")
    if not 10 <= args.steps <= 10_000_000 or not 1 <= args.batch <= args.steps:
        raise ConfigError("--steps must be 10..1e7 and --batch 1..steps")
    if not 0.0 <= args.preview_s <= MAX_LAW_PREVIEW_S:
        raise ConfigError(f"--preview-s {args.preview_s:g}; allowed: 0 (none) .. {MAX_LAW_PREVIEW_S:g} s (a law's)")
    if args.preview_s and not set(laws) & set(PREVIEW_LAWS):
        raise ConfigError(f"--preview-s {args.preview_s:g} with --laws {args.laws}; allowed: laws that include one "
                          f"that takes a preview ({', '.join(PREVIEW_LAWS)})")
    extra = parse_set_flags(args.set)
    own = [key for key in extra if key in ("law", "rate_hz") or key.endswith(".preview_s")]
    if own:
        raise ConfigError(f"{own[0]} is this benchmark's own; allowed: --laws, --rate-hz, --preview-s for it",
                          key="--set")
    runs = [(law, law, 0.0) for law in laws]
    if args.preview_s:
        runs += [(f"{law}+preview{args.preview_s:g}s", law, args.preview_s) for law in laws if law in PREVIEW_LAWS]
    # Every run's config first: a bad key or value is told before any law runs.
    configs = [load_config(None, environ={}, flags={"law": law, "rate_hz": args.rate_hz, **extra,
                                                    **preview_flags(law, preview_s)}) for _, law, preview_s in runs]
    print(f"control step, {args.rate_hz:g} Hz, {args.steps} steps in batches of {args.batch} [us per step]")
    for (label, _, preview_s), config in zip(runs, configs, strict=True):
        core = ControlCore.from_config(config)
        inputs = frames(args.steps, core.period_s, preview_s)
        batches = []
        for b in range(0, args.steps - args.batch + 1, args.batch):
            t0 = time.perf_counter()
            for k in range(b, b + args.batch):
                core.step(inputs[k], k * core.period_s)
            batches.append((time.perf_counter() - t0) / args.batch)
        print(f"  {label:18s} best {min(batches) * 1e6:7.1f}   median {statistics.median(batches) * 1e6:7.1f}",
              flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: ``python scripts/bench_control_step.py``."""
    return run_main(_body, build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
