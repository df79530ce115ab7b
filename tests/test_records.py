"""Crash-safe records: round trips, flushing, truncation and bit-flip sweeps, msgpack bombs,
and a recorder killed at random points (RELIABILITY tests 7-9)."""

from __future__ import annotations

import importlib.util
import io
import os
import random
import struct
import sys
import tempfile
import threading
import tracemalloc
import zlib
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from protocols.errors import RecordError
from protocols.records import (EXT_NDARRAY, FILE_MAGIC, FORMAT_VERSION, MAX_NESTING_DEPTH, MAX_RECORD_BYTES,
                               CorruptRecordError, RecordReader, RecordReadResult, RecordWriter, TornTailError, UnpackLimits,
                               frame_payload, read_records, unpack_payload)
from tests.clocks import FakeClock

HEADER = FILE_MAGIC + struct.pack("<I", FORMAT_VERSION)
ROOT = Path(__file__).resolve().parents[1]


def assert_same(a: Any, b: Any) -> None:
    """Deep equality where arrays compare by dtype, shape and bits."""
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape
        assert a.tobytes() == b.tobytes()
    elif isinstance(a, dict):
        assert isinstance(b, dict) and list(a) == list(b)
        for k in a:
            assert_same(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, list) and len(a) == len(b)
        for x, y in zip(a, b):
            assert_same(x, y)
    else:
        assert type(a) is type(b) and a == b


def write_file(path: Path, records: list[Any]) -> bytes:
    with RecordWriter(path, background_flush=False) as w:
        for r in records:
            w.append(r)
    return path.read_bytes()


def sample_records() -> list[Any]:
    return [
        {"t_s": 0.0, "duty": 0.25, "mode": "PASSIVE"},
        {"x": np.arange(6, dtype="<f8").reshape(2, 3), "n": np.int64(-3), "ok": np.bool_(True)},
        [1, 2.5, None, True, b"\x00\xff", "é"],
        {7: "int key", "big": 2**63 - 1, "neg": -(2**63)},
        np.array([[1 + 2j]], dtype=">c16"),
        {},
        {"deep": {"a": [{"b": np.zeros(0, dtype=np.uint8)}]}},
    ]


# --- round trips -------------------------------------------------------------------------

def test_round_trip_of_mixed_records(tmp_path: Path) -> None:
    records = sample_records()
    write_file(tmp_path / "a.rec", records)
    result = read_records(tmp_path / "a.rec")
    assert result.error is None
    assert result.valid_bytes == (tmp_path / "a.rec").stat().st_size
    expected = [dict(r, n=-3, ok=True) if isinstance(r, dict) and "n" in r else r for r in records]
    assert_same(expected, result.records)
    assert isinstance(result.records[1]["n"], int)  # numpy scalars come back as Python numbers


def test_decoded_arrays_are_writable_copies(tmp_path: Path) -> None:
    write_file(tmp_path / "a.rec", [np.arange(3.0)])
    (arr,) = read_records(tmp_path / "a.rec").records
    arr[0] = 42.0
    assert arr.tolist() == [42.0, 1.0, 2.0]


_scalars = (st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1)
            | st.floats(allow_nan=False) | st.text(max_size=20) | st.binary(max_size=20))
_arrays = hnp.arrays(dtype=st.sampled_from(["<f8", ">f4", "<i2", "u1", "?", "<c8"]),
                     shape=hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=4))
_values = st.recursive(_scalars | _arrays, lambda inner: st.lists(inner, max_size=4)
                       | st.dictionaries(st.text(max_size=8), inner, max_size=4), max_leaves=20)


@settings(max_examples=150, deadline=None)
@given(records=st.lists(_values, max_size=6))
def test_any_records_round_trip(records: list[Any]) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "a.rec"
        write_file(path, records)
        result = read_records(path)
    assert result.error is None
    assert_same(records, result.records)


def test_unsupported_types_are_refused_on_append(tmp_path: Path) -> None:
    with RecordWriter(tmp_path / "a.rec", background_flush=False) as w:
        with pytest.raises(TypeError, match="cannot record an object of type set"):
            w.append({"s": {1, 2}})
        with pytest.raises(TypeError, match="dtype object"):
            w.append(np.array([object()]))
        w.append("still fine")
    assert read_records(tmp_path / "a.rec").records == ["still fine"]


