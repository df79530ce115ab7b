"""Rig link: command parsing, the SCPI error queue, block uploads, and the client against a
small server over a socket pair and over pyserial socket:// on 127.0.0.1."""

from __future__ import annotations

import dataclasses
import socket
import threading
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import serial
from hypothesis import given, settings
from hypothesis import strategies as st

from protocols.errors import StreamError
from protocols.rig_wire import (MAX_LINE_BYTES, NO_ERROR, ErrorQueue, RigClient, RigCommandParser, RigHeader,
                                RigSetup, RigState, ScpiCode, ScpiErrorEntry, Specimen, SprungMass, encode_drive,
                                format_block, format_command, format_reply)


def parse(data: bytes, **kwargs: Any) -> tuple[list[tuple[str, Any]], list[int]]:
    parser = RigCommandParser(**kwargs)
    commands = [(c.header, c.value) for c in parser.feed(data)]
    codes = []
    while len(parser.errors):
        codes.append(parser.errors.pop().code)
    return commands, codes


# --- parsing -----------------------------------------------------------------------------

@pytest.mark.parametrize("line, header, value", [
    (b"*IDN?", RigHeader.IDN, None),
    (b"*rst", RigHeader.RST, None),
    (b"*CLS", RigHeader.CLS, None),
    (b"CONF:SBDS ON", RigHeader.SBDS, True),
    (b"conf:sbds off", RigHeader.SBDS, False),
    (b":CONFIGURE:SBDS 1", RigHeader.SBDS, True),
    (b"CONF:SPRUNG FIXED", RigHeader.SPRUNG, SprungMass.FIXED),
    (b"CONF:SPR free", RigHeader.SPRUNG, SprungMass.FREE),
    (b"CONF:TBAR 0", RigHeader.TBAR, False),
    (b"CONF:SPEC BUFFER", RigHeader.SPEC, Specimen.BUFFER),
    (b"conf:spec buff", RigHeader.SPEC, Specimen.BUFFER),
    (b"CONF:SPECIMEN SUSP", RigHeader.SPEC, Specimen.SUSPENSION),
    (b":CONFIGURE:SPECIMEN suspension", RigHeader.SPEC, Specimen.SUSPENSION),
    (b"DRIVE:RATE 10000", RigHeader.RATE, 10000.0),
    (b"DRIV:RATE 2.5e3 Hz", RigHeader.RATE, 2500.0),
    (b"drive:rate .5E+1", RigHeader.RATE, 5.0),
    (b"START", RigHeader.START, None),
    (b"STAR", RigHeader.START, None),
    (b"STOP", RigHeader.STOP, None),
    (b"STAT?", RigHeader.STAT, None),
    (b"STATUS?", RigHeader.STAT, None),
    (b"SYST:ERR?", RigHeader.ERR, None),
    (b"system:error?", RigHeader.ERR, None),
])
def test_each_command_parses(line: bytes, header: RigHeader, value: Any) -> None:
    for ending in (b"\n", b"\r\n"):
        assert parse(b"  " + line + ending) == ([(header, value)], [])


@pytest.mark.parametrize("line, code", [
    (b"FOO", ScpiCode.UNDEFINED_HEADER),
    (b"CONF:SBDS? ON", ScpiCode.UNDEFINED_HEADER),
    (b"STAT", ScpiCode.UNDEFINED_HEADER),          # the query needs its '?'
    (b"CONFIG:SBDS ON", ScpiCode.UNDEFINED_HEADER),  # neither long nor short form
    (b"CONF:SBDS", ScpiCode.MISSING_PARAMETER),
    (b"CONF:SBDS MAYBE", ScpiCode.ILLEGAL_PARAMETER_VALUE),
    (b"CONF:SPRUNG LOOSE", ScpiCode.ILLEGAL_PARAMETER_VALUE),
    (b"CONF:SPEC", ScpiCode.MISSING_PARAMETER),
    (b"CONF:SPEC TYRE", ScpiCode.ILLEGAL_PARAMETER_VALUE),
    (b"CONF:SPEC BUF", ScpiCode.ILLEGAL_PARAMETER_VALUE),  # neither long nor short form
    (b"CONF:SPEC BUFF,SUSP", ScpiCode.PARAMETER_NOT_ALLOWED),
    (b"CONF:SPECI BUFF", ScpiCode.UNDEFINED_HEADER),
    (b"CONF:TBAR ON,OFF", ScpiCode.PARAMETER_NOT_ALLOWED),
    (b"START NOW", ScpiCode.PARAMETER_NOT_ALLOWED),
    (b"DRIVE:RATE", ScpiCode.MISSING_PARAMETER),
    (b"DRIVE:RATE fast", ScpiCode.NUMERIC_DATA_ERROR),
    (b"DRIVE:RATE 1_000", ScpiCode.NUMERIC_DATA_ERROR),
    (b"DRIVE:RATE nan", ScpiCode.NUMERIC_DATA_ERROR),
    (b"DRIVE:RATE inf", ScpiCode.NUMERIC_DATA_ERROR),
    (b"DRIVE:RATE 0", ScpiCode.DATA_OUT_OF_RANGE),
    (b"DRIVE:RATE 1e400", ScpiCode.DATA_OUT_OF_RANGE),
    (b"DRIVE:RATE 200000", ScpiCode.DATA_OUT_OF_RANGE),
    (b"DRIVE:UPLOAD 800", ScpiCode.MISSING_PARAMETER),
    (b"START\xff", ScpiCode.INVALID_CHARACTER),
    (b"ST\x01ART", ScpiCode.INVALID_CHARACTER),
])
def test_bad_commands_queue_one_error_and_parsing_continues(line: bytes, code: ScpiCode) -> None:
    assert parse(line + b"\n*IDN?\n") == ([(RigHeader.IDN, None)], [code])


