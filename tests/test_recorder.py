"""Per-test recordings (write, read back, torn tail, CSV) and the CAN log (raw records -> .blf/.asc)."""

from __future__ import annotations

import csv
from pathlib import Path

import can
import numpy as np
import pytest

from bench.recorder import (CanLogger, Recorder, can_log_to_blf, read_test_recording, report_to_dict, to_csv)
from protocols.daq_wire import BlockChecker, SampleBlock, StreamReport
from protocols.errors import RecordError, StreamError
from protocols.records import RecordWriter, TornTailError, read_records

CHANNELS = ("sprung_acc", "exciter_disp")
RATE_HZ = 1000.0
#: Bound on every wait here [s]; frames cross an in-process virtual bus in microseconds.
WAIT_S = 10.0


def blocks(seqs: list[int], n: int = 100) -> list[SampleBlock]:
    rng = np.random.default_rng(1)
    return [SampleBlock(seq, seq * n / RATE_HZ, RATE_HZ, CHANNELS, rng.normal(size=(n, len(CHANNELS))))
            for seq in seqs]


def record(path: Path, seqs: list[int], *, finish: bool = True) -> tuple[list[SampleBlock], StreamReport]:
    report = StreamReport()
    checker = BlockChecker(report)
    accepted = [b for b in blocks(seqs) if checker.check(b)]
    rec = Recorder(path, test="freq_5hz", protocol="frequency_points", configuration={"sbds": True, "freq_hz": 5.0},
                   channels=CHANNELS, rate_hz=RATE_HZ, meta={"drive": "sine"}, units={"sprung_acc": "m/s^2"},
                   git_rev="abc123")
    for b in accepted:
        rec.add_block(b)
    if finish:
        rec.finish(report, rig_state="DONE")
    else:
        rec.close()
    return accepted, report


def test_a_recording_reads_back_with_header_samples_gaps_and_report(tmp_path: Path) -> None:
    path = tmp_path / "t.rec"
    accepted, report = record(path, [0, 1, 3, 4])
    header, samples, got_report, error = read_test_recording(path)
    assert error is None
    assert (header["test"], header["protocol"], header["channels"], header["rate_hz"], header["git_revision"]) == \
        ("freq_5hz", "frequency_points", list(CHANNELS), RATE_HZ, "abc123")
    assert header["configuration"] == {"sbds": True, "freq_hz": 5.0} and header["units"]["sprung_acc"] == "m/s^2"
    assert got_report == report_to_dict(report)
    assert got_report["counts"] == {"gap": 1, "missing_blocks": 1} and not got_report["clean"]
    assert samples is not None and samples.gaps == [(200, 100)] and samples.valid.sum() == 400
    np.testing.assert_array_equal(samples.data["exciter_disp"][300:400], accepted[2].samples[:, 1])
    assert np.isnan(samples.data["sprung_acc"][200:300]).all()


def test_a_killed_recorder_leaves_every_complete_block_and_one_error(tmp_path: Path) -> None:
    path = tmp_path / "t.rec"
    accepted, _ = record(path, [0, 1, 2], finish=False)
    whole = path.read_bytes()
    path.write_bytes(whole[:-7])  # cut inside the last block record
    header, samples, report, error = read_test_recording(path)
    assert isinstance(error, TornTailError) and report is None and header["test"] == "freq_5hz"
    assert samples is not None and samples.valid.size == 200
    np.testing.assert_array_equal(samples.data["sprung_acc"][:100], accepted[0].samples[:, 0])
    path.write_bytes(whole[:20])  # cut inside the header: nothing to interpret
    with pytest.raises(RecordError, match="not a test recording"):
        read_test_recording(path)


