"""Duty sweep: damping against PWM duty from the controller's model and from the firmware truth.

The model is the controller's own (``controller.damping``, eqs 30-31); the measurement
excites the firmware's circuit with a sine relative velocity at constant duty and takes
the in-phase force over the velocity (``firmware_sim.actuator.identify``). The bench
imports the controller's damping model, and only that, to compare it with the truth.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from controller.damping import load_actuator_model
from firmware_sim.actuator.circuit import Actuator
from firmware_sim.actuator.datasheet import load_datasheet
from firmware_sim.actuator.identify import identify_damping
from protocols.errors import ConfigError
from protocols.value_tables import Mode


def duty_sweep_payload(points: int = 21, velocity_amplitude_mps: float = 0.2, freq_hz: float = 2.0,
                       ideal_diodes: bool = False) -> dict[str, Any]:
    """Model and measured damping on a uniform duty grid (JSON-ready).

    Returns
    -------
    dict
        ``{"duty", "model_c", "measured_c", "c_passive", "c0", ...}`` in N*s/m.

    Raises
    ------
    ConfigError
        Fewer than 2 or more than 1001 points.
    """
    if not 2 <= points <= 1001:
        raise ConfigError(f"--points {points}; allowed: 2..1001")
    model = load_actuator_model()
    ds = load_datasheet()
    if ideal_diodes:
        ds = ds.replace(diode_drop_v=0.0)
    duty = np.linspace(0.0, 1.0, points)
    model_c = model.damping_n_s_per_m(duty, Mode.ENERGY)
    act = Actuator(ds)
    measured = [identify_damping(act, float(d), velocity_amplitude_mps, freq_hz, Mode.ENERGY) for d in duty]
    passive = identify_damping(act, 0.0, velocity_amplitude_mps, freq_hz, Mode.PASSIVE)
    return {"duty": duty.tolist(), "model_c": model_c.tolist(), "measured_c": measured,
            "c_passive": float(model.damping_n_s_per_m(0.0, Mode.PASSIVE)), "c_passive_measured": passive,
            "c0": float(model.damping_n_s_per_m(0.0, Mode.ENERGY)),
            "velocity_amplitude_mps": velocity_amplitude_mps, "freq_hz": freq_hz, "ideal_diodes": ideal_diodes}


def write_duty_figure(out: Path, payload: dict[str, Any]) -> Path:
    """Damping against duty (model and measured) and their difference, plus a CSV."""
    import matplotlib.pyplot as plt

    d = np.asarray(payload["duty"])
    m = np.asarray(payload["model_c"])
    s = np.asarray(payload["measured_c"])
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    ax.plot(d, m / 1e3, "-", label="controller model (eq. 31)")
    ax.plot(d, s / 1e3, "o", ms=4, label=f"firmware truth, {payload['velocity_amplitude_mps']:g} m/s "
                                        f"{payload['freq_hz']:g} Hz{' ideal diodes' if payload['ideal_diodes'] else ''}")
    ax.axhline(payload["c_passive"] / 1e3, color="0.5", ls="--", lw=1, label="passive c(Rb)")
    ax.set_ylabel("damping [kN*s/m]")
    ax.set_title("damping coefficient against PWM duty")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax2.plot(d, (s - m) / 1e3, ".-", color="tab:red")
    ax2.set_xlabel("duty du [-]")
    ax2.set_ylabel("truth - model")
    ax2.grid(True, alpha=0.3)
    fig.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    path = out / "duty_sweep.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    with (out / "duty_sweep.csv").open("w", encoding="utf-8") as fh:
        fh.write("duty,model_c_n_s_per_m,measured_c_n_s_per_m\n")
        for row in zip(d, m, s):
            fh.write(",".join(f"{v:.6g}" for v in row) + "\n")
    return path


__all__ = ["duty_sweep_payload", "write_duty_figure"]
