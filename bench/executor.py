"""Run a campaign's tests on Dask distributed: a LocalCluster of processes, or a cluster.

Each lockstep test is an independent closed loop whose result does not depend on the
wall clock, so any worker may run it, in any order, next to other tests. A worker keeps
one HIL of its own (bridge on a free 127.0.0.1 port, or its own vcan channel; firmware in
rig mode; controller) for the tests it is given, as the serial runner keeps one for the
whole campaign, and starts another only when a test needs other settings.

- A worker records each test into its own directory and returns the files; the client
  writes them into the run directory, reads every recording back, and only then marks
  the test done. So a worker killed mid-test leaves nothing in the run directory: the
  scheduler re-runs that test elsewhere (Dask's ``allowed-failures``), and its files
  arrive once. A test that fails on its own (an error raised by the rig, the DAQ or the
  HIL) is returned as a failure, reported once, never retried.
- Real-time tests (``clock = "realtime"``: their result depends on wall-clock timing)
  never share a machine with another test: they run after every lockstep test has
  finished, one at a time, so nothing else of the campaign runs on the cluster meanwhile.
- Children of a worker's HIL watch their stdin (``--exit-with-parent``): a killed worker
  leaves no firmware, controller or bridge behind.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import shutil
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from bench.campaign import Campaign, TestSpec
from bench.launch import BusChoice
from protocols.errors import ConfigError, SbdsError
from runtime.cli import StopFlag, stop_on_signals

#: How long the client waits for an existing scheduler to answer [s] (the issue: one line
#: within 10 s for an unreachable one).
CONNECT_TIMEOUT_S = 5.0
#: Parallel HILs on socketcan each get a channel of their own: vcan0, vcan1, ...
SOCKETCAN_CHANNEL_PREFIX = "vcan"
#: Dask's log records below this level are not shown (its own INFO lines drown the progress).
DASK_LOG_LEVEL = logging.WARNING


@dataclasses.dataclass(frozen=True)
class TestJob:
    """What a worker needs to run one test; plain data, sent to the worker.

    Attributes
    ----------
    campaign : Campaign
        The validated campaign (replayed files must be readable at the same path on the
        workers: the machine itself, or a shared file system).
    params : SuspensionParameters
        The suspension the firmware simulates.
    test : str
        The test's name in the campaign.
    interface, channel : str, str or None
        The bus choice of ``sbds-bench run`` (``auto``: socketcan where it exists, else a
        loopback bridge of the worker's own).
    """

    __test__ = False  # not a pytest test class

    campaign: Campaign
    params: Any
    test: str
    interface: str = "auto"
    channel: str | None = None


@dataclasses.dataclass
class TestOutcome:
    """What a worker sends back for one test.

    Attributes
    ----------
    test : str
    files : dict
        File name -> contents: the test's recordings (``.rec``) and CAN logs (``.blf``).
    recordings : list of str
        The recording file names, in drive order (the run's done marker lists them).
    wall_s : float
        Time the test took on the worker [s].
    faults : list of str
        Watchdog trips of the worker's HIL during the test that no planned restart explains.
    worker : str
        Where it ran (host and process).
    error : str or None
        Why the test failed (one line), or None.
    """

    test: str
    files: dict[str, bytes]
    recordings: list[str]
    wall_s: float
    faults: list[str]
    worker: str
    error: str | None = None


# -- the worker side ---------------------------------------------------------------------------


class _Session:
    """A worker's HIL (:class:`bench.runner.HilSession`) over a run directory of its own."""

    def __init__(self, job: TestJob, spec: TestSpec, root: Path, channel: str | None) -> None:
        from bench.runner import CampaignRunner, HilSession

        self.run_dir = root / f"session-{uuid.uuid4().hex[:8]}"
        self.runner = CampaignRunner(job.campaign, self.run_dir, job.params,
                                     bus=BusChoice(job.interface, channel), progress=lambda line: None)
        self.key = (job.interface, job.channel, self.runner.session_key(spec))
        self.runner.write_run_files()
        self.seen_faults: set[str] = set()
        try:
            self.hil = HilSession(self.runner, spec)
        except BaseException:
            shutil.rmtree(self.run_dir, ignore_errors=True)
            raise

    def run(self, spec: TestSpec) -> tuple[list[str], dict[str, bytes], list[str]]:
        from bench.runner import hil_faults

        names = self.hil.run(spec)
        files: dict[str, bytes] = {}
        for name in names:
            for path in (self.runner.tests_dir / name, (self.runner.tests_dir / name).with_suffix(".blf")):
                if path.is_file():
                    files[path.name] = path.read_bytes()
                    path.unlink()
        faults = [f for f in hil_faults(self.run_dir) if f not in self.seen_faults]
        self.seen_faults.update(faults)
        return names, files, faults

    def close(self) -> None:
        self.hil.close()
        shutil.rmtree(self.run_dir, ignore_errors=True)


def _session_key(job: TestJob, spec: TestSpec) -> tuple[Any, ...]:
    from bench.runner import CampaignRunner

    return (job.interface, job.channel, CampaignRunner.session_key_of(job.params, spec))


#: The worker process's HIL session (one test at a time per worker: threads_per_worker=1).
_SESSION: _Session | None = None
_SESSION_LOCK = threading.Lock()


def _worker() -> Any:
    try:
        from distributed import get_worker

        return get_worker()
    except (ImportError, ValueError):  # not in a Dask worker (a direct call, a test)
        return None


def _worker_root() -> Path:
    worker = _worker()
    root = Path(worker.local_directory) if worker is not None else Path(os.environ.get("TMPDIR", "/tmp"))
    path = root / "sbds-hil"
    path.mkdir(parents=True, exist_ok=True)
    return path


def _channel(job: TestJob) -> str | None:
    """The bus channel of this worker's HIL: on socketcan without a channel given, a vcan of
    its own (``vcan<N>``, N the worker's name where it is a number, as LocalCluster names
    them: scripts/setup-vcan.sh creates them); otherwise the channel given."""
    if job.channel is not None or BusChoice(job.interface).resolved().interface != "socketcan":
        return job.channel
    worker = _worker()
    name = str(worker.name) if worker is not None else "0"
    return f"{SOCKETCAN_CHANNEL_PREFIX}{int(name) if name.isdigit() else 0}"


def close_session() -> None:
    """Stop this process's HIL session, if any (worker teardown, or after a broken test)."""
    global _SESSION
    with _SESSION_LOCK:
        if _SESSION is not None:
            _SESSION.close()
            _SESSION = None


def run_job(job: TestJob, interrupt: Callable[[], bool] | None = None) -> TestOutcome:
    """Run one test on this worker's HIL (started or restarted as the test needs).

    Never raises for a test that fails on its own: the outcome carries the error, so Dask
    does not retry it. A worker that dies mid-test is Dask's to handle (the test runs again
    elsewhere). ``interrupt`` is asked now and then during the drive; True stops the test
    (the campaign was cancelled).
    """
    global _SESSION
    import socket

    where = f"{socket.gethostname()}:{os.getpid()}"
    spec = job.campaign.test(job.test)
    t0 = time.monotonic()
    with _SESSION_LOCK:
        try:
            if _SESSION is not None and _SESSION.key != _session_key(job, spec):
                _SESSION.close()
                _SESSION = None
            if _SESSION is None:
                _SESSION = _Session(job, spec, _worker_root(), _channel(job))
            _SESSION.runner.interrupt = interrupt
            names, files, faults = _SESSION.run(spec)
        except (SbdsError, OSError) as exc:
            # The HIL may be in any state now: the next test starts a fresh one.
            if _SESSION is not None:
                _SESSION.close()
                _SESSION = None
            return TestOutcome(job.test, {}, [], time.monotonic() - t0, [], where, str(exc).splitlines()[0])
    return TestOutcome(job.test, files, names, time.monotonic() - t0, faults, where)


def _teardown_plugin() -> Any:
    """A Dask worker plugin that stops the worker's HIL when the worker closes."""
    from distributed import WorkerPlugin

    class HilTeardown(WorkerPlugin):
        name = "sbds-hil-teardown"

        def teardown(self, worker: Any) -> None:
            close_session()

    return HilTeardown()


# -- the client side ---------------------------------------------------------------------------


@dataclasses.dataclass
class Cluster:
    """A Dask client with, for ``--workers``, the LocalCluster it owns (a context manager)."""

    client: Any
    local: Any = None

    @property
    def dashboard(self) -> str | None:
        """The dashboard's address (127.0.0.1 for a LocalCluster), or None without one."""
        link = getattr(self.client, "dashboard_link", None)
        return str(link) if link else None

    def workers(self) -> int:
        return len(self.client.scheduler_info().get("workers", {}))

    def close(self) -> None:
        try:
            self.client.close()
        finally:
            if self.local is not None:
                self.local.close()

    def __enter__(self) -> Cluster:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def check_executor_flags(workers: int | None, scheduler: str | None) -> None:
    """One-line errors for ``--workers`` / ``--scheduler``.

    Raises
    ------
    ConfigError
        ``--workers`` below 1, both flags, or a scheduler address that is not ``tcp://HOST:PORT``.
    """
    if workers is not None and scheduler is not None:
        raise ConfigError("--workers and --scheduler exclude each other; give one (or neither, to run serially)")
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers {workers}; allowed: an integer >= 1 (leave it out to run serially)")
    if scheduler is not None:
        host, sep, port = scheduler.removeprefix("tcp://").rpartition(":")
        if not scheduler.startswith("tcp://") or not sep or not host or not port.isdigit():
            raise ConfigError(f"--scheduler {scheduler!r}; allowed: tcp://HOST:PORT of a running dask scheduler")


def add_executor_arguments(parser: Any, what: str = "tests") -> None:
    """Add ``--workers N`` and ``--scheduler tcp://HOST:PORT`` (neither: run in this process)."""
    group = parser.add_argument_group(f"parallel execution of the {what} (Dask distributed; neither flag: one "
                                      "after the other in this process)")
    group.add_argument("--workers", type=int, metavar="N",
                       help="start a local cluster of N worker processes on 127.0.0.1")
    group.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                       help="submit to a running dask scheduler whose workers have this project installed")


def cluster_from_args(args: Any) -> Cluster | None:
    """The cluster ``--workers`` / ``--scheduler`` ask for (started or connected), or None.

    Raises
    ------
    ConfigError
        As :func:`open_cluster`.
    """
    workers, scheduler = getattr(args, "workers", None), getattr(args, "scheduler", None)
    check_executor_flags(workers, scheduler)
    return open_cluster(workers, scheduler) if workers is not None or scheduler is not None else None


def map_tasks(fn: Callable[[Any], Any], items: Iterable[Any], cluster: Cluster | None,
              say: Callable[[str], None] | None = None) -> list[Any]:
    """``[fn(x) for x in items]``: here without a cluster, on it otherwise (:func:`map_on_cluster`)."""
    if cluster is None:
        return [fn(x) for x in items]
    return map_on_cluster(fn, items, cluster, say)


def open_cluster(workers: int | None = None, scheduler: str | None = None) -> Cluster:
    """Connect to ``scheduler``, or start a LocalCluster of ``workers`` processes on 127.0.0.1.

    Raises
    ------
    ConfigError
        Bad flags (:func:`check_executor_flags`), or no scheduler answering at
        ``scheduler`` within :data:`CONNECT_TIMEOUT_S`.
    """
    check_executor_flags(workers, scheduler)
    from distributed import Client, LocalCluster

    logging.getLogger("distributed").setLevel(DASK_LOG_LEVEL)
    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError) as exc:
            raise ConfigError(f"--scheduler {scheduler}: no dask scheduler answered within "
                              f"{CONNECT_TIMEOUT_S:g} s ({type(exc).__name__})") from None
        cluster = Cluster(client)
    else:
        # Processes, one thread each: every worker runs one HIL at a time; environment per
        # worker tells its index (its socketcan channel).
        local = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                             dashboard_address="127.0.0.1:0", silence_logs=DASK_LOG_LEVEL)
        cluster = Cluster(Client(local), local)
    plugin = _teardown_plugin()
    cluster.client.register_plugin(plugin, name=plugin.name)
    return cluster


