"""The run report: ``report.md``, a self-contained ``report.html`` and ``results.json``.

What a person reads first after a campaign (SYSTEM.md "What a run leaves behind"): the
comparison tables with against without the SBDS, the figures, what was measured against
theory, the loop timing and every fault and DAQ gap. Both documents are rendered from one
list of blocks, so they say the same; the HTML embeds its figures as base64 PNG and loads
nothing from anywhere (no scripts, fonts or style sheets outside the file).
"""

from __future__ import annotations

import base64
import dataclasses
import datetime
import html
import json
import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench import plots  # sets the Agg backend before pyplot is imported
from bench.analysis import OUTPUTS, UNITS, WELCH_OVERLAP, WELCH_SEGMENT_S, TestAnalysis, TestData, analyse_all, \
    results_json
from firmware_sim.physics import frequency as fr
from firmware_sim.physics.network import build_network
from firmware_sim.physics.parameters import SuspensionParameters, load_parameters

import matplotlib.pyplot as plt  # noqa: E402  (after bench.plots chose the backend)

#: Sub-folder of the run directory holding the PNG figures.
FIGURES_DIR = "figures"

_CSS = """
body { font-family: sans-serif; max-width: 1100px; margin: 2em auto; padding: 0 1em; color: #222; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.9em; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.6em; text-align: right; }
th { background: #eee; } td:first-child, th:first-child { text-align: left; }
img { max-width: 100%; } figure { margin: 1em 0; } figcaption { font-size: 0.85em; color: #555; }
code { background: #f4f4f4; padding: 0 0.2em; }
"""


# -- blocks: one content model, two renderers ------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Block:
    kind: str  # "h1", "h2", "h3", "p", "ul", "table", "img"
    text: str = ""
    items: tuple[str, ...] = ()
    header: tuple[str, ...] = ()
    rows: tuple[tuple[str, ...], ...] = ()
    path: Path | None = None


def _md(blocks: Sequence[_Block], run_dir: Path) -> str:
    out: list[str] = []
    for b in blocks:
        if b.kind in ("h1", "h2", "h3"):
            out.append("#" * int(b.kind[1]) + " " + b.text)
        elif b.kind == "p":
            out.append(b.text)
        elif b.kind == "ul":
            out.append("\n".join(f"- {i}" for i in b.items))
        elif b.kind == "table":
            def row(cells: Sequence[str]) -> str:
                return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"

            lines = [row(b.header), "|" + "---|" * len(b.header)] + [row(r) for r in b.rows]
            out.append("\n".join(lines))
        elif b.kind == "img" and b.path is not None:
            out.append(f"![{b.text}]({b.path.relative_to(run_dir).as_posix()})\n\n*{b.text}*")
    return "\n\n".join(out) + "\n"


def _data_uri(path: Path) -> str:
    payload = base64.b64encode(path.read_bytes()).decode("ascii")
    # A base64 run may spell "http" by chance; a newline inside it keeps the file free of
    # that string while browsers ignore it (URL parsers strip ASCII newlines, and
    # forgiving-base64 decoding strips whitespace).
    payload = re.sub(r"(?i)(ht)(tp)", "\\1\n\\2", payload)
    return "data:image/png;base64," + payload


