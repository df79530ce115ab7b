"""The one control step: sensor sample and status in, mode and duty out.

:meth:`ControlCore.step` is pure logic with the time passed in (``now_s``): the real-time
daemon calls it once per :class:`~controller.scheduler.Tick`, lockstep calls it once per
plant sensor frame, and :func:`run_offline` calls it in a plain loop; the three give the
same commands for the same inputs. No bus, no clock, no sleep in here.

Fail-safe (RELIABILITY.md) - every fault commands PASSIVE (duty 0) and sets its bit in
``CommandOut.faults`` (the ControllerFault signal of the command, which also makes the
firmware inhibit REGEN):

- SENSOR_INVALID: the sensor stream left VALID (E2E), or a frame is marked SensorFault,
  or carries a non-finite reading;
- SENSOR_TIMEOUT: no usable sensor frame for ``sensor_timeout_periods`` periods in a row
  (also from start, when none ever arrives): the fault is set in the N-th such period;
- OVERRUNS: the scheduler's overrun flag (N consecutive overruns);
- BUS_ERROR: an error frame seen this period; held ``bus_error_hold_periods``;
- ACTUATOR_STATUS_INVALID: ActuatorStatus stream not VALID, older than
  ``actuator_status_timeout_s``, or reporting over-current/over-voltage;
- anything the caller adds through ``StepInputs.extra_faults`` (e.g. CONFIG_ERROR).

After the estimator restarts (first sample, after a sensor fault, or after a gap between
usable samples longer than ``sensor_timeout_s``, which would be differentiated as a jump)
the core stays in PASSIVE for ``warmup_periods`` usable samples, so the law never acts on
filter transients. The duty is within [0, 1] whatever the input.

Every departure from RUN is logged with its reason (the fault bits, the estimator
restart and its gap, or the stop) and counted in :attr:`ControlCore.departures`, which
the daemon's stop line reports: the log is rate-limited, the counts are complete.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
from collections.abc import Iterable
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import numpy.typing as npt

from controller.config import ControllerConfig
from controller.estimator import Estimate, Estimator, RoadPreview, SensorSample
from controller.laws import Law
from controller.modes import ActuatorStatus, ModeManager
from controller.scheduler import PeriodStatsSnapshot
from protocols.errors import ConfigError
from protocols.ratelog import RateLimitedLog
from protocols.value_tables import ControllerFaultBits, ControllerState, Mode

if TYPE_CHECKING:
    from controller.damping import ActuatorModel
    from controller.observer import StateObserver
    from controller.plant_model import PlantModel

__all__ = ["COMMANDABLE_MODES", "CommandOut", "ControlCore", "Heartbeat", "StepInputs", "run_offline"]

logger = logging.getLogger(__name__)

#: Modes a command may carry (OPEN is the firmware's diagnostic mode, never requested).
COMMANDABLE_MODES = frozenset({Mode.PASSIVE, Mode.ENERGY, Mode.REGEN})
_NO_FAULT = ControllerFaultBits(0)
_SENSOR_FAULTS = ControllerFaultBits.SENSOR_INVALID | ControllerFaultBits.SENSOR_TIMEOUT
#: The RoadPreview's cycle in real time [s] (its DBC GenMsgCycleTime; tests/test_dbc.py).
PREVIEW_CYCLE_S = 0.002


#: Largest value of the heartbeat's 16-bit microsecond and 8-bit counter signals.
_U16_MAX, _U8_MAX = 0xFFFF, 0xFF


class StepInputs(NamedTuple):
    """What the core sees in one period (immutable; a named tuple, as :class:`CommandOut`:
    one of each is made every period, and a frozen dataclass costs 4x to create).

    Attributes
    ----------
    sample : SensorSample or None
        Latest decoded sensor frame; None when none has arrived yet.
    sensor_valid : bool
        Sensor stream state is VALID (E2E receive state machine).
    sensor_age_s : float
        Time since ``sample`` was received [s] (0 in lockstep).
    sensor_new : bool
        ``sample`` arrived since the previous step (False: the same one again).
    actuator : ActuatorStatus or None
        Latest decoded ActuatorStatus; None when none has arrived yet.
    actuator_valid : bool
        ActuatorStatus stream state is VALID.
    actuator_age_s : float
        Time since ``actuator`` was received [s].
    bus_error : bool
        An error frame was received since the previous step.
    overrun : bool
        The scheduler's overrun flag (``LoopScheduler.overrun_tripped``).
    extra_faults : ControllerFaultBits
        Faults the caller detected itself (e.g. CONFIG_ERROR).
    """

    sample: SensorSample | None
    sensor_valid: bool = True
    sensor_age_s: float = 0.0
    sensor_new: bool = True
    actuator: ActuatorStatus | None = None
    actuator_valid: bool = True
    actuator_age_s: float = 0.0
    bus_error: bool = False
    overrun: bool = False
    extra_faults: ControllerFaultBits = _NO_FAULT


class CommandOut(NamedTuple):
    """The command of one period (the ControllerCommand frame's content).

    Attributes
    ----------
    mode : Mode
        Requested mode.
    duty : float
        Duty in [0, 1].
    target_damping : float
        Damping the controller intends with this mode and duty, by its actuator model
        [N*s/m] (TargetDamping signal).
    faults : ControllerFaultBits
        Active controller faults (ControllerFault = ``bool(faults)``).
    state : ControllerState
        INIT, RUN, PASSIVE, FAULT or STOPPING.
    plant_step : int or None
        PlantStep of the sensor frame this command answers (lockstep pairing).
    """

    mode: Mode
    duty: float
    target_damping: float
    faults: ControllerFaultBits
    state: ControllerState = ControllerState.RUN
    plant_step: int | None = None


@dataclasses.dataclass(frozen=True)
class Heartbeat:
    """ControllerHeartbeat content: state, period error figures, overruns, faults.

    Attributes
    ----------
    state : ControllerState
        Controller state.
    period_error_p99_us, period_error_max_us : int
        Period error p99 and maximum over the stats window [us], saturated to 16 bits.
    overruns : int
        Overrun count since start, saturated to 255.
    fault_bits : int
        :class:`ControllerFaultBits` mask.
    """

    state: ControllerState
    period_error_p99_us: int
    period_error_max_us: int
    overruns: int
    fault_bits: int

    def signals(self) -> dict[str, int]:
        """The DBC signals of ControllerHeartbeat (header excluded) for the codec."""
        return {"State": self.state, "PeriodErrorP99Us": self.period_error_p99_us,
                "PeriodErrorMaxUs": self.period_error_max_us, "Overruns": self.overruns,
                "FaultBits": self.fault_bits}


def _us(seconds: float) -> int:
    if not math.isfinite(seconds):
        return _U16_MAX
    return min(_U16_MAX, max(0, round(seconds * 1e6)))


class ControlCore:
    """Estimator, law and mode manager behind the fail-safe rules (module docstring).

    Parameters
    ----------
    config : ControllerConfig
        Rates, thresholds, law and its parameters.
    actuator_model : controller.damping.ActuatorModel
        The controller's model of the absorber.

    Raises
    ------
    ConfigError
        The selected law's bounds do not fit the actuator's range (e.g. ``c_min`` above
        the highest damping the absorber can give).
    """

    def __init__(self, config: ControllerConfig, actuator_model: ActuatorModel,
                 plant_model: PlantModel | None = None) -> None:
        self.config = config
        self.period_s = config.period_s
        self.sensor_timeout_s = config.sensor_timeout_s
        self._actuator_timeout_s = config.actuator_status_timeout_s
        self.bus_error_hold_s = config.bus_error_hold_periods * self.period_s
        self.modes = ModeManager(config.modes, actuator_model)
        self.actuator_model = actuator_model
        c_range = self.modes.semi_active_range()
        harvest = actuator_model.damping_range(Mode.REGEN).max_n_s_per_m
        self.law = self._resolve_law(config.law, config.law_params(), config, c_range, plant_model, harvest)
        fallback = config.fallback_params()
        #: The law acting while the law's road preview does not cover its window (None: the
        #: law acts, the stretch not seen counting as flat road).
        self.fallback = None if fallback is None else self._resolve_law(
            config.preview_fallback, fallback, config, c_range, plant_model, harvest)
        est = config.estimator
        self.estimator = Estimator(est.sprung_velocity_corner_hz, est.relative_velocity_bandwidth_hz,
                                   motion_ratio_rad_per_m=actuator_model.motion_ratio,
                                   k_theta_rad_per_m=actuator_model.k_theta)
        self.observer = self._observer(config, plant_model) if config.needs_plant() else None
        #: The road ahead, for a law that takes it (None: the law takes no preview). No
        #: preview for the sensor timeout, or for three RoadPreview cycles, means none.
        self.preview = (RoadPreview(self.law.preview_periods, self.period_s,
                                    max(self.sensor_timeout_s, 3 * PREVIEW_CYCLE_S))
                        if self.law.preview_periods else None)
        self._now_s = 0.0
        self._log = RateLimitedLog(logger, interval_s=config.log_interval_s, clock=lambda: self._now_s)
        #: Departures from RUN since construction, by reason (``reset`` keeps them): a fault
        #: combination's name (``SENSOR_TIMEOUT|OVERRUNS``), ``estimator_restart`` or ``stop``.
        self.departures: collections.Counter[str] = collections.Counter()
        #: Periods each law acted since construction (``reset`` keeps them), with a fallback:
        #: the law's name, and the fallback's with `` (fallback)``.
        self.acted: collections.Counter[str] = collections.Counter()
        self.reset()

    @staticmethod
    def _resolve_law(name: str, law: Law, config: ControllerConfig, c_range: tuple[float, float],
                     plant: PlantModel | None, harvest_n_s_per_m: float) -> Law:
        """Law ``name``'s parameters ``law`` bound to the actuator's range and the plant."""
        try:
            law = law.with_range(*c_range, harvest_n_s_per_m)
            law.bounds()
        except ConfigError as exc:
            raise ConfigError(f"{exc.message} (actuator range [{c_range[0]:g}, {c_range[1]:g}] N*s/m)",
                              key=f"laws.{name}.{exc.key or 'c_min'}") from exc
        if law.needs_state:
            if plant is None:
                raise ConfigError(f"law {name!r} needs the controller's plant model; none was given",
                                  key="plant_model")
            try:
                law = law.with_plant(plant, sbds=config.sbds, rate_hz=config.rate_hz)
            except ConfigError as exc:
                raise ConfigError(exc.message, key=f"laws.{name}.{exc.key or 'r_force'}") from exc
        return law

    def _observer(self, config: ControllerConfig, plant: PlantModel | None) -> StateObserver:
        from controller.observer import MeasurementNoise, StateObserver  # lazy: scipy

        assert plant is not None  # _resolve_law has checked
        est = config.estimator
        # One observer for the law and its fallback, around the base damping of whichever
        # has one (lqr's; mpc has none): so the lqr fallback is the lqr law as measured.
        c_base = float(getattr(self.law, "c_base", getattr(self.fallback, "c_base", 0.0)))
        regimes = (0, 1, -1) if config.sbds else (0,)
        plants = {r: plant.linear(sbds=config.sbds, c_base_n_s_per_m=c_base, regime=r) for r in regimes}
        noise = MeasurementNoise(est.travel_noise_m, est.stroke_noise_m, est.absorber_velocity_noise_m_s,
                                 est.sprung_acc_noise_m_s2)
        #: The observer's force input is the damper force on top of its base damping.
        self._observer_c_base = c_base
        return StateObserver(plants, config.period_s, noise, stroke_m=plant.Mh,
                             road_velocity_psd_m2_per_s=est.road_velocity_psd_m2_per_s,
                             model_force_noise_n=est.model_force_noise_n)

    @classmethod
    def from_config(cls, config: ControllerConfig) -> ControlCore:
        """Build with the actuator model file the config names (and its plant model file,
        for a law that needs one).

        Raises
        ------
        ConfigError
            Bad actuator or plant model file, law bounds or law design.
        """
        from controller.damping import load_actuator_model  # lazy: another concern's module

        plant = None
        if config.needs_plant():
            from controller.plant_model import load_plant_model  # lazy: scipy

            plant = load_plant_model(config.plant_model_path())
        return cls(config, load_actuator_model(config.actuator_model_path()), plant)

    def reset(self) -> None:
        """Back to the start state: INIT, estimator cleared, no faults, not stopping."""
        self.estimator.reset()
        if self.observer is not None:
            self.observer.reset()
        self._reset_laws()
        self.forget_road_preview()
        self._v_abs_prev = 0.0
        self.modes.reset()
        self._start_s: float | None = None
        self._last_sample_s: float | None = None
        self._ever_valid = False
        self._ever_ran = False
        self._estimate: Estimate | None = None
        self._warm_samples = 0
        self._restart_estimator = True
        #: The gap that last restarted the estimator [s] (None: it restarted for a first
        #: sample or after a sensor fault).
        self._restart_gap_s: float | None = None
        self._bus_error_until_s = -math.inf
        self._stopping = False
        self.faults = _NO_FAULT
        self.state = ControllerState.INIT
        self.last_command = CommandOut(Mode.PASSIVE, 0.0, self.modes.passive_damping_n_s_per_m, _NO_FAULT,
                                       ControllerState.INIT)

    @property
    def acting(self) -> Law:
        """The law that acted last (or acts first): the law, or its fallback."""
        return self._acting

    def _reset_laws(self) -> None:
        """Forget what the laws carry between periods (mpc's plan); the next period that
        asks starts from the law (and hands over to the fallback at once if need be)."""
        self.law.reset()
        if self.fallback is not None:
            self.fallback.reset()
        self._acting = self.law

    def forget_road_preview(self) -> None:
        """Forget the road ahead seen so far (a new plant run: its road is another)."""
        if self.preview is not None:
            self.preview.reset()

    def stop(self) -> None:
        """Command PASSIVE from now on (SIGTERM/SIGINT path); state STOPPING."""
        self._stopping = True

    # -- the step ------------------------------------------------------------------------

    def step(self, inputs: StepInputs, now_s: float) -> CommandOut:
        """Compute the command of this period.

        Parameters
        ----------
        inputs : StepInputs
            Latest sample, statuses and flags.
        now_s : float
            Time of this step on the caller's clock [s] (tick time, or plant time in
            lockstep); must not decrease.

        Returns
        -------
        CommandOut
            Mode, duty in [0, 1], intended damping, faults and state.
        """
        self._now_s = now_s
        if self._start_s is None:
            self._start_s = now_s
        faults = ControllerFaultBits(inputs.extra_faults)
        if inputs.bus_error:
            self._bus_error_until_s = now_s + self.bus_error_hold_s
        if inputs.bus_error or now_s < self._bus_error_until_s:
            faults |= ControllerFaultBits.BUS_ERROR
        if inputs.overrun:
            faults |= ControllerFaultBits.OVERRUNS
        status = inputs.actuator
        if status is not None:
            fresh = inputs.actuator_valid and inputs.actuator_age_s <= self._actuator_timeout_s
            if not fresh or status.blocking_fault:
                faults |= ControllerFaultBits.ACTUATOR_STATUS_INVALID
            if not fresh:
                status = None  # never plan REGEN on a stale state of charge
        faults |= self._sensor_step(inputs, now_s)
        plant_step = inputs.sample.plant_step if inputs.sample is not None else None
        command = self._decide(faults, status, plant_step)
        self._log_transitions(command)
        self.faults, self.state, self.last_command = command.faults, command.state, command
        return command

    def _sensor_step(self, inputs: StepInputs, now_s: float) -> ControllerFaultBits:
        """Feed a usable sample to the estimator; return the sensor fault bits."""
        sample = inputs.sample
        faults = _NO_FAULT
        bad_frame = sample is not None and (sample.sensor_fault or not sample.is_finite())
        age_ok = math.isfinite(inputs.sensor_age_s) and inputs.sensor_age_s <= self.sensor_timeout_s
        usable = (sample is not None and inputs.sensor_valid and inputs.sensor_new and not bad_frame and age_ok)
        if usable and sample is not None:
            gap_s = None if self._last_sample_s is None else now_s - self._last_sample_s
            if self._restart_estimator or gap_s is None or not 0.0 < gap_s <= self.sensor_timeout_s:
                # A gap longer than the timeout would be differentiated as a jump.
                self._restart_gap_s = None if self._restart_estimator else gap_s
                self.estimator.reset()
                if self.observer is not None:
                    self.observer.reset()
                self._reset_laws()  # mpc's plan went with the state (asked at once without warm-up)
                self._warm_samples = 0
                self._restart_estimator = False
                gap_s = self.period_s
            est = self.estimator.update(sample, gap_s)
            if self.observer is not None and est.is_finite():
                est = est._replace(state=self._observe(sample, est.v_abs))
            if self.preview is not None:
                self._take_preview(sample, now_s - inputs.sensor_age_s)
            self._last_sample_s = now_s
            self._ever_valid = True
            if est.is_finite():
                self._estimate = est
                self._warm_samples += 1
            else:  # cannot happen for a finite sample; never act on it if it does
                faults |= ControllerFaultBits.SENSOR_INVALID
        elif bad_frame or (sample is not None and not inputs.sensor_valid and self._ever_valid):
            # INVALID after having been VALID; before the first VALID the stream is in
            # E2E INIT, which only the timeout below judges.
            faults |= ControllerFaultBits.SENSOR_INVALID
        if not usable:
            since = self._last_sample_s if self._last_sample_s is not None else self._start_s
            # The timeout-th period without a usable sample faults (half a period of slack
            # so float rounding of k * period cannot move it by one step).
            if since is None or now_s - since > self.sensor_timeout_s - 0.5 * self.period_s:
                faults |= ControllerFaultBits.SENSOR_TIMEOUT
        if faults & _SENSOR_FAULTS:
            self._estimate = None
            self._restart_estimator = True
        return faults

    def _take_preview(self, sample: SensorSample, sample_s: float) -> None:
        """Keep the road height this sample (taken at ``sample_s``) brought, if any."""
        preview = self.preview
        assert preview is not None
        if sample.road_height_ahead_m is None or sample.road_ahead_s is None:
            return
        preview.add(sample_s, sample.road_height_ahead_m, sample.road_ahead_s)
        wanted_s = preview.periods * self.period_s
        # (a sample a few after its preview's sees the road that much nearer: two cycles' slack)
        if sample.road_ahead_s < wanted_s - 2 * PREVIEW_CYCLE_S - 0.5 * self.period_s:
            self._log("preview_short", logging.WARNING, "the rig's road preview sees %.3f s ahead, the law "
                      "takes %.3f s: the rest counts as flat road", sample.road_ahead_s, wanted_s)

    def _with_road_ahead(self, est: Estimate) -> Estimate:
        """``est`` with the road ahead from now (every period, a new sample or not)."""
        assert self.preview is not None
        road = self.preview.velocities(self._now_s)
        if road is None and self.fallback is None:  # (with a fallback, the hand-over says so)
            self._log("preview_missing", logging.WARNING, "law %s takes %.3f s of road preview; %s: the law "
                      "acts with a flat road ahead", self.config.law, self.preview.periods * self.period_s,
                      self._no_preview_text())
        return est._replace(road_preview=road)

    def _no_preview_text(self) -> str:
        assert self.preview is not None
        return (f"no RoadPreview came for {1e3 * self.preview.timeout_s:.0f} ms (a rig without sbds-firmware "
                f"--preview-s?)")

    def _law_for(self, est: Estimate) -> Law:
        """The law that acts this period: the fallback while the preview does not cover the
        law's window (none yet, or only its far end after a gap), else the law; a law
        taking over starts from a fresh plan, and the hand-over is logged."""
        if self.fallback is None:
            return self.law
        assert self.preview is not None  # a fallback is only made for a law that takes a preview
        covered = est.road_preview is not None and self.preview.covers(self._now_s)
        law = self.law if covered else self.fallback
        if law is not self._acting:  # what it carried from before it last acted is stale
            law.reset()
            self._acting = law
            if law is self.fallback:  # a warning where none comes; a preview just begun is a rig's start
                self._log("preview_missing", logging.WARNING if est.road_preview is None else logging.INFO,
                          "law %s takes %.3f s of road preview; %s: law %s acts until a preview covers it",
                          self.config.law, self.preview.periods * self.period_s,
                          self._no_preview_text() if est.road_preview is None else "it does not cover that yet",
                          self.config.preview_fallback)
            else:
                self._log("preview_back", logging.INFO, "the road preview covers the next %.3f s: law %s acts",
                          self.preview.periods * self.period_s, self.config.law)
        self.acted[self.config.law if covered else f"{self.config.preview_fallback} (fallback)"] += 1
        return law

    def _observe(self, sample: SensorSample, v_abs: float) -> npt.NDArray[np.float64] | None:
        """Feed the observer this sample and the damper force of the last command.

        The force over the period that ends now is the last command's at the velocity
        it started from and at the one now (their mean); the accelerometer sees the one
        now. Both on top of the observer's base damping. With the SBDS fitted a sample
        without its AbsorberFrame gives no state (None) and restarts the observer: travel
        and acceleration alone cannot tell an end-stop contact (tests/test_observer.py).
        """
        last = self.last_command
        model = self.actuator_model
        c_base = self._observer_c_base

        def force(v: float) -> float:
            return (model.damping_n_s_per_m(last.duty, last.mode, v) - c_base) * v

        now = force(v_abs)
        held = 0.5 * (force(self._v_abs_prev) + now)
        self._v_abs_prev = v_abs
        full = sample.rocker_angle_rad is not None and sample.motor_speed_rad_s is not None
        assert self.observer is not None
        if self.config.sbds and not full:
            self.observer.reset()
            return None
        return self.observer.update(
            sample.x_rel, sample.a_s, now, held,
            stroke_m=sample.rocker_angle_rad / model.k_theta if full else None,  # type: ignore[operator]
            absorber_velocity_m_s=v_abs if full else None)

    def _decide(self, faults: ControllerFaultBits, status: ActuatorStatus | None, plant_step: int | None) -> CommandOut:
        warming = self._estimate is None or self._warm_samples <= self.config.warmup_periods
        if self._stopping or faults or warming or self._estimate is None:
            # A NaN target makes the manager answer PASSIVE with duty 0. The law is not
            # asked: what it carries between periods (mpc's plan) would go stale.
            self._reset_laws()
            decision = self.modes.decide(math.nan, fault_active=bool(faults) or self._stopping, status=status)
            if self._stopping:
                state = ControllerState.STOPPING
            elif faults:
                state = ControllerState.FAULT
            else:
                state = ControllerState.PASSIVE if self._ever_ran else ControllerState.INIT
        else:
            est = self._estimate if self.preview is None else self._with_road_ahead(self._estimate)
            target = self._law_for(est).target_damping(est)
            decision = self.modes.decide(target, fault_active=False, status=status,
                                         velocity_m_s=self._estimate.v_abs)
            state = ControllerState.RUN
            self._ever_ran = True
        mode, duty, damping = decision.mode, decision.duty, decision.damping_n_s_per_m
        # Last line: whatever went wrong above, never send a duty outside [0, 1] or NaN.
        if not (math.isfinite(duty) and math.isfinite(damping)) or mode not in COMMANDABLE_MODES:
            mode, duty, damping = Mode.PASSIVE, 0.0, self.modes.passive_damping_n_s_per_m
        duty = min(1.0, max(0.0, duty))
        return CommandOut(mode, duty, damping, faults, state, plant_step)

    def _log_transitions(self, command: CommandOut) -> None:
        raised = command.faults & ~self.faults
        if raised:
            self._log(f"fault:{int(raised)}", logging.WARNING, "controller fault %s -> PASSIVE", raised)
        if command.state is self.state:
            return
        if self.state is not ControllerState.RUN:
            self._log(f"state:{command.state.name}", logging.INFO, "controller state %s -> %s",
                      self.state.name, command.state.name)
            return
        reason, detail = self._departure(command)
        self.departures[reason] += 1
        self._log(f"state:{command.state.name}:{reason}", logging.INFO, "controller state RUN -> %s: %s",
                  command.state.name, detail)

    def _departure(self, command: CommandOut) -> tuple[str, str]:
        """Why ``command`` leaves RUN: a short key (:attr:`departures`) and a log text."""
        if command.state is ControllerState.STOPPING:
            return "stop", "stop requested"
        if command.faults:
            name = ControllerFaultBits(command.faults).name or str(int(command.faults))
            return name, f"fault {name}"
        gap = self._restart_gap_s
        since = f"{gap * 1e3:.1f} ms without a usable sample" if gap is not None else "a sensor fault"
        return "estimator_restart", (f"estimator restart after {since} (sensor timeout "
                                     f"{self.sensor_timeout_s * 1e3:g} ms); warm-up of "
                                     f"{self.config.warmup_periods} samples")

    # -- health ----------------------------------------------------------------------------

    def heartbeat(self, stats: PeriodStatsSnapshot | None = None) -> Heartbeat:
        """ControllerHeartbeat content now (period figures zero without ``stats``, as in
        lockstep, where there is no loop of our own)."""
        p99 = _us(stats.p99_s) if stats else 0
        worst = _us(stats.max_s) if stats else 0
        overruns = min(_U8_MAX, stats.overruns) if stats else 0
        return Heartbeat(self.state, p99, worst, overruns, int(self.faults))


def run_offline(core: ControlCore, samples: Iterable[SensorSample | StepInputs], *,
                start_s: float = 0.0) -> list[CommandOut]:
    """Step ``core`` over ``samples`` at its period, in one process (no bus).

    The reference for the closed CAN loop: the lockstep run over the bus must give the
    same commands (within the DBC's quantisation) as this loop over the same samples.

    Parameters
    ----------
    core : ControlCore
        The core (not reset here: call ``core.reset()`` for a fresh run).
    samples : iterable of SensorSample or StepInputs
        One item per period; a bare sample counts as valid, new and fresh.
    start_s : float
        Time of the first step [s].

    Returns
    -------
    list of CommandOut
        One command per item.
    """
    out: list[CommandOut] = []
    for k, item in enumerate(samples):
        inputs = item if isinstance(item, StepInputs) else StepInputs(item)
        out.append(core.step(inputs, start_s + k * core.period_s))
    return out
