"""The live monitor without a browser: the feed's decoding, pairing and events, its ring
tables, the page's peak detect, the server, the listen-only bus and the command line."""

from __future__ import annotations

import dataclasses
import http.client
import math
import os
import re
import socket
import subprocess
import sys
import threading
from pathlib import Path

import can
import numpy as np
import pytest
from bokeh.document import Document

from bench.monitor.cli import URL_LINE_PREFIX
from bench.monitor.feed import (
    MIN_DAMPING_SPEED_RAD_S,
    BusFeed,
    Event,
    Severity,
    Table,
    delivered_damping,
    harvested_power,
)
from bench.monitor.page import MonitorSession, add_events, events_html, peak_decimate
from bench.monitor.server import MonitorServer, MonitorServerError
from controller.damping import load_actuator_model
from protocols.can_codec import Codec
from protocols.e2e import E2EState
from protocols.errors import BusUnavailableError
from protocols.value_tables import ActuatorFaultBits, Mode
from runtime.bus import ListenOnlyBus, RemoteBridge

ROOT = Path(__file__).resolve().parents[1]
T0 = 1.7e9  # a bus stamp (Unix seconds), as the bridge and the kernel give them


class Sender:
    """Frames of every stream, as the daemons would send them, with bus stamps."""

    def __init__(self) -> None:
        self.codec = Codec()

    def frame(self, name: str, t_s: float, **signals: object) -> can.Message:
        values = {s: 0 for s in self.codec.signal_names(name)}
        values.update(signals)
        msg = self.codec.encode(name, values)
        msg.timestamp = t_s
        return msg


@pytest.fixture
def feed():
    bus = ListenOnlyBus(can.Bus(interface="virtual", channel="test-monitor-feed"))
    wall = [T0]
    f = BusFeed(bus, wall_clock=lambda: wall[0])
    f.wall = wall  # the test moves the wall clock by hand
    yield f
    bus.shutdown()


def test_commands_are_paired_with_the_sensor_frame_they_answer_once(feed):
    tx = Sender()
    feed.handle(tx.frame("SensorFrame", T0, PlantStep=7))
    feed.handle(tx.frame("SensorFrame", T0 + 1e-3, PlantStep=8))
    feed.handle(tx.frame("ControllerCommand", T0 + 1.4e-3, PlantStep=8))
    feed.handle(tx.frame("ControllerCommand", T0 + 2.9e-3, PlantStep=8))  # repeats the answer: not a latency
    feed.handle(tx.frame("ControllerCommand", T0 + 3.0e-3, PlantStep=99))  # a sample the monitor never saw
    t, cols = feed.since("Latency", -math.inf)
    assert t.tolist() == [T0 + 1.4e-3]
    np.testing.assert_allclose(cols["LatencyUs"], [400.0], atol=0.5)  # float64 stamps near 1.7e9 s: 0.2 us


def test_delivered_damping_in_passive_equals_the_models_passive_damping():
    # Oracle: in PASSIVE the DC current is ke w / (Rm + Rb), so what the monitor works out
    # from current and speed must be the model's own PASSIVE damping (eqs. 30-31), within
    # what MotorCurrent's 0.5 A step allows.
    model = load_actuator_model()
    speed = 40.0
    current = model.ke * speed / (model.Rm + model.Rb)
    step_a = Codec().message("ActuatorStatus").get_signal_by_name("MotorCurrent").scale
    quantised = round(current / step_a) * step_a
    ratio = model.i_g * model.k_theta
    tolerance = ratio ** 2 * model.kt * (step_a / 2) / speed
    expected = float(model.damping_n_s_per_m(0.0, Mode.PASSIVE))
    assert delivered_damping(model, quantised, -speed) == pytest.approx(expected, abs=tolerance)
    assert math.isnan(delivered_damping(model, quantised, MIN_DAMPING_SPEED_RAD_S / 2))


def test_harvested_power_counts_only_in_regen():
    assert harvested_power(Mode.REGEN, 48.0, 2.5) == pytest.approx(120.0)
    for mode in (Mode.PASSIVE, Mode.ENERGY, Mode.OPEN):
        assert harvested_power(mode, 48.0, 2.5) == 0.0


