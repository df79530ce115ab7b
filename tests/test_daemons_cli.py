"""sbds-controller and sbds-firmware: bad input ends in one line and exit code 2."""

from __future__ import annotations

import gc

import pytest

from controller.daemon import main as controller_main
from controller.daemon import parse_set_flags
from firmware_sim.process import main as firmware_main
from protocols.errors import ConfigError
from runtime.bus import socketcan_problem
from tests.clocks import FakeClock


def run(main, argv, capsys):
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse usage errors
        code = exc.code
    err = capsys.readouterr().err.strip()
    return code, err


CONTROLLER_BAD = [
    ["--law", "pid"],
    ["--rate-hz", "5"],
    ["--rate-hz", "fast"],
    ["--clock", "sundial"],
    ["--config", "/nonexistent/controller.toml"],
    ["--set", "no_such_key=1"],
    ["--set", "rate_hz"],
    ["--set", "laws.skyhook.c_sky=-5"],
    ["--lockstep-grace-s", "0"],
    ["-i", "remote"],
]


@pytest.mark.parametrize("argv", CONTROLLER_BAD, ids=" ".join)
def test_controller_bad_input(argv, capsys):
    code, err = run(controller_main, argv, capsys)
    assert code == 2 and err and len(err.splitlines()) == 1, err


FIRMWARE_BAD = [
    ["--road", "Z"],
    ["--speed-kmh", "-40"],
    ["--rate-hz", "10"],
    ["--soc", "1.5"],
    ["--road-file", "/nonexistent/road.csv"],
    ["--params", "/nonexistent/params.toml"],
    ["--command-timeout-ms", "0"],
    ["--suspension", "hydraulic"],
    ["-i", "remote"],
]


@pytest.mark.parametrize("argv", FIRMWARE_BAD, ids=" ".join)
def test_firmware_bad_input(argv, capsys):
    code, err = run(firmware_main, argv, capsys)
    assert code == 2 and err and len(err.splitlines()) == 1, err


@pytest.mark.skipif(socketcan_problem("vcan0") is None, reason="vcan0 exists here: the bus is available")
@pytest.mark.parametrize("main", [controller_main, firmware_main])
def test_missing_socketcan_bus_is_one_line(main, capsys):
    code, err = run(main, ["-i", "socketcan", "-c", "vcan0"], capsys)
    assert code == 2 and "vcan0" in err and "setup-vcan" in err and len(err.splitlines()) == 1


