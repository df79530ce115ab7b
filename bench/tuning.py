"""Tuning of the control laws, and the honest baselines they are measured against.

Every figure comes from the one-process closed loop (:func:`bench.reference_loop.run_reference_loop`:
the firmware's plant, circuit and sensors and the controller's core exchanging the DBC
frames in lockstep, which the CAN run reproduces) on the bench roads of PHYSICS.md (D 60,
E 40 and F 20 km/h), over several seeds: the same roads, seeds, duration and skipped
start for every law and for the baselines.

- One run is a plain function of (law, gains, road, seed): :func:`evaluate`. Runs are
  independent and deterministic, so they map over a process pool now and over Dask
  workers later, in any order.
- Figures of a road are the means over its seeds (:class:`RoadFigures`).
- The best fixed damper: ``c`` minimising the mean over roads of RMS sprung acceleration
  (each over the nominal damper's ``cs`` on that road), by the same optimiser as the laws.
  It is the reference of every constraint, so none binds it.
- A law's objective: the mean over roads of its RMS sprung acceleration over the best
  fixed damper's, with RMS dynamic load and deflection each at most 5 % above the fixed
  damper's and no more SBDS end-stop engagements, on every road; a violation adds
  ``PENALTY`` per unit of excess (relative, so the roads weigh alike).
- The upper bound the issue names (the "active bound"): the same plant with an ideal
  force actuator in the absorber's place, limited to the absorber's largest force, driven
  by an LQR on the true state (:func:`evaluate_ideal`); its weights tuned by the same
  optimiser under the same constraints. What a semi-active law reaches of the gap between
  the fixed damper and it is its share of that improvement. It bounds causal LQR designs,
  not the plant: the clairvoyant damper below beats it.
- Between the two, ``lqr_exact``: the lqr law on the true state through an ideal damper
  (:func:`exact_state_run`). What the lqr law loses against it is the cost of estimation,
  sensing and the circuit.
- Beside them, ``clairvoyant`` (``tune --check --clairvoyant``): the damping schedule
  optimised over the whole road known in advance (:mod:`bench.clairvoyant`), held to the
  same constraints (the SBDS deformation's RMS standing in for the end-stop count). It
  knows the road ahead and follows no law's structure; what a law lacks against it is
  what those two are worth to a damper together.
- The optimiser: scipy's bounded Powell (for one gain, Brent's method) in a normalised
  box of each law's tunable gains (:data:`TUNABLE`: log scale for scales, linear for
  shares), from the shipped defaults.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple, Self

import numpy as np

from protocols.errors import ConfigError

#: The bench roads of PHYSICS.md: (ISO 8608 class, speed [km/h]).
BENCH_ROADS_TEXT = "D60,E40,F20"
#: Seeds, duration and skipped start of the acceptance figures (issue 13).
DEFAULT_SEEDS = (1, 2, 3)
DEFAULT_DURATION_S = 20.0
#: Start of each run left out of the figures (controller warm-up, filter start) [s].
SETTLE_S = 1.0
#: Constraints: RMS dynamic load and deflection at most this much above the fixed damper's.
CONSTRAINT_SLACK = 0.05
#: Objective added per unit of relative excess over a constraint.
PENALTY = 10.0
#: The optimiser's tolerance on each gain, as a share of its search box (log scale for scales).
UNIT_XTOL = 0.02

#: Channels whose RMS the figures hold (the firmware's log names).
METRICS = ("sprung_acc", "dynamic_load", "deflection")


class Road(NamedTuple):
    """A bench road: ISO 8608 class and speed."""

    road_class: str
    speed_kmh: float

    @property
    def label(self) -> str:
        return f"{self.road_class}{self.speed_kmh:g}"


def parse_roads(text: str, *, option: str = "--roads") -> tuple[Road, ...]:
    """``"D60,E40,F20"`` -> roads.

    Raises
    ------
    ConfigError
        An item that is not a class A-H and a speed in (0, 150] km/h, or no road at all.
    """
    out = []
    for item in (x.strip() for x in text.split(",") if x.strip()):
        cls, speed = item[:1].upper(), item[1:]
        try:
            kmh = float(speed)
        except ValueError:
            raise ConfigError(f"{option} item {item!r}: expected CLASS then km/h, e.g. E40; allowed classes "
                              "A-H") from None
        if cls not in "ABCDEFGH" or not 0 < kmh <= 150:
            raise ConfigError(f"{option} item {item!r}; allowed: class A-H and 0 < km/h <= 150")
        out.append(Road(cls, kmh))
    if not out:
        raise ConfigError(f"{option} is empty; allowed: one or more of CLASS+km/h, e.g. {BENCH_ROADS_TEXT}")
    return tuple(out)


@dataclasses.dataclass(frozen=True)
class RunMetrics:
    """What one closed-loop run gave (after :data:`SETTLE_S`).

    Attributes
    ----------
    sprung_acc, dynamic_load, deflection : float
        RMS sprung mass acceleration [m/s^2], relative dynamic load [-], deflection [m].
    stop_engagements : int
        How many times the SBDS met an end stop.
    harvested_power_w : float
        Energy into the storage over the run's duration [W] (the actuator's ledger).
    stored_j, rh_j, rb_j, motor_copper_j : float
        The ledger's energy into the storage and heat in Rh, Rb and Rm over the run [J].
    ledger_residual_pct : float
        Mechanical energy in minus everything it went to, over the energy in [%].
    """

    sprung_acc: float
    dynamic_load: float
    deflection: float
    stop_engagements: int
    harvested_power_w: float = 0.0
    stored_j: float = 0.0
    rh_j: float = 0.0
    rb_j: float = 0.0
    motor_copper_j: float = 0.0
    ledger_residual_pct: float = 0.0


def stop_engagements(deformation_m: np.ndarray, stroke_m: float) -> int:
    """Times the SBDS deformation went from within ``+-stroke_m`` to beyond it."""
    out = np.abs(deformation_m) > stroke_m
    return int(np.count_nonzero(out[1:] & ~out[:-1]))


def run_metrics(log: Mapping[str, np.ndarray], stroke_m: float, ledger: Any = None, *,
                settle_s: float = SETTLE_S) -> RunMetrics:
    """The :class:`RunMetrics` of one run's plant log (``t_s``, the :data:`METRICS` and
    ``sbds_deformation``) after ``settle_s``, against the SBDS stroke ``stroke_m``, with the
    energy figures of ``ledger`` when given."""
    keep = log["t_s"] >= settle_s
    rms = {m: float(np.sqrt(np.mean(np.square(log[m][keep])))) for m in METRICS}
    energy: dict[str, float] = {}
    if ledger is not None:
        duration = float(log["t_s"][-1] - log["t_s"][0]) if len(log["t_s"]) > 1 else math.nan
        energy = {"harvested_power_w": ledger.stored_j / duration, "stored_j": ledger.stored_j, "rh_j": ledger.rh_j,
                  "rb_j": ledger.rb_j, "motor_copper_j": ledger.motor_copper_j,
                  "ledger_residual_pct": 100.0 * ledger.balance_error_j / max(ledger.mechanical_in_j, 1e-12)}
    return RunMetrics(rms["sprung_acc"], rms["dynamic_load"], rms["deflection"],
                      stop_engagements(log["sbds_deformation"][keep], stroke_m), **energy)


def _road_profile(road: Road, seed: int, duration_s: float) -> np.ndarray:
    from firmware_sim.physics.roads import RoadSpec, generate_road

    return generate_road(RoadSpec(road.road_class, road.speed_kmh, duration_s, seed=seed)).zr_m


def law_flags(law: str, gains: Mapping[str, float], *, configuration: str, regen: bool) -> dict[str, Any]:
    """The controller config keys of one run (``sbds-controller --set`` style): each gain
    a float (numpy's too), but for an integer one (the mpc law's ``iterations``)."""
    return {**{f"laws.{law}.{k}": v if isinstance(v, int) else float(v) for k, v in gains.items()},
            "sbds": configuration == "sbds",
            "modes.allow_regen": regen}


def evaluate(law: str, gains: Mapping[str, float], road: Road, seed: int, *, duration_s: float = DEFAULT_DURATION_S,
             configuration: str = "sbds", rate_hz: float = 500.0, regen: bool = False) -> RunMetrics:
    """One closed-loop run of ``law`` (or of a :data:`VARIANTS` entry) with ``gains`` on
    ``road`` (road and sensor noise seed ``seed``); a law with a road preview (``preview_s``
    among its gains) on a rig that gives as much.

    A plain function of its arguments (picklable, deterministic): map it over workers.

    Raises
    ------
    ConfigError
        Unknown law or gain, a gain out of range, a bad road.
    """
    from bench.reference_loop import run_reference_loop
    from controller.laws import parse_law
    from firmware_sim.physics.parameters import load_parameters

    law, fixed = VARIANTS.get(law, (law, {}))
    gains = {**fixed, **gains}
    zr = _road_profile(road, seed, duration_s)
    # A law with a road preview (its own default or a gain) runs on a rig that gives that
    # much of the road ahead.
    run = run_reference_loop(zr, configuration=configuration, law=law, rate_hz=rate_hz, seed=seed,
                             flags=law_flags(law, gains, configuration=configuration, regen=regen),
                             preview_s=getattr(parse_law(law, gains), "preview_s", 0.0))
    stroke = load_parameters().Mh if configuration == "sbds" else math.inf
    return run_metrics(run.log, stroke, run.ledger)


def relative_state_map(nodes: Sequence[str], sbds: bool) -> tuple[np.ndarray, np.ndarray]:
    """``(R, r)`` with ``R x + r zr`` the controller's plant-model state (relative to the
    road, ``controller.plant_model`` order) of the firmware's absolute state ``x`` over
    ``nodes`` (displacements, then velocities) and the road height ``zr``."""
    n = len(nodes)
    s, u = nodes.index("s"), nodes.index("u")
    velocity_nodes = (s, u, nodes.index("h")) if sbds else (s, u)
    m = len(velocity_nodes)
    rel, road_col = np.zeros((2 * m, 2 * n)), np.zeros(2 * m)
    rel[0, s], rel[0, u] = 1.0, -1.0          # zs - zu
    rel[1, u], road_col[1] = 1.0, -1.0        # zu - zr
    if sbds:
        rel[2, velocity_nodes[2]], rel[2, u] = 1.0, -1.0  # zh - zu
    for i, node in enumerate(velocity_nodes):
        rel[m + i, n + node] = 1.0            # vs, vu (, vh)
    return rel, road_col


def evaluate_ideal(law: str, gains: Mapping[str, float], road: Road, seed: int, *,
                   duration_s: float = DEFAULT_DURATION_S, configuration: str = "sbds",
                   rate_hz: float = 500.0) -> RunMetrics:
    """A run of the plant with an ideal element in the absorber's place on a bench road:
    :func:`active_run` for ``active`` (the upper bound; ``active_preview`` with
    :data:`PREVIEW_S` of the road ahead), :func:`exact_state_run` of the lqr
    law for ``lqr_exact`` (and with :data:`PREVIEW_S` of road preview for ``lqr_preview_exact``),
    :func:`bench.clairvoyant.clairvoyant_run` against the fixed
    damper ``gains["c"]`` for ``clairvoyant``.

    Raises
    ------
    ConfigError
        Unknown reference, unknown gain or a weight out of range.
    """
    from bench.clairvoyant import clairvoyant_run
    from firmware_sim.physics.parameters import load_parameters

    if law not in IDEAL:
        raise ConfigError(f"unknown reference {law!r}; allowed: {', '.join(IDEAL)}", key="--law")
    zr = _road_profile(road, seed, duration_s)
    if law in ("active", "active_preview"):
        log = active_run(gains, zr, configuration=configuration, rate_hz=rate_hz,
                         preview_s=PREVIEW_S if law == "active_preview" else 0.0)
    elif law == "clairvoyant":
        if set(gains) != {"c"}:
            raise ConfigError("the clairvoyant damper takes the fixed damper's c alone; allowed: c", key="c")
        log = clairvoyant_run(zr, gains["c"], configuration=configuration, rate_hz=rate_hz)
    else:
        if law == "lqr_preview_exact":
            gains = {"preview_s": PREVIEW_S, **gains}
        log = exact_state_run(IDEAL[law], gains, zr, configuration=configuration, rate_hz=rate_hz)
    return run_metrics(log, load_parameters().Mh if configuration == "sbds" else math.inf)


def road_ahead(zr_m: np.ndarray, rate_hz: float) -> np.ndarray:
    """The mean road velocity of each control period [m/s], as the plant steps through
    the road ``zr_m`` (sampled at the plant step, one command each period from step 0):
    what a preview design is given of the road ahead."""
    from firmware_sim.physics.timedomain import DEFAULT_DT_S

    zr = np.asarray(zr_m, dtype=float)
    return np.diff(zr[::round(1.0 / (rate_hz * DEFAULT_DT_S))]) * rate_hz


def active_run(gains: Mapping[str, float], zr_m: np.ndarray, *, configuration: str = "sbds",
               rate_hz: float = 500.0, preview_s: float = 0.0) -> dict[str, np.ndarray]:
    """An ideal force actuator in the absorber's place over the road ``zr_m`` (at the
    plant step): the upper bound's plant log.

    The firmware's plant (inertial mass and SBDS end stops included, no damper of its
    own) driven by ``-K x`` on its true state at ``rate_hz``, held over each period and
    clipped to the absorber's largest force (:attr:`ActuatorModel.max_force_n`); ``K``
    is the LQR of the controller's plant model for the weights in ``gains`` (the lqr
    law's ``q_load``, ``q_deflection``, ``q_sbds``, ``r_force``). With ``preview_s``, the
    lqr law's preview design, given the true road that far ahead (:func:`road_ahead`).

    Returns
    -------
    dict
        ``t_s`` and the :data:`METRICS` channels and ``sbds_deformation``, one sample per
        plant step.

    Raises
    ------
    ConfigError
        Unknown gain or a weight out of range.
    """
    from controller.damping import load_actuator_model
    from controller.laws import make_law
    from controller.plant_model import load_plant_model

    unknown = set(gains) - set(ACTIVE_GAINS)
    if unknown:
        raise ConfigError(f"unknown gain of the active bound; allowed: {', '.join(ACTIVE_GAINS)}",
                          key=min(unknown))
    law = make_law("lqr", {**gains, "c_base": 0.0, "preview_s": preview_s}, c_range=(0.0, 1.0)).with_plant(
        load_plant_model(), sbds=configuration == "sbds", rate_hz=rate_hz)
    gain = law.gain  # type: ignore[attr-defined]
    ahead = road_ahead(zr_m, rate_hz)
    f_max = load_actuator_model().max_force_n

    def command(period: int, state: np.ndarray, v_abs: float) -> Callable[[float], float]:
        force = -float(gain @ state) - law.preview_force(ahead[period:])  # type: ignore[attr-defined]
        force = min(max(force, -f_max), f_max)
        return lambda v: force

    return ideal_absorber_run(zr_m, command, configuration=configuration, rate_hz=rate_hz)


def exact_state_run(law: str, gains: Mapping[str, float], zr_m: np.ndarray, *, configuration: str = "sbds",
                    rate_hz: float = 500.0) -> dict[str, np.ndarray]:
    """A model-based law on the plant's true state, through an ideal damper: what the
    law would give with an exact observer, exact sensors and no circuit.

    ``law`` (``lqr``) is built from the controller's config as the controller builds it
    (shipped gains, ``gains`` on top), with regeneration off, so its range is the
    energy-consumption mode's; each period it is asked for its damping with the true
    state, which is clipped to that mode's reach at the present absorber velocity
    (:meth:`ActuatorModel.damping_range`: the diode drops and the current limit); within
    the period the force follows the velocity. The gap between this and the law in the
    closed loop is what estimation, sensing and the circuit cost. A law with a road
    preview (``preview_s`` among ``gains``) is given the true road ahead.

    Returns
    -------
    dict
        As :func:`active_run`.

    Raises
    ------
    ConfigError
        Not a model-based law; an unknown gain or one out of range.
    """
    from controller.config import load_config
    from controller.damping import load_actuator_model
    from controller.estimator import Estimate
    from controller.plant_model import load_plant_model
    from protocols.value_tables import Mode

    model = load_actuator_model()
    config = load_config(None, environ={}, flags={"law": law, **law_flags(law, gains, configuration=configuration,
                                                                          regen=False)})
    bound = config.law_params().with_range(*dataclasses.astuple(model.damping_range(Mode.ENERGY)))
    if not bound.needs_state:
        raise ConfigError(f"law {law!r} needs no state; allowed: a model-based law, e.g. lqr", key="--law")
    bound = bound.with_plant(load_plant_model(), sbds=configuration == "sbds", rate_hz=rate_hz)
    ahead = road_ahead(zr_m, rate_hz)
    preview_gain = getattr(bound, "preview_gain", None)
    previewed = 0 if preview_gain is None else len(preview_gain)

    def command(period: int, state: np.ndarray, v_abs: float) -> Callable[[float], float]:
        est = Estimate(0.0, 0.0, 0.0, 0.0, 0.0, v_abs, state=state,
                       road_preview=ahead[period:period + previewed] if previewed else None)
        reach = model.damping_range(Mode.ENERGY, v_abs)
        damping = min(max(bound.target_damping(est), reach.min_n_s_per_m), reach.max_n_s_per_m)
        return lambda v: damping * v

    return ideal_absorber_run(zr_m, command, configuration=configuration, rate_hz=rate_hz)


def ideal_absorber_run(zr_m: np.ndarray, command: Callable[[int, np.ndarray, float], Callable[[float], float]], *,
                       configuration: str, rate_hz: float) -> dict[str, np.ndarray]:
    """The firmware's plant with an ideal element in the absorber's place: each control
    period ``command(period, state, v_abs)`` (the period's index from 0, the controller's
    plant-model state, true, and the absorber velocity) gives the period's force law, a
    function of the absorber velocity that each plant step applies. Returns the plant log
    (as :func:`active_run`)."""
    from firmware_sim.physics.parameters import load_parameters
    from firmware_sim.physics.timedomain import Plant

    sbds = configuration == "sbds"
    plant = Plant.from_parameters(load_parameters(), configuration)
    zr = np.asarray(zr_m, dtype=float)
    plant.reset(zr[0])
    steps = round(1.0 / (rate_hz * plant.dt_s))
    rel, road_col = relative_state_map(plant.net.nodes, sbds)
    v_row = plant.absorber_velocity_row
    log: dict[str, list[float]] = {name: [] for name in ("t_s", *METRICS, "sbds_deformation")}
    for k in range(len(zr) - 1):
        v_abs = float(v_row @ plant.x)
        if k % steps == 0:
            force_of = command(k // steps, rel @ plant.x + road_col * plant.zr, v_abs)
        plant.step(zr[k + 1], force_n=force_of(v_abs), cs=0.0)
        y = plant.outputs_now()
        log["t_s"].append((k + 1) * plant.dt_s)
        for name in METRICS:
            log[name].append(y[name])
        log["sbds_deformation"].append(y.get("sbds_deformation", 0.0))
    return {name: np.asarray(v) for name, v in log.items()}


# -- figures over roads and seeds --------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RoadFigures:
    """Means over a road's seeds (the :class:`RunMetrics` of the same names)."""

    sprung_acc: float
    dynamic_load: float
    deflection: float
    stop_engagements: float
    harvested_power_w: float = 0.0

    @classmethod
    def mean(cls, runs: Sequence[RunMetrics]) -> RoadFigures:
        return cls(**{f.name: float(np.mean([getattr(r, f.name) for r in runs])) for f in dataclasses.fields(cls)})


