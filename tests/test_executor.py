"""Campaigns on Dask distributed (bench.executor): bad flags, a real three-process cluster
with a worker killed mid-campaign, results equal to a serial run, nothing left behind.

The cluster is the stock one a user starts by hand: ``dask scheduler`` and two
``dask worker`` processes on 127.0.0.1; the campaign is submitted with ``--scheduler``.
"""

from __future__ import annotations

import json
import queue
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from bench.cli import main

ROOT = Path(__file__).resolve().parents[1]
QUICK = ROOT / "bench" / "campaigns" / "quick.toml"
#: Bound on a campaign or a cluster coming up, only so that a broken run cannot hang CI [s].
HANG_BOUND_S = 600.0


def _lines_of(proc: subprocess.Popen[str], hang_bound_s: float) -> Iterator[str]:
    """The lines of ``proc``'s stdout as they come, until it closes; fails the test (a hang
    guard, not a timing check) when no line came for ``hang_bound_s``."""
    lines: queue.Queue[str | None] = queue.Queue()

    def pump() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.put(line)
        lines.put(None)

    threading.Thread(target=pump, name="campaign-stdout", daemon=True).start()
    while True:
        try:
            line = lines.get(timeout=hang_bound_s)
        except queue.Empty:
            pytest.fail(f"the campaign printed nothing for {hang_bound_s:g} s")
        if line is None:
            return
        yield line
#: Bound on the cluster's start-up [s].
CLUSTER_UP_S = 120.0


def run_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    try:
        code = main(argv)
    except SystemExit as exc:
        code = int(exc.code or 0)
    cap = capsys.readouterr()
    return code, cap.out, cap.err.strip()


