"""The controller's own plant model (controller/plant_model.py) against the firmware's network."""

from __future__ import annotations

import numpy as np
import pytest

from controller.plant_model import OUTPUTS, PlantModel, default_plant_model_path, load_plant_model
from protocols.errors import ConfigError
from runtime.config import load_toml

MODEL = load_plant_model()
#: The outputs both models have, and a frequency grid over the road band and the modes.
SHARED_OUTPUTS = ("sprung_acc", "dynamic_load", "deflection", "sbds_deformation")
FREQ_HZ = np.geomspace(0.1, 100.0, 41)


def test_shipped_plant_model_is_derived_from_the_suspension_file() -> None:
    from firmware_sim.physics.parameters import default_parameters_path

    model, _ = load_toml(default_plant_model_path())
    plant, _ = load_toml(default_parameters_path())
    assert set(model) <= set(plant)
    assert set(model) == {"ms", "mu", "mr", "ks", "kh", "ch", "mh", "Mh", "ku", "cu", "stop_k", "stop_c"}
    for key, entry in model.items():
        assert entry["value"] == plant[key]["value"], key
        assert entry["unit"] == plant[key]["unit"], key
        assert entry["source"] == "derived", key
        assert "suspension.toml" in entry["note"], key


def _firmware_response(configuration: str, c: float) -> dict[str, np.ndarray]:
    """Per output, the firmware network's response to road velocity and to absorber force."""
    from firmware_sim.physics.network import build_network
    from firmware_sim.physics.parameters import load_parameters
    from firmware_sim.physics.timedomain import continuous_model

    names = SHARED_OUTPUTS if configuration == "sbds" else SHARED_OUTPUTS[:3]
    m = continuous_model(build_network(load_parameters(), configuration).with_element("cs", c), outputs=names)
    out = {n: np.zeros((len(FREQ_HZ), 2), complex) for n in names}
    for k, f in enumerate(FREQ_HZ):
        jw = 2j * np.pi * f
        x = np.linalg.solve(jw * np.eye(len(m.A)) - m.A, m.B)
        y = m.C @ x + m.D
        road = y[:, 0] / jw + y[:, 1]  # zr = vr / (j w) for a unit road velocity
        for i, n in enumerate(names):
            out[n][k] = road[i], y[i, 2]
    return out


def _controller_response(sbds: bool, c: float) -> dict[str, np.ndarray]:
    lin = MODEL.linear(sbds=sbds, c_base_n_s_per_m=c)
    out = {}
    for name in SHARED_OUTPUTS if sbds else SHARED_OUTPUTS[:3]:
        row, df, dr, _ = lin.row(name)
        h = np.zeros((len(FREQ_HZ), 2), complex)
        for k, f in enumerate(FREQ_HZ):
            inv = np.linalg.solve(2j * np.pi * f * np.eye(len(lin.A)) - lin.A,
                                  np.column_stack([lin.b_road, lin.b_force]))
            h[k] = row @ inv + np.array([dr, df])
        out[name] = h
    return out


@pytest.mark.parametrize("regime", [1, -1])
def test_contact_regimes_have_the_firmware_networks_dynamics_and_preload(regime: int) -> None:
    from firmware_sim.physics.network import build_network
    from firmware_sim.physics.parameters import load_parameters
    from firmware_sim.physics.timedomain import continuous_model

    p = load_parameters()
    fw = continuous_model(build_network(p, "sbds").with_element("cs", 7307.0), regime=regime, stop_k=p.stop_k,
                          stop_c=p.stop_c, stroke_m=p.Mh, outputs=("sprung_acc", "sbds_deformation"))
    lin = MODEL.linear(c_base_n_s_per_m=7307.0, regime=regime)
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(lin.A)), np.sort_complex(np.linalg.eigvals(fw.A)),
                               rtol=1e-9)
    free = MODEL.linear(c_base_n_s_per_m=7307.0)
    # On the stop's edge (deformation exactly regime * Mh) the contact pushes nothing:
    # the contact regime moves as the free one.
    x = np.array([0.01, 0.002, regime * MODEL.Mh, 0.1, 0.3, 0.3])  # vh = vu: the stop damper idle too
    np.testing.assert_allclose(lin.A @ x + lin.b_const, free.A @ x, rtol=1e-12, atol=1e-9)
    row, free_row = lin.row("sprung_acc"), free.row("sprung_acc")
    assert row.state @ x + row.const == pytest.approx(free_row.state @ x, rel=1e-12)
    # Beyond it the stop pushes the SBDS node back toward the stroke.
    x[2] = regime * 1.01 * MODEL.Mh
    assert regime * ((lin.A @ x + lin.b_const) - free.A @ x)[5] < 0
    with pytest.raises(ConfigError, match="regime"):
        MODEL.linear(sbds=False, regime=1)


