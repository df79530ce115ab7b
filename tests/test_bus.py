"""Bus factory, precedence, the loopback bridge, and the bus-parametrised exchange."""

from __future__ import annotations

import argparse
import subprocess
import sys

import can
import pytest

from protocols.can_codec import Codec
from protocols.errors import BusUnavailableError, ConfigError
from protocols.value_tables import Mode
from runtime.bus import (
    BRIDGE_SERVERS,
    RemoteBridge,
    add_bus_arguments,
    open_bus,
    resolve_bus_config,
    socketcan_available,
    socketcan_problem,
)
from tests.buses import bus_pair, bus_spec, remote_bridge  # noqa: F401  (fixtures)

ENV_KEYS = ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG")


@pytest.fixture
def clean_env(monkeypatch, tmp_path):
    """No CAN_* variables and an empty home, so only what a test sets counts."""
    for key in ENV_KEYS:
        monkeypatch.delenv(key, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setattr(can, "rc", {})
    return tmp_path


def _parse(argv):
    parser = argparse.ArgumentParser()
    add_bus_arguments(parser)
    return parser.parse_args(argv)


def test_defaults_are_socketcan_vcan0(clean_env):
    config = resolve_bus_config(_parse([]), config_path=clean_env / "none.ini")
    assert (config["interface"], config["channel"]) == ("socketcan", "vcan0")


def test_precedence_flags_over_env_over_file_over_defaults(clean_env, monkeypatch):
    canrc = clean_env / "canrc"
    canrc.write_text("[default]\ninterface = virtual\nchannel = from-file\nbitrate = 250000\n")
    from_file = resolve_bus_config(_parse([]), config_path=canrc)
    assert (from_file["interface"], from_file["channel"], from_file["bitrate"]) == ("virtual", "from-file", 250000)
    monkeypatch.setenv("CAN_CHANNEL", "from-env")
    from_env = resolve_bus_config(_parse([]), config_path=canrc)
    assert (from_env["interface"], from_env["channel"]) == ("virtual", "from-env")
    from_flags = resolve_bus_config(_parse(["-c", "from-flag", "-b", "500000"]), config_path=canrc)
    assert (from_flags["channel"], from_flags["bitrate"]) == ("from-flag", 500000)
    assert resolve_bus_config(None, config_path=canrc, channel="kw")["channel"] == "kw"


def test_home_canrc_is_read(clean_env):
    (clean_env / ".canrc").write_text("[default]\ninterface = virtual\nchannel = home\n")
    config = resolve_bus_config()
    assert (config["interface"], config["channel"]) == ("virtual", "home")


def test_prefixed_arguments_for_a_second_bus(clean_env):
    parser = argparse.ArgumentParser()
    add_bus_arguments(parser, prefix="rig")
    args = parser.parse_args(["--rig-interface", "virtual", "--rig-channel", "x"])
    assert resolve_bus_config(args, prefix="rig", config_path=clean_env / "n")["channel"] == "x"


def test_unknown_interface_from_env_is_one_clear_line(clean_env, monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "sockcan")
    with pytest.raises(BusUnavailableError, match="unknown CAN interface 'sockcan'; allowed: .*socketcan"):
        open_bus(config_path=clean_env / "n")


def test_remote_without_channel_says_what_is_needed(clean_env):
    with pytest.raises(BusUnavailableError, match="remote bus needs a channel; allowed: -c ws://127.0.0.1:PORT/"):
        open_bus(interface="remote", config_path=clean_env / "n")


@pytest.mark.skipif(socketcan_available("vcan0"), reason="vcan0 exists here")
def test_missing_socketcan_is_one_line_with_the_way_out(clean_env):
    with pytest.raises(BusUnavailableError) as info:
        open_bus(config_path=clean_env / "n")
    text = str(info.value)
    assert text.startswith("socketcan vcan0 not available: ") and "\n" not in text
    assert "scripts/setup-vcan.sh" in text and "-i remote -c ws://127.0.0.1:PORT/" in text
    assert socketcan_problem("vcan0")


def test_socketcan_problem_names_a_missing_device():
    problem = socketcan_problem("nosuchcan9")
    assert problem is not None and not socketcan_available("nosuchcan9")


def test_unreachable_remote_is_bus_unavailable(clean_env):
    with RemoteBridge() as bridge:
        url = bridge.url
    with pytest.raises(BusUnavailableError, match=f"remote {url} not available"):
        open_bus(interface="remote", channel=url, config_path=clean_env / "n")


def test_virtual_bus_opens_through_the_factory(clean_env):
    with open_bus(interface="virtual", channel="t-factory", config_path=clean_env / "n") as bus:
        assert isinstance(bus, can.BusABC)


# --- the loopback bridge ----------------------------------------------------------------

def _frame(i: int) -> can.Message:
    return can.Message(arbitration_id=0x200 + i, data=bytes([i] * 4), is_extended_id=False)


@pytest.fixture(scope="module", params=BRIDGE_SERVERS)
def any_bridge(request: pytest.FixtureRequest):
    """A bridge per server (the relay and python-can-remote's own): clients can't tell them apart."""
    with RemoteBridge(server=request.param) as bridge:
        yield bridge


def _until_both_hear(tx: can.BusABC, *rx: can.BusABC) -> None:
    """Send a 0x201 sync frame until every ``rx`` has one, then drain them (bounded).

    python-can-remote's own server may drop the first frames a just-connected client should
    get (4 of 40 fresh trios of clients lost one here);
    the relay lost none of 40, but both servers get the same tests.
    """
    heard = [False] * len(rx)
    for _ in range(50):
        tx.send(_frame(1))
        for i, bus in enumerate(rx):
            while (got := bus.recv(0.1)) is not None:
                heard[i] = True
        if all(heard):
            return
    raise AssertionError("the bridge never relayed the sync frame to every client")


def test_bridge_server_is_checked():
    with pytest.raises(ConfigError, match="bridge server 'nginx'; allowed: relay, can-remote"):
        RemoteBridge(server="nginx")


def test_bridge_binds_localhost_and_stops_without_leaks():
    bridge = RemoteBridge()
    url = bridge.start()
    assert url.startswith("ws://127.0.0.1:") and url.endswith("/")
    assert bridge.start() == url  # idempotent
    bridge.stop()
    bridge.stop()
    with pytest.raises(BusUnavailableError, match="not running"):
        _ = bridge.url


def test_bridge_reports_a_port_in_use():
    with RemoteBridge() as first:
        port = int(first.url.rsplit(":", 1)[1].strip("/"))
        with pytest.raises(BusUnavailableError, match="failed to start: .*(in use|Errno 98)"):
            RemoteBridge(port=port).start()


def test_two_remote_clients_see_each_others_frames_but_not_their_own(any_bridge):
    with any_bridge.open() as a, any_bridge.open() as b:
        _until_both_hear(a, b)
        _until_both_hear(b, a)
        a.send(_frame(1))
        got = b.recv(5.0)
        assert got is not None and got.arbitration_id == 0x201 and bytes(got.data) == bytes([1] * 4)
        b.send(_frame(2))
        assert a.recv(5.0).arbitration_id == 0x202
        # Nothing echoed back: receive_own_messages defaults to False.
        assert a.recv(0.2) is None and b.recv(0.2) is None


@pytest.mark.parametrize("server", BRIDGE_SERVERS)
def test_receive_own_messages_reflects_only_to_the_sender_that_asked(server):
    # A bridge of its own: the session bridge has served many clients by now, and this
    # checks a per-client option from a clean start.
    with RemoteBridge(server=server) as bridge, bridge.open(receive_own_messages=True) as a, bridge.open() as b:
        _until_both_hear(a, a, b)
        a.send(_frame(3))
        own, other = a.recv(5.0), b.recv(5.0)
        assert own.arbitration_id == other.arbitration_id == 0x203
        b.send(_frame(4))
        assert a.recv(5.0).arbitration_id == 0x204 and b.recv(0.2) is None


def test_bridge_serves_a_child_process(any_bridge):
    code = ("import can, sys; b = can.Bus(interface='remote', channel=sys.argv[1]);"
            "b.send(can.Message(arbitration_id=0x321, data=b'\\x01', is_extended_id=False)); b.shutdown()")
    with any_bridge.open() as bus:
        subprocess.run([sys.executable, "-c", code, any_bridge.url], check=True, timeout=60)
        got = bus.recv(10.0)
    assert got is not None and got.arbitration_id == 0x321


def _rss_kib(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))


