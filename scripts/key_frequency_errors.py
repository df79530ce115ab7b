"""Key frequencies of simulated random roads against theory, over seeds: the error the analysis
settings of ``bench.procedures.random_road`` give on the study's bench roads.

Each road is the campaign's drive (high-passed, faded) played through the time-domain plant
with its end stops; the recording's key frequencies are read as a bench run's are. Prints
the range of the error over the seeds per road, configuration and mode, the SBDS's second
mode read from the bare acceleration PSD instead, and the seed-0 figures (the campaigns'
default).

    python scripts/key_frequency_errors.py [--seeds-e 8 --seeds-other 4 --duration-s 20]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence

from bench.procedures.random_road import RandomRoad, key_frequencies
from bench.testdata import TestData
from firmware_sim.physics.parameters import load_parameters
from firmware_sim.physics.timedomain import Plant, simulate

#: The study's bench roads: (ISO class, speed [km/h]) (paper).
ROADS: tuple[tuple[str, float], ...] = (("E", 40.0), ("D", 60.0), ("F", 20.0))
CONFIGURATIONS = ("original", "sbds")


def road_errors(road: str, speed_kmh: float, seed: int, configuration: str, duration_s: float
                ) -> tuple[float | None, float | None, float | None]:
    """Error [%] of the first and second key frequency of one simulated road, and of the second
    read from the bare acceleration PSD (None: not found)."""
    params = load_parameters()
    drive = RandomRoad(road=road, speed_kmh=speed_kmh, duration_s=duration_s, seed=seed).drive(
        params, configuration=configuration)
    res = simulate(Plant.from_parameters(params, configuration, 1.0 / drive.rate_hz), drive.zr_m)
    test = TestData(f"{road}{speed_kmh:g}_{seed}_{configuration}", RandomRoad.name, configuration,
                    {"settle_s": drive.settle_s}, drive.rate_hz,
                    {"sprung_acc": res.channels["sprung_acc"], "exciter_disp": drive.zr_m})
    kf = key_frequencies(test, params)
    bare = kf.psd_paired_hz[1]
    return kf.error_pct[0], kf.error_pct[1], None if bare is None else 100.0 * (bare / kf.theory_hz[1] - 1.0)


def _span(values: Sequence[float | None]) -> str:
    found = [v for v in values if v is not None]
    if not found:
        return "not excited"
    missing = f" ({len(values) - len(found)} not found)" if len(found) < len(values) else ""
    return f"{min(found):+.1f} .. {max(found):+.1f} %{missing}"


def main(argv: Sequence[str] | None = None) -> int:
    """Run the seeds and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds-e", type=int, default=8, help="seeds on E 40 km/h (0 .. N-1)")
    ap.add_argument("--seeds-other", type=int, default=4, help="seeds on D 60 and F 20 km/h")
    ap.add_argument("--duration-s", type=float, default=20.0, help="road length [s] (paper: 20)")
    args = ap.parse_args(argv)
    runs = [(road, kmh, seed, conf) for road, kmh in ROADS
            for seed in range(args.seeds_e if road == "E" else args.seeds_other) for conf in CONFIGURATIONS]
    errors: dict[tuple[str, float, str], list[tuple[float | None, float | None, float | None]]] = {}
    start = time.monotonic()
    for n, (road, kmh, seed, conf) in enumerate(runs, 1):
        errors.setdefault((road, kmh, conf), []).append(road_errors(road, kmh, seed, conf, args.duration_s))
        elapsed = time.monotonic() - start
        print(f"[{n}/{len(runs)}] {road} {kmh:g} km/h seed {seed} {conf}: {elapsed:.0f} s, "
              f"ETA {elapsed / n * (len(runs) - n):.0f} s", file=sys.stderr, flush=True)
    print(f"{'road':<8}{'original f1':<22}{'original f2':<22}{'SBDS f1':<22}{'SBDS f2':<22}")
    for road, kmh in ROADS:
        cells = [_span([e[i] for e in errors[(road, kmh, conf)]]) for conf in CONFIGURATIONS for i in (0, 1)]
        print(f"{road} {kmh:<6g}" + "".join(f"{c:<22}" for c in cells))
    print("SBDS f2 from the bare acceleration PSD: " + ", ".join(
        f"{road} {kmh:g} {_span([e[2] for e in errors[(road, kmh, 'sbds')]])}" for road, kmh in ROADS))
    seed0 = [errors[("E", 40.0, conf)][0][:2] for conf in CONFIGURATIONS]
    print("seed 0 on E 40: " + ", ".join(
        f"{conf} {' / '.join('-' if e is None else f'{e:+.1f} %' for e in pair)}"
        for conf, pair in zip(CONFIGURATIONS, seed0)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