Figures = dict[str, RoadFigures]


@dataclasses.dataclass(frozen=True)
class Score:
    """A law's figures judged against the fixed damper's.

    Attributes
    ----------
    objective : float
        Mean relative RMS sprung acceleration plus the penalties.
    feasible : bool
        Every constraint met on every road.
    change_pct : dict
        Per road and metric, the change against the reference [%].
    """

    objective: float
    feasible: bool
    change_pct: dict[str, dict[str, float]]


def meets_constraints(change_pct: Mapping[str, float]) -> bool:
    """Whether one road's change against the fixed damper (``Score.change_pct[road]``: RMS
    changes in %, end-stop engagements as a count) keeps the constraints: RMS dynamic load
    and deflection each at most :data:`CONSTRAINT_SLACK` above, no more engagements."""
    slack = 100.0 * CONSTRAINT_SLACK + 1e-7  # at the limit, up to rounding, is met
    return (change_pct["dynamic_load"] <= slack and change_pct["deflection"] <= slack
            and change_pct["stop_engagements"] <= 0)


def score(figures: Mapping[str, RoadFigures], reference: Mapping[str, RoadFigures], *,
          constrained: bool = True) -> Score:
    """Judge ``figures`` against ``reference`` (module docstring; ``constrained=False``:
    the mean relative sprung acceleration alone, as for the fixed damper's own search)."""
    total, excess = 0.0, 0.0
    change: dict[str, dict[str, float]] = {}
    for label, fig in figures.items():
        ref = reference[label]
        ratio = {m: getattr(fig, m) / getattr(ref, m) for m in METRICS}
        change[label] = {m: 100.0 * (r - 1.0) for m, r in ratio.items()}
        change[label]["stop_engagements"] = fig.stop_engagements - ref.stop_engagements
        total += ratio["sprung_acc"]
        excess += max(0.0, ratio["dynamic_load"] - 1.0 - CONSTRAINT_SLACK)
        excess += max(0.0, ratio["deflection"] - 1.0 - CONSTRAINT_SLACK)
        excess += max(0.0, fig.stop_engagements - ref.stop_engagements) / max(ref.stop_engagements, 1.0)
    mean = total / len(figures)
    if not constrained:
        return Score(mean, True, change)
    return Score(mean + PENALTY * excess, all(meets_constraints(ch) for ch in change.values()), change)