def _closed_port() -> int:
    """A 127.0.0.1 port nobody listens on (bound, then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


BAD_FLAGS = {
    "zero_workers": (["--workers", "0"], "--workers 0; allowed: an integer >= 1"),
    "negative_workers": (["--workers", "-2"], "--workers -2; allowed: an integer >= 1"),
    "both": (["--workers", "2", "--scheduler", "tcp://127.0.0.1:8786"], "--workers and --scheduler exclude"),
    "not_tcp": (["--scheduler", "127.0.0.1:8786"], "allowed: tcp://HOST:PORT"),
    "no_port": (["--scheduler", "tcp://127.0.0.1"], "allowed: tcp://HOST:PORT"),
}


@pytest.mark.parametrize("case", sorted(BAD_FLAGS))
def test_bad_executor_flags_are_one_line_exit_2_and_write_nothing(case, tmp_path, capsys):
    flags, expected = BAD_FLAGS[case]
    out = tmp_path / "run"
    code, _, err = run_cli(["run", str(QUICK), "--out", str(out), *flags], capsys)
    assert code == 2 and len(err.splitlines()) == 1, err
    assert expected in err, err
    assert not out.exists()


def test_unreachable_scheduler_is_one_line_exit_2_and_writes_nothing(tmp_path):
    # In a process of its own: a Dask client keeps an event-loop thread for the process.
    address = f"tcp://127.0.0.1:{_closed_port()}"
    out = tmp_path / "run"
    t0 = time.monotonic()
    done = subprocess.run([sys.executable, "-m", "bench.cli", "run", str(QUICK), "--out", str(out), "--scheduler",
                           address], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    err = done.stderr.strip()
    print(f"unreachable scheduler answered in {time.monotonic() - t0:.1f} s: {err}")
    assert done.returncode == 2 and len(err.splitlines()) == 1, err
    assert f"--scheduler {address}: no dask scheduler answered" in err
    assert not out.exists()


# -- a real cluster ------------------------------------------------------------------------------


def _results(run_dir: Path) -> dict:
    data = json.loads((run_dir / "results.json").read_text())
    data.pop("timing", None)  # wall-clock times of this run
    return data


def _own_processes(marker: str) -> list[str]:
    """Live processes (command lines) whose command line or environment mentions ``marker``
    (a path of this test: every process of the campaign inherits ``TMPDIR`` from it)."""
    out = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            env = Path(f"/proc/{pid}/environ").read_bytes().decode(errors="replace")
            state = Path(f"/proc/{pid}/stat").read_text().split(") ", 1)[1][:1]
        except OSError:
            continue
        if state != "Z" and (marker in cmd or marker in env):
            out.append(f"{pid}: {cmd[:160]}")
    return out


def _wait_for(predicate, bound_s: float, what: str) -> None:
    deadline = time.monotonic() + bound_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} within {bound_s:g} s")
        time.sleep(0.1)


@pytest.mark.slow
def test_campaign_on_a_three_process_cluster_survives_a_killed_worker(tmp_path):
    bench = [sys.executable, "-m", "bench.cli"]
    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    worker = [sys.executable, "-m", "distributed.cli.dask_worker"]
    env = {**os.environ, "TMPDIR": str(tmp_path), "PYTHONPATH": str(ROOT)}
    serial = tmp_path / "serial"
    done = subprocess.run([*bench, "run", str(QUICK), "--out", str(serial)], env=env, capture_output=True,
                          text=True, timeout=HANG_BOUND_S)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]

    scheduler_file = tmp_path / "scheduler.json"
    procs: list[subprocess.Popen[str]] = []
    try:
        procs.append(subprocess.Popen([*dask, "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                                       "--scheduler-file", str(scheduler_file)], env=env,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, text=True))
        _wait_for(scheduler_file.exists, CLUSTER_UP_S, "scheduler file written")
        address = json.loads(scheduler_file.read_text())["address"]
        for n in range(2):
            local = tmp_path / f"worker{n}"
            procs.append(subprocess.Popen([*worker, "--scheduler-file", str(scheduler_file), "--nthreads", "1",
                                           "--no-nanny", "--no-dashboard", "--name", str(n), "--host",
                                           "127.0.0.1", "--local-directory", str(local)], env=env,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, text=True))
        from distributed import Client

        with Client(address, timeout=30) as client:
            client.wait_for_workers(2, timeout=CLUSTER_UP_S)

        run = tmp_path / "cluster"
        campaign = subprocess.Popen([*bench, "run", str(QUICK), "--out", str(run), "--scheduler", address],
                                    env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        procs.append(campaign)
        lines: list[str] = []
        killed = False
        for line in _lines_of(campaign, HANG_BOUND_S):
            lines.append(line)
            # After the first finished test, worker 1 is busy with one: kill it mid-test.
            if not killed and line.startswith("[sbds-bench] [1/"):
                procs[2].send_signal(signal.SIGKILL)
                procs[2].wait(timeout=30)
                killed = True
        code = campaign.wait(timeout=60)
        text = "".join(lines)
        print(text[-3000:])
        assert killed, text[-2000:]
        assert code == 0, text[-2000:]
    finally:
        for proc in reversed(procs):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(timeout=30)
    # Every test once: one marker each, recordings complete, results equal to the serial run.
    markers = sorted(p.name for p in (run / "tests").glob("*.done.json"))
    assert markers == sorted(p.name for p in (serial / "tests").glob("*.done.json"))
    assert not list((run / "tests").glob("*.arriving"))
    assert _results(run) == _results(serial)
    # The killed worker's HIL stopped with it (its children watch their stdin).
    _wait_for(lambda: not _own_processes(str(tmp_path / "worker")), 30.0, "no HIL process of a worker left")


@pytest.mark.slow
def test_ctrl_c_cancels_a_local_cluster_campaign_and_leaves_nothing_running(tmp_path):
    env = {**os.environ, "TMPDIR": str(tmp_path), "PYTHONPATH": str(ROOT)}
    run = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "bench.cli", "run", str(QUICK), "--out", str(run),
                             "--workers", "2"], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("[sbds-bench] [1/"):
                proc.send_signal(signal.SIGINT)
                break
        rest = proc.communicate(timeout=120)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
    text = "".join(lines) + (rest or "")
    print(text[-2000:])
    assert proc.returncode == 130, text[-2000:]
    assert "interrupted" in text
    # Nothing of the campaign runs on: no worker, no firmware, controller or bridge.
    _wait_for(lambda: not _own_processes(str(tmp_path)), 30.0, "every process of the campaign gone")
    # Tests that were cancelled wrote nothing; the finished one is complete.
    for marker in (run / "tests").glob("*.done.json"):
        for name in json.loads(marker.read_text())["recordings"]:
            assert (run / "tests" / name).is_file()
    assert not list((run / "tests").glob("*.arriving"))


@pytest.mark.slow
def test_theory_sweep_on_two_local_workers_equals_the_serial_sweep(tmp_path):
    cmd = [sys.executable, "-m", "bench.theory", "sweep", "--param", "Mh", "--values", "0.02,0.04,0.06", "--json"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    serial = subprocess.run([*cmd, "--out", str(tmp_path / "a")], capture_output=True, text=True, env=env,
                            timeout=HANG_BOUND_S)
    parallel = subprocess.run([*cmd, "--out", str(tmp_path / "b"), "--workers", "2"], capture_output=True,
                              text=True, env=env, timeout=HANG_BOUND_S)
    assert serial.returncode == 0 and parallel.returncode == 0, serial.stderr[-1000:] + parallel.stderr[-1000:]
    assert json.loads(parallel.stdout) == json.loads(serial.stdout)
    assert "[3/3]" in parallel.stderr  # progress as the values come back


@pytest.mark.parametrize("module", ["firmware_sim.process", "controller.daemon"])
def test_a_daemon_started_with_exit_with_parent_stops_when_its_stdin_closes(module):
    # What keeps a killed worker's HIL from running on as orphans on a bus without a bridge
    # (socketcan; over the bridge the relay's own end-of-stdin stops the bus too): the
    # launcher holds the write end of the daemon's stdin.
    args = [sys.executable, "-m", module, "-i", "virtual", "-c", f"exit-with-parent-{module}", "--clock", "lockstep",
            "--exit-with-parent"]
    proc = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        assert proc.stderr is not None and proc.stdin is not None
        for line in proc.stderr:  # up: its start event is logged
            if "event=start" in line:
                break
        proc.stdin.close()
        code = proc.wait(timeout=60.0)  # a bound against a hang only
        rest = proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
        proc.stderr.close()  # type: ignore[union-attr]
    assert code == 0, f"{module} did not stop with its stdin"
    assert "event=stop" in rest
