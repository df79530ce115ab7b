#!/usr/bin/env python3
"""RMS metrics of every control law versus fixed damping, with and without SBDS (issue 4).

Each run is the closed loop in one process (:func:`bench.reference_loop.run_reference_loop`: the
firmware's plant, actuator and sensors and the controller's core exchanging the DBC frames
in lockstep, the reference the CAN loop reproduces exactly) on an ISO 8608 road. The
baseline is the ``fixed`` law at the model's nominal cs (the damping the bench's
with/without-SBDS comparisons use). Printed: RMS of sprung mass acceleration, relative
dynamic load, suspension deflection and inertial force per law, and each law's change
versus fixed in percent (negative = better for all four).

    python scripts/law_metrics.py [--roads D60,E40,F20] [--duration-s 10] [--jobs 2] [--json FILE]
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.reference_loop import run_reference_loop  # noqa: E402
from controller.laws import LAW_NAMES  # noqa: E402
from firmware_sim.physics.parameters import load_parameters  # noqa: E402
from firmware_sim.physics.roads import RoadSpec, generate_road  # noqa: E402
from protocols.errors import ConfigError  # noqa: E402
from runtime.cli import ArgumentParser, add_debug_argument, run_main  # noqa: E402

METRICS = ("sprung_acc", "dynamic_load", "deflection", "inertial_force")
LABELS = {"sprung_acc": "a_s m/s2", "dynamic_load": "dyn load", "deflection": "defl mm", "inertial_force": "F_in N"}
SCALE = {"sprung_acc": 1.0, "dynamic_load": 1.0, "deflection": 1e3, "inertial_force": 1.0}
#: Start of the road left out of the RMS (controller warm-up, filter start) [s].
SETTLE_S = 1.0


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="law_metrics.py", description=__doc__.splitlines()[0])
    p.add_argument("--roads", default="D60,E40,F20", help="CLASS+km/h, comma-separated (default D60,E40,F20)")
    p.add_argument("--laws", default=",".join(LAW_NAMES), help=f"laws (default all: {','.join(LAW_NAMES)})")
    p.add_argument("--duration-s", type=float, default=10.0, help="road length [s] (default 10)")
    p.add_argument("--seed", type=int, default=1, help="road seed")
    p.add_argument("--jobs", type=int, default=2, help="parallel runs (default 2)")
    p.add_argument("--json", metavar="FILE", help="also write the table here")
    add_debug_argument(p)
    return p


def parse_roads(text: str) -> list[tuple[str, float]]:
    out = []
    for item in (x.strip() for x in text.split(",") if x.strip()):
        cls, speed = item[:1].upper(), item[1:]
        try:
            kmh = float(speed)
        except ValueError:
            raise ConfigError(f"--roads item {item!r}: expected CLASS then km/h, e.g. E40; allowed classes A-H") from None
        if cls not in "ABCDEFGH" or not 0 < kmh <= 200:
            raise ConfigError(f"--roads item {item!r}; allowed: class A-H and 0 < km/h <= 200")
        out.append((cls, kmh))
    if not out:
        raise ConfigError("--roads is empty; allowed: e.g. D60,E40,F20")
    return out


def one_run(job: tuple[str, float, str, str, float, int]) -> tuple[tuple[str, float, str, str], dict[str, float], float]:
    cls, kmh, configuration, law, duration_s, seed = job
    t0 = time.perf_counter()
    road = generate_road(RoadSpec(cls, kmh, duration_s, seed=seed))
    flags = {"laws.fixed.c": load_parameters().cs} if law == "fixed" else {}
    result = run_reference_loop(road.zr_m, configuration=configuration, law=law, flags=flags, seed=seed)
    log = result.log
    keep = log["t_s"] >= SETTLE_S
    rms = {m: float(np.sqrt(np.mean(np.square(log[m][keep])))) for m in METRICS}
    return (cls, kmh, configuration, law), rms, time.perf_counter() - t0


def _body(args: argparse.Namespace) -> int:
    roads = parse_roads(args.roads)
    laws = [x.strip() for x in args.laws.split(",") if x.strip()]
    unknown = [x for x in laws if x not in LAW_NAMES]
    if unknown or not laws:
        raise ConfigError(f"--laws: unknown {unknown[0] if unknown else '(none given)'!r}; allowed: "
                          f"{', '.join(LAW_NAMES)}")
    if "fixed" not in laws:
        laws.insert(0, "fixed")
    if not 2 * SETTLE_S < args.duration_s <= 120:
        raise ConfigError(f"--duration-s {args.duration_s}; allowed: {2 * SETTLE_S:g} < s <= 120")
    if not 1 <= args.jobs <= 16:
        raise ConfigError(f"--jobs {args.jobs}; allowed: 1..16")
    jobs = [(c, v, cfg, law, args.duration_s, args.seed) for c, v in roads for cfg in ("sbds", "original")
            for law in laws]
    print(f"law_metrics: {len(jobs)} closed-loop runs of {args.duration_s:g} s ({args.jobs} in parallel); "
          f"fixed = nominal cs {load_parameters().cs:.0f} N*s/m", flush=True)
    t0 = time.perf_counter()
    results: dict[tuple[str, float, str, str], dict[str, float]] = {}
    with concurrent.futures.ProcessPoolExecutor(max_workers=args.jobs) as pool:
        for n, (key, rms, wall) in enumerate(pool.map(one_run, jobs), 1):
            results[key] = rms
            print(f"   [{n}/{len(jobs)}] {key[0]}{key[1]:g} {key[2]:8s} {key[3]:13s} {wall:5.1f} s", flush=True)
    rows = []
    for cls, kmh in roads:
        for cfg in ("sbds", "original"):
            base = results[(cls, kmh, cfg, "fixed")]
            print(f"\n{cls} {kmh:g} km/h, {'with SBDS' if cfg == 'sbds' else 'without SBDS (original)'}: "
                  f"RMS after {SETTLE_S:g} s, and change vs fixed [%]")
            print(f"  {'law':13s}" + "".join(f"{LABELS[m]:>20s}" for m in METRICS))
            for law in laws:
                r = results[(cls, kmh, cfg, law)]
                cells = []
                for m in METRICS:
                    change = 100.0 * (r[m] / base[m] - 1.0) if base[m] > 0 else float("nan")
                    cells.append(f"{r[m] * SCALE[m]:11.4g} ({change:+6.1f})" if law != "fixed"
                                 else f"{r[m] * SCALE[m]:11.4g}         ")
                print(f"  {law:13s}" + "".join(f"{c:>20s}" for c in cells))
                rows.append({"road": cls, "speed_kmh": kmh, "configuration": cfg, "law": law, "rms": r,
                             "change_vs_fixed_pct": {m: 100.0 * (r[m] / base[m] - 1.0) for m in METRICS}})
    print(f"\nlaw_metrics: {time.perf_counter() - t0:.0f} s")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: ``python scripts/law_metrics.py``."""
    return run_main(_body, build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