# -- tunable gains --------------------------------------------------------------------------------


class GainSpec(NamedTuple):
    """One tunable gain: its search interval and scale (the law's own bounds are wider)."""

    name: str
    lo: float
    hi: float
    log: bool = True

    def to_unit(self, value: float) -> float:
        """Where ``value`` lies in the box, 0 to 1; a value outside the box (a shipped gain
        of 0 on a log scale, say) starts the search at the nearer end."""
        value = min(self.hi, max(self.lo, value))
        a, b, v = (math.log10(x) for x in (self.lo, self.hi, value)) if self.log else (self.lo, self.hi, value)
        return min(1.0, max(0.0, (v - a) / (b - a)))

    def from_unit(self, u: float) -> float:
        u = min(1.0, max(0.0, u))
        if self.log:
            return 10.0 ** (math.log10(self.lo) + u * (math.log10(self.hi) - math.log10(self.lo)))
        return self.lo + u * (self.hi - self.lo)


_LQR_GAINS = (GainSpec("q_deflection", 1.0, 1e7), GainSpec("q_sbds", 1.0, 1e7), GainSpec("r_force", 1e-11, 1e-6),
              GainSpec("c_base", 1_000.0, 46_000.0), GainSpec("stop_margin", 0.5, 2.0, log=False))
