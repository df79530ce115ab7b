#!/usr/bin/env python3
"""What a HIL's start costs: each child process's start-up, and a whole HIL up to VALID.

A campaign restarts the controller for nearly every test (a new law or damping), and the
test suite starts dozens of HILs, so a process's start-up is paid many times:

- **each process**, started as the launcher starts it: the controller and the firmware as
  ``python -m MODULE --help`` (all imports done, nothing run), and the loopback bridge
  (:class:`runtime.bus.RemoteBridge`) started until it accepts a client, then stopped.
  CPU is the child's user + system time (``RUSAGE_CHILDREN``), wall from start to exit;
- **a whole HIL** (:class:`bench.launch.Hil`): the bridge, the firmware in rig mode and a
  controller, both in lockstep, until every stream is VALID, then stopped. Wall time only
  (the children's CPU overlaps).

Each figure is the median of ``--runs`` runs, after one warm-up run (the OS file cache).

    python scripts/bench_startup.py [--runs 5]
"""

from __future__ import annotations

import argparse
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.launch import Hil  # noqa: E402
from protocols.errors import ConfigError  # noqa: E402
from runtime.bus import RemoteBridge  # noqa: E402
from runtime.cli import ArgumentParser, add_debug_argument, run_main  # noqa: E402

#: The children as the launcher starts them, each stopping once its imports are done
#: (None: the bridge, started and stopped).
PROCESSES: dict[str, list[str] | None] = {
    "controller (python -m controller.daemon)": [sys.executable, "-m", "controller.daemon", "--help"],
    "firmware (python -m firmware_sim.process)": [sys.executable, "-m", "firmware_sim.process", "--help"],
    "bridge (RemoteBridge, up to its first client and stopped)": None,
}


def time_process(argv: Sequence[str] | None) -> tuple[float, float]:
    """Run ``argv`` to its exit (None: start and stop a bridge); returns (wall s, CPU s of the child)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    if argv is None:
        with RemoteBridge():
            pass
    else:
        subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT, check=False)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def time_hil() -> float:
    """Start a lockstep HIL in rig mode until VALID, stop it; returns the wall time [s]."""
    with tempfile.TemporaryDirectory() as workdir:
        t0 = time.perf_counter()
        with Hil(workdir, firmware_args=["--clock", "lockstep", "--rig-port", "0", "--daq-port", "0"],
                 controller_args=["--clock", "lockstep"]):
            pass
        return time.perf_counter() - t0


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=5, help="runs per figure, after one warm-up (default 5; 1..50)")
    add_debug_argument(p)
    return p


def _main(args: argparse.Namespace) -> int:
    if not 1 <= args.runs <= 50:
        raise ConfigError(f"--runs {args.runs}; allowed: 1..50", key="--runs")
    print(f"bench_startup: median of {args.runs} runs each")
    for name, argv in PROCESSES.items():
        time_process(argv)
        runs = [time_process(argv) for _ in range(args.runs)]
        print(f"  {name}: wall {statistics.median(r[0] for r in runs):.2f} s, "
              f"CPU {statistics.median(r[1] for r in runs):.2f} s")
    time_hil()
    walls = [time_hil() for _ in range(args.runs)]
    print(f"  whole HIL (bridge, firmware, controller; lockstep, up to VALID and stopped): "
          f"wall {statistics.median(walls):.2f} s (min {min(walls):.2f}, max {max(walls):.2f})")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(_main, build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