def test_status_frames_become_rows_with_the_derived_columns(feed):
    tx = Sender()
    feed.handle(tx.frame("ActuatorStatus", T0, Mode=Mode.REGEN, DcVoltage=40, MotorCurrent=3.0, MotorSpeed=50.0,
                         StorageSoc=0.5))
    _, cols = feed.since("ActuatorStatus", -math.inf)
    assert cols["HarvestedPower"].tolist() == [120.0]
    assert cols["DeliveredDamping"][0] == pytest.approx(delivered_damping(feed.model, 3.0, 50.0))
    assert feed.status().mode is Mode.REGEN


def test_mode_changes_and_fault_bits_are_logged_as_they_happen(feed):
    tx = Sender()
    feed.handle(tx.frame("ActuatorStatus", T0, Mode=Mode.ENERGY))
    feed.handle(tx.frame("ActuatorStatus", T0 + 0.01, Mode=Mode.PASSIVE,
                         FaultBits=int(ActuatorFaultBits.COMMAND_TIMEOUT_LATCHED)))
    feed.handle(tx.frame("ActuatorStatus", T0 + 0.02, Mode=Mode.PASSIVE))
    events, total = feed.events_since(0)
    texts = [(e.text, e.severity) for e in events if e.source == "ActuatorStatus"]
    assert ("mode ENERGY -> PASSIVE", Severity.WARNING) in texts
    assert ("fault COMMAND_TIMEOUT_LATCHED set", Severity.FAULT) in texts
    assert ("fault COMMAND_TIMEOUT_LATCHED cleared", Severity.INFO) in texts
    assert feed.events_since(total) == ([], total)


def test_a_silent_stream_turns_invalid_on_the_bus_clock_and_is_logged(feed):
    tx = Sender()
    for k in range(5):
        feed.handle(tx.frame("ControllerCommand", T0 + k * 2e-3, PlantStep=k))
    assert feed.status().e2e["ControllerCommand"] is E2EState.VALID
    # Frames still waiting in the queue are not silence: polling on the newest stamp
    # (not drained) changes nothing, however late the wall clock is.
    feed.wall[0] = T0 + 5.0
    for _ in range(20):
        feed.poll(drained=False)
    assert feed.status().e2e["ControllerCommand"] is E2EState.VALID
    for _ in range(20):
        feed.poll(drained=True)
    assert feed.status().e2e["ControllerCommand"] is E2EState.INVALID
    events, _ = feed.events_since(0)
    assert any(e.source == "ControllerCommand" and e.text == "E2E VALID -> INVALID" and e.severity is Severity.FAULT
               for e in events)


def test_bad_frames_are_counted_never_raised(feed):
    tx = Sender()
    good = tx.frame("SensorFrame", T0, PlantStep=1)
    corrupt = can.Message(arbitration_id=good.arbitration_id, data=bytes([good.data[0] ^ 0xFF, *good.data[1:]]),
                          is_extended_id=False, timestamp=T0)
    for msg in (corrupt, can.Message(arbitration_id=0x7FF, data=b"\0" * 8, is_extended_id=False),
                can.Message(is_error_frame=True, timestamp=T0)):
        feed.handle(msg)
    status = feed.status()
    assert status.frames["dropped"] == 2
    assert status.e2e_errors["SensorFrame"] == {"wrong_crc": 1}
    assert status.e2e_errors["dropped"] == {"error_frame": 1, "unknown_id": 1}
    assert feed.since("SensorFrame", -math.inf)[0].size == 0


def test_the_ring_table_returns_the_newest_rows_in_order_across_its_wrap():
    table = Table(("v",), capacity=5)
    for k in range(12):
        table.append(float(k), (10.0 * k,))
    t, cols = table.since(8.5)
    assert t.tolist() == [9.0, 10.0, 11.0]
    assert cols["v"].tolist() == [90.0, 100.0, 110.0]
    assert table.since(-1.0)[0].tolist() == [7.0, 8.0, 9.0, 10.0, 11.0]
    assert table.last() == {"t": 11.0, "v": 110.0}


