"""The benchmarks' own argument checks (their figures are what they print, not tested)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def _run(script: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(SCRIPTS / script), *args], capture_output=True, text=True,
                          timeout=120, check=False)


def test_control_step_checks_each_run_with_its_own_preview():
    # A 0.05 s window is valid for the run without a preview (preview_s 0) and the one with
    # 0.05 s; the shipped preview_s (0.1 s) is neither run's.
    done = _run("bench_control_step.py", "--laws", "mpc", "--steps", "10", "--batch", "10", "--preview-s", "0.05",
                "--set", "laws.mpc.horizon_s=0.05")
    assert done.returncode == 0, done.stderr
    assert "mpc+preview0.05s" in done.stdout


@pytest.mark.parametrize("script, law", [("bench_control_step.py", ["--laws", "mpc"]),
                                         ("bench_loop.py", ["--law", "mpc"])])
def test_a_preview_beyond_the_window_is_told_before_any_run(script, law):
    done = _run(script, *law, "--preview-s", "0.25", "--set", "laws.mpc.horizon_s=0.2")
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "preview_s 0.25 s exceeds horizon_s 0.2 s" in lines[0], done.stderr
    assert "frames" not in done.stdout and "median" not in done.stdout  # no HIL, no law run