def test_oversized_record_is_refused(tmp_path: Path) -> None:
    with RecordWriter(tmp_path / "a.rec", background_flush=False) as w:
        with pytest.raises(RecordError, match="exceeds the cap"):
            w.append(b"\x00" * (MAX_RECORD_BYTES + 1))


# --- writer life cycle and flushing ------------------------------------------------------

def test_writer_refuses_existing_file_unless_overwrite(tmp_path: Path) -> None:
    path = tmp_path / "a.rec"
    write_file(path, [1])
    with pytest.raises(FileExistsError):
        RecordWriter(path)
    write_file_overwrite = RecordWriter(path, overwrite=True, background_flush=False)
    write_file_overwrite.close()
    assert read_records(path).records == []


def test_close_is_idempotent_and_append_after_close_fails(tmp_path: Path) -> None:
    w = RecordWriter(tmp_path / "a.rec")
    w.append(1)
    w.close()
    w.close()
    assert w.closed
    with pytest.raises(ValueError, match="closed"):
        w.append(2)
    with pytest.raises(ValueError, match="closed"):
        w.flush()


def test_bad_flush_interval_is_refused(tmp_path: Path) -> None:
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="flush_interval_s"):
            RecordWriter(tmp_path / "a.rec", flush_interval_s=bad)
    assert not (tmp_path / "a.rec").exists()


def test_new_file_is_readable_before_first_record(tmp_path: Path) -> None:
    with RecordWriter(tmp_path / "a.rec", background_flush=False):
        result = read_records(tmp_path / "a.rec")
        assert (result.records, result.error, result.valid_bytes) == ([], None, len(HEADER))


def test_append_flushes_when_interval_is_due(tmp_path: Path) -> None:
    clock = FakeClock(0.0)
    path = tmp_path / "a.rec"
    with RecordWriter(path, flush_interval_s=0.1, clock=clock, background_flush=False) as w:
        w.append(0)
        clock.now_s = 0.099
        w.append(1)
        assert read_records(path).records == []  # both still in the process's buffer
        clock.now_s = 0.1
        w.append(2)
        assert read_records(path).records == [0, 1, 2]
        clock.now_s = 0.15
        w.append(3)
        assert read_records(path).records == [0, 1, 2]
        clock.now_s = 0.2
        w.append(4)
        assert read_records(path).records == [0, 1, 2, 3, 4]
        w.append(5)
        w.flush()
        assert read_records(path).records == [0, 1, 2, 3, 4, 5]
    assert w.records_written == 6


def test_background_thread_flushes_without_appends(tmp_path: Path) -> None:
    path = tmp_path / "a.rec"
    done = threading.Event()
    with RecordWriter(path, flush_interval_s=0.01, clock=FakeClock(0.0)) as w:
        w.append("lonely")  # the frozen clock never makes an append-time flush due
        for _ in range(500):  # bounded wait for the thread, not a timed assertion
            if read_records(path).records == ["lonely"]:
                done.set()
                break
            done.wait(0.01)
    assert done.is_set()


def test_flush_failure_surfaces_on_close(tmp_path: Path) -> None:
    w = RecordWriter(tmp_path / "a.rec", clock=FakeClock(0.0), background_flush=False)
    w.append("x")
    full = os.open("/dev/full", os.O_WRONLY)
    try:
        os.dup2(full, w._file.fileno())  # type: ignore[union-attr]  # the disk fills up
    finally:
        os.close(full)
    with pytest.raises(OSError):
        w.close()
    assert w.closed
    w.close()


# --- truncation and bit-flip sweeps (RELIABILITY test 8) ---------------------------------

def _boundaries(data: bytes) -> list[int]:
    """Offsets where each record starts, and the end of the file."""
    offsets, pos = [], len(HEADER)
    while pos < len(data):
        offsets.append(pos)
        (length,) = struct.unpack_from("<I", data, pos)
        pos += 8 + length + 4
    return offsets + [pos]


def test_truncation_at_every_offset_gives_prefix_and_one_torn_tail(tmp_path: Path) -> None:
    records = sample_records()
    data = write_file(tmp_path / "a.rec", records)
    expected = read_records(tmp_path / "a.rec").records
    bounds = _boundaries(data)
    for cut in range(len(data) + 1):
        result = read_records(io.BytesIO(data[:cut]))
        complete = sum(1 for b in bounds[1:] if b <= cut)
        prefix_end = bounds[complete] if cut >= len(HEADER) else 0
        assert_same(expected[:complete], result.records)
        assert result.valid_bytes == prefix_end
        if cut == prefix_end and cut >= len(HEADER):
            assert result.error is None, cut
        else:
            assert isinstance(result.error, TornTailError), cut
            assert result.error.offset == prefix_end
            assert f"at byte {prefix_end}" in str(result.error)