def _eta(done_walls: Sequence[float], left: int, parallel: int) -> str:
    if not done_walls or left <= 0:
        return "-"
    seconds = sum(done_walls) / len(done_walls) * math.ceil(left / max(parallel, 1))
    return f"{seconds:.0f} s"


def run_on_cluster(cluster: Cluster, campaign: Campaign, params: Any, todo: Sequence[TestSpec], *,
                   interface: str, channel: str | None, accept: Callable[[TestOutcome], str | None],
                   say: Callable[[str], None]) -> dict[str, str]:
    """Run ``todo`` on ``cluster``: lockstep tests in parallel, then real-time ones alone.

    Parameters
    ----------
    accept : callable
        Called in the client with each successful outcome (in completion order): writes
        and checks its files, marks the test done; returns an error line when the
        recordings do not read back (the test then counts as failed).
    say : callable
        Progress lines.

    Returns
    -------
    dict
        Failed test -> why (one line).

    Notes
    -----
    On any exception here (Ctrl-C: KeyboardInterrupt) every test not yet finished is
    cancelled: queued ones never start, running ones stop at their next progress check
    (a cluster-wide :class:`distributed.Event`), and nothing of theirs is written.
    """
    from distributed import Event

    client = cluster.client
    failed: dict[str, str] = {}
    walls: list[float] = []
    lockstep = [t for t in todo if t.clock != "realtime"]
    realtime = [t for t in todo if t.clock == "realtime"]
    total, done = len(todo), 0
    cancel_name = f"sbds-cancel-{uuid.uuid4().hex[:8]}"
    cancel = Event(cancel_name, client=client)
    # One copy of the campaign and the parameters per worker, not one per test.
    campaign_future, params_future = client.scatter([campaign, params], broadcast=True)
    names: dict[str, str] = {}

    def submit(spec: TestSpec) -> Any:
        future = client.submit(_run_scattered, campaign_future, params_future, spec.name, interface, channel,
                               cancel_name, key=f"sbds-test-{spec.name}-{uuid.uuid4().hex[:8]}", pure=False,
                               retries=0)
        names[future.key] = spec.name
        return future

    def settle(future: Any, running: int) -> None:
        nonlocal done
        done += 1
        test = names[future.key]
        try:
            outcome = future.result()
        except Exception as exc:  # e.g. KilledWorker: the worker died on it allowed-failures times
            outcome = TestOutcome(test, {}, [], 0.0, [], "?", f"{type(exc).__name__}: {exc}".splitlines()[0])
        error = outcome.error or accept(outcome)
        if error:
            failed[test] = error
            say(f"  FAILED {test} on {outcome.worker}: {error}")
        else:
            walls.append(outcome.wall_s)
        left = total - done
        parallel = max(cluster.workers(), 1)
        say(f"[{done}/{total}] {test} on {outcome.worker} in {outcome.wall_s:.1f} s; running {running}, "
            f"left {left}, ETA {_eta(walls, left, parallel)}")

    futures: list[Any] = []
    try:
        # Ctrl-C (or SIGTERM) sets a flag the waits below poll: a KeyboardInterrupt raised
        # inside distributed's client machinery could be swallowed there, a flag cannot.
        with stop_on_signals() as stop:
            futures = [submit(spec) for spec in lockstep]
            pending = set(futures)
            while pending:
                finished = _wait_some(pending, stop)
                for future in finished:
                    pending.discard(future)
                    settle(future, min(len(pending), max(cluster.workers(), 1)))
            for spec in realtime:
                say(f"  {spec.name}: real time, alone on the cluster")
                future = submit(spec)
                futures.append(future)
                _wait_some({future}, stop)  # the next starts only after this one
                settle(future, 0)
    except BaseException:
        cancel.set()
        client.cancel(futures, force=True)
        raise
    return failed


