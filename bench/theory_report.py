"""``sbds-theory report``: every theory result in one report.md with its figures."""

from __future__ import annotations

import datetime
import json
from pathlib import Path

from bench import theory_results
from firmware_sim.physics import calibration as cal
from firmware_sim.physics import frequency as fr
from firmware_sim.physics.parameters import PUBLIC_KEYS, SuspensionParameters


def _md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def write_theory_report(p: SuspensionParameters, velocity_amplitude_mps: float, out: Path, *, road: str = "E",
                        speed_kmh: float = 30.0, duration_s: float = 20.0, seed: int = 0,
                        params_file: str | None = None, progress: bool = True) -> Path:
    """Compute parameters, curves, Table 6, a sweep, the time-domain runs and the calibration check.

    Returns
    -------
    Path
        The written ``report.md``.
    """
    def say(msg: str) -> None:
        if progress:
            print(f"[theory report] {msg}", flush=True)

    v = velocity_amplitude_mps
    q = p.as_quantities()
    say("parameters")
    sections = [f"# SBDS suspension: theory report\n\nGenerated {datetime.datetime.now().isoformat(timespec='seconds')}"
                f" from {'the shipped parameters' if params_file is None else params_file}; road velocity amplitude"
                f" of the probability method V = {v:.4g} m/s.\n"]
    sections.append("## Parameters\n\n" + _md_table(
        ["key", "value", "unit", "source", "note"],
        [[k, f"{q[k].value:.6g}", q[k].unit, q[k].source, q[k].note] for k in PUBLIC_KEYS]))

    say("frequency response")
    payload = theory_results.freq_payload(p, v)
    figs = theory_results.write_freq_figures(out, payload)
    mains = payload["main_frequencies_hz"]
    sections.append("## Frequency response (per unit road velocity)\n\n" + _md_table(
        ["suspension", "first main frequency [Hz]", "second main frequency [Hz]"],
        [[s, *(f"{x:.3f}" for x in mains[s])] for s in theory_results.SUSPENSIONS]) + "\n\n"
        + f"Turning frequency fz (original crosses ideal, sprung mass acceleration): "
          f"{fr.turning_frequency(p):.3f} Hz (paper {cal.TURNING_FREQUENCY_HZ} Hz).\n\n"
        + "\n\n".join(f"![{f.stem}]({f.name})" for f in figs))

    say("Table 6")
    table = fr.mean_amplitude_table(p, v)
    sections.append("## Mean amplitude over 0.1-100 Hz (the study's Table 6)\n\n" + _md_table(
        ["output", "SBDS vs original [%]", "paper", "SBDS vs ideal [%]", "paper"],
        [[k, f"{t['sbds_vs_original_pct']:+.2f}", f"{cal.TABLE6_PCT[k][0]:+.2f}",
          f"{t['sbds_vs_ideal_pct']:+.2f}", f"{cal.TABLE6_PCT[k][1]:+.2f}"] for k, t in table.items()]))

    say("sweep of the SBDS stiffness ratio")
    rows = []
    for ratio in (0.5, 1.0, 1.5, 3.0, 6.0):
        t = fr.mean_amplitude_table(theory_results.swept(p, "kh_ratio", ratio), v, step_hz=0.05)
        rows.append([f"{ratio:g}", *(f"{t[k]['sbds_vs_original_pct']:+.1f}" for k in fr.TABLE_OUTPUTS)])
    sections.append("## Sweep: SBDS stiffness kh/ks (SBDS vs original, %)\n\n"
                    + _md_table(["kh/ks", *fr.TABLE_OUTPUTS], rows))

    say(f"time domain: road {road} {speed_kmh:g} km/h {duration_s:g} s")
    sim = theory_results.simulate_payload(p, road, speed_kmh, duration_s, seed, out)
    names = ("inertial_force", "sprung_acc", "dynamic_load", "deflection")
    sections.append(f"## Time domain: ISO 8608 road {road}, {speed_kmh:g} km/h, {duration_s:g} s (seed {seed})\n\n"
                    + _md_table(["suspension", "inertial force [N]", "sprung acc [m/s^2]", "dynamic load [-]",
                                 "deflection [m]"],
                                [[s, *(f"{sim['rms'][s][n]:.4g}" for n in names)] for s in theory_results.SUSPENSIONS])
                    + f"\n\nPaper: RMS inertial force of the original suspension on E 30 km/h 20 s: "
                      f"{cal.RMS_INERTIAL_FORCE_N:,.0f} N.\n\n![psd](psd_sprung_acc.png)\n\n![psd](psd_inertial_force.png)")

    say("calibration check")
    crow = cal.evaluate(p, v)
    sections.append("## Calibration targets\n\n" + _md_table(
        ["target", "paper", "model", "residual"],
        [[r.name, f"{r.target:.4g} {r.unit}", f"{r.model:.4g} {r.unit}", f"{r.residual:+.2f} {r.residual_unit}"]
         for r in crow]))
    path = out / "report.md"
    path.write_text("\n\n".join(sections) + "\n", encoding="utf-8")
    (out / "results.json").write_text(json.dumps({"main_frequencies_hz": mains, "table": table, "rms": sim["rms"],
                                                  "calibration": cal.rows_as_mapping(crow)}, indent=1))
    return path
