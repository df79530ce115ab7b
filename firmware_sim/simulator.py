"""The simulated rig as one object, free of any bus: plant + actuator + sensors + ECU.

``FirmwareSim`` is what the ``sbds-firmware`` process drives over CAN; tests and the
one-process reference run drive the very same object directly, so a closed loop over CAN
and the same loop in one process differ only by what crosses the bus.

Co-simulation per plant step (1e-4 s), in the compiled kernel (:mod:`firmware_sim.kernel`):
the absorber's relative velocity goes to the actuator circuit, whose force (held over the
step) goes back into the plant. The plant's own damper is set to zero: all damping comes
from the circuit (friction c0 included); the rotor inertia stays in the plant as the
inerter mr. After every step the kernel writes one row (:attr:`FirmwareSim.columns`): the
log, the DAQ and the sensors all read these rows, logged or not, real time or lockstep.
"""

from __future__ import annotations

import math
import zlib

import numpy as np

from firmware_sim import kernel
from firmware_sim.actuator.circuit import Actuator
from firmware_sim.actuator.datasheet import Datasheet, load_datasheet
from firmware_sim.ecu import ActuatorEcu
from firmware_sim.physics.parameters import SuspensionParameters, load_parameters
from firmware_sim.physics.timedomain import DEFAULT_DT_S, ExtraOutputs, Plant
from firmware_sim.sensors import Reading, Sensors
from protocols.errors import ConfigError
from protocols.value_tables import Mode

#: Longest road preview a rig may give [s] (the RoadPreview frame's Ahead range).
MAX_PREVIEW_S = 4.095

#: Channels logged at every plant step (the DAQ's view of the rig); all but ``t_s`` are
#: columns of the kernel's rows.
LOG_CHANNELS = ("t_s", "zr_m", "sprung_acc", "deflection", "dynamic_load", "inertial_acc", "inertial_force",
                "absorber_force", "sbds_deformation", "v_rel", "mode", "duty", "current_a", "soc")
#: What the rig measures beyond the network's outputs (rows of the state and the inputs):
#: the wire displacement of the sprung mass, the wheel pad load, the rocker angle, the
#: absorber's relative velocity and the motor speed.
RIG_OUTPUTS = ("sprung_disp", "exciter_force", "rocker_angle", "absorber_velocity", "motor_speed")


def rig_outputs(plant: Plant, params: SuspensionParameters, datasheet: Datasheet) -> ExtraOutputs:
    """The rows of :data:`RIG_OUTPUTS` for ``plant`` (a clamped node, the rig frame, reads 0).

    Parameters
    ----------
    plant : Plant
    params : SuspensionParameters
        For the wheel pad's ``ku`` and ``cu``: load ``ku (zr - zu) + cu (vr - vu)``.
    datasheet : Datasheet
        For the rocker's ``k_theta`` and the motion ratio ``i_g k_theta``.
    """
    nodes = plant.net.nodes
    n = len(nodes)

    def at(node: str, derivative: int, coeff: float, row: np.ndarray) -> np.ndarray:
        if node in nodes:
            row[derivative * n + nodes.index(node)] += coeff
        return row

    no_input = np.zeros(4)
    upper, lower = plant.net.absorber
    stroke = at(lower, 0, -1.0, at(upper, 0, 1.0, np.zeros(2 * n)))
    velocity = plant.absorber_velocity_row
    pad = at("u", 1, -params.cu, at("u", 0, -params.ku, np.zeros(2 * n)))
    return (("sprung_disp", at("s", 0, 1.0, np.zeros(2 * n)), no_input),
            ("exciter_force", pad, np.array((params.ku, params.cu, 0.0, 0.0))),
            ("rocker_angle", datasheet.k_theta * stroke, no_input),
            ("absorber_velocity", velocity.copy(), no_input),
            ("motor_speed", datasheet.motion_ratio * velocity, no_input))


def drive_seed(seed: int, zr_m: np.ndarray) -> np.random.SeedSequence:
    """Noise seed of a drive: the rig's seed and the drive's samples.

    A test's noise so depends only on what is run, never on the order of the tests or on
    how long the rig idled; two drives on the same road (with and without the SBDS, or
    under two control laws) see the same sensor noise.
    """
    return np.random.SeedSequence((int(seed), zlib.crc32(np.ascontiguousarray(zr_m, dtype=np.float64).tobytes())))


