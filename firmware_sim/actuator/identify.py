"""Damping identified as on the rig: sine excitation at constant duty, in-phase force.

Also the closed-form oracle for what the rectifier's diodes do to it: the two diode drops
make the force a dead zone in velocity, ``F = c_em * sign(v) * max(|v| - v_d, 0)`` with
``v_d = 2 Vd / (ke i_g k_theta)``, whose fundamental (describing function) is
``c_em * (1 - (2/pi) (asin d + d sqrt(1 - d^2)))`` for ``d = v_d / V <= 1``.
"""

from __future__ import annotations

import math

import numpy as np

from firmware_sim.actuator.circuit import Actuator, ActuatorInputError
from firmware_sim.actuator.datasheet import Datasheet
from protocols.value_tables import Mode

#: Fewest samples per excitation cycle the identification accepts.
MIN_SAMPLES_PER_CYCLE = 32


def diode_threshold_mps(ds: Datasheet) -> float:
    """Velocity below which the two conducting diodes block all current [m/s]."""
    return 2.0 * ds.diode_drop_v / (ds.ke * ds.motion_ratio)


def dead_zone_fundamental_ratio(threshold_mps: float, amplitude_mps: float) -> float:
    """Fundamental of a dead zone of half-width ``threshold_mps`` over its linear slope.

    Parameters
    ----------
    threshold_mps : float
        Dead-zone half-width (>= 0) [m/s].
    amplitude_mps : float
        Sine amplitude (> 0) [m/s].

    Returns
    -------
    float
        In [0, 1]: 1 with no dead zone, 0 when the sine never leaves it.

    Raises
    ------
    ActuatorInputError
        Negative threshold or non-positive amplitude.
    """
    if not (threshold_mps >= 0.0 and amplitude_mps > 0.0):
        raise ActuatorInputError(f"threshold {threshold_mps} must be >= 0 and amplitude {amplitude_mps} > 0")
    d = threshold_mps / amplitude_mps
    if d >= 1.0:
        return 0.0
    return 1.0 - (2.0 / math.pi) * (math.asin(d) + d * math.sqrt(1.0 - d * d))


def identify_damping(actuator: Actuator, duty: float, velocity_amplitude_mps: float, freq_hz: float,
                     mode: Mode = Mode.ENERGY, *, cycles: int = 2, settle_cycles: int | None = None,
                     dt_s: float = 1e-4) -> float:
    """Damping coefficient seen by a sine relative velocity at constant duty [N*s/m].

    ``c = 2 <F sin(wt)> / V`` over whole cycles: the force's fundamental in phase with the
    velocity, divided by its amplitude (friction included). The given actuator is not
    touched: a twin with the same datasheet, storage charge and model kind is excited
    (built directly in ``mode``, as on the bench, bypassing the transition table). In
    REGEN give it a storage with room: one that fills falls back to PASSIVE part-way.

    Parameters
    ----------
    actuator : Actuator
        The actuator to characterise.
    duty : float
        Duty in [0, 1] (ignored in PASSIVE and OPEN).
    velocity_amplitude_mps : float
        Amplitude of the relative velocity sine (> 0) [m/s].
    freq_hz : float
        Excitation frequency (> 0) [Hz].
    mode : Mode
        Mode to identify in.
    cycles : int
        Whole cycles evaluated (>= 1).
    settle_cycles : int, optional
        Cycles run first and discarded; default 0 averaged, 1 switching (LC transient).
    dt_s : float
        Largest step; shortened so a cycle holds a whole number of steps [s].

    Returns
    -------
    float
        Identified damping coefficient.

    Raises
    ------
    ActuatorInputError
        Non-positive amplitude, frequency or step, duty outside [0, 1], ``cycles < 1``,
        or fewer than ``MIN_SAMPLES_PER_CYCLE`` steps per cycle.
    """
    if not (velocity_amplitude_mps > 0.0 and math.isfinite(velocity_amplitude_mps)):
        raise ActuatorInputError(f"velocity amplitude {velocity_amplitude_mps} m/s is not allowed; allowed: > 0")
    if not (freq_hz > 0.0 and math.isfinite(freq_hz) and dt_s > 0.0):
        raise ActuatorInputError(f"frequency {freq_hz} Hz and step {dt_s} s must both be finite and > 0")
    if cycles < 1:
        raise ActuatorInputError(f"cycles {cycles} is not allowed; allowed: >= 1")
    per_cycle = math.ceil(1.0 / (freq_hz * dt_s) - 1e-9)
    if per_cycle < MIN_SAMPLES_PER_CYCLE:
        raise ActuatorInputError(f"{per_cycle} steps per cycle at {freq_hz} Hz; allowed: >= "
                                 f"{MIN_SAMPLES_PER_CYCLE} (shorten dt_s)")
    settle = (1 if actuator.switching else 0) if settle_cycles is None else settle_cycles
    twin = Actuator(actuator.datasheet, mode=mode, duty=duty, soc=actuator.soc, switching=actuator.switching)
    # Phase at mid-step: the velocity is held over each step, so this is where it belongs.
    phase = 2.0 * math.pi * (np.arange((settle + cycles) * per_cycle) + 0.5) / per_cycle
    force = twin.run(velocity_amplitude_mps * np.sin(phase), 1.0 / (freq_hz * per_cycle)).force_n
    kept = slice(settle * per_cycle, None)
    return float(2.0 * np.mean(force[kept] * np.sin(phase[kept])) / velocity_amplitude_mps)
