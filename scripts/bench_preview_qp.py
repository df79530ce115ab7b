#!/usr/bin/env python3
"""A preview MPC as a box-constrained QP: how far a fast, linear one gets (issue 13).

Each control period (500 Hz) the damper force on top of ``c_base v_abs`` over the next
``--horizon-s`` is optimised in ``--step-s`` blocks on the controller's linear plant model,
for the lqr law's cost (``a_s^2 + q_load L^2 + q_deflection (zs - zu)^2 + q_sbds (zh -
zu)^2 + r_force F^2``, the weights of ``bench.tuning.PREVIEW_GAINS`` unless ``--set``),
with the road velocity known for ``--preview-s`` and zero after (its mean). What the
damper can give (it only dissipates, within its reach at the present speed) becomes box
bounds on each block's force from the velocity the last solution predicts (linearised,
twice per period); the QP is solved by ``--iterations`` accelerated projected-gradient
(FISTA) steps, warm-started from the last period's solution shifted. The first block's
force, as a damping clipped to the reach, drives the firmware's plant through an ideal
damper on the true state (``bench.tuning.ideal_absorber_run``, as ``lqr_preview_exact``),
judged against the fixed damper as ``sbds-theory tune --check`` judges the laws.

    python scripts/bench_preview_qp.py [--roads D60,E40,F20] [--seeds 1,2,3] [--duration-s 20]
        [--horizon-s 0.3] [--preview-s 0.3] [--step-s 0.004] [--iterations 40]
        [--set q_load=10] [--fixed-c 16798] [--jobs 2]

A prototype, not a law: a run of 20 s takes some 12 s on one core (numpy).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench import tuning  # noqa: E402
from protocols.errors import ConfigError  # noqa: E402
from runtime.cli import ArgumentParser, add_debug_argument, run_main  # noqa: E402

#: Control rate of the runs [Hz] (the daemon's default).
RATE_HZ = 500.0
#: Linearisations of the damper's limits per period (assumed: a second one settles the signs).
PASSES = 2
#: The lqr law's parameters the QP takes (from ``bench.tuning.PREVIEW_GAINS`` unless ``--set``).
QP_GAINS = ("q_load", "q_deflection", "q_sbds", "r_force", "c_base")


def condensed(gains: Mapping[str, float], step_s: float, blocks: int) -> dict[str, np.ndarray]:
    """The QP's matrices over ``blocks`` steps of ``step_s``: Hessian ``H``, the linear term's
    maps from the start state and the road (``Mx``, ``Mw``), and the absorber velocity at
    each block's start from the state, the forces and the road (``Vx``, ``VF``, ``VW``)."""
    from controller.plant_model import load_plant_model

    lin = load_plant_model().linear(sbds=True, c_base_n_s_per_m=gains["c_base"])
    ad, bf, br, _ = lin.zoh(step_s)
    rows = [lin.row(k) for k in ("sprung_acc", "dynamic_load", "deflection", "sbds_deformation")]
    weights = np.diag([1.0, gains["q_load"], gains["q_deflection"], gains["q_sbds"]]) * step_s
    c, d, e = (np.array([getattr(r, a) for r in rows]) for a in ("state", "force", "road"))
    v = lin.row("absorber_velocity").state
    n = ad.shape[0]
    phi, gam, psi = np.zeros((blocks, n, n)), np.zeros((blocks, n, blocks)), np.zeros((blocks, n, blocks))
    phi[0] = np.eye(n)
    for k in range(1, blocks):  # x_k = phi_k x0 + gam_k F + psi_k w
        phi[k] = ad @ phi[k - 1]
        gam[k], psi[k] = ad @ gam[k - 1], ad @ psi[k - 1]
        gam[k][:, k - 1] += bf
        psi[k][:, k - 1] += br
    y_x, y_f, y_w = (np.einsum("oi,kij->koj", c, m) for m in (phi, gam, psi))
    for k in range(blocks):
        y_f[k][:, k] += d
        y_w[k][:, k] += e
    hess = np.einsum("koi,op,kpj->ij", y_f, weights, y_f) + gains["r_force"] * step_s * np.eye(blocks)
    return {"H": hess, "L": float(np.linalg.eigvalsh(hess).max()),
            "Mx": np.einsum("koi,op,kpj->ij", y_f, weights, y_x), "Mw": np.einsum("koi,op,kpj->ij", y_f, weights, y_w),
            "Vx": np.einsum("i,kij->kj", v, phi), "VF": np.einsum("i,kij->kj", v, gam),
            "VW": np.einsum("i,kij->kj", v, psi)}


