"""The duty sweep: damping coefficient against PWM duty (eq. 31) measured on the rig, against the
controller's own model of the absorber (``controller.damping``, eqs. 30-31)."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar

import numpy as np

from bench import plots
from bench.document import Block, num, signed_pct
from bench.procedures.base import Drive, DutySegment, Procedure, SectionInput, json_number
from bench.testdata import FloatArray, TestData
from controller.damping import ActuatorModel, load_actuator_model
from firmware_sim.physics.parameters import SuspensionParameters
from firmware_sim.physics.roads import sine_profile
from protocols.errors import RecordError
from protocols.rig_wire import RigSetup, SprungMass
from protocols.value_tables import Mode
from runtime.config import bounded


@dataclasses.dataclass(frozen=True)
class DutySweepResult:
    """Damping coefficient against duty: measured (in-phase force over velocity) and model.

    Attributes
    ----------
    duty : ndarray
    measured_n_s_per_m, model_n_s_per_m : ndarray
        Measured on the rig, and ``controller.damping`` (eqs. 30-31).
    error_pct : ndarray
        ``100 (measured / model - 1)``: delivered against commanded (the controller
        commands the model's damping at each duty and makes up for the diode drops).
    velocity_amplitude_mps : ndarray
        Measured absorber velocity amplitude per point.
    mode : str
        Actuator mode of the sweep.
    reach_n_s_per_m : ndarray
        What duty 1 gives at the stretch's recorded velocity by the controller's model with
        the diode drops (velocity-squared weighted, as the in-phase force is): a command
        above it is beyond the absorber at that speed, whatever the duty.
    """

    duty: FloatArray
    measured_n_s_per_m: FloatArray
    model_n_s_per_m: FloatArray
    error_pct: FloatArray
    velocity_amplitude_mps: FloatArray
    mode: str = "ENERGY"
    reach_n_s_per_m: FloatArray = dataclasses.field(default_factory=lambda: np.zeros(0))

    @property
    def within_reach(self) -> np.ndarray:
        """Points whose command the absorber can give at their speed."""
        return self.model_n_s_per_m <= self.reach_n_s_per_m

    def json_fields(self) -> dict[str, Any]:
        """This result as ``results.json`` fields."""
        return {"duty_sweep": {"duty": [json_number(x) for x in self.duty],
                               "measured_n_s_per_m": [json_number(x) for x in self.measured_n_s_per_m],
                               "model_n_s_per_m": [json_number(x) for x in self.model_n_s_per_m],
                               "error_pct": [json_number(x) for x in self.error_pct], "mode": self.mode,
                               "reach_n_s_per_m": [json_number(x) for x in self.reach_n_s_per_m]}}


def _duty_segments(test: TestData, settle_s: float) -> list[tuple[float, float, float]]:
    """(analyse_from_s, t_end_s, duty) of each constant-duty stretch."""
    sched = test.meta.get("duty_schedule")
    if sched:
        return [(float(s[3]), float(s[1]), float(s[2])) for s in sched]
    if "duty" in test.channels:
        d = test.channel("duty")
        runs = np.flatnonzero(np.diff(d) != 0) + 1
        edges = np.concatenate([[0], runs, [len(d)]])
        hold = float(test.meta.get("settle_s_per_point", 0.0))
        return [(max(a / test.rate_hz + hold, settle_s), b / test.rate_hz, float(d[a]))
                for a, b in zip(edges[:-1], edges[1:]) if b / test.rate_hz > settle_s]
    duty = test.meta.get("duty")
    if isinstance(duty, (int, float)):
        return [(settle_s, test.duration_s, float(duty))]
    raise RecordError(f"{test.name}: no duty schedule (meta duty_schedule), duty channel or meta duty")


def duty_sweep(test: TestData, model: ActuatorModel | None = None, settle_s: float | None = None
               ) -> DutySweepResult:
    """Damping per duty: in-phase absorber force over velocity, against the controller's model.

    Per stretch, least squares on ``F = c v + m dv/dt + F0``: over whole cycles of a sine
    the inertial and offset terms are orthogonal to v, so ``c`` is the in-phase force's
    fundamental over the velocity amplitude (the describing function of a dead zone
    included).

    Duty information, first found: ``meta['duty_schedule']`` (rows ``(t_start_s, t_end_s,
    duty, analyse_from_s)``, as :meth:`DutySweep.meta` records them), a ``duty`` channel
    (each constant stretch, skipping ``meta['settle_s_per_point']`` after each change), or
    one scalar ``meta['duty']`` for the whole record after settling. The mode is
    ``meta['mode']`` (a Mode name; default ENERGY).

    Raises
    ------
    RecordError
        Missing ``absorber_velocity``/``absorber_force``, duty information, or an unknown mode.
    """
    m = model or load_actuator_model()
    s0 = test.settle_s() if settle_s is None else settle_s
    v_all, f_all = test.channel("absorber_velocity"), test.channel("absorber_force")
    dvdt = np.gradient(v_all, 1.0 / test.rate_hz)
    mode_name = str(test.meta.get("mode", "ENERGY"))
    if mode_name not in Mode.__members__:
        raise RecordError(f"{test.name}: meta mode {mode_name!r} unknown; allowed: {', '.join(Mode.__members__)}")
    mode = Mode[mode_name]
    duties, measured, amp, reach = [], [], [], []
    share = np.vectorize(m.delivery, otypes=[float])
    top = m.damping_range(mode)
    for t0, t1, duty in _duty_segments(test, s0):
        sl = slice(int(round(t0 * test.rate_hz)), min(int(round(t1 * test.rate_hz)), test.n_samples))
        v, fc, a = v_all[sl], f_all[sl], dvdt[sl]
        ok = np.isfinite(v) & np.isfinite(fc) & np.isfinite(a)
        if ok.sum() < 10:
            continue
        basis = np.column_stack([v[ok], a[ok], np.ones(int(ok.sum()))])
        coef, *_ = np.linalg.lstsq(basis, fc[ok], rcond=None)
        duties.append(duty)
        measured.append(float(coef[0]))
        amp.append(float(np.sqrt(2.0 * np.mean(v[ok] ** 2))))
        sq = v[ok] ** 2
        reach.append(m.c0 + (top.max_n_s_per_m - m.c0) * float(np.sum(share(v[ok]) * sq) / np.sum(sq)))
    d = np.asarray(duties)
    model_c = np.asarray(m.damping_n_s_per_m(d, mode), dtype=float)
    meas = np.asarray(measured)
    return DutySweepResult(d, meas, model_c, 100.0 * (meas / model_c - 1.0), np.asarray(amp), mode.name,
                           np.asarray(reach))


@dataclasses.dataclass(frozen=True)
class DutySweep(Procedure):
    """Damping coefficient against PWM duty (eq. 31), measured on the rig.

    Sprung mass fixed and torsion bar disconnected, the wheel is driven with a sine of
    velocity amplitude ``velocity_amplitude_mps``; the controller holds each duty of a
    uniform grid over 0..1 for ``settle_cycles + cycles`` cycles (the schedule is
    :attr:`Drive.duty_schedule`); the analysis takes the in-phase force over velocity of
    the last ``cycles`` of each stretch.

    Attributes
    ----------
    points : int
        Duties on the uniform grid over [0, 1] (assumed: 11, steps of 0.1).
    velocity_amplitude_mps : float
        Sine velocity amplitude at the wheel [m/s] (assumed: 0.2, as ``sbds-theory duty-sweep``).
    frequency_hz : float
        Sine frequency [Hz] (assumed: 2, as ``sbds-theory duty-sweep``).
    cycles : int
        Cycles analysed per duty (assumed: 4).
    settle_cycles : int
        Cycles discarded after each duty change (assumed: 2; the rig's slowest mode with
        the sprung mass fixed decays in about 0.4 s).
    ramp_cycles : float
        Raised-cosine ramp-in of the sine [cycles] (assumed: 2).
    """

    name: ClassVar[str] = "duty_sweep"
    default_configurations: ClassVar[tuple[str, ...]] = ("sbds",)

    points: int = bounded(11, lo=2, hi=1001, doc="assumed")
    velocity_amplitude_mps: float = bounded(0.2, lo=0.0, hi=2.0, lo_open=True, unit="m/s", doc="assumed")
    frequency_hz: float = bounded(2.0, lo=0.0, hi=50.0, lo_open=True, unit="Hz", doc="assumed")
    cycles: int = bounded(4, lo=1, hi=1000, doc="assumed")
    settle_cycles: int = bounded(2, lo=0, hi=1000, doc="assumed")
    ramp_cycles: float = bounded(2.0, lo=0.0, hi=20.0, unit="cycles", doc="assumed")

    @property
    def duties(self) -> FloatArray:
        """The duty grid, ``points`` values from 0 to 1."""
        return np.linspace(0.0, 1.0, self.points)

    @property
    def amplitude_m(self) -> float:
        """Displacement amplitude at the wheel giving the velocity amplitude [m]."""
        return self.velocity_amplitude_mps / (2.0 * math.pi * self.frequency_hz)

    def schedule(self) -> tuple[DutySegment, ...]:
        """Stretches of constant duty, one per grid point, after the ramp-in."""
        period = 1.0 / self.frequency_hz
        seg_s = (self.settle_cycles + self.cycles) * period
        t0 = self.ramp_cycles * period
        return tuple(DutySegment(t0 + i * seg_s, t0 + (i + 1) * seg_s, float(d),
                                 t0 + i * seg_s + self.settle_cycles * period)
                     for i, d in enumerate(self.duties))

    def meta(self) -> dict[str, Any]:
        out = super().meta()
        out["amplitude_m"] = self.amplitude_m
        out["duty"] = self.duties.tolist()
        out["duty_schedule"] = [dataclasses.astuple(s) for s in self.schedule()]
        return out

    def _drive(self, params: SuspensionParameters, configuration: str, rate_hz: float) -> Drive:
        sched = self.schedule()
        prof = sine_profile(self.amplitude_m, self.frequency_hz, sched[-1].t_end_s + 1.0 / rate_hz, rate_hz,
                            self.ramp_cycles)
        rig = RigSetup(sbds=configuration == "sbds", sprung=SprungMass.FIXED, torsion_bar=False)
        return Drive(np.array(prof.zr_m), rate_hz, rig, sched[0].analyse_from_s, duty_schedule=sched,
                     source=prof.source)

    @classmethod
    def _measure(cls, test: TestData, params: SuspensionParameters, settle_s: float,
                 notes: list[str]) -> DutySweepResult:
        return duty_sweep(test, None, settle_s)

    @classmethod
    def report_section(cls, section: SectionInput) -> list[Block]:
        sweeps = [a for a in section.analyses if len(a.result.duty)]
        if not sweeps:
            return []
        blocks = [Block("h2", "Damping against duty"),
                  Block("p", "Measured: in-phase absorber force over velocity per duty (least squares on "
                             "F = c v + m dv/dt + F0). Commanded: the controller's model at that duty "
                             "(controller/damping.py, eq. 31), which the controller delivers by making up for the "
                             "rectifier's diode drops at the absorber velocity it is told. Reach: what duty 1 gives "
                             "at the stretch's speed (diode drops included); a command above it is beyond the "
                             "absorber whatever the duty.")]
        for a in sweeps:
            ds: DutySweepResult = a.result
            rows = tuple((num(d, 3), num(m), num(c), signed_pct(e), num(v, 3), num(r), "yes" if c <= r else "no")
                         for d, m, c, e, v, r in zip(ds.duty, ds.measured_n_s_per_m, ds.model_n_s_per_m,
                                                     ds.error_pct, ds.velocity_amplitude_mps, ds.reach_n_s_per_m))
            path = plots.xy(section.fig_dir / f"duty_{a.name}.png",
                            {"measured": (ds.duty, ds.measured_n_s_per_m / 1e3),
                             "model (eq. 31)": (ds.duty, ds.model_n_s_per_m / 1e3)},
                            title=f"damping against duty, {a.name} ({ds.mode})", xlabel="duty [-]",
                            ylabel="damping [kN*s/m]", styles={"measured": "o", "model (eq. 31)": "-"})
            blocks += [Block("h3", a.name),
                       Block("table", header=("duty", "measured [N*s/m]", "commanded [N*s/m]", "error %",
                                              "velocity amplitude [m/s]", "reach [N*s/m]", "within reach"),
                             rows=rows),
                       Block("img", f"{a.name}: damping against duty, measured against model", path=path)]
        return blocks


__all__ = ["DutySweep", "DutySweepResult", "duty_sweep"]
