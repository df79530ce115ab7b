"""Figures shared by the theory tools and the bench reports (matplotlib, Agg backend)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

#: One colour per suspension, the same in every figure.
COLOURS = {"ideal": "tab:green", "original": "tab:red", "sbds": "tab:blue", "sbds2": "tab:purple"}

LABELS = {
    "sprung_acc": "sprung mass acceleration",
    "dynamic_load": "relative dynamic load",
    "deflection": "dynamic deflection",
    "inertial_acc": "inertial mass acceleration",
    "inertial_force": "inertial force",
    "absorber_force": "absorber force",
    "sbds_deformation": "SBDS deformation",
}


def curves(path: Path, freq_hz: np.ndarray, series: Mapping[str, np.ndarray], *, title: str, ylabel: str,
           marks: Mapping[str, Sequence[float]] | None = None, crossings: Sequence[float] = (),
           logy: bool = True) -> Path:
    """Overlay amplitude (or PSD) curves on log axes, marking peaks and crossings.

    Parameters
    ----------
    path : Path
        PNG to write.
    freq_hz : ndarray
    series : mapping
        Label -> values (labels that name a suspension get its colour).
    marks : mapping, optional
        Label -> frequencies to mark on that curve (main frequencies).
    crossings : sequence of float
        Frequencies where curves cross, marked with vertical dotted lines.
    """
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    for label, y in series.items():
        colour = COLOURS.get(label.split(" ")[0])
        ax.plot(freq_hz, y, label=label, color=colour, lw=1.4)
        for f in (marks or {}).get(label, ()):
            yi = np.interp(f, freq_hz, y)
            ax.plot([f], [yi], "o", color=colour, ms=5)
            ax.annotate(f"{f:.2f} Hz", (f, yi), textcoords="offset points", xytext=(4, 6), fontsize=7,
                        color=colour)
    for f in crossings:
        ax.axvline(f, color="0.5", ls=":", lw=1)
        ax.annotate(f"{f:.2f} Hz", (f, 0.02), xycoords=("data", "axes fraction"), xytext=(2, 0),
                    textcoords="offset points", fontsize=7, color="0.3", rotation=90)
    return _finish(fig, ax, path, title=title, xlabel="frequency [Hz]", ylabel=ylabel, logx=True, logy=logy)


def xy(path: Path, series: Mapping[str, tuple[np.ndarray, np.ndarray]], *, title: str, xlabel: str,
       ylabel: str, styles: Mapping[str, str] | None = None, colours: Mapping[str, str] | None = None,
       logx: bool = False, logy: bool = False) -> Path:
    """Plain x-y figure (force-displacement loops, damping against duty, frequency points, time traces).

    Parameters
    ----------
    path : Path
        PNG to write.
    series : mapping
        Label -> (x, y) (labels whose first word names a suspension get its colour).
    styles : mapping, optional
        Label -> matplotlib format (``"o"``, ``"--"``; default a line).
    colours : mapping, optional
        Label -> colour, over the suspension's (a label starting with ``_`` stays out of
        the legend).
    logx, logy : bool
        Logarithmic axes.
    """
    fig, ax = plt.subplots(figsize=(7.0, 4.5))
    for label, (x, y) in series.items():
        colour = (colours or {}).get(label, COLOURS.get(label.split(" ")[0]))
        ax.plot(x, y, (styles or {}).get(label, "-"), label=label, color=colour, lw=1.3)
    return _finish(fig, ax, path, title=title, xlabel=xlabel, ylabel=ylabel, logx=logx, logy=logy)


def _finish(fig: Any, ax: Any, path: Path, *, title: str, xlabel: str, ylabel: str, logx: bool,
            logy: bool) -> Path:
    """Axes, labels, grid and legend of every figure here; the PNG written and the figure closed."""
    if logx:
        ax.set_xscale("log")
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, which="both" if logx or logy else "major", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def panels(path: Path, panels: Sequence[tuple[str, Mapping[str, tuple[np.ndarray, np.ndarray]], Mapping[str, float]]],
           *, title: str, xlabel: str) -> Path:
    """Side-by-side x-y panels sharing an x axis (a sensitivity sweep: one output each).

    Parameters
    ----------
    panels : sequence
        Per panel: its y label, its series (label -> (x, y), drawn with markers) and its
        references (label -> y, drawn as dashed horizontal lines in the series' colours).
    """
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.8), squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, (ylabel, series, refs) in zip(axes[0], panels, strict=True):
        for i, (label, (x, y)) in enumerate(series.items()):
            ax.plot(x, y, "o-", label=label, color=colours[i % len(colours)], lw=1.3, ms=4)
        for i, (label, y) in enumerate(refs.items()):
            ax.axhline(y, ls="--", lw=1.0, color=colours[i % len(colours)], label=label)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def bars(path: Path, groups: Sequence[str], series: Mapping[str, Sequence[float]], *, title: str, ylabel: str,
         hatched: Mapping[str, Sequence[bool]] | None = None, lines: Mapping[str, float] | None = None) -> Path:
    """Grouped bars: one group per entry of ``groups``, one bar per series in each.

    Parameters
    ----------
    hatched : mapping, optional
        Series label -> per group, whether its bar is hatched (a condition broken).
    lines : mapping, optional
        Label -> level drawn as a dashed horizontal line (a target).
    """
    fig, ax = plt.subplots(figsize=(1.2 + 1.1 * len(groups), 4.2))
    width = 0.8 / max(len(series), 1)
    for j, (label, values) in enumerate(series.items()):
        drawn = ax.bar(np.arange(len(groups)) + (j - (len(series) - 1) / 2) * width, values, width, label=label)
        for bar, mark in zip(drawn, (hatched or {}).get(label, ())):
            if mark:
                bar.set_hatch("//")
    ax.axhline(0.0, color="0.3", lw=0.8)
    for label, level in (lines or {}).items():
        ax.axhline(level, color="tab:red", ls="--", lw=0.8, label=label)
    ax.set_xticks(np.arange(len(groups)), groups, rotation=20)
    return _finish(fig, ax, path, title=title, xlabel="", ylabel=ylabel, logx=False, logy=False)


def trade_off(path: Path, x: Sequence[float], y: Sequence[float], notes: Sequence[str], *, label: str, title: str,
              xlabel: str, ylabel: str, levels: Mapping[str, float] | None = None) -> Path:
    """Points of a sweep joined in order, each annotated (a Pareto front: one per weight),
    with reference levels as dashed horizontal lines."""
    fig, ax = plt.subplots(figsize=(7.0, 4.5))
    ax.plot(x, y, "o-", label=label, lw=1.3)
    for note, xi, yi in zip(notes, x, y):
        ax.annotate(note, (xi, yi), xytext=(4, 4), textcoords="offset points", fontsize=7)
    for name, level in (levels or {}).items():
        ax.axhline(level, color="0.4", ls="--", lw=1, label=name)
    return _finish(fig, ax, path, title=title, xlabel=xlabel, ylabel=ylabel, logx=False, logy=False)