def solve(qp: Mapping[str, np.ndarray], x0: np.ndarray, road: np.ndarray, start: np.ndarray,
          c_lo: float, c_hi: float, iterations: int) -> np.ndarray:
    """The forces over the window: FISTA on the box the damper's reach ``[c_lo, c_hi]`` (on
    top of ``c_base``) gives at the velocities the last solution predicts."""
    hess, lip = qp["H"], float(qp["L"])
    f = qp["Mx"] @ x0 + qp["Mw"] @ road
    forces = start.copy()
    for _ in range(PASSES):
        v = qp["Vx"] @ x0 + qp["VF"] @ forces + qp["VW"] @ road
        lo, hi = np.minimum(c_lo * v, c_hi * v), np.maximum(c_lo * v, c_hi * v)
        y, t, last = forces.copy(), 1.0, forces
        for _ in range(iterations):
            new = np.clip(y - (hess @ y + f) / lip, lo, hi)
            t_new = 0.5 * (1.0 + math.sqrt(1.0 + 4.0 * t * t))
            y, last, t = new + (t - 1.0) / t_new * (new - last), new, t_new
        forces = last
    return forces


def run(road: tuning.Road, seed: int, gains: Mapping[str, float], args: argparse.Namespace) -> tuning.RunMetrics:
    """One run of the QP damper on ``road`` (seed ``seed``)."""
    from controller.damping import load_actuator_model
    from firmware_sim.physics.parameters import load_parameters
    from protocols.value_tables import Mode

    per = round(args.step_s * RATE_HZ)
    blocks = round(args.horizon_s / args.step_s)
    qp = condensed(gains, args.step_s, blocks)
    zr = tuning._road_profile(road, seed, args.duration_s)
    ahead = tuning.road_ahead(zr, RATE_HZ)
    seen = round(args.preview_s * RATE_HZ)
    model = load_actuator_model()
    c_base = gains["c_base"]
    last = {"forces": np.zeros(blocks)}

    def command(period: int, x: np.ndarray, v_abs: float) -> Callable[[float], float]:
        known = ahead[period:period + seen]
        road_v = np.concatenate([known, np.zeros(blocks * per - len(known))])[:blocks * per]
        reach = model.damping_range(Mode.ENERGY, v_abs)
        prev = last["forces"]
        start = np.concatenate([prev[1:], prev[-1:]]) if period % per == 0 else prev
        forces = solve(qp, x, road_v.reshape(blocks, per).mean(axis=1), start, reach.min_n_s_per_m - c_base,
                       reach.max_n_s_per_m - c_base, args.iterations)
        last["forces"] = forces
        c = (c_base * v_abs + forces[0]) / v_abs if abs(v_abs) > 1e-3 else c_base
        c = min(max(c, reach.min_n_s_per_m), reach.max_n_s_per_m)
        return lambda v: c * v

    log = tuning.ideal_absorber_run(zr, command, configuration="sbds", rate_hz=RATE_HZ)
    return tuning.run_metrics(log, load_parameters().Mh)


def _job(item: tuple[str, tuning.Road, int, Mapping[str, float], argparse.Namespace]) -> tuning.RunMetrics:
    kind, road, seed, gains, args = item
    if kind == "fixed":
        return tuning.evaluate("fixed", {"c": args.fixed_c}, road, seed, duration_s=args.duration_s)
    return run(road, seed, gains, args)


