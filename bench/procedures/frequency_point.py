"""Frequency points: a sine at one frequency through the whole suspension, its steady-state
amplitudes against the theory curves ``|H(f)| V`` (with the probability method where the SBDS
stroke is exceeded)."""

from __future__ import annotations

import dataclasses
import math
import types
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np

from bench import plots
from bench.document import Block, change_pct, num, pairs, signed_pct
from bench.procedures.base import Drive, Procedure, SectionInput, derived_settle_s, json_number, sine_duration_s
from bench.signals import OUTPUTS, analysed_cycles, error_pct, fundamental, output, start_index
from bench.testdata import TestData
from firmware_sim.physics import frequency as fr
from firmware_sim.physics.network import build_network
from firmware_sim.physics.parameters import SuspensionParameters, load_parameters
from firmware_sim.physics.roads import sine_profile
from protocols.errors import RecordError
from protocols.rig_wire import RigSetup
from runtime.config import bounded

#: Frequency points of the study's bench tests [Hz] (paper).
PAPER_FREQUENCIES_HZ: tuple[float, ...] = (1.0, 2.0, 5.0, 10.0, 20.0, 30.0)


@dataclasses.dataclass(frozen=True)
class FrequencyPointResult:
    """Steady-state amplitudes at one sine frequency against theory.

    Attributes
    ----------
    frequency_hz : float
        The sine's frequency [Hz].
    exciter_velocity_amplitude_mps : float
        Measured V (fundamental of the exciter displacement times 2 pi f).
    amplitude : dict
        Output -> fundamental amplitude measured (SI units).
    theory : dict
        Output -> ``|H(f)| V`` (probability method where the SBDS stroke is exceeded).
    error_pct : dict
        Output -> ``100 (test / theory - 1)``.
    transmissibility, transmissibility_theory, transmissibility_error_pct : float
        ``|zs / zr|`` measured (wire / exciter displacement), theory, error [%].
    stroke_probability : float
        Probability method's P (1: the SBDS works the whole cycle; 1 for original).
    cycles : float
        Cycles fitted.
    """

    frequency_hz: float
    exciter_velocity_amplitude_mps: float
    amplitude: dict[str, float]
    theory: dict[str, float]
    error_pct: dict[str, float]
    transmissibility: float
    transmissibility_theory: float
    transmissibility_error_pct: float
    stroke_probability: float
    cycles: float

    def json_fields(self) -> dict[str, Any]:
        """This result as ``results.json`` fields."""
        return {"frequency_point": {"amplitude": {k: json_number(v) for k, v in self.amplitude.items()},
                                    "theory": {k: json_number(v) for k, v in self.theory.items()},
                                    "error_pct": {k: json_number(v) for k, v in self.error_pct.items()},
                                    "transmissibility": json_number(self.transmissibility),
                                    "transmissibility_theory": json_number(self.transmissibility_theory),
                                    "stroke_probability": json_number(self.stroke_probability)}}


def frequency_point(test: TestData, params: SuspensionParameters | None = None, settle_s: float | None = None
                    ) -> FrequencyPointResult:
    """Fundamental amplitudes of the outputs at a sine point against ``|H(f)| V``.

    Theory uses the measured exciter velocity amplitude V; with the SBDS, where the
    predicted deformation ``|H_zh-zu| V`` exceeds the stroke Mh, the probability method
    (PHYSICS.md) mixes in the original suspension's amplitudes.

    Raises
    ------
    RecordError
        Missing channels or ``frequency_hz``, or less than one cycle after settling.
    """
    p = params or load_parameters()
    if "frequency_hz" not in test.meta:
        raise RecordError(f"{test.name}: meta has no frequency_hz")
    f = float(test.meta["frequency_hz"])
    i0 = start_index(test, settle_s)
    start, cycles = analysed_cycles(test, i0, f)
    t = test.t_s[start:]
    zr_amp, _ = fundamental(t, test.channel("exciter_disp")[start:], f)
    v_amp = 2.0 * math.pi * f * zr_amp
    names = list(OUTPUTS) + (["sbds_deformation"] if test.configuration == "sbds" else [])
    names = [n for n in names if n in test.channels or n == "inertial_acc"]
    amp = {n: fundamental(t, output(test, n)[start:], f)[0] for n in names}
    net = build_network(p, test.configuration)
    resp = fr.frequency_response(net, np.array([f]), names)
    theory = {n: float(abs(resp[n][0])) * v_amp for n in names}
    prob = 1.0
    nodes = fr.node_response(net, np.array([f]))
    trans_theory = float(abs(nodes["s"][0] / nodes["r"][0]))
    if test.configuration == "sbds":
        prob = float(fr.stroke_probability(resp["sbds_deformation"], p.Mh, v_amp)[0])
        if prob < 1.0:
            orig_net = build_network(p, "original")
            orig = fr.frequency_response(orig_net, np.array([f]), [n for n in names if n != "sbds_deformation"])
            for n, r in orig.items():
                theory[n] = prob * theory[n] + (1.0 - prob) * float(abs(r[0])) * v_amp
            on = fr.node_response(orig_net, np.array([f]))
            trans_theory = prob * trans_theory + (1.0 - prob) * float(abs(on["s"][0] / on["r"][0]))
    zs_amp, _ = fundamental(t, test.channel("sprung_disp")[start:], f)
    trans = zs_amp / zr_amp if zr_amp > 0 else float("nan")
    err = {n: error_pct(amp[n], theory[n]) for n in names}
    return FrequencyPointResult(f, v_amp, amp, theory, {k: v for k, v in err.items() if v is not None}, trans,
                                trans_theory, error_pct(trans, trans_theory) or float("nan"), prob, float(cycles))