def test_bad_config_file_names_file_and_key(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text('rate_hz = 500.0\nlaw = "skyhook"\n\n[laws.skyhook]\nc_sky = "soft"\n')
    code, err = run(controller_main, ["--config", str(cfg), "-i", "virtual", "-c", "x", "--run-s", "0.01"], capsys)
    assert code == 2 and str(cfg) in err and "c_sky" in err


def test_set_flags_are_typed():
    assert parse_set_flags(["rate_hz=1000", "modes.allow_regen=false", "law=skyhook", 'law="add"']) == {
        "rate_hz": 1000, "modes.allow_regen": False, "law": "add"}
    with pytest.raises(ConfigError):
        parse_set_flags(["=3"])


def test_link_takes_a_sensor_frames_bus_stamp_as_arrival_only_when_on_this_wall_clock():
    import math
    import time

    import can

    from controller.daemon import ControllerLink
    from protocols.can_codec import Codec

    tx = Codec()
    signals = {name: 0 for name in tx.signal_names("SensorFrame")}
    with can.Bus(interface="virtual", channel="arrival-stamps") as bus:
        link = ControllerLink(bus)
        link.start()
        stamps = []
        for step in range(6):  # enough frames for a VALID stream: only usable samples count
            msg = tx.encode("SensorFrame", {**signals, "PlantStep": step}, saturate=True)
            msg.timestamp = time.time() - 0.002
            link._handle(msg)
            stamps.append(link.sample_arrival_s)
        assert link.sample is not None
        assert abs((time.monotonic() - link.sample_arrival_s) - 0.002) < 0.05
        replayed = tx.encode("SensorFrame", {**signals, "PlantStep": 6}, saturate=True)
        replayed.timestamp = 12345.0  # a log from another day: no arrival time on our clock
        link._handle(replayed)
        assert link.sample is not None and link.sample.plant_step == 6
        assert math.isnan(link.sample_arrival_s)


class _LateFrameBus:
    """A bus stub for run_realtime: after ``on_time`` SensorFrames delivered at once, each
    tick's frame is late: it comes at the second receive call after the tick's command
    (the tick's first look finds nothing), and is gone, replaced by the next one, when the
    tick ends without it."""

    wall = staticmethod(lambda: 0.0)  # the bus stamps' clock, set by the test

    def __init__(self, on_time: int, ticks: int, stop) -> None:
        from protocols.can_codec import Codec

        self.tx = Codec()
        self.rx = Codec(receives=("ControllerCommand",))
        self.signals = {name: 0 for name in self.tx.signal_names("SensorFrame")}
        self.on_time, self.ticks, self.stop = on_time, ticks, stop
        self.step = 0
        self.ready = self._frame()
        self.late = None
        self.polls = 0
        self.waits = 0
        self.answered: list[int] = []

    def _frame(self):
        msg = self.tx.encode("SensorFrame", {**self.signals, "PlantStep": self.step}, saturate=True)
        self.step += 1
        return msg

    def recv(self, timeout=None):
        msg = None
        if self.ready is not None:
            msg, self.ready = self.ready, None
        elif self.late is not None:
            self.polls += 1
            if self.polls >= 2:
                self.waits += 1
                msg, self.late = self.late, None
        if msg is not None:
            msg.timestamp = self.wall()  # it arrives now
        return msg

    def send(self, msg):
        frame = self.rx.decode(msg)
        if frame is None or frame.name != "ControllerCommand":
            return
        self.answered.append(int(frame.signals["PlantStep"]))
        if len(self.answered) >= self.ticks:
            self.stop.requested = True
        elif self.step < self.on_time:
            self.ready = self._frame()
        else:
            self.late, self.polls = self._frame(), 0


@pytest.mark.parametrize(("wait_s", "cpus"), [(3e-4, 2), (0.0, 2), (3e-4, 1)])
def test_a_tick_waits_for_its_late_sensor_frame_only_when_asked(wait_s, cpus, monkeypatch):
    import os

    from controller.config import load_config
    from controller.core import ControlCore
    from controller.daemon import ControllerLink, TimingTrace, run_realtime
    from runtime.cli import StopFlag

    config = load_config(None, environ={}, flags={"rate_hz": 1000.0, "phase_lead_s": 1e-4,
                                                  "sample_wait_s": wait_s})
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(cpus)))
    clock = FakeClock(read_step_s=1e-6)  # a poll loop on the clock ends
    stop = StopFlag()
    bus = _LateFrameBus(on_time=20, ticks=60, stop=stop)
    link = ControllerLink(bus, clock=clock)
    bus.wall = lambda: clock.now_s + link.epoch_offset_s
    link.start()
    trace = TimingTrace()
    run_realtime(ControlCore.from_config(config), link, config, stop, run_s=30.0, trace=trace, sleep=clock.sleep)
    fresh = list(trace.fresh)
    assert len(bus.answered) == 60 and all(fresh[5:20])  # VALID after the first few (E2E INIT)
    if wait_s and cpus > 1:
        # Every late frame was waited for and answered in its own tick: fresh, and the
        # command carries its PlantStep (not the one before).
        assert bus.waits == 40 and all(fresh[20:]) and bus.answered[20:] == list(range(20, 60))
        assert all(w > 0 for w in list(trace.waited)[20:]) and not any(list(trace.waited)[:20])
    else:
        # Never waited (not asked, or one CPU: the frame could not come meanwhile): the
        # late frames stay unread, the ticks act on the last sample.
        assert bus.waits == 0 and not any(fresh[21:]) and set(bus.answered[20:]) == {19}
        assert not any(trace.waited)