def test_drive_upload_round_trips_byte_by_byte() -> None:
    displacement_m = np.sin(np.linspace(0, 20, 1000)) * 0.05
    data = format_command(RigHeader.UPLOAD, encode_drive(displacement_m)) + b"STAT?\n"
    parser = RigCommandParser()
    commands = []
    for i in range(len(data)):
        commands += parser.feed(data[i:i + 1])
    assert [c.header for c in commands] == [RigHeader.UPLOAD, RigHeader.STAT]
    np.testing.assert_array_equal(commands[0].value, displacement_m)
    assert len(parser.errors) == 0 and parser.pending_bytes == 0


def test_block_holding_newlines_and_hashes_is_taken_whole() -> None:
    raw = np.frombuffer(b"\n#\n;\r\n#9\n\n\n#1\n\n\r", dtype="<f8")  # 16 bytes of framing characters
    commands, codes = parse(b"DRIVE:UPLOAD " + format_block(raw.tobytes()) + b"\r\nSTOP\n")
    assert codes == [] and [h for h, _ in commands] == [RigHeader.UPLOAD, RigHeader.STOP]
    assert commands[0][1].tobytes() == raw.tobytes()


@pytest.mark.parametrize("data, code", [
    (b"DRIVE:UPLOAD #0abc\n", ScpiCode.INVALID_BLOCK_DATA),              # indefinite length
    (b"DRIVE:UPLOAD #2x8\n", ScpiCode.INVALID_BLOCK_DATA),               # length not digits
    (b"DRIVE:UPLOAD #17abcdefg\n", ScpiCode.INVALID_BLOCK_DATA),         # not float64s
    (b"DRIVE:UPLOAD #10\n", ScpiCode.INVALID_BLOCK_DATA),                # empty drive
    (b"DRIVE:UPLOAD #18" + np.array([np.nan]).tobytes() + b"\n", ScpiCode.DATA_OUT_OF_RANGE),
    (b"CONF:SBDS #18" + bytes(8) + b"\n", ScpiCode.DATA_TYPE_ERROR),     # block where none belongs
    (b"DRIVE:UPLOAD 8 #18" + bytes(8) + b"\n", ScpiCode.PARAMETER_NOT_ALLOWED),
    (b"DRIVE:UPLOAD #18" + bytes(8) + b" junk\n", ScpiCode.SYNTAX_ERROR),  # data after the block
    (b"#18" + bytes(8) + b"\n", ScpiCode.UNDEFINED_HEADER),
])
def test_bad_blocks_queue_one_error_and_stay_in_step(data: bytes, code: ScpiCode) -> None:
    assert parse(data + b"*IDN?\n") == ([(RigHeader.IDN, None)], [code])


def test_specimen_lines_keep_stream_order_and_are_data_inside_blocks() -> None:
    block = b"CONF:SPEC BUFFER\n#9xyz\nCONF"  # framing characters inside a drive block
    data = (b"DRIVE:UPLOAD " + format_block(block[:24]) + b"\nconf:spec buff\nSTART\n:CONFIGURE:SPECIMEN susp\n"
            b"FOO\nCONF:SPEC\nCONF:SPEC X,Y\n*IDN?\n")
    commands, codes = parse(data)
    assert [h for h, _ in commands] == [RigHeader.UPLOAD, RigHeader.SPEC, RigHeader.START, RigHeader.SPEC,
                                        RigHeader.IDN]
    assert commands[0][1].tobytes() == block[:24]
    assert [commands[1][1], commands[3][1]] == [Specimen.BUFFER, Specimen.SUSPENSION]
    assert codes == [ScpiCode.UNDEFINED_HEADER, ScpiCode.MISSING_PARAMETER, ScpiCode.PARAMETER_NOT_ALLOWED]


