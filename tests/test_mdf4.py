"""MDF4 measurement files: a recording's DAQ channels and a CAN log, read back with asammdf and
python-can's MF4Reader and compared with the run's own records sample for sample and frame
for frame; the export command and its bad input."""

from __future__ import annotations

import importlib.resources
import json
import math
from pathlib import Path

import asammdf
import can
import numpy as np
import pytest

from bench.cli import main as bench_main
from bench.mdf4 import TIME_CHANNEL, can_log_to_mf4, daq_channel_info, read_mf4_channels, recording_to_mf4
from bench.recorder import CanLogger, Recorder, can_log_to_blf, read_test_recording
from protocols.can_codec import Codec
from protocols.daq_wire import BlockChecker, SampleBlock, StreamReport
from protocols.errors import RecordError
from protocols.records import read_records

CHANNELS = ("sprung_acc", "exciter_disp", "motor_current")
RATE_HZ = 10000.0
BLOCK = 500
WAIT_S = 10.0


def make_recording(path: Path, seqs: list[int]) -> None:
    """A test recording as the runner writes one: blocks ``seqs`` (a missing one is a gap),
    one received NaN (a dead sensor) that must stay a valid NaN, not a gap."""
    rng = np.random.default_rng(3)
    report = StreamReport()
    checker = BlockChecker(report)
    with Recorder(path, test="random_road_E40_sbds", protocol="random_road",
                  configuration={"sbds": True, "sprung": "FREE"}, channels=CHANNELS, rate_hz=RATE_HZ,
                  meta={"road": "E", "speed_kmh": 40.0, "seed": 7, "stretches": [0.5, 1.5]}, git_rev="abc123") as rec:
        for seq in seqs:
            samples = rng.normal(size=(BLOCK, len(CHANNELS))).astype(np.float32)
            if seq == 0:
                samples[3, 1] = np.nan
            block = SampleBlock(seq, seq * BLOCK / RATE_HZ, RATE_HZ, CHANNELS, samples)
            if checker.check(block):
                rec.add_block(block)
        rec.finish(report, rig_state="DONE")


def assert_mf4_matches_recording(rec_path: Path, mf4_path: Path) -> None:
    """Every channel of the MDF4 file equals the recording's, sample for sample (float32 as
    recorded; gaps invalid, a received NaN valid), with its unit, on the DAQ's time base;
    the header carries the test's parameters."""
    rec = read_test_recording(rec_path)
    assert rec.samples is not None
    with asammdf.MDF(mf4_path) as mdf:
        for name in rec.samples.channels:
            signal = mdf.get(name, ignore_invalidation_bits=True)  # all samples, and their bits
            assert signal.unit == daq_channel_info(name)[0] and signal.comment == daq_channel_info(name)[1]
            np.testing.assert_array_equal(signal.timestamps, rec.samples.time_s)
            np.testing.assert_array_equal(np.asarray(signal.samples), rec.samples.data[name])
            assert signal.samples.dtype == np.float32
            invalid = signal.invalidation_bits
            got_valid = np.ones(rec.samples.valid.size, bool) if invalid is None else ~np.asarray(invalid)
            np.testing.assert_array_equal(got_valid, rec.samples.valid)
        properties = mdf.header._common_properties  # asammdf's parsed header comment
        assert mdf.header.description.startswith(f"SBDS HIL bench test {rec.header['test']}")
    assert properties["test"] == rec.header["test"] and properties["protocol"] == rec.header["protocol"]
    assert float(properties["rate_hz"]) == rec.samples.rate_hz
    for key, value in rec.header["configuration"].items():
        assert properties["configuration"][key] == (value if isinstance(value, str) else json.dumps(value))
    for key, value in rec.header["meta"].items():
        assert properties["meta"][key] == (value if isinstance(value, str) else json.dumps(value))


def frames_of(reader: can.io.generic.MessageReader) -> list[tuple]:
    return [(round(m.timestamp, 6), m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_error_frame,
             m.dlc, bytes(m.data) if not m.is_remote_frame else b"") for m in reader]


