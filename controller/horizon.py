"""The controller's plant over a horizon: for a damping schedule, the judged outputs'
sums of squares and their exact gradient, compiled; and the box-constrained solver the
receding-horizon law plans with.

- The design model is the controller's own linear plant (``controller.plant_model``) in
  its three SBDS contact regimes, blended over :data:`CONTACT_WIDTH_M` at the stroke so the
  cost is smooth, and discretised at its step. The absorber is an ideal element: the
  damping ``u`` above ``c0`` through a dead band ``v_d``,
  ``F = c0 v + clip(u (|v| - v_d)+ sign v, +-F_cap)``, each step.
- :class:`Problem` runs it forward from a state ``x0`` over a road (its velocity per step),
  and its adjoint backward (:meth:`Problem.gradient`).
- :func:`plan` minimises a weighted sum of those sums over ``u`` per period, each within
  ``[0, u_max]`` (as shares of ``u_max``), by a spectral projected gradient (Birgin, Martinez and Raydan 2000):
  a few iterations from a warm start cost a few forward and backward passes.

Users: the receding-horizon law (:class:`controller.laws.RecedingHorizon`) and the
clairvoyant reference (:mod:`bench.clairvoyant`), which plans a whole road at once.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from numba import njit

if TYPE_CHECKING:
    from controller.plant_model import PlantModel

#: Deformation over which the design model passes from free to in contact [m] (tuned: a
#: hard switch at the stroke makes the cost jump with the contact's step, which stalls the
#: line search; the replay on the firmware's plant has the hard stops).
CONTACT_WIDTH_M = 0.002
#: The judged outputs, in the design's order: the objective's first, then the constrained
#: ones (and the SBDS deformation with the SBDS: :func:`judged`).
JUDGED = ("sprung_acc", "dynamic_load", "deflection")

#: The solver's line search: costs it may stay above (the last few: non-monotone), the
#: sufficient decrease, the trial steps at most (1, 1/2, 1/4: a plan's cost is bounded, for
#: the control period); the spectral step's bounds. This project's choices, narrower than
#: Birgin, Martinez and Raydan's (assumed; the trials tuned by hand with the mpc law's
#: solver steps: controller/default.toml).
NONMONOTONE = 5
ARMIJO = 1e-4
LINE_TRIALS = 3
MIN_STEP, MAX_STEP = 1e-6, 1e3


def judged(sbds: bool) -> tuple[str, ...]:
    """The design's judged outputs, in its order (:data:`JUDGED`, and the SBDS deformation
    with the SBDS)."""
    return (*JUDGED, *(("sbds_deformation",) if sbds else ()))


class Design(NamedTuple):
    """The discrete design model and one road, as the compiled passes take them.

    Per-regime arrays have the SBDS contact regime + 1 as their first index (lower stop,
    free, upper stop; all three alike without the SBDS).
    """

    ad: np.ndarray          # (3, n, n) state transition over a plant step
    b_force: np.ndarray     # (3, n) force column, force held over the step
    b_road: np.ndarray      # (3, n) road velocity column, held over the step
    b_const: np.ndarray     # (3, n) the stop's preload over a step
    v_row: np.ndarray       # (n,) absorber velocity
    out_c: np.ndarray       # (3, m, n) outputs judged: sprung acceleration first, then the constrained
    out_force: np.ndarray   # (3, m)
    out_road: np.ndarray    # (3, m)
    out_const: np.ndarray   # (3, m)
    deformation: int        # state index of the SBDS deformation (0 without the SBDS: never in contact)
    stroke_m: float         # SBDS stroke Mh (inf without the SBDS)
    contact_width_m: float  # deformation over which the model passes from free to in contact
    road_v: np.ndarray      # (N,) road velocity per plant step
    first: int              # first plant step counted (after the settle time)
    block: int              # plant steps per control period
    c0: float               # no-load damping [N*s/m]
    dead_v: float           # rectifier dead band [m/s]
    f_cap: float            # largest electromagnetic force the mapping asks for [N]
    u_max: float            # top of the electromagnetic damping span [N*s/m]


# The passes' helpers are inlined into them in numba's own IR (inline="always"): they run
# every step, and LLVM does not inline across the cached functions.
@njit(cache=True, error_model="numpy", inline="always")
def _force(u: float, v: float, c0: float, dead_v: float, f_cap: float) -> tuple[float, float, float]:
    """``(F, dF/dv, dF/du)`` of the absorber at velocity ``v`` and damping ``u``."""
    if v > dead_v:
        g = v - dead_v
    elif v < -dead_v:
        g = v + dead_v
    else:
        g = 0.0
    em = u * g
    if em > f_cap:
        return c0 * v + f_cap, c0, 0.0
    if em < -f_cap:
        return c0 * v - f_cap, c0, 0.0
    return c0 * v + em, c0 + (u if g != 0.0 else 0.0), g


@njit(cache=True, error_model="numpy", inline="always")
def _contact(x: np.ndarray, deformation: int, stroke_m: float, width_m: float) -> tuple[int, float, float]:
    """``(slot, share, d share / d deformation)``: the stop the SBDS is nearest (regime + 1)
    and how far in contact it is, a smoothstep over ``width_m`` centred on the stroke."""
    d = x[deformation]
    slot = 2 if d > 0.0 else 0
    t = (abs(d) - stroke_m) / width_m + 0.5
    if t <= 0.0:
        return slot, 0.0, 0.0
    if t >= 1.0:
        return slot, 1.0, 0.0
    return slot, t * t * (3.0 - 2.0 * t), 6.0 * t * (1.0 - t) / width_m * (1.0 if d > 0.0 else -1.0)


@njit(cache=True, error_model="numpy", inline="always")
def _affine(a, b, c, e, r, x, f, vr, out):  # pragma: no cover
    """``out = a[r] x + b[r] f + c[r] vr + e[r]`` (a state update or the judged outputs)."""
    for i in range(out.shape[0]):
        y = b[r, i] * f + c[r, i] * vr + e[r, i]
        for j in range(x.shape[0]):
            y += a[r, i, j] * x[j]
        out[i] = y


@njit(cache=True, error_model="numpy")
def _forward(u, ad, bf, br, bc, vrow, oc, of, orr, oco, dfm, stroke, width, vr, first, block, c0, dead_v,
             f_cap, xs, sums, x0, x_end):  # pragma: no cover
    n = ad.shape[1]
    m = oc.shape[1]
    x = x0.copy()
    free, stop = np.zeros(n), np.zeros(n)
    y_free, y_stop = np.zeros(m), np.zeros(m)
    sums[:] = 0.0
    for k in range(vr.shape[0]):
        xs[k, :] = x
        slot, share, _ = _contact(x, dfm, stroke, width)
        v = 0.0
        for j in range(n):
            v += vrow[j] * x[j]
        f, _, _ = _force(u[k // block], v, c0, dead_v, f_cap)
        # Out of contact (share 0) the blend is the free regime's alone: the stop's is skipped.
        if k >= first:
            _affine(oc, of, orr, oco, 1, x, f, vr[k], y_free)
            if share > 0.0:
                _affine(oc, of, orr, oco, slot, x, f, vr[k], y_stop)
                for i in range(m):
                    y_free[i] = (1.0 - share) * y_free[i] + share * y_stop[i]
            for i in range(m):
                sums[i] += y_free[i] * y_free[i]
        _affine(ad, bf, br, bc, 1, x, f, vr[k], free)
        if share > 0.0:
            _affine(ad, bf, br, bc, slot, x, f, vr[k], stop)
            for a in range(n):
                x[a] = (1.0 - share) * free[a] + share * stop[a]
        else:
            x[:] = free
    x_end[:] = x


@njit(cache=True, error_model="numpy")
def _backward(u, weights, ad, bf, br, bc, vrow, oc, of, orr, oco, dfm, stroke, width, vr, first, block, c0,
              dead_v, f_cap, xs, grad):  # pragma: no cover
    # The adjoint of _forward: lam is d(cost)/d(the state after step k), carried back.
    n = ad.shape[1]
    m = oc.shape[1]
    lam, new = np.zeros(n), np.zeros(n)
    free, stop = np.zeros(n), np.zeros(n)
    y_free, y_stop = np.zeros(m), np.zeros(m)
    # The step's model blended between free and in contact (the free one's own out of contact).
    a_mix, bf_mix, oc_mix, of_mix = np.empty((n, n)), np.empty(n), np.empty((m, n)), np.empty(m)
    grad[:] = 0.0
    for k in range(vr.shape[0] - 1, -1, -1):
        x = xs[k]
        slot, share, dshare = _contact(x, dfm, stroke, width)
        v = 0.0
        for j in range(n):
            v += vrow[j] * x[j]
        f, dfdv, dfdu = _force(u[k // block], v, c0, dead_v, f_cap)
        touching = share > 0.0 or dshare != 0.0
        if touching:
            _affine(ad, bf, br, bc, 1, x, f, vr[k], free)
            _affine(ad, bf, br, bc, slot, x, f, vr[k], stop)
            for a in range(n):
                bf_mix[a] = (1.0 - share) * bf[1, a] + share * bf[slot, a]
                for j in range(n):
                    a_mix[a, j] = (1.0 - share) * ad[1, a, j] + share * ad[slot, a, j]
            for i in range(m):
                of_mix[i] = (1.0 - share) * of[1, i] + share * of[slot, i]
                for j in range(n):
                    oc_mix[i, j] = (1.0 - share) * oc[1, i, j] + share * oc[slot, i, j]
            a_k, bf_k, oc_k, of_k = a_mix, bf_mix, oc_mix, of_mix
        else:
            a_k, bf_k, oc_k, of_k = ad[1], bf[1], oc[1], of[1]
        dldf, dlds = 0.0, 0.0  # d(cost)/d(force), d(cost)/d(contact share)
        for a in range(n):
            dldf += lam[a] * bf_k[a]
            if dshare != 0.0:
                dlds += lam[a] * (stop[a] - free[a])
        for j in range(n):
            s = 0.0
            for a in range(n):
                s += a_k[a, j] * lam[a]
            new[j] = s
        if k >= first:
            _affine(oc, of, orr, oco, 1, x, f, vr[k], y_free)
            if touching:
                _affine(oc, of, orr, oco, slot, x, f, vr[k], y_stop)
            else:
                y_stop[:] = y_free  # weighed by share and dshare, both 0
            for i in range(m):
                e = 2.0 * weights[i] * ((1.0 - share) * y_free[i] + share * y_stop[i])
                dldf += e * of_k[i]
                dlds += e * (y_stop[i] - y_free[i])
                for j in range(n):
                    new[j] += e * oc_k[i, j]
        new[dfm] += dlds * dshare
        grad[k // block] += dldf * dfdu
        for j in range(n):
            lam[j] = new[j] + dldf * dfdv * vrow[j]


class Problem:
    """Sums of squares of the judged outputs for a damping schedule, and their gradient,
    from the state ``x0`` (at rest when None; a receding-horizon use starts each window
    where the last one's committed periods left the plant, :attr:`final_state`)."""

    def __init__(self, d: Design, x0: np.ndarray | None = None) -> None:
        self.d = d
        self.x0 = np.zeros(d.ad.shape[1]) if x0 is None else np.array(x0, dtype=float)
        #: The state after the road's last step, as the last :meth:`sums` left it.
        self.final_state = np.zeros(d.ad.shape[1])
        self.periods = -(-len(d.road_v) // d.block)
        self._xs = np.empty((len(d.road_v), d.ad.shape[1]))
        self._sums = np.empty(d.out_c.shape[1])
        self._grad = np.empty(self.periods)
        # The compiled passes take the design's fields in their order, all but u_max.
        self._model = tuple(d)[:-1]

    def sums(self, u: np.ndarray) -> np.ndarray:
        """Sum over the counted steps of each judged output squared, for damping ``u`` per period."""
        _forward(u, *self._model, self._xs, self._sums, self.x0, self.final_state)
        return self._sums.copy()

    def gradient(self, u: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """Gradient over ``u`` of ``weights @ sums(u)``; :meth:`sums` must have run at ``u``."""
        _backward(u, weights, *self._model, self._xs, self._grad)
        return self._grad.copy()


def design_model(plant: PlantModel, dt_s: float, block: int, *, sbds: bool, c0: float, dead_v: float,
                 f_cap: float, u_max: float, road_v: np.ndarray | None = None, first: int = 0) -> Design:
    """The design model of ``plant`` at the step ``dt_s``, ``block`` steps a control period,
    with the absorber ``c0``, ``dead_v``, ``f_cap``, ``u_max`` (:class:`Design`), over
    ``road_v`` (one road velocity a step; none yet when None) counted from step ``first``."""
    outputs = judged(sbds)
    mats: dict[str, list[np.ndarray]] = {k: [] for k in ("ad", "bf", "br", "bc", "oc", "of", "or", "oco")}
    for regime in ((-1, 0, 1) if sbds else (0, 0, 0)):
        lin = plant.linear(sbds=sbds, regime=regime)
        rows = [lin.row(name) for name in outputs]
        for key, value in (*zip(("ad", "bf", "br", "bc"), lin.zoh(dt_s)),
                           ("oc", np.array([r.state for r in rows])), ("of", np.array([r.force for r in rows])),
                           ("or", np.array([r.road for r in rows])), ("oco", np.array([r.const for r in rows]))):
            mats[key].append(value)
    arr = {k: np.ascontiguousarray(np.array(v)) for k, v in mats.items()}
    return Design(
        ad=arr["ad"], b_force=arr["bf"], b_road=arr["br"], b_const=arr["bc"],
        v_row=lin.row("absorber_velocity").state, out_c=arr["oc"], out_force=arr["of"], out_road=arr["or"],
        out_const=arr["oco"], deformation=lin.states.index("zh-zu") if sbds else 0,
        stroke_m=plant.Mh if sbds else math.inf, contact_width_m=CONTACT_WIDTH_M,
        road_v=np.zeros(0) if road_v is None else np.asarray(road_v, dtype=float), first=first, block=block,
        c0=c0, dead_v=dead_v, f_cap=f_cap, u_max=u_max)


@njit(cache=True, error_model="numpy")
def _spg(x, step, iterations, weights, u_max, model, xs, sums, grad, x0, x_end):  # pragma: no cover
    # plan()'s solver on the shares x (in place), the passes' model arguments in the tuple
    # model (Problem's); returns the next step (the last spectral one, or that shortened by
    # a failed search) and the cost at x.
    n_u = x.shape[0]
    u, g, xn, d = np.empty(n_u), np.empty(n_u), np.empty(n_u), np.empty(n_u)
    recent = np.empty(NONMONOTONE)
    u[:] = x * u_max
    _forward(u, *model, xs, sums, x0, x_end)
    cost = np.dot(weights, sums)
    if not np.isfinite(cost):
        return step, cost  # a state the model cannot follow: the caller decides
    recent[0] = cost
    _backward(u, weights, *model, xs, grad)
    g[:] = grad * u_max
    kept = 1
    for _ in range(iterations):
        d[:] = np.minimum(np.maximum(x - step * g, 0.0), 1.0) - x
        slope = np.dot(g, d)
        if not slope < 0.0:
            break  # stationary within the box (or a NaN: judged by the caller)
        worst = recent[:min(kept, NONMONOTONE)].max()
        a = 1.0
        accepted = False
        for _ in range(LINE_TRIALS):
            xn[:] = x + a * d
            u[:] = xn * u_max
            _forward(u, *model, xs, sums, x0, x_end)
            fn = np.dot(weights, sums)
            if fn <= worst + ARMIJO * a * slope:  # False for a NaN cost
                accepted = True
                break
            a *= 0.5
        if not accepted:
            # No sufficient decrease along this direction: keep x, and start the next step
            # 2**LINE_TRIALS times shorter (x - step g projected is another direction).
            step = max(MIN_STEP, step * 0.5 ** LINE_TRIALS)
            continue
        _backward(u, weights, *model, xs, grad)
        sy = 0.0
        ss = 0.0
        for i in range(n_u):
            s_i = xn[i] - x[i]
            gn = grad[i] * u_max
            ss += s_i * s_i
            sy += s_i * (gn - g[i])
            g[i] = gn
        step = min(MAX_STEP, max(MIN_STEP, ss / sy)) if sy > 0.0 else MAX_STEP
        x[:] = xn
        cost = fn
        recent[kept % NONMONOTONE] = fn
        kept += 1
    return step, cost


class Plan(NamedTuple):
    """What :func:`plan` found."""

    share: np.ndarray  # the damping shares, each within [0, 1]
    step: float        # the next step (the last spectral one, or shortened by a failed search)
    cost: float        # the cost at ``share`` (not finite: a state the model cannot follow)


def plan(problem: Problem, weights: np.ndarray, share: np.ndarray, iterations: int,
         step: float = 1.0) -> Plan:
    """Lower ``weights @ problem.sums(share * u_max)`` over the damping shares ``share``
    (each within [0, 1]) by at most ``iterations`` steps of the spectral projected
    gradient, from ``share`` (a warm start), with a non-monotone Armijo line search (over
    the last :data:`NONMONOTONE` costs, at most :data:`LINE_TRIALS` trial steps halving from
    1; where none decreases enough, the next step starts ``2**LINE_TRIALS`` times
    shorter); compiled, one forward pass a trial point and one backward pass a step taken:
    at most ``1 + iterations * LINE_TRIALS`` forward and ``1 + iterations`` backward passes.
    A start whose cost is not finite is returned as it is. ``problem``'s buffers (its
    :attr:`Problem.final_state`) are as the last forward pass left them: after a failed
    search, a rejected trial's, not ``share``'s.
    """
    x = np.clip(np.asarray(share, dtype=float), 0.0, 1.0)
    step, cost = _spg(x, float(step), int(iterations), np.asarray(weights, dtype=float), float(problem.d.u_max),
                      problem._model, problem._xs, problem._sums, problem._grad, problem.x0, problem.final_state)
    return Plan(x, step, float(cost))
