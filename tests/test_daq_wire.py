"""DAQ wire: frame round trips, resynchronisation after damage, gap/duplicate reporting,
assembly with gaps, and the link over loop:// and a real 127.0.0.1 TCP socket (read by the
bench's DAQ driver, the one client of the link)."""

from __future__ import annotations

import socket
import struct
import zlib
from collections.abc import Iterator
from typing import Any

import msgpack
import numpy as np
import pytest
import serial
from hypothesis import given, settings
from hypothesis import strategies as st

from bench.drivers import DaqDriver
from protocols.daq_wire import (FRAME_OVERHEAD_BYTES, MAX_FRAME_BYTES, SYNC_MARKER, BlockChecker,
                                ControlMessage, FrameDecoder, SampleBlock, StreamEventKind, StreamReport,
                                assemble_blocks, encode_frame)
from protocols.errors import StreamError
from protocols.records import frame_payload

CHANNELS = ("acc_sprung", "disp_wire", "rocker_angle")
RATE_HZ = 10_000.0
BLOCK_SAMPLES = 50


def make_block(seq: int, n: int = BLOCK_SAMPLES, channels: tuple[str, ...] = CHANNELS,
               rate_hz: float = RATE_HZ, start_sample: int | None = None) -> SampleBlock:
    first = seq * n if start_sample is None else start_sample
    k = np.arange(first, first + n, dtype=np.float32)
    samples = np.stack([k + 0.25 * c for c in range(len(channels))], axis=1)
    return SampleBlock(seq=seq, t0_s=first / rate_hz, rate_hz=rate_hz, channels=channels, samples=samples)


def same_block(a: SampleBlock, b: SampleBlock) -> bool:
    return (a.seq, a.t0_s, a.rate_hz, a.channels) == (b.seq, b.t0_s, b.rate_hz, b.channels) \
        and a.samples.tobytes() == b.samples.tobytes()


def decode_all(data: bytes, chunk: int | None = None) -> tuple[list, FrameDecoder]:
    decoder = FrameDecoder()
    frames = []
    step = chunk or max(1, len(data))
    for i in range(0, len(data), step):
        frames += decoder.feed(data[i:i + step])
    return frames, decoder


def raw_frame(payload: bytes) -> bytes:
    return SYNC_MARKER + frame_payload(payload)


# --- round trips -------------------------------------------------------------------------

def test_block_and_control_round_trip() -> None:
    msgs = [ControlMessage("configure", {"channels": list(CHANNELS), "rate_hz": RATE_HZ}),
            ControlMessage("ack", {"of": "configure"}), ControlMessage("start"), make_block(0),
            ControlMessage("status", {"state": "RUNNING", "seq": 0}),
            ControlMessage("error", {"code": 3, "message": "overrun"}), ControlMessage("stop")]
    frames, decoder = decode_all(b"".join(encode_frame(m) for m in msgs))
    assert decoder.report.clean and decoder.skipped_bytes == 0 and decoder.pending_bytes == 0
    assert frames[:3] == msgs[:3] and frames[4:] == msgs[4:]
    assert same_block(frames[3], msgs[3])
    assert frames[3].samples.shape == (BLOCK_SAMPLES, 3) and frames[3].samples.dtype == np.dtype("<f4")
    assert frames[3].to_wire()["data"] == msgs[3].samples.astype("<f4").tobytes()


@settings(max_examples=100, deadline=None)
@given(blocks=st.lists(st.tuples(st.integers(0, 2**63 - 1), st.integers(1, 40), st.integers(1, 6),
                                 st.floats(-1e6, 1e6), st.floats(1.0, 1e6)), min_size=1, max_size=6),
       chunk=st.integers(1, 300), junk=st.binary(max_size=40))