def assert_can_mf4_matches_log(log_path: Path, mf4_path: Path) -> int:
    """MF4Reader gives back every frame of the log (a ``.blf``): stamp to the microsecond,
    ID, flags, DLC, data. Returns the number of frames."""
    with can.LogReader(log_path) as log, can.io.MF4Reader(mf4_path) as mf4:
        want, got = frames_of(log), frames_of(mf4)
    assert got == want
    return len(got)


def test_a_recording_round_trips_through_mdf4_sample_for_sample(tmp_path):
    rec = tmp_path / "t.rec"
    make_recording(rec, [0, 1, 3, 4])
    result = recording_to_mf4(rec, tmp_path / "t.mf4")
    assert (result.rows, result.channels) == (5 * BLOCK, len(CHANNELS)) and result.size_bytes > 0
    assert_mf4_matches_recording(rec, tmp_path / "t.mf4")
    with asammdf.MDF(tmp_path / "t.mf4") as mdf:  # the SI units of the DAQ contract
        assert {name: mdf.get(name).unit for name in CHANNELS} == {"sprung_acc": "m/s^2", "exciter_disp": "m",
                                                                   "motor_current": "A"}
    # The project's own reader agrees: a gap reads NaN there, like the CSV export.
    back = read_mf4_channels(tmp_path / "t.mf4")
    samples = read_test_recording(rec).samples
    assert set(back) == {TIME_CHANNEL, *CHANNELS}
    assert np.isnan(back["sprung_acc"][2 * BLOCK:3 * BLOCK]).all() and np.isnan(back["exciter_disp"][3])
    assert not (tmp_path / "t.tmp.mf4").exists()
    for compression in (1, 2):
        recording_to_mf4(rec, tmp_path / f"c{compression}.mf4", compression=compression)
        np.testing.assert_array_equal(read_mf4_channels(tmp_path / f"c{compression}.mf4")["motor_current"],
                                      back["motor_current"])
    assert samples is not None


def test_a_recording_without_samples_or_a_non_recording_is_one_error(tmp_path):
    empty = tmp_path / "empty.rec"
    Recorder(empty, test="x", protocol="random_road", configuration={}, channels=CHANNELS, rate_hz=RATE_HZ,
             git_rev="abc").finish(None)
    with pytest.raises(RecordError, match="no DAQ samples"):
        recording_to_mf4(empty, tmp_path / "x.mf4")
    (tmp_path / "junk.rec").write_bytes(b"not a recording")
    with pytest.raises(RecordError):
        recording_to_mf4(tmp_path / "junk.rec", tmp_path / "x.mf4")
    assert not list(tmp_path.glob("*.mf4"))


def test_a_can_log_round_trips_through_mdf4_bus_logging(tmp_path):
    codec = Codec()
    raw, blf, mf4 = tmp_path / "t.can.rec", tmp_path / "t.blf", tmp_path / "t.can.mf4"
    with can.Bus(interface="virtual", channel="test-mdf4-can") as tx, \
            can.Bus(interface="virtual", channel="test-mdf4-can") as rx:
        with CanLogger(rx, raw) as logger:
            sent = []
            for k in range(50):
                signals = {s: 0 for s in codec.signal_names("SensorFrame")}
                signals.update(PlantStep=k, Travel=0.001 * k, SprungAcc=-0.5 * k)
                sent.append(codec.encode("SensorFrame", signals))
            sent.append(can.Message(arbitration_id=0x1ABCDE, data=b"\x01\x02\x03", is_extended_id=True))
            sent.append(can.Message(arbitration_id=0x123, is_remote_frame=True, dlc=4, is_extended_id=False))
            for msg in sent:
                tx.send(msg)
            assert logger.wait_for(len(sent), WAIT_S)
    can_log_to_blf(raw, blf)
    result = can_log_to_mf4(blf, mf4)
    assert result.rows == len(sent)
    assert assert_can_mf4_matches_log(blf, mf4) == len(sent)
    # And against the run's own raw records, frame for frame.
    records = read_records(raw).records[1:]
    with can.io.MF4Reader(mf4) as reader:
        back = list(reader)
    assert [(r["id"], r["ext"], r["rtr"], r["dlc"]) for r in records] == \
        [(m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.dlc) for m in back]
    assert [r["data"] for r in records if not r["rtr"]] == [bytes(m.data) for m in back if not m.is_remote_frame]
    assert max(abs(r["t"] - m.timestamp) for r, m in zip(records, back, strict=True)) < 1e-6
    # asammdf decodes the bus logging with the project's DBC: the signals come back too.
    dbc = tmp_path / "suspension.dbc"
    dbc.write_text(importlib.resources.files("protocols").joinpath("suspension.dbc").read_text(encoding="utf-8"))
    with asammdf.MDF(mf4) as mdf:
        decoded = mdf.extract_bus_logging({"CAN": [(str(dbc), 0)]})
        travel = decoded.get("Travel").samples
    np.testing.assert_allclose(travel, [0.001 * k for k in range(50)], atol=0.5e-5)