def test_bridge_filters_per_client_and_passes_error_frames_by_the_same_rule(any_bridge):
    only_201 = [{"can_id": 0x201, "can_mask": 0x7FF, "extended": False}]
    with any_bridge.open() as tx, any_bridge.open(can_filters=only_201) as rx, any_bridge.open() as everything:
        _until_both_hear(tx, rx, everything)
        for i in (0, 1, 2, 1):
            tx.send(_frame(i))
        tx.send(can.Message(arbitration_id=0x201, is_extended_id=True, data=b"\x09"))  # extended: filtered
        got = [rx.recv(5.0) for _ in range(2)]
        assert [m.arbitration_id for m in got] == [0x201, 0x201] and rx.recv(0.3) is None
        assert [everything.recv(5.0).arbitration_id for _ in range(5)] == [0x200, 0x201, 0x202, 0x201, 0x201]


def test_a_client_that_stops_reading_does_not_hold_up_the_others(any_bridge):
    # A frozen node (SIGSTOP, a hung process) must not stall the bus for everybody else.
    code = ("import can, socket, sys; b = can.Bus(interface='remote', channel=sys.argv[1]);"
            "b.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1024);"
            "print('up', flush=True); sys.stdin.read()")
    child = subprocess.Popen([sys.executable, "-c", code, any_bridge.url], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "up"
        with any_bridge.open() as tx, any_bridge.open() as rx:
            n = 20_000  # ~600 kB: far beyond the stalled client's socket buffers
            got = 0
            for i in range(n):
                tx.send(_frame(i % 256))
                while rx.recv(0.0) is not None:
                    got += 1
            while got < n and rx.recv(10.0) is not None:
                got += 1
            assert got == n
    finally:
        child.kill()
        child.wait(30)
        for pipe in (child.stdin, child.stdout):
            if pipe is not None:
                pipe.close()


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/PID/status")
@pytest.mark.parametrize("server", BRIDGE_SERVERS)
def test_bridge_forgets_a_client_killed_mid_stream(server):
    # python-can-remote alone keeps the queue of a client killed while frames flow to it:
    # every later frame then piles up there for nobody (bridge memory and lag grow).
    frames, clients = 30_000, 4
    # Each child connects, shrinks its receive buffer and never reads the bus (it blocks on
    # its stdin until killed): the bridge's relay thread for it soon blocks in a send, and
    # is there when the child is killed.
    code = ("import can, socket, sys; b = can.Bus(interface='remote', channel=sys.argv[1]);"
            "b.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1024);"
            "print('up', flush=True); sys.stdin.read()")
    with RemoteBridge(server=server) as bridge, bridge.open() as tx, bridge.open() as rx:
        children = [subprocess.Popen([sys.executable, "-c", code, bridge.url], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True) for _ in range(clients)]
        try:
            for child in children:
                assert child.stdout is not None and child.stdout.readline().strip() == "up"
            # Killed while frames stream to them: their relay threads meet the closed
            # sockets mid-send (the case upstream does not clean up).
            for i in range(5_000):
                tx.send(_frame(i % 256))
            for child in children:
                child.kill()
            for i in range(1_000):
                tx.send(_frame(i % 256))
        finally:
            for child in children:
                child.kill()
                child.wait(30)
                for pipe in (child.stdin, child.stdout):
                    if pipe is not None:
                        pipe.close()

        def relay(n: int) -> None:
            # n frames, then a marker; returns once rx has read everything up to the marker
            # (so no queue holds frames in flight when the memory is read).
            for i in range(n):
                tx.send(_frame(i % 256))
            tx.send(can.Message(arbitration_id=0x7FF, data=b"\x00", is_extended_id=False))
            while (got := rx.recv(30.0)) is not None and got.arbitration_id != 0x7FF:
                pass
            assert got is not None, "marker not relayed"

        relay(2_000)  # settle: every dead client's relay has met its closed socket
        before = _rss_kib(bridge.pid)
        relay(frames)
        growth = _rss_kib(bridge.pid) - before
    # A leaked queue holds every frame (~300 B each: ~9 MB per dead client here); without one the bridge
    # stays flat within allocator noise (3.1 MiB once, on a loaded machine: the bound is below one
    # leaked client's queue, not at the noise).
    assert growth < 6 * 1024, f"bridge grew {growth} KiB over {frames} frames after a client was killed"


# --- the same exchange over every bus kind ----------------------------------------------

def test_bus_pair_exchanges_frames_in_order(bus_pair):
    a, b = bus_pair
    for i in range(50):
        a.send(_frame(i))
    got = [b.recv(5.0) for _ in range(50)]
    assert [m.arbitration_id for m in got] == [0x200 + i for i in range(50)]


def test_bus_pair_codec_round_trip_and_error_frame(bus_pair):
    a, b = bus_pair
    tx, rx = Codec(), Codec(receives=["ControllerCommand"])
    for step in range(10):
        a.send(tx.encode("ControllerCommand", {"RequestedMode": Mode.ENERGY, "ControllerFault": 0,
                                               "Duty": 0.1 * step, "TargetDamping": 100 * step,
                                               "PlantStep": step}))
    verdicts = [rx.decode(b.recv(5.0)) for _ in range(10)]
    assert [v.signals["PlantStep"] for v in verdicts] == list(range(10))
    assert verdicts[-1].usable
    # Error frames reach every receiver (vcan carries a sent one, like a controller's report).
    a.send(can.Message(is_error_frame=True, arbitration_id=0x4, is_extended_id=False, data=bytes(8)))
    error = b.recv(5.0)
    assert error.is_error_frame and rx.decode(error) is None and rx.counters["error_frame"] == 1
