#!/usr/bin/env python3
"""How much road preview the semi-active laws need: each law's figures against the preview's length.

Issue 13's target, RMS sprung acceleration at least 15 % below the best fixed damper on
every road, is reached by the ``mpc`` law with 0.1 s of road ahead (as shipped: the default
law), and by no law without one. This runs the one-process closed loop (the one
``sbds-theory tune --check`` uses: observer, sensors and circuit) with the laws' shipped
weights and a shorter and shorter preview, down to none: ``mpc`` (its shipped 0.2 s window,
the road past the preview predicted flat; a longer preview takes ``--mpc-set
horizon_s=0.3``) and ``lqr`` at the preview design's gains (``bench.tuning.PREVIEW_GAINS``). Each
cell is the mean over the seeds of the change against the fixed damper, with the
constraints of ``tune`` (load and deflection each at most 5 % higher, no more end-stop
engagements) marked where they fail. The figure (``--out``) plots each road's change
against the preview, an X where a constraint is missed.

Neither law is tuned again at the shorter previews: each point is the shipped design,
given less of the road (``--mpc-set`` changes the mpc law's parameters for every point).

    python scripts/preview_length.py [--previews 0,0.02,0.05,0.1,0.2] [--laws mpc,lqr]
        [--mpc-set w_deflection=1.0] [--seeds 1,2,3] [--duration-s 20] [--fixed-c 16798] [--jobs 2]
        [--out DIR]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench import tuning  # noqa: E402
from controller.daemon import parse_set_flags  # noqa: E402
from controller.laws import parse_law  # noqa: E402
from protocols.errors import ConfigError  # noqa: E402
from runtime.cli import ArgumentParser, add_debug_argument, list_of, run_main  # noqa: E402

#: Each law's settings besides the preview: mpc at its shipped weights, lqr at the preview design's.
LAW_GAINS: dict[str, dict[str, float]] = {"mpc": {}, "lqr": dict(tuning.PREVIEW_GAINS)}
#: The best fixed damper of ``sbds-theory tune`` on D60, E40, F20, seeds 1-3, 20 s, with SBDS [N*s/m] (tuned).
FIXED_C = 16798.0


def _cell(change: dict[str, float]) -> str:
    """A table cell: the sprung acceleration's change, and the constraints' figures where one is missed."""
    text = f"{change['sprung_acc']:+.2f} %"
    if tuning.meets_constraints(change):
        return text
    return text + (f" (missed: load {change['dynamic_load']:+.1f} %, deflection {change['deflection']:+.1f} %, "
                   f"end stops {change['stop_engagements']:+.0f})")


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--previews", type=list_of("--previews", float, "numbers >= 0 (s)", lambda v: v >= 0.0),
                   default=(0.0, 0.02, 0.05, 0.1, 0.2), help="road previews [s], comma-separated, each within "
                                                              "the laws' window (default 0,0.02,0.05,0.1,0.2)")
    p.add_argument("--laws", default="mpc,lqr", help=f"laws, comma-separated ({', '.join(LAW_GAINS)})")
    p.add_argument("--roads", default=tuning.BENCH_ROADS_TEXT,
                   help=f"CLASS+km/h, comma-separated (default {tuning.BENCH_ROADS_TEXT})")
    p.add_argument("--seeds", type=list_of("--seeds", int, "integers >= 0", lambda v: v >= 0), default=(1, 2, 3),
                   help="road and noise seeds (default 1,2,3)")
    p.add_argument("--duration-s", type=float, default=20.0, help="road length [s] (default 20)")
    p.add_argument("--fixed-c", type=float, default=FIXED_C, help=f"the fixed damper judged against [N*s/m] "
                                                                   f"(default {FIXED_C:g}, tuned)")
    p.add_argument("--mpc-set", action="append", default=[], metavar="NAME=VALUE",
                   help="one of the mpc law's parameters for every run (repeatable; e.g. w_deflection=1.0)")
    p.add_argument("--jobs", type=int, default=2, help="runs in parallel (processes; default 2)")
    p.add_argument("--out", type=Path, default=None, help="where the figure goes (default: none)")
    add_debug_argument(p)
    return p


def _mpc_settings(items: Sequence[str]) -> dict[str, Any]:
    """``--mpc-set`` items as the mpc law's parameters (the preview is the study's own)."""
    out: dict[str, Any] = {}
    for item in items:
        name, sep, _ = item.partition("=")
        if not sep or not name.strip():
            raise ConfigError(f"{item!r}; allowed: NAME=VALUE, e.g. w_deflection=1.0", key="--mpc-set")
        if name.strip() == "preview_s":
            raise ConfigError("preview_s is what the study varies; allowed: --previews", key="--mpc-set")
        out.update(parse_set_flags([item]))
    return out


def _check(law: str, params: dict[str, Any], flag: str) -> None:
    """Build ``law`` with ``params``, or one line naming ``flag`` and what is wrong."""
    try:
        parse_law(law, params)
    except ConfigError as exc:
        raise ConfigError(f"{law} law: {exc}", key=flag) from None


def _main(args: argparse.Namespace) -> int:
    previews = tuple(sorted(set(args.previews)))
    laws = tuple(name.strip() for name in args.laws.split(",") if name.strip())
    if not laws or any(name not in LAW_GAINS for name in laws):
        raise ConfigError(f"--laws {args.laws!r}; allowed: {', '.join(LAW_GAINS)}", key="--laws")
    if args.mpc_set and "mpc" not in laws:
        raise ConfigError(f"--mpc-set with --laws {args.laws}; allowed: laws that include mpc", key="--mpc-set")
    gains = {**LAW_GAINS, "mpc": _mpc_settings(args.mpc_set)}
    # Every bad value is told before any run, naming its flag.
    _check("fixed", {"c": args.fixed_c}, "--fixed-c")
    for law in laws:
        for preview in previews:
            _check(law, {**gains[law], "preview_s": preview}, "--mpc-set" if law == "mpc" and args.mpc_set
                   else "--previews")
    settings = tuning.Settings(tuning.parse_roads(args.roads), seeds=args.seeds, duration_s=args.duration_s,
                               jobs=args.jobs)
    labels = [road.label for road in settings.roads]
    rows: dict[str, dict[float, dict[str, dict[str, float]]]] = {law: {} for law in laws}
    total, t0 = len(laws) * len(previews), time.monotonic()
    with tuning.Evaluator(settings) as evaluator:
        reference = evaluator.figures("fixed", {"c": args.fixed_c})
        for law in laws:
            for preview in previews:
                figures = evaluator.figures(law, {**gains[law], "preview_s": preview})
                rows[law][preview] = tuning.score(figures, reference).change_pct
                done = sum(len(r) for r in rows.values())
                elapsed = time.monotonic() - t0
                print(f"  [{done}/{total}] {law} preview {preview:g} s: "
                      + ", ".join(f"{label} {rows[law][preview][label]['sprung_acc']:+.2f} %" for label in labels)
                      + f" (elapsed {elapsed / 60:.1f} min, ETA {elapsed / done * (total - done) / 60:.1f} min)",
                      flush=True)
    print(f"\nRMS sprung acceleration against the fixed damper ({args.fixed_c:g} N*s/m), mean of seeds "
          f"{','.join(map(str, args.seeds))}, {args.duration_s:g} s, with SBDS; in brackets a cell's constraints "
          "where it misses one")
    print(f"| law | preview [s] | {' | '.join(labels)} |")
    print("|---|---|" + "---|" * len(labels))
    for law in laws:
        for preview in previews:
            change = rows[law][preview]
            print(f"| {law} | {preview:g} | " + " | ".join(_cell(change[label]) for label in labels) + " |")
    if args.out is not None:
        print(f"figure: {write_figure(args.out / 'preview_length.png', rows, labels)}")
    return 0


def write_figure(path: Path, rows: dict[str, dict[float, dict[str, dict[str, float]]]],
                 labels: Sequence[str]) -> Path:
    """Each law's and road's RMS sprung acceleration change against the preview (a colour
    per road, mpc solid, lqr dashed), the cells that miss a constraint crossed, and the
    -15 % target."""
    from bench import plots

    series: dict[str, tuple[list[float], list[float]]] = {}
    styles: dict[str, str] = {}
    colours: dict[str, str] = {"target -15 %": "black"}
    for law in rows:
        previews = sorted(rows[law])
        for label, colour in zip(labels, ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple")):
            name = f"{law} {label}"
            series[name] = ([1e3 * p for p in previews], [rows[law][p][label]["sprung_acc"] for p in previews])
            styles[name], colours[name] = ("o-" if law == "mpc" else "s--"), colour
            missed = [p for p in previews if not tuning.meets_constraints(rows[law][p][label])]
            if missed:  # drawn over the line, out of the legend
                series[f"_{name} missed"] = ([1e3 * p for p in missed],
                                             [rows[law][p][label]["sprung_acc"] for p in missed])
                styles[f"_{name} missed"], colours[f"_{name} missed"] = "X", "black"
    top = 1e3 * max(max(r) for r in rows.values())
    series["target -15 %"], styles["target -15 %"] = ([0.0, top], [-15.0, -15.0]), ":"
    return plots.xy(path, series, title="How much road preview the laws need (with SBDS; X: a constraint missed)",
                    xlabel="road preview [ms]", ylabel="RMS sprung acceleration against the fixed damper [%]",
                    styles=styles, colours=colours)


def main(argv: Sequence[str] | None = None) -> int:
    return run_main(_main, build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
