"""What ``sbds-theory`` computes, shared by its subcommands and its report: the amplitude-frequency
curves with their figures and CSV, parameter sweeps, and time-domain runs on an ISO road."""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench import plots
from firmware_sim.physics import frequency as fr
from firmware_sim.physics.parameters import SuspensionParameters
from protocols.errors import ConfigError

#: The suspensions the theory compares.
SUSPENSIONS = ("ideal", "original", "sbds")
#: Parameters ``sbds-theory sweep`` varies (ratios refer to ks, cu and mu).
SWEEP_PARAMS = ("kh_ratio", "ch_ratio", "mh_ratio", "Mh")
#: Units of the amplitude-frequency curves (per unit road velocity).
UNITS = {"sprung_acc": "(m/s^2)/(m/s)", "dynamic_load": "1/(m/s)", "deflection": "m/(m/s)",
         "inertial_acc": "(m/s^2)/(m/s)"}


def write_csv(path: Path, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> Path:
    """Write a CSV table with its header row; returns ``path``."""
    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)
    return path


def freq_payload(p: SuspensionParameters, v: float, n: int = 1000) -> dict[str, Any]:
    """Amplitude-frequency curves, main frequencies and crossings (JSON-ready)."""
    f = fr.log_grid(n)
    resp = fr.amplitude_response(p, f, v)
    mains = {s: fr.main_frequencies(p, s) for s in SUSPENSIONS}
    crossings = {out: {"ideal_original": fr.crossing_frequencies(f, resp.amplitude["ideal"][out],
                                                                 resp.amplitude["original"][out]),
                       "original_sbds": fr.crossing_frequencies(f, resp.amplitude["original"][out],
                                                                resp.amplitude["sbds"][out])}
                 for out in fr.TABLE_OUTPUTS}
    payload: dict[str, Any] = {"freq_hz": f.tolist()}
    for s in SUSPENSIONS:
        payload[s] = {out: resp.amplitude[s][out].tolist() for out in fr.TABLE_OUTPUTS}
    payload["main_frequencies_hz"] = mains
    payload["crossings_hz"] = crossings
    payload["velocity_amplitude_mps"] = v
    return payload


def write_freq_figures(out: Path, payload: Mapping[str, Any], suffix: str = "") -> list[Path]:
    """One PNG and one CSV per output of :func:`freq_payload`'s curves; returns the PNGs."""
    f = np.asarray(payload["freq_hz"])
    paths = []
    for name in fr.TABLE_OUTPUTS:
        series = {s: np.asarray(payload[s][name]) for s in SUSPENSIONS}
        cross = payload["crossings_hz"][name]["ideal_original"] + payload["crossings_hz"][name]["original_sbds"]
        marks = {s: payload["main_frequencies_hz"][s] for s in SUSPENSIONS} if name == "sprung_acc" else None
        paths.append(plots.curves(out / f"freq_{name}{suffix}.png", f, series,
                                  title=f"{plots.LABELS[name]} per unit road velocity "
                                        f"(V = {payload['velocity_amplitude_mps']:.3g} m/s)",
                                  ylabel=f"|H| [{UNITS[name]}]", marks=marks, crossings=cross))
        write_csv(out / f"freq_{name}{suffix}.csv", ["freq_hz", *SUSPENSIONS],
                   [(fi, *(payload[s][name][i] for s in SUSPENSIONS)) for i, fi in enumerate(f)])
    return paths


def swept(p: SuspensionParameters, param: str, value: float) -> SuspensionParameters:
    """``p`` with one sweep parameter set (ratios refer to ks, cu and mu).

    Raises
    ------
    ConfigError
        ``param`` is not one of :data:`SWEEP_PARAMS`.
    """
    if param == "kh_ratio":
        return p.replace(kh=value * p.ks)
    if param == "ch_ratio":
        return p.replace(ch=value * p.cu)
    if param == "mh_ratio":
        return p.replace(mh=value * p.mu)
    if param == "Mh":
        return p.replace(Mh=value)
    raise ConfigError(f"unknown sweep parameter {param!r}; allowed: {', '.join(SWEEP_PARAMS)}")


def sweep_point(p: SuspensionParameters, param: str, value: float, velocity_mps: float,
                freq_hz: np.ndarray) -> dict[str, Any]:
    """One value of ``sbds-theory sweep``: Table 6, the main frequencies and the amplitude
    curves of every output for ``p`` with ``param`` set to ``value`` (a plain function of
    its arguments, so the values can be mapped over Dask workers).

    Returns
    -------
    dict
        ``{"value", "outputs": Table 6 rows, "main_frequencies_hz": {suspension: [f1, f2]},
        "amplitude": {suspension: {output: ndarray}}}``.
    """
    q = swept(p, param, value)
    resp = fr.amplitude_response(q, freq_hz, velocity_mps)
    return {"value": value, "outputs": fr.mean_amplitude_table(q, velocity_mps),
            "main_frequencies_hz": {s: fr.main_frequencies(q, s) for s in SUSPENSIONS},
            "amplitude": {s: {name: resp.amplitude[s][name] for name in fr.TABLE_OUTPUTS}
                          for s in ("sbds", "original")}}


def simulate_payload(p: SuspensionParameters, road: str, speed_kmh: float, duration_s: float, seed: int,
                     out: Path | None = None) -> dict[str, Any]:
    """Time-domain runs of the three suspensions on one ISO road (RMS + PSD figures)."""
    from scipy.signal import welch

    from firmware_sim.physics.roads import RoadSpec, generate_road
    from firmware_sim.physics.timedomain import Plant, simulate

    profile = generate_road(RoadSpec(road_class=road, speed_kmh=speed_kmh, duration_s=duration_s, seed=seed))
    rms, psd = {}, {}
    names = ("inertial_force", "sprung_acc", "dynamic_load", "deflection")
    for s in SUSPENSIONS:
        res = simulate(Plant.from_parameters(p, s), profile.zr_m)
        rms[s] = res.rms(names)
        for ch in ("sprung_acc", "inertial_force"):
            fpsd, pxx = welch(res.channels[ch], fs=res.rate_hz, nperseg=min(len(res.t_s), int(res.rate_hz * 4)))
            psd.setdefault(ch, {})[s] = pxx
    if out is not None:
        band = (fpsd > 0.2) & (fpsd <= 100)
        for ch, series in psd.items():
            plots.curves(out / f"psd_{ch}.png", fpsd[band], {s: v[band] for s, v in series.items()},
                         title=f"PSD of {plots.LABELS[ch]}, road {road} {speed_kmh:g} km/h {duration_s:g} s",
                         ylabel="PSD [unit^2/Hz]")
            write_csv(out / f"psd_{ch}.csv", ["freq_hz", *SUSPENSIONS],
                       [(fi, *(series[s][i] for s in SUSPENSIONS)) for i, fi in enumerate(fpsd) if band[i]])
        write_csv(out / "rms.csv", ["suspension", *names], [(s, *(rms[s][n] for n in names)) for s in SUSPENSIONS])
    return {"rms": rms, "road": {"class": road, "speed_kmh": speed_kmh, "duration_s": duration_s, "seed": seed}}


__all__ = ["SUSPENSIONS", "SWEEP_PARAMS", "UNITS", "freq_payload", "simulate_payload", "swept", "write_csv",
           "write_freq_figures"]
