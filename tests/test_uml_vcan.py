"""The SocketCAN tier: real kernel vcan0 (inside scripts/uml-vcan.sh, or after setup-vcan.sh).

Run it with ``scripts/uml-vcan.sh python -m pytest tests/test_uml_vcan.py -q -m socketcan -s``
(``-s`` shows the measured round trip). Where vcan0 does not exist the ``socketcan`` tests
skip; the wrapper tests at the end run on the host instead (they boot UML themselves).
"""

from __future__ import annotations

import os
import shutil
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from protocols.can_codec import HEADER_SIGNALS, Codec, load_database
from protocols.e2e import Status, crc_ok
from protocols.value_tables import ENUM_SIGNALS
from runtime.bus import DEFAULT_CHANNEL, open_bus, socketcan_problem

_PROBLEM = socketcan_problem(DEFAULT_CHANNEL)
needs_vcan = pytest.mark.skipif(
    _PROBLEM is not None, reason=f"needs SocketCAN {DEFAULT_CHANNEL} ({_PROBLEM}); "
                                 f"run: scripts/uml-vcan.sh python -m pytest tests/test_uml_vcan.py -m socketcan")


def socketcan_tier(test):
    """Marker ``socketcan`` plus a skip with the reason where vcan0 is missing."""
    return pytest.mark.socketcan(needs_vcan(test))


DB = load_database()
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)


def _vcan(**kwargs) -> can.BusABC:
    return open_bus(interface="socketcan", channel=DEFAULT_CHANNEL, **kwargs)


def _drain(bus: can.BusABC, idle_s: float = 0.5) -> list[can.Message]:
    out = []
    while (msg := bus.recv(idle_s)) is not None:
        out.append(msg)
    return out


@socketcan_tier
def test_two_socketcan_buses_exchange_frames():
    with _vcan() as a, _vcan() as b, _vcan(receive_own_messages=True) as c:
        a.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
        got_b, got_c = b.recv(5.0), c.recv(5.0)
        assert got_b.arbitration_id == got_c.arbitration_id == 0x123 and bytes(got_b.data) == b"\x01\x02"
        assert a.recv(0.2) is None  # no echo of its own frame by default
        c.send(can.Message(arbitration_id=0x124, data=b"", is_extended_id=False))
        assert c.recv(5.0).arbitration_id == 0x124  # receive_own_messages=True echoes
        assert a.recv(5.0).arbitration_id == 0x124 and b.recv(5.0).arbitration_id == 0x124


def _midpoints(name: str) -> dict:
    out = {}
    for sig in DB.get_message_by_name(name).signals:
        if sig.name in HEADER_SIGNALS:
            continue
        if sig.name in ENUM_SIGNALS:
            out[sig.name] = max(ENUM_SIGNALS[sig.name])
        else:
            value = (sig.minimum + sig.maximum) / 2
            out[sig.name] = round(value) if sig.scale == 1 else value
    return out


@socketcan_tier
def test_codec_round_trips_every_dbc_message_over_vcan0():
    tx, rx = Codec(), Codec()
    with _vcan() as a, _vcan() as b:
        for name in tx.names:
            for _ in range(5):
                a.send(tx.encode(name, _midpoints(name)))
        verdicts = [rx.decode(b.recv(5.0)) for _ in range(5 * len(tx.names))]
    assert {v.name for v in verdicts} == set(tx.names)
    assert all(v.status is Status.OK for v in verdicts)
    for v in verdicts:
        sent = _midpoints(v.name)
        for sig, value in v.signals.items():
            step = DB.get_message_by_name(v.name).get_signal_by_name(sig).scale
            assert abs(value - sent[sig]) <= step / 2 + 1e-12
    assert all(rx.state(name).value == "valid" for name in tx.names)


