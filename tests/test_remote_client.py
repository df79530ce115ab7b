"""protocols/remote_client.py: the same WebSocket bytes as python-can-remote's own framing."""

from __future__ import annotations

import socket
import threading

import pytest
from can_remote.websocket import WebSocket, WebsocketClosed
from hypothesis import given, settings
from hypothesis import strategies as st

from protocols import remote_client


class _Original(WebSocket):
    """python-can-remote's WebSocket with its own framing methods (the oracle)."""

    wait = remote_client.ORIGINAL["wait"]
    read_frame = remote_client.ORIGINAL["read_frame"]
    send_frame = remote_client.ORIGINAL["send_frame"]


def _pair(tx_cls: type, rx_cls: type, *, masked: bool) -> tuple[WebSocket, WebSocket, list[socket.socket]]:
    a, b = socket.socketpair()
    a.settimeout(5.0)
    b.settimeout(5.0)
    tx, rx = tx_cls(None, "p", sock=a), rx_cls(None, "p", sock=b)
    tx.mask = masked  # a client masks what it sends; a server does not
    return tx, rx, [a, b]


payloads = st.lists(st.binary(max_size=200), min_size=1, max_size=8)


@settings(max_examples=60, deadline=None)
@given(payloads, st.booleans())
def test_patched_sender_is_read_by_the_librarys_reader(frames, masked):
    remote_client.install()
    tx, rx, socks = _pair(WebSocket, _Original, masked=masked)
    try:
        for data in frames:
            tx.send_frame(0x2, data)
        assert [rx.read_frame() for _ in frames] == [(0x2, bytearray(d)) for d in frames]
    finally:
        for s in socks:
            s.close()


@settings(max_examples=60, deadline=None)
@given(payloads, st.booleans(), st.integers(1, 7))
def test_patched_reader_reads_the_librarys_frames_however_they_are_cut(frames, masked, cut):
    remote_client.install()
    tx, rx, socks = _pair(_Original, WebSocket, masked=masked)
    try:
        # Capture the library's bytes, then deliver them in cut-byte pieces.
        sink_a, sink_b = socket.socketpair()
        tx.socket = sink_a
        for data in frames:
            tx.send_frame(0x2, data)
        sink_a.close()
        wire = b""
        while chunk := sink_b.recv(65536):
            wire += chunk
        sink_b.close()
        # Pieces from another thread: a socket buffer holds only so many tiny sends.
        feeder = threading.Thread(target=lambda: [socks[0].sendall(wire[i:i + cut])
                                                  for i in range(0, len(wire), cut)])
        feeder.start()
        got = []
        try:
            for _ in frames:
                assert rx.wait(5.0)
                got.append(rx.read_frame())
        finally:
            feeder.join(10.0)
        assert got == [(0x2, bytearray(d)) for d in frames]
        assert not rx.wait(0.0)  # nothing left over
    finally:
        for s in socks:
            s.close()


def test_long_frames_and_a_closed_socket():
    remote_client.install()
    tx, rx, socks = _pair(WebSocket, _Original, masked=True)
    try:
        for n in (126, 70_000):
            tx.send_frame(0x2, bytes(range(256)) * (n // 256) + bytes(n % 256))
            assert len(rx.read_frame()[1]) == n
        socks[0].close()
        reader = WebSocket(None, "p", sock=socks[1])
        with pytest.raises(WebsocketClosed):
            reader.read_frame()
    finally:
        for s in socks:
            s.close()
