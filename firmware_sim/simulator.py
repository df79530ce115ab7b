"""The simulated rig as one object, free of any bus: plant + actuator + sensors + ECU.

``FirmwareSim`` is what the ``sbds-firmware`` process drives over CAN; tests and the
one-process reference run drive the very same object directly, so a closed loop over CAN
and the same loop in one process differ only by what crosses the bus.

Co-simulation per plant step (1e-4 s): the absorber's relative velocity goes to the
actuator circuit, whose force (held over the step) goes back into the plant. The plant's
own damper is set to zero: all damping comes from the circuit (friction c0 included); the
rotor inertia stays in the plant as the inerter mr.
"""

from __future__ import annotations

import dataclasses
import operator
from collections.abc import Mapping

import numpy as np

from firmware_sim.actuator.circuit import Actuator
from firmware_sim.actuator.datasheet import Datasheet, load_datasheet
from firmware_sim.ecu import ActuatorEcu
from firmware_sim.physics.parameters import SuspensionParameters, load_parameters
from firmware_sim.physics.timedomain import DEFAULT_DT_S, Plant
from firmware_sim.sensors import Reading, Sensors

#: Channels logged at every plant step (the DAQ's view of the rig).
LOG_CHANNELS = ("t_s", "zr_m", "sprung_acc", "deflection", "dynamic_load", "inertial_acc", "inertial_force",
                "absorber_force", "sbds_deformation", "v_rel", "mode", "duty", "current_a", "soc")