class StepLog:
    """Per-step channels of a run (:data:`LOG_CHANNELS`), kept in chunks of preallocated rows.

    Parameters
    ----------
    max_samples : int
        Steps kept at most; beyond it the oldest chunks go.
    chunk_samples : int
        Rows per chunk.
    """

    def __init__(self, max_samples: int = 50_000_000, chunk_samples: int = 65_536) -> None:
        self.max_samples = max_samples
        self.chunk_samples = chunk_samples
        self._chunks: list[np.ndarray] = []
        self._fill = chunk_samples  # rows used in the last chunk (full: a new one is due)

    def append(self, t_s: np.ndarray, rows: np.ndarray) -> None:
        """Keep the steps at times ``t_s`` whose logged columns (:data:`LOG_CHANNELS` after
        ``t_s``, in that order) are ``rows``."""
        done = 0
        while done < len(t_s):
            if self._fill == self.chunk_samples:
                self._chunks.append(np.empty((self.chunk_samples, len(LOG_CHANNELS))))
                self._fill = 0
                if len(self._chunks) * self.chunk_samples > self.max_samples + self.chunk_samples:
                    self._chunks.pop(0)
            n = min(len(t_s) - done, self.chunk_samples - self._fill)
            chunk = self._chunks[-1]
            chunk[self._fill:self._fill + n, 0] = t_s[done:done + n]
            chunk[self._fill:self._fill + n, 1:] = rows[done:done + n]
            self._fill += n
            done += n

    def arrays(self) -> dict[str, np.ndarray]:
        """Every logged channel over the run (copies)."""
        if self._chunks:
            data = np.concatenate([*self._chunks[:-1], self._chunks[-1][:self._fill]])
        else:
            data = np.zeros((0, len(LOG_CHANNELS)))
        return {name: data[:, i] for i, name in enumerate(LOG_CHANNELS)}