def _gain(text: str) -> tuple[str, float]:
    name, _, value = text.partition("=")
    if name not in QP_GAINS:
        raise argparse.ArgumentTypeError(f"--set {text!r}: unknown weight; allowed: {', '.join(QP_GAINS)}")
    try:
        return name, float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--set {text!r}; allowed: NAME=NUMBER") from None


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="bench_preview_qp", description=__doc__.split("\n")[0])
    p.add_argument("--roads", default=tuning.BENCH_ROADS_TEXT, help="CLASS+km/h, comma-separated (default D60,E40,F20)")
    p.add_argument("--seeds", default="1,2,3", help="road seeds (default 1,2,3)")
    p.add_argument("--duration-s", type=float, default=20.0, help="road length [s] (default 20)")
    p.add_argument("--horizon-s", type=float, default=0.3, help="window [s] (default 0.3)")
    p.add_argument("--preview-s", type=float, default=tuning.PREVIEW_S, help="road known ahead [s] (default 0.3)")
    p.add_argument("--step-s", type=float, default=0.004, help="block of the window [s] (default 0.004)")
    p.add_argument("--iterations", type=int, default=40, help="FISTA steps per linearisation (default 40)")
    p.add_argument("--set", type=_gain, action="append", default=[], metavar="NAME=VALUE",
                   help="a weight instead of PREVIEW_GAINS' (q_load, q_deflection, q_sbds, r_force, c_base)")
    p.add_argument("--fixed-c", type=float, default=16_798.0, help="fixed damper judged against [N*s/m]")
    p.add_argument("--jobs", type=int, default=2, help="processes (default 2)")
    add_debug_argument(p)
    return p


def _body(args: argparse.Namespace) -> int:
    roads = tuning.parse_roads(args.roads)
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        raise ConfigError(f"--seeds {args.seeds!r}; allowed: integers >= 0, e.g. 1,2,3") from None
    per = args.step_s * RATE_HZ
    if not seeds or min(seeds) < 0:
        raise ConfigError(f"--seeds {args.seeds!r}; allowed: integers >= 0, e.g. 1,2,3")
    if not (per >= 1 and abs(per - round(per)) < 1e-9):
        raise ConfigError(f"--step-s {args.step_s:g}; allowed: a whole number of 2 ms control periods")
    if not (args.step_s <= args.horizon_s <= 2.0 and 0 <= args.preview_s <= args.horizon_s):
        raise ConfigError(f"--horizon-s {args.horizon_s:g} / --preview-s {args.preview_s:g}; allowed: step <= "
                          "horizon <= 2 s, 0 <= preview <= horizon")
    if not (1 <= args.iterations <= 1000 and 1 <= args.jobs <= 64 and 2.0 < args.duration_s <= 600):
        raise ConfigError("--iterations 1..1000, --jobs 1..64 and 2 < --duration-s <= 600 s allowed")
    gains = {**{k: tuning.PREVIEW_GAINS[k] for k in QP_GAINS}, **dict(args.set)}
    print(f"bench_preview_qp: {args.roads}, seeds {seeds}, {args.duration_s:g} s, window {args.horizon_s:g} s in "
          f"{args.step_s * 1e3:g} ms blocks, preview {args.preview_s:g} s, {args.iterations} iterations; "
          f"weights {gains}", flush=True)
    items = [(kind, road, seed, gains, args) for road in roads for seed in seeds for kind in ("fixed", "qp")]
    t0 = time.monotonic()
    with concurrent.futures.ProcessPoolExecutor(args.jobs) as pool:
        results = list(pool.map(_job, items))
    by: dict[str, dict[str, list[tuning.RunMetrics]]] = {"fixed": {}, "qp": {}}
    for (kind, road, _, _, _), res in zip(items, results):
        by[kind].setdefault(road.label, []).append(res)
    figures = {kind: {label: tuning.RoadFigures.mean(runs) for label, runs in per.items()} for kind, per in by.items()}
    judged = tuning.score(figures["qp"], figures["fixed"])  # as tune --check judges a law
    for road in roads:
        ch = judged.change_pct[road.label]
        print(f"  {road.label}: sprung acc {ch['sprung_acc']:+.2f} %, load {ch['dynamic_load']:+.2f} %, deflection "
              f"{ch['deflection']:+.2f} %, end stops {ch['stop_engagements']:+.1f} "
              f"({'constraints met' if tuning.meets_constraints(ch) else 'constraints NOT met'})", flush=True)
    runs = len(roads) * len(seeds)
    print(f"  {runs} runs of {args.duration_s:g} s in {time.monotonic() - t0:.0f} s on {args.jobs} process(es)")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: ``python scripts/bench_preview_qp.py``."""
    return run_main(_body, build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
