"""The idle poller: SCHED_IDLE spinners, one per CPU, that never outlive their starter."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from protocols import idle_poll
from protocols.idle_poll import IdlePoll

pytestmark = pytest.mark.skipif(idle_poll.available() is not None, reason=str(idle_poll.available()))


def _wait(predicate, timeout_s: float = 10.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


def _policy_and_cpus(pid: int) -> tuple[int, set[int]]:
    return os.sched_getscheduler(pid), os.sched_getaffinity(pid)


def test_one_sched_idle_spinner_per_cpu_pinned_and_reaped() -> None:
    cpus = sorted(os.sched_getaffinity(0))
    with IdlePoll() as poll:
        assert len(poll.procs) == len(cpus)
        pids = [p.pid for p in poll.procs]
        # Each sets its own policy and affinity right after start-up.
        assert _wait(lambda: all(_policy_and_cpus(pid)[0] == os.SCHED_IDLE for pid in pids))
        assert sorted(next(iter(_policy_and_cpus(pid)[1])) for pid in pids) == cpus
        assert all(len(_policy_and_cpus(pid)[1]) == 1 for pid in pids)
        assert f"{len(cpus)} SCHED_IDLE spinner(s)" in poll.describe()
    assert poll.procs == []
    for pid in pids:
        with pytest.raises(ChildProcessError):
            os.waitpid(pid, os.WNOHANG)  # reaped already: not our child any more


def test_a_spinner_exits_when_its_starter_dies() -> None:
    # A starter killed without cleanup (SIGKILL) must leave no spinner running.
    code = ("import sys, time; from protocols.idle_poll import IdlePoll; p = IdlePoll([0]); p.start(); "
            "print(p.procs[0].pid, flush=True); time.sleep(60)")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    starter = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                               env={**os.environ, "PYTHONPATH": root})
    try:
        spinner = int(starter.stdout.readline())
        assert _wait(lambda: _policy_and_cpus(spinner)[0] == os.SCHED_IDLE)
    finally:
        starter.kill()
        starter.wait(timeout=10)
        starter.stdout.close()

    def gone() -> bool:
        try:
            with open(f"/proc/{spinner}/stat") as fh:
                return fh.read().split(")")[-1].split()[0] == "Z"  # exited, its parent gone too
        except FileNotFoundError:
            return True

    assert _wait(gone)


def test_an_unknown_cpu_is_refused_in_one_line() -> None:
    allowed = sorted(os.sched_getaffinity(0))
    with pytest.raises(ValueError, match=r"idle poll CPUs \[4096\]: unknown \[4096\]; allowed: a subset of"):
        IdlePoll([4096])
    with pytest.raises(ValueError, match="none"):
        IdlePoll([])
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    for bad, message in ((["4096"], f"allowed: a subset of {allowed}"), (["x"], "CPU numbers expected")):
        out = subprocess.run([sys.executable, "-m", "protocols.idle_poll", *bad], capture_output=True, text=True,
                             env={**os.environ, "PYTHONPATH": root}, timeout=60)
        assert out.returncode == 2 and message in out.stderr and len(out.stderr.strip().splitlines()) == 1
