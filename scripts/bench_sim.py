#!/usr/bin/env python
"""Speed and accuracy of the time-domain simulation (issue acceptance benchmark).

Runs 20 s of ISO 8608 random road at the 1e-4 s step through the SBDS configuration with
end stops (E class at 30 km/h, and a rougher road on which the end stops engage many more
times), and compares :func:`firmware_sim.physics.timedomain.simulate` (the compiled plant
kernel, :mod:`firmware_sim.kernel`, that every path of the project steps), on the same
input, with

(a) ``scipy.integrate.solve_ivp`` RK45 (rtol 1e-8, atol 1e-10) of the same continuous
    piecewise-linear system: road displacement linearly interpolated between samples, road
    velocity its slope, the end-stop contact a state-dependent force evaluated continuously
    in the right-hand side (the nonsmooth ODE as written, no event location);
(b) ``control.forced_response`` (python-control) on the linear case (no end stops), which
    assumes the input linear between samples (first-order hold: its docstring, and its
    source builds the FOH discretisation from one matrix exponential and steps it in a
    Python loop).

Accuracy references:

- linear case: ``simulate`` itself (exact discretisation of the first-order-hold input),
  cross-checked against DOP853 (rtol 1e-12) on a shorter window;
- end stops: DOP853 (rtol 1e-11, atol 1e-13) with terminal events at every contact switch,
  restarted in the new regime, over the whole run by default (``--ref-window S`` for the
  first S seconds only: the reference costs about 1.5 s of Python per simulated second).

Both references restart solve_ivp at every nonsmooth point: each road sample (the road
velocity steps there) and each contact switch, so the integrator's error control is only
ever asked to follow a smooth (linear, constant-coefficient) right-hand side.

Outputs compared: ``sprung_acc``, ``deflection``, ``sbds_deformation`` (absolute and relative
to the channel's RMS over the window). A final block prints PASS/FAIL against the targets:
``simulate`` >= 1000x real time (after the first call) on E 30 km/h with end stops, >= 20x
on the rougher road; >= 10x faster than RK45 at equal or better accuracy; no slower than
``forced_response`` on the linear case. First it times the first call of ``simulate`` in
a fresh process, with an empty numba cache (the compile) and with the cache.

Usage: ``python scripts/bench_sim.py [--quick] [--ref-window S]`` (``--quick``: 2 s runs,
short reference). BLAS runs single-threaded unless ``OPENBLAS_NUM_THREADS`` is set.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# Single-threaded BLAS unless told otherwise (before NumPy loads it): the products here are
# thin (N x 6 by 6 x 6) and OpenBLAS threads on them cost far more than they bring when the
# cores are shared (simulate was ~5x slower with the default threads on a loaded 2-core box).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

try:
    import firmware_sim  # noqa: F401
except ModuleNotFoundError:  # run from a checkout without installing
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scipy.integrate import solve_ivp  # noqa: E402

from firmware_sim.physics.parameters import SuspensionParameters, load_parameters  # noqa: E402
from firmware_sim.physics.roads import RoadSpec, generate_road  # noqa: E402
from firmware_sim.physics.timedomain import Plant, SimulationResult, continuous_model, simulate  # noqa: E402

DT_S = 1e-4
#: How simulate decides contact.
CONTACT = "compiled kernel, contact located in-step"
CHANNELS = ("sprung_acc", "deflection", "sbds_deformation")
#: Real-time factor targets: E 30 km/h with end stops (issue 12), any road.
RT_TARGET_E30 = 1000.0
RT_TARGET = 20.0
IVP_TARGET = 10.0
RK45 = {"method": "RK45", "rtol": 1e-8, "atol": 1e-10}
REF_STOPS = {"method": "DOP853", "rtol": 1e-11, "atol": 1e-13}
REF_LINEAR = {"method": "DOP853", "rtol": 1e-12, "atol": 1e-14}


@dataclasses.dataclass
class Case:
    """One road through one plant, with the continuous regimes for the ODE solvers."""

    name: str
    zr: np.ndarray
    params: SuspensionParameters
    end_stops: bool
    A: dict[int, np.ndarray]
    B: dict[int, np.ndarray]
    C: dict[int, np.ndarray]
    D: dict[int, np.ndarray]
    outputs: tuple[str, ...]
    d_row: np.ndarray
    stroke_m: float

    @property
    def dt(self) -> float:
        return DT_S

    @property
    def vr(self) -> np.ndarray:
        dz = np.diff(self.zr)
        return np.append(dz, dz[-1]) / self.dt

    def plant(self) -> Plant:
        return Plant.from_parameters(self.params, "sbds", dt_s=self.dt, end_stops=self.end_stops)

    def x0(self) -> np.ndarray:
        n = len(self.d_row) // 2
        return np.concatenate([np.full(n, self.zr[0]), np.zeros(n)])

    def regime_of(self, x: np.ndarray) -> np.ndarray:
        """Contact regime of states ``x`` (rows)."""
        if not self.end_stops:
            return np.zeros(len(x), dtype=int)
        d = x @ self.d_row
        return np.where(d > self.stroke_m, 1, np.where(d < -self.stroke_m, -1, 0))

    def outputs_of(self, x: np.ndarray) -> dict[str, np.ndarray]:
        """Compared channels from states at the road samples (same formula as ``simulate``)."""
        n_s = len(x)
        u = np.column_stack([self.zr[:n_s], self.vr[:n_s], np.zeros(n_s), np.ones(n_s)])
        reg = self.regime_of(x)
        y = np.empty((n_s, len(self.outputs)))
        for r in np.unique(reg):
            m = reg == r
            y[m] = x[m] @ self.C[r].T + u[m] @ self.D[r].T
        return {c: y[:, self.outputs.index(c)] for c in CHANNELS}


def make_case(name: str, road_class: str, speed_kmh: float, duration_s: float, seed: int,
              end_stops: bool) -> tuple[Case, str]:
    p = load_parameters()
    road = generate_road(RoadSpec(road_class=road_class, speed_kmh=speed_kmh, duration_s=duration_s,
                                  rate_hz=1.0 / DT_S, seed=seed))
    plant = Plant.from_parameters(p, "sbds", dt_s=DT_S, end_stops=end_stops)
    regimes = (0, 1, -1) if end_stops else (0,)
    models = {r: continuous_model(plant.net, regime=r, stop_k=p.stop_k, stop_c=p.stop_c, stroke_m=p.Mh,
                                  outputs=plant.outputs) for r in regimes}
    case = Case(name, np.array(road.zr_m, dtype=float), p, end_stops,
                {r: m.A for r, m in models.items()}, {r: m.B for r, m in models.items()},
                {r: m.C for r, m in models.items()}, {r: m.D for r, m in models.items()},
                plant.outputs, plant._d_row.copy(), p.Mh)
    # The compared channels have no road-velocity feedthrough (so the held slope at a sample
    # does not matter) and every regime shares the road-velocity column of B.
    for r in regimes:
        for c in CHANNELS:
            assert case.D[r][plant.outputs.index(c), 1] == 0.0, c
        assert np.array_equal(case.B[r][:, 1], case.B[0][:, 1])
    desc = f"{road.source}, {duration_s:g} s, zr rms {road.rms_m * 1e3:.1f} mm"
    return case, desc


# -- methods ------------------------------------------------------------------------------------

#: Timed runs of simulate per case (the best counts: the least disturbed by other load).
REPEATS = 5


def time_simulate(case: Case, repeats: int = REPEATS) -> tuple[float, SimulationResult]:
    """Best wall time of ``simulate`` over ``repeats`` runs, each on a fresh plant (discretisation included)."""
    simulate(case.plant(), case.zr[:2000])  # warm-up (first calls into SciPy), not timed
    best, res = np.inf, None
    for _ in range(repeats):
        plant = case.plant()
        t0 = time.perf_counter()
        res = simulate(plant, case.zr)
        best = min(best, time.perf_counter() - t0)
    return best, res


def _road(case: Case):
    zr, vr, dt, n_last = case.zr, case.vr, case.dt, len(case.zr) - 2

    def at(t: float) -> tuple[float, float]:
        k = min(int(t / dt), n_last)
        return zr[k] + vr[k] * (t - k * dt), vr[k]

    return at


def run_rk45(case: Case, n_samples: int) -> tuple[float, np.ndarray, int]:
    """RK45 of the nonsmooth ODE in x, the contact force switched inside the RHS."""
    road = _road(case)
    a, b = case.A, case.B
    d_row, mh, stops = case.d_row, case.stroke_m, case.end_stops
    cols = {r: (b[r][:, 0].copy(), b[r][:, 1].copy(), b[r][:, 3].copy()) for r in b}

    def rhs(t, x):
        z, v = road(t)
        r = 0
        if stops:
            d = d_row @ x
            r = 1 if d > mh else (-1 if d < -mh else 0)
        bz, bv, b1 = cols[r]
        return a[r] @ x + bz * z + bv * v + b1

    t_eval = np.arange(n_samples) * case.dt
    t0 = time.perf_counter()
    sol = solve_ivp(rhs, (0.0, t_eval[-1]), case.x0(), t_eval=t_eval, **RK45)
    wall = time.perf_counter() - t0
    if sol.status != 0:
        raise RuntimeError(f"RK45 failed: {sol.message}")
    return wall, sol.y.T, sol.nfev


def run_reference(case: Case, n_samples: int, opts: dict) -> tuple[float, np.ndarray, int, int]:
    """High-accuracy solve_ivp of the same ODE, restarted at every nonsmooth point.

    The nonsmooth points are the road samples (the road velocity steps there) and the
    contact switches (terminal events on the SBDS deformation crossing +-Mh, with the
    crossing direction so a restart on the boundary does not re-trigger). Between them the
    right-hand side is smooth, so ``opts`` (DOP853 at tight tolerances) really holds.
    """
    d_row, mh = case.d_row, case.stroke_m
    zr, vr, dt = case.zr, case.vr, case.dt
    a, b = case.A, case.B

    def rhs_of(r: int, k: int):
        a_r, b_z, t_k, z_k, v_k = a[r], b[r][:, 0].copy(), k * dt, zr[k], vr[k]
        b_c = b[r][:, 1] * v_k + b[r][:, 3]

        def rhs(t, x):
            return a_r @ x + b_z * (z_k + v_k * (t - t_k)) + b_c
        return rhs

    def events_of(r: int):
        if not case.end_stops:
            return None
        # (bound, direction, regime after): free -> upper/lower stop; stop -> free.
        spec = [(mh, 1, 1), (-mh, -1, -1)] if r == 0 else [(r * mh, -r, 0)]
        evs = []
        for bound, direction, after in spec:
            def ev(t, x, bound=bound):
                return d_row @ x - bound
            ev.terminal, ev.direction, ev.after = True, direction, after
            evs.append(ev)
        return evs

    x, r = case.x0(), 0
    out = np.empty((n_samples, len(x)))
    out[0] = x
    switches, nfev = 0, 0
    t0 = time.perf_counter()
    for k in range(n_samples - 1):
        t, t_next = k * dt, (k + 1) * dt
        while t_next - t > 1e-15:
            evs = events_of(r)
            sol = solve_ivp(rhs_of(r, k), (t, t_next), x, events=evs, **opts)
            nfev += sol.nfev
            if sol.status < 0:
                raise RuntimeError(f"reference failed: {sol.message}")
            if sol.status == 1:
                hit = [i for i, te in enumerate(sol.t_events) if len(te)][0]
                t, x, r = float(sol.t_events[hit][0]), sol.y_events[hit][0], evs[hit].after
                switches += 1
                continue
            x = sol.y[:, -1]
            break
        out[k + 1] = x
    return time.perf_counter() - t0, out, switches, nfev


def run_forced_response(case: Case, repeats: int = 3) -> tuple[float, dict[str, np.ndarray]]:
    """python-control forced_response of the free regime with the road displacement as input."""
    import control

    a, b, c, d = case.A[0], case.B[0], case.C[0], case.D[0]
    b_vr = b[:, 1]
    rows = [case.outputs.index(ch) for ch in CHANNELS]
    assert np.all(b[:, 3] == 0) and np.all(d[:, 3] == 0)  # no constant input in the free regime
    # w = x - b_vr zr: dw/dt = A w + (A b_vr + b_zr) zr; y = C w + (C b_vr + d_zr) zr (no vr in CHANNELS).
    sys_w = control.ss(a, (a @ b_vr + b[:, 0])[:, None], c[rows], (c[rows] @ b_vr + d[rows, 0])[:, None])
    t = np.arange(len(case.zr)) * case.dt
    w0 = case.x0() - b_vr * case.zr[0]
    best, resp = np.inf, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        resp = control.forced_response(sys_w, t, case.zr, initial_state=w0)
        best = min(best, time.perf_counter() - t0)
    y = np.atleast_2d(resp.outputs)
    return best, {ch: y[i] for i, ch in enumerate(CHANNELS)}


# -- accuracy -----------------------------------------------------------------------------------

def errors(got: dict[str, np.ndarray], ref: dict[str, np.ndarray], n: int) -> dict[str, tuple[float, float]]:
    """Per channel: (max |got - ref|, that / RMS(ref)) over the first n samples."""
    out = {}
    for ch in CHANNELS:
        r = ref[ch][:n]
        e = float(np.max(np.abs(got[ch][:n] - r)))
        out[ch] = (e, e / float(np.sqrt(np.mean(r ** 2))))
    return out


def print_errors(label: str, err: dict[str, tuple[float, float]]) -> None:
    parts = [f"{ch} {a:.2e} ({rel:.1e} rms)" for ch, (a, rel) in err.items()]
    print(f"    {label:<34s} " + "; ".join(parts))


def worst(err: dict[str, tuple[float, float]]) -> float:
    return max(rel for _, rel in err.values())


def sim_channels(res: SimulationResult) -> dict[str, np.ndarray]:
    return {ch: res.channels[ch] for ch in CHANNELS}


# -- main ---------------------------------------------------------------------------------------

#: The first call of simulate in a fresh process (imports excluded).
FIRST_CALL = """
import time
from firmware_sim.physics.parameters import load_parameters
from firmware_sim.physics.roads import RoadSpec, generate_road
from firmware_sim.physics.timedomain import Plant, simulate
road = generate_road(RoadSpec(road_class="E", speed_kmh=30.0, duration_s=0.1, rate_hz=1e4, seed=1)).zr_m
plant = Plant.from_parameters(load_parameters(), "sbds")
t0 = time.perf_counter()
simulate(plant, road)
print(time.perf_counter() - t0)
"""


def first_call_s(cache_dir: str | None) -> float:
    """Wall time of simulate's first call in a new process; ``cache_dir``: an empty numba cache."""
    env = dict(os.environ)
    if cache_dir is not None:
        env["NUMBA_CACHE_DIR"] = cache_dir
    out = subprocess.run([sys.executable, "-c", FIRST_CALL], env=env, capture_output=True, text=True, check=True)
    return float(out.stdout.split()[-1])


