"""The closed HIL loop in one process: the reference the CAN run is compared with.

The very same objects as the two daemons (``FirmwareSim`` + ``FirmwareLink`` on one side,
``ControlCore`` + ``ControllerLink`` on the other) exchange the very same DBC frames over
python-can's in-process ``virtual`` bus, in the lockstep order of the processes:
sensors (and every 10 ms the status) of period k -> the controller steps -> command k ->
the plant advances one period. Run over the same road, this is what the lockstep CAN
loop must reproduce (test_hil). Fast enough for parameter studies of the control laws.

The bench imports the controller's pure modules here, and only here, to run it offline.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable, Mapping
from typing import Any

import can
import numpy as np

from controller.config import load_config
from controller.core import ControlCore
from controller.daemon import RECEIVES, ControllerLink
from firmware_sim.physics.parameters import SuspensionParameters
from firmware_sim.process import STATUS_PERIOD_S, FirmwareLink
from firmware_sim.process import log as firmware_log
from firmware_sim.sensors import Sensors
from firmware_sim.simulator import FirmwareSim

_channel_ids = itertools.count()


class _Clock:
    """Shared simulated clock: the loop advances it one control period per step."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


@dataclasses.dataclass
class ReferenceRun:
    """Per-step plant log and the commands of an offline closed-loop run."""

    log: dict[str, np.ndarray]
    commands: list[Any]
    rate_hz: float


def run_reference_loop(zr_m: np.ndarray, *, configuration: str = "sbds", law: str = "skyhook",
                    rate_hz: float = 500.0, params: SuspensionParameters | None = None, seed: int = 0,
                    noise: bool = True, flags: Mapping[str, Any] | None = None,
                    progress: Callable[[float], None] | None = None) -> ReferenceRun:
    """Run controller and firmware in lockstep in this process over the whole road.

    Parameters
    ----------
    zr_m : ndarray
        Road at the plant step (1e-4 s) [m].
    configuration : {'sbds', 'original'}
    law : str
        Control law name (see ``controller.laws``).
    rate_hz : float
        Control rate.
    params : SuspensionParameters, optional
    seed : int
        Sensor noise seed (the firmware process uses ``--seed`` the same way).
    noise : bool
        Sensor noise on.
    flags : mapping, optional
        Further controller config keys (dotted), as ``sbds-controller --set`` takes them.
    progress : callable, optional
        Called with the fraction done every few hundred periods.

    Returns
    -------
    ReferenceRun
    """
    config = load_config(None, environ={}, flags={"law": law, "rate_hz": rate_hz, "clock": "lockstep",
                                                  **dict(flags or {})})
    core = ControlCore.from_config(config)
    clock = _Clock()
    sim = FirmwareSim(zr_m, params=params, configuration=configuration, repeat=False,
                      sensors=Sensors(rate_hz=1000.0, seed=seed, noise=noise), log=True, ecu_clock=clock)
    channel = f"sbds-offline-{next(_channel_ids)}"
    period = config.period_s
    steps = max(1, int(round(period / sim.dt_s)))
    status_every = max(1, int(round(STATUS_PERIOD_S / period)))
    n_periods = (len(zr_m) - 1) // steps
    commands = []
    # The firmware's info lines (unlatch at start-up) are the daemon's log, not this tool's output.
    with firmware_log.at_least("warning"), can.Bus(interface="virtual", channel=channel) as fw_bus, \
            can.Bus(interface="virtual", channel=channel) as ct_bus:
        from protocols.can_codec import Codec

        fw = FirmwareLink(sim, fw_bus, Codec(receives=("ControllerCommand", "ControllerHeartbeat"), clock=clock))
        ct = ControllerLink(ct_bus, Codec(receives=RECEIVES, clock=clock), clock=clock)
        fw.start()
        ct.start()
        ct.plant_period_s = period
        index = 0
        for k in range(n_periods):
            fw.send_sensors(k, request=True)
            if k % status_every == 0:
                fw.send_status()
            clock.t += 0.5 * period
            ct.drain(0.0, until_sample=True)
            if ct.plant_restarted:
                ct.plant_restarted = False
                core.reset()
            index = max(index, ct.plant_period_index)
            cmd = core.step(ct.inputs(index * period), index * period)
            commands.append(cmd)
            ct.send_command(cmd)
            clock.t += 0.5 * period
            fw.drain(0.0, expect_step=k & 0xFFFF)
            sim.advance(steps)
            if progress is not None and k % 500 == 0:
                progress(k / n_periods)
    return ReferenceRun(sim.log.arrays(), commands, rate_hz)
