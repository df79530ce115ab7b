#!/usr/bin/env python3
"""What the live monitor's page costs the browser showing it, and how often it updates.

A real-time HIL over the loopback bridge with ``sbds-monitor`` beside it; its page open in
headless Chromium (Debian's chromium and chromium-driver) on this machine. Per run, after
the page has loaded, over ``--duration-s``: the browser's CPU (chromedriver and every
Chromium process, in % of one core) and the page's updates per second (header updates as
the browser applied them; the server sends at most 10 a second and fewer while the
browser has not shown the last ones: ``bench.monitor.page.MAX_UNACKED_S``). A page that
is slow to draw takes what CPU it gets and updates less often, so read the two together:
CPU per update is the figure a change to the page moves.

``scripts/bench_loop.py --live-monitor`` measures the other side: what the page and the
monitor cost the HIL's loop.

    python scripts/bench_monitor_page.py [--runs 3] [--duration-s 15]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_loop import monitor_page, tree_cpu_s  # noqa: E402  (scripts/ is this script's path)

from bench.launch import BusChoice, Hil  # noqa: E402
from protocols.errors import ConfigError  # noqa: E402
from runtime.cli import ArgumentParser, add_debug_argument, run_main  # noqa: E402
from tests.browser import chromium_problem  # noqa: E402

#: Counts, in the page, the headers it applied (the live HTML model's changes).
COUNT_JS = """
const live = Bokeh.documents[0].get_model_by_name('live-html');
window.sbdsUpdates = 0;
live.connect(live.properties.header.change, () => { window.sbdsUpdates += 1; });
"""
#: How long the HIL gets to come up [s] (a loaded 2-core machine; assumed).
STARTUP_S = 60.0


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="bench_monitor_page.py", description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=3, help="runs, each with a HIL of its own (default 3)")
    p.add_argument("--duration-s", type=float, default=15.0, help="measured window per run [s] (default 15)")
    add_debug_argument(p)
    return p


def one_run(duration_s: float) -> tuple[float, float]:
    """(browser CPU [% of a core], page updates per second) over one run's window."""
    with tempfile.TemporaryDirectory(prefix="sbds-page-") as workdir, \
            Hil(workdir, bus=BusChoice("remote"), startup_timeout_s=STARTUP_S, live_monitor=True) as hil, \
            monitor_page(hil.live_monitor_url) as driver:
        hil.close_monitor()  # the HIL's own bus check is done; the live monitor stays
        driver.execute_script(COUNT_JS)
        pid = driver.service.process.pid
        cpu0, t0 = tree_cpu_s(pid), time.monotonic()
        time.sleep(duration_s)
        updates = driver.execute_script("return window.sbdsUpdates;")
        elapsed = time.monotonic() - t0
        cpu = (tree_cpu_s(pid) - cpu0) / elapsed * 100.0
        hil.stop()
    return cpu, updates / elapsed


def _body(args: argparse.Namespace) -> int:
    if args.runs < 1:
        raise ConfigError(f"--runs {args.runs}; allowed: >= 1")
    if not 1.0 <= args.duration_s <= 600.0:
        raise ConfigError(f"--duration-s {args.duration_s:g}; allowed: 1 to 600")
    problem = chromium_problem()
    if problem:
        raise ConfigError(problem)
    per_update = []
    for k in range(args.runs):
        cpu, rate = one_run(args.duration_s)
        ms = cpu * 10.0 / rate if rate > 0 else float("nan")  # % of a core x 10 = ms of CPU per s
        per_update.append(ms)
        print(f"run {k + 1}/{args.runs}: browser CPU {cpu:.1f} % of a core, {rate:.1f} page updates/s, "
              f"{ms:.0f} ms of CPU per update", flush=True)
    print(f"median over {args.runs} runs: {statistics.median(per_update):.0f} ms of browser CPU per page update")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: ``python scripts/bench_monitor_page.py``."""
    return run_main(_body, build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
