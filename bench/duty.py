"""Duty sweep: damping against PWM duty from the controller's model and from the firmware truth.

Two sweeps of the firmware's circuit (the truth) with a sine absorber velocity:

- at constant duty (:func:`duty_sweep_payload`): the in-phase force over the velocity
  (``firmware_sim.actuator.identify``) against eq. 31 of the controller's model, which
  leaves the rectifier's diode drops out;
- through the controller's mapping (:func:`delivered_sweep`): for each duty ``du`` of the
  grid the command is eq. 31's damping at ``du``; every control period the mapping turns
  it into a duty at the velocity the controller is told (the motor speed of the
  AbsorberFrame at the period's start, in the DBC's resolution), as the control loop does.
  Delivered: the cycle's in-phase force over velocity, ``sum(F v) / sum(v^2)``. Reported:
  the TargetDamping the controller sent, weighted the same way (``sum(c_k v^2) /
  sum(v^2)``): where the command is out of reach at that speed the mapping takes the end of
  the range and says so. The reach of an amplitude is what duty 1 delivers over the whole
  cycle: the diodes take ``v_d / |v|`` off at every instant, so the top of eq. 31's range
  (46.4 kN*s/m) is beyond any duty at low speed (36.0 kN*s/m at 0.05 m/s).

The bench imports the controller's damping model, and only that, to compare it with the truth.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from controller.damping import Clamp, load_actuator_model
from firmware_sim.actuator.circuit import Actuator
from firmware_sim.actuator.datasheet import load_datasheet
from firmware_sim.actuator.identify import identify_damping
from protocols.errors import ConfigError
from protocols.value_tables import Mode

#: Velocity amplitudes of the delivered sweep [m/s]: from 0.05 m/s, with the 1 Hz
#: force-displacement loops at 10 mm (0.063 m/s) and 40 mm (0.251 m/s) (issue 13).
DELIVERED_AMPLITUDES_MPS = (0.05, 2 * math.pi * 0.010, 0.1, 0.2, 2 * math.pi * 0.040, 0.5)
#: Duties of the delivered sweep (the acceptance range 0.1 .. 1).
DELIVERED_DUTIES = tuple(round(0.1 * k, 1) for k in range(1, 11))
#: Resolution of the AbsorberFrame's MotorSpeed signal [rad/s] (suspension.dbc).
MOTOR_SPEED_RESOLUTION_RAD_S = 0.01
#: Plant step of the circuit [s] (the firmware's).
PLANT_DT_S = 1e-4


def duty_sweep_payload(points: int = 21, velocity_amplitude_mps: float = 0.2, freq_hz: float = 2.0,
                       ideal_diodes: bool = False) -> dict[str, Any]:
    """Model and measured damping on a uniform duty grid at constant duty (JSON-ready).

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


def delivered_damping(target_n_s_per_m: float, velocity_amplitude_mps: float, freq_hz: float, *,
                      rate_hz: float = 500.0, compensate: bool = True, cycles: int = 2,
                      settle_cycles: int = 1, mode: Mode = Mode.ENERGY) -> dict[str, float]:
    """The circuit driven by a sine velocity, its duty set by the controller's mapping.

    Parameters
    ----------
    target_n_s_per_m : float
        The damping commanded [N*s/m].
    velocity_amplitude_mps, freq_hz : float
        The sine absorber velocity.
    rate_hz : float
        Control rate (the duty is held over each period).
    compensate : bool
        The mapping is told the velocity (False: eq. 31 alone, as before the diode drops
        were compensated).
    cycles, settle_cycles : int
        Cycles analysed, after cycles skipped.
    mode : Mode
        ENERGY or REGEN.

    Returns
    -------
    dict
        ``delivered``, ``reported`` (TargetDamping, velocity-squared weighted) [N*s/m] and
        ``clamped_share`` (share of the periods the target was out of reach).

    Raises
    ------
    ConfigError
        A non-positive amplitude, frequency or rate, or fewer than one cycle.
    """
    if not (velocity_amplitude_mps > 0 and freq_hz > 0 and rate_hz > 0 and cycles >= 1 and settle_cycles >= 0):
        raise ConfigError("velocity amplitude, frequency and rate must be > 0, cycles >= 1; allowed: e.g. "
                          "0.1 m/s, 1 Hz, 500 Hz, 2 cycles")
    model = load_actuator_model()
    act = Actuator(load_datasheet(), mode=Mode.PASSIVE)
    act.command(mode, 0.0)
    steps = max(1, round(1.0 / (rate_hz * PLANT_DT_S)))
    n_total = round((settle_cycles + cycles) / (freq_hz * PLANT_DT_S))
    start = round(settle_cycles / (freq_hz * PLANT_DT_S))
    t = np.arange(n_total) * PLANT_DT_S
    v = velocity_amplitude_mps * np.sin(2.0 * math.pi * freq_hz * t)
    fv = vv = cv = 0.0
    clamped = periods = 0
    for k0 in range(0, n_total, steps):
        seg = v[k0:k0 + steps]
        told = round(model.motion_ratio * seg[0] / MOTOR_SPEED_RESOLUTION_RAD_S) * MOTOR_SPEED_RESOLUTION_RAD_S
        result = model.duty_for_damping(float(target_n_s_per_m), mode, told / model.motion_ratio if compensate
                                        else None)
        act.command(mode, result.duty)
        force = act.run(seg, PLANT_DT_S).force_n
        keep = slice(max(0, start - k0), len(seg))
        sq = float(np.sum(seg[keep] ** 2))
        fv += float(np.sum(force[keep] * seg[keep]))
        vv += sq
        cv += result.damping_n_s_per_m * sq
        if k0 + steps > start:
            periods += 1
            clamped += result.clamped != Clamp.NONE
    return {"delivered": fv / vv, "reported": cv / vv, "clamped_share": clamped / max(periods, 1)}