def test_an_exception_inside_the_recorder_writes_an_aborted_trailer(tmp_path: Path) -> None:
    path = tmp_path / "t.rec"
    with pytest.raises(RuntimeError):
        with Recorder(path, test="t", protocol="p", configuration={}, channels=CHANNELS, rate_hz=RATE_HZ,
                      git_rev="x") as rec:
            rec.add_block(blocks([0])[0])
            raise RuntimeError("rig died")
    trailer = read_test_recording(path)
    assert trailer.error is None and trailer.report is None and trailer.samples is not None
    with pytest.raises(StreamError, match="channels"):
        with Recorder(tmp_path / "u.rec", test="t", protocol="p", configuration={}, channels=("a",),
                      rate_hz=RATE_HZ, git_rev="x") as rec:
            rec.add_block(blocks([0])[0])
    with pytest.raises(FileExistsError):
        Recorder(path, test="t", protocol="p", configuration={}, channels=CHANNELS, rate_hz=RATE_HZ, git_rev="x")


def test_csv_export_keeps_gaps_visible(tmp_path: Path) -> None:
    path = tmp_path / "t.rec"
    accepted, _ = record(path, [0, 2])
    out = tmp_path / "t.csv"
    assert to_csv(path, out) == 300
    with open(out, newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["t_s", "valid", *CHANNELS] and len(rows) == 301
    assert rows[150][1] == "0" and rows[150][2] == "nan"
    np.testing.assert_allclose([float(r[0]) for r in rows[1:]], np.arange(300) / RATE_HZ)
    np.testing.assert_array_equal(np.array([float(r[3]) for r in rows[201:]], dtype=np.float32),
                                  accepted[1].samples[:, 1])
    empty = tmp_path / "e.rec"
    Recorder(empty, test="t", protocol="p", configuration={}, channels=CHANNELS, rate_hz=RATE_HZ,
             git_rev="x").finish()
    assert to_csv(empty, tmp_path / "e.csv") == 0
    assert (tmp_path / "e.csv").read_text() == "t_s,valid,sprung_acc,exciter_disp\n"


def _frames() -> list[can.Message]:
    return [can.Message(arbitration_id=0x100 + i, data=bytes([i, i + 1, 0xAA]), is_extended_id=False)
            for i in range(20)] + [can.Message(arbitration_id=0x18FF0001, data=b"\x01" * 8, is_extended_id=True)]


@pytest.mark.parametrize("suffix, reader", [(".blf", can.BLFReader), (".asc", can.LogReader)])
def test_can_traffic_is_recorded_raw_then_converted(tmp_path: Path, suffix: str, reader: type) -> None:
    raw = tmp_path / "can.rec"
    sent = _frames()
    with can.Bus(interface="virtual", channel="rec-test") as logged, \
            can.Bus(interface="virtual", channel="rec-test") as sender:
        with CanLogger(logged, raw) as logger:
            for msg in sent:
                sender.send(msg)
            assert logger.wait_for(len(sent), WAIT_S)
    out = tmp_path / f"can{suffix}"
    result = can_log_to_blf(raw, out)
    assert result.messages == len(sent) and result.error is None
    with reader(str(out)) as log:
        back = list(log)
    assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in back] == \
        [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in sent]
    # Relative timing survives the conversion (ASC counts from its first frame, to 1 us).
    recorded_s = np.array([r["t"] for r in read_records(raw).records[1:]])
    back_s = np.array([m.timestamp for m in back])
    np.testing.assert_allclose(back_s - back_s[0], recorded_s - recorded_s[0], atol=2e-6)


def test_a_torn_can_log_converts_its_intact_prefix(tmp_path: Path) -> None:
    raw = tmp_path / "can.rec"
    with can.Bus(interface="virtual", channel="rec-torn") as logged, \
            can.Bus(interface="virtual", channel="rec-torn") as sender:
        with CanLogger(logged, raw) as logger:
            for msg in _frames()[:5]:
                sender.send(msg)
            assert logger.wait_for(5, WAIT_S)
    raw.write_bytes(raw.read_bytes()[:-3])
    result = can_log_to_blf(raw, tmp_path / "c.blf")
    assert result.messages == 4 and isinstance(result.error, TornTailError)
    with pytest.raises(ValueError, match=".blf, .asc"):
        can_log_to_blf(raw, tmp_path / "c.trc")
    other = tmp_path / "other.rec"
    with RecordWriter(other) as writer:
        writer.append({"type": "header", "format": "something-else"})
    with pytest.raises(RecordError, match="not a CAN log"):
        can_log_to_blf(other, tmp_path / "d.blf")
