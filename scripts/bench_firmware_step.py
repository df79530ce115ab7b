#!/usr/bin/env python3
"""Where the firmware's CPU goes at 1 kHz: its own work per sensor period, and its bus client.

The real-time benchmark (``scripts/bench_loop.py``) measures the firmware process whole
(issue 12's target: at most 10 % of a core at 1 kHz). This splits it, in this process:

- **own work** per 1 ms sensor period, on a bus that moves nothing (sends dropped, one
  ControllerCommand ready per period): the sensors and their two frames (encode, E2E),
  the ActuatorStatus every 10th period, the drain (decode, E2E check, ECU), and the plant
  and circuit's advance over the period (the compiled kernel, 10 steps of 1e-4 s);
- **bus client** per frame over the loopback bridge (python-can-remote's ``remote``
  interface, the firmware's client, to this project's relay on 127.0.0.1): the CPU of one
  send and of one receive in the client's process (the relay's own CPU is
  ``scripts/bench_bridge.py``'s), and that per period at the firmware's frame rates
  (2.1 frames out, about 1.1 in).

Timings are CPU time (``time.thread_time``) over batches, the median batch per figure.

    python scripts/bench_firmware_step.py [--periods 20000] [--batch 100] [--frames 20000]
"""

from __future__ import annotations

import argparse
import collections
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import can  # noqa: E402

from firmware_sim.process import SENSOR_PERIOD_S, STATUS_PERIOD_S, FirmwareLink, build_parser, build_sim  # noqa: E402
from protocols.can_codec import Codec  # noqa: E402
from protocols.errors import ConfigError  # noqa: E402
from protocols.value_tables import Mode  # noqa: E402
from runtime.bus import RemoteBridge  # noqa: E402
from runtime.cli import ArgumentParser, add_debug_argument, run_main  # noqa: E402

#: Frames the firmware sends per sensor period (AbsorberFrame, SensorFrame, 0.1 ActuatorStatus).
FRAMES_OUT_PER_PERIOD = 2.0 + SENSOR_PERIOD_S / STATUS_PERIOD_S
#: Frames it receives per period at 1 kHz (a ControllerCommand, heartbeats at 100 Hz) (assumed).
FRAMES_IN_PER_PERIOD = 1.1


class QuietBus:
    """A bus that drops what is sent and hands out what was put in: the link without I/O."""

    def __init__(self) -> None:
        self.inbox: collections.deque[can.Message] = collections.deque()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        pass

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self.inbox.popleft() if self.inbox else None


def build_bench_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="bench_firmware_step.py", description=__doc__.splitlines()[0])
    p.add_argument("--periods", type=int, default=20_000, help="sensor periods of own work timed (default 20000)")
    p.add_argument("--batch", type=int, default=100, help="periods or frames per timed batch (default 100)")
    p.add_argument("--frames", type=int, default=20_000, help="frames sent and received over the bridge "
                                                               "(default 20000)")
    add_debug_argument(p)
    return p


def median_batch_us(run: Callable[[int], None], count: int, batch: int) -> float:
    """Median over batches of ``batch`` calls of ``run(i)`` of the CPU time per call [us]."""
    per = []
    for start in range(0, count - batch + 1, batch):
        t0 = time.thread_time()
        for i in range(start, start + batch):
            run(i)
        per.append((time.thread_time() - t0) / batch * 1e6)
    return statistics.median(per)


