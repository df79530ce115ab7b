"""The rig as an instrument: exciter state machine, DAQ blocks, servers and drivers on 127.0.0.1.

In-process: a :class:`RigStation` serviced by a loop thread (as the firmware process does),
driven through :class:`RigDriver` / :class:`DaqDriver` over pyserial ``socket://``. One
multi-process test runs ``python -m firmware_sim.process`` with a load box through a drive.
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bench.drivers import DaqDriver, RigDriver, RigError
from firmware_sim.actuator.circuit import Actuator
from firmware_sim.actuator.datasheet import load_datasheet
from firmware_sim.daq import Acquisition, DaqRequestError
from firmware_sim.exciter import BufferBench, Exciter, resample_drive
from firmware_sim.instruments import FaultInjection, ListenError, RigStation
from firmware_sim.physics.buffer import BufferSpecimen, load_buffer
from firmware_sim.physics.parameters import load_parameters
from firmware_sim.simulator import FirmwareSim
from protocols.daq_channels import SUSPENSION_CHANNELS
from protocols.daq_wire import SampleBlock, encode_frame
from protocols.errors import StreamError
from protocols.rig_wire import RigSetup, RigState, ScpiCode, Specimen
from protocols.value_tables import Mode

ROOT = Path(__file__).resolve().parents[1]
#: Bound on every wait of these tests [s]; nothing here normally takes more than a second.
WAIT_S = 30.0
#: The paper's buffer with a 2 kg plate, for closed-form checks.
BUFFER = BufferSpecimen(kb=386e3, cb=603.0, hb=0.61, mb=2.0)


def sine_drive(freq_hz: float, amplitude_m: float, duration_s: float, rate_hz: float = 10_000.0) -> np.ndarray:
    t_s = np.arange(int(round(duration_s * rate_hz)) + 1) / rate_hz
    return amplitude_m * np.sin(2 * np.pi * freq_hz * t_s)


class Bench:
    """A station serviced by a loop thread, and the two drivers connected to it."""

    def __init__(self, **station_kwargs: Any) -> None:
        self.sim = FirmwareSim(np.zeros(2), log=True)
        self.exciter = Exciter(self.sim, buffer=load_buffer())
        self.station = RigStation(self.exciter, **station_kwargs).start()
        self.steps_per_period = 20  # 0 freezes a running drive (commands are still serviced)
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._loop, name="test-rig-loop")
        self._thread.start()
        assert self.station.rig is not None and self.station.daq is not None
        self.rig_url = f"socket://127.0.0.1:{self.station.rig.address[1]}"
        self.daq_url = f"socket://127.0.0.1:{self.station.daq.address[1]}"
        self.rig = RigDriver(self.rig_url)
        self.daq = DaqDriver(self.daq_url)

    def _loop(self) -> None:
        try:
            while not self._stop.is_set():
                if not self.station.period(self.steps_per_period):
                    self.station.wait_for_input(0.05)  # idle: wake on the next command
        except BaseException as exc:  # kept for the test, raised by stop_station
            self._error = exc

    def stop_station(self) -> None:
        self._stop.set()
        self.station.input_event.set()
        self._thread.join()
        self.station.stop()
        if self._error is not None:
            raise self._error

    def close(self) -> None:
        self.rig.close()
        self.daq.close()
        self.stop_station()

    def run_drive(self, drive_m: np.ndarray, rate_hz: float = 10_000.0) -> list[SampleBlock]:
        self.rig.upload_drive(drive_m, rate_hz)
        self.daq.start()
        self.rig.start()
        self.rig.wait_done(WAIT_S, progress=lambda *_: self.daq.poll())
        return self.daq.stop()


@pytest.fixture
def bench() -> Iterator[Bench]:
    b = Bench()
    try:
        yield b
    finally:
        b.close()


# --- units: drive, buffer, acquisition -------------------------------------------------------

def test_drive_is_resampled_linearly_to_the_plant_step() -> None:
    drive = np.array([0.0, 0.01, -0.01, 0.0])
    zr = resample_drive(drive, 1000.0, 1e-4)
    assert len(zr) == 31
    np.testing.assert_allclose(zr, np.interp(np.arange(31) * 1e-4, np.arange(4) / 1000.0, drive))
    same = np.linspace(0, 0.01, 11)
    assert resample_drive(same, 10_000.0, 1e-4) is not same
    np.testing.assert_array_equal(resample_drive(same, 10_000.0, 1e-4), same)


def test_buffer_bench_force_is_kb_x_plus_cb_v_plus_plate_inertia() -> None:
    x = np.array([0.0, 1e-3, 3e-3])
    b = BufferBench(x, 1e-4, BUFFER)
    b.advance(2)
    v1, v2 = 1e-3 / 1e-4, 2e-3 / 1e-4
    force_n = 386e3 * 3e-3 + 603.0 * v2 + 2.0 * (v2 - v1) / 1e-4
    np.testing.assert_allclose(b.daq_row(), [3e-3, force_n, 3e-3, force_n])


def test_acquisition_cuts_numbered_blocks_and_flushes_the_rest() -> None:
    acq = Acquisition(10_000.0, block_samples=4)
    with pytest.raises(DaqRequestError, match="divided by a whole number"):
        acq.configure(["buffer_disp"], 3000.0)
    with pytest.raises(DaqRequestError, match="unknown channel 'nope'"):
        acq.configure(["nope"], 10_000.0)
    acq.configure(["buffer_force", "sprung_acc", "buffer_disp"], 5000.0)
    bench = BufferBench(np.arange(21) * 1e-4, 1e-4, BUFFER)
    acq.start(bench.daq_channels)
    with pytest.raises(DaqRequestError, match="only while stopped"):
        acq.configure(["buffer_disp"], 10_000.0)
    for n in (1, 3, 7, 9):  # periods of any length: the divisor's phase carries over
        rows = np.empty((n, len(bench.daq_channels)))
        bench.advance(n, rows)
        acq.take_rows(rows, bench.daq_columns)
    acq.stop()
    blocks = acq.take_blocks()
    assert [(b.seq, b.t0_s, b.n_samples) for b in blocks] == [(0, 0.0, 4), (1, 8e-4, 4), (2, 16e-4, 2)]
    samples = np.concatenate([b.samples for b in blocks])
    np.testing.assert_allclose(samples[:, 2], (np.arange(10) * 2 + 2) * 1e-4, rtol=1e-6)  # every 2nd step
    assert np.isnan(samples[:, 1]).all()  # the buffer bench has no sprung mass


# --- the station through its drivers -------------------------------------------------------------

def test_a_drive_end_to_end_matches_the_simulation_log(bench: Bench) -> None:
    assert bench.rig.identify().startswith("SBDS-HIL,")
    assert bench.rig.state() is RigState.IDLE
    bench.rig.configure(sbds=True, sprung="FREE", tbar=True)
    bench.daq.configure(SUSPENSION_CHANNELS, 10_000.0)
    drive = sine_drive(5.0, 0.02, 0.5)
    blocks = bench.run_drive(drive)
    assert bench.rig.state() is RigState.DONE
    assert bench.daq.report.clean, bench.daq.report.summary()
    assert [b.seq for b in blocks] == list(range(5))
    samples = bench.daq.assembled()
    n = len(drive) - 1  # one sample after every plant step
    assert samples.valid.size == n and samples.valid.all() and samples.gaps == []
    log = bench.sim.log.arrays()
    assert len(log["t_s"]) == n
    for daq_name, log_name in (("exciter_disp", "zr_m"), ("sprung_acc", "sprung_acc"), ("deflection", "deflection"),
                               ("dynamic_load", "dynamic_load"), ("inertial_acc", "inertial_acc"),
                               ("absorber_force", "absorber_force"), ("sbds_deformation", "sbds_deformation"),
                               ("motor_current", "current_a")):
        np.testing.assert_array_equal(samples.data[daq_name], log[log_name].astype(np.float32), err_msg=daq_name)
    np.testing.assert_array_equal(samples.data["exciter_disp"], drive[1:].astype(np.float32))
    # The wheel pad load is the dynamic load times the static weight, opposite sign.
    weight_n = bench.sim.params.total_mass_kg * 9.80665
    np.testing.assert_allclose(samples.data["exciter_force"], -log["dynamic_load"] * weight_n, rtol=1e-5, atol=1e-2)
    assert np.ptp(samples.data["motor_voltage"]) > 0 and np.ptp(samples.data["rocker_angle"]) > 0
    # The ledger as channels: cumulative, as the actuator keeps it, and it balances.
    led = bench.sim.actuator.ledger
    for channel, joules in (("energy_in", led.mechanical_in_j), ("energy_stored", led.stored_j),
                            ("heat_total", led.heat_j), ("heat_rb", led.rb_j), ("heat_rm", led.motor_copper_j),
                            ("heat_rh", led.rh_j)):
        assert samples.data[channel][-1] == pytest.approx(joules, rel=1e-6, abs=1e-6), channel
        assert np.all(np.diff(samples.data[channel].astype(float)) >= 0), channel
    assert led.rb_j > 0  # booted PASSIVE: the drive's power went into Rb
    residual = samples.data["energy_in"].astype(float) - samples.data["energy_stored"] - samples.data["heat_total"]
    assert np.max(np.abs(residual)) <= 1e-5 * led.mechanical_in_j
    bench.rig.stop()
    assert bench.rig.state() is RigState.IDLE


def test_the_set_up_reaches_the_plant_and_a_slower_drive_is_resampled(bench: Bench) -> None:
    bench.rig.configure(sbds=False, sprung="FIXED", tbar=False)
    bench.daq.configure(["sprung_acc", "sprung_disp", "exciter_disp", "sbds_deformation"], 2000.0)
    drive = sine_drive(2.0, 0.03, 0.2, rate_hz=1000.0)
    bench.run_drive(drive, rate_hz=1000.0)
    assert (bench.sim.configuration, bench.sim.sprung_fixed, bench.sim.torsion_bar) == ("original", True, False)
    assert bench.sim.plant.net.name == "original-fixed"
    samples = bench.daq.assembled()
    assert samples.rate_hz == 2000.0 and samples.valid.size == 400  # 0.2 s at 2 kHz
    assert not samples.data["sprung_disp"].any() and not samples.data["sprung_acc"].any()
    assert not samples.data["sbds_deformation"].any()  # no SBDS fitted
    zr = resample_drive(drive, 1000.0, 1e-4)
    np.testing.assert_allclose(samples.data["exciter_disp"], zr[5::5].astype(np.float32), rtol=1e-6, atol=1e-9)


def test_bad_commands_land_in_the_error_queue(bench: Bench) -> None:
    bench.rig.port.write(b"FOO:BAR\nCONF:SBDS MAYBE\nCONF:SPEC TYRE\nDRIVE:RATE 0\n")
    bench.rig.client.start()  # no drive loaded
    codes = [e.code for e in bench.rig.errors()]
    assert codes == [ScpiCode.UNDEFINED_HEADER, ScpiCode.ILLEGAL_PARAMETER_VALUE, ScpiCode.ILLEGAL_PARAMETER_VALUE,
                     ScpiCode.DATA_OUT_OF_RANGE, ScpiCode.EXECUTION_ERROR]
    with pytest.raises(RigError, match="-222") as info:
        bench.rig.upload_drive(np.array([0.0, 0.3, 0.0]), 10_000.0)  # beyond the exciter's stroke
    assert [e.code for e in info.value.entries] == [ScpiCode.DATA_OUT_OF_RANGE]
    assert bench.rig.errors() == [] and bench.rig.state() is RigState.IDLE


def test_set_up_changes_are_refused_unless_idle(bench: Bench) -> None:
    bench.steps_per_period = 0  # the drive starts but does not advance: RUNNING for as long as needed
    bench.rig.upload_drive(sine_drive(1.0, 0.01, 0.1), 10_000.0)
    bench.rig.start()
    assert bench.rig.state() is RigState.RUNNING
    for change in ({"sbds": False}, {"sprung": "FIXED"}, {"tbar": False}, {"specimen": "BUFFER"}):
        with pytest.raises(RigError, match="-221") as info:
            bench.rig.configure(**change)
        assert [e.code for e in info.value.entries] == [ScpiCode.SETTINGS_CONFLICT]
    with pytest.raises(RigError, match="-221"):
        bench.rig.upload_drive(np.zeros(10), 10_000.0)
    with pytest.raises(RigError, match="-221"):
        bench.rig.start()
    assert bench.exciter.setup == RigSetup()
    bench.rig.stop()
    bench.rig.configure(sbds=False)
    assert bench.exciter.setup.sbds is False
    bench.rig.reset()
    assert bench.exciter.setup == RigSetup() and bench.exciter.drive_m is None


def test_daq_faults_are_reported_and_never_used(tmp_path: Path) -> None:
    b = Bench(daq_faults=FaultInjection(drop=frozenset({1}), corrupt=frozenset({3}), duplicate=frozenset({5})))
    try:
        b.daq.configure(["exciter_disp", "sprung_acc"], 10_000.0)
        drive = sine_drive(2.0, 0.02, 0.8)
        blocks = b.run_drive(drive)
    finally:
        b.close()
    counts = b.daq.report.counts
    assert (counts["crc_error"], counts["gap"], counts["missing_blocks"], counts["duplicate"]) == (1, 2, 2, 1)
    assert [blk.seq for blk in blocks] == [0, 2, 4, 5, 6, 7]
    samples = b.daq.assembled()
    assert samples.gaps == [(1000, 1000), (3000, 1000)]
    lost = np.zeros(samples.valid.size, dtype=bool)
    lost[1000:2000] = lost[3000:4000] = True
    np.testing.assert_array_equal(samples.valid, ~lost)
    assert np.isnan(samples.data["exciter_disp"][lost]).all()
    np.testing.assert_array_equal(samples.data["exciter_disp"][~lost], drive[1:][~lost].astype(np.float32))


def test_a_lost_last_block_is_reported_too() -> None:
    b = Bench(daq_faults=FaultInjection(drop=frozenset({2})))
    try:
        b.daq.configure(["exciter_disp"], 10_000.0)
        blocks = b.run_drive(sine_drive(2.0, 0.02, 0.25))  # blocks 0, 1 and a short block 2
    finally:
        b.close()
    assert [blk.seq for blk in blocks] == [0, 1]
    assert b.daq.report.counts["gap"] == 1 and b.daq.report.counts["missing_blocks"] == 1


def test_daq_refusals_are_one_clear_line(bench: Bench) -> None:
    with pytest.raises(StreamError, match="unknown channel 'wheel_speed'"):
        bench.daq.configure(["wheel_speed"], 10_000.0)
    with pytest.raises(StreamError, match="divided by a whole number"):
        bench.daq.configure(["sprung_acc"], 3000.0)
    bench.daq.configure(["sprung_acc"], 10_000.0)
    bench.daq.start()
    with pytest.raises(StreamError, match="only while stopped"):
        bench.daq.configure(["sprung_acc"], 10_000.0)
    assert bench.daq.status()["state"] == "running"
    bench.daq.stop()
    bench.daq.port.write(encode_frame(SampleBlock(0, 0.0, 10.0, ("x",), np.zeros((1, 1)))))
    with pytest.raises(StreamError, match="not sample blocks"):
        bench.daq.status()


def test_buffer_specimen_gives_kb_and_cb_by_least_squares(bench: Bench) -> None:
    bench.rig.configure(specimen="BUFFER")
    bench.daq.configure(["buffer_disp", "buffer_force"], 10_000.0)
    bench.run_drive(sine_drive(1.0, 0.030, 1.0))  # PHYSICS.md: +-30 mm at 1 Hz
    samples = bench.daq.assembled()
    x = samples.data["buffer_disp"].astype(float)
    f = samples.data["buffer_force"].astype(float)
    v = np.diff(x) * samples.rate_hz  # the bench's first-order hold velocity
    (kb, cb), *_ = np.linalg.lstsq(np.column_stack([x[1:], v]), f[1:], rcond=None)
    # The shipped 1 kg plate shifts kb by mb (2 pi f)^2 = 39 N/m (1e-4); float32 samples.
    assert kb == pytest.approx(386e3, rel=1e-3) and cb == pytest.approx(603.0, rel=1e-2)
    assert bench.sim.step_index == 0  # the station rested: only the buffer moved
    bench.rig.stop()
    bench.rig.configure(specimen="SUSP")
    assert bench.exciter.setup.specimen is Specimen.SUSPENSION


def test_one_client_at_a_time_and_a_dead_peer_is_one_line() -> None:
    b = Bench()
    try:
        with socket.create_connection(b.station.rig.address, timeout=WAIT_S) as second:
            assert second.recv(16) == b""  # turned away: the rig already has its client
        assert b.rig.identify().startswith("SBDS-HIL")
        assert b.station.rig.refused_connections == 1
    finally:
        b.close()
    with pytest.raises(StreamError) as info:
        b2 = RigDriver(b.rig_url, reply_timeout_s=1.0)
        b2.close()
    assert "\n" not in str(info.value) and b.rig_url in str(info.value)


def test_a_port_in_use_is_one_clear_error() -> None:
    with socket.create_server(("127.0.0.1", 0)) as taken:
        port = taken.getsockname()[1]
        station = RigStation(Exciter(FirmwareSim(np.zeros(2), log=False)), rig_port=0, daq_port=port)
        with pytest.raises(ListenError, match=f"daq server: cannot listen on 127.0.0.1:{port}"):
            station.start()
        assert station.rig is not None and station.rig.address is not None  # started, then stopped again
        station.stop()


def test_a_peer_that_goes_away_ends_in_one_stream_error() -> None:
    b = Bench()
    try:
        assert b.rig.identify()
        b.daq.configure(["sprung_acc"], 10_000.0)
        b.stop_station()  # the instruments go away; the drivers are still open
        for call in (b.rig.state, b.daq.status):
            with pytest.raises(StreamError) as info:
                call()
            assert "\n" not in str(info.value)
    finally:
        b.close()


def test_daq_driver_checks_blocks_over_loop_url() -> None:
    with contextlib.closing(DaqDriver("loop://", read_timeout_s=0.01)) as daq:
        blocks = [SampleBlock(seq, seq * 0.1, 10.0, ("a",), np.full((1, 1), seq)) for seq in (0, 1, 3, 3)]
        daq.port.write(b"".join(encode_frame(blk) for blk in blocks) + b"noise")
        got: list[SampleBlock] = []
        for _ in range(200):  # bounded: loop:// hands over its bytes at once
            got += daq.poll()
            if len(got) == 3:
                break
        assert [blk.seq for blk in got] == [0, 1, 3]
        assert (daq.report.counts["gap"], daq.report.counts["duplicate"]) == (1, 1)
        assert daq.assembled().gaps == [(2, 1)]


# --- the firmware process in rig mode with a load box -----------------------------------------------

def test_firmware_process_rig_mode_with_a_load_box_runs_a_drive_and_exits_on_sigterm() -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "firmware_sim.process", "--load-box", "0.3", "--rig-port", "0", "--daq-port", "0",
           "-i", "virtual", "-c", "x", "--clock", "lockstep"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        ready, _, _ = select.select([proc.stdout], [], [], WAIT_S)  # printed once the servers listen
        line = proc.stdout.readline() if ready else ""
        assert line.startswith("rig=127.0.0.1:"), (line, proc.stderr.read() if proc.poll() is not None else "")
        ports = dict(part.split("=") for part in line.split())
        with RigDriver("socket://" + ports["rig"]) as rig, DaqDriver("socket://" + ports["daq"]) as daq:
            assert rig.identify().startswith("SBDS-HIL")
            rig.configure(sbds=True, sprung="FREE", tbar=True)
            rig.upload_drive(sine_drive(5.0, 0.02, 0.5), 10_000.0)
            daq.configure(["exciter_disp", "motor_current", "absorber_force", "inertial_acc", "absorber_velocity"],
                          10_000.0)
            daq.start()
            rig.start()
            # Nobody sends commands: with the load box the plant runs free, so this ends.
            assert rig.wait_done(WAIT_S, progress=lambda *_: daq.poll()) is RigState.DONE
            daq.stop()
            samples = daq.assembled()
        assert daq.report.clean and samples.valid.size == 5000 and samples.valid.all()
        # The damping is the load box's (ENERGY at 0.3), not the boot state's PASSIVE: fit
        # c on the circuit force and compare with the circuit model in either mode.
        d = {k: v.astype(float) for k, v in samples.data.items()}
        v_mps = d["absorber_velocity"]
        circuit_n = d["absorber_force"] - load_parameters().mr * d["inertial_acc"]
        assert np.max(d["motor_current"]) > 1.0

        def fit_c(force_n: np.ndarray) -> float:
            return float(np.linalg.lstsq(v_mps[:, None], force_n, rcond=None)[0][0])

        model = {mode: fit_c(Actuator(load_datasheet(), mode=mode, duty=0.3).run(v_mps, 1e-4).force_n)
                 for mode in (Mode.ENERGY, Mode.PASSIVE)}
        print(f"c fit {fit_c(circuit_n):.0f} N*s/m; model ENERGY 0.3 {model[Mode.ENERGY]:.0f}, PASSIVE {model[Mode.PASSIVE]:.0f}")
        assert fit_c(circuit_n) == pytest.approx(model[Mode.ENERGY], rel=0.02)
        assert abs(model[Mode.ENERGY] - model[Mode.PASSIVE]) > 0.1 * model[Mode.ENERGY]
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=WAIT_S)
        assert proc.returncode == 0, err
        assert "event=stop" in err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
