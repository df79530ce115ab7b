#!/usr/bin/env python
"""A campaign serially and on a local Dask cluster, back to back: wall times, speed-up,
equal results; the scheduler's own cost per task; a projection to large campaigns.

Usage: ``python scripts/bench_campaign.py [CAMPAIGN.toml] [--workers 2] [--out DIR]``
(default the paper campaign). Prints:

- the serial and the parallel wall time of the same campaign and their ratio, and whether
  the two results.json are equal (the "timing" section aside); exit code 1 when they
  differ;
- the scheduler's overhead per task: a LocalCluster of the same size running
  ``--overhead-tasks`` empty tasks (submit to result, per task, in parallel);
- the measured cost per test (the parallel run's mean worker time per test) and, from it
  and the overhead, the projected wall time of 1000 such tests on 10 and on 100 workers:
  ``ceil(1000 / W) * (cost + overhead)``, plus one HIL start per worker. It assumes the
  tests are lockstep ones of the measured mix and that every worker is as fast as these.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run(campaign: Path, out: Path, extra: list[str]) -> float:
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.monotonic()
    done = subprocess.run([sys.executable, "-m", "bench.cli", "run", str(campaign), "--out", str(out), *extra],
                          capture_output=True, text=True)
    wall = time.monotonic() - t0
    if done.returncode != 0:
        print(done.stdout[-3000:], done.stderr[-3000:], sep="\n")
        raise SystemExit(f"bench_campaign: {' '.join(extra) or 'serial'} run failed ({done.returncode})")
    return wall


def _results(run: Path) -> dict:
    data = json.loads((run / "results.json").read_text())
    data.pop("timing", None)
    return data


def _test_walls(run: Path) -> list[float]:
    return [json.loads(p.read_text()).get("wall_s", math.nan) for p in (run / "tests").glob("*.done.json")]


def scheduler_overhead_s(workers: int, tasks: int) -> float:
    """Wall time per empty task on a LocalCluster of ``workers`` processes [s]."""
    from distributed import Client, LocalCluster, as_completed

    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None, silence_logs=40) as cluster, Client(cluster) as client:
        client.submit(int, 0).result()  # warm up the connections
        t0 = time.monotonic()
        futures = [client.submit(int, i, pure=False) for i in range(tasks)]
        for _ in as_completed(futures):
            pass
        return (time.monotonic() - t0) / tasks * workers


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("campaign", nargs="?", default=str(ROOT / "bench" / "campaigns" / "paper.toml"))
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default="out/bench_campaign", help="where the two run directories go")
    p.add_argument("--overhead-tasks", type=int, default=500)
    args = p.parse_args(argv)
    campaign, out = Path(args.campaign), Path(args.out)
    print(f"bench_campaign: {campaign.name}, serial, then --workers {args.workers}", flush=True)
    serial_s = _run(campaign, out / "serial", [])
    print(f"  serial: {serial_s:.1f} s", flush=True)
    parallel_s = _run(campaign, out / "parallel", ["--workers", str(args.workers)])
    print(f"  --workers {args.workers}: {parallel_s:.1f} s", flush=True)
    equal = _results(out / "serial") == _results(out / "parallel")
    print(f"== speed-up {serial_s / parallel_s:.2f}x (target >= 1.6x at 2 workers); results.json "
          f"{'equal' if equal else 'DIFFERENT'}")
    overhead = scheduler_overhead_s(args.workers, args.overhead_tasks)
    walls = [w for w in _test_walls(out / "parallel") if math.isfinite(w)]
    cost = sum(walls) / len(walls)
    print(f"== scheduler overhead {overhead * 1e3:.1f} ms per task ({args.overhead_tasks} empty tasks on "
          f"{args.workers} workers); measured cost {cost:.1f} s per test (mean of {len(walls)})")
    for w in (10, 100):
        projected = math.ceil(1000 / w) * (cost + overhead)
        print(f"== projected: 1000 such tests on {w} workers: {projected / 60:.1f} min "
              f"(+ one HIL start per worker)")
    return 0 if equal else 1


if __name__ == "__main__":
    sys.exit(main())