_Q_LOAD = GainSpec("q_load", 1e-2, 1e4)
_PREVIEW_BOX = (_Q_LOAD, *_LQR_GAINS)
_ACTIVE_BOX = (_Q_LOAD, GainSpec("q_deflection", 1.0, 1e7), GainSpec("q_sbds", 1.0, 1e7),
               GainSpec("r_force", 1e-11, 1e-6))
#: What the tuner varies per law, and where (assumed search boxes: the laws' physical
#: scales; the bounds a config may set are the laws' own, wider ones). ``active`` (and
#: ``active_preview``) is the upper bound's LQR, ``lqr_exact`` the lqr law's gains,
#: ``lqr_preview`` and ``lqr_preview_exact`` those and the load's weight (with the road ahead,
#: the load is what binds on E40) (:data:`IDEAL`, :data:`VARIANTS`); ``mpc`` its cost's weights.
TUNABLE: Mapping[str, tuple[GainSpec, ...]] = {
    "fixed": (GainSpec("c", 1_000.0, 46_000.0),),
    "skyhook_onoff": (GainSpec("c_min", 150.0, 20_000.0), GainSpec("c_max", 5_000.0, 46_000.0)),
    "skyhook": (GainSpec("c_sky", 1_000.0, 200_000.0), GainSpec("c_min", 150.0, 20_000.0)),
    "groundhook": (GainSpec("c_ground", 1_000.0, 200_000.0), GainSpec("c_min", 150.0, 20_000.0)),
    "hybrid": (GainSpec("alpha", 0.0, 1.0, log=False), GainSpec("c_sky", 1_000.0, 200_000.0),
               GainSpec("c_ground", 1_000.0, 200_000.0), GainSpec("c_min", 150.0, 20_000.0)),
    "add": (GainSpec("c_min", 150.0, 20_000.0), GainSpec("c_max", 5_000.0, 46_000.0)),
    "lqr": _LQR_GAINS,
    "lqr_exact": _LQR_GAINS,
    "lqr_preview": _PREVIEW_BOX,
    "lqr_preview_exact": _PREVIEW_BOX,
    "active": _ACTIVE_BOX,
    "active_preview": _ACTIVE_BOX,
    "mpc": (GainSpec("w_load", 1e-2, 1e2), GainSpec("w_deflection", 1e-2, 1e2), GainSpec("w_sbds", 1e-2, 1e2)),
}
#: The references on the plant with an ideal element in the absorber's place, by the name
#: the tuner and ``--check`` give them, and the law whose design each takes: ``active`` the
#: upper bound (an ideal force actuator driven by the lqr law's LQR, :func:`active_run`),
#: ``lqr_exact`` the lqr law itself on the true state through an ideal damper
#: (:func:`exact_state_run`, the lqr law's gains), ``clairvoyant`` the damping schedule
#: optimised with the road known in advance (:mod:`bench.clairvoyant`, held to the fixed
#: damper's constraints), ``lqr_preview_exact`` the lqr law designed for and given
#: :data:`PREVIEW_S` of the road ahead, on the true state through an ideal damper, and
#: ``active_preview`` the upper bound given the same preview.
IDEAL: Mapping[str, str] = {"active": "lqr", "active_preview": "lqr", "lqr_exact": "lqr", "lqr_preview_exact": "lqr",
                            "clairvoyant": "fixed"}