@pytest.mark.parametrize("configuration", ["sbds", "original"])
@pytest.mark.parametrize("c", [0.0, 7307.0, 30000.0])
def test_linear_model_has_the_firmware_networks_frequency_response(configuration: str, c: float) -> None:
    # Two independent builds (the firmware's general network, the controller's two
    # hand-written suspensions, in other coordinates) must agree on every transfer
    # function from road velocity and from absorber force.
    fw = _firmware_response(configuration, c)
    ct = _controller_response(configuration == "sbds", c)
    for name, h in fw.items():
        np.testing.assert_allclose(ct[name], h, rtol=1e-8, atol=1e-12 * np.abs(h).max(), err_msg=name)


def test_base_damping_equals_a_force_fed_back_from_the_absorber_velocity() -> None:
    c = 12_000.0
    free, damped = MODEL.linear(), MODEL.linear(c_base_n_s_per_m=c)
    v_row = free.row("absorber_velocity").state
    np.testing.assert_allclose(damped.A, free.A + c * np.outer(free.b_force, v_row), rtol=1e-12, atol=1e-9)


def test_relative_state_is_stable_and_its_outputs_are_where_stated() -> None:
    lin = MODEL.linear(c_base_n_s_per_m=7307.0)
    assert np.all(np.linalg.eigvals(lin.A).real < 0)
    assert lin.states == ("zs-zu", "zu-zr", "zh-zu", "vs", "vu", "vh")
    x = np.arange(1.0, 7.0)
    assert lin.row("deflection").state @ x == 1.0
    assert lin.row("sbds_deformation").state @ x == 3.0
    assert lin.row("absorber_stroke").state @ x == 1.0 - 3.0
    assert lin.row("absorber_velocity").state @ x == 4.0 - 6.0
    assert lin.row("sbds_rate").state @ x == 6.0 - 5.0
    with pytest.raises(KeyError, match="allowed: " + OUTPUTS[0]):
        lin.row("nope")


def test_discretisation_matches_the_matrix_exponential_and_a_dense_quadrature() -> None:
    lin = MODEL.linear(c_base_n_s_per_m=7307.0)
    dt = 0.002
    ad, bd, _, qd = lin.discretise(dt)
    # Force column: the integral of exp(A s) b over the step, by a fine midpoint rule.
    from scipy.linalg import expm

    n = 2000
    step, phi = expm(lin.A * dt / n), expm(lin.A * dt / (2 * n))
    phis = []
    for _ in range(n):
        phis.append(phi)
        phi = step @ phi
    np.testing.assert_allclose(ad, expm(lin.A * dt), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(bd, sum(p @ lin.b_force for p in phis) * dt / n, rtol=1e-6, atol=1e-12)
    g = lin.b_road
    q = sum(np.outer(p @ g, p @ g) for p in phis) * dt / n
    np.testing.assert_allclose(qd, q, rtol=1e-5, atol=1e-12 * np.abs(q).max())
    with pytest.raises(ValueError, match="allowed"):
        lin.discretise(0.0)


def test_bad_values_are_rejected_with_the_key() -> None:
    values = {k: q.value for k, q in MODEL.provenance.items()}
    assert PlantModel.from_mapping(values) == MODEL
    with pytest.raises(ConfigError, match="ks"):
        PlantModel.from_mapping({**values, "ks": -1.0})
    with pytest.raises(ConfigError, match="unknown parameter"):
        PlantModel.from_mapping({**values, "cs": 7000.0})
    with pytest.raises(ConfigError, match="missing"):
        PlantModel.from_mapping({k: v for k, v in values.items() if k != "Mh"})
    with pytest.raises(ConfigError, match="regime"):
        MODEL.linear(regime=2)
    with pytest.raises(ConfigError, match="base damping"):
        MODEL.linear(c_base_n_s_per_m=-1.0)
