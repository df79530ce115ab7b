"""The compiled plant + circuit kernel (firmware_sim.kernel) against independent oracles.

The plant and the ledger as a whole are held to their oracles by test_physics,
test_energy and scripts/bench_sim.py (event-located DOP853); these check the kernel's
own pieces: its port of Brent's method, the loads of the modes, the rows it writes.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.optimize import brentq

from firmware_sim import kernel
from firmware_sim.actuator.circuit import Actuator, circuit_constants
from firmware_sim.actuator.datasheet import load_datasheet
from firmware_sim.simulator import FirmwareSim
from protocols.value_tables import Mode

SHEET = load_datasheet()


@settings(max_examples=200, deadline=None)
@given(st.floats(0.02, 0.98), st.floats(-20.0, 20.0), st.lists(st.floats(-1e-3, 1e-3), min_size=2, max_size=6),
       st.lists(st.floats(-3000.0, -1.0), min_size=2, max_size=6))
def test_the_contact_instant_is_scipys_brentq(crossing, d1, w_re, lam):
    # An SBDS deformation gap that crosses zero inside the step (at crossing * rem).
    n = min(len(w_re), len(lam))
    w = np.array(w_re[:n], dtype=np.complex128)
    lam_c = np.array(lam[:n], dtype=np.complex128)
    rem = 1e-4
    d0 = -(d1 * crossing * rem + float((w * np.exp(lam_c * crossing * rem)).real.sum()))

    def gap(s: float) -> float:
        return d0 + d1 * s + float((w * np.exp(lam_c * s)).real.sum())

    assume((gap(0.0) > 0) != (gap(rem) > 0))  # one crossing: what the kernel searches
    expected = brentq(gap, 0.0, rem, xtol=kernel.BRENT_XTOL_S, rtol=kernel.BRENT_RTOL)
    assert kernel._contact_instant(d0, d1, w, lam_c, 0.0, rem) == expected


@pytest.mark.parametrize("mode", list(Mode))
def test_each_mode_puts_its_load_on_the_dc_side(mode):
    c = circuit_constants(SHEET)
    g = kernel.dc_load_conductance(c, int(mode), 0.25, False)
    g_lo, g_hi = 1 / SHEET.converter_r_max_ohm, 1 / SHEET.converter_r_min_ohm
    expected = {Mode.ENERGY: 0.25 / SHEET.Rh, Mode.PASSIVE: 1 / SHEET.Rb, Mode.REGEN: g_lo + 0.25 * (g_hi - g_lo),
                Mode.OPEN: 0.0}[mode]
    assert g == pytest.approx(expected, rel=1e-15)
    # A full storage refuses charge: REGEN conducts nothing; the other loads do not care.
    assert kernel.dc_load_conductance(c, int(mode), 0.25, True) == (0.0 if mode is Mode.REGEN else g)


def test_a_rig_row_carries_the_state_the_kernel_left():
    t = np.arange(3_001) * 1e-4
    sim = FirmwareSim(0.03 * np.sin(2 * np.pi * 4.0 * t), log=False, repeat=False, soc0=0.2)
    sim.actuator.command(Mode.REGEN, 0.7)
    rows = np.empty((3_000, len(sim.columns)))
    assert sim.advance(3_000, rows) == 3_000
    last = dict(zip(sim.columns, rows[-1]))
    led = sim.actuator.ledger
    for name in kernel.LEDGER_FIELDS[:-1]:
        assert last[name] == getattr(led, name), name
    assert last["heat_j"] == pytest.approx(led.heat_j, rel=1e-12) and led.stored_j > 0
    assert last["soc"] == sim.actuator.soc > 0.2
    assert last["current_a"] == sim.last_current_a and last["dc_voltage_v"] == sim.last_dc_voltage_v
    assert last["zr_m"] == sim.plant.zr and last["contact"] == sim.plant.regime
    assert last["absorber_velocity"] == pytest.approx(sim.plant.absorber_velocity_row @ sim.plant.x, rel=1e-12)
    assert last["motor_speed"] == pytest.approx(SHEET.motion_ratio * last["absorber_velocity"], rel=1e-12)
    np.testing.assert_array_equal(rows[:, sim.columns["mode"]], Mode.REGEN)


def test_the_circuit_alone_and_in_the_rig_agree():
    # The same velocities through Actuator.run and through the rig's co-simulation.
    t = np.arange(2_001) * 1e-4
    sim = FirmwareSim(0.02 * np.sin(2 * np.pi * 2.0 * t), log=False, repeat=False)
    sim.actuator.command(Mode.ENERGY, 0.6)
    rows = np.empty((2_000, len(sim.columns)))
    sim.advance(2_000, rows)
    alone = Actuator(SHEET, mode=Mode.ENERGY, duty=0.6).run(rows[:, sim.columns["v_rel"]], 1e-4)
    np.testing.assert_array_equal(alone.force_n, rows[:, sim.columns["force_n"]])
    np.testing.assert_array_equal(alone.current_a, rows[:, sim.columns["current_a"]])
