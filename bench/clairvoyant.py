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

- The design model is :mod:`controller.horizon`'s, at the plant step: the controller's
  own linear plant with its SBDS contact regimes blended. The absorber is the controller's
  model of it as an ideal element (:class:`~controller.damping.ActuatorModel`): the
  electromagnetic damping ``u`` through the rectifier's dead band plus the no-load damping,
  ``u`` within the energy-consumption mode's span. No circuit, no PWM, no ECU trip: the
  current limit is a clip.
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

import numpy as np

from bench.tuning import CONSTRAINT_SLACK, SETTLE_S, ideal_absorber_run
from controller.horizon import Design, Problem, _force, design_model
from protocols.errors import ConfigError

#: Penalty weights of the continuation, each run warm-started from the last (tuned: the
#: last one leaves the linear model's constraints met to about 0.1 %).
PENALTIES = (10.0, 100.0, 1000.0)
#: L-BFGS-B iterations per penalty weight at most (tuned: 150 left E40 2.6 points short of 400).
MAX_ITERATIONS = 400
#: Margin kept inside the slack in the design model, for the replay on the firmware's
#: plant (end stops, its own integrator) (tuned: the replays meet the slack).
MODEL_MARGIN = 0.01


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
    actuator = load_actuator_model()
    span = actuator.damping_range(Mode.ENERGY)
    return design_model(load_plant_model(), dt_s, block, sbds=configuration == "sbds", c0=actuator.c0,
                        dead_v=actuator.dead_velocity_m_s, f_cap=CURRENT_SHARE * actuator.max_force_n,
                        u_max=span.max_n_s_per_m - actuator.c0, road_v=np.diff(zr) / dt_s, first=first)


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