def test_peak_detect_keeps_a_one_sample_spike_and_each_bins_range():
    t = np.arange(1000) * 1e-3
    y = np.sin(2 * np.pi * t)
    y[437] = 50.0
    t_out, cols = peak_decimate(t, {"y": y}, 0.01)
    assert t_out.size == 200
    assert cols["y"].max() == 50.0
    assert cols["y"].min() == pytest.approx(y.min())
    with pytest.raises(ValueError):
        peak_decimate(t, {"y": y}, 0.0)


def test_a_session_streams_what_the_feed_received(feed):
    tx = Sender()
    for k in range(50):
        feed.handle(tx.frame("SensorFrame", T0 + k * 1e-3, PlantStep=k, SprungAcc=0.1 * k))
        feed.handle(tx.frame("ActuatorStatus", T0 + k * 1e-3, Mode=Mode.ENERGY))
    doc = Document()
    session = MonitorSession(doc, feed, bus_label="virtual")
    data = session.sources["SensorFrame"].data
    assert max(data["SprungAcc"]) == pytest.approx(4.9)
    assert 'id="actuator-mode"' in session.live.header and ">ENERGY<" in session.live.header
    first = session.header.text
    assert first == session.live.header  # the page loads with the first one
    session.set_paused(True)
    feed.handle(tx.frame("SensorFrame", T0 + 0.06, PlantStep=60, SprungAcc=9.0))
    session.update()
    # later ones go by LiveHtml: a Div's new text would lay the whole page out again
    assert session.header.text == first and "PAUSED" in session.live.header
    assert max(session.sources["SensorFrame"].data["SprungAcc"]) == pytest.approx(4.9)
    session.set_paused(False)
    assert max(session.sources["SensorFrame"].data["SprungAcc"]) == pytest.approx(9.0)


def test_a_mode_flipping_every_few_periods_is_one_row_and_a_fault_stays_in_view():
    def flips(t0: float, n: int) -> list[Event]:
        out = []
        for k in range(n):
            a, b = ("ENERGY", "REGEN") if k % 2 == 0 else ("REGEN", "ENERGY")
            out.append(Event(t0 + k * 0.004, "ControllerCommand", f"requested mode {a} -> {b}", Severity.INFO))
            out.append(Event(t0 + k * 0.004 + 0.001, "ActuatorStatus", f"mode {a} -> {b}", Severity.INFO))
        return out

    rows = add_events([], flips(T0, 300), keep=20)
    assert [(r.event.source, r.count) for r in rows] == [("ActuatorStatus", 300), ("ControllerCommand", 300)]
    # named as the first change named them (a steady text), with where it is now
    assert rows[1].text.startswith("requested mode ENERGY <-> REGEN: 300 changes since ")
    assert rows[1].text.endswith(", now ENERGY") and "300 changes" in events_html(rows)
    copies = [dataclasses.replace(r) for r in rows]  # add_events changes the rows in place
    assert add_events(copies, flips(T0 + 1.2, 1), keep=20)[1].text.endswith(", now REGEN")
    fault = Event(T0 + 2.0, "ControllerHeartbeat", "fault OVERRUNS set", Severity.FAULT)
    rows = add_events(rows, [fault, *flips(T0 + 2.1, 500)], keep=20)
    assert [r.count for r in rows] == [500, 500, 1, 300, 300]  # the flips after the fault: rows of their own
    assert rows[2].event is fault
    other = Event(T0 + 5.0, "ActuatorStatus", "mode ENERGY -> PASSIVE", Severity.INFO)
    rows = add_events(rows, [other, *flips(T0 + 6.0, 3)], keep=20)
    # the actuator's flips after its other change: a new row; the controller's go on in theirs
    assert [(r.event.source[0], r.count) for r in rows] == [("A", 3), ("C", 503), ("A", 1), ("A", 500), ("C", 1),
                                                            ("A", 300), ("C", 300)]
    assert rows[2].event is other
    assert len(add_events(rows, [fault] * 30, keep=20)) == 20
    to_passive = [Event(T0 + 7.0 + k, "ControllerCommand", f"requested mode {a} -> {b}", Severity.INFO)
                  for k, (a, b) in enumerate((("ENERGY", "PASSIVE"), ("PASSIVE", "ENERGY")) * 2)]
    assert [r.count for r in add_events([], to_passive)] == [1, 1, 1, 1]  # the fail-safe's: a row each