def test_every_single_bit_flip_gives_prefix_and_one_corrupt_error(tmp_path: Path) -> None:
    records = [{"i": i, "x": np.arange(i, dtype="<f4")} for i in range(5)]
    data = write_file(tmp_path / "a.rec", records)
    bounds = _boundaries(data)
    for byte in range(len(data)):
        damaged_record = sum(1 for b in bounds if b <= byte)  # 0: the file header
        start = bounds[damaged_record - 1] if damaged_record else 0
        for bit in range(8):
            flipped = bytearray(data)
            flipped[byte] ^= 1 << bit
            result = read_records(io.BytesIO(bytes(flipped)))
            assert isinstance(result.error, CorruptRecordError), (byte, bit)
            assert result.error.offset == start == result.valid_bytes
            assert_same(records[:max(0, damaged_record - 1)], result.records)


def test_strict_reading_raises_the_one_error(tmp_path: Path) -> None:
    data = write_file(tmp_path / "a.rec", [1, 2, 3])
    (tmp_path / "cut.rec").write_bytes(data[:-1])
    with pytest.raises(TornTailError) as info:
        read_records(tmp_path / "cut.rec", strict=True)
    assert info.value.offset == _boundaries(data)[2]
    seen = []
    with pytest.raises(TornTailError), RecordReader(tmp_path / "cut.rec", strict=True) as reader:
        for r in reader:
            seen.append(r)
    assert seen == [1, 2]


def test_not_a_record_file(tmp_path: Path) -> None:
    (tmp_path / "x.rec").write_bytes(b"PK\x03\x04 this is a zip" + b"\x00" * 20)
    result = read_records(tmp_path / "x.rec")
    assert isinstance(result.error, CorruptRecordError) and "magic" in str(result.error)
    (tmp_path / "v.rec").write_bytes(FILE_MAGIC + struct.pack("<I", 99))
    assert "version 99 (supported: 1)" in str(read_records(tmp_path / "v.rec").error)


# --- msgpack bombs (RELIABILITY test 9) --------------------------------------------------

def _ndarray_ext(dtype: str, shape: list[int], raw: bytes) -> bytes:
    return msgpack.packb(msgpack.ExtType(EXT_NDARRAY, msgpack.packb([dtype, shape, raw])))


BOMBS = {
    "array32 claims 4G items": b"\xdd\xff\xff\xff\xff",
    "map32 claims 4G pairs": b"\xdf\xff\xff\xff\xff",
    "str32 claims 4 GiB": b"\xdb\xff\xff\xff\xff" + b"a" * 16,
    "bin32 claims 4 GiB": b"\xc6\xff\xff\xff\xff" + b"a" * 16,
    "ext32 claims 4 GiB": b"\xc9\xff\xff\xff\xff\x01" + b"a" * 16,
    "nesting 100000 deep": b"\x91" * 100_000 + b"\xc0",
    "nesting past the depth cap": b"\x91" * (MAX_NESTING_DEPTH + 1) + b"\xc0",
    "map nesting past the depth cap": b"\x81\xa1k" * (MAX_NESTING_DEPTH + 1) + b"\xc0",
    "ndarray claims a huge shape": _ndarray_ext("<f8", [2**40, 2**40], b"\x00" * 8),
    "ndarray of object dtype": _ndarray_ext("|O", [1], b"\x00" * 8),
    "ndarray negative shape": _ndarray_ext("<f8", [-1], b"\x00" * 8),
    "ndarray structured dtype": _ndarray_ext("V8", [1], b"\x00" * 8),
    "unknown ext type": msgpack.packb(msgpack.ExtType(42, b"xyz")),
    "trailing bytes": msgpack.packb(1) + b"\x01",
    "truncated inside": b"\x93\x01",
    "invalid utf-8 string": b"\xa2\xff\xfe",
}