def _html(blocks: Sequence[_Block], title: str) -> str:
    e = html.escape
    out = ["<!DOCTYPE html>", "<html lang=\"en\"><head><meta charset=\"utf-8\">", f"<title>{e(title)}</title>",
           f"<style>{_CSS}</style></head><body>"]
    for b in blocks:
        if b.kind in ("h1", "h2", "h3"):
            out.append(f"<{b.kind}>{e(b.text)}</{b.kind}>")
        elif b.kind == "p":
            out.append(f"<p>{e(b.text)}</p>")
        elif b.kind == "ul":
            out.append("<ul>" + "".join(f"<li>{e(i)}</li>" for i in b.items) + "</ul>")
        elif b.kind == "table":
            head = "".join(f"<th>{e(h)}</th>" for h in b.header)
            body = "".join("<tr>" + "".join(f"<td>{e(c)}</td>" for c in r) + "</tr>" for r in b.rows)
            out.append(f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")
        elif b.kind == "img" and b.path is not None:
            out.append(f"<figure><img alt=\"{e(b.text)}\" src=\"{_data_uri(b.path)}\">"
                       f"<figcaption>{e(b.text)}</figcaption></figure>")
    out.append("</body></html>")
    return "\n".join(out) + "\n"


# -- formatting ------------------------------------------------------------------------------------


def _f(x: float | None, digits: int = 4) -> str:
    if x is None or not math.isfinite(float(x)):
        return "-"
    return f"{float(x):.{digits}g}"


def _pct(x: float | None) -> str:
    if x is None or not math.isfinite(float(x)):
        return "-"
    return f"{float(x):+.2f}"


def _change_pct(sbds: float | None, original: float | None) -> float | None:
    if sbds is None or original is None or not original:
        return None
    return 100.0 * (sbds / original - 1.0)


def _on_grid(target_hz: np.ndarray, freq_hz: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``values`` interpolated log-log onto ``target_hz`` (NaN outside their range)."""
    ok = (freq_hz > 0) & np.isfinite(values) & (values > 0)
    if ok.sum() < 2:
        return np.full(len(target_hz), np.nan)
    out = np.exp(np.interp(np.log(target_hz), np.log(freq_hz[ok]), np.log(values[ok]), left=np.nan,
                           right=np.nan))
    return out


def _stem(a: TestAnalysis) -> str:
    suffix = f"_{a.configuration}"
    return a.name[:-len(suffix)] if a.name.endswith(suffix) else a.name


def _pairs(analyses: Sequence[TestAnalysis], protocols: Sequence[str]
           ) -> list[tuple[str, TestAnalysis | None, TestAnalysis | None]]:
    """(stem, sbds, original) per test stem of the given protocols, in first-seen order."""
    found: dict[str, dict[str, TestAnalysis]] = {}
    for a in analyses:
        if a.protocol in protocols:
            found.setdefault(_stem(a), {})[a.configuration] = a
    return [(stem, d.get("sbds"), d.get("original")) for stem, d in found.items()]


# -- sections --------------------------------------------------------------------------------------


def _overview(analyses: Sequence[TestAnalysis], tests: Sequence[TestData]) -> list[_Block]:
    duration = {t.name: t.duration_s for t in tests}
    rows = tuple((a.name, a.protocol, a.configuration, _f(duration.get(a.name), 3), _f(a.settle_s, 3),
                  str(len(a.faults)), str(len(a.gaps))) for a in analyses)
    return [_Block("h2", "Tests"),
            _Block("table", header=("test", "protocol", "configuration", "recorded [s]", "settle skipped [s]",
                                    "faults", "DAQ gaps"), rows=rows)]


def _comparison(analyses: Sequence[TestAnalysis]) -> list[_Block]:
    pairs = [p for p in _pairs(analyses, ("random_road", "frequency_point", "replay", "force_displacement"))
             if p[1] is not None and p[2] is not None and p[1].rms and p[2].rms]
    if not pairs:
        return [_Block("h2", "With against without SBDS"),
                _Block("p", "No test ran in both configurations.")]
    header = ["test"] + [f"{o} [{UNITS[o]}] sbds / original / change %" for o in OUTPUTS]
    rows = []
    for stem, s, o in pairs:
        assert s is not None and o is not None
        cells = [stem]
        for out in OUTPUTS:
            cells.append(f"{_f(s.rms[out])} / {_f(o.rms[out])} / {_pct(_change_pct(s.rms[out], o.rms[out]))}")
        rows.append(tuple(cells))
    return [_Block("h2", "With against without SBDS (RMS after settling)"),
            _Block("p", "Percent change = 100 (SBDS / original - 1): negative means the SBDS lowers the output."),
            _Block("table", header=tuple(header), rows=tuple(rows))]


def _psd_figures(analyses: Sequence[TestAnalysis], params: SuspensionParameters, fig_dir: Path) -> list[_Block]:
    blocks: list[_Block] = []
    for stem, s, o in _pairs(analyses, ("random_road", "replay")):
        present = {c: a for c, a in (("sbds", s), ("original", o)) if a is not None and a.spectra is not None}
        if not present:
            continue
        any_a = next(iter(present.values()))
        assert any_a.spectra is not None
        f = any_a.spectra.freq_hz
        band = (f > 0.2) & (f <= 100.0)
        for out in ("sprung_acc", "inertial_acc"):
            # Records of unequal length have unequal Welch grids: show both on the first one's.
            series = {c: _on_grid(f[band], a.spectra.freq_hz, a.spectra.psd[out]) for c, a in present.items()
                      if a.spectra is not None}
            marks = {c: [x for x in (a.key_frequencies.test_hz if a.key_frequencies else ()) if x]
                     for c, a in present.items()} if out == "sprung_acc" else None
            path = plots.curves(fig_dir / f"psd_{stem}_{out}.png", f[band], series,
                                title=f"PSD of {plots.LABELS[out]}, {stem}", ylabel=f"PSD [({UNITS[out]})^2/Hz]",
                                marks=marks)
            blocks.append(_Block("img", f"{stem}: PSD of {plots.LABELS[out]}, SBDS against original "
                                        f"(Welch {any_a.spectra.resolution_hz:.3g} Hz, "
                                        f"{any_a.spectra.segments} segment(s))", path=path))
        # Transmissibility against theory: where the key frequencies are read.
        series, marks = {}, {}
        grids = [a.key_frequencies.freq_hz for a in present.values()
                 if a.key_frequencies is not None and len(a.key_frequencies.freq_hz)]
        grid = grids[0] if grids else np.zeros(0)
        for c, a in present.items():
            kf = a.key_frequencies
            if kf is None or not len(kf.freq_hz):
                continue
            series[f"{c} test"] = _on_grid(grid, kf.freq_hz, np.sqrt(kf.transmissibility))
            marks[f"{c} test"] = [x for x in kf.test_hz if x]
        if series:
            for c in present:
                h = fr.frequency_response(build_network(params, c), grid, ["sprung_acc"])["sprung_acc"]
                series[f"{c} theory"] = np.abs(h)
                marks[f"{c} theory"] = list(fr.main_frequencies(params, c))
            path = plots.curves(fig_dir / f"transmissibility_{stem}.png", grid, series,
                                title=f"sprung mass acceleration per unit road velocity, {stem}",
                                ylabel="|H1| [(m/s^2)/(m/s)]", marks=marks)
            blocks.append(_Block("img", f"{stem}: |H1| = |G_vy / G_vv| smoothed 1/8 octave (test) against "
                                        "theory; dots: key frequencies", path=path))
    if blocks:
        blocks.insert(0, _Block("h2", "Spectra (random roads and replays)"))
    return blocks


def _key_frequency_table(analyses: Sequence[TestAnalysis]) -> list[_Block]:
    rows = []
    for a in analyses:
        kf = a.key_frequencies
        if kf is None:
            continue
        rows.append((a.name, _f(kf.theory_hz[0]), _f(kf.test_hz[0]), _pct(kf.error_pct[0]), _f(kf.theory_hz[1]),
                     _f(kf.test_hz[1]), _pct(kf.error_pct[1]),
                     " / ".join(_f(x) for x in kf.psd_paired_hz), f"{kf.band_hz[0]:.3g}-{kf.band_hz[1]:.3g}",
                     _f(kf.resolution_hz, 3)))
    if not rows:
        return []
    return [_Block("h2", "Key frequencies: test against theory"),
            _Block("p", "Test: peaks of the sprung mass acceleration per unit road velocity (H1, Welch "
                        f"{WELCH_SEGMENT_S:g} s Hann segments, {WELCH_OVERLAP:.0%} overlap, smoothed 1/8 octave), "
                        "each within a factor 1.2 of its theory mode; '-' = no peak there (e.g. a mode above the "
                        "road's band). Theory: frequency.main_frequencies of the same configuration (linear: "
                        "the SBDS end stops are not in it). Error = 100 (test / theory - 1). The bare-PSD column "
                        "applies the same pairing to the acceleration PSD itself."),
            _Block("table", header=("test", "theory f1 [Hz]", "test f1 [Hz]", "error f1 %", "theory f2 [Hz]",
                                    "test f2 [Hz]", "error f2 %", "bare PSD f1 / f2 [Hz]", "band [Hz]",
                                    "resolution [Hz]"), rows=tuple(rows))]


def _frequency_points(analyses: Sequence[TestAnalysis], fig_dir: Path) -> list[_Block]:
    points = [a for a in analyses if a.frequency_point is not None]
    if not points:
        return []
    rows = []
    for a in points:
        fp = a.frequency_point
        assert fp is not None
        rows.append((a.name, _f(fp.frequency_hz), _f(fp.exciter_velocity_amplitude_mps, 3),
                     *(f"{_f(fp.amplitude.get(o))} / {_f(fp.theory.get(o))} / {_pct(fp.error_pct.get(o))}"
                       for o in ("sprung_acc", "dynamic_load", "deflection", "inertial_acc")),
                     f"{_f(fp.transmissibility)} / {_f(fp.transmissibility_theory)} / "
                     f"{_pct(fp.transmissibility_error_pct)}", _f(fp.stroke_probability, 3)))
    blocks = [_Block("h2", "Frequency points: amplitudes test / theory / error %"),
              _Block("p", "Fundamental amplitudes after settling against |H(f)| V with the measured exciter velocity "
                          "amplitude V; with the SBDS, where |H_zh-zu| V exceeds the stroke, the probability method "
                          "(P < 1) mixes in the original's amplitudes. Transmissibility = |zs / zr|."),
              _Block("table", header=("test", "f [Hz]", "V [m/s]", "sprung_acc [m/s^2]", "dynamic_load [-]",
                                      "deflection [m]", "inertial_acc [m/s^2]", "|zs/zr| [-]", "P"),
                     rows=tuple(rows))]
    comp = []
    for stem, s, o in _pairs(points, ("frequency_point",)):
        if s is None or o is None or s.frequency_point is None or o.frequency_point is None:
            continue
        sa, oa = s.frequency_point.amplitude, o.frequency_point.amplitude
        comp.append((stem, *(_pct(_change_pct(sa.get(out), oa.get(out))) for out in OUTPUTS)))
    if comp:
        blocks += [_Block("h3", "With against without SBDS at the frequency points (amplitude change %)"),
                   _Block("table", header=("test", *OUTPUTS), rows=tuple(comp))]
    fig, ax = plt.subplots(figsize=(7.0, 4.5))
    for conf in ("sbds", "original"):
        sel = sorted((a.frequency_point for a in points if a.configuration == conf and a.frequency_point),
                     key=lambda p: p.frequency_hz)
        if not sel:
            continue
        f = [p.frequency_hz for p in sel]
        colour = plots.COLOURS[conf]
        ax.plot(f, [p.amplitude["sprung_acc"] / p.exciter_velocity_amplitude_mps for p in sel], "o", color=colour,
                label=f"{conf} test")
        ax.plot(f, [p.theory["sprung_acc"] / p.exciter_velocity_amplitude_mps for p in sel], "--", color=colour,
                label=f"{conf} theory")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("sprung mass acceleration / V [(m/s^2)/(m/s)]")
    ax.set_title("frequency points: sprung mass acceleration per unit exciter velocity")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig_dir.mkdir(parents=True, exist_ok=True)
    path = fig_dir / "frequency_points.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    blocks.append(_Block("img", "Frequency points: test (dots) against theory (dashed)", path=path))
    return blocks


def _loops(analyses: Sequence[TestAnalysis], fig_dir: Path) -> list[_Block]:
    loops = [a for a in analyses if a.loop is not None]
    if not loops:
        return []
    rows = tuple((a.name, _f(a.loop.frequency_hz), _f(a.loop.travel_amplitude_m * 1e3), _f(a.loop.force_amplitude_n),
                  _f(a.loop.energy_per_cycle_j), _f(a.loop.equivalent_damping_n_s_per_m), str(a.loop.cycles))
                 for a in loops if a.loop is not None)
    series = {f"{a.configuration} {_stem(a)}": (a.loop.travel_m * 1e3, a.loop.force_n / 1e3)
              for a in loops if a.loop is not None}
    path = plots.xy(fig_dir / "force_displacement.png", series, title="absorber force against travel "
                    "(sprung mass fixed, torsion bar off)", xlabel="travel zs - zu [mm]", ylabel="absorber force [kN]")
    return [_Block("h2", "Force-displacement loops"),
            _Block("p", "Last whole cycles; loop area = energy dissipated per cycle; equivalent damping = "
                        "E / (pi w X^2), the viscous damper dissipating the same at that travel."),
            _Block("table", header=("test", "f [Hz]", "travel amplitude [mm]", "force amplitude [N]",
                                    "energy per cycle [J]", "equivalent damping [N*s/m]", "cycles"), rows=rows),
            _Block("img", "Absorber force against travel, with and without SBDS", path=path)]


def _buffer(analyses: Sequence[TestAnalysis], tests: Mapping[str, TestData], fig_dir: Path) -> list[_Block]:
    ids = [a for a in analyses if a.identified is not None]
    if not ids:
        return []
    blocks = [_Block("h2", "SBDS buffer characterisation"),
              _Block("p", "Least squares on F = k x + c v + F0 over the cycles after the ramp (buffer coordinate), "
                          "converted to the suspension coordinate with hb. Shipped: firmware_sim/physics/buffer.toml; "
                          "model: the SBDS of suspension.toml (kh, ch).")]
    for a in ids:
        ib = a.identified
        assert ib is not None
        blocks.append(_Block("table", header=("quantity", "identified", "shipped / model", "error %"), rows=(
            ("k buffer [N/m]", _f(ib.k_n_per_m, 6), _f(ib.shipped_kb_n_per_m, 6), _pct(ib.k_error_pct)),
            ("c buffer [N*s/m]", _f(ib.c_ns_per_m, 6), _f(ib.shipped_cb_ns_per_m, 6), _pct(ib.c_error_pct)),
            (f"hb k suspension [N/m] (hb = {ib.hb:g})", _f(ib.k_suspension_n_per_m, 6), _f(ib.model_kh_n_per_m, 6),
             _pct(_change_pct(ib.k_suspension_n_per_m, ib.model_kh_n_per_m))),
            ("hb c suspension [N*s/m]", _f(ib.c_suspension_ns_per_m, 6), _f(ib.model_ch_ns_per_m, 6),
             _pct(_change_pct(ib.c_suspension_ns_per_m, ib.model_ch_ns_per_m))),
            ("fit residual RMS [N]", _f(ib.residual_rms_n), "-", "-"))))
        t = tests.get(a.name)
        if t is not None and "buffer_disp" in t.channels:
            i0 = int(round(a.settle_s * t.rate_hz))
            path = plots.xy(fig_dir / f"buffer_{a.name}.png",
                            {"measured": (t.channel("buffer_disp")[i0:] * 1e3, t.channel("buffer_force")[i0:] / 1e3)},
                            title=f"SBDS buffer alone: k = {ib.k_n_per_m / 1e3:.1f} N/mm, "
                                  f"c = {ib.c_ns_per_m:.0f} N*s/m",
                            xlabel="buffer displacement [mm]", ylabel="buffer force [kN]")
            blocks.append(_Block("img", f"{a.name}: buffer force against displacement", path=path))
    return blocks


def _duty(analyses: Sequence[TestAnalysis], fig_dir: Path) -> list[_Block]:
    sweeps = [a for a in analyses if a.duty_sweep is not None and len(a.duty_sweep.duty)]
    if not sweeps:
        return []
    blocks = [_Block("h2", "Damping against duty"),
              _Block("p", "Measured: in-phase absorber force over velocity per duty (least squares on "
                          "F = c v + m dv/dt + F0). Model: controller/damping.py, eqs. 30-31 (no diode drops).")]
    for a in sweeps:
        ds = a.duty_sweep
        assert ds is not None
        rows = tuple((_f(d, 3), _f(m), _f(c), _pct(e), _f(v, 3)) for d, m, c, e, v in
                     zip(ds.duty, ds.measured_n_s_per_m, ds.model_n_s_per_m, ds.error_pct, ds.velocity_amplitude_mps))
        path = plots.xy(fig_dir / f"duty_{a.name}.png",
                        {"measured": (ds.duty, ds.measured_n_s_per_m / 1e3), "model (eq. 31)": (ds.duty,
                                                                                         ds.model_n_s_per_m / 1e3)},
                        title=f"damping against duty, {a.name} ({ds.mode})", xlabel="duty [-]",
                        ylabel="damping [kN*s/m]", styles={"measured": "o", "model (eq. 31)": "-"})
        blocks += [_Block("h3", a.name),
                   _Block("table", header=("duty", "measured [N*s/m]", "model [N*s/m]", "error %",
                                           "velocity amplitude [m/s]"), rows=rows),
                   _Block("img", f"{a.name}: damping against duty, measured against model", path=path)]
    return blocks


def _flatten(d: Mapping[str, Any], prefix: str = "") -> list[tuple[str, str]]:
    out: list[tuple[str, str]] = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out += _flatten(v, key + ".")
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            out.append((key, _f(v, 5)))
        else:
            out.append((key, str(v)))
    return out


def _timing(timing: Mapping[str, Any] | None) -> list[_Block]:
    blocks = [_Block("h2", "Loop timing")]
    if not timing:
        return blocks + [_Block("p", "No timing figures were given for this run.")]
    return blocks + [_Block("p", "Controller loop figures as recorded by the run (period error percentiles, "
                                 "overruns, latency)."),
                     _Block("table", header=("figure", "value"), rows=tuple(_flatten(timing)))]


def _faults(analyses: Sequence[TestAnalysis], faults: Sequence[str]) -> list[_Block]:
    items = [f"run: {f}" for f in faults]
    for a in analyses:
        items += [f"{a.name}: fault: {f}" for f in a.faults]
        items += [f"{a.name}: DAQ gap {g0:.4f} s .. {g1:.4f} s ({(g1 - g0) * 1e3:.1f} ms)" for g0, g1 in a.gaps]
    blocks = [_Block("h2", "Faults and DAQ gaps")]
    return blocks + ([_Block("ul", items=tuple(items))] if items else [_Block("p", "none")])


def _notes(analyses: Sequence[TestAnalysis], tests: Sequence[TestData]) -> list[_Block]:
    items = [n for a in analyses for n in a.notes]
    synth = [t.name for t in tests if t.meta.get("synthesized")]
    if synth:
        items.insert(0, f"{len(synth)} test(s) were synthesized from the firmware_sim physics, not measured on "
                        f"the HIL: {', '.join(synth)}")
    engaged = [(t.name, t.meta["stop_engagements"]) for t in tests if t.meta.get("stop_engagements")]
    if engaged:
        items.append("SBDS end stops engaged (linear theory does not include them): "
                     + ", ".join(f"{n} {k}x" for n, k in engaged))
    return [_Block("h2", "Notes"), _Block("ul", items=tuple(items))] if items else []


# -- entry point -----------------------------------------------------------------------------------


def write_report(run_dir: str | Path, tests: Sequence[TestData], analyses: Sequence[TestAnalysis] | None = None, *,
                 campaign: Any = None, timing: Mapping[str, Any] | None = None, faults: Sequence[str] = (),
                 params: SuspensionParameters | None = None) -> tuple[Path, Path, Path]:
    """Write ``report.md``, ``report.html`` and ``results.json`` (figures in ``figures/``) into ``run_dir``.

    Parameters
    ----------
    run_dir : path
        The run directory (created if missing).
    tests : sequence of TestData
        The recordings.
    analyses : sequence of TestAnalysis, optional
        Their analyses, in the same order (computed when None).
    campaign : Campaign, optional
        The campaign run (its name and description head the report).
    timing : mapping, optional
        Loop timing figures (e.g. ``{"period_error_us": {"p50": .., "p99": .., "max": ..},
        "overruns": 0, "latency_us": {..}}``), shown as given; nested mappings flatten.
    faults : sequence of str
        Faults of the run as a whole (each test's own are in its recording).
    params : SuspensionParameters, optional
        Theory parameters (default: shipped).

    Returns
    -------
    tuple of Path
        ``(report.md, report.html, results.json)``.

    Raises
    ------
    RecordError
        A recording lacks a channel its protocol needs (when analyses are computed here).
    """
    run = Path(run_dir)
    fig_dir = run / FIGURES_DIR
    fig_dir.mkdir(parents=True, exist_ok=True)
    p = params or load_parameters()
    an = list(analyses) if analyses is not None else analyse_all(tests, p)
    by_name = {t.name: t for t in tests}
    title = f"SBDS bench report: {getattr(campaign, 'name', None) or run.name}"
    blocks = [_Block("h1", title),
              _Block("p", f"Generated {datetime.datetime.now().isoformat(timespec='seconds')}; run directory "
                          f"{run.name}; {len(an)} test run(s)."
                          + (f" {campaign.description}" if getattr(campaign, "description", "") else ""))]
    blocks += _overview(an, tests)
    blocks += _comparison(an)
    blocks += _key_frequency_table(an)
    blocks += _psd_figures(an, p, fig_dir)
    blocks += _frequency_points(an, fig_dir)
    blocks += _loops(an, fig_dir)
    blocks += _buffer(an, by_name, fig_dir)
    blocks += _duty(an, fig_dir)
    blocks += _timing(timing)
    blocks += _faults(an, faults)
    blocks += _notes(an, tests)
    md_path, html_path, json_path = run / "report.md", run / "report.html", run / "results.json"
    md_path.write_text(_md(blocks, run), encoding="utf-8")
    html_path.write_text(_html(blocks, title), encoding="utf-8")
    results = results_json(an, p)
    results["campaign"] = {"name": getattr(campaign, "name", None),
                           "description": getattr(campaign, "description", None)}
    results["faults"] = list(faults)
    if timing:
        results["timing"] = json.loads(json.dumps(timing, default=float))
    json_path.write_text(json.dumps(results, indent=2, allow_nan=False), encoding="utf-8")
    return md_path, html_path, json_path


__all__ = ["FIGURES_DIR", "write_report"]
