"""The loopback bridge's relay: python-can-remote's wire protocol, one thread, no copies.

Clients are python-can-remote's own ``remote`` interface (``-i remote -c ws://...``);
this module is only the server side, speaking the same protocol (WebSocket upgrade with
``can.binary+json.v1`` or ``can.json.v1``, a JSON ``bus_request``/``bus_response``, then
one binary WebSocket message per CAN frame: type byte 1, ``>dIBB`` timestamp, ID, DLC,
flags, data; the constants come from :mod:`can_remote.protocol`).

Why not python-can-remote's server (still selectable: ``RemoteBridge(server="can-remote")``):
it runs two threads per client and relays each frame through a ``virtual`` bus, i.e. a
deep copy and a queue hand-off to another thread per recipient, several times the CPU per
frame of this relay (``python scripts/bench_bridge.py`` measures both), which reads every
client from one selector loop and writes each frame straight to the recipients' sockets.

Semantics kept from the virtual bus behind python-can-remote's server:

- a frame goes to every other client, and back to its sender only when that client asked
  for ``receive_own_messages``;
- ``can_filters`` of a client's bus request are applied here (python-can's rule:
  ``(can_id ^ arbitration_id) & can_mask == 0``, ``extended`` checked when given);
- the timestamp is the relay's wall clock when the frame arrived (``time.time()``), as the
  virtual bus stamps it;
- a client that stops reading (SIGSTOP, a hung process) gets a bounded backlog
  (:data:`MAX_BACKLOG_BYTES`); frames beyond it are dropped for that client only and
  counted, like a CAN controller's full receive FIFO. Nobody else waits for it;
- a client that goes away (closed, killed) is forgotten at once.

Periodic send tasks of the protocol (``periodic_start``) are refused with an error event
naming the reason; the project sends its cyclic frames from the daemons' own loops.

Run as ``python -m runtime.relay HOST PORT CHANNEL FIFO_PRIORITY``: prints the port,
serves until its standard input closes (the parent's :class:`runtime.bus.RemoteBridge`
owns it), then prints one summary line to stderr.
"""

from __future__ import annotations

import json
import os
import selectors
import socket
import struct
import sys
import time
from typing import Any

from can_remote.protocol import (
    BINARY_MESSAGE_TYPE,
    BINARY_MSG_STRUCT,
    IS_BRS,
    IS_ERROR_FRAME,
    IS_ESI,
    IS_EXTENDED_ID,
    IS_FD,
    IS_REMOTE_FRAME,
)
from can_remote.websocket import get_accept_key

#: Per-client bytes queued for a client that does not read; beyond this its frames are
#: dropped (about 30 s of the HIL's traffic, ~35 kB/s) (assumed).
MAX_BACKLOG_BYTES = 1 << 20
#: Kernel send buffer per client: small, so a stalled client's frames wait in the counted,
#: bounded backlog above rather than in megabytes of autotuned socket buffer [bytes].
SEND_BUFFER_BYTES = 64 << 10
#: Largest WebSocket message accepted; a CAN FD frame is 79 bytes, a bus request < 1 kB.
MAX_MESSAGE_BYTES = 1 << 16
#: Largest HTTP upgrade request accepted [bytes].
MAX_REQUEST_BYTES = 16 << 10
_PROTOCOLS = ("can.binary+json.v1", "can.json.v1")
_OP_TEXT, _OP_BINARY, _OP_CLOSE, _OP_PING, _OP_PONG = 0x1, 0x2, 0x8, 0x9, 0xA
_JSON_FLAGS = (("is_extended_id", IS_EXTENDED_ID), ("is_remote_frame", IS_REMOTE_FRAME),
               ("is_error_frame", IS_ERROR_FRAME), ("is_fd", IS_FD), ("bitrate_switch", IS_BRS),
               ("error_state_indicator", IS_ESI))


def ws_frame(opcode: int, payload: bytes) -> bytes:
    """One unmasked (server-to-client) WebSocket frame."""
    n = len(payload)
    if n <= 125:
        head = bytes((0x80 | opcode, n))
    elif n <= 0xFFFF:
        head = struct.pack(">BBH", 0x80 | opcode, 126, n)
    else:
        head = struct.pack(">BBQ", 0x80 | opcode, 127, n)
    return head + payload


