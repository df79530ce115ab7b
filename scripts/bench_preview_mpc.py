#!/usr/bin/env python3
"""How much of the clairvoyant damper's gain needs the road ahead: a receding-horizon damper
with and without road preview.

Each control period (500 Hz) the damping over the next ``--horizon-s`` is optimised on the
clairvoyant damper's design model (:mod:`bench.clairvoyant`, at a 1 ms step for speed),
from the true state, for the cost ``a_s^2 + w_load L^2 + w_defl (zs - zu)^2 + w_sbds
(zh - zu)^2`` (each normalised by the fixed damper's mean square), with the road velocity
known for the first ``--preview-s`` of the window and predicted zero after (its mean: the
ISO road velocity is white). The first period's damping is applied, the true state
advanced over it on the 0.1 ms design model with the true road, and the schedule at the end
replayed on the firmware's plant and judged against the fixed damper as the laws are
(`sbds-theory tune --check`). Preview 0 is a causal damper with the true state and no law
structure; the clairvoyant damper is the whole road known.

    python scripts/bench_preview_mpc.py [--road E40] [--seed 1] [--horizon-s 0.3]
        [--preview-s 0,0.3] [--weights 0,0.5,1] [--duration-s 20] [--fixed-c 16798]

About 3-5 minutes a preview on one core (20 s of road).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench import clairvoyant as cv  # noqa: E402
from bench import tuning  # noqa: E402
from protocols.errors import ConfigError  # noqa: E402
from runtime.cli import ArgumentParser, add_debug_argument, run_main  # noqa: E402

#: Plant step of the window's prediction [s] (assumed: 10x the design step; the plant's
#: fastest mode, 21 Hz, is far slower).
PREDICTION_DT_S = 1e-3
#: Optimiser iterations per period (assumed: warm-started from the last window shifted).
ITERATIONS = 30
#: Seconds between progress lines.
PROGRESS_EVERY_S = 15.0


def _floats(option: str, count: int | None = None):
    def parse(text: str) -> tuple[float, ...]:
        try:
            values = tuple(float(v) for v in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"{option} {text!r}; allowed: comma-separated numbers") from None
        if any(not np.isfinite(v) or v < 0 for v in values) or (count is not None and len(values) != count):
            raise argparse.ArgumentTypeError(f"{option} {text!r}; allowed: {count or 'some'} numbers >= 0")
        return values
    return parse


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="bench_preview_mpc", description=__doc__.split("\n")[0])
    p.add_argument("--road", default="E40", help="CLASS+km/h (default E40)")
    p.add_argument("--seed", type=int, default=1, help="road seed (default 1)")
    p.add_argument("--horizon-s", type=float, default=0.3, help="optimisation window [s] (default 0.3)")
    p.add_argument("--preview-s", type=_floats("--preview-s"), default=(0.0, 0.3),
                   help="road preview lengths to run, within the window [s] (default 0,0.3)")
    p.add_argument("--weights", type=_floats("--weights", 3), default=(0.0, 0.5, 1.0),
                   help="w_load,w_defl,w_sbds (default 0,0.5,1)")
    p.add_argument("--duration-s", type=float, default=20.0, help="road length [s] (default 20)")
    p.add_argument("--fixed-c", type=float, default=16_798.0,
                   help="fixed damper judged against [N*s/m] (default 16798: the best of tune --check's settings)")
    add_debug_argument(p)
    return p


def receding_horizon(zr: np.ndarray, horizon_s: float, preview_s: float, weights: Sequence[float],
                     c_fixed: float, say=print) -> tuple[np.ndarray, cv.Design]:
    """The electromagnetic damping per period of the receding-horizon damper, and the design model."""
    import scipy.optimize

    from firmware_sim.physics.timedomain import DEFAULT_DT_S

    fine = cv.design(zr, DEFAULT_DT_S)
    stride = round(PREDICTION_DT_S / DEFAULT_DT_S)
    coarse = cv.design(zr[::stride], PREDICTION_DT_S)
    steps, periods = len(fine.road_v), -(-len(fine.road_v) // fine.block)
    ref = cv.fixed_damper_sums(fine, c_fixed) / (steps - fine.first)
    w = np.array([1.0, *weights]) / ref
    window = round(horizon_s / PREDICTION_DT_S)
    seen = round(preview_s / PREDICTION_DT_S)
    road = np.concatenate([coarse.road_v, np.zeros(window)])
    predict = cv.Problem(coarse._replace(road_v=np.zeros(window), first=0))
    n_u = -(-window // coarse.block)
    guess = np.full(n_u, (c_fixed - fine.c0) / fine.u_max)
    schedule = np.empty(periods)
    x = np.zeros(fine.ad.shape[1])
    t0 = last = time.monotonic()
    for j in range(periods):
        predict.x0[:] = x
        predict.d.road_v[:seen] = road[j * coarse.block:j * coarse.block + seen]  # the road ahead, known

        def cost(share: np.ndarray) -> tuple[float, np.ndarray]:
            u = share * fine.u_max
            return float(w @ predict.sums(u)), predict.gradient(u, w) * fine.u_max

        res = scipy.optimize.minimize(cost, guess, jac=True, method="L-BFGS-B", bounds=[(0.0, 1.0)] * n_u,
                                      options={"maxiter": ITERATIONS})
        schedule[j] = res.x[0] * fine.u_max
        step = cv.Problem(fine._replace(road_v=fine.road_v[j * fine.block:(j + 1) * fine.block], first=0), x0=x)
        step.sums(schedule[j:j + 1])
        x = step.final_state.copy()
        guess = np.concatenate([res.x[1:], res.x[-1:]])
        if (now := time.monotonic()) - last >= PROGRESS_EVERY_S:
            last = now
            say(f"   preview {preview_s:g} s: {j + 1}/{periods} periods, elapsed {now - t0:.0f} s, "
                f"ETA {(now - t0) * (periods - j - 1) / (j + 1):.0f} s")
    return schedule, fine


def _body(args: argparse.Namespace) -> int:
    from firmware_sim.physics.parameters import load_parameters

    if max(args.preview_s) > args.horizon_s or args.horizon_s <= 0:
        raise ConfigError(f"--preview-s {max(args.preview_s):g}; allowed: 0 .. --horizon-s {args.horizon_s:g}",
                          key="--preview-s")
    road = tuning.parse_roads(args.road, option="--road")[0]
    zr = tuning._road_profile(road, args.seed, args.duration_s)
    fixed = tuning.evaluate("fixed", {"c": args.fixed_c}, road, args.seed, duration_s=args.duration_s)
    print(f"bench_preview_mpc: {args.road} seed {args.seed}, {args.duration_s:g} s, window {args.horizon_s:g} s, "
          f"weights {args.weights}, against the fixed damper {args.fixed_c:g} N*s/m", flush=True)
    for preview in args.preview_s:
        t0 = time.monotonic()
        schedule, d = receding_horizon(zr, args.horizon_s, preview, args.weights, args.fixed_c,
                                       say=lambda s: print(s, flush=True))
        m = tuning.run_metrics(cv.replay(zr, schedule, d), load_parameters().Mh)
        ch = {k: 100.0 * (getattr(m, k) / getattr(fixed, k) - 1.0) for k in ("sprung_acc", "dynamic_load",
                                                                              "deflection")}
        feasible = tuning.meets_constraints({**ch, "stop_engagements": m.stop_engagements - fixed.stop_engagements})
        print(f"preview {preview:g} s: sprung acc {ch['sprung_acc']:+.2f} %, load {ch['dynamic_load']:+.2f} %, "
              f"deflection {ch['deflection']:+.2f} %, end stops {m.stop_engagements - fixed.stop_engagements:+d}"
              f" ({'constraints met' if feasible else 'constraints NOT met'}; {time.monotonic() - t0:.0f} s)",
              flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: ``python scripts/bench_preview_mpc.py``."""
    return run_main(_body, build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
