"""The idle poller: SCHED_IDLE spinners, one per CPU, that never outlive their starter."""

from __future__ import annotations

import os
import select
import subprocess
import sys

import pytest

from runtime import idle_poll
from runtime.idle_poll import IdlePoll

pytestmark = pytest.mark.skipif(idle_poll.available() is not None, reason=str(idle_poll.available()))

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _policy_and_cpus(pid: int) -> tuple[int, set[int]]:
    return os.sched_getscheduler(pid), os.sched_getaffinity(pid)


def _exited(pid: int, bound_s: float = 30.0) -> bool:
    """Whether process ``pid`` (not our child) exits within ``bound_s``: its pidfd turns
    readable when it does (an event, not a polling loop)."""
    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        return True  # gone and reaped already
    try:
        readable, _, _ = select.select([fd], [], [], bound_s)
    finally:
        os.close(fd)
    return bool(readable)


def test_one_sched_idle_spinner_per_cpu_pinned_and_reaped() -> None:
    cpus = sorted(os.sched_getaffinity(0))
    with IdlePoll() as poll:
        assert len(poll.procs) == len(cpus)
        pids = [p.pid for p in poll.procs]
        # start() returned once each had pinned itself at SCHED_IDLE.
        assert all(_policy_and_cpus(pid)[0] == os.SCHED_IDLE for pid in pids) and poll.failures == []
        assert sorted(next(iter(_policy_and_cpus(pid)[1])) for pid in pids) == cpus
        assert all(len(_policy_and_cpus(pid)[1]) == 1 for pid in pids)
        assert f"{len(cpus)} SCHED_IDLE spinner(s)" in poll.describe()
    assert poll.procs == []
    for pid in pids:
        with pytest.raises(ChildProcessError):
            os.waitpid(pid, os.WNOHANG)  # reaped already: not our child any more


def test_a_spinner_exits_when_its_starter_dies() -> None:
    # A starter killed without cleanup (SIGKILL) must leave no spinner running.
    code = ("import signal; from runtime.idle_poll import IdlePoll; p = IdlePoll([0]); p.start(); "
            "print(p.procs[0].pid, flush=True); signal.pause()")
    starter = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                               env={**os.environ, "PYTHONPATH": ROOT})
    try:
        spinner = int(starter.stdout.readline())
        assert _policy_and_cpus(spinner) == (os.SCHED_IDLE, {0})
    finally:
        starter.kill()
        starter.wait(timeout=10)
        starter.stdout.close()
    assert _exited(spinner)


def test_an_unknown_cpu_is_refused_in_one_line() -> None:
    allowed = sorted(os.sched_getaffinity(0))
    with pytest.raises(ValueError, match=r"idle poll CPUs \[4096\]: unknown \[4096\]; allowed: a subset of"):
        IdlePoll([4096])
    with pytest.raises(ValueError, match="none"):
        IdlePoll([])
    for bad, message in ((["4096"], f"allowed: a subset of {allowed}"), (["x"], "CPU numbers expected")):
        out = subprocess.run([sys.executable, "-m", "runtime.idle_poll", *bad], capture_output=True, text=True,
                             env={**os.environ, "PYTHONPATH": ROOT}, timeout=60)
        assert out.returncode == 2 and message in out.stderr and len(out.stderr.strip().splitlines()) == 1


def test_a_spinner_that_cannot_pin_itself_is_not_left_running_and_says_why() -> None:
    poll = IdlePoll([0])
    poll.cpus = (4096,)  # past the constructor's check: the spinner's own pinning fails
    with poll:
        assert poll.procs == [] and len(poll.failures) == 1
        assert poll.failures[0].startswith("CPU 4096: cannot pin to CPU 4096 at SCHED_IDLE (")
        assert poll.describe() == f"idle poll: 0 SCHED_IDLE spinner(s) on CPU -; not on {poll.failures[0]}"