def test_any_blocks_round_trip_in_any_chunking(blocks: list, chunk: int, junk: bytes) -> None:
    rng = np.random.default_rng(0)
    sent = [SampleBlock(seq, t0, rate, tuple(f"ch{i}" for i in range(nch)),
                        rng.standard_normal((n, nch)).astype(np.float32))
            for seq, n, nch, t0, rate in blocks]
    # Leading noise (joining mid-stream) must be skipped, not break the first frame.
    stream = junk.replace(SYNC_MARKER[:1], b"") + b"".join(encode_frame(b) for b in sent)
    frames, decoder = decode_all(stream, chunk)
    assert len(frames) == len(sent) and all(same_block(a, b) for a, b in zip(frames, sent))
    assert decoder.report.clean and decoder.pending_bytes == 0


def test_invalid_blocks_and_messages_are_refused_on_construction() -> None:
    ok = make_block(0)
    with pytest.raises(StreamError, match="seq"):
        SampleBlock(-1, 0.0, RATE_HZ, CHANNELS, ok.samples)
    with pytest.raises(StreamError, match="rate_hz"):
        SampleBlock(0, 0.0, 0.0, CHANNELS, ok.samples)
    with pytest.raises(StreamError, match="t0"):
        SampleBlock(0, float("nan"), RATE_HZ, CHANNELS, ok.samples)
    with pytest.raises(StreamError, match="shape"):
        SampleBlock(0, 0.0, RATE_HZ, CHANNELS[:2], ok.samples)
    with pytest.raises(StreamError, match="unique"):
        SampleBlock(0, 0.0, RATE_HZ, ("a", "a", "b"), ok.samples)
    with pytest.raises(StreamError, match="allowed: configure"):
        ControlMessage("reboot")
    with pytest.raises(StreamError, match="channels"):
        ControlMessage("configure", {"rate_hz": RATE_HZ})
    with pytest.raises(StreamError, match="code"):
        ControlMessage("error", {"message": "x"})
    with pytest.raises(StreamError, match="seq"):
        SampleBlock(np.bool_(True), 0.0, RATE_HZ, CHANNELS, ok.samples)
    numpy_scalars = SampleBlock(np.uint32(3), np.float32(0.5), np.int64(10_000), CHANNELS, ok.samples)
    assert type(numpy_scalars.seq) is int and type(numpy_scalars.t0_s) is float
    assert encode_frame(numpy_scalars) == encode_frame(SampleBlock(3, 0.5, 1e4, CHANNELS, ok.samples))


def test_oversized_frame_is_refused_on_encode() -> None:
    with pytest.raises(StreamError, match="MAX_FRAME_BYTES"):
        encode_frame({"type": "status", "blob": b"\x00" * MAX_FRAME_BYTES})


# --- damage: skipped, counted, never used ------------------------------------------------

def test_every_single_byte_corruption_of_a_block_drops_only_that_block() -> None:
    blocks = [make_block(i, n=4) for i in range(3)]
    frames = [encode_frame(b) for b in blocks]
    for pos in range(len(frames[1])):
        damaged = bytearray(frames[1])
        damaged[pos] ^= 0x5A
        received, decoder = decode_all(frames[0] + bytes(damaged) + frames[2])
        assert [f.seq for f in received] == [0, 2], pos
        assert all(same_block(f, blocks[f.seq]) for f in received)
        checker = BlockChecker(decoder.report)
        assert checker.accept(received) == received
        report = decoder.report
        assert report.counts[StreamEventKind.GAP] == 1 and report.counts["missing_blocks"] == 1
        if pos >= len(SYNC_MARKER):  # a damaged marker just hides the frame; the gap shows it
            assert report.counts[StreamEventKind.HEADER_ERROR] + report.counts[StreamEventKind.CRC_ERROR] == 1


def test_lost_bytes_inside_a_frame_resynchronise_on_the_next_marker() -> None:
    frames = [encode_frame(make_block(i)) for i in range(4)]
    cut = frames[1][:40] + frames[1][60:]  # a serial line dropped 20 bytes
    received, decoder = decode_all(frames[0] + cut + frames[2] + frames[3], chunk=17)
    assert [f.seq for f in received] == [0, 2, 3]
    assert decoder.report.counts[StreamEventKind.CRC_ERROR] == 1
    assert decoder.skipped_bytes == len(cut)