def test_a_browser_that_does_not_keep_up_gets_fewer_updates_and_loses_nothing(feed):
    tx = Sender()
    session = MonitorSession(Document(), feed, bus_label="virtual")
    session.update()  # sent; the browser has not shown it yet
    feed.handle(tx.frame("SensorFrame", T0, PlantStep=1, SprungAcc=1.5))
    feed.handle(tx.frame("ActuatorStatus", T0, Mode=Mode.ENERGY))
    session.update()
    assert session.skipped == 1 and not session.sources["SensorFrame"].data["SprungAcc"]
    # events are taken from the feed (which keeps only so many) even on a skipped tick
    assert session.events and session.events[0].event.source == "ActuatorStatus"
    stamp = re.search(r'data-rendered="([0-9.]+)"', session.live.header).group(1)
    session.live.acked = float(stamp)  # as the browser's PAGE_LAG_JS sets it
    feed.handle(tx.frame("SensorFrame", T0 + 1e-3, PlantStep=2, SprungAcc=2.5))
    session.update()
    assert session.skipped == 1 and list(session.sources["SensorFrame"].data["SprungAcc"]) == [1.5, 2.5]


def test_the_server_serves_the_page_on_a_free_loopback_port(feed):
    with MonitorServer(feed, port=0, bus_label="virtual") as server:
        assert server.url.startswith("http://127.0.0.1:") and server.port > 0
        conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=30)
        conn.request("GET", "/")
        response = conn.getresponse()
        body = response.read().decode()
        conn.close()
    assert response.status == 200
    assert "SBDS live monitor" in body and "bokeh" in body


def test_a_busy_port_is_one_clear_error(feed):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(MonitorServerError, match=f"port {port} on 127.0.0.1 is in use"):
            MonitorServer(feed, port=port).start()


def test_the_listen_only_bus_cannot_send():
    with ListenOnlyBus(can.Bus(interface="virtual", channel="test-listen-only")) as bus:
        with pytest.raises(BusUnavailableError, match="listen-only"):
            bus.send(can.Message(arbitration_id=0x100, data=b"\0" * 8, is_extended_id=False))


def _monitor(args: list[str], **env_vars: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT), **env_vars}
    return subprocess.run([sys.executable, "-m", "bench.monitor", *args], capture_output=True, text=True,
                          timeout=120, env=env, cwd=ROOT)


def test_bad_input_is_one_line_and_exit_code_2():
    flag = _monitor(["-i", "nosuchbus", "-c", "x", "--port", "0"])  # python-can's flag group checks it
    assert flag.returncode == 2
    assert flag.stderr.strip().count("\n") == 0
    assert "invalid choice: 'nosuchbus' (choose from " in flag.stderr and "'socketcan'" in flag.stderr
    env = _monitor(["--port", "0"], CAN_INTERFACE="nosuchbus", CAN_CHANNEL="x")
    assert env.returncode == 2
    assert env.stderr.strip().count("\n") == 0
    assert env.stderr.startswith("sbds-monitor: unknown CAN interface 'nosuchbus'; allowed: ")
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        taken = _monitor(["-i", "virtual", "-c", "x", "--port", str(port)])
    assert taken.returncode == 2
    assert taken.stderr.strip().splitlines()[-1] == (f"sbds-monitor: port {port} on 127.0.0.1 is in use; allowed: "
                                                     f"a free port, or --port 0 for any free one")
    assert "Traceback" not in taken.stderr


@pytest.mark.parametrize("how", ["parent_gone", "sigterm"])
def test_the_monitor_stops_cleanly_with_a_parent_watch(tmp_path, how):
    """--exit-with-parent: the launcher's pipe on stdin closes, or SIGTERM comes while it is
    open; either way exit code 0 (a daemon thread blocked in a buffered read of stdin used to
    abort the interpreter at exit: -6)."""
    log = tmp_path / "monitor.log"
    with log.open("w") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "bench.monitor", "-i", "virtual", "-c", "x", "--port", "0",
                                 "--exit-with-parent"], stdin=subprocess.PIPE, stdout=fh, stderr=subprocess.STDOUT,
                                cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
        try:
            for _ in range(1200):  # bounded: it prints its URL once serving
                if URL_LINE_PREFIX in log.read_text() or proc.poll() is not None:
                    break
                threading.Event().wait(0.05)
            assert proc.poll() is None, log.read_text()
            if how == "parent_gone":
                proc.stdin.close()
            else:
                proc.terminate()
            assert proc.wait(60) == 0, log.read_text()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            if proc.stdin and not proc.stdin.closed:
                proc.stdin.close()