class FirmwareSim:
    """Plant, actuator circuit, sensors and ECU of one rig, stepped by its owner.

    Parameters
    ----------
    zr_m : ndarray
        Road (exciter) displacement at the plant step [m].
    params : SuspensionParameters, optional
        Suspension (default: shipped).
    configuration : {'sbds', 'original'}
        SBDS fitted or removed.
    datasheet : Datasheet, optional
        Actuator truth (default: shipped).
    dt_s : float
        Plant step [s].
    repeat : bool
        Replay the road from the start when it ends (a live HIL runs forever).
    sensors : Sensors, optional
        Sensor front end (default: 1 kHz, noise, seed 0).
    soc0 : float
        Storage state of charge at boot and at the start of every test (:meth:`new_test`).
    log : bool
        Keep per-step channels (:attr:`log`).
    ecu_clock : callable, optional
        The ECU watchdog's clock.
    command_timeout_s : float, optional
        The ECU's command timeout.
    sprung_fixed, torsion_bar : bool
        Rig set-up (sprung mass clamped; torsion bar connected).
    preview_s : float
        How far ahead the rig's road preview sees [s] (its RoadPreview frame, as a
        look-ahead sensor or a leading road wheel gives it); 0: the rig has none.
    """

    def __init__(self, zr_m: np.ndarray, *, params: SuspensionParameters | None = None,
                 configuration: str = "sbds", datasheet: Datasheet | None = None, dt_s: float = DEFAULT_DT_S,
                 repeat: bool = True, sensors: Sensors | None = None, soc0: float = 0.5, log: bool = True,
                 ecu_clock=None, command_timeout_s: float | None = None, sprung_fixed: bool = False,
                 torsion_bar: bool = True, preview_s: float = 0.0) -> None:
        if not (math.isfinite(preview_s) and 0.0 <= preview_s <= MAX_PREVIEW_S):
            raise ConfigError(f"preview {preview_s!r} s; allowed: 0 (none) .. {MAX_PREVIEW_S:g} s", key="preview_s")
        self.params = params or load_parameters()
        #: In the RoadPreview's 1 ms steps: the height sent is the one its Ahead says.
        self.preview_s = round(preview_s, 3)
        self.dt_s = dt_s
        self.soc0 = soc0
        self.actuator = Actuator(datasheet or load_datasheet(), soc=soc0)
        kwargs = {} if command_timeout_s is None else {"command_timeout_s": command_timeout_s}
        self.ecu = ActuatorEcu(self.actuator, **kwargs, **({"clock": ecu_clock} if ecu_clock else {}))
        self.sensors = sensors or Sensors()
        self._keep_log = log
        self._rows = np.zeros((0, 0))
        self.load_road(zr_m, configuration=configuration, sprung_fixed=sprung_fixed, torsion_bar=torsion_bar,
                       repeat=repeat)

    def load_road(self, zr_m: np.ndarray, *, configuration: str | None = None, sprung_fixed: bool | None = None,
                  torsion_bar: bool | None = None, repeat: bool | None = None) -> None:
        """Rebuild the plant for a rig set-up and a new road, at rest on the road's first sample.

        The actuator (mode, duty, storage), the ECU (latch, counters) and the sensors carry
        on (:meth:`new_test` resets them). The step count and the log start again. None
        keeps a setting.

        Parameters
        ----------
        zr_m : ndarray
            Road (exciter) displacement at the plant step [m], at least 2 samples.
        configuration : {'sbds', 'original'}, optional
            SBDS fitted or removed.
        sprung_fixed, torsion_bar : bool, optional
            Rig set-up (sprung mass clamped; torsion bar connected).
        repeat : bool, optional
            Replay the road from the start when it ends.

        Raises
        ------
        ValueError
            The road is not a 1-D array of at least 2 samples.
        ConfigError
            Unknown configuration.
        """
        zr = np.asarray(zr_m, dtype=float)
        if zr.ndim != 1 or len(zr) < 2:
            raise ValueError("road must be a 1-D array of at least 2 samples")
        configuration = self.configuration if configuration is None else configuration
        sprung_fixed = self.sprung_fixed if sprung_fixed is None else sprung_fixed
        torsion_bar = self.torsion_bar if torsion_bar is None else torsion_bar
        self.plant = Plant.from_parameters(self.params, configuration, self.dt_s, sprung_fixed=sprung_fixed,
                                           torsion_bar=torsion_bar)
        self.configuration, self.sprung_fixed, self.torsion_bar = configuration, sprung_fixed, torsion_bar
        self.dt_s = self.plant.dt_s
        self.zr = zr.copy()  # ours: a wrap shifts it in place
        if repeat is not None:
            self.repeat = repeat
        self.step_index = 0
        self._road_index = 0
        self.plant.reset(self.zr[0])
        # Every rig reads an SBDS deformation (zero without an SBDS), as the DAQ's channel list.
        no_sbds = (("sbds_deformation", np.zeros(len(self.plant.x)), np.zeros(4)),)
        extra = (*(() if "sbds_deformation" in self.plant.outputs else no_sbds),
                 *rig_outputs(self.plant, self.params, self.actuator.datasheet))
        # The plant's own damper is zero: the circuit is the absorber's damping.
        self._matrices = self.plant.matrices(0.0, extra)
        measured = (*self.plant.outputs, *(name for name, _, _ in extra))
        #: Column of every channel in the kernel's rows (:meth:`advance`).
        self.columns = {name: i for i, name in enumerate((*kernel.RIG_COLUMNS, *measured))}
        self._measured0 = len(kernel.RIG_COLUMNS)
        self._log_columns = [self.columns[name] for name in LOG_CHANNELS[1:]]
        self._now = np.zeros(len(measured))
        kernel.measure(self._matrices, self.plant.state, self.plant.x, self._now)
        self.log = StepLog() if self._keep_log else None
        self.finished = False

    def new_test(self, seed: np.random.SeedSequence | int) -> None:
        """A new test starts: the actuator back to PASSIVE at :attr:`soc0` with an empty
        ledger, the ECU back to its boot latch, the sensors reseeded with ``seed``.

        So a test's result does not depend on the tests before it (their storage charge,
        the latch, how many noise samples they drew).
        """
        self.actuator.reset(mode=Mode.PASSIVE, duty=0.0, soc=self.soc0)
        self.ecu.reset()
        self.sensors.reseed(seed)

    def rest(self) -> None:
        """Bring the plant to rest where the road now stands (the drive stopped); the log stays."""
        self.plant.reset(self.plant.zr)
        state = self.actuator.state[0]
        state["current_a"] = state["link_v"] = 0.0
        kernel.measure(self._matrices, self.plant.state, self.plant.x, self._now)

    @property
    def time_s(self) -> float:
        return self.step_index * self.dt_s

    @property
    def last_current_a(self) -> float:
        """DC-side current of the last step [A]."""
        return float(self.actuator.state[0]["current_a"])

    @property
    def last_dc_voltage_v(self) -> float:
        """DC-link voltage of the last step [V]."""
        return float(self.actuator.state[0]["link_v"])

    @property
    def peak_current_a(self) -> float:
        """Largest DC-side current of the steps the last :meth:`advance` ran [A]."""
        return float(self.actuator.state[0]["peak_current_a"])

    @property
    def peak_dc_voltage_v(self) -> float:
        """Largest DC-link voltage of the steps the last :meth:`advance` ran [V]."""
        return float(self.actuator.state[0]["peak_link_v"])

    def advance(self, n_steps: int, rows: np.ndarray | None = None) -> int:
        """Advance the plant and actuator up to ``n_steps`` steps (the road wraps if ``repeat``).

        Parameters
        ----------
        n_steps : int
            Steps to run (fewer when a road that does not repeat ends: :attr:`finished`).
        rows : ndarray, optional
            ``(n_steps, len(columns))`` buffer for the kernel's row after every step (see
            :attr:`columns`); an internal one when None.

        Returns
        -------
        int
            Steps run.
        """
        if rows is None:
            if self._rows.shape[0] < n_steps or self._rows.shape[1] != len(self.columns):
                self._rows = np.empty((n_steps, len(self.columns)))
            rows = self._rows
        state = self.actuator.state
        state[0]["peak_current_a"] = state[0]["peak_link_v"] = 0.0
        done = 0
        while done < n_steps:
            room = len(self.zr) - 1 - self._road_index
            if room == 0:
                if not self.repeat:
                    self.finished = True
                    break
                # Restart the road from where the plant stands: keep continuity. In place:
                # a new array per wrap fragmented the heap (firmware RSS grew ~30 KiB/s).
                self.zr += self.zr[-1] - self.zr[0]
                self._road_index = 0
                continue
            n = min(n_steps - done, room)
            kernel.advance_rig(self._matrices, self.actuator.constants, self.plant.state, self.plant.x, state,
                               self.zr, self._road_index, n, rows[done:done + n])
            self._road_index += n
            done += n
        if done:
            self._now[:] = rows[done - 1, self._measured0:]
            if self.log is not None:
                t_s = (self.step_index + np.arange(1, done + 1)) * self.dt_s
                self.log.append(t_s, rows[:done].take(self._log_columns, axis=1))
        self.step_index += done
        if done:
            self.ecu.check_power(self.peak_current_a, self.peak_dc_voltage_v, self.time_s)
        return done

    def measured(self, name: str) -> float:
        """A measured output at the present state (a network output or one of :data:`RIG_OUTPUTS`)."""
        return float(self._now[self.columns[name] - self._measured0])

    def absorber_velocity(self) -> float:
        """Relative velocity of the absorber's ends (upper minus lower) [m/s]."""
        return self.measured("absorber_velocity")

    def read_sensors(self) -> Reading:
        """Sample the sensors now: sprung mass acceleration, suspension travel zs - zu, the
        rocker angle (k_theta times the absorber's stroke) and the motor speed."""
        return self.sensors.sample(self.measured("sprung_acc"), self.measured("deflection"),
                                   self.measured("rocker_angle"), self.measured("motor_speed"), self.step_index)

    def road_ahead_m(self, ahead_s: float) -> float:
        """The road height ``ahead_s`` (>= 0) after now [m]: past the road's end the next
        lap's when it repeats (shifted as :meth:`advance` shifts it), else its last sample."""
        if not ahead_s >= 0.0:
            raise ValueError(f"ahead {ahead_s!r} s; allowed: >= 0")
        index = self._road_index + round(ahead_s / self.dt_s)
        last = len(self.zr) - 1
        if index <= last:
            return float(self.zr[index])
        if not self.repeat:
            return float(self.zr[-1])
        laps, index = divmod(index, last)
        return float(self.zr[index] + laps * (self.zr[-1] - self.zr[0]))

    def sensor_frames(self, plant_step: int, *, with_preview: bool = True) -> dict[str, dict[str, float | int]]:
        """The signals (DBC names) of the frames of one sample of the sensors, in the order
        they go on the bus: the RoadPreview (a rig with a preview, ``with_preview``), the
        AbsorberFrame and the SensorFrame."""
        r = self.read_sensors()
        step = plant_step & 0xFFFF
        ahead = {}
        if with_preview and self.preview_s > 0.0:
            height, clipped = self.sensors.road_height(self.road_ahead_m(self.preview_s))
            ahead = {"RoadPreview": {"RoadHeight": height, "Ahead": self.preview_s,
                                     "HeightClipped": int(clipped), "PlantStep": step}}
        return {**ahead, "AbsorberFrame": {"RockerAngle": r.rocker_angle_rad, "MotorSpeed": r.motor_speed_rad_s,
                                  "AngleClipped": int(r.angle_clipped), "SpeedClipped": int(r.speed_clipped),
                                  "PlantStep": step},
                "SensorFrame": {"Travel": r.travel_m, "SprungAcc": r.sprung_acc_mps2,
                                "AccClipped": int(r.acc_clipped), "TravelClipped": int(r.travel_clipped),
                                "SensorFault": 0, "PlantStep": step}}

    def status_signals(self, codec_counters: dict[str, int] | None = None) -> dict[str, float | int]:
        """ActuatorStatus signals (DBC names)."""
        act = self.actuator
        return {"Mode": int(act.mode), "FaultBits": int(self.ecu.fault_bits(dict(codec_counters or {}))),
                "AppliedDuty": act.duty, "MotorSpeed": self.measured("motor_speed"),
                "MotorCurrent": self.last_current_a, "DcVoltage": self.last_dc_voltage_v,
                "StorageSoc": act.soc}