def test_noise_between_frames_is_skipped_and_counted() -> None:
    noise = bytes(range(256)) * 3
    stream = encode_frame(make_block(0)) + noise + encode_frame(make_block(1))
    received, decoder = decode_all(stream, chunk=64)
    assert [f.seq for f in received] == [0, 1]
    assert decoder.skipped_bytes == len(noise) and decoder.report.clean


def test_header_claiming_4gib_is_skipped_without_buffering() -> None:
    length = struct.pack("<I", 0xFFFFFFFF)
    bogus = SYNC_MARKER + length + struct.pack("<I", zlib.crc32(length))
    decoder = FrameDecoder()
    assert decoder.feed(bogus + b"\x00" * 100) == []
    assert decoder.report.counts[StreamEventKind.OVERSIZE] == 1
    assert decoder.pending_bytes < len(SYNC_MARKER)
    assert [f.seq for f in decoder.feed(encode_frame(make_block(5)))] == [5]


@pytest.mark.parametrize("payload, kind", ids=["array-4G", "deep-nesting", "bin-4GiB", "ext", "not-a-map",
                                               "unknown-type", "data-size", "bool-seq", "no-rate"], argvalues=[
    (b"\xdd\xff\xff\xff\xff", StreamEventKind.UNDECODABLE),          # array claims 4G items
    (b"\x91" * 50_000 + b"\xc0", StreamEventKind.UNDECODABLE),       # deep nesting
    (b"\xc6\xff\xff\xff\xff", StreamEventKind.UNDECODABLE),          # bin claims 4 GiB
    (msgpack.packb(msgpack.ExtType(1, b"")), StreamEventKind.UNDECODABLE),  # no ext on this wire
    (msgpack.packb([1, 2]), StreamEventKind.INVALID_FRAME),
    (msgpack.packb({"type": "reboot"}), StreamEventKind.INVALID_FRAME),
    (msgpack.packb({"type": "block", "seq": 1, "t0": 0.0, "rate_hz": 1e4, "channels": ["a", "b"],
                    "data": b"\x00" * 12}), StreamEventKind.INVALID_FRAME),  # 12 bytes is not n x 2 x 4
    (msgpack.packb({"type": "block", "seq": True, "t0": 0.0, "rate_hz": 1e4, "channels": ["a"],
                    "data": b"\x00" * 4}), StreamEventKind.INVALID_FRAME),
    (msgpack.packb({"type": "block", "seq": 1, "t0": 0.0, "channels": ["a"], "data": b"\x00" * 4}),
     StreamEventKind.INVALID_FRAME),
])
def test_bad_payloads_with_good_crc_are_reported_not_returned(payload: bytes, kind: StreamEventKind) -> None:
    stream = raw_frame(payload) + encode_frame(make_block(0))
    received, decoder = decode_all(stream)
    assert [f.seq for f in received] == [0]
    assert decoder.report.counts[kind] == 1
    (event,) = decoder.report.events
    assert event.kind == kind and event.offset == 0


@settings(max_examples=200, deadline=None)
@given(data=st.binary(max_size=2000), chunk=st.integers(1, 500))
def test_random_bytes_never_raise_and_memory_stays_bounded(data: bytes, chunk: int) -> None:
    decoder = FrameDecoder(max_frame_bytes=256)
    for i in range(0, len(data), chunk):
        decoder.feed(data[i:i + chunk])
        assert decoder.pending_bytes <= 256 + FRAME_OVERHEAD_BYTES + chunk


# --- sequence checking -------------------------------------------------------------------