#: The road preview of the ``lqr_preview_exact`` reference [s] (assumed; a time, so its distance
#: grows with speed: 1.7 / 3.3 / 5 m ahead at 20 / 40 / 60 km/h, what a look-ahead sensor
#: or, for the rear stations and the slower roads, a leading road wheel could give).
PREVIEW_S = 0.3
#: Closed-loop runs of a law with settings the tuner keeps: ``lqr_preview`` is the lqr law
#: with :data:`PREVIEW_S` of road preview, on a rig whose RoadPreview frames give it.
VARIANTS: Mapping[str, tuple[str, Mapping[str, float]]] = {"lqr_preview": ("lqr", {"preview_s": PREVIEW_S})}
#: The weights the active bound takes (the lqr law's design weights).
ACTIVE_GAINS = ("q_load", "q_deflection", "q_sbds", "r_force")
#: The active bound's weights where a report needs them (tuned: ``sbds-theory tune --law
#: active --roads D60,E40,F20 --seeds 1,2,3 --duration-s 20 --configuration sbds --rate-hz
#: 500 --maxfev 80``, against the best fixed damper of the same settings, 16 798 N*s/m).
#: Marginally infeasible: F20's deflection is +5.05 % against the 5 % allowed, so ``--check``
#: hatches it; the bound is overstated there by that much.
ACTIVE_WEIGHTS: Mapping[str, float] = {"q_load": 76.5392, "q_deflection": 67160.8, "q_sbds": 91928.0,
                                       "r_force": 4.80823e-08}
#: The ``lqr_preview_exact`` reference's gains, where the tuner starts and ``--check`` judges it
#: (tuned: ``sbds-theory tune --law lqr_preview_exact --roads D60,E40,F20 --seeds 1,2
#: --duration-s 10 --configuration sbds --rate-hz 500 --maxfev 80``, started from a first
#: tune of the same command with ``--maxfev 60`` from the lqr law's gains that left q_load
#: out, at the law's 0; q_load then starts at its box's lower end. c_base and stop_margin
#: are the lqr law's: the tuner tried others and found none better).
PREVIEW_GAINS: Mapping[str, float] = {"q_load": 1.78564, "q_deflection": 81425.2, "q_sbds": 118142.0,
                                      "r_force": 4.91604e-08, "c_base": 37900.0, "stop_margin": 1.47}
#: The names that start from, and are judged at, :data:`PREVIEW_GAINS`.
AT_PREVIEW_GAINS = ("lqr_preview", "lqr_preview_exact")


def shipped_gains(law: str) -> dict[str, float]:
    """The tunable gains of ``law`` as the controller's shipped config has them (the
    references not in it: :data:`ACTIVE_WEIGHTS`, :data:`PREVIEW_GAINS`).

    Raises
    ------
    ConfigError
        Unknown law (naming the allowed ones).
    """
    from controller.config import ControllerConfig

    if law not in TUNABLE:
        raise ConfigError(f"unknown law {law!r}; allowed: {', '.join(TUNABLE)}", key="--law")
    if law in ("active", "active_preview", *AT_PREVIEW_GAINS):
        start = PREVIEW_GAINS if law in AT_PREVIEW_GAINS else ACTIVE_WEIGHTS
        return {spec.name: float(start[spec.name]) for spec in TUNABLE[law]}
    params = getattr(ControllerConfig().laws, IDEAL.get(law, law))
    out = {}
    for spec in TUNABLE[law]:
        value = getattr(params, spec.name)
        # An unset bound means "the actuator's range": start the search from its end.
        out[spec.name] = float(value) if value is not None else (spec.lo if spec.name == "c_min" else spec.hi)
    return out


# -- running many --------------------------------------------------------------------------------


class Job(NamedTuple):
    """One run: what :func:`run_job` maps over."""

    law: str
    gains: tuple[tuple[str, float], ...]
    road: Road
    seed: int
    duration_s: float
    configuration: str
    rate_hz: float
    regen: bool = False


def run_job(job: Job) -> RunMetrics:
    """:func:`evaluate` (or :func:`evaluate_ideal` for the :data:`IDEAL` references) of one job."""
    gains = dict(job.gains)
    if job.law in IDEAL:
        return evaluate_ideal(job.law, gains, job.road, job.seed, duration_s=job.duration_s,
                              configuration=job.configuration, rate_hz=job.rate_hz)
    return evaluate(job.law, gains, job.road, job.seed, duration_s=job.duration_s,
                    configuration=job.configuration, rate_hz=job.rate_hz, regen=job.regen)


@dataclasses.dataclass
class Settings:
    """Roads, seeds and run settings shared by every evaluation of a tuning or check.

    Raises
    ------
    ConfigError
        No road or seed, a duration too short for the skipped start, a bad configuration.
    """

    roads: tuple[Road, ...]
    seeds: tuple[int, ...] = DEFAULT_SEEDS
    duration_s: float = DEFAULT_DURATION_S
    configuration: str = "sbds"
    rate_hz: float = 500.0
    jobs: int = 1

    def __post_init__(self) -> None:
        if not self.roads:
            raise ConfigError(f"--roads is empty; allowed: e.g. {BENCH_ROADS_TEXT}", key="--roads")
        if not self.seeds or any(s < 0 for s in self.seeds):
            raise ConfigError("--seeds must name one or more seeds >= 0, e.g. 1,2,3", key="--seeds")
        if not 2 * SETTLE_S < self.duration_s <= 600:
            raise ConfigError(f"--duration-s {self.duration_s:g}; allowed: {2 * SETTLE_S:g} < s <= 600",
                              key="--duration-s")
        if self.configuration not in ("sbds", "original"):
            raise ConfigError(f"--configuration {self.configuration!r}; allowed: sbds, original",
                              key="--configuration")
        if not 1 <= self.jobs <= 64:
            raise ConfigError(f"--jobs {self.jobs}; allowed: 1..64", key="--jobs")

    def key(self) -> dict[str, Any]:
        """What a cached baseline must match to be reused."""
        return {"roads": [r.label for r in self.roads], "seeds": list(self.seeds), "duration_s": self.duration_s,
                "configuration": self.configuration, "rate_hz": self.rate_hz, "settle_s": SETTLE_S}


#: A set of runs longer than this reports its progress [s] (assumed: an optimiser's
#: evaluation, about half a minute, prints its own line instead) ...
PROGRESS_AFTER_S = 60.0
#: ... at most this often [s] (assumed).
PROGRESS_EVERY_S = 30.0