@pytest.mark.slow
def test_the_monitor_never_puts_a_frame_on_the_bus(tmp_path):
    """sbds-monitor listens to every stream (and to bad frames); an observer on the same
    bridge, which sees every other client's frames, gets exactly what the sender sent."""
    tx = Sender()
    with RemoteBridge() as bridge:
        log = (tmp_path / "monitor.log").open("w")
        proc = subprocess.Popen([sys.executable, "-m", "bench.monitor", *bridge.cli_args(), "--port", "0"],
                                stdout=log, stderr=subprocess.STDOUT, cwd=ROOT,
                                env={**os.environ, "PYTHONPATH": str(ROOT)})
        try:
            with bridge.open() as sender, bridge.open() as observer:
                for _ in range(600):  # bounded: the monitor prints its URL once its bus is open
                    if URL_LINE_PREFIX in (tmp_path / "monitor.log").read_text() or proc.poll() is not None:
                        break
                    observer.recv(timeout=0.1)
                assert proc.poll() is None, (tmp_path / "monitor.log").read_text()
                sent = []
                for k in range(200):
                    for name in ("AbsorberFrame", "SensorFrame", "ControllerCommand", "ActuatorStatus",
                                 "ControllerHeartbeat"):
                        sent.append(tx.frame(name, 0.0, **({"PlantStep": k} if name in (
                            "AbsorberFrame", "SensorFrame", "ControllerCommand") else {})))
                sent.append(can.Message(arbitration_id=0x120, data=b"\xff" * 8, is_extended_id=False))  # bad CRC
                marker = can.Message(arbitration_id=0x7AB, data=b"end", is_extended_id=False)
                for msg in [*sent, marker]:
                    sender.send(msg)
                seen = []
                while True:
                    msg = observer.recv(timeout=30)
                    assert msg is not None, "the marker never came"
                    seen.append(msg)
                    if msg.arbitration_id == marker.arbitration_id:
                        break
                # Give the monitor the time it needs to decode all that, watching the bus.
                while (msg := observer.recv(timeout=2.0)) is not None:
                    seen.append(msg)
            assert [(m.arbitration_id, bytes(m.data)) for m in seen] == \
                [(m.arbitration_id, bytes(m.data)) for m in [*sent, marker]]
        finally:
            proc.terminate()
            proc.wait(30)
            log.close()
    assert proc.returncode == 0, (tmp_path / "monitor.log").read_text()


def test_real_time_setup_goes_to_the_daemons_not_to_the_live_monitor(tmp_path, monkeypatch):
    # bench_loop.py --live-monitor runs the HIL with real-time set-up: the monitor takes no
    # --realtime-setup (it exited with 2 on it) and must not compete with the loop anyway.
    import bench.launch as launch

    argvs: dict[str, list[str]] = {}

    class FakeProc:
        returncode = None

        def __init__(self, argv, stdout, **kwargs):
            argvs[argv[2]] = argv
            if argv[2] == "bench.monitor":
                stdout.write(f"{URL_LINE_PREFIX} http://127.0.0.1:1/\n".encode())
                stdout.flush()

        def poll(self):
            return None

    monkeypatch.setattr(launch.subprocess, "Popen", FakeProc)
    hil = launch.Hil(tmp_path, bus=launch.BusChoice("virtual", "x"), realtime_setup=True)
    hil._spawn("firmware", "firmware_sim.process", ["--clock", "realtime"])
    assert hil.start_live_monitor() == "http://127.0.0.1:1/"
    assert "--realtime-setup" in argvs["firmware_sim.process"]
    assert "--realtime-setup" not in argvs["bench.monitor"]