def delivered_sweep(amplitudes_mps: Sequence[float] = DELIVERED_AMPLITUDES_MPS,
                    duties: Sequence[float] = DELIVERED_DUTIES, freq_hz: float = 1.0,
                    rate_hz: float = 500.0) -> dict[str, Any]:
    """:func:`delivered_damping` of eq. 31's damping at each duty, each amplitude, with and
    without the compensation (JSON-ready)."""
    model = load_actuator_model()
    rows = []
    for amp in amplitudes_mps:
        # What the absorber can give at all at this amplitude: duty 1 the whole cycle.
        reach = delivered_damping(model.damping_range(Mode.ENERGY).max_n_s_per_m, amp, freq_hz,
                                  rate_hz=rate_hz)["delivered"]
        for du in duties:
            target = float(model.damping_n_s_per_m(float(du), Mode.ENERGY))
            comp = delivered_damping(target, amp, freq_hz, rate_hz=rate_hz)
            plain = delivered_damping(target, amp, freq_hz, rate_hz=rate_hz, compensate=False)
            rows.append({"velocity_amplitude_mps": amp, "duty": du, "commanded": target, **comp,
                         "reach": reach, "within_reach": target <= reach, "uncompensated": plain["delivered"],
                         "delivered_vs_commanded_pct": 100.0 * (comp["delivered"] / target - 1.0),
                         "delivered_vs_reported_pct": 100.0 * (comp["delivered"] / comp["reported"] - 1.0),
                         "uncompensated_vs_commanded_pct": 100.0 * (plain["delivered"] / target - 1.0)})
    return {"rows": rows, "freq_hz": freq_hz, "rate_hz": rate_hz,
            "max_abs_delivered_vs_reported_pct": max(abs(r["delivered_vs_reported_pct"]) for r in rows),
            "max_abs_delivered_vs_commanded_pct_within_reach": max(
                (abs(r["delivered_vs_commanded_pct"]) for r in rows if r["within_reach"]), default=math.nan),
            "max_abs_uncompensated_pct": max(abs(r["uncompensated_vs_commanded_pct"]) for r in rows)}


def write_duty_figure(out: Path, payload: dict[str, Any], delivered: dict[str, Any] | None = None) -> Path:
    """Damping against duty (model and measured) and their difference, plus a CSV; with
    ``delivered``, a second figure of delivered against commanded per velocity amplitude."""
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
    ax.set_title("damping coefficient against PWM duty, constant duty")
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
    if delivered is not None:
        _write_delivered(out, delivered)
    return path


def _write_delivered(out: Path, delivered: dict[str, Any]) -> None:
    import matplotlib.pyplot as plt

    rows = delivered["rows"]
    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(7, 6.5), sharex=True, gridspec_kw={"height_ratios": [1, 1]})
    for amp in sorted({r["velocity_amplitude_mps"] for r in rows}):
        sel = [r for r in rows if r["velocity_amplitude_mps"] == amp]
        du = [r["duty"] for r in sel]
        line, = ax.plot(du, [r["delivered_vs_commanded_pct"] for r in sel], ".-", label=f"{amp:.3g} m/s")
        ax.plot(du, [r["uncompensated_vs_commanded_pct"] for r in sel], ":", color=line.get_color())
        ax2.plot(du, [r["delivered_vs_reported_pct"] for r in sel], ".-", color=line.get_color())
    for a in (ax, ax2):
        a.axhspan(-3, 3, color="tab:green", alpha=0.1)
        a.grid(True, alpha=0.3)
    ax.set_ylabel("delivered vs commanded [%]")
    ax.set_title(f"through the controller's mapping, {delivered['freq_hz']:g} Hz sine, {delivered['rate_hz']:g} Hz "
                 "control (dotted: eq. 31 alone)", fontsize=9)
    ax.legend(fontsize=7, ncol=3)
    ax2.set_ylabel("delivered vs reported [%]")
    ax2.set_xlabel("duty whose eq. 31 damping is commanded [-]")
    fig.tight_layout()
    fig.savefig(out / "duty_delivered.png", dpi=110)
    plt.close(fig)
    keys = ("velocity_amplitude_mps", "duty", "commanded", "reach", "reported", "delivered", "uncompensated",
            "clamped_share")
    with (out / "duty_delivered.csv").open("w", encoding="utf-8") as fh:
        fh.write(",".join(keys) + "\n")
        for r in rows:
            fh.write(",".join(f"{r[k]:.6g}" for k in keys) + "\n")


__all__ = ["DELIVERED_AMPLITUDES_MPS", "DELIVERED_DUTIES", "delivered_damping", "delivered_sweep",
           "duty_sweep_payload", "write_duty_figure"]
