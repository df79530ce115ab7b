"""The loopback bridge's relay (runtime/relay.py): framing, filters, protocol corners.

The bus semantics every client relies on (who receives what, filters, a stalled or killed
client) are tested over both bridge servers in tests/test_bus.py; here the pieces the
relay writes itself are checked against python-can-remote's and python-can's own code.
"""

from __future__ import annotations

import contextlib
import json
import socket
from collections.abc import Iterator

import can
import pytest
from can_remote.websocket import WebSocket
from hypothesis import given, settings
from hypothesis import strategies as st

from runtime.bus import RemoteBridge
from runtime.relay import matches, unmask, ws_frame


def _python_can_unmask(payload: bytes, mask: bytes) -> bytes:
    # python-can-remote's WebSocket.read_frame loop, verbatim in effect.
    return bytes(b ^ mask[i % 4] for i, b in enumerate(payload))


@given(st.binary(max_size=300), st.binary(min_size=4, max_size=4))
def test_unmask_equals_the_per_byte_rule(payload, mask):
    assert unmask(payload, mask) == _python_can_unmask(payload, mask)


@pytest.mark.parametrize("n, head", [(0, 2), (125, 2), (126, 4), (65535, 4), (65536, 10)])
def test_ws_frame_length_encodings(n, head):
    frame = ws_frame(0x2, bytes(n))
    assert frame[0] == 0x82 and len(frame) == head + n
    assert frame[1] == (n if n <= 125 else 126 if n <= 65535 else 127)


_filters = st.lists(st.fixed_dictionaries(
    {"can_id": st.integers(0, 0x1FFFFFFF), "can_mask": st.integers(0, 0x1FFFFFFF)},
    optional={"extended": st.booleans()}), max_size=4)


@settings(max_examples=300)
@given(_filters, st.integers(0, 0x7FF), st.booleans())
def test_filter_rule_equals_python_cans(filters, arb_id, extended):
    bus = can.Bus(interface="virtual", channel="relay-filter-oracle", can_filters=filters or None)
    try:
        msg = can.Message(arbitration_id=arb_id, is_extended_id=extended)
        assert matches(filters or None, arb_id, extended) == bus._matches_filters(msg)
    finally:
        bus.shutdown()


@pytest.fixture(scope="module")
def relay():
    with RemoteBridge(server="relay") as bridge:
        yield bridge


def _address(bridge: RemoteBridge) -> tuple[str, int]:
    host_port = bridge.url.removeprefix("ws://").strip("/")
    host, port = host_port.rsplit(":", 1)
    return host, int(port)


def test_plain_http_gets_a_404_naming_what_the_bridge_serves(relay):
    with socket.create_connection(_address(relay), timeout=5) as s:
        s.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n")
        reply = b""
        while chunk := s.recv(4096):
            reply += chunk
    assert reply.startswith(b"HTTP/1.1 404") and b"CAN over WebSocket only" in reply


@contextlib.contextmanager
def _client(bridge: RemoteBridge, protocols: list[str]) -> Iterator[WebSocket]:
    """A raw python-can-remote WebSocket client that has joined the bus; closed afterwards."""
    ws = WebSocket(bridge.url, protocols)
    try:
        ws.socket.settimeout(5.0)
        ws.send(json.dumps({"type": "bus_request", "payload": {"config": {}}}))
        assert json.loads(ws.read())["type"] == "bus_response"
        yield ws
    finally:
        ws.close()
        ws.socket.close()


def test_a_json_protocol_client_gets_frames_as_json_events(relay):
    with _client(relay, ["can.json.v1"]) as ws:
        assert ws.protocol == "can.json.v1"
        with relay.open() as tx:
            tx.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
            event = json.loads(ws.read())
    assert event["type"] == "message"
    payload = event["payload"]
    assert payload["arbitration_id"] == 0x123 and payload["data"] == [1, 2] and not payload["is_extended_id"]


def test_a_json_frame_from_a_client_reaches_binary_clients(relay):
    with _client(relay, ["can.json.v1"]) as ws, relay.open() as rx:
        ws.send(json.dumps({"type": "message", "payload": {
            "arbitration_id": 0x77, "data": [9], "dlc": 1, "is_extended_id": False}}))
        got = rx.recv(5.0)
    assert got is not None and got.arbitration_id == 0x77 and bytes(got.data) == b"\x09"


def test_periodic_tasks_and_unknown_events_are_refused_with_a_reason(relay):
    with _client(relay, ["can.binary+json.v1"]) as ws:
        ws.send(json.dumps({"type": "periodic_start", "payload": {}}))
        assert "periodic tasks are not run by this bridge" in json.loads(ws.read())["payload"]
        ws.send(json.dumps({"type": "launch_missiles"}))
        assert "unknown event type 'launch_missiles'" in json.loads(ws.read())["payload"]
        ws.send("not json")
        assert "expected a JSON object" in json.loads(ws.read())["payload"]
