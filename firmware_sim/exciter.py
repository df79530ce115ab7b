"""The MTS exciter and the rig state: drive file, set-up, IDLE/RUNNING/DONE/ERROR.

The exciter plays an uploaded drive file (road displacement ``zr`` at its own rate,
resampled linearly to the plant step) into whatever specimen is mounted:

- ``SUSP`` (default): the road-wheel station, i.e. the :class:`~firmware_sim.simulator.FirmwareSim`
  plant with the actuator, rebuilt on START for the set-up (SBDS fitted -> configuration
  ``sbds``, removed -> ``original``; sprung mass FIXED/FREE; torsion bar ON/OFF) and the
  drive, at rest, not repeating;
- ``BUFFER``: the SBDS buffer alone on a single-DOF bench (PHYSICS.md "Bench protocols":
  SBDS characterisation), ``F = kb x + cb v`` (plus the moving plate's ``mb a``) with ``x``
  the exciter displacement from its zero (where the buffer is mounted unloaded), kb, cb
  and mb from ``firmware_sim/physics/buffer.toml``.

State machine (what ``STAT?`` answers)::

    IDLE --START (drive loaded)--> RUNNING --drive ends--> DONE
      ^                               |  (a plant failure) --> ERROR
      +------------- STOP / *RST (from any state) -----------+

The set-up, the drive and its rate change only in IDLE; anything else is refused with
SCPI ``-221 Settings conflict`` in the error queue. STOP and DONE bring the plant to rest
where the exciter stands (the simulated station does not ring down).

All of this runs in the simulation loop's thread: the rig server hands parsed commands to
:meth:`Exciter.execute` there (see :mod:`firmware_sim.instruments`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np

from firmware_sim.daq import station_columns
from firmware_sim.physics.buffer import BufferSpecimen, load_buffer
from firmware_sim.simulator import FirmwareSim, drive_seed
from protocols.daq_channels import BUFFER_CHANNELS
from protocols.errors import ConfigError, SbdsError
from protocols.rig_wire import (EXCITER_STROKE_M, ErrorQueue, RigCommand, RigHeader, RigSetup, RigState, ScpiCode,
                                Specimen, SprungMass)

#: ``*IDN?`` reply: manufacturer, model, serial, firmware version (IEEE 488.2 fields).
IDENTITY = "SBDS-HIL,MTS exciter (simulated),0,0.1.0"
#: Drive rate assumed until ``DRIVE:RATE`` is sent [Hz]: the plant's and the DAQ's 10 kHz.
DEFAULT_DRIVE_RATE_HZ = 10_000.0
#: Longest drive after resampling, in plant steps (1 h at 10 kHz; bounds memory).
MAX_DRIVE_STEPS = 36_000_000


# -- the buffer alone ------------------------------------------------------------------------

#: Sensor noise RMS of the buffer bench's channels when enabled, in their units
#: (assumed: an LVDT with 5 um RMS noise and a load cell of 0.1 % of a 20 kN range).
BUFFER_NOISE_RMS = {"buffer_disp": 5e-6, "buffer_force": 20.0, "exciter_disp": 5e-6, "exciter_force": 20.0}


class BufferBench:
    """The buffer alone between the exciter and the frame, stepped like the plant.

    Over each step the displacement is linear (the plant's first-order hold), so the
    velocity over step k+1 is ``v = (x[k+1] - x[k]) / dt`` and the plate's mean
    acceleration ``a = (v - v_prev) / dt``; the load cell reads
    ``kb x[k+1] + cb v + mb a`` (the moving plate is weighed with the buffer). The
    exciter's own displacement and force channels read the same as the buffer's.

    Parameters
    ----------
    x_m : ndarray
        Exciter displacement at the plant step [m] (buffer free at 0).
    dt_s : float
        Plant step [s].
    specimen : BufferSpecimen
        kb, cb and mb of the buffer (``firmware_sim/physics/buffer.toml``).
    noise : bool
        Add the seeded sensor noise of :data:`BUFFER_NOISE_RMS`.
    seed : int or SeedSequence
        Noise seed.
    """

    daq_channels: ClassVar[tuple[str, ...]] = BUFFER_CHANNELS
    #: Column of each channel in the rows of :meth:`advance`.
    daq_columns: ClassVar[dict[str, int]] = {name: i for i, name in enumerate(BUFFER_CHANNELS)}

    def __init__(self, x_m: np.ndarray, dt_s: float, specimen: BufferSpecimen, *, noise: bool = False,
                 seed: int | np.random.SeedSequence = 0) -> None:
        self.x_m = np.asarray(x_m, dtype=float)
        self.dt_s = float(dt_s)
        self.specimen = specimen
        self.step_index = 0
        self._noise = (np.array([BUFFER_NOISE_RMS[c] for c in self.daq_channels]) if noise else None)
        self._rng = np.random.default_rng(seed)
        self.disp_m = float(self.x_m[0])
        self.vel_mps = 0.0
        self.acc_mps2 = 0.0

    @property
    def force_n(self) -> float:
        """Load cell force now, compression positive [N]."""
        b = self.specimen
        return b.kb * self.disp_m + b.cb * self.vel_mps + b.mb * self.acc_mps2

    def advance(self, n_steps: int, rows: np.ndarray | None = None) -> int:
        """Advance ``n_steps`` steps (the caller keeps within the drive).

        ``rows[k]`` (if given) gets :meth:`daq_row` after step ``k``. Returns the steps run.
        """
        for i in range(n_steps):
            k = self.step_index
            vel_mps = (self.x_m[k + 1] - self.x_m[k]) / self.dt_s
            self.acc_mps2 = (vel_mps - self.vel_mps) / self.dt_s
            self.vel_mps = vel_mps
            self.disp_m = float(self.x_m[k + 1])
            self.step_index = k + 1
            if rows is not None:
                rows[i] = self.daq_row()
        return n_steps

    def daq_row(self) -> np.ndarray:
        """``[buffer_disp, buffer_force, exciter_disp, exciter_force]`` now, with noise if enabled."""
        force_n = self.force_n
        row = np.array((self.disp_m, force_n, self.disp_m, force_n))
        if self._noise is not None:
            row += self._rng.normal(0.0, self._noise)
        return row


class RigRefusedError(SbdsError):
    """A rig command could not be carried out; becomes one SCPI error queue entry.

    Parameters
    ----------
    code : ScpiCode
    detail : str
        Specifics after the standard text.
    """

    def __init__(self, code: ScpiCode, detail: str) -> None:
        super().__init__(f"{int(code)},{code.message};{detail}")
        self.code = code
        self.detail = detail


def resample_drive(displacement_m: np.ndarray, rate_hz: float, dt_s: float,
                   max_steps: int = MAX_DRIVE_STEPS) -> np.ndarray:
    """The drive at the plant step: linear interpolation over its duration ``(n - 1) / rate``.

    Returns
    -------
    ndarray
        ``floor(duration / dt) + 1`` samples, the first equal to the drive's first.

    Raises
    ------
    RigRefusedError
        Fewer than two plant samples (shorter than one step) or more than ``max_steps``.
    """
    drive = np.asarray(displacement_m, dtype=float)
    duration_s = (len(drive) - 1) / rate_hz
    # The small tolerance keeps a drive whose duration is a whole number of steps whole.
    n_steps = int(math.floor(duration_s / dt_s + 1e-9))
    if n_steps < 1:
        raise RigRefusedError(ScpiCode.DATA_OUT_OF_RANGE, f"drive of {duration_s:g} s is shorter than one "
                              f"plant step ({dt_s:g} s)")
    if n_steps > max_steps:
        raise RigRefusedError(ScpiCode.TOO_MUCH_DATA, f"drive of {duration_s:g} s; allowed at most "
                              f"{max_steps * dt_s:g} s")
    if n_steps == len(drive) - 1 and math.isclose(rate_hz * dt_s, 1.0, rel_tol=1e-12):
        return drive.copy()  # already at the plant step: no interpolation round-off
    t_s = np.arange(n_steps + 1) * dt_s
    return np.interp(t_s, np.arange(len(drive)) / rate_hz, drive)


class Exciter:
    """The exciter with its rig state, driving a :class:`FirmwareSim` or the buffer bench.

    Parameters
    ----------
    sim : FirmwareSim
        The rig's plant and actuator; rebuilt (:meth:`FirmwareSim.load_road`) on START with
        the suspension mounted, resting otherwise. Its ECU and actuator keep running; the
        loop that steps the rig begins each drive as a new test (``FirmwareSim.new_test``
        with :attr:`test_seed`).
    buffer : BufferSpecimen, optional
        The buffer specimen (default: the shipped ``firmware_sim/physics/buffer.toml``).
    buffer_noise : bool
        Sensor noise on the buffer bench's channels.
    errors : ErrorQueue, optional
        The SCPI error queue (a new one by default).
    max_displacement_m : float
        Largest drive displacement accepted [m].
    identity : str
        The ``*IDN?`` reply.
    seed : int
        The rig's noise seed (with each drive's samples, :func:`~firmware_sim.simulator.drive_seed`).
    """

    def __init__(self, sim: FirmwareSim, *, buffer: BufferSpecimen | None = None, buffer_noise: bool = False,
                 errors: ErrorQueue | None = None, max_displacement_m: float = EXCITER_STROKE_M,
                 identity: str = IDENTITY, seed: int = 0) -> None:
        self.sim = sim
        self.seed = seed
        self.buffer = buffer if buffer is not None else load_buffer()
        self.buffer_noise = buffer_noise
        self.errors = errors if errors is not None else ErrorQueue()
        self.max_displacement_m = float(max_displacement_m)
        self.identity = identity
        self.setup = RigSetup()
        self.state = RigState.IDLE
        self.drive_m: np.ndarray | None = None
        self.drive_rate_hz = DEFAULT_DRIVE_RATE_HZ
        self.drive_steps = 0
        self.runs = 0
        #: The noise seed of the drive STARTed last: the rig's ``seed`` and the drive's samples.
        self.test_seed = drive_seed(seed, np.zeros(1))
        self._bench: BufferBench | None = None
        self._rows = np.zeros((0, 0))
        self._station_columns: tuple[dict[str, int] | None, dict[str, int]] = (None, {})
        self._handlers: dict[RigHeader, Callable[[Any], str | None]] = {
            RigHeader.IDN: lambda _: self.identity,
            RigHeader.RST: lambda _: self.reset(),
            RigHeader.CLS: lambda _: self.errors.clear(),
            RigHeader.SBDS: lambda v: self.configure(sbds=v),
            RigHeader.SPRUNG: lambda v: self.configure(sprung=v),
            RigHeader.TBAR: lambda v: self.configure(torsion_bar=v),
            RigHeader.SPEC: lambda v: self.configure(specimen=v),
            RigHeader.UPLOAD: lambda v: self.load_drive(v),
            RigHeader.RATE: lambda v: self.set_drive_rate(v),
            RigHeader.START: lambda _: self.start(),
            RigHeader.STOP: lambda _: self.stop(),
            RigHeader.STAT: lambda _: str(self.state),
            RigHeader.ERR: lambda _: self.errors.pop().format(),
        }

    # -- commands (simulation thread) --------------------------------------------------------
    @property
    def running(self) -> bool:
        """True while a drive plays."""
        return self.state is RigState.RUNNING

    def execute(self, command: RigCommand) -> str | None:
        """Carry out one parsed command; a refusal goes to the error queue.

        Returns
        -------
        str or None
            The reply line of a query, None for other commands.
        """
        return self.guarded(self._handlers[command.header], command.value)

    def guarded(self, action: Callable[[Any], str | None], value: Any = None) -> str | None:
        """Run ``action(value)``, queueing a :class:`RigRefusedError` as an SCPI error."""
        try:
            return action(value)
        except RigRefusedError as exc:
            self.errors.push(exc.code, exc.detail)
            return None

    def _require_idle(self, what: str) -> None:
        if self.state is not RigState.IDLE:
            raise RigRefusedError(ScpiCode.SETTINGS_CONFLICT, f"{what} only while IDLE (rig is {self.state}; "
                                  "send STOP first)")

    def configure(self, *, sbds: bool | None = None, sprung: SprungMass | str | None = None,
                  torsion_bar: bool | None = None, specimen: Specimen | str | None = None) -> None:
        """Change the set-up (None leaves a setting alone).

        Raises
        ------
        RigRefusedError
            Not IDLE (``-221``) or an unknown value (``-224``).
        """
        self._require_idle("set-up changes")
        changes: dict[str, Any] = {}
        try:
            if sbds is not None:
                changes["sbds"] = bool(sbds)
            if sprung is not None:
                changes["sprung"] = SprungMass(str(sprung).upper())
            if torsion_bar is not None:
                changes["torsion_bar"] = bool(torsion_bar)
            if specimen is not None:
                changes["specimen"] = Specimen(str(specimen).upper())
        except ValueError as exc:
            raise RigRefusedError(ScpiCode.ILLEGAL_PARAMETER_VALUE, str(exc)) from None
        self.setup = dataclasses.replace(self.setup, **changes)

    def load_drive(self, displacement_m: np.ndarray) -> None:
        """Hold a new drive file (exciter displacement [m] at the drive rate).

        Raises
        ------
        RigRefusedError
            Not IDLE, or a displacement beyond the exciter's stroke.
        """
        self._require_idle("DRIVE:UPLOAD")
        drive = np.asarray(displacement_m, dtype=float)
        peak_m = float(np.max(np.abs(drive))) if drive.size else 0.0
        if drive.ndim != 1 or drive.size < 2 or not np.isfinite(peak_m):
            raise RigRefusedError(ScpiCode.DATA_OUT_OF_RANGE, "drive must be at least 2 finite samples")
        if peak_m > self.max_displacement_m:
            raise RigRefusedError(ScpiCode.DATA_OUT_OF_RANGE, f"drive reaches {peak_m:g} m; allowed: "
                                  f"+-{self.max_displacement_m:g} m (exciter stroke)")
        self.drive_m = drive

    def set_drive_rate(self, rate_hz: float) -> None:
        """Set the drive file's sample rate [Hz] (range checked by the parser).

        Raises
        ------
        RigRefusedError
            Not IDLE.
        """
        self._require_idle("DRIVE:RATE")
        self.drive_rate_hz = float(rate_hz)

    def start(self) -> None:
        """Play the drive into the mounted specimen, from rest, as a new test.

        Raises
        ------
        RigRefusedError
            Not IDLE, no drive loaded, a drive too short or too long, or the plant could
            not be built for the set-up (then the rig is in ERROR).
        """
        self._require_idle("START")
        if self.drive_m is None:
            raise RigRefusedError(ScpiCode.EXECUTION_ERROR, "no drive loaded (DRIVE:UPLOAD first)")
        zr_m = resample_drive(self.drive_m, self.drive_rate_hz, self.sim.dt_s)
        setup = self.setup
        self.test_seed = drive_seed(self.seed, zr_m)
        if setup.specimen is Specimen.BUFFER:
            self._bench = BufferBench(zr_m, self.sim.dt_s, self.buffer, noise=self.buffer_noise,
                                      seed=self.test_seed)
        else:
            self._bench = None
            try:
                self.sim.load_road(zr_m, configuration=setup.configuration,
                                   sprung_fixed=setup.sprung is SprungMass.FIXED,
                                   torsion_bar=setup.torsion_bar, repeat=False)
            except (ConfigError, ValueError) as exc:
                self.state = RigState.ERROR
                raise RigRefusedError(ScpiCode.EXECUTION_ERROR, f"plant not built: {exc}") from exc
        self.drive_steps = len(zr_m) - 1
        self.runs += 1
        self.state = RigState.RUNNING

    def stop(self) -> None:
        """Stop the drive (if any) and go IDLE, the plant at rest."""
        if self.state is RigState.RUNNING:
            self._come_to_rest()
        self.state = RigState.IDLE

    def reset(self) -> None:
        """``*RST``: stop, default set-up, no drive, default rate (the error queue stays)."""
        self.stop()
        self.setup = RigSetup()
        self.drive_m = None
        self.drive_rate_hz = DEFAULT_DRIVE_RATE_HZ

    # -- stepping (simulation thread) ---------------------------------------------------------
    @property
    def daq_channels(self) -> tuple[str, ...]:
        """What the DAQ can sample now: the buffer bench's channels or the station's."""
        return self._bench.daq_channels if self._bench is not None else tuple(self.daq_columns)

    @property
    def daq_columns(self) -> dict[str, int]:
        """Column of each channel of :attr:`daq_channels` in the rows of :meth:`advance`."""
        if self._bench is not None:
            return self._bench.daq_columns
        if self._station_columns[0] is not self.sim.columns:  # a new plant: look them up again
            self._station_columns = (self.sim.columns, station_columns(self.sim.columns))
        return self._station_columns[1]

    def advance(self, n_steps: int) -> np.ndarray:
        """Play up to ``n_steps`` plant steps of the drive; DONE when it ends.

        Parameters
        ----------
        n_steps : int
            Steps to run at most (fewer when the drive ends).

        Returns
        -------
        ndarray
            The row of every step run, in step order (:attr:`daq_columns` name the DAQ's
            columns; no rows unless RUNNING).
        """
        if not self.running:
            return self._rows[:0]
        target = self._bench if self._bench is not None else self.sim
        first = target.step_index
        n = min(n_steps, self.drive_steps - first)
        width = len(self.daq_columns) if self._bench is not None else len(self.sim.columns)
        if self._rows.shape[0] < n or self._rows.shape[1] != width:
            self._rows = np.empty((max(n, 1), width))
        rows = self._rows[:n]
        try:
            target.advance(n, rows)
        except (SbdsError, ValueError, FloatingPointError) as exc:
            # A plant or circuit failure mid-drive: the rig stops in ERROR, the bench sees why.
            self.state = RigState.ERROR
            self._come_to_rest()
            self.errors.push(ScpiCode.EXECUTION_ERROR, f"drive aborted at step {target.step_index}: {exc}"[:200])
            return self._rows[:0]
        if target.step_index >= self.drive_steps:
            self.state = RigState.DONE
            self._come_to_rest()
        return rows

    def _come_to_rest(self) -> None:
        if self._bench is None:
            self.sim.rest()