def compile_case(summary: list) -> None:
    with tempfile.TemporaryDirectory() as empty:
        cold = first_call_s(empty)
    first_call_s(None)  # fills the project's own cache if it was empty
    warm = first_call_s(None)
    print(f"\n== first call of simulate in a new process (imports excluded): {cold:.1f} s with an empty numba "
          f"cache (the compile), {warm:.2f} s with the cache")
    summary.append(("first call with the cache < 1 s", warm < 1.0, f"{warm:.2f} s (compile {cold:.1f} s)"))


def stop_case(name: str, road_class: str, speed: float, duration: float, ref_window: float, seed: int,
              summary: list, rt_target: float = RT_TARGET) -> None:
    case, desc = make_case(name, road_class, speed, duration, seed, end_stops=True)
    n_all = len(case.zr)
    n_ref = min(n_all, int(round(ref_window / DT_S)))
    print(f"\n== {name}: {desc}, SBDS configuration 1 with end stops, dt {DT_S:g} s")
    wall, res = time_simulate(case)
    rt = duration / wall
    print(f"  simulate       wall {wall * 1e3:8.1f} ms (best of {REPEATS})  real-time factor {rt:7.1f}x  "
          f"end-stop engagements {res.stop_engagements} (contact {np.mean(res.channels['contact'] != 0):.1%}"
          " of samples)")
    w_rk, x_rk, nfev_rk = run_rk45(case, n_all)
    print(f"  solve_ivp RK45 wall {w_rk * 1e3:8.1f} ms (1 run, rtol 1e-8 atol 1e-10, {nfev_rk} RHS calls)  "
          f"RK45 / simulate = {w_rk / wall:.1f}x")
    w_ref, x_ref, switches, nfev_ref = run_reference(case, n_ref, REF_STOPS)
    n_eng_win = int(np.sum((res.channels["contact"][1:n_ref] != 0) & (res.channels["contact"][:n_ref - 1] == 0)))
    print(f"  reference      DOP853 rtol 1e-11 atol 1e-13, terminal events at contact switches, on the first "
          f"{n_ref * DT_S:g} s{'' if n_ref == n_all else ' only'} ({w_ref:.1f} s wall, {switches} switches located, {nfev_ref} RHS calls; "
          f"simulate has {n_eng_win} engagements there)")
    ref = case.outputs_of(x_ref)
    e_sim = errors(sim_channels(res), ref, n_ref)
    e_rk = errors(case.outputs_of(x_rk), ref, n_ref)
    print(f"  max error against the reference over {n_ref * DT_S:g} s (absolute [SI], relative to RMS):")
    print_errors(f"simulate ({CONTACT})", e_sim)
    print_errors("solve_ivp RK45 rtol 1e-8", e_rk)
    reg_ref = case.regime_of(x_ref)
    mis_sim = int(np.sum(res.channels["contact"][:n_ref] != reg_ref))
    mis_rk = int(np.sum(case.regime_of(x_rk[:n_ref]) != reg_ref))
    print(f"    samples in a different contact regime from the reference: simulate {mis_sim}, RK45 {mis_rk} "
          f"(of {n_ref}; each such sample carries a stop_c * velocity jump in sprung_acc)")
    if mis_rk:
        agree = case.regime_of(x_rk[:n_ref]) == reg_ref
        y_rk = case.outputs_of(x_rk[:n_ref])
        e_agree = {ch: float(np.max(np.abs(y_rk[ch][agree] - ref[ch][agree]))) for ch in CHANNELS}
        print("    RK45 over the samples in the same regime only: "
              + "; ".join(f"{ch} {e:.2e}" for ch, e in e_agree.items()))
    ratio = w_rk / wall
    acc_ok = worst(e_sim) <= worst(e_rk)
    summary.append((f"{name}: end stops engage", res.stop_engagements > 0, f"{res.stop_engagements} engagements"))
    summary.append((f"{name}: simulate >= {rt_target:g}x real time", rt >= rt_target,
                    f"{wall * 1e3:.1f} ms for {duration:g} s = {rt:.1f}x"))
    summary.append((f"{name}: >= {IVP_TARGET:g}x faster than RK45", ratio >= IVP_TARGET, f"{ratio:.1f}x"))
    summary.append((f"{name}: accuracy >= RK45's", acc_ok,
                    f"worst rel err simulate {worst(e_sim):.1e} vs RK45 {worst(e_rk):.1e}"))



