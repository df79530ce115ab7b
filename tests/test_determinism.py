"""Lockstep campaigns are deterministic end to end, also with every CPU busy (issue 12).

The same campaign (random road, three control laws, each law a controller process of its
own, so the controller is restarted between tests) runs twice through ``sbds-bench run``:
once on the machine as it is, once with a CPU spinner per core at normal priority. The
results (but their wall times) and the recordings (DAQ samples, header and trailer, but
their wall-clock stamps) must be identical.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from bench.cli import main
from bench.recorder import read_test_recording

pytestmark = pytest.mark.slow

CAMPAIGN = """
[campaign]
name = "determinism"

[campaign.defaults]
clock = "lockstep"
seed = 7

[[test]]
protocol = "random_road"
name = "fixed"
road = "E"
speed_kmh = 40.0
duration_s = 2.0
settle_s = 0.5
control_law = "fixed"
configurations = ["sbds"]

[[test]]
protocol = "random_road"
name = "add"
road = "E"
speed_kmh = 40.0
duration_s = 2.0
settle_s = 0.5
control_law = "add"
configurations = ["sbds"]

[[test]]
protocol = "random_road"
name = "groundhook"
road = "E"
speed_kmh = 40.0
duration_s = 2.0
settle_s = 0.5
control_law = "groundhook"
configurations = ["sbds"]
"""

#: Wall-clock stamps of a recording's header and trailer (when, not what, was measured).
WALL_CLOCK_KEYS = ("started_unix_s", "ended_unix_s")


@contextmanager
def busy_cpus() -> Iterator[int]:
    """A spinner per CPU at normal priority for the duration (stopped, and reaped, after)."""
    spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(os.cpu_count() or 1)]
    try:
        yield len(spinners)
    finally:
        for proc in spinners:
            proc.kill()
        for proc in spinners:
            proc.wait(timeout=30)


def run_campaign(campaign: Path, out: Path) -> dict:
    assert main(["run", str(campaign), "--out", str(out)]) == 0
    return json.loads((out / "results.json").read_text())


def without_stamps(record: dict) -> dict:
    return {k: (without_stamps(v) if isinstance(v, dict) else v) for k, v in record.items()
            if k not in WALL_CLOCK_KEYS}


def test_a_campaign_gives_the_same_results_and_recordings_with_every_cpu_busy(tmp_path, capsys):
    campaign = tmp_path / "determinism.toml"
    campaign.write_text(CAMPAIGN, encoding="utf-8")
    quiet = run_campaign(campaign, tmp_path / "quiet")
    with busy_cpus() as n:
        loaded = run_campaign(campaign, tmp_path / "loaded")
    capsys.readouterr()
    print(f"second run with {n} CPU spinners; wall times quiet {quiet['timing']['test_wall_s']}, "
          f"loaded {loaded['timing']['test_wall_s']}")
    assert len(quiet["tests"]) == 3 and not quiet["faults"], quiet["faults"]
    assert {k: v for k, v in quiet.items() if k != "timing"} == {k: v for k, v in loaded.items() if k != "timing"}
    recordings = sorted((tmp_path / "quiet" / "tests").glob("*.rec"))
    assert len(recordings) == 3
    for path in recordings:
        a, b = read_test_recording(path), read_test_recording(tmp_path / "loaded" / "tests" / path.name)
        assert a.error is None and b.error is None
        assert without_stamps(a.header) == without_stamps(b.header), path.name
        assert without_stamps(a.report or {}) == without_stamps(b.report or {}), path.name
        assert a.samples is not None and b.samples is not None
        assert a.samples.data.keys() == b.samples.data.keys()
        for channel, values in a.samples.data.items():
            np.testing.assert_array_equal(values, b.samples.data[channel], err_msg=f"{path.name}: {channel}")
        # The laws acted differently: what is compared is not three copies of one run.
    rms = [t["rms"]["sprung_acc"] for t in quiet["tests"]]
    assert len(set(rms)) == 3, rms
