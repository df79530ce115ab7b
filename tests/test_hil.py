"""The closed loop over CAN: lockstep runs match the one-process reference.

Runs on every bus of ``tests.buses`` (the loopback bridge on the host, vcan0 inside UML).
"""

from __future__ import annotations

import numpy as np
import pytest

from bench.launch import BusChoice, Hil
from bench.reference_loop import run_reference_loop
from firmware_sim.physics.roads import RoadSpec, generate_road
from firmware_sim.simulator import LOG_CHANNELS
from tests import faultkit as fk
from tests.buses import bus_spec, remote_bridge  # noqa: F401  (fixtures)

pytestmark = pytest.mark.slow


def road_args(duration_s: float) -> list[str]:
    return ["--road", "E", "--speed-kmh", "40", "--road-duration-s", str(duration_s), "--seed", "0", "--once"]


@pytest.mark.parametrize(("law", "duration", "preview_s"), [("skyhook", 10.0, 0.0), ("lqr", 3.0, 0.0),
                                                          ("lqr", 3.0, 0.3), ("mpc", 3.0, 0.1)])
def test_lockstep_closed_loop_matches_one_process_run(law, duration, preview_s, bus_spec, tmp_path):  # noqa: F811
    # The daemons with their defaults: in lockstep their watchdogs and E2E checks run on
    # the plant's clock, so the run is the reference to the last bit. The lqr law's
    # observer integrates every frame it is given: over CAN and in one process it must see
    # the same frames in the same order, or the runs drift apart.
    # The single-CPU socketcan tier drives 2 s at most: each lockstep period there is a
    # round trip through one slow core, and the long run's equality is the host tier's.
    # With a road preview the rig sends its RoadPreview frames and the law reads them; the
    # mpc law also carries its plan from one period to the next.
    if fk.single_cpu_tier(bus_spec.kind):
        if preview_s:
            pytest.skip("the road preview's frames take the same path on every bus: the host tier's run covers it")
        if law != "lqr":
            pytest.skip("one law on vcan0 in the single-CPU tier: lqr, whose observer needs every frame in "
                        "order; the other laws' equality is the host tier's")
        duration = min(duration, 2.0)
    fw_args = ["--clock", "lockstep", "--run-s", str(duration), "--log-npz", "fw.npz", *road_args(duration),
               "--preview-s", str(preview_s)]
    flags = {f"laws.{law}.preview_s": preview_s} if preview_s else {}
    ct_args = ["--clock", "lockstep", "--law", law, *(f"--set={k}={v}" for k, v in flags.items())]
    with Hil(tmp_path, bus=BusChoice(bus_spec.interface, bus_spec.channel), firmware_args=fw_args,
             controller_args=ct_args) as hil:
        assert hil.wait("firmware", timeout_s=300) == 0
        codes = hil.stop()
    assert codes == {"controller": 0, "firmware": 0}
    on = np.load(tmp_path / "fw.npz")
    road = generate_road(RoadSpec(road_class="E", speed_kmh=40, duration_s=duration, seed=0))
    off = run_reference_loop(road.zr_m, law=law, flags=flags, preview_s=preview_s).log
    n = len(off["t_s"])
    assert n >= int(duration / 1e-4) - 40 and len(on["t_s"]) >= n
    for name in LOG_CHANNELS:
        differ = np.flatnonzero(on[name][:n] != off[name][:n])
        print(f"{bus_spec.kind} {law}: {name}: {differ.size} of {n} steps differ from the one-process run")
        assert differ.size == 0, f"{name} first differs at step {differ[0]}"
    # The law really acted: the actuator left PASSIVE and the duty varied; so did the preview.
    assert np.mean(on["mode"] != 0) > 0.5 and np.std(on["duty"]) > 0.01
    if preview_s:  # ... to the good: the road ahead lowers the sprung acceleration after the first second
        without = run_reference_loop(road.zr_m, law=law, flags={f"laws.{law}.preview_s": 0.0}).log
        late = on["t_s"][:n] >= 1.0
        rms = [float(np.sqrt(np.mean(log["sprung_acc"][:n][late] ** 2))) for log in (on, without)]
        assert rms[0] < 0.99 * rms[1], rms


