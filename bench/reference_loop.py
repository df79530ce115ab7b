"""The closed HIL loop in one process: the reference the CAN run is compared with.

The daemons' own per-period code on both sides (``LockstepPlant`` of the firmware,
``LockstepController`` of the controller, each with its link and codec) exchanges the
very same DBC frames over python-can's in-process ``virtual`` bus, in the lockstep order
of the processes: the sample (and every 10 ms the status) of period k -> the controller
steps -> command k -> the plant advances one period. Only the waiting is left out: each
side finds the other's frame already on the bus. Run over the same road, this is what the
lockstep CAN loop reproduces bit for bit (test_hil). Fast enough for parameter studies of
the control laws.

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
from controller.core import CommandOut, ControlCore
from controller.daemon import ControllerLink, LockstepController, receives
from firmware_sim.actuator.circuit import EnergyLedger
from firmware_sim.physics.parameters import SuspensionParameters
from firmware_sim.process import FirmwareLink, LockstepPlant
from firmware_sim.process import log as firmware_log
from firmware_sim.sensors import Sensors
from firmware_sim.simulator import FirmwareSim
from protocols.can_codec import Codec

_channel_ids = itertools.count()


@dataclasses.dataclass
class ReferenceRun:
    """Per-step plant log, the commands and the actuator's energy ledger of an offline
    closed-loop run."""

    log: dict[str, np.ndarray]
    commands: list[CommandOut]
    rate_hz: float
    ledger: EnergyLedger | None = None


def run_reference_loop(zr_m: np.ndarray, *, configuration: str = "sbds", law: str | None = None,
                       rate_hz: float = 500.0, params: SuspensionParameters | None = None, seed: int = 0,
                       noise: bool = True, flags: Mapping[str, Any] | None = None, preview_s: float = 0.0,
                       progress: Callable[[float], None] | None = None) -> ReferenceRun:
    """Run controller and firmware in lockstep in this process over the whole road.

    Parameters
    ----------
    zr_m : ndarray
        Road at the plant step (1e-4 s) [m].
    configuration : {'sbds', 'original'}
    law : str, optional
        Control law name (see ``controller.laws``); None: the controller config's default.
    rate_hz : float
        Control rate.
    params : SuspensionParameters, optional
    seed : int
        Sensor noise seed (the firmware process uses ``--seed`` the same way).
    noise : bool
        Sensor noise on.
    flags : mapping, optional
        Further controller config keys (dotted), as ``sbds-controller --set`` takes them.
    preview_s : float
        The rig's road preview [s] (``sbds-firmware --preview-s``; 0: none).
    progress : callable, optional
        Called with the fraction done every few hundred periods.

    Returns
    -------
    ReferenceRun
        The plant's per-step log and the command of every period.
    """
    config = load_config(None, environ={}, flags={**({"law": law} if law else {}), "rate_hz": rate_hz,
                                                  "clock": "lockstep", **dict(flags or {})})
    core = ControlCore.from_config(config)
    sim = FirmwareSim(zr_m, params=params, configuration=configuration, repeat=False,
                      sensors=Sensors(rate_hz=1000.0, seed=seed, noise=noise), log=True, preview_s=preview_s)
    channel = f"sbds-offline-{next(_channel_ids)}"
    commands: list[CommandOut] = []
    # The firmware's info lines (unlatch at start-up) are the daemon's log, not this tool's output.
    with firmware_log.at_least("warning"), can.Bus(interface="virtual", channel=channel) as fw_bus, \
            can.Bus(interface="virtual", channel=channel) as ct_bus:
        fw = FirmwareLink(sim, fw_bus, Codec(receives=("ControllerCommand", "ControllerHeartbeat")))
        ct = ControllerLink(ct_bus, Codec(receives=receives(core)))
        fw.start()
        ct.start()
        plant = LockstepPlant(fw, config.period_s)
        controller = LockstepController(core, ct, config)
        n_periods = (len(zr_m) - 1) // plant.steps
        for k in range(n_periods):
            plant.send_sample()
            if ct.drain(0.0, until_sample=True):
                cmd = controller.on_sample()
                if cmd is not None:
                    commands.append(cmd)
            plant.take_command(0.0)
            plant.advance()
            if progress is not None and k % 500 == 0:
                progress(k / n_periods)
    assert sim.log is not None
    return ReferenceRun(sim.log.arrays(), commands, rate_hz, sim.actuator.ledger)