#: How often a wait for test results looks at them and at the stop flag [s] (assumed: far
#: below a test's seconds, at once for a person after Ctrl-C).
STOP_POLL_S = 0.05


def _wait_some(futures: set[Any], stop: StopFlag) -> set[Any]:
    """The futures of ``futures`` that have finished, once one has; KeyboardInterrupt when
    ``stop`` is set first."""
    while True:
        finished = {f for f in futures if f.done()}
        if finished:
            return finished
        if stop.requested:
            raise KeyboardInterrupt
        time.sleep(STOP_POLL_S)


def _run_scattered(campaign: Campaign, params: Any, test: str, interface: str, channel: str | None,
                   cancel_name: str) -> TestOutcome:
    from distributed import Event

    event = Event(cancel_name)
    return run_job(TestJob(campaign, params, test, interface, channel), interrupt=event.is_set)


def map_on_cluster(fn: Callable[[Any], Any], items: Iterable[Any], cluster: Cluster,
                   say: Callable[[str], None] | None = None) -> list[Any]:
    """``[fn(x) for x in items]`` on ``cluster``, in the order of ``items`` (sweeps, tuning).

    Progress goes to ``say`` as results arrive (done / left, ETA).
    """
    from distributed import as_completed

    items = list(items)
    client = cluster.client
    futures = client.map(fn, items, pure=False)
    index = {f.key: i for i, f in enumerate(futures)}
    out: list[Any] = [None] * len(items)
    t0 = time.monotonic()
    try:
        for n, future in enumerate(as_completed(futures), 1):
            out[index[future.key]] = future.result()
            if say is not None:
                rate = (time.monotonic() - t0) / n
                say(f"[{n}/{len(items)}] ETA {rate * (len(items) - n):.0f} s")
    except BaseException:
        client.cancel(futures, force=True)
        raise
    return out