def test_offline_hil_keeps_the_firmwares_info_lines_to_itself(capsys):
    road = generate_road(RoadSpec(road_class="E", speed_kmh=40.0, duration_s=0.3, rate_hz=10_000.0, seed=3))
    result = run_reference_loop(road.zr_m, law="skyhook")
    assert len(result.commands) > 100
    err = capsys.readouterr().err
    assert "event=unlatch" not in err, err[-500:]  # (logging records depend on earlier tests)
    # ... and the logger is back to writing info lines afterwards.
    from firmware_sim.process import log
    assert log.min_level == "info"
    with pytest.raises(ValueError, match="log level 'loud'; allowed: info, warning, error"), log.at_least("loud"):
        pass


def _until_commands(hil: Hil, n: int, timeout_s: float = 120.0) -> None:
    """Read the monitor until ``n`` ControllerCommands went by (an event, not a sleep; bounded)."""
    watch = fk.BusWatch(hil.monitor, streams=("ControllerCommand",))

    def enough() -> bool:
        hil.check_children()
        return len(watch.frames) >= n
    assert watch.pump(enough, timeout_s=timeout_s), f"only {len(watch.frames)} of {n} commands in {timeout_s:g} s"


def test_realtime_traces_record_latency_at_the_ecu_and_the_phase_lock(remote_bridge, tmp_path):  # noqa: F811
    # Function of the benchmark's instruments (the figures are scripts/bench_loop.py's).
    fw_args = ["--clock", "realtime", "--latency-npz", "lat.npz"]
    ct_args = ["--clock", "realtime", "--rate-hz", "500", "--timing-npz", "timing.npz"]
    with Hil(tmp_path, bus=BusChoice("remote", remote_bridge.url), firmware_args=fw_args,
             controller_args=ct_args) as hil:
        _until_commands(hil, 500)
        hil.close_monitor()
        assert hil.monitor is None
        codes = hil.stop()
    assert codes == {"controller": 0, "firmware": 0}
    lat = np.load(tmp_path / "lat.npz")
    assert lat["latency_s"].size > 100 and lat["latency_s"].size == lat["stamp_s"].size
    assert np.all(np.isfinite(lat["latency_s"])) and np.all(lat["latency_s"] > 0)
    assert np.all(np.diff(lat["stamp_s"]) >= 0)  # one entry per answered frame, in bus order
    assert int(lat["sensors_sent"]) >= lat["latency_s"].size and float(lat["run_wall_s"]) > 1.0
    trace = np.load(tmp_path / "timing.npz")
    fresh, phase = trace["fresh"], trace["phase_error_s"]
    assert fresh.size == trace["period_error_s"].size and fresh.any()
    # Release stamps, one a tick, in order (on which clock: test_daemons_cli's fake-clock run).
    release = trace["release_s"]
    assert release.size == fresh.size and np.all(np.diff(release) > 0)
    # The phase lock ran on every tick with a fresh sample, and only on those.
    assert np.array_equal(np.isfinite(phase), fresh)
    assert np.all(np.abs(phase[fresh]) <= 0.5e-3 + 1e-9)  # wrapped into half a frame period


def test_phase_lock_off_leaves_the_deadlines_alone(remote_bridge, tmp_path):  # noqa: F811
    ct_args = ["--clock", "realtime", "--set", "phase_lock=false", "--timing-npz", "timing.npz"]
    with Hil(tmp_path, bus=BusChoice("remote", remote_bridge.url), firmware_args=["--clock", "realtime"],
             controller_args=ct_args) as hil:
        _until_commands(hil, 250)
        assert hil.stop() == {"controller": 0, "firmware": 0}
    trace = np.load(tmp_path / "timing.npz")
    assert trace["fresh"].any() and not np.isfinite(trace["phase_error_s"]).any()