class Evaluator:
    """Maps runs over a process pool (or in this process for ``jobs=1``) and reports
    progress with an ETA through ``say``: the optimisers per evaluation, and
    :meth:`figures` itself once one set of runs takes longer than :data:`PROGRESS_AFTER_S`
    (the clairvoyant damper's, for one)."""

    def __init__(self, settings: Settings, say: Callable[[str], None] = print,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.settings = settings
        self.say = say
        self.clock = clock
        self._pool: concurrent.futures.Executor | None = None

    def __enter__(self) -> Self:
        if self.settings.jobs > 1:
            self._pool = concurrent.futures.ProcessPoolExecutor(max_workers=self.settings.jobs)
        return self

    def __exit__(self, *exc: object) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None

    def figures(self, law: str, gains: Mapping[str, float], *, regen: bool = False) -> Figures:
        """Per road, the means over the seeds of ``law`` with ``gains``."""
        st = self.settings
        jobs = [Job(law, tuple(sorted(gains.items())), road, seed, st.duration_s, st.configuration, st.rate_hz, regen)
                for road in st.roads for seed in st.seeds]
        results: Iterable[RunMetrics] = (self._pool.map(run_job, jobs) if self._pool is not None
                                         else map(run_job, jobs))
        by_road: dict[str, list[RunMetrics]] = {}
        t0 = last = self.clock()
        for done, (job, res) in enumerate(zip(jobs, results), start=1):
            by_road.setdefault(job.road.label, []).append(res)
            now = self.clock()
            if now - t0 > PROGRESS_AFTER_S and now - last > PROGRESS_EVERY_S and done < len(jobs):
                last = now
                self.say(f"    {law}: {done}/{len(jobs)} runs, elapsed {(now - t0) / 60:.1f} min, "
                         f"ETA {(now - t0) / done * (len(jobs) - done) / 60:.1f} min")
        return {label: RoadFigures.mean(runs) for label, runs in by_road.items()}


@dataclasses.dataclass
class Tuned:
    """The outcome of a tuning: gains, figures and their score."""

    law: str
    gains: dict[str, float]
    figures: Figures
    score: Score
    evaluations: int

    def as_json(self) -> dict[str, Any]:
        return {"law": self.law, "gains": self.gains, "evaluations": self.evaluations,
                "objective": self.score.objective, "feasible": self.score.feasible,
                "change_pct": self.score.change_pct,
                "figures": {k: dataclasses.asdict(v) for k, v in self.figures.items()}}


def optimise(law: str, evaluator: Evaluator, reference: Figures | None, *, maxfev: int,
             start: Mapping[str, float] | None = None) -> Tuned:
    """Tune ``law``'s gains (:data:`TUNABLE`) against ``reference`` (None: the fixed
    damper's own search, against the nominal damper, unconstrained).

    Raises
    ------
    ConfigError
        Unknown law; ``maxfev`` below 1.
    """
    import scipy.optimize

    if law not in TUNABLE:
        raise ConfigError(f"unknown law {law!r}; allowed: {', '.join(TUNABLE)}", key="--law")
    if maxfev < 1:
        raise ConfigError(f"--maxfev {maxfev}; allowed: >= 1", key="--maxfev")
    specs = TUNABLE[law]
    x0 = start if start is not None else shipped_gains(law)
    u0 = np.array([s.to_unit(x0[s.name]) for s in specs])
    cache: dict[tuple[float, ...], tuple[float, dict[str, float], Figures, Score]] = {}
    t0 = time.monotonic()
    best: list[Any] = [math.inf, None]
    nominal: list[Figures] = []

    def reference_figures() -> Figures:
        if reference is not None:
            return reference
        if not nominal:  # the fixed damper's own search: relative to the nominal cs
            from firmware_sim.physics.parameters import load_parameters

            evaluator.say(f"nominal damper cs = {load_parameters().cs:.0f} N*s/m (normalises the fixed search)")
            nominal.append(evaluator.figures("fixed", {"c": load_parameters().cs}))
        return nominal[0]

    def f(u: np.ndarray) -> float:
        key = tuple(np.round(np.clip(u, 0.0, 1.0), 6))
        if key in cache:
            return cache[key][0]
        gains = {s.name: s.from_unit(ui) for s, ui in zip(specs, key)}
        if "c_min" in gains and "c_max" in gains and gains["c_min"] > gains["c_max"]:
            gains["c_min"], gains["c_max"] = gains["c_max"], gains["c_min"]
        try:
            figs = evaluator.figures(law, gains)
        except ConfigError as exc:  # a design the law refuses (e.g. no LQR solution): infeasible
            evaluator.say(f"   refused: {exc}")
            cache[key] = (math.inf, gains, {}, Score(math.inf, False, {}))
            return math.inf
        sc = score(figs, reference_figures(), constrained=reference is not None)
        cache[key] = (sc.objective, gains, figs, sc)
        n = len(cache)
        if sc.objective < best[0]:
            best[:] = [sc.objective, key]
        elapsed = time.monotonic() - t0
        eta = elapsed / n * max(0, maxfev - n)
        evaluator.say(f"  [{n}/{maxfev}] objective {sc.objective:.4f} (best {best[0]:.4f})"
                      f"{'' if sc.feasible else ' infeasible'}  "
                      + " ".join(f"{k}={v:.4g}" for k, v in gains.items())
                      + f"  elapsed {elapsed / 60:.1f} min, ETA {eta / 60:.1f} min")
        return sc.objective

    bounds = [(0.0, 1.0)] * len(specs)
    # Tolerances in the normalised box: 2 % of a gain's (log) range is below what the
    # objective resolves (a law's RMS moves ~1 % with a 1e-4 change of a gain: the loop is
    # sensitive), so finer line searches only spend the budget on noise.
    if len(specs) == 1:
        scipy.optimize.minimize_scalar(lambda x: f(np.array([x])), bounds=(0.0, 1.0), method="bounded",
                                       options={"maxiter": maxfev, "xatol": UNIT_XTOL})
    else:
        scipy.optimize.minimize(f, u0, method="Powell", bounds=bounds,
                                options={"maxfev": maxfev, "xtol": UNIT_XTOL, "ftol": 1e-3})
    _, gains, figs, sc = cache[best[1]]
    return Tuned(law, gains, figs, sc, len(cache))


# -- files ------------------------------------------------------------------------------------------


def baseline_path(out: Path) -> Path:
    return out / "baseline_fixed.json"


def load_cached(path: Path, settings: Settings) -> dict[str, Any] | None:
    """A cached tuning result made with the same settings, else None."""
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if data.get("settings") == settings.key() else None


def figures_from_json(data: Mapping[str, Any]) -> Figures:
    return {k: RoadFigures(**v) for k, v in data["figures"].items()}


def write_result(path: Path, tuned: Tuned, settings: Settings, command: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({**tuned.as_json(), "settings": settings.key(), "command": command}, indent=2),
                    encoding="utf-8")


def toml_snippet(tuned: Tuned, command: str) -> str:
    """The ``[laws.NAME]`` lines of the tuned gains, with provenance and the command (for a
    reference of :data:`IDEAL`, commented: it is not a controller law)."""
    if tuned.law in IDEAL:
        return "\n".join([f"# {tuned.law}: a reference, not a controller law; tuned: {command}",
                          *(f"# {k} = {v:.6g}" for k, v in tuned.gains.items())])
    law, fixed = VARIANTS.get(tuned.law, (tuned.law, {}))
    lines = [f"[laws.{law}]  # tuned: {command}"]
    lines += [f"{k} = {v:.6g}" for k, v in tuned.gains.items()]
    # A variant's own settings need the rig too (a preview needs sbds-firmware --preview-s).
    lines += [f"# {k} = {v:.6g}  # {tuned.law}: with a rig that gives it" for k, v in fixed.items()]
    return "\n".join(lines)


__all__ = [
    "ACTIVE_GAINS",
    "ACTIVE_WEIGHTS",
    "BENCH_ROADS_TEXT",
    "CONSTRAINT_SLACK",
    "DEFAULT_DURATION_S",
    "DEFAULT_SEEDS",
    "IDEAL",
    "METRICS",
    "PENALTY",
    "SETTLE_S",
    "TUNABLE",
    "VARIANTS",
    "Evaluator",
    "Figures",
    "GainSpec",
    "Job",
    "Road",
    "RoadFigures",
    "RunMetrics",
    "Score",
    "Settings",
    "Tuned",
    "active_run",
    "evaluate",
    "evaluate_ideal",
    "exact_state_run",
    "optimise",
    "parse_roads",
    "run_job",
    "run_metrics",
    "score",
    "shipped_gains",
    "stop_engagements",
]


# -- the commands' work (sbds-theory tune) -------------------------------------------------------


def command_line(law: str, settings: Settings, maxfev: int) -> str:
    """The command that reproduces a tuning (written beside the tuned gains)."""
    return (f"sbds-theory tune --law {law} --roads {','.join(r.label for r in settings.roads)} "
            f"--seeds {','.join(map(str, settings.seeds))} --duration-s {settings.duration_s:g} "
            f"--configuration {settings.configuration} --rate-hz {settings.rate_hz:g} --maxfev {maxfev}")


def best_fixed(evaluator: Evaluator, out: Path, *, maxfev: int, refresh: bool = False) -> Tuned:
    """The best fixed damper for these settings: cached in ``out`` when made with the same
    ones, else found (and cached)."""
    path = baseline_path(out)
    cached = None if refresh else load_cached(path, evaluator.settings)
    if cached is not None:
        figs = figures_from_json(cached)
        evaluator.say(f"best fixed damper (cached in {path}): c = {cached['gains']['c']:.0f} N*s/m")
        return Tuned("fixed", cached["gains"], figs, score(figs, figs), cached["evaluations"])
    evaluator.say("best fixed damper: searching c (each evaluation: every road and seed)")
    tuned = optimise("fixed", evaluator, None, maxfev=maxfev)
    write_result(path, tuned, evaluator.settings, command_line("fixed", evaluator.settings, maxfev))
    evaluator.say(f"best fixed damper: c = {tuned.gains['c']:.0f} N*s/m after {tuned.evaluations} evaluations")
    return tuned


def tune(law: str, evaluator: Evaluator, out: Path, *, maxfev: int, fixed_maxfev: int = 25) -> dict[str, Any]:
    """Tune ``law`` (``fixed``: the baseline itself; ``active``: the upper bound;
    ``lqr_exact``: the lqr law on the true state) against the best fixed damper; write
    ``tune_<law>.json`` into ``out``.

    Raises
    ------
    ConfigError
        Unknown law; bad settings.
    """
    if law not in TUNABLE:
        raise ConfigError(f"unknown law {law!r}; allowed: {', '.join(TUNABLE)}", key="--law")
    baseline = best_fixed(evaluator, out, maxfev=fixed_maxfev if law != "fixed" else maxfev, refresh=law == "fixed")
    if law == "fixed":
        tuned = baseline
    else:
        evaluator.say(f"tuning {law}: {', '.join(s.name for s in TUNABLE[law])} (at most {maxfev} evaluations)")
        tuned = optimise(law, evaluator, baseline.figures, maxfev=maxfev)
        write_result(out / f"tune_{law}.json", tuned, evaluator.settings,
                     command_line(law, evaluator.settings, maxfev))
    command = command_line(law, evaluator.settings, maxfev)
    return {"law": law, "tuned": tuned.as_json(), "baseline": baseline.as_json(), "command": command,
            "toml": toml_snippet(tuned, command)}


def check(laws: Sequence[str], evaluator: Evaluator, out: Path, *, fixed_maxfev: int = 25,
          fixed_c: float | None = None, clairvoyant: bool = False) -> dict[str, Any]:
    """Each law at the controller's shipped gains against the best fixed damper and the
    upper bound (its tuned weights when ``out`` holds them for these settings, else
    :data:`ACTIVE_WEIGHTS`), and, when lqr is among ``laws``, ``lqr_exact`` at the lqr
    law's gains, ``lqr_preview_exact`` and the closed-loop ``lqr_preview`` at
    :data:`PREVIEW_GAINS` and ``active_preview`` at the
    upper bound's weights (its share of the bound's improvement is then above 100 %).

    Parameters
    ----------
    fixed_c : float, optional
        The fixed damper to judge against [N*s/m] (one found with other settings, to spare
        its search); None: the best fixed damper for these settings (cached or searched).
    clairvoyant : bool
        Also the clairvoyant damper (:mod:`bench.clairvoyant`; about two minutes a run).

    Raises
    ------
    ConfigError
        An unknown law; a fixed damping outside the search box.
    """
    from controller.laws import LAW_NAMES

    unknown = [law for law in laws if law not in LAW_NAMES]
    if unknown:
        raise ConfigError(f"--laws: unknown {unknown[0]!r}; allowed: {', '.join(LAW_NAMES)}", key="--laws")
    if fixed_c is None:
        baseline = best_fixed(evaluator, out, maxfev=fixed_maxfev)
    else:
        box = TUNABLE["fixed"][0]
        if not box.lo <= fixed_c <= box.hi:
            raise ConfigError(f"--fixed-c {fixed_c:g}; allowed: {box.lo:g} .. {box.hi:g} N*s/m", key="--fixed-c")
        evaluator.say(f"fixed damper given: c = {fixed_c:.0f} N*s/m")
        figs = evaluator.figures("fixed", {"c": fixed_c})
        baseline = Tuned("fixed", {"c": fixed_c}, figs, score(figs, figs), 1)
    cached = load_cached(out / "tune_active.json", evaluator.settings)
    active_gains = cached["gains"] if cached is not None else dict(ACTIVE_WEIGHTS)
    evaluator.say(f"active bound: {'tuned here' if cached else 'bench.tuning.ACTIVE_WEIGHTS'}")
    rows: dict[str, Any] = {}
    references = ("active", *(["clairvoyant"] if clairvoyant else []),
                  *(["lqr_exact", "lqr_preview_exact", "active_preview"] if "lqr" in laws else []))
    for law in (*references, *laws, *(["lqr_preview"] if "lqr" in laws else [])):
        gains = (active_gains if law in ("active", "active_preview") else {"c": baseline.gains["c"]} if law == "clairvoyant"
                 else dict(PREVIEW_GAINS) if law in AT_PREVIEW_GAINS else {})
        t0 = time.monotonic()
        figs = evaluator.figures(law, gains)
        sc = score(figs, baseline.figures)
        rows[law] = {"figures": {k: dataclasses.asdict(v) for k, v in figs.items()}, "change_pct": sc.change_pct,
                     "objective": sc.objective, "feasible": sc.feasible}
        evaluator.say(f"  {law}: objective {sc.objective:.4f}{'' if sc.feasible else ' (constraints not met)'} "
                      f"({time.monotonic() - t0:.0f} s)")
    def share_of(reference: str, change: Mapping[str, Mapping[str, float]]) -> dict[str, float]:
        ref = rows[reference]["change_pct"] if reference in rows else {}
        return {road: (100.0 * ch["sprung_acc"] / ref[road]["sprung_acc"]
                       if road in ref and ref[road]["sprung_acc"] < 0 else math.nan) for road, ch in change.items()}

    for row in rows.values():
        row["share_of_possible_pct"] = share_of("active", row["change_pct"])
        row["share_of_clairvoyant_pct"] = share_of("clairvoyant", row["change_pct"])
    payload = {"settings": evaluator.settings.key(), "baseline": baseline.as_json(), "active_gains": active_gains,
               "laws": rows}
    (out / "check.json").write_text(json.dumps(payload, indent=2, default=float), encoding="utf-8")
    write_check_figure(out / "check.png", payload)
    return payload


def check_table(payload: Mapping[str, Any]) -> list[tuple[Any, ...]]:
    """Rows ``law, road, a_s %, load %, deflection %, engagements, share of the active
    bound %, share of the clairvoyant damper %`` (nan where it was not run) of a check."""
    rows = []
    for law, row in payload["laws"].items():
        for road, ch in row["change_pct"].items():
            rows.append((law, road, ch["sprung_acc"], ch["dynamic_load"], ch["deflection"],
                         ch["stop_engagements"], row["share_of_possible_pct"][road],
                         row.get("share_of_clairvoyant_pct", {}).get(road, math.nan)))
    return rows


def write_check_figure(path: Path, payload: Mapping[str, Any]) -> Path:
    """RMS sprung acceleration change against the best fixed damper, per law and road,
    with the upper bound among them; hatched where a law breaks a constraint."""
    from bench import plots

    laws = list(payload["laws"])
    roads = list(payload["laws"][laws[0]]["change_pct"])

    def broken(law: str, road: str) -> bool:
        return not meets_constraints(payload["laws"][law]["change_pct"][road])

    return plots.bars(path, laws, {road: [payload["laws"][law]["change_pct"][road]["sprung_acc"] for law in laws]
                                   for road in roads},
                      hatched={road: [broken(law, road) for law in laws] for road in roads},
                      lines={"target -15 %": -15.0},
                      title=f"against the best fixed damper, {payload['baseline']['gains']['c']:.0f} N*s/m\n"
                            "hatched: a constraint broken",
                      ylabel="RMS sprung acceleration change [%]")


#: Harvest weights of the Pareto sweep (0: the law as designed, 1: the harvester alone).
PARETO_WEIGHTS = (0.0, 0.25, 0.5, 0.75, 1.0)


def pareto(law: str, evaluator: Evaluator, out: Path, weights: Sequence[float] = PARETO_WEIGHTS) -> dict[str, Any]:
    """RMS sprung acceleration against mean harvested power as the harvest weight of
    ``law`` (at its shipped gains) goes from 0 to 1, regeneration allowed; and the law
    without regeneration, the comfort reference. One figure per road in ``out``.

    Raises
    ------
    ConfigError
        An unknown or unweighted law, or a weight outside [0, 1].
    """
    from controller.laws import LAWS, BoundedLaw

    cls = LAWS.get(law)
    if cls is None or not issubclass(cls, BoundedLaw):
        allowed = ", ".join(n for n, c in LAWS.items() if issubclass(c, BoundedLaw))
        raise ConfigError(f"--law {law!r} has no harvest weight; allowed: {allowed}", key="--law")
    if not weights or any(not 0.0 <= w <= 1.0 for w in weights):
        raise ConfigError(f"--weights {list(weights)}; allowed: one or more numbers in [0, 1]", key="--weights")
    points: dict[str, list[dict[str, float]]] = {}
    reference = evaluator.figures(law, {}, regen=False)
    for w in weights:
        t0 = time.monotonic()
        figs = evaluator.figures(law, {"harvest_weight": w}, regen=True)
        evaluator.say(f"  {law} harvest weight {w:g}: " + ", ".join(
            f"{road} {f.sprung_acc:.3g} m/s^2 {f.harvested_power_w:.1f} W" for road, f in figs.items())
            + f" ({time.monotonic() - t0:.0f} s)")
        for road, fig in figs.items():
            points.setdefault(road, []).append({"weight": w, "sprung_acc": fig.sprung_acc,
                                                "harvested_power_w": fig.harvested_power_w,
                                                "dynamic_load": fig.dynamic_load, "deflection": fig.deflection})
    payload = {"law": law, "settings": evaluator.settings.key(), "points": points,
               "without_regen": {road: dataclasses.asdict(f) for road, f in reference.items()}}
    out.mkdir(parents=True, exist_ok=True)
    (out / f"pareto_{law}.json").write_text(json.dumps(payload, indent=2), encoding="utf-8")
    for road in points:
        write_pareto_figure(out / f"pareto_{law}_{road}.png", payload, road)
    return payload


def write_pareto_figure(path: Path, payload: Mapping[str, Any], road: str) -> Path:
    """RMS sprung acceleration against mean harvested power on one road, each point a
    harvest weight; the law without regeneration as a level."""
    from bench import plots

    pts = payload["points"][road]
    law = payload["law"]
    return plots.trade_off(path, [p["harvested_power_w"] for p in pts], [p["sprung_acc"] for p in pts],
                           [f"w={p['weight']:g}" for p in pts], label=f"{law}, regeneration, harvest weight 0 .. 1",
                           levels={f"{law} without regeneration": payload["without_regen"][road]["sprung_acc"]},
                           title=f"comfort against harvest, road {road}", xlabel="mean harvested power [W]",
                           ylabel="RMS sprung acceleration [m/s^2]")
