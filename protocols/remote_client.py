"""Cheaper framing for python-can-remote's client WebSocket (same bytes on the wire).

python-can-remote 0.3 reads each frame with three ``recv`` calls (2-byte header, then the
payload) after a ``select``, and masks what it sends byte by byte in Python with four
``random.getrandbits`` calls. At the HIL's 1-2 kHz that framing was the largest single
share of the controller's CPU after the control step (py-spy: ``send_frame`` alone 8 %).
:func:`install` replaces three methods of :class:`can_remote.websocket.WebSocket` with
equivalents that buffer the socket (one ``recv`` serves every frame already there) and
mask with one integer XOR. The protocol, the frames and the library's public API are
unchanged; the tests run every bus test through it, over both bridge servers.
"""

from __future__ import annotations

import random
import select
import struct
from typing import Any

from can_remote import websocket as _ws

from protocols.relay import unmask

_READ_CHUNK = 65536
_installed = False
#: The library's own methods (the tests' oracle).
ORIGINAL = {name: getattr(_ws.WebSocket, name) for name in ("wait", "read_frame", "send_frame")}


def _parse(buf: bytearray) -> tuple[int, bytearray, int] | None:
    """(opcode, unmasked payload, bytes used) of the first whole frame in ``buf``, or None."""
    avail = len(buf)
    if avail < 2:
        return None
    b1, b2 = buf[0], buf[1]
    n = b2 & 0x7F
    head = 2
    if n == 126:
        if avail < 4:
            return None
        n = struct.unpack_from(">H", buf, 2)[0]
        head = 4
    elif n == 127:
        if avail < 10:
            return None
        n = struct.unpack_from(">Q", buf, 2)[0]
        head = 10
    masked = b2 & 0x80
    start = head + (4 if masked else 0)
    if avail < start + n:
        return None
    payload = buf[start:start + n]
    if masked:
        payload = bytearray(unmask(payload, buf[start - 4:start]))
    return b1 & 0x0F, payload, start + n


def _buffer(self: Any) -> bytearray:
    buf = self.__dict__.get("_sbds_rbuf")
    if buf is None:
        buf = self.__dict__["_sbds_rbuf"] = bytearray()
    return buf


def wait(self: Any, timeout: float | None = None) -> bool:
    """Data to read: a whole frame already buffered, or the socket readable."""
    if _parse(_buffer(self)) is not None:
        return True
    return len(select.select([self.socket], [], [], timeout)[0]) > 0


def read_frame(self: Any) -> tuple[int, bytearray]:
    """Next frame as (opcode, payload), reading the socket only when no whole frame is buffered."""
    buf = _buffer(self)
    while True:
        parsed = _parse(buf)
        if parsed is not None:
            opcode, payload, used = parsed
            del buf[:used]
            return opcode, payload
        chunk = self.socket.recv(_READ_CHUNK)
        if not chunk:
            raise _ws.WebsocketClosed(1006, "Socket closed unexpectedly")
        buf += chunk


def send_frame(self: Any, opcode: int, data: bytes | bytearray = b"") -> None:
    """One frame, masked (client) with a random key, written in one ``sendall``."""
    n = len(data)
    if n <= 125:
        head = bytearray((0x80 | opcode, n))
    elif n <= 0xFFFF:
        head = bytearray(struct.pack(">BBH", 0x80 | opcode, 126, n))
    else:
        head = bytearray(struct.pack(">BBQ", 0x80 | opcode, 127, n))
    if self.mask:
        key = random.randbytes(4)  # the library's own masks come from random too
        head[1] |= 0x80
        head += key
        head += unmask(data, key)  # XOR both ways
    else:
        head += data
    with self._send_lock:
        if not self.closed:
            self.socket.sendall(head)


def install() -> None:
    """Put the three methods on python-can-remote's WebSocket (idempotent)."""
    global _installed
    if _installed:
        return
    _ws.WebSocket.wait = wait
    _ws.WebSocket.read_frame = read_frame
    _ws.WebSocket.send_frame = send_frame
    _installed = True