def unmask(payload: bytes | bytearray, mask: bytes | bytearray) -> bytes:
    """XOR ``payload`` with the repeating 4-byte ``mask`` (client frames are masked)."""
    n = len(payload)
    if n == 0:
        return b""
    key = (bytes(mask) * (n // 4 + 1))[:n]
    return (int.from_bytes(payload, "little") ^ int.from_bytes(key, "little")).to_bytes(n, "little")


def matches(filters: list[dict[str, Any]] | None, arbitration_id: int, is_extended: bool) -> bool:
    """python-can's filter rule (``BusABC._matches_filters``): no filters pass everything."""
    if not filters:
        return True
    for f in filters:
        if "extended" in f and bool(f["extended"]) != is_extended:
            continue
        if (int(f["can_id"]) ^ arbitration_id) & int(f["can_mask"]) == 0:
            return True
    return False


class _Client:
    __slots__ = ("sock", "peer", "rbuf", "wbuf", "upgraded", "binary", "joined", "own", "filters",
                 "dropped", "closing")

    def __init__(self, sock: socket.socket, peer: str) -> None:
        self.sock = sock
        self.peer = peer
        self.rbuf = bytearray()
        self.wbuf = bytearray()
        self.upgraded = False
        self.binary = True
        self.joined = False  # bus_request answered: receives frames from now on
        self.own = False
        self.filters: list[dict[str, Any]] | None = None
        self.dropped = 0
        self.closing = False


class Relay:
    """The selector loop: accept, upgrade, read frames, write them to the others.

    Parameters
    ----------
    host, port : str, int
        Address to listen on (port 0: a free one, see :attr:`port`).
    channel : str
        Name reported in the bus response.
    stop_fd : int, optional
        Serve until this file descriptor reads end-of-file (the parent's pipe).
    """

    def __init__(self, host: str, port: int, channel: str, stop_fd: int | None = None) -> None:
        self.channel = channel
        self.listener = socket.create_server((host, port))
        self.listener.setblocking(False)
        self.port: int = self.listener.getsockname()[1]
        self.sel = selectors.DefaultSelector()
        self.sel.register(self.listener, selectors.EVENT_READ, None)
        self.stop_fd = stop_fd
        if stop_fd is not None:
            self.sel.register(stop_fd, selectors.EVENT_READ, "stop")
        self.clients: list[_Client] = []
        self.frames_in = 0
        self.frames_out = 0
        self.dropped = 0
        self.running = True

    def serve(self) -> None:
        """Run until the stop descriptor closes (or :attr:`running` is cleared)."""
        select = self.sel.select
        while self.running:
            for key, events in select():
                if key.data is None:
                    self._accept()
                elif key.data == "stop":
                    if not os.read(self.stop_fd, 4096):  # type: ignore[arg-type]
                        self.running = False
                else:
                    client: _Client = key.data
                    if events & selectors.EVENT_WRITE:
                        self._flush(client)
                    if events & selectors.EVENT_READ and not client.closing:
                        self._read(client)
        self.close()

    def close(self) -> None:
        """Close every client and the listener."""
        for c in list(self.clients):
            self._drop_client(c)
        self.sel.close()
        self.listener.close()

    # --- connections ----------------------------------------------------------------

    def _accept(self) -> None:
        try:
            sock, addr = self.listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
        client = _Client(sock, f"{addr[0]}:{addr[1]}")
        self.clients.append(client)
        self.sel.register(sock, selectors.EVENT_READ, client)

    def _drop_client(self, c: _Client) -> None:
        if c in self.clients:
            self.clients.remove(c)
            try:
                self.sel.unregister(c.sock)
            except (KeyError, ValueError):
                pass
            c.sock.close()
            if c.dropped:
                print(f"relay: client {c.peer} left with {c.dropped} frames dropped (it stopped reading)",
                      file=sys.stderr, flush=True)

    def _read(self, c: _Client) -> None:
        try:
            data = c.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._drop_client(c)
            return
        c.rbuf += data
        if not c.upgraded:
            self._handshake(c)
        if c.upgraded:
            self._messages(c)

    def _handshake(self, c: _Client) -> None:
        end = c.rbuf.find(b"\r\n\r\n")
        if end < 0:
            if len(c.rbuf) > MAX_REQUEST_BYTES:
                self._http_error(c, "431 Request Header Fields Too Large")
            return
        head = bytes(c.rbuf[:end]).decode("latin-1").split("\r\n")
        del c.rbuf[:end + 4]
        headers = {}
        for line in head[1:]:
            name, _, value = line.partition(":")
            headers[name.strip().lower()] = value.strip()
        key = headers.get("sec-websocket-key")
        if headers.get("upgrade", "").lower() != "websocket" or not key:
            self._http_error(c, "404 Not Found", "this bridge serves CAN over WebSocket only "
                                                 "(python-can: interface remote)")
            return
        offered = [p.strip() for p in headers.get("sec-websocket-protocol", "can.json.v1").split(",")]
        protocol = _PROTOCOLS[0] if _PROTOCOLS[0] in offered else _PROTOCOLS[1]
        c.binary = protocol == _PROTOCOLS[0]
        self._send(c, ("HTTP/1.1 101 Switching Protocols\r\nUpgrade: WebSocket\r\nConnection: Upgrade\r\n"
                       f"Sec-WebSocket-Accept: {get_accept_key(key)}\r\nSec-WebSocket-Protocol: {protocol}\r\n"
                       "\r\n").encode("latin-1"), control=True)
        c.upgraded = True

    def _http_error(self, c: _Client, status: str, text: str = "") -> None:
        body = text.encode()
        self._send(c, f"HTTP/1.1 {status}\r\nContent-Length: {len(body)}\r\nConnection: close\r\n\r\n".encode()
                   + body, control=True)
        self._close_after_flush(c)

    def _close_after_flush(self, c: _Client) -> None:
        c.closing = True
        if not c.wbuf:
            self._drop_client(c)

    # --- WebSocket messages -----------------------------------------------------------

    def _messages(self, c: _Client) -> None:
        buf = c.rbuf
        pos = 0
        while not c.closing:
            avail = len(buf) - pos
            if avail < 2:
                break
            b1, b2 = buf[pos], buf[pos + 1]
            n = b2 & 0x7F
            head = 2
            if n == 126:
                if avail < 4:
                    break
                n = struct.unpack_from(">H", buf, pos + 2)[0]
                head = 4
            elif n == 127:
                if avail < 10:
                    break
                n = struct.unpack_from(">Q", buf, pos + 2)[0]
                head = 10
            if n > MAX_MESSAGE_BYTES or not b1 & 0x80:
                self._close(c, 1009 if n > MAX_MESSAGE_BYTES else 1003, "message too big or fragmented")
                return
            masked = b2 & 0x80
            start = pos + head + (4 if masked else 0)
            if len(buf) < start + n:
                break
            payload = buf[start:start + n]
            if masked:
                payload = unmask(payload, buf[start - 4:start])
            pos = start + n
            self._message(c, b1 & 0x0F, payload)
        if c in self.clients:
            del buf[:pos]

    def _message(self, c: _Client, opcode: int, payload: bytes | bytearray) -> None:
        if opcode == _OP_BINARY:
            if payload and payload[0] == BINARY_MESSAGE_TYPE and len(payload) >= 1 + BINARY_MSG_STRUCT.size:
                _ts, arb_id, dlc, flags = BINARY_MSG_STRUCT.unpack_from(payload, 1)
                self._relay(c, arb_id, dlc, flags, bytes(payload[1 + BINARY_MSG_STRUCT.size:]))
        elif opcode == _OP_TEXT:
            self._event(c, bytes(payload).decode("utf-8", errors="replace"))
        elif opcode == _OP_PING:
            self._send(c, ws_frame(_OP_PONG, bytes(payload)), control=True)
        elif opcode == _OP_CLOSE:
            self._send(c, ws_frame(_OP_CLOSE, bytes(payload[:2])), control=True)
            self._close_after_flush(c)

    def _event(self, c: _Client, text: str) -> None:
        try:
            event = json.loads(text)
            kind, payload = event["type"], event.get("payload")
        except (ValueError, TypeError, KeyError):
            self._error(c, "expected a JSON object with a 'type' key")
            return
        if kind == "bus_request":
            config = payload.get("config", {}) if isinstance(payload, dict) else {}
            c.own = bool(config.get("receive_own_messages", False))
            filters = config.get("can_filters")
            c.filters = list(filters) if filters else None
            self._send(c, self._text({"type": "bus_response",
                                      "payload": {"channel_info": f"sbds relay channel {self.channel}"}}),
                       control=True)
            c.joined = True
        elif kind == "message" and isinstance(payload, dict):
            flags = sum(bit for name, bit in _JSON_FLAGS if payload.get(name))
            data = bytes(payload.get("data", b""))
            self._relay(c, int(payload.get("arbitration_id", 0)), int(payload.get("dlc", len(data))), flags, data)
        elif kind in ("periodic_start", "periodic_stop"):
            self._error(c, f"{kind}: periodic tasks are not run by this bridge; send from the client's loop")
        else:
            self._error(c, f"unknown event type {kind!r}")

    def _text(self, event: dict[str, Any]) -> bytes:
        return ws_frame(_OP_TEXT, json.dumps(event).encode())

    def _error(self, c: _Client, text: str) -> None:
        self._send(c, self._text({"type": "error", "payload": text}), control=True)

    def _close(self, c: _Client, status: int, reason: str) -> None:
        self._send(c, ws_frame(_OP_CLOSE, struct.pack(">H", status) + reason.encode()), control=True)
        self._close_after_flush(c)

    # --- relaying -----------------------------------------------------------------------

    def _relay(self, sender: _Client, arb_id: int, dlc: int, flags: int, data: bytes) -> None:
        self.frames_in += 1
        stamp = time.time()  # the virtual bus's rule: stamped when the bus takes the frame
        extended = bool(flags & IS_EXTENDED_ID)
        binary = json_frame = None
        for c in tuple(self.clients):  # a copy: a send error drops a client from the list
            if not c.joined or c.closing or (c is sender and not c.own):
                continue
            if c.filters is not None and not matches(c.filters, arb_id, extended):
                continue
            if c.binary:
                if binary is None:
                    binary = ws_frame(_OP_BINARY, bytes((BINARY_MESSAGE_TYPE,))
                                      + BINARY_MSG_STRUCT.pack(stamp, arb_id, dlc, flags) + data)
                frame = binary
            else:
                if json_frame is None:
                    json_frame = self._text({"type": "message", "payload": {
                        "timestamp": stamp, "arbitration_id": arb_id, "dlc": dlc, "data": list(data),
                        **{name: bool(flags & bit) for name, bit in _JSON_FLAGS}}})
                frame = json_frame
            self._send(c, frame)

    def _send(self, c: _Client, frame: bytes, *, control: bool = False) -> None:
        """Write now if the socket takes it; else queue (bounded for frames, not for control)."""
        if c.wbuf:
            if not control and len(c.wbuf) + len(frame) > MAX_BACKLOG_BYTES:
                c.dropped += 1
                self.dropped += 1
                return
            c.wbuf += frame
            self.frames_out += not control
            return
        try:
            sent = c.sock.send(frame)
        except (BlockingIOError, InterruptedError):
            sent = 0
        except OSError:
            self._drop_client(c)
            return
        self.frames_out += not control
        if sent < len(frame):
            c.wbuf += frame[sent:]
            self.sel.modify(c.sock, selectors.EVENT_READ | selectors.EVENT_WRITE, c)

    def _flush(self, c: _Client) -> None:
        try:
            sent = c.sock.send(c.wbuf)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop_client(c)
            return
        del c.wbuf[:sent]
        if not c.wbuf:
            if c.closing:
                self._drop_client(c)
            else:
                self.sel.modify(c.sock, selectors.EVENT_READ, c)


def main(argv: list[str] | None = None) -> int:
    """``python -m runtime.relay HOST PORT CHANNEL FIFO_PRIORITY`` (see the module docstring)."""
    host, port, channel, priority = (argv if argv is not None else sys.argv[1:])[:4]
    if int(priority) > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
        except (OSError, AttributeError):
            pass  # soft real time: the bridge runs without it
    relay = Relay(host, int(port), channel, stop_fd=sys.stdin.fileno())
    print(relay.port, flush=True)
    try:
        relay.serve()
    finally:
        print(f"relay: {relay.frames_in} frames in, {relay.frames_out} out, {relay.dropped} dropped",
              file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