def test_checker_reports_gaps_duplicates_reordering_and_layout_changes() -> None:
    checker = BlockChecker()
    seqs = [0, 1, 1, 4, 3, 5]
    accepted = [b.seq for b in checker.accept([make_block(s) for s in seqs])]
    assert accepted == [0, 1, 4, 5]
    counts = checker.report.counts
    assert counts[StreamEventKind.DUPLICATE] == 1 and counts[StreamEventKind.OUT_OF_ORDER] == 1
    assert counts[StreamEventKind.GAP] == 1 and counts["missing_blocks"] == 2
    gap = next(e for e in checker.report.events if e.kind == StreamEventKind.GAP)
    assert gap.seq == 4 and "2..3" in gap.detail
    assert not checker.check(make_block(6, channels=("a", "b", "c")))
    assert not checker.check(make_block(6, rate_hz=5000.0))
    assert counts[StreamEventKind.LAYOUT_CHANGE] == 2
    assert checker.check(make_block(7, start_sample=9999))  # accepted but reported
    assert counts[StreamEventKind.TIME_JUMP] == 0  # seq 6 missing: a gap, not a jump
    assert checker.check(make_block(8, start_sample=20_000))
    assert counts[StreamEventKind.TIME_JUMP] == 1
    checker.reset()
    assert checker.check(make_block(0))  # new acquisition: sequence restarts
    assert checker.blocks_accepted == 7
    assert "duplicate=1" in checker.report.summary()


def test_stream_report_keeps_counts_beyond_its_event_window() -> None:
    report = StreamReport(max_events=3)
    for i in range(10):
        report.add(StreamEventKind.CRC_ERROR, f"#{i}", offset=i)
    assert report.counts[StreamEventKind.CRC_ERROR] == 10
    assert [e.offset for e in report.events] == [7, 8, 9]
    assert not report.clean and StreamReport().summary() == "clean"


# --- assembly ----------------------------------------------------------------------------

def test_assembly_fills_missing_blocks_with_nan_and_marks_them() -> None:
    blocks = [make_block(0), make_block(1), make_block(4), make_block(3, n=20, start_sample=150)]
    out = assemble_blocks(blocks)
    n = 5 * BLOCK_SAMPLES
    assert out.valid.size == n and out.channels == CHANNELS and out.t0_s == 0.0
    assert out.gaps == [(100, 50), (170, 30)]
    expect_valid = np.zeros(n, bool)
    expect_valid[:100] = expect_valid[150:170] = expect_valid[200:] = True
    np.testing.assert_array_equal(out.valid, expect_valid)
    for c, name in enumerate(CHANNELS):
        series = out.data[name]
        assert series.dtype == np.float32 and series.flags.c_contiguous
        assert np.isnan(series[~out.valid]).all()
        np.testing.assert_array_equal(series[out.valid], (np.arange(n) + 0.25 * c)[out.valid])
    np.testing.assert_allclose(out.time_s[[0, 1, -1]], [0.0, 1e-4, (n - 1) * 1e-4])


def test_assembly_refuses_inconsistent_input() -> None:
    with pytest.raises(StreamError, match="no sample blocks"):
        assemble_blocks([])
    with pytest.raises(StreamError, match="overlaps"):
        assemble_blocks([make_block(0), make_block(1, start_sample=10)])
    with pytest.raises(StreamError, match="expected"):
        assemble_blocks([make_block(0), make_block(1, rate_hz=5000.0)])
    with pytest.raises(StreamError, match="max_samples"):
        assemble_blocks([make_block(0), make_block(1, start_sample=10**9)], max_samples=10**6)


# --- over real byte streams, read by the bench's DAQ driver --------------------------------

def poll_until(daq: DaqDriver, last_seq: int, polls: int = 400) -> list[SampleBlock]:
    """The blocks the driver accepts until ``last_seq`` arrives (bounded by a count of reads)."""
    got: list[SampleBlock] = []
    for _ in range(polls):
        got += daq.poll()
        if got and got[-1].seq == last_seq:
            return got
    raise AssertionError(f"block {last_seq} not received in {polls} reads; got {[b.seq for b in got]}")