@pytest.mark.parametrize(("payload", "words"), [
    (_ndarray_ext("|O", [1], b"\x00" * 8), "ndarray dtype '|O' not allowed"),
    (_ndarray_ext("<f8", ["x" * 70], b""), "70 exceeds max_str_len(64)"),
    (msgpack.packb(msgpack.ExtType(42, b"xyz")), "unknown msgpack ext type 42"),
])
def test_a_bad_ext_is_refused_in_one_line_that_says_what(payload: bytes, words: str) -> None:
    with pytest.raises(ValueError) as info:
        unpack_payload(payload)
    assert words in str(info.value) and str(info.value).count("msgpack payload rejected") <= 1


def read_with_peak_memory(data: bytes) -> tuple[RecordReadResult, int]:
    """Read records from ``data``; also return the peak bytes Python allocated meanwhile."""
    tracemalloc.start()
    try:
        result = read_records(io.BytesIO(data))
        return result, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


@pytest.mark.parametrize("name", list(BOMBS))
def test_msgpack_bombs_are_rejected_with_bounded_memory(name: str) -> None:
    data = HEADER + frame_payload(b"\x00") + frame_payload(BOMBS[name])
    result, peak_bytes = read_with_peak_memory(data)
    assert result.records == [0]
    assert isinstance(result.error, CorruptRecordError)
    assert "undecodable" in str(result.error)
    assert peak_bytes < 8 * len(data) + 128 * 1024, peak_bytes


def test_record_header_claiming_4gib_is_refused_before_allocation() -> None:
    length = struct.pack("<I", 0xFFFFFFFF)
    data = HEADER + length + struct.pack("<I", zlib.crc32(length)) + b"\x00" * 64
    result, peak_bytes = read_with_peak_memory(data)
    assert isinstance(result.error, CorruptRecordError) and "exceeds the cap" in str(result.error)
    assert peak_bytes < 256 * 1024


def test_depth_limit_accepts_up_to_the_cap() -> None:
    ok = b"\x91" * (MAX_NESTING_DEPTH - 1) + b"\xc0"
    value = unpack_payload(ok)
    for _ in range(MAX_NESTING_DEPTH - 1):
        value = value[0]
    assert value is None


def test_limits_are_capped_by_payload_size() -> None:
    limits = UnpackLimits(max_array_len=10)
    assert unpack_payload(msgpack.packb(list(range(10))), limits) == list(range(10))
    with pytest.raises(ValueError, match="max_array_len"):
        unpack_payload(msgpack.packb(list(range(11))), limits)


def test_a_payload_over_the_buffer_cap_is_refused_undecoded() -> None:
    payload = msgpack.packb(b"x" * 14)  # 16 bytes
    assert unpack_payload(payload, UnpackLimits(max_buffer_size=16)) == b"x" * 14
    with pytest.raises(ValueError, match="17 bytes exceeds the cap of 16"):
        unpack_payload(msgpack.packb(b"x" * 15), UnpackLimits(max_buffer_size=16))


# --- recorder killed at random points (RELIABILITY test 7) -------------------------------

def _load_kill_bench(monkeypatch: pytest.MonkeyPatch) -> Any:
    # The trial logic lives in the benchmark script (50 runs); the suite runs 10 of them.
    spec = importlib.util.spec_from_file_location("bench_recorder_kill", ROOT / "scripts" / "bench_recorder_kill.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, module)  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_recorder_killed_at_random_points_loses_at_most_one_flush_interval(tmp_path: Path,
                                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    # The writer runs on a fake clock moved only by the child's appends and pauses (no
    # background thread), so the promise is exact whatever the machine's load: every
    # acknowledged record older than one flush interval at the kill is on disk.
    bench = _load_kill_bench(monkeypatch)
    rng = random.Random(7)
    interval_s = 0.1
    results = [bench.run_trial(tmp_path / f"run{i}.rec", rng, flush_interval_s=interval_s, fake_clock=True)
               for i in range(10)]
    for r in results:
        print(f"{'paced' if r.paced else 'burst'}: {r.appended_at_least} acknowledged, {r.recovered} recovered, "
              f"lost {r.lost_acknowledged}, the oldest {r.oldest_lost_age_s * 1e3:.1f} ms old")
        assert r.intact, r.problem
        # Nothing beyond what was appended (+1: appended, not yet acknowledged) ...
        assert r.recovered <= r.appended_at_least + 1
        # ... and nothing acknowledged more than a flush interval before the kill is missing.
        assert bench.within_flush_bound(r, interval_s, margin_s=0.0), r
    assert {r.paced for r in results} == {True, False}
