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


#: Bad input -> what the one line must name: the flag or key, and what is allowed. A
#: missing bus gives one line and exit code 2 as well, so the exit code alone would pass
#: for a check that never ran. No bus flags: the check must come before the bus.
CONTROLLER_BAD = {
    "--law pid": (["--law", "pid"], ["--law", "'pid'", "'skyhook'"]),
    "--rate-hz 5": (["--rate-hz", "5"], ["rate_hz", "5.0 Hz", "allowed: [50.0, 1000.0] Hz"]),
    "--rate-hz fast": (["--rate-hz", "fast"], ["--rate-hz", "'fast'", "float"]),
    "--clock sundial": (["--clock", "sundial"], ["--clock", "'sundial'", "'realtime'", "'lockstep'"]),
    "--config missing": (["--config", "/nonexistent/controller.toml"],
                         ["/nonexistent/controller.toml", "not found", "TOML"]),
    "--set unknown key": (["--set", "no_such_key=1"], ["no_such_key", "unknown key", "allowed:", "rate_hz"]),
    "--set without =": (["--set", "rate_hz"], ["--set", "'rate_hz'", "KEY=VALUE"]),
    "--set out of range": (["--set", "laws.skyhook.c_sky=-5"],
                           ["laws.skyhook.c_sky", "-5.0", "allowed: [0.0, 100000.0] N*s/m"]),
    "--set lqr weight zero": (["--law", "lqr", "--set", "laws.lqr.r_force=0"], ["laws.lqr.r_force", "allowed:"]),
    "--set lqr weight negative": (["--set", "laws.lqr.q_sbds=-1"], ["laws.lqr.q_sbds", "-1", "allowed:"]),
    "--lockstep-grace-s 0": (["--lockstep-grace-s", "0"], ["--lockstep-grace-s 0.0", "allowed: (0, 60] s"]),
    "--no-data-timeout-s 0": (["--no-data-timeout-s", "0"], ["--no-data-timeout-s 0.0", "allowed: (0, 60] s"]),
    "--run-s 0": (["--run-s", "0"], ["--run-s 0.0", "allowed: > 0 s"]),
    "--run-s nan": (["--run-s", "nan"], ["--run-s nan", "allowed: > 0 s"]),
    "--stats-every-s 0": (["--stats-every-s", "0"], ["--stats-every-s 0.0", "allowed: >= 1 s"]),
    "-i remote without channel": (["-i", "remote"], ["remote", "channel", "ws://127.0.0.1:PORT/"]),
    "-i bogus": (["-i", "bogus"], ["--interface", "'bogus'", "'socketcan'", "'remote'"]),
}


def assert_one_line_naming(code, err, expected) -> None:
    assert code == 2 and err and len(err.splitlines()) == 1, err
    missing = [text for text in expected if text not in err]
    assert not missing, f"{missing} not in: {err}"


@pytest.mark.parametrize("case", list(CONTROLLER_BAD))
def test_controller_bad_input(case, capsys):
    argv, expected = CONTROLLER_BAD[case]
    assert_one_line_naming(*run(controller_main, argv, capsys), expected)