def test_link_over_loop_url_with_injected_gap_and_corruption() -> None:
    # loop:// holds 4096 bytes; the write timeout turns a full loop into an error, not a hang.
    with DaqDriver("loop://", read_timeout_s=0.01) as daq:
        got: list[SampleBlock] = []
        for seq in range(8):
            frame = encode_frame(make_block(seq))
            if seq == 3:
                continue  # lost on the way
            if seq == 5:
                frame = frame[:30] + bytes([frame[30] ^ 0xFF]) + frame[31:]
            daq.port.write(frame)
            got += daq.poll()
        if not got or got[-1].seq != 7:
            got += poll_until(daq, 7)
        assert [b.seq for b in got] == [0, 1, 2, 4, 6, 7]
        assert daq.report.counts[StreamEventKind.CRC_ERROR] == 1 and daq.report.counts["missing_blocks"] == 2
        out = assemble_blocks(got)
        assert out.gaps == [(150, 50), (250, 50)] and np.isnan(out.data[CHANNELS[0]][250:300]).all()


@pytest.fixture
def tcp_daq() -> Iterator[tuple[DaqDriver, socket.socket]]:
    """The bench's DAQ driver on socket:// and the accepted server socket, both on 127.0.0.1."""
    with socket.create_server(("127.0.0.1", 0)) as listener:
        daq = DaqDriver(f"socket://127.0.0.1:{listener.getsockname()[1]}")
        server, _ = listener.accept()
    server.settimeout(5.0)
    try:
        yield daq, server
    finally:
        daq.close()
        server.close()


def test_link_over_tcp_socket(tcp_daq: tuple[DaqDriver, socket.socket]) -> None:
    daq, server = tcp_daq
    server.sendall(encode_frame(ControlMessage("ack", {"of": "start"})))  # the device answers at once
    daq.start()
    device = FrameDecoder()
    assert device.feed(server.recv(4096)) == [ControlMessage("start")]
    frames_out = {s: bytearray(encode_frame(make_block(s))) for s in range(20) if s != 7}
    frames_out[12][-40:-36] = b"\x00\x00\x00\x00"  # inside the sample data
    server.sendall(b"".join(frames_out.values()))
    got = poll_until(daq, 19)
    assert [b.seq for b in got] == [s for s in range(20) if s not in (7, 12)]
    report = daq.report
    assert report.counts["missing_blocks"] == 2 and report.counts[StreamEventKind.GAP] == 2
    assert report.counts[StreamEventKind.CRC_ERROR] + report.counts[StreamEventKind.HEADER_ERROR] == 1
    server.shutdown(socket.SHUT_WR)
    with pytest.raises(StreamError):  # the peer went away: a clear error, not a hang
        poll_until(daq, 20)


class CountingPort:
    """A pyserial port that counts the reads asked of it."""

    def __init__(self, port: serial.SerialBase) -> None:
        self._port = port
        self.reads = 0

    def read(self, size: int = 1) -> bytes:
        self.reads += 1
        return self._port.read(size)

    @property
    def timeout(self) -> float | None:
        return self._port.timeout

    @timeout.setter
    def timeout(self, value: float | None) -> None:
        self._port.timeout = value

    def __getattr__(self, name: str) -> Any:
        return getattr(self._port, name)


def test_a_burst_over_tcp_is_read_in_few_reads_and_nothing_before_the_end_is_lost(
        tcp_daq: tuple[DaqDriver, socket.socket]) -> None:
    daq, server = tcp_daq
    port = daq.port = CountingPort(daq.port)
    n_blocks = 80  # 0.4 s at 10 kHz, ~55 kB: fits the socket buffers, so sendall cannot stall
    server.sendall(b"".join(encode_frame(make_block(s)) for s in range(n_blocks)))
    server.shutdown(socket.SHUT_WR)  # the end of the stream right behind the burst
    got = poll_until(daq, n_blocks - 1)
    assert [b.seq for b in got] == list(range(n_blocks)) and daq.report.clean
    with pytest.raises(StreamError, match="DAQ link"):
        daq.poll()
    # pyserial's socket:// says at most 1 byte is waiting; read by that, this took ~55,000 reads.
    assert port.reads <= 10
    assert port.timeout == daq.read_timeout_s  # the port's own timeout is restored after each read
