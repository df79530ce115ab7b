"""Run a campaign on the HIL: every test through the rig and DAQ links, recorded crash-safe.

One HIL (``bench.launch.Hil``: firmware in rig mode + controller) serves the whole campaign;
the controller is restarted only when a test needs another law or damping. Per test:
configure the rig, upload the drive, start the DAQ and the drive, stream every DAQ block
into the test's recording (``bench.recorder``) while the CAN traffic is logged, then mark
the test done. An interrupted campaign keeps what it finished: ``--resume`` skips tests
whose recording is complete and runs the rest.

The duty sweep holds one duty per stretch: each stretch is played as its own drive with
the fixed law at the damping the controller's model gives for that duty (the controller
inverts it back to the duty), and the stretches are joined in order.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench.campaign import Campaign, TestSpec
from bench.drivers import DaqDriver, RigDriver
from bench.launch import BusChoice, Hil
from bench.procedures.base import Drive
from bench.recorder import CanLogger, Recorder, can_log_to_blf, git_revision, read_test_recording
from bench.testdata import TestData
from controller.damping import load_actuator_model
from controller.laws import LAWS, preview_flags
from firmware_sim.physics.parameters import SuspensionParameters, write_parameters
from protocols.daq_channels import CHANNELS, SPECIMEN_CHANNELS
from protocols.errors import SbdsError, StreamError
from protocols.value_tables import Mode

#: Wall-clock allowance per second of drive, plus a fixed margin [s] (lockstep runs at
#: least ~2x real time here; UML and loaded machines are slower).
DRIVE_TIMEOUT_PER_S = 20.0
DRIVE_TIMEOUT_MARGIN_S = 60.0


class TestInterrupted(SbdsError):
    """A test was stopped before its end because the campaign was cancelled."""


@dataclasses.dataclass
class RunSummary:
    """What a campaign run did."""

    run_dir: Path
    ran: list[str]
    skipped: list[str]
    failed: dict[str, str]
    wall_s: float


def _say(msg: str) -> None:
    print(f"[sbds-bench] {msg}", flush=True)


class CampaignRunner:
    """Runs the tests of a campaign on one HIL (see the module docstring).

    Parameters
    ----------
    campaign : Campaign
    run_dir : Path
        Created by the caller; every file of the run goes below it.
    params : SuspensionParameters
        The suspension the firmware simulates (written into the run directory).
    bus : BusChoice
    progress : callable
        Receives one line of progress at a time.
    live_monitor : bool
        Also start ``sbds-monitor`` on the HIL's bus (its address goes to ``progress``).
    """

    def __init__(self, campaign: Campaign, run_dir: Path, params: SuspensionParameters, *,
                 bus: BusChoice | None = None, progress: Callable[[str], None] = _say,
                 live_monitor: bool = False) -> None:
        self.campaign = campaign
        # Absolute: the daemons run with their own working directory and get paths under it.
        self.run_dir = Path(run_dir).resolve()
        self.params = params
        self.bus = bus or BusChoice()
        self.say = progress
        self.tests_dir = self.run_dir / "tests"
        self.model = load_actuator_model()
        self._controller_key: tuple[Any, ...] | None = None
        #: Asked during each drive; True stops the test (a cancelled distributed campaign).
        self.interrupt: Callable[[], bool] | None = None
        self.live_monitor = live_monitor

    # -- files ---------------------------------------------------------------------------------
    def recording_path(self, name: str) -> Path:
        return self.tests_dir / f"{name}.rec"

    def done_path(self, name: str) -> Path:
        return self.tests_dir / f"{name}.done.json"

    def is_done(self, name: str) -> bool:
        """A test counts as done when its marker exists and its recording reads back complete."""
        if not self.done_path(name).is_file():
            return False
        paths = json.loads(self.done_path(name).read_text()).get("recordings", [])
        for p in paths:
            rec = read_test_recording(self.tests_dir / p)
            if rec.error is not None or rec.report is None:
                return False
        return bool(paths)

    def write_run_files(self) -> None:
        """The campaign as run, the parameters, the revision (once per run directory)."""
        self.tests_dir.mkdir(parents=True, exist_ok=True)
        if self.campaign.text and not (self.run_dir / "campaign.toml").exists():
            (self.run_dir / "campaign.toml").write_text(self.campaign.text, encoding="utf-8")
        if not (self.run_dir / "parameters.toml").exists():
            write_parameters(self.params, self.run_dir / "parameters.toml", header="parameters of this run")
        info = {"campaign": self.campaign.name, "file": self.campaign.file, "git_revision": git_revision(),
                "python": sys.version.split()[0], "argv": sys.argv, "started_unix_s": time.time()}
        with (self.run_dir / "run.json").open("a", encoding="utf-8") as fh:
            fh.write(json.dumps(info) + "\n")

    # -- HIL -----------------------------------------------------------------------------------
    def _controller_args(self, spec: TestSpec, damping: float | None) -> list[str]:
        law = spec.control_law
        args = ["--clock", spec.clock, "--rate-hz", f"{spec.loop_rate_hz:g}", "--law", law,
                # Regeneration only where the campaign asks for it: the study's comparisons at
                # fixed damping must not depend on the storage (its load box dissipated all).
                "--set", f"modes.allow_regen={str(spec.regen).lower()}"]
        if LAWS[law].needs_state:
            # The controller's own plant model (model-based laws) must be the one fitted;
            # other laws do not read it, so a configuration change restarts no controller.
            args += ["--set", f"sbds={str(spec.configuration == 'sbds').lower()}"]
        if law == "fixed":
            c = damping if damping is not None else (spec.damping_n_s_per_m or self.params.cs)
            args += ["--set", f"laws.fixed.c={c!r}"]
        elif spec.harvest_weight:
            args += ["--set", f"laws.{law}.harvest_weight={spec.harvest_weight!r}"]
        for key, value in preview_flags(law, spec.preview_s).items():  # the test's preview, or none
            args += ["--set", f"{key}={value!r}"]
        for name, value in spec.gains:
            args += ["--set", f"laws.{law}.{name}={value!r}"]
        return args

    def _ensure_controller(self, hil: Hil, spec: TestSpec, damping: float | None = None) -> None:
        args = self._controller_args(spec, damping)
        key = tuple(args)
        if key != self._controller_key:
            t0 = time.monotonic()
            hil.restart_controller(args)
            self._controller_key = key
            # Planned: the firmware's watchdog trips while the old controller is gone.
            with (self.run_dir / "hil" / "restarts.jsonl").open("a", encoding="utf-8") as fh:
                fh.write(json.dumps({"from_mono": t0, "to_mono": time.monotonic(), "args": args}) + "\n")

    def session_key(self, spec: TestSpec) -> tuple[Any, ...]:
        """What one HIL fixes for its lifetime: the clock, the loop rate, the suspension and
        the rig's road preview (the law and the damping change per test with a controller
        restart)."""
        return self.session_key_of(self.params, spec)

    @staticmethod
    def session_key_of(params: SuspensionParameters, spec: TestSpec) -> tuple[Any, ...]:
        """:meth:`session_key` for the run parameters ``params``."""
        return (spec.clock, spec.loop_rate_hz, spec.suspension(params), spec.preview_s)

    def parameters_file(self, spec: TestSpec) -> Path:
        """The parameter file the firmware runs ``spec`` with (its matrix applied)."""
        if not spec.parameters:
            return self.run_dir / "parameters.toml"
        own = spec.suspension(self.params)
        path = self.run_dir / "hil" / f"parameters-{hashlib.sha256(repr(own).encode()).hexdigest()[:12]}.toml"
        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            write_parameters(own, path, header=f"parameters of {spec.name} (campaign matrix)")
        return path

    def start_hil(self, first: TestSpec | None = None) -> Hil:
        """Firmware in rig mode with the clock, loop rate, suspension and road preview of
        ``first`` (default: the campaign's first test), no controller yet."""
        first = first or self.campaign.tests[0]
        fw_args = ["--clock", first.clock, "--rate-hz", f"{first.loop_rate_hz:g}", "--rig-port", "0",
                   "--daq-port", "0", "--params", str(self.parameters_file(first)), "--seed",
                   str(self.campaign.header.defaults.seed), "--preview-s", f"{first.preview_s!r}"]
        hil_dir = self.run_dir / "hil"
        if (hil_dir / "firmware.log").exists():  # an earlier HIL of this run: keep its log
            n = len(list(hil_dir.glob("firmware-*.log"))) + 1
            (hil_dir / "firmware.log").replace(hil_dir / f"firmware-{n}.log")
        hil = Hil(hil_dir, bus=self.bus, firmware_args=fw_args, controller=False,
                  live_monitor=self.live_monitor)
        self._controller_key = None
        hil.start()
        if hil.live_monitor_url:
            self.say(f"live monitor: {hil.live_monitor_url}")
        return hil

    # -- one drive -----------------------------------------------------------------------------
    def play(self, hil: Hil, rig: RigDriver, daq: DaqDriver, spec: TestSpec, drive: Drive, zr_m: np.ndarray,
             path: Path, label: str) -> None:
        """Play one drive and record it to ``path`` (a complete recording or an exception)."""
        channels = SPECIMEN_CHANNELS[drive.rig.specimen]
        tmp = path.with_suffix(".partial")
        if tmp.exists():
            tmp.unlink()
        can_tmp = path.with_suffix(".can.partial")
        if can_tmp.exists():
            can_tmp.unlink()
        rig.set_up(drive.rig)
        rig.upload_drive(zr_m, drive.rate_hz)
        meta = spec.meta(drive, self.params)
        duration = len(zr_m) / drive.rate_hz
        with Recorder(tmp, test=spec.name, protocol=spec.procedure_name, configuration=drive.rig.as_dict(),
                      channels=channels, rate_hz=drive.rate_hz, meta=meta,
                      units={c: CHANNELS[c].unit for c in channels}) as rec, \
                CanLogger(hil.monitor, can_tmp) as canlog:
            canlog.start()
            daq.on_block = rec.add_block
            daq.configure(channels, rate_hz=drive.rate_hz)
            daq.start()
            rig.start()
            last = [0.0]

            def progress(state: Any, waited: float) -> None:
                daq.poll()
                hil.check_children()
                if self.interrupt is not None and self.interrupt():
                    raise TestInterrupted(f"{label}: stopped, the campaign was cancelled")
                if waited - last[0] >= 5.0:
                    last[0] = waited
                    self.say(f"  {label}: {state.name.lower()} after {waited:.0f} s")

            rig.wait_done(DRIVE_TIMEOUT_MARGIN_S + DRIVE_TIMEOUT_PER_S * duration, progress)
            daq.stop()
            rig.stop()
            rec.finish(daq.report, rig_state="DONE", duration_s=duration)
        daq.on_block = None
        tmp.replace(path)
        conv = can_log_to_blf(can_tmp, path.with_suffix(".blf"))
        can_tmp.unlink(missing_ok=True)
        if conv.error is not None:
            self.say(f"  {label}: CAN log: {conv.error}")

    def run_test(self, hil: Hil, rig: RigDriver, daq: DaqDriver, spec: TestSpec) -> list[str]:
        """Run one test (all its drives); returns the recording file names."""
        drive = spec.drive(self.params)
        if not drive.duty_schedule:
            self._ensure_controller(hil, spec)
            path = self.recording_path(spec.name)
            self.play(hil, rig, daq, spec, drive, drive.zr_m, path, spec.name)
            return [path.name]
        names = []
        sched = drive.duty_schedule
        for i, seg in enumerate(sched):
            damping = float(self.model.damping_n_s_per_m(seg.duty, Mode.ENERGY))
            self._ensure_controller(hil, dataclasses.replace(spec, control_law="fixed"), damping)
            # The stretches partition the whole drive (the lead-in goes with the first, the
            # tail with the last), so the joined recording keeps the schedule's time base.
            i0 = 0 if i == 0 else int(round(seg.t_start_s * drive.rate_hz))
            i1 = len(drive.zr_m) if i == len(sched) - 1 else int(round(sched[i + 1].t_start_s * drive.rate_hz))
            path = self.tests_dir / f"{spec.name}.seg{i:02d}.rec"
            self.play(hil, rig, daq, spec, drive, drive.zr_m[i0:i1], path,
                      f"{spec.name} duty {seg.duty:.2f}")
            names.append(path.name)
        return names

    # -- the campaign --------------------------------------------------------------------------
    def pending(self, *, resume: bool = True, only: Sequence[str] | None = None) -> tuple[list[TestSpec], list[str]]:
        """The tests still to run, in run order, and the names of those skipped as done
        (``resume``).

        The order, the one both the serial run and a cluster's submission use: tests that
        share a HIL's settings (:meth:`session_key`) next to each other, groups in order of
        first appearance; within a group, tests that one controller can run together (a
        controller restart costs its start-up, ~2 s). The serial run then starts one HIL per
        group; a cluster's workers, which take tests in submission order, restart theirs
        (~2-3 s) only where a group ends instead of at nearly every test. Results do not
        depend on the order: each drive starts the plant, the actuator and the ECU afresh.
        """
        todo = [t for t in self.campaign.tests if only is None or t.name in only]
        skipped = [t.name for t in todo if resume and self.is_done(t.name)]
        todo = sorted(todo, key=lambda t: self._controller_args(t, None))
        group: dict[tuple[Any, ...], int] = {}
        for spec in todo:
            group.setdefault(self.session_key(spec), len(group))
        todo = sorted(todo, key=lambda s: group[self.session_key(s)])
        return [t for t in todo if t.name not in skipped], skipped

    def mark_done(self, name: str, recordings: Sequence[str], wall_s: float) -> None:
        """Write the test's done marker (atomically: a marker names complete recordings only)."""
        marker = {"test": name, "recordings": list(recordings), "wall_s": wall_s}
        tmp = self.done_path(name).with_suffix(".tmp")
        tmp.write_text(json.dumps(marker))
        os.replace(tmp, self.done_path(name))

    def run(self, *, resume: bool = True, only: Sequence[str] | None = None) -> RunSummary:
        """Run every test not yet done (all of them with ``resume=False``), one after the
        other on one HIL."""
        start = time.monotonic()
        self.write_run_files()
        todo, skipped = self.pending(resume=resume, only=only)
        for name in skipped:
            self.say(f"skip {name} (done)")
        ran, failed = [], {}
        session: HilSession | None = None
        try:
            for n, spec in enumerate(todo, 1):
                if session is None or session.key != self.session_key(spec):
                    if session is not None:
                        session.close(planned_restart=True)
                    session = HilSession(self, spec)
                    self.say(f"rig {session.identity} on {session.ports['rig']}, DAQ on {session.ports['daq']}")
                t0 = time.monotonic()
                self.say(f"[{n}/{len(todo)}] {spec.name}")
                try:
                    names = session.run(spec)
                except (StreamError, SbdsError) as exc:
                    failed[spec.name] = str(exc).splitlines()[0]
                    self.say(f"  FAILED {spec.name}: {failed[spec.name]}")
                    session.stop_drive()
                    continue
                self.mark_done(spec.name, names, time.monotonic() - t0)
                ran.append(spec.name)
                self.say(f"  done in {time.monotonic() - t0:.1f} s")
        finally:
            if session is not None:
                session.close()
        return RunSummary(self.run_dir, ran, skipped, failed, time.monotonic() - start)

    def run_distributed(self, cluster: Any, *, resume: bool = True, only: Sequence[str] | None = None,
                        bus: BusChoice | None = None) -> RunSummary:
        """Run every test not yet done on a Dask cluster (:mod:`bench.executor`): each
        outcome's files are written here, read back, and only then marked done."""
        from bench.executor import run_on_cluster

        start = time.monotonic()
        self.write_run_files()
        todo, skipped = self.pending(resume=resume, only=only)
        for name in skipped:
            self.say(f"skip {name} (done)")
        ran: list[str] = []
        faults_path = self.run_dir / "hil" / "worker_faults.txt"
        faults_path.parent.mkdir(parents=True, exist_ok=True)

        def accept(outcome: Any) -> str | None:
            for name, data in outcome.files.items():
                tmp = self.tests_dir / f"{name}.arriving"
                tmp.write_bytes(data)
                os.replace(tmp, self.tests_dir / name)
            for name in outcome.recordings:
                rec = read_test_recording(self.tests_dir / name)
                if rec.error is not None or rec.report is None:
                    return f"{name} did not read back: {rec.error or 'incomplete'}"
            if outcome.faults:
                with faults_path.open("a", encoding="utf-8") as fh:
                    fh.writelines(f"{outcome.test} on {outcome.worker}: {f}\n" for f in outcome.faults)
            self.mark_done(outcome.test, outcome.recordings, outcome.wall_s)
            ran.append(outcome.test)
            return None

        choice = bus or self.bus
        failed = run_on_cluster(cluster, self.campaign, self.params, todo, interface=choice.interface,
                                channel=choice.channel, accept=accept, say=self.say) if todo else {}
        return RunSummary(self.run_dir, ran, skipped, failed, time.monotonic() - start)


class HilSession:
    """One HIL (firmware in rig mode, the controller) with its rig and DAQ clients, for the
    tests that share its :meth:`CampaignRunner.session_key`.

    Parameters
    ----------
    runner : CampaignRunner
        Whose run directory, bus and test procedures it uses.
    first : TestSpec
        The first test it will run (its settings start the firmware).
    """

    def __init__(self, runner: CampaignRunner, first: TestSpec) -> None:
        self.runner = runner
        self.key = runner.session_key(first)
        self.hil = runner.start_hil(first)
        self.rig: RigDriver | None = None
        self.daq: DaqDriver | None = None
        try:
            self.ports = self.hil.firmware_ports()
            self.rig = RigDriver(f"socket://{self.ports['rig']}").__enter__()
            self.daq = DaqDriver(f"socket://{self.ports['daq']}").__enter__()
            self.identity = self.rig.identify()
        except BaseException:
            self.close()
            raise

    def run(self, spec: TestSpec) -> list[str]:
        """Run one test (:meth:`CampaignRunner.run_test`); returns its recording names."""
        assert self.rig is not None and self.daq is not None
        return self.runner.run_test(self.hil, self.rig, self.daq, spec)

    def stop_drive(self) -> None:
        """After a failed test: stop whatever the rig still plays and the acquisition, so
        the next test can configure both (a DAQ left running refuses every configure)."""
        if self.daq is not None:
            self.daq.on_block = None  # the failed test's recorder is closed
        for instrument in (self.rig, self.daq):
            try:
                if instrument is not None:
                    instrument.stop()
            except (SbdsError, OSError):
                pass

    def close(self, *, planned_restart: bool = False) -> None:
        """Stop the clients and the HIL (idempotent). The watchdog trips of the teardown are
        planned (the controller goes first), logged so the report does not count them."""
        for client in (self.daq, self.rig):
            if client is not None:
                try:
                    client.__exit__(None, None, None)
                except (SbdsError, OSError):
                    pass
        self.daq = self.rig = None
        if self.hil is None:
            return
        t0 = time.monotonic()
        restarts = self.runner.run_dir / "hil" / "restarts.jsonl"
        restarts.parent.mkdir(parents=True, exist_ok=True)
        try:
            self.hil.stop()
        finally:
            self.hil = None
            with restarts.open("a", encoding="utf-8") as fh:
                fh.write(json.dumps({"from_mono": t0, "to_mono": time.monotonic() if planned_restart else math.inf,
                                     "args": ["hil restart" if planned_restart else "teardown"]},
                                    allow_nan=True) + "\n")


# -- reading a run back -----------------------------------------------------------------------------


def _test_data(spec: TestSpec, recordings: list[Path], params: SuspensionParameters) -> TestData:
    parts = [read_test_recording(p) for p in recordings]
    faults, gaps = [], []
    arrays: dict[str, list[np.ndarray]] = {}
    offset = 0.0
    rate = None
    meta: dict[str, Any] = {}
    for path, rec in zip(recordings, parts):
        if rec.error is not None:
            faults.append(f"{path.name}: {rec.error}")
        if rec.samples is None:
            faults.append(f"{path.name}: no DAQ data")
            continue
        rate = rec.samples.rate_hz
        meta = dict(rec.header.get("meta", {}))
        report = rec.report or {}
        counts = report.get("counts", {})
        bad = {k: v for k, v in counts.items() if v and k not in ("blocks", "accepted")}
        if bad:
            faults.append(f"{path.name}: DAQ stream {bad}")
        for start, length in rec.samples.gaps:
            gaps.append((offset + start / rate, offset + (start + length) / rate))
        n = len(rec.samples.valid)
        for ch, data in rec.samples.data.items():
            arrays.setdefault(ch, []).append(np.asarray(data, dtype=float))
        offset += n / rate
    channels = {ch: np.concatenate(v) for ch, v in arrays.items()}
    if "exciter_disp" not in channels and "buffer_disp" in channels:
        channels["exciter_disp"] = channels["buffer_disp"]
    return TestData(spec.name, spec.procedure_name, spec.configuration, meta or spec.meta(spec.drive(params), params),
                    float(rate or spec.rate_hz), channels, gaps, faults)


def load_run_tests(campaign: Campaign, run_dir: Path, params: SuspensionParameters) -> list[TestData]:
    """TestData of every test of ``campaign`` that is done in ``run_dir``."""
    out = []
    tests_dir = Path(run_dir) / "tests"
    for spec in campaign.tests:
        marker = tests_dir / f"{spec.name}.done.json"
        if not marker.is_file():
            continue
        names = json.loads(marker.read_text())["recordings"]
        out.append(_test_data(spec, [tests_dir / n for n in names], params))
    return out


def hil_faults(run_dir: Path) -> list[str]:
    """Watchdog trips the firmware logged during the run, except those of planned controller
    restarts (between tests, when a test needs another law or damping)."""
    from runtime.logfmt import parse_line

    hil_dir = Path(run_dir) / "hil"
    planned = []
    if (hil_dir / "restarts.jsonl").is_file():
        planned = [json.loads(line) for line in (hil_dir / "restarts.jsonl").read_text().splitlines() if line]
    out = []
    for log in sorted(hil_dir.glob("firmware*.log")):
        for line in log.read_text(errors="replace").splitlines():
            ev = parse_line(line)
            if ev.get("event") != "watchdog":
                continue
            mono = float(ev.get("mono", "nan"))
            if any(r["from_mono"] <= mono <= r["to_mono"] + 1.0 for r in planned):
                continue
            # Which watchdog and how long it waited: the ECU's command timeout, or (lockstep)
            # the firmware's bound on an unanswered sample.
            why = f"no command for {ev.get('silent_ms', '?')} ms" + (f", {ev['reason']}" if ev.get("reason") else "")
            out.append(f"{log.stem}: watchdog tripped to PASSIVE at plant time {ev.get('plant_time_s')} s ({why})")
    worker_faults = hil_dir / "worker_faults.txt"  # the same, reported by Dask workers (bench.executor)
    if worker_faults.is_file():
        out += [line for line in worker_faults.read_text(errors="replace").splitlines() if line]
    return out