@socketcan_tier
@pytest.mark.skipif(shutil.which("cangen") is None, reason="cangen (can-utils) not installed")
def test_cangen_flood_raises_nothing_and_applies_nothing_unchecked():
    codec = Codec()
    floods = [["-n", "20000"], ["-m", "-n", "5000"]]
    floods += [["-I", f"{m.frame_id:X}", "-L", "8", "-n", "3000"] for m in DB.messages]
    received = 0
    usable = 0

    def consume(msg: can.Message) -> None:
        nonlocal received, usable
        received += 1
        verdict = codec.decode(msg)
        if verdict is not None and verdict.usable:
            usable += 1
            assert crc_ok(msg.data, codec.data_id(verdict.name))

    with _vcan(fd=True) as bus:
        # Room for a whole flood in the socket queue: the generator outruns a Python reader.
        bus.socket.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, 64 << 20)
        for args in floods:
            with subprocess.Popen(["cangen", DEFAULT_CHANNEL, "-g", "0", "-p", "100", *args]) as gen:
                while gen.poll() is None:
                    if (msg := bus.recv(0.05)) is not None:
                        consume(msg)
                assert gen.returncode == 0
            for msg in _drain(bus, 0.3):
                consume(msg)
    counted = sum(codec.counters.values())
    print(f"\ncangen flood: received {received} frames, usable {usable}, counters {dict(codec.counters)}")
    assert received >= 0.9 * (20_000 + 5_000 + 3_000 * len(DB.messages))
    assert counted == received
    assert codec.counters["unknown_id"] > 0 and codec.counters["wrong_crc"] > 0


_ECHO = """
import can, sys
bus = can.Bus(interface="socketcan", channel=sys.argv[1])
print("ready", flush=True)
while True:
    msg = bus.recv(10.0)
    if msg is None or msg.arbitration_id == 0x7FF:
        break
    bus.send(can.Message(arbitration_id=msg.arbitration_id + 1, data=msg.data, is_extended_id=False))
bus.shutdown()
"""


@socketcan_tier
def test_round_trip_between_two_processes_is_measured():
    pings = 2000
    with subprocess.Popen([sys.executable, "-c", _ECHO, DEFAULT_CHANNEL], stdout=subprocess.PIPE,
                          text=True) as echo:
        try:
            assert echo.stdout.readline().strip() == "ready"
            round_trips = []
            with _vcan() as bus:
                for i in range(pings):
                    t0 = time.perf_counter()
                    bus.send(can.Message(arbitration_id=0x100, data=i.to_bytes(4, "little"), is_extended_id=False))
                    reply = bus.recv(5.0)
                    round_trips.append(time.perf_counter() - t0)
                    assert reply is not None and reply.arbitration_id == 0x101
                    assert int.from_bytes(reply.data, "little") == i
                bus.send(can.Message(arbitration_id=0x7FF, is_extended_id=False))
            assert echo.wait(30) == 0
        finally:
            if echo.poll() is None:
                echo.kill()
                echo.wait()
    us = sorted(1e6 * t for t in round_trips)
    print(f"\nsocketcan {DEFAULT_CHANNEL} round trip over 2 processes, {pings} pings: median "
          f"{statistics.median(us):.0f} us, p99 {us[int(0.99 * len(us))]:.0f} us, max {us[-1]:.0f} us")


# --- the wrapper itself, from the host ----------------------------------------------------

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "uml-vcan.sh"
needs_uml = pytest.mark.skipif(shutil.which("linux.uml") is None or _PROBLEM is None,
                               reason="needs user-mode-linux on a host without vcan0 "
                                      "(apt-get install -y user-mode-linux kmod can-utils)")


@needs_uml
def test_wrapper_runs_cmd_with_vcan0_env_cwd_and_exit_code(tmp_path):
    probe = "ip -details link show vcan0 | grep -qw vcan && pwd && echo \"$SBDS_PROBE\" && echo oops >&2; exit 7"
    done = subprocess.run([str(SCRIPT), "bash", "-c", probe], cwd=tmp_path, capture_output=True, text=True,
                          env={**os.environ, "SBDS_PROBE": "it's here"}, timeout=300)
    assert done.returncode == 7, done.stderr
    assert done.stdout.splitlines() == [str(tmp_path), "it's here"]
    assert "oops" in done.stderr


@needs_uml
def test_wrapper_times_out_with_124():
    done = subprocess.run([str(SCRIPT), "sleep", "60"], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "UML_VCAN_TIMEOUT_S": "1"})
    assert done.returncode == 124 and "timed out after 1 s" in done.stderr