def own_work(periods: int, batch: int) -> dict[str, float]:
    """The firmware's work per sensor period on a quiet bus [us of CPU per period]."""
    sim = build_sim(build_parser().parse_args(["--road", "E", "--speed-kmh", "40"]))
    bus = QuietBus()
    link = FirmwareLink(sim, bus)
    link.realtime = True
    link.start()
    steps = round(SENSOR_PERIOD_S / sim.dt_s)
    status_every = round(STATUS_PERIOD_S / SENSOR_PERIOD_S)
    controller = Codec()
    commands = [controller.encode("ControllerCommand", {"RequestedMode": Mode.ENERGY, "ControllerFault": 0,
                                                         "Duty": 0.3, "TargetDamping": 15_000, "PlantStep": k & 0xFFFF})
                for k in range(periods + 1)]
    sim.advance(steps)  # compiled (numba caches it on disk) before timing

    def sensors(k: int) -> None:
        link.send_sensors(k)

    def status(k: int) -> None:
        link.send_status()

    def drain(k: int) -> None:
        bus.inbox.append(commands[k])
        link.drain(0.0)

    def advance(k: int) -> None:
        sim.advance(steps)

    out = {"sensor frames (sample, encode, E2E)": median_batch_us(sensors, periods, batch),
           "drain (decode, E2E check, ECU)": median_batch_us(drain, periods, batch),
           "plant + circuit advance (kernel)": median_batch_us(advance, periods, batch)}
    out["ActuatorStatus (every 10th period)"] = median_batch_us(status, periods // 10, batch) / status_every
    return out


def bus_client(frames: int, batch: int) -> dict[str, float]:
    """CPU per frame of python-can-remote's client over the loopback bridge [us]."""
    codec = Codec()
    msg = codec.encode("SensorFrame", {"Travel": 0.01, "SprungAcc": 1.0, "AccClipped": 0, "TravelClipped": 0,
                                       "SensorFault": 0, "PlantStep": 1})
    got = 0
    with RemoteBridge() as bridge, can.Bus(interface="remote", channel=bridge.url) as mine, \
            can.Bus(interface="remote", channel=bridge.url) as other:
        send = median_batch_us(lambda i: mine.send(msg), frames, batch)
        for _ in range(frames):
            other.send(msg)

        def recv(i: int) -> None:
            nonlocal got
            got += mine.recv(timeout=1.0) is not None

        received = median_batch_us(recv, frames, batch)
    if got < frames - batch:
        raise RuntimeError(f"only {got} of {frames} frames came back through the bridge")
    return {"send": send, "receive": received}


def _body(args: argparse.Namespace) -> int:
    for name in ("periods", "frames", "batch"):
        if getattr(args, name) < 1:
            raise ConfigError(f"--{name} {getattr(args, name)}; allowed: >= 1")
    if args.batch > min(args.periods // 10, args.frames):
        raise ConfigError(f"--batch {args.batch}; allowed: at most --periods / 10 and --frames")
    print(f"own work, {args.periods} sensor periods (median of batches of {args.batch}):", flush=True)
    own = own_work(args.periods, args.batch)
    for name, us in own.items():
        print(f"  {name:38s} {us:7.1f} us = {us / (SENSOR_PERIOD_S * 1e4):5.2f} % of a core at 1 kHz")
    own_total = sum(own.values())
    print(f"  {'own work in all':38s} {own_total:7.1f} us = {own_total / (SENSOR_PERIOD_S * 1e4):5.2f} %")
    print(f"bus client over the loopback bridge, {args.frames} frames each way:", flush=True)
    client = bus_client(args.frames, args.batch)
    for name, us in client.items():
        print(f"  {name:38s} {us:7.1f} us per frame")
    per_period = FRAMES_OUT_PER_PERIOD * client["send"] + FRAMES_IN_PER_PERIOD * client["receive"]
    print(f"  {'per period (' f'{FRAMES_OUT_PER_PERIOD:g} out, {FRAMES_IN_PER_PERIOD:g} in)':38s} "
          f"{per_period:7.1f} us = {per_period / (SENSOR_PERIOD_S * 1e4):5.2f} % of a core at 1 kHz")
    total = own_total + per_period
    print(f"firmware at 1 kHz without wake-ups and scheduling: {total:.1f} us = "
          f"{total / (SENSOR_PERIOD_S * 1e4):.1f} % of a core (target 10 %)")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: ``python scripts/bench_firmware_step.py``."""
    return run_main(_body, build_bench_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())