@dataclasses.dataclass(frozen=True)
class FrequencyPoint(Procedure):
    """A sine at one frequency through the whole suspension; outputs against theory.

    The amplitude is chosen for an MTS exciter: a constant velocity amplitude (which
    makes every point directly comparable with the per-unit-road-velocity theory curves,
    and with the probability method at the same V), limited in displacement at low
    frequency and in acceleration at high frequency:
    ``A = min(max_displacement_m, V / (2 pi f), max_acceleration_mps2 / (2 pi f)^2)``.
    With the defaults: 15.9 mm at 1 Hz, 0.53 mm at 30 Hz (18.8 m/s^2 peak).

    Attributes
    ----------
    frequency_hz : float
        Sine frequency [Hz] (paper: 1, 2, 5, 10, 20, 30 Hz; a campaign may list several).
    velocity_amplitude_mps : float
        Exciter velocity amplitude V [m/s] (assumed: 0.1, the probability method's
        calibrated default V, ``frequency.DEFAULT_VELOCITY_AMPLITUDE_MPS``).
    max_displacement_m : float
        Displacement limit [m] (assumed: 50 mm, half a typical +-100 mm actuator stroke).
    max_acceleration_mps2 : float
        Acceleration limit [m/s^2] (assumed: 30, about 3 g with the wheel station on it).
    amplitude_m : float, optional
        Explicit amplitude [m], overriding the rule above.
    cycles : int
        Whole cycles analysed (assumed: 10).
    ramp_cycles : float
        Raised-cosine ramp-in [cycles] (assumed: 3).
    settle_s : float, optional
        Time skipped after the ramp [s]; None: derived from the suspension's slowest mode.
    """

    name: ClassVar[str] = "frequency_point"
    sweep_keys: ClassVar[Mapping[str, tuple[Any, ...]]] = types.MappingProxyType(
        {"frequency_hz": PAPER_FREQUENCIES_HZ})
    rms_outputs: ClassVar[tuple[str, ...]] = OUTPUTS

    frequency_hz: float = bounded(1.0, lo=0.0, hi=500.0, lo_open=True, unit="Hz", doc="paper points")
    velocity_amplitude_mps: float = bounded(fr.DEFAULT_VELOCITY_AMPLITUDE_MPS, lo=0.0, hi=2.0, lo_open=True,
                                            unit="m/s", doc="assumed (probability method's V)")
    max_displacement_m: float = bounded(0.05, lo=0.0, hi=0.5, lo_open=True, unit="m", doc="assumed")
    max_acceleration_mps2: float = bounded(30.0, lo=0.0, hi=500.0, lo_open=True, unit="m/s^2", doc="assumed")
    amplitude_m: float | None = bounded(None, lo=0.0, hi=0.5, lo_open=True, unit="m", doc="None: rule")
    cycles: int = bounded(10, lo=1, hi=10000, doc="assumed")
    ramp_cycles: float = bounded(3.0, lo=0.0, hi=50.0, unit="cycles", doc="assumed")
    settle_s: float | None = bounded(None, lo=0.0, hi=60.0, unit="s", doc="None: derived")

    label_keys: ClassVar[tuple[str, ...]] = ("frequency_hz",)

    def label(self) -> str:
        return f"{self.name}_{self.frequency_hz:g}Hz"

    @property
    def played_amplitude_m(self) -> float:
        """The displacement amplitude played [m] (explicit, or the MTS rule)."""
        if self.amplitude_m is not None:
            return self.amplitude_m
        w = 2.0 * math.pi * self.frequency_hz
        return min(self.max_displacement_m, self.velocity_amplitude_mps / w, self.max_acceleration_mps2 / w ** 2)

    def meta(self) -> dict[str, Any]:
        out = super().meta()
        out["amplitude_m"] = self.played_amplitude_m
        return out

    def _drive(self, params: SuspensionParameters, configuration: str, rate_hz: float) -> Drive:
        rig = RigSetup(sbds=configuration == "sbds")
        settle = self.settle_s if self.settle_s is not None else derived_settle_s(params, rig)
        prof = sine_profile(self.played_amplitude_m, self.frequency_hz,
                            sine_duration_s(self.frequency_hz, self.ramp_cycles, settle, self.cycles), rate_hz,
                            self.ramp_cycles)
        return Drive(np.array(prof.zr_m), rate_hz, rig, self.ramp_cycles / self.frequency_hz + settle,
                     source=prof.source)

    @classmethod
    def _measure(cls, test: TestData, params: SuspensionParameters, settle_s: float,
                 notes: list[str]) -> FrequencyPointResult:
        return frequency_point(test, params, settle_s)

    @classmethod
    def report_section(cls, section: SectionInput) -> list[Block]:
        points = section.analyses
        rows = []
        for a in points:
            fp: FrequencyPointResult = a.result
            rows.append((a.name, num(fp.frequency_hz), num(fp.exciter_velocity_amplitude_mps, 3),
                         *(f"{num(fp.amplitude.get(o))} / {num(fp.theory.get(o))} / {signed_pct(fp.error_pct.get(o))}"
                           for o in ("sprung_acc", "dynamic_load", "deflection", "inertial_acc")),
                         f"{num(fp.transmissibility)} / {num(fp.transmissibility_theory)} / "
                         f"{signed_pct(fp.transmissibility_error_pct)}", num(fp.stroke_probability, 3)))
        blocks = [Block("h2", "Frequency points: amplitudes test / theory / error %"),
                  Block("p", "Fundamental amplitudes after settling against |H(f)| V with the measured exciter "
                             "velocity amplitude V; with the SBDS, where |H_zh-zu| V exceeds the stroke, the "
                             "probability method (P < 1) mixes in the original's amplitudes. Transmissibility = "
                             "|zs / zr|."),
                  Block("table", header=("test", "f [Hz]", "V [m/s]", "sprung_acc [m/s^2]", "dynamic_load [-]",
                                         "deflection [m]", "inertial_acc [m/s^2]", "|zs/zr| [-]", "P"),
                        rows=tuple(rows))]
        comp = []
        for stem_name, s, o in pairs(points):
            if s is None or o is None:
                continue
            sa, oa = s.result.amplitude, o.result.amplitude
            comp.append((stem_name, *(signed_pct(change_pct(sa.get(out), oa.get(out))) for out in OUTPUTS)))
        if comp:
            blocks += [Block("h3", "With against without SBDS at the frequency points (amplitude change %)"),
                       Block("table", header=("test", *OUTPUTS), rows=tuple(comp))]
        series, styles = {}, {}
        for conf in ("sbds", "original"):
            sel = sorted((a.result for a in points if a.configuration == conf), key=lambda p: p.frequency_hz)
            if not sel:
                continue
            f = np.array([p.frequency_hz for p in sel])
            series[f"{conf} test"] = (f, np.array([p.amplitude["sprung_acc"] / p.exciter_velocity_amplitude_mps
                                                   for p in sel]))
            series[f"{conf} theory"] = (f, np.array([p.theory["sprung_acc"] / p.exciter_velocity_amplitude_mps
                                                     for p in sel]))
            styles.update({f"{conf} test": "o", f"{conf} theory": "--"})
        path = plots.xy(section.fig_dir / "frequency_points.png", series,
                        title="frequency points: sprung mass acceleration per unit exciter velocity",
                        xlabel="frequency [Hz]", ylabel="sprung mass acceleration / V [(m/s^2)/(m/s)]",
                        styles=styles, logx=True, logy=True)
        blocks.append(Block("img", "Frequency points: test (dots) against theory (dashed)", path=path))
        return blocks


__all__ = ["FrequencyPoint", "FrequencyPointResult", "PAPER_FREQUENCIES_HZ", "frequency_point"]