FIRMWARE_BAD = {
    "--road Z": (["--road", "Z"], ["--road", "'Z'", "'E'"]),
    "--speed-kmh -40": (["--speed-kmh", "-40"], ["--speed-kmh -40.0", "allowed: (0, 150]"]),
    "--rate-hz 10": (["--rate-hz", "10"], ["--rate-hz 10.0", "allowed: 50..1000 Hz"]),
    "--soc 1.5": (["--soc", "1.5"], ["--soc 1.5", "allowed: [0, 1]"]),
    "--road-file missing": (["--road-file", "/nonexistent/road.csv"],
                            ["/nonexistent/road.csv", "not found", ".csv or .npy"]),
    "--params missing": (["--params", "/nonexistent/params.toml"],
                         ["/nonexistent/params.toml", "not found", "TOML"]),
    "--command-timeout-ms 0": (["--command-timeout-ms", "0"], ["--command-timeout-ms 0.0", "allowed: (0, 10000]"]),
    "--max-current-a 0": (["--max-current-a", "0"], ["--max-current-a 0.0", "allowed: a finite number > 0"]),
    "--max-dc-link-v nan": (["--max-dc-link-v", "nan"], ["--max-dc-link-v nan", "allowed: a finite number > 0"]),
    "--suspension hydraulic": (["--suspension", "hydraulic"], ["--suspension", "'hydraulic'", "'sbds'", "'original'"]),
    "--run-s 0": (["--run-s", "0"], ["--run-s 0.0", "allowed: > 0"]),
    "--rig-port 70000": (["--rig-port", "70000"], ["--rig-port 70000", "allowed: 0..65535"]),
    "--daq-port -1": (["--daq-port", "-1"], ["--daq-port -1", "allowed: 0..65535"]),
    "--no-data-timeout-s 0": (["--no-data-timeout-s", "0"], ["--no-data-timeout-s 0.0", "allowed: (0, 60]"]),
    "--load-box 2": (["--load-box", "2"], ["--load-box 2.0", "allowed: a duty in [0, 1]"]),
    "--dt-s 0": (["--dt-s", "0"], ["--dt-s 0.0", "allowed: [1e-06, 0.001] s"]),
    "--road-duration-s 0": (["--road-duration-s", "0"], ["--road-duration-s 0.0", "allowed: a finite number > 0"]),
    "--seed -1": (["--seed", "-1"], ["--seed -1", "allowed: an integer >= 0"]),
    "--preview-s 5": (["--preview-s", "5"], ["--preview-s 5.0", "allowed: 0 (none) .. 4.095 s"]),
    "-i remote without channel": (["-i", "remote"], ["remote", "channel", "ws://127.0.0.1:PORT/"]),
}


@pytest.mark.parametrize("case", list(FIRMWARE_BAD))
def test_firmware_bad_input(case, capsys):
    argv, expected = FIRMWARE_BAD[case]
    assert_one_line_naming(*run(firmware_main, argv, capsys), expected)