def test_oversized_block_is_refused_and_skipped_without_buffering() -> None:
    parser = RigCommandParser(max_block_bytes=1024)
    assert parser.feed(b"DRIVE:UPLOAD #6100000") == []
    assert parser.errors.pop().code == ScpiCode.TOO_MUCH_DATA
    for _ in range(100):  # the refused block streams through
        assert parser.feed(b"\n" * 1000) == []
        assert parser.pending_bytes <= 1000
    assert [c.header for c in parser.feed(b"\nSTAT?\n")] == [RigHeader.STAT]
    assert len(parser.errors) == 0


def test_overlong_line_is_refused_and_dropped() -> None:
    parser = RigCommandParser()
    assert parser.feed(b"A" * (MAX_LINE_BYTES + 1)) == []
    assert parser.pending_bytes == 0
    assert parser.feed(b"A" * 10_000) == [] and parser.pending_bytes == 0
    assert [c.header for c in parser.feed(b"AAA\n*IDN?\n")] == [RigHeader.IDN]
    assert parser.errors.pop().code == ScpiCode.COMMAND_ERROR and len(parser.errors) == 0


# --- error queue -------------------------------------------------------------------------

def test_error_queue_is_fifo_and_reports_overflow() -> None:
    q = ErrorQueue(capacity=3)
    assert q.pop() == NO_ERROR and NO_ERROR.format() == '0,"No error"'
    for code in (ScpiCode.UNDEFINED_HEADER, ScpiCode.DATA_OUT_OF_RANGE, ScpiCode.SYNTAX_ERROR,
                 ScpiCode.COMMAND_ERROR):
        q.push(code, "x")
    assert [q.pop().format() for _ in range(4)] == ['-113,"Undefined header;x"', '-222,"Data out of range;x"',
                                                    '-350,"Queue overflow"', '0,"No error"']
    q.push(ScpiCode.EXECUTION_ERROR)
    q.clear()
    assert len(q) == 0


@given(code=st.integers(-999, 999), message=st.text(st.characters(min_codepoint=32, max_codepoint=126)))
def test_error_entry_format_and_parse_round_trip(code: int, message: str) -> None:
    entry = ScpiErrorEntry(code, message)
    assert ScpiErrorEntry.parse(entry.format()) == entry


def test_malformed_error_reply_is_refused() -> None:
    with pytest.raises(StreamError, match="SYST:ERR"):
        ScpiErrorEntry.parse("-113 Undefined header")


# --- properties --------------------------------------------------------------------------

_lines = st.sampled_from([b"*IDN?\n", b"CONF:SBDS ON\n", b"FOO\n", b"DRIVE:RATE 1e9\n", b"STAT?\r\n",
                          b"DRIVE:UPLOAD #216" + bytes(16) + b"\n", b"DRIVE:UPLOAD #0\n", b"\n",
                          b"DRIVE:UPLOAD #14abcd\n", b"CONF:SPRUNG FREE\n", b"\xff\n"])


@settings(max_examples=150, deadline=None)
@given(lines=st.lists(_lines, max_size=12), chunk=st.integers(1, 40))
def test_chunking_never_changes_the_outcome(lines: list[bytes], chunk: int) -> None:
    data = b"".join(lines)
    whole = parse(data)
    parser = RigCommandParser()
    commands = []
    for i in range(0, len(data), chunk):
        commands += [(c.header, c.value) for c in parser.feed(data[i:i + chunk])]
    codes = []
    while len(parser.errors):
        codes.append(parser.errors.pop().code)
    assert [h for h, _ in commands] == [h for h, _ in whole[0]] and codes == whole[1]


_FRAGMENTS = [b"*IDN?\n", b"START\n", b"CONF:SBDS ON\n", b"CONF:SPEC BUFF\n", b"conf:specimen susp\r\n",
              b"CONF:SPEC\n", b"CONF:SPEC TYRE\n", b"FOO\n", b"\n", b"#", b"DRIVE:UPLOAD ", b"CONF:SPEC ",
              b"#18" + bytes(8), b"#216" + b"CONF:SPEC BUFF\n\n", b"#0", b"#2x", b"\r\n", b"x" * 50,
              format_command(RigHeader.UPLOAD, encode_drive([0.0, 0.01])), b"DRIVE:RATE 5e3\n"]


