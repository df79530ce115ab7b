"""Keep idle CPUs busy-polling instead of halting: a user-space stand-in for ``idle=poll``.

On a virtual machine an idle vCPU halts and the host deschedules it, so the first work
after a wake-up runs several times slower than back-to-back work (``scripts/bench_loop.py``
prints the reference step both ways; README "Benchmarks"). Where the kernel cannot be told
``idle=poll`` (no cpuidle driver to tune, the command line is the host's), the HIL
launcher can start one spinner per CPU at ``SCHED_IDLE``: it runs only when nothing else
wants that CPU, and every other task preempts it at once.

The price is a CPU at 100 % all the time, so it is off unless asked for
(:class:`bench.launch.Hil` ``idle_poll``, ``bench_loop.py``'s default). Beside daemons
started by hand: ``python -m runtime.idle_poll`` until Ctrl-C. A spinner exits by itself
when the process that started it goes away, so a killed launcher leaves none behind.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time
from collections.abc import Iterable, Sequence

from runtime.cli import stop_on_signals

#: Empty loop passes between two looks at the parent (about 0.3 ms of Python here):
#: rare enough to stay off the kernel, often enough to exit soon after an orphaning.
_SPIN_BATCH = 10_000
#: How long a spinner gets to exit after SIGTERM before SIGKILL [s].
_STOP_TIMEOUT_S = 5.0
#: How long a spinner gets to start (a Python start-up) and pin itself [s].
_START_TIMEOUT_S = 30.0
#: What a spinner prints once it is pinned at SCHED_IDLE.
_READY = "ready"


def available() -> str | None:
    """None when idle polling can run here; otherwise why not (one line)."""
    if not hasattr(os, "SCHED_IDLE") or not hasattr(os, "sched_setaffinity"):
        return "needs Linux (SCHED_IDLE and CPU affinity)"
    return None


class IdlePoll:
    """One ``SCHED_IDLE`` spinner process per CPU (a context manager).

    Parameters
    ----------
    cpus : iterable of int, optional
        CPUs to keep polling; default: every CPU this process may run on.

    Raises
    ------
    ValueError
        An empty or unknown CPU set.
    """

    def __init__(self, cpus: Iterable[int] | None = None) -> None:
        self.reason = available()
        allowed = set(os.sched_getaffinity(0)) if self.reason is None else set()
        wanted = sorted(allowed if cpus is None else set(cpus))
        if self.reason is None:
            unknown = sorted(set(wanted) - allowed)
            if not wanted or unknown:
                raise ValueError(f"idle poll CPUs {wanted}: {'unknown ' + str(unknown) if unknown else 'none'}; "
                                 f"allowed: a subset of {sorted(allowed)}")
        self.cpus = tuple(wanted)
        self.procs: list[subprocess.Popen[str]] = []
        #: Why a spinner is not running, one line per CPU that failed (see :meth:`start`).
        self.failures: list[str] = []

    def __enter__(self) -> IdlePoll:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        """Start the spinners and wait until each is pinned at SCHED_IDLE (nothing where
        :func:`available` says why not). A spinner that cannot pin itself, or does not
        start within a bound, is not left running; :attr:`failures` says why."""
        if self.reason is not None or self.procs:
            return
        path = os.pathsep.join(p for p in (_package_root(), os.environ.get("PYTHONPATH")) if p)
        started = [(cpu, subprocess.Popen(
            [sys.executable, "-m", "runtime.idle_poll", "--spinner", str(cpu), str(os.getpid())],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            env={**os.environ, "PYTHONPATH": path})) for cpu in self.cpus]
        deadline = time.monotonic() + _START_TIMEOUT_S
        for cpu, proc in started:
            assert proc.stdout is not None and proc.stderr is not None
            readable, _, _ = select.select([proc.stdout], [], [], max(0.0, deadline - time.monotonic()))
            if readable and proc.stdout.readline().strip() == _READY:
                self.procs.append(proc)
                continue
            if readable:  # its output ended without "ready": it failed and is exiting
                proc.wait(timeout=_STOP_TIMEOUT_S)
                why = proc.stderr.read().strip() or f"exited with {proc.returncode}"
            else:
                proc.kill()
                proc.wait(timeout=_STOP_TIMEOUT_S)
                why = f"did not start within {_START_TIMEOUT_S:g} s"
            proc.stdout.close()
            proc.stderr.close()
            self.failures.append(f"CPU {cpu}: {why}")

    def stop(self) -> None:
        """Stop and reap every spinner."""
        for proc in self.procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in self.procs:
            try:
                proc.wait(timeout=_STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=_STOP_TIMEOUT_S)
        for proc in self.procs:
            for pipe in (proc.stdout, proc.stderr):
                if pipe is not None:
                    pipe.close()
        self.procs = []

    def describe(self) -> str:
        """One line for a benchmark's or a log's header."""
        if self.reason is not None:
            return f"idle poll: not applied ({self.reason})"
        running = [cpu for cpu, p in zip(self.cpus, self.procs) if p.poll() is None]
        text = f"idle poll: {len(running)} SCHED_IDLE spinner(s) on CPU {', '.join(map(str, running)) or '-'}"
        return text + "".join(f"; not on {f}" for f in self.failures)


def _package_root() -> str:
    return os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def spin(cpu: int, parent_pid: int) -> int:
    """The spinner: pinned to ``cpu`` at SCHED_IDLE, until SIGTERM or ``parent_pid`` is gone.

    Returns
    -------
    int
        0 after a stop; 1 when SCHED_IDLE could not be set (a spinner at normal
        priority would take CPU time from real work, so it does not run at all).
    """
    try:
        os.sched_setaffinity(0, {cpu})
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    except OSError as exc:
        print(f"cannot pin to CPU {cpu} at SCHED_IDLE ({exc.strerror})", file=sys.stderr)
        return 1
    print(_READY, flush=True)
    stopping = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(True))
    signal.signal(signal.SIGINT, lambda *_: stopping.append(True))
    batch = range(_SPIN_BATCH)
    # An empty loop: no system call (each one costs a VM exit's worth here) and no memory
    # traffic to speak of, so the CPU stays awake without disturbing the other one.
    while not stopping and os.getppid() == parent_pid:
        for _ in batch:
            pass
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m runtime.idle_poll [CPU ...]``: keep those CPUs (default all) polling
    until Ctrl-C or SIGTERM."""
    args = list(sys.argv[1:] if argv is None else argv)
    if args[:1] == ["--spinner"] and len(args) == 3:
        return spin(int(args[1]), int(args[2]))
    try:
        cpus = [int(a) for a in args] or None
    except ValueError:
        print(f"error: CPU numbers expected, got {args}", file=sys.stderr)
        return 2
    try:
        poll = IdlePoll(cpus)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if poll.reason is not None:
        print(f"error: {poll.describe()}", file=sys.stderr)
        return 2
    # A flag, not KeyboardInterrupt: a second Ctrl-C must not cut the spinners' reaping short.
    with stop_on_signals() as stop, poll:
        print(poll.describe(), flush=True)
        while not stop.requested and all(p.poll() is None for p in poll.procs):
            time.sleep(0.2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