def test_controller_toml_syntax_error_names_file_line_and_column(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text('rate_hz = 500.0\nlaw = "skyhook\n')  # unterminated string on line 2
    code, err = run(controller_main, ["--config", str(cfg)], capsys)
    assert_one_line_naming(code, err, [str(cfg), "TOML syntax error", "line 2", "column 15"])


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

    import can

    from controller.daemon import ARRIVAL_PLAUSIBLE_S, ControllerLink
    from protocols.can_codec import Codec

    tx = Codec()
    signals = {name: 0 for name in tx.signal_names("SensorFrame")}
    clock = FakeClock()
    with can.Bus(interface="virtual", channel="arrival-stamps") as bus:
        link = ControllerLink(bus, clock=clock)
        link.start()
        # Bus stamps are on the wall clock; the link maps them onto its own (fake) clock
        # with the offset it read at start (epoch_offset_s).
        for step in range(6):  # enough frames for a VALID stream: only usable samples count
            clock.work(0.002)
            msg = tx.encode("SensorFrame", {**signals, "PlantStep": step}, saturate=True)
            msg.timestamp = clock.now_s + link.epoch_offset_s - 0.0015  # sent 1.5 ms before "now"
            link._handle(msg)
        assert link.sample is not None and link.sample.plant_step == 5
        # (1 us: a wall-clock stamp of ~1.8e9 s carries about 0.2 us in a double)
        assert link.sample_arrival_s == pytest.approx(clock.now_s - 0.0015, abs=1e-6)
        late = tx.encode("SensorFrame", {**signals, "PlantStep": 6}, saturate=True)
        late.timestamp = clock.now_s + link.epoch_offset_s - 2 * ARRIVAL_PLAUSIBLE_S  # stamped long ago
        link._handle(late)
        assert link.sample.plant_step == 6 and math.isnan(link.sample_arrival_s)
        replayed = tx.encode("SensorFrame", {**signals, "PlantStep": 7}, saturate=True)
        replayed.timestamp = 12345.0  # a log from another day: no arrival time on our clock
        link._handle(replayed)
        assert link.sample is not None and link.sample.plant_step == 7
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
    started_s = clock.now_s
    stop = StopFlag()
    bus = _LateFrameBus(on_time=20, ticks=60, stop=stop)
    link = ControllerLink(bus, clock=clock)
    bus.wall = lambda: clock.now_s + link.epoch_offset_s
    link.start()
    trace = TimingTrace()
    run_realtime(ControlCore.from_config(config), link, config, stop, run_s=30.0, trace=trace, sleep=clock.sleep)
    fresh = list(trace.fresh)
    assert len(bus.answered) == 60 and all(fresh[5:20])  # VALID after the first few (E2E INIT)
    # Each tick's release is stamped on the scheduler's clock (here the fake one), in order:
    # what lets a benchmark keep its own window's ticks (scripts/bench_loop.py).
    release = list(trace.release)
    assert len(release) == len(fresh) and release == sorted(release)
    assert started_s <= release[0] and release[-1] <= clock.now_s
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


def test_both_daemons_loop_with_the_startup_heap_frozen_and_thaw_it_on_exit(monkeypatch):
    # A full collection over the start-up heap outlasted the controller's sensor timeout
    # (estimator restart: PASSIVE every 10 s, issue 15); inside the loops the collector
    # must see only what the loop allocated. Both clocks of both daemons.
    import controller.daemon as controller_daemon
    import firmware_sim.process as firmware_process

    frozen: dict[str, int] = {}

    def probe(module, name: str) -> None:
        real = getattr(module, name)

        def loop(*args, **kwargs):
            frozen[f"{module.__name__}.{name}"] = gc.get_freeze_count()
            return real(*args, **kwargs)
        monkeypatch.setattr(module, name, loop)

    for module in (controller_daemon, firmware_process):
        probe(module, "run_realtime")
        probe(module, "run_lockstep")
    before = gc.get_freeze_count()
    for clock in ("realtime", "lockstep"):
        bus = ["-i", "virtual", "-c", f"frozen-heap-{clock}", "--clock", clock]
        assert controller_main([*bus, "--run-s", "0.05"]) == 0
        assert firmware_main([*bus, "--run-s", "0.01", "--load-box", "0.5"]) == 0
    assert len(frozen) == 4
    # Tens of thousands of objects (the imports of both daemons are in this process).
    assert all(count > 10_000 for count in frozen.values()), frozen
    assert gc.get_freeze_count() == before == 0


def test_loop_stats_are_logged_every_window_with_counters_since_start(capsys):
    from controller.config import load_config
    from controller.core import ControlCore
    from controller.daemon import ControllerLink, run_realtime
    from runtime.cli import StopFlag
    from runtime.logfmt import parse_line

    config = load_config(None, environ={}, flags={"rate_hz": 1000.0})
    clock = FakeClock(read_step_s=1e-6)
    stop = StopFlag()
    # 1000 ticks, the steps of ticks 600-604 too long: windows of 0.25 s log 3 lines, in
    # the first heartbeat tick at or after 0.25, 0.5 and 0.75 s (ticks 300, 500, 800);
    # the counters are since start.
    bus = _BusyTickBus(clock, set(range(600, 605)), 1.5e-3, ticks=1000, stop=stop)
    link = ControllerLink(bus, clock=clock)
    link.start()
    run_realtime(ControlCore.from_config(config), link, config, stop, run_s=30.0, sleep=clock.sleep,
                 stats_every_s=0.25)
    lines = [parse_line(line) for line in capsys.readouterr().err.splitlines()]
    stats = [e for e in lines if e.get("event") == "loop_stats"]
    assert len(stats) == 3, stats
    # In the first heartbeat (every 100 ticks, at most 10 ms late) from each window's end on.
    for k, e in enumerate(stats, start=1):
        assert 250 * k <= int(e["ticks"]) <= 250 * k + 100 + 10, stats
    assert int(stats[0]["missed"]) == int(stats[1]["missed"]) == 0 < int(stats[2]["missed"])
    assert all({"overruns", "p99_us", "max_us", "codec", "departures"} <= set(e) for e in stats)