@settings(max_examples=300, deadline=None)
@given(parts=st.lists(st.sampled_from(_FRAGMENTS), max_size=30), chunk=st.integers(1, 7))
def test_specimen_commands_parse_alike_in_any_chunking_next_to_blocks(parts: list[bytes], chunk: int) -> None:
    data = b"".join(parts)
    whole = RigCommandParser(max_line_bytes=64)
    expected = whole.feed(data)
    parser = RigCommandParser(max_line_bytes=64)
    got = []
    for i in range(0, len(data), chunk):
        got += parser.feed(data[i:i + chunk])
    assert [(c.header, repr(c.value)) for c in got] == [(c.header, repr(c.value)) for c in expected]
    assert [parser.errors.pop() for _ in range(len(parser.errors))] == \
        [whole.errors.pop() for _ in range(len(whole.errors))]
    # Only a specimen line standing on its own is the command: never one inside a block.
    assert sum(c.header is RigHeader.SPEC for c in got) <= sum(p in (b"CONF:SPEC BUFF\n", b"conf:specimen susp\r\n")
                                                               for p in parts)


@settings(max_examples=200, deadline=None)
@given(data=st.binary(max_size=3000), chunk=st.integers(1, 500))
def test_random_bytes_never_raise_and_memory_stays_bounded(data: bytes, chunk: int) -> None:
    parser = RigCommandParser(max_line_bytes=100, max_block_bytes=200)
    for i in range(0, len(data), chunk):
        parser.feed(data[i:i + chunk])
        assert parser.pending_bytes <= 200 + 100 + chunk
    assert len(parser.errors) <= parser.errors.capacity


@settings(max_examples=100, deadline=None)
@given(rate_hz=st.floats(1.0, 100_000.0), on=st.booleans(),
       drive=st.lists(st.floats(-1.0, 1.0), min_size=1, max_size=50))
def test_formatted_commands_parse_back(rate_hz: float, on: bool, drive: list[float]) -> None:
    data = (format_command(RigHeader.RATE, rate_hz) + format_command(RigHeader.TBAR, on)
            + format_command(RigHeader.SPRUNG, SprungMass.FIXED) + format_command(RigHeader.SPEC, Specimen.BUFFER)
            + format_command("DRIVE:UPLOAD", encode_drive(drive)))
    commands, codes = parse(data)
    assert codes == []
    assert commands[:4] == [(RigHeader.RATE, rate_hz), (RigHeader.TBAR, on), (RigHeader.SPRUNG, SprungMass.FIXED),
                            (RigHeader.SPEC, Specimen.BUFFER)]
    np.testing.assert_array_equal(commands[4][1], drive)


def test_formatting_refuses_what_cannot_travel() -> None:
    with pytest.raises(ValueError):
        format_command("CONF:WHATEVER")
    with pytest.raises(ValueError, match="one line"):
        format_command(RigHeader.SPRUNG, "FREE\nSTART")
    with pytest.raises(ValueError, match="finite"):
        encode_drive([0.0, float("inf")])
    with pytest.raises(ValueError, match="one line"):
        format_reply("IDLE\n")


# --- client against a small server -------------------------------------------------------

class FakeRig:
    """The smallest server the parser supports: what firmware_sim's rig will do, minus physics."""

    def __init__(self, conn: socket.socket) -> None:
        self.conn = conn
        self.parser = RigCommandParser()
        self.state = RigState.IDLE
        self.drive_m: np.ndarray | None = None
        self.settings: dict[str, Any] = {}
        self.thread = threading.Thread(target=self._serve, name="FakeRig")
        self.thread.start()

    def _serve(self) -> None:
        while data := self.conn.recv(65536):
            for cmd in self.parser.feed(data):
                self._execute(cmd.header, cmd.value)

    def _execute(self, header: RigHeader, value: Any) -> None:
        reply = {RigHeader.IDN: "SBDS-HIL,firmware_sim,0,0.1", RigHeader.STAT: self.state}.get(header)
        if header is RigHeader.ERR:
            reply = self.parser.errors.pop().format()
        elif header is RigHeader.UPLOAD:
            self.drive_m = value
        elif header is RigHeader.START:
            if self.drive_m is None:
                self.parser.errors.push(ScpiCode.SETTINGS_CONFLICT, "no drive file")
            else:
                self.state = RigState.RUNNING
        elif header is RigHeader.CLS:
            self.parser.errors.clear()
        elif not header.is_query:
            self.settings[header] = value
        if reply is not None:
            self.conn.sendall(format_reply(reply))


