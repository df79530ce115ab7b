"""Calibration of the unknown suspension parameters against the study's published figures.

The study's parameter tables were not available (PHYSICS.md): ms, mu, ku, cu, cs, mh, Mh
and the road velocity amplitude V of the probability method are fitted, within plausible
bounds for a tracked-vehicle road-wheel station, to

- the eight Table-6 percentages (mean amplitude over a uniform 0.1-100 Hz grid, SBDS
  configuration 1 with the probability method versus original and versus ideal),
- the turning frequency fz = 4.06 Hz (original crosses ideal in sprung mass acceleration),
- the 34,763 N RMS inertial force of the original suspension on an E-class road at
  30 km/h (expected value from the road's white velocity PSD over the road band).

The objective is minimax: the largest residual, in percentage points for the Table-6
figures and in percent for fz and the RMS force. A least-squares fit tends to leave the
deflection far off (PHYSICS.md). Paper and derived values (mr, ks, kh = 1.5 ks,
ch = 0.5 cu) are held as the study gives them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from importlib import resources
from pathlib import Path

import numpy as np
from scipy.optimize import differential_evolution, minimize

from firmware_sim.physics import frequency as fr
from firmware_sim.physics.network import build_network
from firmware_sim.physics.parameters import SuspensionParameters, load_parameters, write_parameters
from firmware_sim.physics.roads import RoadSpec, velocity_psd
from runtime.config import Quantity, QuantitySpec, dump_quantities, load_quantities

#: Table 6 of the study: output -> (SBDS vs original %, SBDS vs ideal %) (paper).
TABLE6_PCT: dict[str, tuple[float, float]] = {
    "inertial_acc": (-82.14, -94.63),
    "sprung_acc": (-69.45, -31.25),
    "dynamic_load": (-11.93, 21.70),
    "deflection": (17.14, 1.23),
}
#: Turning frequency of the sprung mass acceleration, ideal vs original [Hz] (paper).
TURNING_FREQUENCY_HZ = 4.06
#: RMS inertial force, original suspension, E class 30 km/h 20 s [N] (paper).
RMS_INERTIAL_FORCE_N = 34763.0
RMS_ROAD = ("E", 30.0)

#: Fitted quantities and their bounds (PHYSICS.md, plausible for a road-wheel station).
BOUNDS: dict[str, tuple[float, float]] = {
    "ms": (1500.0, 5000.0),
    "mu": (100.0, 400.0),
    "ku": (0.5e6, 3.0e6),
    "cs": (3.0e3, 40.0e3),
    "cu": (0.5e3, 5.0e3),
    "mh": (1.0, 50.0),
    "Mh": (0.005, 0.060),
    "velocity_amplitude_mps": (0.01, 1.0),
}
#: Ratio tying ch to cu (paper: ch = 0.5 cu for the built SBDS).
CH_PER_CU = 0.5

#: Settings shipped beside the parameters: the calibrated V of the probability method.
CALIBRATION_SPECS = {"velocity_amplitude_mps": QuantitySpec("m/s", 0.0, 10.0)}



def default_calibration_path() -> Path:
    """Path of the shipped calibration settings (``calibration.toml``)."""
    return Path(str(resources.files("firmware_sim.physics") / "calibration.toml"))


def load_velocity_amplitude(path: str | Path | None = None) -> float:
    """The calibrated road velocity amplitude V of the probability method [m/s]."""
    p = Path(path) if path is not None else default_calibration_path()
    return load_quantities(p, CALIBRATION_SPECS)["velocity_amplitude_mps"].value


@dataclasses.dataclass(frozen=True)
class TargetRow:
    """One calibration target beside what the model gives."""

    name: str
    unit: str
    target: float
    model: float
    residual: float
    residual_unit: str


def expected_rms(params: SuspensionParameters, configuration: str, output: str,
                 road_class: str = RMS_ROAD[0], speed_kmh: float = RMS_ROAD[1],
                 band_hz: tuple[float, float] | None = None, n: int = 20000) -> float:
    """Expected RMS of an output on an ISO 8608 road (white road velocity PSD).

    ``rms^2 = integral |H_y/v(f)|^2 Gv df`` with ``Gv = (2 pi n0)^2 Gd(n0) u`` (one-sided),
    over the band the road generator produces at that speed (ISO 0.011-2.83 cycle/m) unless
    ``band_hz`` is given, so the figure is what a time-domain run shows on average.
    """
    if band_hz is None:
        spec = RoadSpec(road_class=road_class, speed_kmh=speed_kmh, duration_s=1.0)
        band_hz = (spec.f_low_hz, spec.f_high_hz)
    f = np.linspace(band_hz[0], band_hz[1], n)
    h = fr.frequency_response(build_network(params, configuration), f, [output])[output]
    gv = velocity_psd(road_class, speed_kmh / 3.6)
    return float(np.sqrt(np.trapezoid(np.abs(h) ** 2 * gv, f)))


def evaluate(params: SuspensionParameters, velocity_amplitude_mps: float, *,
             grid_step_hz: float = fr.GRID_STEP_HZ, fz_points: int = 4000) -> list[TargetRow]:
    """Every calibration target beside what ``params`` give, with its residual."""
    rows = []
    table = fr.mean_amplitude_table(params, velocity_amplitude_mps, grid_step_hz)
    for out, (vs_orig, vs_ideal) in TABLE6_PCT.items():
        for key, target in (("sbds_vs_original_pct", vs_orig), ("sbds_vs_ideal_pct", vs_ideal)):
            model = table[out][key]
            rows.append(TargetRow(f"{out} {key.replace('_pct', '').replace('_', ' ')}", "%", target, model,
                                  model - target, "points"))
    fz = fr.turning_frequency(params, fz_points)
    rows.append(TargetRow("turning frequency fz", "Hz", TURNING_FREQUENCY_HZ, fz,
                          100.0 * (fz / TURNING_FREQUENCY_HZ - 1) if np.isfinite(fz) else float("inf"), "%"))
    rms = expected_rms(params, "original", "inertial_force")
    rows.append(TargetRow("RMS inertial force, original, E 30 km/h", "N", RMS_INERTIAL_FORCE_N, rms,
                          100.0 * (rms / RMS_INERTIAL_FORCE_N - 1), "%"))
    return rows


def _apply(base: SuspensionParameters, x: np.ndarray) -> tuple[SuspensionParameters, float]:
    d = dict(zip(BOUNDS, map(float, x)))
    v = d.pop("velocity_amplitude_mps")
    return base.replace(**d, ch=CH_PER_CU * d["cu"]), v


@dataclasses.dataclass(frozen=True)
class CalibrationResult:
    """Outcome of :func:`calibrate`."""

    params: SuspensionParameters
    velocity_amplitude_mps: float
    rows: list[TargetRow]
    max_abs_residual: float
    evaluations: int


def calibrate(base: SuspensionParameters | None = None, *, seed: int = 1, maxiter: int = 150,
              popsize: int = 15, progress: Callable[[int, float], None] | None = None) -> CalibrationResult:
    """Fit the unknown parameters by a minimax differential evolution, then polish.

    Parameters
    ----------
    base : SuspensionParameters, optional
        Paper and derived values to hold (default: the shipped file).
    seed, maxiter, popsize : int
        Differential evolution settings (the fit is reproducible from ``seed``).
    progress : callable, optional
        Called as ``progress(iteration, best_objective)`` after every generation.

    Returns
    -------
    CalibrationResult
    """
    base = base or load_parameters()
    lo, hi = np.array(list(BOUNDS.values())).T
    count = [0]

    def objective(x: np.ndarray, step: float = 0.05) -> float:
        count[0] += 1
        x = np.clip(x, lo, hi)
        p, v = _apply(base, x)
        rows = evaluate(p, v, grid_step_hz=step, fz_points=800)
        return max(abs(r.residual) for r in rows)

    it = [0]

    def callback(xk: np.ndarray, convergence: float = 0.0) -> None:
        it[0] += 1
        if progress:
            progress(it[0], objective(xk))

    res = differential_evolution(objective, list(zip(lo, hi)), seed=seed, maxiter=maxiter, popsize=popsize,
                                 tol=1e-8, polish=False, callback=callback, init="sobol")
    # Polish the minimax on the fine grid (Nelder-Mead copes with the max's kinks).
    scale = hi - lo
    fine = minimize(lambda z: objective(lo + np.clip(z, 0, 1) * scale, fr.GRID_STEP_HZ),
                    (res.x - lo) / scale, method="Nelder-Mead",
                    options={"xatol": 1e-6, "fatol": 1e-4, "maxiter": 1500})
    x = lo + np.clip(fine.x, 0, 1) * scale
    p, v = _apply(base, x)
    rows = evaluate(p, v)
    return CalibrationResult(p, v, rows, max(abs(r.residual) for r in rows), count[0])


def calibrated_parameters(result: CalibrationResult, base: SuspensionParameters) -> SuspensionParameters:
    """``result.params`` with provenance ``calibrated`` on the fitted keys and ``derived`` on ch."""
    note = (f"sbds-theory calibrate: minimax fit of PHYSICS.md targets (max residual "
            f"{result.max_abs_residual:.2f}); bounds in firmware_sim/physics/calibration.py")
    prov: dict[str, Quantity] = dict(base.as_quantities())
    for key in BOUNDS:
        if key in prov:
            prov[key] = Quantity(getattr(result.params, key), prov[key].unit, "calibrated", note)
    prov["ch"] = Quantity(result.params.ch, "N*s/m", "derived", f"{CH_PER_CU} cu (paper ratio of the built SBDS)")
    return dataclasses.replace(result.params, provenance=prov)


def write_calibration(result: CalibrationResult, base: SuspensionParameters, params_path: str | Path,
                      calibration_path: str | Path) -> None:
    """Write the calibrated parameter file and the calibration settings file."""
    header = ("One road-wheel station of the tracked vehicle (PHYSICS.md). SI units.\n"
              "source: paper = a figure of the study; derived = computed from paper figures;\n"
              "calibrated = fitted by `sbds-theory calibrate`; assumed = engineering guess.")
    write_parameters(calibrated_parameters(result, base), params_path, header=header)
    q = {"velocity_amplitude_mps": Quantity(result.velocity_amplitude_mps, "m/s", "calibrated",
                                            "road velocity amplitude V of the probability method, fitted "
                                            "with the parameters")}
    Path(calibration_path).write_text(dump_quantities(q, header="Settings fitted by `sbds-theory calibrate`."),
                                      encoding="utf-8")


def rows_as_mapping(rows: list[TargetRow]) -> list[Mapping[str, object]]:
    """Rows for JSON output."""
    return [dataclasses.asdict(r) for r in rows]
