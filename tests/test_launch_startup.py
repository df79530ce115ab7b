"""The HIL's start-up wait (bench/launch.py): a slow but live daemon is waited for, a dead or
silent one is reported by name.

CI once failed on UML's one vCPU: both daemons were alive, importing and compiling, when the
single 30 s bound from spawn ran out. The VALID bound now starts once each daemon has logged
its ``start`` line; the wait for that line is a hang guard. These tests use stand-in
children (a few lines of Python that log like the daemons) that start when the test tells
them to, on a line of their stdin, so no test waits on the wall clock for its outcome.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from bench import launch
from bench.launch import Child, Hil, HilError

#: A stand-in daemon: logs ``importing``, waits for a line on stdin, logs its start line,
#: then stays alive until its stdin closes (or it is killed).
DAEMON = ("import sys; print('importing', flush=True); sys.stdin.readline(); "
          "print('ts=1 proc=stand-in level=info event=start', flush=True); sys.stdin.read()")


def _child(tmp_path: Path, name: str, code: str) -> Child:
    log_path = tmp_path / f"{name}.log"
    fh = log_path.open("wb")
    proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=fh,
                            stderr=subprocess.STDOUT)
    return Child(name, proc, log_path, fh)


def _hil(tmp_path: Path, **codes: str) -> Hil:
    hil = Hil(tmp_path, startup_timeout_s=0.01)
    hil.children = {name: _child(tmp_path, name, code) for name, code in codes.items()}
    return hil


def _release(child: Child) -> None:
    child.proc.stdin.write(b"go\n")
    child.proc.stdin.flush()


def _stop(hil: Hil) -> None:
    for child in hil.children.values():
        child.proc.kill()
        child.proc.wait()
        child.proc.stdin.close()
        child._fh.close()


def test_a_daemon_slower_than_the_valid_bound_is_waited_for(tmp_path, monkeypatch):
    hil = _hil(tmp_path, firmware=DAEMON, controller=DAEMON)
    polls: list[int] = []
    wait_one_poll = hil._pause  # the launcher's own poll interval
    release_at = {3: "firmware", 6: "controller"}  # polls of the wait, as slow "imports"

    def pause() -> None:
        polls.append(len(polls) + 1)
        if len(polls) in release_at:
            _release(hil.children[release_at[len(polls)]])
        wait_one_poll()

    monkeypatch.setattr(hil, "_pause", pause)
    try:
        hil.wait_started()  # the VALID bound given to this Hil is 0.01 s
        assert len(polls) >= 6, f"returned after {len(polls)} polls, before the controller started"
        assert all(c.events("start") for c in hil.children.values())
    finally:
        _stop(hil)


def test_a_live_daemon_that_never_starts_is_named_after_the_hang_guard(tmp_path, monkeypatch):
    monkeypatch.setattr(launch, "CHILD_START_TIMEOUT_S", 0.5)
    hil = _hil(tmp_path, firmware=DAEMON, controller=DAEMON)
    _release(hil.children["firmware"])
    try:
        with pytest.raises(HilError, match=r"^controller logged no start line within 0.5 s \(importing\)"):
            hil.wait_started()
    finally:
        _stop(hil)


def test_a_daemon_that_dies_before_it_starts_is_reported_at_once(tmp_path):
    hil = _hil(tmp_path, firmware="import sys; print('bad flag', flush=True); sys.exit(2)", controller=DAEMON)
    try:
        with pytest.raises(HilError, match=r"^firmware exited with 2: bad flag"):
            hil.wait_started()
    finally:
        _stop(hil)


def test_the_hil_processes_start_without_python_cans_mdf4_support(tmp_path):
    # runtime/lean_start.py: the bridge, the firmware and the controller keep asammdf (and
    # pandas) out; either would show as a mapped pandas extension module in the process.
    with Hil(tmp_path, firmware_args=["--clock", "lockstep", "--rig-port", "0", "--daq-port", "0"],
             controller_args=["--clock", "lockstep"]) as hil:
        assert hil.bridge is not None and hil.bridge.pid is not None
        pids = {"bridge": hil.bridge.pid, **{name: child.proc.pid for name, child in hil.children.items()}}
        assert set(pids) == {"bridge", "firmware", "controller"}
        maps = {name: Path(f"/proc/{pid}/maps").read_text() for name, pid in pids.items()}
    assert {name: "pandas" in text or "asammdf" in text for name, text in maps.items()} == dict.fromkeys(pids, False)


def test_a_preview_beyond_what_a_law_takes_is_one_line_before_anything_starts(tmp_path, capsys):
    code = launch.main(["--preview-s", "2", "--run-s", "1", "--workdir", str(tmp_path / "hil")])  # (no hang if it ran)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--preview-s: 2 s; allowed: 0 (none) .. 1 s" in err[0]
    assert not (tmp_path / "hil").exists()  # no HIL started