def _export_run(tmp_path: Path) -> Path:
    run = tmp_path / "run"
    (run / "tests").mkdir(parents=True)
    make_recording(run / "tests" / "road.rec", [0, 1, 2])
    with can.Bus(interface="virtual", channel="test-mdf4-run") as tx, \
            can.Bus(interface="virtual", channel="test-mdf4-run") as rx:
        with CanLogger(rx, run / "tests" / "road.can.partial") as logger:
            tx.send(can.Message(arbitration_id=0x110, data=bytes(8), is_extended_id=False))
            assert logger.wait_for(1, WAIT_S)
    can_log_to_blf(run / "tests" / "road.can.partial", run / "tests" / "road.blf")
    (run / "tests" / "road.can.partial").unlink()
    return run


def test_export_writes_mdf4_and_csv_and_says_what_it_wrote(tmp_path, capsys):
    run = _export_run(tmp_path)
    assert bench_main(["export", str(run), "--mf4", "--csv"]) == 0
    out = capsys.readouterr().out
    assert f"{run / 'mf4' / 'road.mf4'}: {3 * BLOCK} samples x {len(CHANNELS)} channels" in out
    assert f"{run / 'mf4' / 'road.can.mf4'}: 1 CAN frames" in out
    assert (run / "csv" / "road.csv").is_file()
    assert_mf4_matches_recording(run / "tests" / "road.rec", run / "mf4" / "road.mf4")
    assert assert_can_mf4_matches_log(run / "tests" / "road.blf", run / "mf4" / "road.can.mf4") == 1


@pytest.mark.parametrize("case", ["no_records", "no_dir", "no_format"])
def test_export_bad_input_is_one_line_and_exit_2(case, tmp_path, capsys):
    run = tmp_path / "run"
    if case != "no_dir":
        (run / "tests").mkdir(parents=True)
    if case == "no_format":
        make_recording(run / "tests" / "road.rec", [0])
    args = ["export", str(run)] + ([] if case == "no_format" else ["--mf4"])
    assert bench_main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    expected = {"no_records": f"sbds-bench: {run}: no recordings (tests/*.rec)",
                "no_dir": f"sbds-bench: {run}: no such run directory",
                "no_format": "sbds-bench: nothing to export; allowed: --csv, --mf4 or both"}[case]
    assert err == expected
    assert not (run / "mf4").exists()


def test_nan_free_channels_carry_no_invalidation_bits(tmp_path):
    rec = tmp_path / "t.rec"
    make_recording(rec, [0, 1])
    recording_to_mf4(rec, tmp_path / "t.mf4")
    with asammdf.MDF(tmp_path / "t.mf4") as mdf:
        assert mdf.get("sprung_acc", ignore_invalidation_bits=True).invalidation_bits is None
    assert math.isnan(read_mf4_channels(tmp_path / "t.mf4")["exciter_disp"][3])
