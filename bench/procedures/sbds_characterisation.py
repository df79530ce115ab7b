"""SBDS characterisation: the buffer alone on the single-DOF bench, a sine, its k and c identified.

The exciter prescribes the buffer's displacement; a least-squares fit of ``F = k x + c v + F0``
over the cycles after the ramp gives the stiffness and damping, compared with the shipped
specimen (``firmware_sim/physics/buffer.toml``) and, converted with ``hb``, with the SBDS of
the suspension model.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import numpy as np

from bench import plots
from bench.document import Block, change_pct, num, signed_pct
from bench.procedures.base import Drive, Procedure, SectionInput, json_number, sine_duration_s
from bench.signals import lowpass, start_index
from bench.testdata import TestData
from firmware_sim.physics.buffer import BufferSpecimen, load_buffer
from firmware_sim.physics.parameters import SuspensionParameters, load_parameters
from firmware_sim.physics.roads import sine_profile
from protocols.rig_wire import RigSetup, Specimen, SprungMass
from runtime.config import bounded

#: Zero-phase low-pass of the characterisation channels, in multiples of the drive frequency
#: (assumed: at 20 f the 4th-order Butterworth passes the fundamental to 1 - 2e-11 and
#: cuts the 10 kHz sensor noise by sqrt(20 f / 5 kHz)).
BUFFER_LOWPASS_HARMONICS = 20.0

#: The buffer bench: the buffer alone between the exciter and the frame.
BUFFER_RIG = RigSetup(sbds=True, sprung=SprungMass.FIXED, torsion_bar=False, specimen=Specimen.BUFFER)


@dataclasses.dataclass(frozen=True)
class BufferIdentification:
    """SBDS buffer stiffness and damping identified from the characterisation.

    Attributes
    ----------
    k_n_per_m, c_ns_per_m : float
        Least squares on ``F = k x + c v + F0`` (buffer coordinate).
    offset_n : float
        ``F0`` (load cell zero).
    hb : float
        Conversion coefficient used.
    k_suspension_n_per_m, c_suspension_ns_per_m : float
        ``hb k`` and ``hb c`` (suspension coordinate).
    shipped_kb_n_per_m, shipped_cb_ns_per_m : float
        The specimen's shipped values (``buffer.toml``).
    k_error_pct, c_error_pct : float
        Identified against shipped [%].
    model_kh_n_per_m, model_ch_ns_per_m : float
        The suspension model's SBDS values (``suspension.toml``) to compare the converted ones with.
    residual_rms_n : float
        RMS of the fit residual.
    cycles : float
        Cycles fitted.
    """

    k_n_per_m: float
    c_ns_per_m: float
    offset_n: float
    hb: float
    k_suspension_n_per_m: float
    c_suspension_ns_per_m: float
    shipped_kb_n_per_m: float
    shipped_cb_ns_per_m: float
    k_error_pct: float
    c_error_pct: float
    model_kh_n_per_m: float
    model_ch_ns_per_m: float
    residual_rms_n: float
    cycles: float

    def json_fields(self) -> dict[str, Any]:
        """This result as ``results.json`` fields."""
        return {"identified": {"k_n_per_m": json_number(self.k_n_per_m), "c_ns_per_m": json_number(self.c_ns_per_m)},
                "identified_suspension": {"hb": json_number(self.hb),
                                          "k_n_per_m": json_number(self.k_suspension_n_per_m),
                                          "c_ns_per_m": json_number(self.c_suspension_ns_per_m),
                                          "k_error_pct": json_number(self.k_error_pct),
                                          "c_error_pct": json_number(self.c_error_pct)}}


def identify_buffer(test: TestData, buffer: BufferSpecimen | None = None,
                    params: SuspensionParameters | None = None, settle_s: float | None = None
                    ) -> BufferIdentification:
    """Stiffness and damping of the SBDS buffer by least squares on ``F = k x + c v + F0``.

    Displacement and force are low-passed with zero phase at ``BUFFER_LOWPASS_HARMONICS``
    times the drive frequency; the velocity is the central difference of the filtered
    displacement. The plate mass ``mb`` cannot be separated from ``k`` at one frequency:
    it biases ``k`` by ``-mb w^2`` (39 N/m at 1 Hz with the shipped 1 kg, 1e-4 of kb).

    Raises
    ------
    RecordError
        Missing ``buffer_disp``/``buffer_force`` or ``frequency_hz``, or too short a record.
    """
    b = buffer or load_buffer()
    p = params or load_parameters()
    f = float(test.meta.get("frequency_hz", 1.0))
    i0 = start_index(test, settle_s)
    cutoff = BUFFER_LOWPASS_HARMONICS * f
    x_all, f_all = test.channel("buffer_disp").copy(), test.channel("buffer_force").copy()
    if not (np.all(np.isfinite(x_all)) and np.all(np.isfinite(f_all))):
        # The filter cannot run across a gap: fill it linearly (the gap is listed in the report).
        t = test.t_s
        for arr in (x_all, f_all):
            bad = ~np.isfinite(arr)
            arr[bad] = np.interp(t[bad], t[~bad], arr[~bad])
    x = lowpass(x_all, cutoff, test.rate_hz)
    force = lowpass(f_all, cutoff, test.rate_hz)
    v = np.gradient(x, 1.0 / test.rate_hz)
    edge = int(round(test.rate_hz * 2.0 / cutoff))  # filter end transient
    sl = slice(i0, max(i0 + 3, test.n_samples - edge))
    a = np.column_stack([x[sl], v[sl], np.ones(sl.stop - sl.start)])
    coef, *_ = np.linalg.lstsq(a, force[sl], rcond=None)
    k, c, f0 = (float(q) for q in coef)
    resid = force[sl] - a @ coef
    return BufferIdentification(k, c, f0, b.hb, b.hb * k, b.hb * c, b.kb, b.cb, 100.0 * (k / b.kb - 1.0),
                                100.0 * (c / b.cb - 1.0) if b.cb else float("nan"), p.kh, p.ch,
                                float(np.sqrt(np.mean(resid ** 2))), (sl.stop - sl.start) * f / test.rate_hz)


@dataclasses.dataclass(frozen=True)
class SbdsCharacterisation(Procedure):
    """The SBDS buffer alone on the single-DOF bench: sine, identify k and c.

    Attributes
    ----------
    amplitude_m : float
        Sine amplitude [m] (paper: +-30 mm).
    frequency_hz : float
        Sine frequency [Hz] (paper: 1 Hz).
    cycles : int
        Whole cycles analysed after the ramp (assumed: 5, ample for a least-squares fit).
    ramp_cycles : float
        Raised-cosine ramp-in [cycles] (assumed: 1; no velocity step for the exciter).
    """

    name: ClassVar[str] = "sbds_characterisation"
    allowed_configurations: ClassVar[tuple[str, ...]] = ("sbds",)
    default_configurations: ClassVar[tuple[str, ...]] = ("sbds",)

    amplitude_m: float = bounded(0.030, lo=0.0, hi=0.1, lo_open=True, unit="m", doc="paper: +-30 mm")
    frequency_hz: float = bounded(1.0, lo=0.0, hi=50.0, lo_open=True, unit="Hz", doc="paper: 1 Hz")
    cycles: int = bounded(5, lo=1, hi=1000, doc="assumed")
    ramp_cycles: float = bounded(1.0, lo=0.0, hi=20.0, unit="cycles", doc="assumed")

    def _drive(self, params: SuspensionParameters, configuration: str, rate_hz: float) -> Drive:
        # The exciter prescribes the buffer's displacement: no rig dynamics to wait for.
        settle_s = self.ramp_cycles / self.frequency_hz
        prof = sine_profile(self.amplitude_m, self.frequency_hz,
                            sine_duration_s(self.frequency_hz, self.ramp_cycles, 0.0, self.cycles), rate_hz,
                            self.ramp_cycles)
        return Drive(np.array(prof.zr_m), rate_hz, BUFFER_RIG, settle_s, source=prof.source)

    @classmethod
    def _measure(cls, test: TestData, params: SuspensionParameters, settle_s: float,
                 notes: list[str]) -> BufferIdentification:
        return identify_buffer(test, None, params, settle_s)

    @classmethod
    def report_section(cls, section: SectionInput) -> list[Block]:
        blocks = [Block("h2", "SBDS buffer characterisation"),
                  Block("p", "Least squares on F = k x + c v + F0 over the cycles after the ramp (buffer "
                             "coordinate), converted to the suspension coordinate with hb. Shipped: "
                             "firmware_sim/physics/buffer.toml; model: the SBDS of suspension.toml (kh, ch).")]
        for a in section.analyses:
            ib: BufferIdentification = a.result
            blocks.append(Block("table", header=("quantity", "identified", "shipped / model", "error %"), rows=(
                ("k buffer [N/m]", num(ib.k_n_per_m, 6), num(ib.shipped_kb_n_per_m, 6), signed_pct(ib.k_error_pct)),
                ("c buffer [N*s/m]", num(ib.c_ns_per_m, 6), num(ib.shipped_cb_ns_per_m, 6),
                 signed_pct(ib.c_error_pct)),
                (f"hb k suspension [N/m] (hb = {ib.hb:g})", num(ib.k_suspension_n_per_m, 6),
                 num(ib.model_kh_n_per_m, 6), signed_pct(change_pct(ib.k_suspension_n_per_m, ib.model_kh_n_per_m))),
                ("hb c suspension [N*s/m]", num(ib.c_suspension_ns_per_m, 6), num(ib.model_ch_ns_per_m, 6),
                 signed_pct(change_pct(ib.c_suspension_ns_per_m, ib.model_ch_ns_per_m))),
                ("fit residual RMS [N]", num(ib.residual_rms_n), "-", "-"))))
            t = section.tests.get(a.name)
            if t is not None and "buffer_disp" in t.channels:
                i0 = int(round(a.settle_s * t.rate_hz))
                path = plots.xy(section.fig_dir / f"buffer_{a.name}.png",
                                {"measured": (t.channel("buffer_disp")[i0:] * 1e3,
                                              t.channel("buffer_force")[i0:] / 1e3)},
                                title=f"SBDS buffer alone: k = {ib.k_n_per_m / 1e3:.1f} N/mm, "
                                      f"c = {ib.c_ns_per_m:.0f} N*s/m",
                                xlabel="buffer displacement [mm]", ylabel="buffer force [kN]")
                blocks.append(Block("img", f"{a.name}: buffer force against displacement", path=path))
        return blocks


__all__ = ["BUFFER_LOWPASS_HARMONICS", "BUFFER_RIG", "BufferIdentification", "SbdsCharacterisation",
           "identify_buffer"]