def linear_case(duration: float, ref_window: float, seed: int, summary: list) -> None:
    case, desc = make_case("E 30 linear", "E", 30.0, duration, seed, end_stops=False)
    n_all = len(case.zr)
    n_ref = min(n_all, int(round(ref_window / DT_S)))
    print(f"\n== linear case: {desc}, SBDS configuration 1 without end stops, dt {DT_S:g} s")
    wall, res = time_simulate(case)
    print(f"  simulate         wall {wall * 1e3:8.1f} ms (best of {REPEATS})  real-time factor {duration / wall:7.1f}x")
    w_fr, y_fr = run_forced_response(case)
    print(f"  forced_response  wall {w_fr * 1e3:8.1f} ms (best of 3, FOH input)  "
          f"forced_response / simulate = {w_fr / wall:.1f}x")
    exact = sim_channels(res)
    e_fr = errors(y_fr, exact, n_all)
    w_ref, x_ref, _, nfev = run_reference(case, n_ref, REF_LINEAR)
    e_x = errors(exact, case.outputs_of(x_ref), n_ref)
    print(f"  max difference (absolute [SI], relative to RMS):")
    print_errors(f"forced_response vs simulate, {duration:g} s", e_fr)
    print_errors(f"simulate vs DOP853 1e-12, {n_ref * DT_S:g} s", e_x)
    print(f"    (DOP853 rtol 1e-12 atol 1e-14 cross-check: {w_ref:.1f} s wall, {nfev} RHS calls)")
    summary.append(("linear: simulate no slower than forced_response", wall <= w_fr,
                    f"{wall * 1e3:.0f} ms vs {w_fr * 1e3:.0f} ms ({w_fr / wall:.1f}x)"))
    summary.append(("linear: exact discretisation = DOP853 1e-12", worst(e_x) < 1e-8,
                    f"worst rel diff {worst(e_x):.1e} (< 1e-8)"))
    summary.append(("linear: forced_response agrees (same FOH)", worst(e_fr) < 1e-8,
                    f"worst rel diff {worst(e_fr):.1e} (< 1e-8)"))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="2 s runs instead of 20 s (smoke test)")
    ap.add_argument("--seed", type=int, default=1, help="road seed (default 1)")
    ap.add_argument("--rough", default="F:30", help="rougher road CLASS:KMH (default F:30)")
    ap.add_argument("--ref-window", type=float, default=None,
                    help="seconds of end-stop reference from the start (default: the whole run)")
    args = ap.parse_args(argv)
    duration = 2.0 if args.quick else 20.0
    ref_window = duration if args.ref_window is None else min(args.ref_window, duration)
    lin_window = 0.5 if args.quick else 2.0
    rough_class, rough_speed = args.rough.split(":")
    t_start = time.perf_counter()
    print(f"bench_sim: {duration:g} s runs at dt {DT_S:g} s{' (--quick: targets are for 20 s runs)' if args.quick else ''}; "
          f"simulate: {CONTACT}; OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}")
    summary: list[tuple[str, bool, str]] = []
    compile_case(summary)
    stop_case("E 30", "E", 30.0, duration, ref_window, args.seed, summary, RT_TARGET_E30)
    stop_case(f"{rough_class} {float(rough_speed):g}", rough_class, float(rough_speed), duration, ref_window,
              args.seed, summary)
    linear_case(duration, lin_window, args.seed, summary)
    print(f"\n== summary ({duration:g} s runs, dt {DT_S:g} s; total bench time "
          f"{time.perf_counter() - t_start:.0f} s)")
    for label, ok, figure in summary:
        print(f"  {'PASS' if ok else 'FAIL'}  {label:<48s} {figure}")
    return 0 if all(ok for _, ok, _ in summary) else 1


if __name__ == "__main__":
    sys.exit(main())
