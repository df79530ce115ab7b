"""Force-displacement loops: sprung mass fixed, torsion bar off, a sine at the wheel; absorber force
against travel, the energy each cycle dissipates and the viscous damper that would dissipate it."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar

import numpy as np

from bench import plots
from bench.document import Block, num, stem
from bench.procedures.base import Drive, Procedure, SectionInput, derived_settle_s, json_number, sine_duration_s
from bench.signals import OUTPUTS, analysed_cycles, fundamental, k_theta_rad_per_m, start_index
from bench.testdata import FloatArray, TestData
from firmware_sim.physics.parameters import SuspensionParameters
from firmware_sim.physics.roads import sine_profile
from protocols.errors import RecordError
from protocols.rig_wire import RigSetup, SprungMass
from runtime.config import bounded

@dataclasses.dataclass(frozen=True)
class ForceLoop:
    """Absorber force against suspension travel over the last full cycles.

    Attributes
    ----------
    travel_m, force_n : ndarray
        The loop samples (travel ``zs - zu``, absorber force ``Fc``).
    cycles : int
        Whole cycles in the loop.
    frequency_hz : float
    travel_amplitude_m, force_amplitude_n : float
        Amplitudes of the fundamentals.
    energy_per_cycle_j : float
        Loop area ``(1/cycles) * closed integral of F dx``: energy dissipated per cycle [J].
    equivalent_damping_n_s_per_m : float
        ``E / (pi w X^2)``: the viscous damper dissipating the same energy at that travel.
    """

    travel_m: FloatArray
    force_n: FloatArray
    cycles: int
    frequency_hz: float
    travel_amplitude_m: float
    force_amplitude_n: float
    energy_per_cycle_j: float
    equivalent_damping_n_s_per_m: float

    def json_fields(self) -> dict[str, Any]:
        """This result as ``results.json`` fields."""
        return {"force_loop": {"energy_per_cycle_j": json_number(self.energy_per_cycle_j),
                               "equivalent_damping_n_s_per_m": json_number(self.equivalent_damping_n_s_per_m),
                               "travel_amplitude_m": json_number(self.travel_amplitude_m),
                               "force_amplitude_n": json_number(self.force_amplitude_n), "cycles": self.cycles}}


#: Whole cycles a loop is drawn and integrated over, at most (assumed: the last 3 are settled).
LOOP_CYCLES = 3


def force_loop(test: TestData, settle_s: float | None = None, max_cycles: int = LOOP_CYCLES) -> ForceLoop:
    """Absorber force against travel over the last whole cycles (at most ``max_cycles``).

    Travel is the streamed ``deflection`` (``zs - zu``), or the rocker angle over k_theta
    when it is not streamed (then the absorber stroke, equal to the travel without SBDS).

    Raises
    ------
    RecordError
        Missing channels or ``frequency_hz`` in meta, or less than one cycle recorded.
    """
    if "frequency_hz" not in test.meta:
        raise RecordError(f"{test.name}: meta has no frequency_hz for the force-displacement loop")
    f = float(test.meta["frequency_hz"])
    i0 = start_index(test, settle_s)
    start, cycles = analysed_cycles(test, i0, f, max_cycles)
    if "deflection" in test.channels:
        x = test.channel("deflection")[start:]
    else:
        x = test.channel("rocker_angle")[start:] / k_theta_rad_per_m()
    force = test.channel("absorber_force")[start:]
    # Close the loop on the first sample of the next cycle, as near as the record allows.
    energy = float(np.trapezoid(force, x)) / cycles
    t = test.t_s[start:]
    xa, _ = fundamental(t, x, f)
    fa, _ = fundamental(t, force, f)
    c_eq = energy / (math.pi * 2.0 * math.pi * f * xa ** 2) if xa > 0 else float("nan")
    return ForceLoop(x, force, cycles, f, xa, fa, energy, c_eq)


@dataclasses.dataclass(frozen=True)
class ForceDisplacement(Procedure):
    """Absorber force against travel: sprung mass fixed, torsion bar disconnected, sine at the wheel.

    Attributes
    ----------
    amplitude_m : float
        Sine amplitude at the wheel [m] (paper: 80 mm).
    frequency_hz : float
        Sine frequency [Hz] (paper: 1 Hz).
    cycles : int
        Whole cycles analysed (assumed: 5; the loop uses the last full ones).
    ramp_cycles : float
        Raised-cosine ramp-in [cycles] (assumed: 2).
    settle_s : float, optional
        Time skipped after the ramp [s]; None: derived from the rig's slowest mode.
    """

    name: ClassVar[str] = "force_displacement"
    rms_outputs: ClassVar[tuple[str, ...]] = OUTPUTS

    amplitude_m: float = bounded(0.080, lo=0.0, hi=0.2, lo_open=True, unit="m", doc="paper: 80 mm at the wheel")
    frequency_hz: float = bounded(1.0, lo=0.0, hi=50.0, lo_open=True, unit="Hz", doc="paper: 1 Hz")
    cycles: int = bounded(5, lo=1, hi=1000, doc="assumed")
    ramp_cycles: float = bounded(2.0, lo=0.0, hi=20.0, unit="cycles", doc="assumed")
    settle_s: float | None = bounded(None, lo=0.0, hi=60.0, unit="s", doc="None: derived")

    def _drive(self, params: SuspensionParameters, configuration: str, rate_hz: float) -> Drive:
        rig = RigSetup(sbds=configuration == "sbds", sprung=SprungMass.FIXED, torsion_bar=False)
        settle = self.settle_s if self.settle_s is not None else derived_settle_s(params, rig)
        ramp_s = self.ramp_cycles / self.frequency_hz
        prof = sine_profile(self.amplitude_m, self.frequency_hz,
                            sine_duration_s(self.frequency_hz, self.ramp_cycles, settle, self.cycles), rate_hz,
                            self.ramp_cycles)
        return Drive(np.array(prof.zr_m), rate_hz, rig, ramp_s + settle, source=prof.source)

    @classmethod
    def _measure(cls, test: TestData, params: SuspensionParameters, settle_s: float, notes: list[str]) -> ForceLoop:
        return force_loop(test, settle_s)

    @classmethod
    def report_section(cls, section: SectionInput) -> list[Block]:
        loops = [(a, a.result) for a in section.analyses]
        rows = tuple((a.name, num(lp.frequency_hz), num(lp.travel_amplitude_m * 1e3), num(lp.force_amplitude_n),
                      num(lp.energy_per_cycle_j), num(lp.equivalent_damping_n_s_per_m), str(lp.cycles))
                     for a, lp in loops)
        series = {f"{a.configuration} {stem(a)}": (lp.travel_m * 1e3, lp.force_n / 1e3) for a, lp in loops}
        path = plots.xy(section.fig_dir / "force_displacement.png", series, title="absorber force against travel "
                        "(sprung mass fixed, torsion bar off)", xlabel="travel zs - zu [mm]",
                        ylabel="absorber force [kN]")
        return [Block("h2", "Force-displacement loops"),
                Block("p", "Last whole cycles; loop area = energy dissipated per cycle; equivalent damping = "
                           "E / (pi w X^2), the viscous damper dissipating the same at that travel."),
                Block("table", header=("test", "f [Hz]", "travel amplitude [mm]", "force amplitude [N]",
                                       "energy per cycle [J]", "equivalent damping [N*s/m]", "cycles"), rows=rows),
                Block("img", "Absorber force against travel, with and without SBDS", path=path)]


__all__ = ["ForceDisplacement", "ForceLoop", "LOOP_CYCLES", "force_loop"]