@pytest.fixture
def socketpair_client() -> Iterator[tuple[RigClient, FakeRig]]:
    ours, theirs = socket.socketpair()
    ours.settimeout(5.0)
    rig = FakeRig(theirs)
    port = ours.makefile("rwb")
    try:
        yield RigClient(port), rig
    finally:
        port.close()
        ours.shutdown(socket.SHUT_RDWR)
        ours.close()
        rig.thread.join()
        theirs.close()


def test_client_drives_a_rig_over_a_socket_file(socketpair_client: tuple[RigClient, FakeRig]) -> None:
    client, rig = socketpair_client
    assert client.identify() == "SBDS-HIL,firmware_sim,0,0.1"
    client.start()  # no drive file yet: the rig refuses and queues why
    with pytest.raises(StreamError, match='-221,"Settings conflict;no drive file"'):
        client.check_errors()
    with pytest.raises(ValueError, match="specimen 'TYRE'; allowed: SUSP, BUFFER"):
        client.configure(sbds=True, specimen="TYRE")  # refused before anything is sent
    client.configure(sbds=False, sprung="free", tbar=True, specimen="buffer")
    drive_m = np.linspace(0.0, 0.02, 5000)
    client.upload_drive(drive_m, rate_hz=10_000.0)
    client.port.write(b"BOGUS:CMD\n")  # what format_command would refuse to build
    client.start()
    assert client.state() is RigState.RUNNING
    assert [e.code for e in client.errors()] == [ScpiCode.UNDEFINED_HEADER]
    client.check_errors()
    assert rig.settings == {RigHeader.SBDS: False, RigHeader.SPRUNG: SprungMass.FREE, RigHeader.TBAR: True,
                            RigHeader.SPEC: Specimen.BUFFER, RigHeader.RATE: 10_000.0}
    np.testing.assert_array_equal(rig.drive_m, drive_m)


def test_a_rig_setup_is_sent_whole_and_reads_back(socketpair_client: tuple[RigClient, FakeRig]) -> None:
    client, rig = socketpair_client
    setup = RigSetup(sbds=False, sprung=SprungMass.FIXED, torsion_bar=False, specimen=Specimen.BUFFER)
    client.set_up(setup)
    client.identify()  # a query: every command before it has been taken
    assert rig.settings == {RigHeader.SBDS: False, RigHeader.SPRUNG: SprungMass.FIXED, RigHeader.TBAR: False,
                            RigHeader.SPEC: Specimen.BUFFER}
    assert (setup.configuration, setup.sprung_fixed) == ("original", True)
    assert dataclasses.replace(setup, sbds=True).configuration == "sbds"
    # The recorded form names what each CONF command carried.
    assert setup.as_dict() == {"sbds": False, "sprung": "FIXED", "tbar": False, "specimen": "BUFFER"}


def test_client_over_pyserial_socket_url() -> None:
    with socket.create_server(("127.0.0.1", 0)) as listener:
        port = serial.serial_for_url(f"socket://127.0.0.1:{listener.getsockname()[1]}", timeout=5.0)
        conn, _ = listener.accept()
    rig = FakeRig(conn)
    try:
        client = RigClient(port)
        client.reset()
        assert client.state() is RigState.IDLE
        assert client.errors() == []
    finally:
        port.close()
        rig.thread.join()
        conn.close()
    assert RigHeader.RST in rig.settings


def test_missing_reply_is_a_clear_error() -> None:
    ours, theirs = socket.socketpair()
    ours.settimeout(0.05)  # nobody answers; the port's own timeout bounds the wait
    try:
        with pytest.raises(StreamError, match="no reply to b'STAT\\?'"):
            RigClient(ours.makefile("rwb")).state()
    finally:
        ours.close()
        theirs.close()


def test_unexpected_reply_is_a_clear_error() -> None:
    port = serial.serial_for_url("loop://", timeout=1.0)  # echoes: the 'reply' is the query itself
    try:
        with pytest.raises(StreamError, match="STAT\\? reply 'STAT\\?'; expected one of IDLE"):
            RigClient(port).state()
        port.write(b"x" * 20)
        with pytest.raises(StreamError, match="reply too long"):
            RigClient(port, max_reply_bytes=10).identify()
    finally:
        port.close()