class _BusyTickBus:
    """No sensor frames; the step of each tick in ``busy`` takes ``busy_s`` (of a fake clock)."""

    def __init__(self, clock: FakeClock, busy: set[int], busy_s: float, ticks: int, stop) -> None:
        from protocols.can_codec import Codec

        codec = Codec()
        self.command_id = codec.frame_id("ControllerCommand")
        self.heartbeat_id = codec.frame_id("ControllerHeartbeat")
        self.clock, self.busy, self.busy_s, self.ticks, self.stop = clock, busy, busy_s, ticks, stop
        self.commands = 0
        self.heartbeats: list[tuple[int, float]] = []  # (tick it followed, time sent)

    def recv(self, timeout=None):
        return None

    def send(self, msg):
        if msg.arbitration_id == self.command_id:
            tick = self.commands
            self.commands += 1
            if tick in self.busy:
                self.clock.work(self.busy_s)
            if self.commands >= self.ticks:
                self.stop.requested = True
        elif msg.arbitration_id == self.heartbeat_id:
            self.heartbeats.append((self.commands - 1, self.clock.now_s))
        self.gc_on_in_loop = getattr(self, "gc_on_in_loop", False) or gc.isenabled()


def test_the_heartbeat_waits_for_a_tick_with_room_at_most_ten_ms():
    from controller.config import load_config
    from controller.core import ControlCore
    from controller.daemon import FULL_GC_EVERY, HEARTBEAT_MAX_DELAY_S, ControllerLink, run_realtime
    from runtime.cli import StopFlag

    config = load_config(None, environ={}, flags={"rate_hz": 1000.0})
    clock = FakeClock(read_step_s=1e-6)  # a poll loop on the clock ends
    stop = StopFlag()
    # Long steps (0.95 ms of a 1 ms period) from before the second heartbeat is due until
    # long after, and a short run of them over the third one's due time.
    busy = set(range(95, 140)) | set(range(205, 214))
    bus = _BusyTickBus(clock, busy, 9.5e-4, ticks=420, stop=stop)
    link = ControllerLink(bus, clock=clock)
    link.start()
    core = ControlCore.from_config(config)
    collections: list[int] = []

    def seen(phase, info):
        if phase == "start":
            collections.append(info["generation"])

    gc.callbacks.append(seen)
    try:
        run_realtime(core, link, config, stop, run_s=30.0, sleep=clock.sleep)
    finally:
        gc.callbacks.remove(seen)
    # The collector was off in the loop and ran once per heartbeat instead, all of it
    # at the first; it is on again after.
    assert not bus.gc_on_in_loop and gc.isenabled()
    assert collections == [2] + [1] * (len(bus.heartbeats) - 1) and FULL_GC_EVERY > len(bus.heartbeats)
    ticks = [t for t, _ in bus.heartbeats]
    assert len(ticks) == 5 and ticks[0] == 0
    due = 0.0
    for k, (tick, sent) in enumerate(bus.heartbeats[1:], start=1):
        due = bus.heartbeats[k - 1][1] + config.heartbeat_period_s
        late = sent - due
        assert -config.period_s <= late <= HEARTBEAT_MAX_DELAY_S + 2 * config.period_s
        if tick in busy:  # only when forced
            assert late >= HEARTBEAT_MAX_DELAY_S - config.period_s
    # The second one was forced inside the long stretch; the third went out in the first
    # tick after its short one; without long steps they keep the 100-tick cycle.
    assert ticks[1] in busy and ticks[2] == 214
    assert all(95 <= b - a <= 101 for a, b in zip(ticks[2:], ticks[3:]))
