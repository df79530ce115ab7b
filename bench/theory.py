"""``sbds-theory``: frequency response, sweeps, time-domain simulation, calibration, duty sweep, tuning.

Each subcommand prints a readable table, writes PNG figures and CSV to ``--out DIR`` and,
with ``--json``, prints machine-readable results to stdout instead of the table.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench import plots
from bench.executor import add_executor_arguments, cluster_from_args, map_tasks
from bench.theory_report import write_theory_report
from bench.theory_results import (SUSPENSIONS, SWEEP_PARAMS, UNITS, freq_payload, simulate_payload, sweep_point,
                                  write_csv, write_freq_figures)
from firmware_sim.physics import calibration as cal
from firmware_sim.physics import frequency as fr
from firmware_sim.physics.parameters import PUBLIC_KEYS, SuspensionParameters, load_parameters
from protocols.errors import ConfigError
from runtime.cli import ArgumentParser, add_debug_argument, list_of, run_main



# -- helpers ---------------------------------------------------------------------------------


def _emit(args: argparse.Namespace, payload: Mapping[str, Any], text: str) -> None:
    if args.json:
        json.dump(payload, sys.stdout, allow_nan=False, default=float)
        sys.stdout.write("\n")
    else:
        print(text)


def _out(args: argparse.Namespace) -> Path:
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ConfigError("--out must be a directory", file=str(out))
    out.mkdir(parents=True, exist_ok=True)
    return out


def _table(rows: Sequence[Sequence[Any]], header: Sequence[str]) -> str:
    cells = [[str(h) for h in header]] + [[c if isinstance(c, str) else f"{c:.4g}" for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths))) for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _positive(name: str) -> Callable[[str], float]:
    def conv(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not np.isfinite(v) or v <= 0:
            raise argparse.ArgumentTypeError(f"{name} must be a finite number > 0, got {text!r}")
        return v
    return conv


def _int_in(name: str, lo: int, hi: int) -> Callable[[str], int]:
    def conv(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer in {lo}..{hi}, got {text!r}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{name} must be an integer in {lo}..{hi}, got {text!r}")
        return v
    return conv


def _params(args: argparse.Namespace) -> SuspensionParameters:
    return load_parameters(args.params)


def _velocity(args: argparse.Namespace) -> float:
    v = getattr(args, "velocity_amplitude", None)
    return cal.load_velocity_amplitude() if v is None else v


# -- subcommands -----------------------------------------------------------------------------


def cmd_params(args: argparse.Namespace) -> int:
    p = _params(args)
    q = p.as_quantities()
    payload = {k: {"value": q[k].value, "unit": q[k].unit, "source": q[k].source} for k in PUBLIC_KEYS}
    rows = [(k, q[k].value, q[k].unit, q[k].source, q[k].note) for k in PUBLIC_KEYS]
    _emit(args, payload, _table(rows, ("key", "value", "unit", "source", "note")))
    return 0


def cmd_freq(args: argparse.Namespace) -> int:
    p, v = _params(args), _velocity(args)
    payload = freq_payload(p, v)
    write_freq_figures(_out(args), payload)
    rows = [(s, *payload["main_frequencies_hz"][s]) for s in SUSPENSIONS]
    cross = payload["crossings_hz"]["sprung_acc"]["ideal_original"]
    text = (_table(rows, ("suspension", "f1 [Hz]", "f2 [Hz]"))
            + f"\nsprung mass acceleration, ideal/original crossings: {', '.join(f'{c:.2f} Hz' for c in cross)}"
            + f"\nfigures and CSV in {args.out}")
    _emit(args, payload, text)
    return 0


def _table_rows(table: Mapping[str, Mapping[str, float]]) -> list[tuple[Any, ...]]:
    return [(out, t["sbds_vs_original_pct"], cal.TABLE6_PCT[out][0], t["sbds_vs_ideal_pct"], cal.TABLE6_PCT[out][1])
            for out, t in table.items()]


TABLE_HEADER = ("output", "vs original [%]", "paper", "vs ideal [%]", "paper")


def cmd_table(args: argparse.Namespace) -> int:
    p, v = _params(args), _velocity(args)
    table = fr.mean_amplitude_table(p, v)
    out = _out(args)
    write_csv(out / "table.csv", ("output", "sbds_vs_original_pct", "sbds_vs_ideal_pct"),
               [(k, t["sbds_vs_original_pct"], t["sbds_vs_ideal_pct"]) for k, t in table.items()])
    text = (f"mean amplitude over a uniform 0.1-100 Hz grid, V = {v:.4g} m/s\n"
            + _table(_table_rows(table), TABLE_HEADER))
    _emit(args, {"velocity_amplitude_mps": v, "outputs": table}, text)
    return 0


def _parse_values(text: str) -> list[float]:
    try:
        vals = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--values must be comma-separated numbers, got {text!r}") from None
    if not vals or any(not np.isfinite(x) or x <= 0 for x in vals):
        raise argparse.ArgumentTypeError(f"--values must be positive finite numbers, got {text!r}")
    return vals


def cmd_sweep(args: argparse.Namespace) -> int:
    p, v = _params(args), _velocity(args)
    f = fr.log_grid(800)
    cluster = cluster_from_args(args)
    try:
        points = map_tasks(functools.partial(sweep_point, p, args.param, velocity_mps=v, freq_hz=f), args.values,
                           cluster, say=lambda line: print(f"[sbds-theory] sweep {line}", file=sys.stderr))
    finally:
        if cluster is not None:
            cluster.close()
    out = _out(args)
    rows, text_rows = [], []
    overlay: dict[str, dict[str, np.ndarray]] = {name: {} for name in fr.TABLE_OUTPUTS}
    for point in points:
        value, table = point["value"], point["outputs"]
        rows.append({"value": value, "outputs": table, "main_frequencies_hz": point["main_frequencies_hz"]})
        for name in fr.TABLE_OUTPUTS:
            overlay[name][f"sbds {args.param}={value:g}"] = point["amplitude"]["sbds"][name]
            overlay[name].setdefault("original", point["amplitude"]["original"][name])
        text_rows += [(f"{value:g}", out_name, t["sbds_vs_original_pct"], t["sbds_vs_ideal_pct"])
                      for out_name, t in table.items()]
    for name, series in overlay.items():
        plots.curves(out / f"sweep_{args.param}_{name}.png", f, series,
                     title=f"{plots.LABELS[name]}: sweep of {args.param}", ylabel=f"|H| [{UNITS[name]}]")
    write_csv(out / f"sweep_{args.param}.csv", ("value", "output", "sbds_vs_original_pct", "sbds_vs_ideal_pct"),
               text_rows)
    _emit(args, {"param": args.param, "rows": rows},
          _table(text_rows, (args.param, "output", "vs original [%]", "vs ideal [%]")))
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    p = _params(args)
    payload = simulate_payload(p, args.road, args.speed_kmh, args.duration_s, args.seed, _out(args))
    names = ("inertial_force", "sprung_acc", "dynamic_load", "deflection")
    rows = [(s, *(payload["rms"][s][n] for n in names)) for s in SUSPENSIONS]
    text = (f"RMS on road {args.road} at {args.speed_kmh:g} km/h for {args.duration_s:g} s (seed {args.seed})\n"
            + _table(rows, ("suspension", "inertial force [N]", "sprung acc [m/s^2]", "dyn. load [-]",
                            "deflection [m]")))
    _emit(args, {"rms": payload["rms"]}, text)
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    base = _params(args)
    if args.check:
        v = _velocity(args)
        rows = cal.evaluate(base, v)
        payload = {"velocity_amplitude_mps": v, "targets": cal.rows_as_mapping(rows),
                   "max_abs_residual": max(abs(r.residual) for r in rows)}
        table = [(r.name, r.target, r.model, r.residual, r.residual_unit) for r in rows]
        text = (f"shipped defaults (V = {v:.4g} m/s) against the study's figures\n"
                + _table(table, ("target", "paper", "model", "residual", "in"))
                + f"\nlargest residual: {payload['max_abs_residual']:.2f}")
        _emit(args, payload, text)
        return 0
    if args.write_to and Path(args.write_to).exists() and not Path(args.write_to).is_dir():
        # Checked before the fit: it takes minutes, and its result would have nowhere to go.
        raise ConfigError("--write-to must be a directory (it receives suspension.toml and calibration.toml)",
                          file=args.write_to)
    start = time.monotonic()

    def progress(i: int, best: float) -> None:
        if i % 5 == 0:
            print(f"  generation {i}: largest residual {best:.3f} ({time.monotonic() - start:.0f} s)",
                  file=sys.stderr, flush=True)

    result = cal.calibrate(base, seed=args.seed, maxiter=args.maxiter, progress=progress)
    target_dir = Path(args.write_to) if args.write_to else None
    params_path = (target_dir / "suspension.toml") if target_dir else Path(args.params or
                                                                            cal.default_calibration_path().parent
                                                                            / "suspension.toml")
    cal_path = (target_dir / "calibration.toml") if target_dir else cal.default_calibration_path()
    if target_dir:
        target_dir.mkdir(parents=True, exist_ok=True)
    cal.write_calibration(result, base, params_path, cal_path)
    table = [(r.name, r.target, r.model, r.residual, r.residual_unit) for r in result.rows]
    payload = {"velocity_amplitude_mps": result.velocity_amplitude_mps, "targets": cal.rows_as_mapping(result.rows),
               "max_abs_residual": result.max_abs_residual, "written": [str(params_path), str(cal_path)],
               "params": {k: getattr(result.params, k) for k in PUBLIC_KEYS}}
    _emit(args, payload, _table(table, ("target", "paper", "model", "residual", "in"))
          + f"\nlargest residual {result.max_abs_residual:.2f} after {result.evaluations} evaluations"
          + f"\nwrote {params_path} and {cal_path}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    path = write_theory_report(_params(args), _velocity(args), _out(args), road=args.road,
                               speed_kmh=args.speed_kmh, duration_s=args.duration_s, seed=args.seed,
                               params_file=args.params)
    _emit(args, {"report": str(path)}, f"report: {path}")
    return 0


def cmd_duty_sweep(args: argparse.Namespace) -> int:
    from bench.duty import DELIVERED_AMPLITUDES_MPS, delivered_sweep, duty_sweep_payload, write_duty_figure

    payload = duty_sweep_payload(points=args.points, velocity_amplitude_mps=args.velocity_amplitude_mps,
                                 freq_hz=args.freq_hz, ideal_diodes=args.ideal_diodes)
    out = _out(args)
    rows = [(d, m, s, s - m) for d, m, s in zip(payload["duty"], payload["model_c"], payload["measured_c"])]
    text = (f"constant duty, {args.velocity_amplitude_mps:g} m/s {args.freq_hz:g} Hz\n"
            + _table(rows, ("duty", "model c [N*s/m]", "measured c [N*s/m]", "difference"))
            + f"\npassive c(Rb) = {payload['c_passive']:.1f} N*s/m, c0 = {payload['c0']:.1f} N*s/m")
    delivered = None
    if args.delivered:
        delivered = delivered_sweep(args.amplitudes_mps or DELIVERED_AMPLITUDES_MPS, freq_hz=args.freq_hz,
                                    rate_hz=args.rate_hz)
        payload["delivered"] = delivered
        drows = [(r["velocity_amplitude_mps"], r["duty"], r["commanded"], r["reach"], r["delivered"],
                  r["delivered_vs_commanded_pct"], r["delivered_vs_reported_pct"], r["uncompensated_vs_commanded_pct"])
                 for r in delivered["rows"]]
        text += (f"\n\nthrough the controller's mapping ({args.rate_hz:g} Hz, told the DBC's motor speed), "
                 f"{args.freq_hz:g} Hz sine: eq. 31's damping at each duty commanded\n"
                 + _table(drows, ("V [m/s]", "duty", "commanded", "reach", "delivered", "vs commanded [%]",
                                  "vs reported [%]", "eq. 31 alone [%]"))
                 + f"\ndelivered vs commanded, commands within reach: at most "
                   f"{delivered['max_abs_delivered_vs_commanded_pct_within_reach']:.2f} %; delivered vs "
                   f"reported (TargetDamping): at most {delivered['max_abs_delivered_vs_reported_pct']:.3f} %; "
                   f"eq. 31 alone: up to {delivered['max_abs_uncompensated_pct']:.1f} %")
    write_duty_figure(out, payload, delivered)
    _emit(args, payload, text + f"\nfigures and CSV in {out}")
    return 0


def cmd_tune(args: argparse.Namespace) -> int:
    from bench import tuning

    settings = tuning.Settings(tuning.parse_roads(args.roads), args.seeds, args.duration_s, args.configuration,
                               args.rate_hz, args.jobs)
    if args.check == (args.law is not None) and not args.pareto:
        raise ConfigError("give either --law NAME (tune it) or --check (every law against the baselines)",
                          key="--law")
    if args.clairvoyant and not args.check:
        raise ConfigError("goes with --check (it is a reference, not a law to tune)",
                          key="--clairvoyant")
    if args.pareto and (args.check or args.law is None):
        raise ConfigError("--pareto needs --law NAME (the law whose harvest weight is swept), not --check",
                          key="--pareto")
    laws = [x.strip() for x in args.laws.split(",") if x.strip()] if args.laws else None
    out = _out(args)

    def say(msg: str) -> None:
        print(f"[tune] {msg}", file=sys.stderr if args.json else sys.stdout, flush=True)

    with tuning.Evaluator(settings, say) as evaluator:
        if args.pareto:
            payload = tuning.pareto(args.law, evaluator, out, args.weights)
            rows = [(road, p["weight"], p["sprung_acc"], p["harvested_power_w"], p["dynamic_load"], p["deflection"])
                    for road, pts in payload["points"].items() for p in pts]
            text = (f"{args.law} with regeneration: RMS sprung acceleration against mean harvested power\n"
                    + _table(rows, ("road", "weight", "a_s [m/s^2]", "power [W]", "load [-]", "defl [m]"))
                    + "\nwithout regeneration: " + ", ".join(
                        f"{road} {f['sprung_acc']:.4g} m/s^2" for road, f in payload["without_regen"].items())
                    + f"\nfigures and JSON in {out}")
        elif args.check:
            from controller.laws import LAW_NAMES

            payload = tuning.check(laws or list(LAW_NAMES), evaluator, out, fixed_maxfev=args.fixed_maxfev,
                                   fixed_c=args.fixed_c, clairvoyant=args.clairvoyant)
            text = (f"each law at its shipped gains against the best fixed damper (c = "
                    f"{payload['baseline']['gains']['c']:.0f} N*s/m); means over seeds "
                    f"{','.join(map(str, settings.seeds))}, {settings.duration_s:g} s, {settings.configuration}\n"
                    + _table(tuning.check_table(payload), ("law", "road", "a_s [%]", "load [%]", "defl [%]",
                                                           "stops [+n]", "of active [%]", "of clairvoyant [%]"))
                    + f"\nfigure and JSON in {out}")
        else:
            payload = tuning.tune(args.law, evaluator, out, maxfev=args.maxfev, fixed_maxfev=args.fixed_maxfev)
            ch = payload["tuned"]["change_pct"]
            rows = [(road, c["sprung_acc"], c["dynamic_load"], c["deflection"], c["stop_engagements"])
                    for road, c in ch.items()]
            text = (f"{args.law}: objective {payload['tuned']['objective']:.4f}"
                    f"{'' if payload['tuned']['feasible'] else ' (constraints not met)'} after "
                    f"{payload['tuned']['evaluations']} evaluations; against the best fixed damper (c = "
                    f"{payload['baseline']['gains']['c']:.0f} N*s/m)\n"
                    + _table(rows, ("road", "a_s [%]", "load [%]", "defl [%]", "stops [+n]"))
                    + f"\n\n{payload['toml']}\n\nJSON in {out}")
    _emit(args, payload, text)
    return 0


# -- parser ----------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    """The ``sbds-theory`` argument parser."""
    parser = ArgumentParser(prog="sbds-theory", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=ArgumentParser)

    def common(name: str, help_: str, *, velocity: bool = False) -> argparse.ArgumentParser:
        sp = sub.add_parser(name, help=help_, description=help_)
        sp.add_argument("--params", metavar="TOML", help="parameter file (default: the shipped one)")
        sp.add_argument("--out", default="out/theory", metavar="DIR", help="where figures and CSV go")
        sp.add_argument("--json", action="store_true", help="print machine-readable results to stdout")
        if velocity:
            sp.add_argument("--velocity-amplitude", type=_positive("--velocity-amplitude"), metavar="V",
                            help="road velocity amplitude of the probability method [m/s] (default: calibrated)")
        add_debug_argument(sp)
        return sp

    common("params", "list the suspension parameters with unit and provenance").set_defaults(func=cmd_params)
    common("freq", "amplitude-frequency curves 0.1-100 Hz", velocity=True).set_defaults(func=cmd_freq)
    common("table", "mean amplitude over 0.1-100 Hz, SBDS vs original and ideal (Table 6)",
           velocity=True).set_defaults(func=cmd_table)
    sp = common("sweep", "Table 6 and curves for several values of one SBDS parameter", velocity=True)
    sp.add_argument("--param", required=True, choices=SWEEP_PARAMS)
    sp.add_argument("--values", required=True, type=_parse_values, metavar="A,B,C")
    add_executor_arguments(sp, "values")
    sp.set_defaults(func=cmd_sweep)

    def road_args(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--road", default="E", choices=tuple("ABCDEFGH"), help="ISO 8608 class")
        sp.add_argument("--speed-kmh", type=_positive("--speed-kmh"), default=30.0)
        sp.add_argument("--duration-s", type=_positive("--duration-s"), default=20.0)
        sp.add_argument("--seed", type=int, default=0)

    sp = common("simulate", "time-domain runs on an ISO 8608 road: RMS and PSDs")
    road_args(sp)
    sp.set_defaults(func=cmd_simulate)
    sp = common("calibrate", "fit the unknown parameters to the study's figures", velocity=True)
    sp.add_argument("--check", action="store_true", help="only compare the shipped defaults with the targets")
    sp.add_argument("--maxiter", type=_int_in("--maxiter", 1, 100_000), default=150,
                    help="differential evolution generations (1..100000)")
    sp.add_argument("--seed", type=_int_in("--seed", 0, 2**32 - 1), default=1, help="fit seed (0..2**32-1)")
    sp.add_argument("--write-to", metavar="DIR", help="write suspension.toml and calibration.toml here "
                                                      "(default: over the shipped files)")
    sp.set_defaults(func=cmd_calibrate)
    sp = common("report", "everything above in one report.md with its figures", velocity=True)
    road_args(sp)
    sp.set_defaults(func=cmd_report)
    sp = common("duty-sweep", "damping against PWM duty: controller model versus firmware truth")
    sp.add_argument("--points", type=int, default=21, help="duty values from 0 to 1")
    sp.add_argument("--velocity-amplitude-mps", type=_positive("--velocity-amplitude-mps"), default=0.2)
    sp.add_argument("--freq-hz", type=_positive("--freq-hz"), default=2.0)
    sp.add_argument("--ideal-diodes", action="store_true", help="measure with ideal diodes (no forward drop)")
    sp.add_argument("--delivered", action="store_true",
                    help="also: eq. 31's damping at each duty commanded through the controller's mapping")
    sp.add_argument("--amplitudes-mps", type=_parse_values, metavar="A,B,C",
                    help="with --delivered: velocity amplitudes (default 0.05,0.063,0.1,0.2,0.251,0.5)")
    sp.add_argument("--rate-hz", type=_positive("--rate-hz"), default=500.0, help="with --delivered: control rate")
    sp.set_defaults(func=cmd_duty_sweep)
    sp = common("tune", "tune a control law on the one-process closed loop against the best fixed damper")
    sp.add_argument("--law", help="law to tune (fixed: the baseline; active: the upper bound; lqr_exact: the lqr "
                                         "law on the true state through an ideal damper; lqr_preview: the lqr law with "
                                         "0.3 s of road preview on a rig that sends it; lqr_preview_exact: that on "
                                         "the true state through an ideal damper; active_preview: the upper bound "
                                         "with the preview)")
    sp.add_argument("--check", action="store_true", help="every law at its shipped gains against the baselines")
    sp.add_argument("--laws", help="with --check: comma-separated laws (default all)")
    sp.add_argument("--roads", default="D60,E40,F20", help="CLASS+km/h, comma-separated (default D60,E40,F20)")
    sp.add_argument("--seeds", type=list_of("--seeds", int, "integers >= 0", lambda v: v >= 0),
                    default=(1, 2, 3), help="road and noise seeds (default 1,2,3)")
    sp.add_argument("--duration-s", type=_positive("--duration-s"), default=20.0, help="road length [s]")
    sp.add_argument("--configuration", default="sbds", help="sbds or original")
    sp.add_argument("--rate-hz", type=_positive("--rate-hz"), default=500.0, help="control rate")
    sp.add_argument("--maxfev", type=int, default=80, help="evaluations at most (each: every road and seed)")
    sp.add_argument("--fixed-maxfev", type=int, default=25, help="evaluations of the fixed damper's search")
    sp.add_argument("--fixed-c", type=_positive("--fixed-c"),
                    help="with --check: judge against this fixed damping [N*s/m] instead of searching it")
    sp.add_argument("--clairvoyant", action="store_true",
                    help="with --check: also the damping optimised with the road known in advance (about 2 min a run)")
    sp.add_argument("--jobs", type=int, default=1, help="runs in parallel (processes)")
    sp.add_argument("--pareto", action="store_true", help="with --law: sweep its harvest weight, regeneration on")
    sp.add_argument("--weights", type=list_of("--weights", float, "numbers in [0, 1]", lambda v: 0.0 <= v <= 1.0),
                    default=(0.0, 0.25, 0.5, 0.75, 1.0),
                    help="with --pareto: harvest weights (default 0,0.25,0.5,0.75,1)")
    sp.set_defaults(func=cmd_tune)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``sbds-theory``."""
    parser = build_parser()
    return run_main(lambda a: a.func(a), parser, argv)


if __name__ == "__main__":
    sys.exit(main())
