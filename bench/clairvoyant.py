"""The clairvoyant damper: the damping the absorber would follow if it knew the road ahead.

The tuned laws fall short of the -15 % target (issue 13). The active bound (an LQR driving
an ideal force actuator) shows what a causal *force* law does; this reference shows what
a *damper* can do when nothing is unknown: the whole road ahead, the true state, no
observer, no delay. It picks one damping per control period over the whole run to
minimise the RMS sprung acceleration, with the RMS dynamic load, the deflection and (with
the SBDS) its deformation each at most :data:`bench.tuning.CONSTRAINT_SLACK` above the
fixed damper's. The laws are held to the same load and deflection limits and to no more
end-stop engagements; the deformation's RMS stands in for that count here (the replay
counts the engagements, and the check judges them).

- The design model is the controller's own linear plant (``controller.plant_model``) in
  its three SBDS contact regimes, blended over :data:`CONTACT_WIDTH_M` at the stroke so the
  cost is smooth, and discretised at the plant step. The absorber is the controller's
  model of it as an ideal element (:class:`~controller.damping.ActuatorModel`): the
  electromagnetic damping ``u`` through the rectifier's dead band plus the no-load damping,
  ``F = c0 v + clip(u (|v| - v_d)+ sign v, +-F_cap)``, ``u`` within the energy-consumption
  mode's span, each plant step. No circuit, no PWM, no ECU trip: the current limit is a
  clip.
- The optimiser is scipy's L-BFGS-B over every period's ``u``, with quadratic penalties on
  the constraints raised in :data:`PENALTIES` (each stage warm-started); the gradient is
  the design model's exact adjoint (compiled forward and backward passes).
- The figures come from replaying the schedule on the firmware's plant (hard end stops)
  through :func:`bench.tuning.ideal_absorber_run`, the loop the other references use, and
  are judged as the laws are.

The problem is not convex, so the schedule is a good one found, not the best there is:
its figures are what this ideal damper *can* reach on that very road known in advance,
not a ceiling.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
from numba import njit

from bench.tuning import CONSTRAINT_SLACK, SETTLE_S, ideal_absorber_run
from protocols.errors import ConfigError

#: Penalty weights of the continuation, each run warm-started from the last (tuned: the
#: last one leaves the linear model's constraints met to about 0.1 %).
PENALTIES = (10.0, 100.0, 1000.0)
#: L-BFGS-B iterations per penalty weight at most (tuned: 150 left E40 2.6 points short of 400).
MAX_ITERATIONS = 400
#: Deformation over which the design model passes from free to in contact [m] (tuned: a
#: hard switch at the stroke makes the cost jump with the contact's step, which stalls the
#: line search; the replay on the firmware's plant has the hard stops).
CONTACT_WIDTH_M = 0.002
#: Margin kept inside the slack in the design model, for the replay on the firmware's
#: plant (end stops, its own integrator) (tuned: the replays meet the slack).
MODEL_MARGIN = 0.01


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


@njit(cache=True, error_model="numpy")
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


@njit(cache=True, error_model="numpy")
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


@njit(cache=True, error_model="numpy")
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
        if k >= first:
            _affine(oc, of, orr, oco, 1, x, f, vr[k], y_free)
            _affine(oc, of, orr, oco, slot, x, f, vr[k], y_stop)
            for i in range(m):
                y = (1.0 - share) * y_free[i] + share * y_stop[i]
                sums[i] += y * y
        _affine(ad, bf, br, bc, 1, x, f, vr[k], free)
        _affine(ad, bf, br, bc, slot, x, f, vr[k], stop)
        for a in range(n):
            x[a] = (1.0 - share) * free[a] + share * stop[a]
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
    grad[:] = 0.0
    for k in range(vr.shape[0] - 1, -1, -1):
        x = xs[k]
        slot, share, dshare = _contact(x, dfm, stroke, width)
        v = 0.0
        for j in range(n):
            v += vrow[j] * x[j]
        f, dfdv, dfdu = _force(u[k // block], v, c0, dead_v, f_cap)
        dldf, dlds = 0.0, 0.0  # d(cost)/d(force), d(cost)/d(contact share)
        if share > 0.0 or dshare != 0.0:
            _affine(ad, bf, br, bc, 1, x, f, vr[k], free)
            _affine(ad, bf, br, bc, slot, x, f, vr[k], stop)
        for a in range(n):
            dldf += lam[a] * ((1.0 - share) * bf[1, a] + share * bf[slot, a])
            if dshare != 0.0:
                dlds += lam[a] * (stop[a] - free[a])
        for j in range(n):
            s = 0.0
            for a in range(n):
                s += ((1.0 - share) * ad[1, a, j] + share * ad[slot, a, j]) * lam[a]
            new[j] = s
        if k >= first:
            _affine(oc, of, orr, oco, 1, x, f, vr[k], y_free)
            _affine(oc, of, orr, oco, slot, x, f, vr[k], y_stop)
            for i in range(m):
                e = 2.0 * weights[i] * ((1.0 - share) * y_free[i] + share * y_stop[i])
                dldf += e * ((1.0 - share) * of[1, i] + share * of[slot, i])
                dlds += e * (y_stop[i] - y_free[i])
                for j in range(n):
                    new[j] += e * ((1.0 - share) * oc[1, i, j] + share * oc[slot, i, j])
        new[dfm] += dlds * dshare
        grad[k // block] += dldf * dfdu
        for j in range(n):
            lam[j] = new[j] + dldf * dfdv * vrow[j]


def design(zr_m: np.ndarray, dt_s: float, *, configuration: str = "sbds", rate_hz: float = 500.0,
           settle_s: float = SETTLE_S) -> Design:
    """The design model of the controller's plant on the road ``zr_m`` sampled at the
    plant step ``dt_s``.

    Raises
    ------
    ConfigError
        A rate that is not a whole number of plant steps per period; a road too short.
    """
    from controller.damping import CURRENT_SHARE, load_actuator_model
    from controller.plant_model import load_plant_model
    from protocols.value_tables import Mode

    block = round(1.0 / (rate_hz * dt_s))
    if block < 1 or not math.isclose(block * rate_hz * dt_s, 1.0, rel_tol=1e-9):
        raise ConfigError(f"--rate-hz {rate_hz:g}; allowed: a whole number of plant steps ({dt_s:g} s) per period",
                          key="--rate-hz")
    zr = np.asarray(zr_m, dtype=float)
    if len(zr) < 2 * block:
        raise ConfigError(f"road of {len(zr)} samples; allowed: at least two control periods", key="road")
    first = math.ceil(settle_s / dt_s)
    if first >= len(zr) - 1:
        raise ConfigError(f"road of {(len(zr) - 1) * dt_s:g} s; allowed: longer than the settle time "
                          f"{settle_s:g} s", key="road")
    sbds = configuration == "sbds"
    model = load_plant_model()
    judged = ("sprung_acc", "dynamic_load", "deflection", *(("sbds_deformation",) if sbds else ()))
    mats: dict[str, list[np.ndarray]] = {k: [] for k in ("ad", "bf", "br", "bc", "oc", "of", "or", "oco")}
    for regime in ((-1, 0, 1) if sbds else (0, 0, 0)):
        plant = model.linear(sbds=sbds, regime=regime)
        rows = [plant.row(name) for name in judged]
        for key, value in (*zip(("ad", "bf", "br", "bc"), plant.zoh(dt_s)),
                           ("oc", np.array([r.state for r in rows])), ("of", np.array([r.force for r in rows])),
                           ("or", np.array([r.road for r in rows])), ("oco", np.array([r.const for r in rows]))):
            mats[key].append(value)
    arr = {k: np.ascontiguousarray(np.array(v)) for k, v in mats.items()}
    actuator = load_actuator_model()
    span = actuator.damping_range(Mode.ENERGY)
    return Design(
        ad=arr["ad"], b_force=arr["bf"], b_road=arr["br"], b_const=arr["bc"],
        v_row=plant.row("absorber_velocity").state, out_c=arr["oc"], out_force=arr["of"], out_road=arr["or"],
        out_const=arr["oco"], deformation=plant.states.index("zh-zu") if sbds else 0,
        stroke_m=model.Mh if sbds else math.inf, contact_width_m=CONTACT_WIDTH_M, road_v=np.diff(zr) / dt_s,
        first=first, block=block, c0=actuator.c0, dead_v=actuator.dead_velocity_m_s,
        f_cap=CURRENT_SHARE * actuator.max_force_n, u_max=span.max_n_s_per_m - actuator.c0)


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


def fixed_damper_sums(d: Design, c_fixed: float) -> np.ndarray:
    """:meth:`Problem.sums` of the fixed damper as the laws are judged against it on the
    design model: ``c_fixed * v``, the duty mapping making up for the dead band (so c0 =
    c_fixed and no electromagnetic part)."""
    return Problem(d._replace(c0=c_fixed, dead_v=0.0)).sums(np.zeros(-(-len(d.road_v) // d.block)))


def optimal_damping(zr_m: np.ndarray, dt_s: float, c_fixed: float, *, configuration: str = "sbds",
                    rate_hz: float = 500.0, settle_s: float = SETTLE_S) -> tuple[np.ndarray, Design]:
    """The electromagnetic damping per control period [N*s/m] that minimises the design
    model's RMS sprung acceleration on ``zr_m``, the other judged outputs' RMS held within
    the slack (less :data:`MODEL_MARGIN`) of a fixed damper ``c_fixed * v`` on the same
    model; and the design model.

    Raises
    ------
    ConfigError
        ``c_fixed`` outside the absorber's range; bad rate or road (:func:`design`).
    """
    import scipy.optimize

    d = design(zr_m, dt_s, configuration=configuration, rate_hz=rate_hz, settle_s=settle_s)
    if not d.c0 <= c_fixed <= d.c0 + d.u_max:
        raise ConfigError(f"fixed damping {c_fixed:g} N*s/m; allowed: {d.c0:g} .. {d.c0 + d.u_max:g}", key="c")
    prob = Problem(d)
    ref = fixed_damper_sums(d, c_fixed)
    w = np.full(prob.periods, (c_fixed - d.c0) / d.u_max)  # the start: the fixed damper
    limit = ((1.0 + CONSTRAINT_SLACK) * (1.0 - MODEL_MARGIN)) ** 2

    for mu in PENALTIES:
        def cost(wv: np.ndarray, mu: float = mu) -> tuple[float, np.ndarray]:
            u = wv * d.u_max
            ratio = prob.sums(u) / ref
            excess = np.maximum(ratio[1:] - limit, 0.0)
            weights = np.concatenate([[1.0], 2.0 * mu * excess]) / ref
            return float(ratio[0] + mu * np.sum(excess ** 2)), prob.gradient(u, weights) * d.u_max

        res = scipy.optimize.minimize(cost, w, jac=True, method="L-BFGS-B", bounds=[(0.0, 1.0)] * prob.periods,
                                      options={"maxiter": MAX_ITERATIONS})
        w = res.x
    return w * d.u_max, d


def replay(zr_m: np.ndarray, schedule: np.ndarray, d: Design, *, configuration: str = "sbds",
           rate_hz: float = 500.0) -> dict[str, np.ndarray]:
    """A damping schedule (one electromagnetic damping per control period, as
    :func:`optimal_damping` gives) on the firmware's plant, through
    :func:`bench.tuning.ideal_absorber_run`, with the design model's force law each plant
    step: the plant log (as :func:`bench.tuning.active_run` gives).

    Raises
    ------
    ValueError
        The schedule has fewer periods than the run has control ticks.
    """
    def command(period: int, state: np.ndarray, v_abs: float) -> Callable[[float], float]:
        if period >= len(schedule):
            raise ValueError(f"schedule of {len(schedule)} periods is shorter than the run's control ticks")
        u = float(schedule[period])
        return lambda v: _force(u, v, d.c0, d.dead_v, d.f_cap)[0]

    return ideal_absorber_run(zr_m, command, configuration=configuration, rate_hz=rate_hz)


def clairvoyant_run(zr_m: np.ndarray, c_fixed: float, *, configuration: str = "sbds",
                    rate_hz: float = 500.0) -> dict[str, np.ndarray]:
    """The optimised damping of :func:`optimal_damping`, replayed on the firmware's plant
    (:func:`replay`).

    Raises
    ------
    ConfigError
        As :func:`optimal_damping`.
    """
    from firmware_sim.physics.timedomain import DEFAULT_DT_S

    schedule, d = optimal_damping(zr_m, DEFAULT_DT_S, c_fixed, configuration=configuration, rate_hz=rate_hz)
    return replay(zr_m, schedule, d, configuration=configuration, rate_hz=rate_hz)