@dataclasses.dataclass
class StepLog:
    """Per-step channels of a run, grown in chunks (bounded by ``max_samples``)."""

    max_samples: int = 50_000_000
    _chunks: list[np.ndarray] = dataclasses.field(default_factory=list)
    _rows: list[tuple[float, ...]] = dataclasses.field(default_factory=list)

    def append(self, row: tuple[float, ...]) -> None:
        self._rows.append(row)
        if len(self._rows) >= 65536:
            self.flush()

    def flush(self) -> None:
        if self._rows:
            self._chunks.append(np.asarray(self._rows, dtype=float))
            self._rows = []
            total = sum(len(c) for c in self._chunks)
            while total > self.max_samples and self._chunks:
                total -= len(self._chunks.pop(0))

    def arrays(self) -> dict[str, np.ndarray]:
        self.flush()
        data = np.concatenate(self._chunks) if self._chunks else np.zeros((0, len(LOG_CHANNELS)))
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
        Initial storage state of charge.
    log : bool
        Keep per-step channels (:attr:`log`).
    ecu_clock : callable, optional
        The ECU watchdog's wall clock.
    """

    def __init__(self, zr_m: np.ndarray, *, params: SuspensionParameters | None = None,
                 configuration: str = "sbds", datasheet: Datasheet | None = None, dt_s: float = DEFAULT_DT_S,
                 repeat: bool = True, sensors: Sensors | None = None, soc0: float = 0.5, log: bool = True,
                 ecu_clock=None, command_timeout_s: float | None = None, sprung_fixed: bool = False,
                 torsion_bar: bool = True) -> None:
        self.params = params or load_parameters()
        self.dt_s = dt_s
        self.actuator = Actuator(datasheet or load_datasheet(), soc=soc0)
        kwargs = {} if command_timeout_s is None else {"command_timeout_s": command_timeout_s}
        self.ecu = ActuatorEcu(self.actuator, **kwargs, **({"clock": ecu_clock} if ecu_clock else {}))
        self.sensors = sensors or Sensors()
        self._keep_log = log
        self.load_road(zr_m, configuration=configuration, sprung_fixed=sprung_fixed, torsion_bar=torsion_bar,
                       repeat=repeat)

    def load_road(self, zr_m: np.ndarray, *, configuration: str | None = None, sprung_fixed: bool | None = None,
                  torsion_bar: bool | None = None, repeat: bool | None = None) -> None:
        """Rebuild the plant for a rig set-up and a new road, at rest on the road's first sample.

        The actuator (mode, duty, storage), the ECU (latch, counters) and the sensors carry
        on, as on the rig where the exciter is reprogrammed between tests while the actuator
        firmware keeps running. The step count and the log start again. None keeps a setting.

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
        self.log = StepLog() if self._keep_log else None
        self._upper, self._lower = self.plant.net.absorber
        nodes = self.plant.net.nodes
        # Velocity rows of the absorber's ends (a clamped end, the rig frame, reads zero).
        self._sel = np.zeros(2 * len(nodes))
        for node, sign in ((self._upper, 1.0), (self._lower, -1.0)):
            if node in nodes:
                self._sel[len(nodes) + nodes.index(node)] = sign
        #: Blocks :meth:`advance` stepped as one :class:`FeedbackBlock`, and those a contact
        #: change inside sent back to stepping one by one.
        self.blocks_fused = self.blocks_stepped = 0
        self._out_names = self.plant.outputs
        self.last_current_a = 0.0
        self.last_dc_voltage_v = 0.0
        self.finished = False

    def rest(self) -> None:
        """Bring the plant to rest where the road now stands (the drive stopped); the log stays."""
        self.plant.reset(self.plant.zr)
        self.last_current_a = 0.0
        self.last_dc_voltage_v = 0.0

    @property
    def time_s(self) -> float:
        return self.step_index * self.dt_s

    def advance(self, n_steps: int) -> None:
        """Advance the plant and actuator ``n_steps`` steps (the road wraps if ``repeat``)."""
        plant, act, dt = self.plant, self.actuator, self.dt_s
        sel = self._sel
        if self.log is None and (self._block_loop(n_steps, sel) or self._hot_loop(n_steps, sel)):
            return
        for _ in range(n_steps):
            nxt = self._road_index + 1
            if nxt >= len(self.zr):
                if not self.repeat:
                    self.finished = True
                    return
                nxt = 0
                # Restart the road from where the plant stands: keep continuity. In place:
                # a new array per wrap fragmented the heap (firmware RSS grew ~30 KiB/s).
                self.zr += self.zr[-1] - self.zr[0]
            v_rel = float(sel @ plant.x)
            if self.log is None:
                force, self.last_current_a, self.last_dc_voltage_v = act.step_force(v_rel, dt)
                plant.step(self.zr[nxt], force_n=force, cs=0.0)
                self._road_index = nxt
                self.step_index += 1
                continue
            out = act.step(v_rel, dt)
            plant.step(self.zr[nxt], force_n=out.force_n, cs=0.0)
            self._road_index = nxt
            self.step_index += 1
            self.last_current_a = out.current_a
            self.last_dc_voltage_v = out.dc_link_voltage_v
            if self.log is not None:
                y = plant.outputs_now()
                self.log.append((self.time_s, plant.zr, y["sprung_acc"], y["deflection"], y["dynamic_load"],
                                 y["inertial_acc"], y["inertial_force"], out.force_n + y["inertial_force"],
                                 y.get("sbds_deformation", 0.0), v_rel, float(out.mode), out.duty,
                                 out.current_a, out.soc))

    def _block_loop(self, n_steps: int, sel: np.ndarray) -> bool:
        """:meth:`_hot_loop` as one :class:`~firmware_sim.physics.timedomain.FeedbackBlock`.

        The plant part of ``n_steps`` steps is linear maps built once per regime; what is
        left per step is the circuit's scalar algebra (the same as in :meth:`_hot_loop`)
        and the forces' effect on the velocities still to come. False (nothing done)
        where :meth:`_hot_loop` would decline, and when the contact regime changes
        inside the block (then :meth:`_hot_loop` redoes it step by step, locating the
        contact).
        """
        plant, act = self.plant, self.actuator
        consts = act.hot_loop_constants()
        start = self._road_index
        end = start + n_steps
        if consts is None or end >= len(self.zr):
            return False
        kem, drop, gain, kforce, c0, rm = consts
        regime = plant.regime
        block = plant.feedback_block(regime, n_steps, sel)
        z_next = self.zr[start + 1:end + 1]
        q = block.stacked(plant.x, plant.zr, z_next)
        ns = len(plant.x)
        v_free = (block.free_v @ q).tolist()
        forces: list[float] = []
        # Sums over the block for the circuit's energy ledger, with |drive| factored out
        # (i = |drive| gain, link = |drive| (1 - Rm gain)): the terms of _hot_loop.
        s_emf = s_fric = s_sq = s_abs = 0.0
        drive = v = 0.0
        for k in range(n_steps):
            v = v_free[k] + sum(map(operator.mul, block.taps[k], forces))
            e = kem * v
            drive = e - 0.5 * (abs(e + drop) - abs(e - drop))
            ad = abs(drive)
            s_emf += abs(v) * ad
            s_fric += v * v
            s_sq += ad * ad
            s_abs += ad
            forces.append(kforce * drive + c0 * v)
        q[block.force_columns] = forces
        out = block.out @ q
        if plant.end_stops:
            d = out[ns:].tolist()
            stroke = plant.stroke_m
            if regime == 0:
                inside = -stroke <= min(d) and max(d) <= stroke
            else:
                inside = min(d) > stroke if regime > 0 else max(d) < -stroke
            if not inside:
                self.blocks_stepped += 1
                return False
        i = abs(drive) * gain
        link = abs(drive) - rm * i
        act.book_hot_loop(emf_vas=kem * gain * s_emf, friction_w=c0 * s_fric, copper_w=rm * gain * gain * s_sq,
                          diodes_w=drop * gain * s_abs, load_w=(1.0 - rm * gain) * gain * s_sq, dt_s=self.dt_s,
                          current_a=i, link_v=link)
        zr_before = float(z_next[-2]) if n_steps > 1 else plant.zr
        plant.x, plant.zr = out[:ns].copy(), float(z_next[-1])
        plant.vr = (plant.zr - zr_before) / self.dt_s
        plant.force_n = forces[-1]
        plant.cs = 0.0
        plant.steps += n_steps
        self._road_index = end
        self.step_index += n_steps
        self.last_current_a, self.last_dc_voltage_v = i, link
        self.blocks_fused += 1
        return True

    def _hot_loop(self, n_steps: int, sel: np.ndarray) -> bool:
        """:meth:`advance` without a log, fused: the same arithmetic as ``Actuator.step`` +
        ``Plant.step`` per step, with no calls or objects in the loop (the real-time
        firmware spends most of its CPU here). False (nothing done) where the actuator
        needs its own step (REGEN, switching model) or the road ends or wraps within the
        block; an end-stop regime change within a step goes through the plant's own
        contact location.
        """
        plant, act, dt = self.plant, self.actuator, self.dt_s
        consts = act.hot_loop_constants()
        end = self._road_index + n_steps
        if consts is None or end >= len(self.zr):
            return False
        kem, drop, gain, kforce, c0, rm = consts
        sys_ = plant.system(plant.regime, 0.0)
        phi, g, g1 = sys_.Phi, sys_.G, sys_.G1
        zr = self.zr
        x = plant.x
        zr_now = plant.zr
        regime = plant.regime
        emf = fric = copper = diodes = load = 0.0
        i = link = force = vr = 0.0
        for k in range(self._road_index + 1, end + 1):
            v = float(sel @ x)
            e = kem * v
            drive = e - 0.5 * (abs(e + drop) - abs(e - drop))
            i = abs(drive) * gain
            link = abs(drive) - rm * i
            force = kforce * drive + c0 * v
            emf += kem * abs(v) * i
            fric += c0 * v * v
            copper += rm * i * i
            diodes += drop * i
            load += link * i
            z_next = float(zr[k])
            dz = z_next - zr_now
            vr = dz / dt
            u = np.array((zr_now, vr, force, 1.0))
            x_new = phi @ x + g @ u + g1 * dz
            new = plant.contact(x_new, regime)
            if new != regime:
                x_new, new, _ = plant.contact_step(x, u, regime, sys_.cs, x_new)
                regime = new
                sys_ = plant.system(regime, 0.0)
                phi, g, g1 = sys_.Phi, sys_.G, sys_.G1
            x = x_new
            zr_now = z_next
        plant.x, plant.zr, plant.vr, plant.force_n = x, zr_now, vr, force
        plant.cs, plant.regime = sys_.cs, regime
        plant.steps += n_steps
        act.book_hot_loop(emf_vas=emf, friction_w=fric, copper_w=copper, diodes_w=diodes, load_w=load, dt_s=dt,
                          current_a=i, link_v=link)
        self._road_index = end
        self.step_index += n_steps
        self.last_current_a, self.last_dc_voltage_v = i, link
        return True

    def absorber_stroke(self) -> float:
        """Stroke of the absorber's ends from static equilibrium (upper minus lower) [m]."""
        nodes = self.plant.net.nodes
        z = {nd: self.plant.node(nd, 0) for nd in (self._upper, self._lower) if nd in nodes}
        return z.get(self._upper, 0.0) - z.get(self._lower, 0.0)

    def absorber_velocity(self) -> float:
        """Relative velocity of the absorber's ends (upper minus lower) [m/s]."""
        nodes = self.plant.net.nodes
        v = {nd: self.plant.node(nd, 1) for nd in (self._upper, self._lower) if nd in nodes}
        return v.get(self._upper, 0.0) - v.get(self._lower, 0.0)

    def outputs(self) -> Mapping[str, float]:
        """True plant outputs at the present state."""
        return self.plant.outputs_now()

    def read_sensors(self) -> Reading:
        """Sample the sensors now: sprung mass acceleration, suspension travel zs - zu, the
        rocker angle (k_theta times the absorber's stroke) and the motor speed."""
        y = self.plant.outputs_now()
        ds = self.actuator.datasheet
        return self.sensors.sample(y["sprung_acc"], y["deflection"], ds.k_theta * self.absorber_stroke(),
                                   ds.motion_ratio * self.absorber_velocity(), self.step_index)

    def sensor_frames(self, plant_step: int) -> dict[str, dict[str, float | int]]:
        """The signals (DBC names) of the AbsorberFrame and the SensorFrame of one sample of
        the sensors, in the order they go on the bus."""
        r = self.read_sensors()
        step = plant_step & 0xFFFF
        return {"AbsorberFrame": {"RockerAngle": r.rocker_angle_rad, "MotorSpeed": r.motor_speed_rad_s,
                                  "AngleClipped": int(r.angle_clipped), "SpeedClipped": int(r.speed_clipped),
                                  "PlantStep": step},
                "SensorFrame": {"Travel": r.travel_m, "SprungAcc": r.sprung_acc_mps2,
                                "AccClipped": int(r.acc_clipped), "TravelClipped": int(r.travel_clipped),
                                "SensorFault": 0, "PlantStep": step}}

    def status_signals(self, codec_counters: Mapping[str, int] | None = None) -> dict[str, float | int]:
        """ActuatorStatus signals (DBC names)."""
        act = self.actuator
        v_rel = self.absorber_velocity()
        return {"Mode": int(act.mode), "FaultBits": int(self.ecu.fault_bits(dict(codec_counters or {}))),
                "AppliedDuty": act.duty, "MotorSpeed": act.datasheet.motion_ratio * v_rel,
                "MotorCurrent": self.last_current_a, "DcVoltage": self.last_dc_voltage_v,
                "StorageSoc": act.soc}
