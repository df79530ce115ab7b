"""Recordings of the shape the HIL produces, built straight from the firmware_sim physics.

So analysis and reports can be tested without running the HIL: :func:`synthesize_test_data`
plays a procedure's drive through the time-domain plant (or the buffer alone, or the
actuator circuit) and derives the DAQ channels from it.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from bench.procedures import procedure_class
from bench.procedures.base import DAQ_RATE_HZ
from bench.testdata import FloatArray, TestData
from controller.damping import load_actuator_model
from firmware_sim.actuator.circuit import Actuator
from firmware_sim.actuator.datasheet import Datasheet, load_datasheet
from firmware_sim.physics.buffer import BufferSpecimen, load_buffer
from firmware_sim.physics.network import GROUND
from firmware_sim.physics.parameters import SuspensionParameters, load_parameters
from firmware_sim.physics.timedomain import Plant, simulate
from protocols.rig_wire import Specimen
from protocols.value_tables import Mode
from runtime.config import from_mapping

#: Sensor noise with ``noise=True`` (RMS, SI units): accelerometer and wire displacement as
#: ``firmware_sim.sensors`` (assumed there), load cells 5 N (assumed: 0.025 % of a 20 kN cell).
SYNTH_NOISE_RMS: dict[str, float] = {
    "sprung_acc": 0.02, "sprung_disp": 20e-6, "exciter_disp": 20e-6, "exciter_force": 5.0,
    "buffer_disp": 20e-6, "buffer_force": 5.0,
}


def _noisy(channels: dict[str, FloatArray], seed: int) -> None:
    rng = np.random.default_rng(seed)
    for name, sigma in SYNTH_NOISE_RMS.items():
        if name in channels:
            channels[name] = channels[name] + rng.normal(0.0, sigma, len(channels[name]))


def synthesize_test_data(protocol: str, configuration: str = "sbds", **meta: Any) -> TestData:
    """A recording of the shape the HIL produces, built straight from the firmware_sim physics.

    Procedures on the suspension run :func:`~firmware_sim.physics.timedomain.simulate` (end stops
    included) with the absorber damping fixed at the parameters' ``cs``; the channels are
    derived from the simulated nodes: ``exciter_force = ku (zr - zu) + cu (vr - vu)``
    (compression positive), ``rocker_angle = k_theta`` times the absorber stroke,
    ``motor_current``/``motor_voltage`` from the actuator circuit in ENERGY mode at the duty
    the controller's model gives for ``cs``. The characterisation is the buffer alone under
    prescribed displacement: ``F = kb x + cb v + mb a`` (``buffer.toml``). The duty sweep
    excites the actuator circuit with the wheel's sine velocity at each scheduled duty;
    ``absorber_force`` adds the inertial force ``mr dv/dt``.

    Parameters
    ----------
    protocol : str
        A procedure name.
    configuration : {'sbds', 'original'}
    **meta
        Procedure parameters (validated as in a campaign), anything else to record in meta,
        and three controls that are not recorded: ``params`` (SuspensionParameters),
        ``noise`` (bool: add ``SYNTH_NOISE_RMS`` sensor noise), ``noise_seed`` (int).

    Returns
    -------
    TestData

    Raises
    ------
    ConfigError
        Unknown procedure, a parameter out of range, a configuration the procedure does not allow.
    """
    cls = procedure_class(protocol)
    params: SuspensionParameters = meta.pop("params", None) or load_parameters()
    noise = bool(meta.pop("noise", False))
    noise_seed = int(meta.pop("noise_seed", 0))
    rate = float(meta.pop("rate_hz", DAQ_RATE_HZ))
    name = meta.pop("name", None)
    fields = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    procedure = from_mapping(cls, {k: v for k, v in meta.items() if k in fields}, prefix=protocol)
    extra = {k: v for k, v in meta.items() if k not in fields}
    drive = procedure.drive(params, configuration=configuration, rate_hz=rate)
    dt = 1.0 / rate
    zr = drive.zr_m
    ds = load_datasheet()
    info: dict[str, Any] = {}
    if drive.rig.specimen is Specimen.BUFFER:
        channels = _buffer_channels(zr, dt, load_buffer())
    elif drive.duty_schedule:
        channels = _duty_channels(zr, dt, drive, ds, params)
    else:
        channels, info = _suspension_channels(zr, dt, params, configuration, drive, ds)
    if noise:
        _noisy(channels, noise_seed)
    record = {**procedure.meta(), **info, "configuration": configuration, "control_law": "fixed",
              "damping_n_s_per_m": params.cs, "settle_s": drive.settle_s, "duration_s": drive.duration_s,
              "rate_hz": rate, "synthesized": True, "noise": noise, **extra}
    return TestData(str(name or f"{procedure.label()}_{configuration}"), protocol, configuration, record, rate,
                    channels)


def _buffer_channels(x: FloatArray, dt: float, b: BufferSpecimen) -> dict[str, FloatArray]:
    v = np.gradient(x, dt, edge_order=2)
    a = np.gradient(v, dt, edge_order=2)
    force = b.kb * x + b.cb * v + b.mb * a
    return {"buffer_disp": x.copy(), "buffer_force": force, "exciter_disp": x.copy(), "exciter_force": force.copy()}


def _duty_channels(zr: FloatArray, dt: float, drive: Any, ds: Datasheet, params: SuspensionParameters
                   ) -> dict[str, FloatArray]:
    v = np.gradient(zr, dt, edge_order=2)
    force = np.zeros_like(v)
    duty = np.zeros_like(v)
    edges = [0] + [min(int(round(s.t_end_s / dt)), len(v)) for s in drive.duty_schedule]
    edges[-1] = len(v)
    for seg, (a, b) in zip(drive.duty_schedule, zip(edges[:-1], edges[1:])):
        # The averaged circuit is memoryless: one actuator per stretch is the same as one commanded.
        act = Actuator(ds, mode=Mode.ENERGY, duty=seg.duty)
        force[a:b] = act.run(v[a:b], dt).force_n
        duty[a:b] = seg.duty
    force += params.mr * np.gradient(v, dt, edge_order=2)
    return {"absorber_velocity": v, "absorber_force": force, "duty": duty, "exciter_disp": zr.copy()}


def _suspension_channels(zr: FloatArray, dt: float, params: SuspensionParameters, configuration: str, drive: Any,
                         ds: Datasheet) -> tuple[dict[str, FloatArray], dict[str, Any]]:
    rig = drive.rig
    plant = Plant.from_parameters(params, configuration, dt, sprung_fixed=rig.sprung_fixed,
                                  torsion_bar=rig.torsion_bar)
    res = simulate(plant, zr)
    ch = res.channels
    zeros = np.zeros_like(zr)

    def node(name: str, kind: str) -> FloatArray:
        return ch.get(f"{kind}_{name}", zeros) if name != GROUND else zeros

    upper, lower = plant.net.absorber
    stroke = node(upper, "z") - node(lower, "z")
    v_rel = node(upper, "v") - node(lower, "v")
    duty = float(load_actuator_model().duty_for_damping(params.cs).duty)
    act = Actuator(ds, mode=Mode.ENERGY, duty=duty).run(v_rel, dt)
    channels = {
        "sprung_acc": ch["sprung_acc"], "sprung_disp": node("s", "z"), "exciter_disp": zr.copy(),
        "exciter_force": params.ku * (zr - ch["z_u"]) + params.cu * (ch["vr"] - ch["v_u"]),
        "rocker_angle": ds.k_theta * stroke, "motor_current": np.asarray(act.current_a, dtype=float),
        "motor_voltage": np.asarray(act.dc_link_voltage_v, dtype=float),
        "dynamic_load": ch["dynamic_load"], "deflection": ch["deflection"], "inertial_acc": ch["inertial_acc"],
        "absorber_force": ch["absorber_force"], "sbds_deformation": ch.get("sbds_deformation", zeros),
    }
    return channels, {"duty": duty, "stop_engagements": res.stop_engagements}
