"""The one compiled step of the plant and the absorber's circuit: every path runs this code.

The firmware (real time and lockstep, logged or not), the DAQ's per-step rows, the
one-process reference loop, :func:`firmware_sim.physics.timedomain.simulate` and
:class:`firmware_sim.actuator.circuit.Actuator` all step through the functions here, so
what a test logs is what the real-time firmware computes.

- Plant: the exact discrete step of a linear network in one of three SBDS contact regimes
  (``x+ = Phi x + G u + G1 (zr+ - zr)``, :class:`PlantMatrices`); a step across which the
  regime changes is redone with the contact instant located inside it (Brent's method on
  the closed-form intra-step solution, up to :data:`MAX_SWITCHES_PER_STEP` switches).
- Circuit: the rectified machine (two diode drops, ``Rm``), the load conductance each mode
  puts on the DC side, REGEN into the storage through the converter's efficiency, the
  storage filling and the fall back to PASSIVE at the end of the step that fills it, the
  energy ledger; cycle-averaged, or switching-resolved (the PWM of Dh, inductor and
  DC-link capacitor states; a study model).

Compiled with numba (``@njit(cache=True, error_model="numpy")``): the step is a few dozen scalar operations
on 4-6 states, so what costs is the interpreter around them, and a compiled loop removes
it without a second copy of the logic (scipy's ``lfilter`` blocks need the force known
ahead and a Python fallback at every contact or circuit feedback; a C or Cython extension
needs a build step on every machine and a second language for the same physics). The
cache keeps the compile to the first run on a machine.

State lives in numpy records (:data:`PLANT_STATE`, :data:`ACTUATOR_STATE`) owned by
:class:`~firmware_sim.physics.timedomain.Plant` and ``Actuator``; the functions here update
them in place.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from protocols.value_tables import Mode

#: Most contact switches located inside one step; past it the rest of the step keeps the
#: regime decided at its end (a contact grazing the stroke back and forth within a step).
MAX_SWITCHES_PER_STEP = 4
#: Iterations of Brent's method per contact instant (scipy's default; it converges in ~10).
BRENT_MAX_ITER = 100
#: Brent tolerances on the contact instant [s] and relative (scipy's brentq at its finest).
BRENT_XTOL_S = 1e-18
BRENT_RTOL = 4.0 * np.finfo(float).eps

#: Energy ledger fields, cumulative since the actuator was built or reset [J] (see
#: :class:`firmware_sim.actuator.circuit.EnergyLedger`).
LEDGER_FIELDS = ("mechanical_in_j", "friction_j", "motor_copper_j", "diodes_j", "rh_j", "rb_j",
                 "converter_loss_j", "conversion_j", "stored_j", "field_j")

#: The plant's scalar state beside its state vector ``x``.
PLANT_STATE = np.dtype([
    ("regime", np.int64),      # contact: -1 lower stop, 0 free, 1 upper stop
    ("zr", np.float64),        # road displacement now [m]
    ("vr", np.float64),        # road velocity over the last step [m/s]
    ("force_n", np.float64),   # external absorber force held over the last step [N]
    ("steps", np.int64),       # steps since the last reset
    ("engagements", np.int64),  # end-stop engagements since the last reset
], align=True)

#: The circuit's state: mode and duty as commanded, storage, electrical state, ledger.
ACTUATOR_STATE = np.dtype([
    ("mode", np.int64),            # Mode value
    ("duty", np.float64),
    ("storage_j", np.float64),
    ("current_a", np.float64),     # DC-side current at the end of the last step [A]
    ("link_v", np.float64),        # DC-link voltage at the end of the last step [V]
    ("pwm_phase_s", np.float64),   # switching model: time into the PWM period [s]
    ("fell_back", np.int64),       # 1 once the firmware left REGEN for PASSIVE by itself
    ("peak_current_a", np.float64),  # largest current of the steps since the peaks were cleared
    ("peak_link_v", np.float64),     # largest DC-link voltage since then
    *((name, np.float64) for name in LEDGER_FIELDS),
], align=True)

#: Columns of a rig row (one per plant step, after it), before the measured outputs.
RIG_COLUMNS = ("zr_m", "vr_mps", "v_rel", "force_n", "contact", "mode", "duty", "current_a",
               "dc_voltage_v", "soc", *LEDGER_FIELDS[:-1], "heat_j")
# Where advance_rig writes each column (compile-time constants).
(_ZR, _VR, _V_REL, _FORCE, _CONTACT, _MODE, _DUTY, _CURRENT, _LINK, _SOC) = (
    RIG_COLUMNS.index(name) for name in ("zr_m", "vr_mps", "v_rel", "force_n", "contact", "mode", "duty",
                                         "current_a", "dc_voltage_v", "soc"))
_LEDGER0 = RIG_COLUMNS.index(LEDGER_FIELDS[0])
_HEAT = RIG_COLUMNS.index("heat_j")
_MEASURED0 = len(RIG_COLUMNS)


class PlantMatrices(NamedTuple):
    """The discrete plant in its three contact regimes, as the kernel takes it.

    The first axis of every per-regime array is ``regime + 1`` (lower stop, free, upper
    stop). Inputs ``u = [zr, vr, absorber_force, 1]``.

    Attributes
    ----------
    dt_s : float
        Step [s].
    phi, g, g1 : ndarray
        ``x+ = phi x + g u + g1 (zr+ - zr)``: (3, n, n), (3, n, 4), (3, n).
    located : ndarray of bool
        (3,): the intra-step solution of that regime is well conditioned (else a contact
        change is decided at the step's end).
    lam, vec, vinv : ndarray of complex
        Eigenvalues (3, n) and eigenvectors (3, n, n) of the continuous model, and their
        inverse.
    a_inv, b, q1 : ndarray
        ``A^-1`` (3, n, n), ``B`` (3, n, 4) and ``-A^-1 b_zr`` (3, n) of the continuous
        model (the intra-step solution, see ``DiscreteSystem.intrastep``).
    end_stops : bool
        Whether the SBDS stroke is limited.
    stroke_m : float
        Mh [m].
    d_row : ndarray
        SBDS deformation from the state (zeros without an SBDS).
    sel : ndarray
        Absorber velocity (upper minus lower end) from the state.
    cy, dy : ndarray
        Measured outputs ``y = cy x + dy u``: (3, m, n), (3, m, 4).
    """

    dt_s: float
    phi: np.ndarray
    g: np.ndarray
    g1: np.ndarray
    located: np.ndarray
    lam: np.ndarray
    vec: np.ndarray
    vinv: np.ndarray
    a_inv: np.ndarray
    b: np.ndarray
    q1: np.ndarray
    end_stops: bool
    stroke_m: float
    d_row: np.ndarray
    sel: np.ndarray
    cy: np.ndarray
    dy: np.ndarray


class CircuitConstants(NamedTuple):
    """The datasheet values the circuit's step uses (see ``firmware_sim/actuator/datasheet.toml``).

    Attributes
    ----------
    ke, kt : float
        DC-equivalent back-EMF [V s/rad] and torque [N m/A] constants.
    motion_ratio : float
        Motor speed per absorber velocity ``i_g k_theta`` [rad/m].
    rm_ohm, rh_ohm, rb_ohm : float
        Motor (two phases), energy-consumption and passive resistors [ohm].
    diode_drop_v : float
        One diode's forward drop (two conduct at any instant) [V].
    converter_r_min_ohm, converter_r_max_ohm : float
        Input resistance range of the REGEN converter [ohm].
    converter_efficiency : float
        Share of the converter's input power that reaches the storage.
    c0 : float
        Mechanical friction [N s/m].
    storage_capacity_j : float
        Energy between the storage's voltage limits [J].
    inductance_h, dc_link_capacitance_f, pwm_freq_hz : float
        Switching model: phase inductance, DC-link capacitor, PWM frequency of Dh.
    substeps_per_pwm_period : int
        Switching model: trapezoidal sub-steps per PWM period.
    """

    ke: float
    kt: float
    motion_ratio: float
    rm_ohm: float
    rh_ohm: float
    rb_ohm: float
    diode_drop_v: float
    converter_r_min_ohm: float
    converter_r_max_ohm: float
    converter_efficiency: float
    c0: float
    storage_capacity_j: float
    inductance_h: float
    dc_link_capacitance_f: float
    pwm_freq_hz: float
    substeps_per_pwm_period: int


def new_plant_state() -> np.ndarray:
    """A zeroed :data:`PLANT_STATE` (a one-element array; the kernel updates element 0)."""
    return np.zeros(1, dtype=PLANT_STATE)


def new_actuator_state(mode: int, duty: float, storage_j: float) -> np.ndarray:
    """An :data:`ACTUATOR_STATE` with an empty ledger (a one-element array)."""
    state = np.zeros(1, dtype=ACTUATOR_STATE)
    state[0]["mode"], state[0]["duty"], state[0]["storage_j"] = int(mode), float(duty), float(storage_j)
    return state


# -- circuit ----------------------------------------------------------------------------------

@njit(cache=True, error_model="numpy")
def dc_load_conductance(c: CircuitConstants, mode: int, duty: float, storage_full: bool) -> float:
    """Cycle-averaged conductance the DC side of the rectifier sees in ``mode`` [S].

    ENERGY: Dh chops Rh at ``duty`` (``duty / Rh``); PASSIVE: Db on Rb; REGEN: the
    converter's input conductance, linear in ``duty`` from ``1/R_max`` to ``1/R_min``, or
    nothing once the storage is full; OPEN: nothing.
    """
    if mode == Mode.ENERGY:
        return duty / c.rh_ohm
    if mode == Mode.PASSIVE:
        return 1.0 / c.rb_ohm
    if mode == Mode.REGEN:
        if storage_full:
            return 0.0
        g_lo = 1.0 / c.converter_r_max_ohm
        return g_lo + duty * (1.0 / c.converter_r_min_ohm - g_lo)
    return 0.0


@njit(cache=True, error_model="numpy")
def _storage_full(c: CircuitConstants, a) -> bool:
    return a.storage_j >= c.storage_capacity_j


@njit(cache=True, error_model="numpy")
def _charge(c: CircuitConstants, a, offered_j: float) -> float:
    """Put up to ``offered_j`` into the storage; returns what it took (the rest is clamp loss)."""
    room = c.storage_capacity_j - a.storage_j
    if offered_j >= room:
        # Exactly full when it fills, so the fall back cannot miss it by a rounding error.
        a.storage_j = c.storage_capacity_j
        return room
    a.storage_j += offered_j
    return offered_j


@njit(cache=True, error_model="numpy")
def _book(c: CircuitConstants, a, mode: int, emf_j: float, friction_j: float, copper_j: float, diodes_j: float,
          load_j: float, stored_j: float) -> None:
    """Add one step's energies, spent in ``mode``, to the ledger."""
    mech_em = emf_j * c.kt / c.ke  # force * v = (kt/ke) * e * i
    a.mechanical_in_j += mech_em + friction_j
    a.friction_j += friction_j
    a.motor_copper_j += copper_j
    a.diodes_j += diodes_j
    a.conversion_j += mech_em - emf_j
    if mode == Mode.REGEN:
        a.stored_j += stored_j
        a.converter_loss_j += load_j - stored_j
    elif mode == Mode.ENERGY:
        a.rh_j += load_j
    elif mode == Mode.PASSIVE:
        a.rb_j += load_j


@njit(cache=True, error_model="numpy")
def _end_of_step(c: CircuitConstants, a, current_a: float, link_v: float) -> None:
    """Electrical state and peaks after a step; the storage-full fall back to PASSIVE."""
    a.current_a = current_a
    a.link_v = link_v
    a.peak_current_a = max(a.peak_current_a, current_a)
    a.peak_link_v = max(a.peak_link_v, link_v)
    if a.mode == Mode.REGEN and _storage_full(c, a):
        a.mode = Mode.PASSIVE
        a.fell_back = 1


@njit(cache=True, error_model="numpy")
def averaged_step(c: CircuitConstants, a, v_mps: float, dt_s: float) -> tuple[float, float, float]:
    """One plant step of the cycle-averaged circuit at relative velocity ``v_mps`` held over ``dt_s``.

    ``i = max(e - 2 Vd, 0) / (Rm + 1/g)`` with ``e = ke |w|``, ``w = i_g k_theta v``.

    Returns
    -------
    em_force_n, current_a, link_v : float
        Electromagnetic force (sign of v; the absorber force is this plus ``c0 v``), DC
        current and link voltage over the step.
    """
    mode = a.mode
    g = dc_load_conductance(c, mode, a.duty, _storage_full(c, a))
    x = c.ke * c.motion_ratio * v_mps
    drop = 2.0 * c.diode_drop_v
    drive = x - 0.5 * (abs(x + drop) - abs(x - drop))  # sign(x) * max(|x| - 2 Vd, 0)
    gain = g / (1.0 + c.rm_ohm * g)  # 1 / (Rm + 1/g), finite at g = 0 (open circuit)
    i = abs(drive) * gain
    link = abs(drive) - c.rm_ohm * i
    load_j = link * i * dt_s
    stored = _charge(c, a, c.converter_efficiency * load_j) if mode == Mode.REGEN else 0.0
    _book(c, a, mode, c.ke * c.motion_ratio * abs(v_mps) * i * dt_s, c.c0 * v_mps * v_mps * dt_s,
          c.rm_ohm * i * i * dt_s, drop * i * dt_s, load_j, stored)
    _end_of_step(c, a, i, link)
    return (c.motion_ratio * c.kt * gain) * drive, i, link


@njit(cache=True, error_model="numpy")
def switching_step(c: CircuitConstants, a, v_mps: float, dt_s: float) -> tuple[float, float, float]:
    """One plant step of the switching-resolved circuit (the PWM of Dh resolved).

    States: the current ``i`` through L and the DC-link capacitor voltage ``vc``; Dh is on
    for the first ``duty`` of each PWM period. Trapezoidal rule on sub-steps that end on
    every switching edge, so the discrete energy balance is exact; when the diodes block
    within a sub-step the inductor's residual energy is counted as diode heat.

    Returns
    -------
    em_force_n, current_a, link_v : float
        Step means of the electromagnetic force, the current and the link voltage.
    """
    mode = a.mode
    src = c.ke * c.motion_ratio * abs(v_mps) - 2.0 * c.diode_drop_v
    ind, cap, rm = c.inductance_h, c.dc_link_capacitance_f, c.rm_ohm
    period = 1.0 / c.pwm_freq_hz
    h_max = period / c.substeps_per_pwm_period
    on_s = a.duty * period
    chopped = mode == Mode.ENERGY
    g_const = dc_load_conductance(c, mode, a.duty, _storage_full(c, a))
    regen = mode == Mode.REGEN
    room = c.storage_capacity_j - a.storage_j
    i, vc, phase = a.current_a, a.link_v, a.pwm_phase_s
    charge = link_integral = copper = diodes = load = stored = 0.0
    filled = False
    left = dt_s
    while left > 1e-15 * dt_s:
        if chopped:
            on = phase < on_s
            g = 1.0 / c.rh_ohm if on else 0.0
            seg = min((on_s if on else period) - phase, left)
        else:
            g, seg = g_const, left
        m = max(1, math.ceil(seg / h_max - 1e-9))
        h = seg / m
        ah, bh = h / (2.0 * ind), h / (2.0 * cap)
        for _ in range(m):
            # Trapezoidal rule: (x1 - x0)/h = A x_mid + u, so the energy balances exactly.
            m11, m22 = 1.0 + ah * rm, 1.0 + bh * g
            r1 = i * (1.0 - ah * rm) - ah * vc + 2.0 * ah * src
            r2 = vc * (1.0 - bh * g) + bh * i
            det = m11 * m22 + ah * bh
            i1 = (r1 * m22 - ah * r2) / det
            if i1 >= 0.0:
                vc1 = (m11 * r2 + bh * r1) / det
                im = 0.5 * (i + i1)
                charge += im * h
                copper += rm * im * im * h
                diodes += 2.0 * c.diode_drop_v * im * h
            else:
                # Diodes block: the inductor's residual energy ends as diode heat.
                i1, vc1 = 0.0, vc * (1.0 - bh * g) / m22
                diodes += 0.5 * ind * i * i
            vm = 0.5 * (vc + vc1)
            link_integral += vm * h
            p_load_j = g * vm * vm * h
            load += p_load_j
            if regen:
                stored += min(c.converter_efficiency * p_load_j, room - stored)
                if stored >= room:
                    filled = True
                    g = g_const = 0.0  # the converter refuses charge from here on
            i, vc = i1, vc1
        left -= seg
        phase += seg
        if phase >= period * (1.0 - 1e-12):
            phase = 0.0
    a.pwm_phase_s = phase
    if filled:
        a.storage_j = c.storage_capacity_j
    else:
        a.storage_j += stored
    _book(c, a, mode, c.ke * c.motion_ratio * abs(v_mps) * charge, c.c0 * v_mps * v_mps * dt_s, copper, diodes,
          load, stored)
    _end_of_step(c, a, i, vc)
    a.field_j = 0.5 * ind * i * i + 0.5 * cap * vc * vc
    i_mean = charge / dt_s
    em = (c.motion_ratio * c.kt) * i_mean
    return (em if v_mps > 0 else (-em if v_mps < 0 else 0.0)), i_mean, link_integral / dt_s


@njit(cache=True, error_model="numpy")
def run_circuit(c: CircuitConstants, actuator_state: np.ndarray, v_mps: np.ndarray, dt_s: float, switching: bool,
                em_force_n: np.ndarray, current_a: np.ndarray, link_v: np.ndarray, storage_j: np.ndarray,
                mode: np.ndarray, duty: np.ndarray) -> None:
    """The circuit alone, one step per element of ``v_mps`` (the velocity prescribed).

    Writes per step: electromagnetic force, current, link voltage (step means), storage at
    the step's end, and the mode and duty the step ran in.
    """
    a = actuator_state[0]
    for k in range(v_mps.size):
        mode[k] = a.mode
        duty[k] = a.duty
        if switching:
            em, i, link = switching_step(c, a, v_mps[k], dt_s)
        else:
            em, i, link = averaged_step(c, a, v_mps[k], dt_s)
        em_force_n[k] = em
        current_a[k] = i
        link_v[k] = link
        storage_j[k] = a.storage_j


# -- plant --------------------------------------------------------------------------------------

@njit(cache=True, error_model="numpy")
def _contact(p: PlantMatrices, x: np.ndarray) -> int:
    """Contact regime of state ``x``: 1 past +Mh, -1 past -Mh, else 0."""
    if not p.end_stops:
        return 0
    d = 0.0
    for j in range(x.size):
        d += p.d_row[j] * x[j]
    return 1 if d > p.stroke_m else (-1 if d < -p.stroke_m else 0)


@njit(cache=True, error_model="numpy")
def _gap(s: float, d0: float, d1: float, w: np.ndarray, lam: np.ndarray) -> float:
    """SBDS deformation minus the stroke bound at time ``s`` into the intra-step solution."""
    total = d0 + d1 * s
    acc = 0j
    for j in range(w.size):
        acc += w[j] * np.exp(lam[j] * s)
    return total + acc.real


@njit(cache=True, error_model="numpy")
def _contact_instant(d0: float, d1: float, w: np.ndarray, lam: np.ndarray, xa: float, xb: float) -> float:
    """Root of :func:`_gap` in ``[xa, xb]`` by Brent's method (scipy's ``brentq``, ported)."""
    xpre, xcur = xa, xb
    xblk = fblk = spre = scur = 0.0
    fpre = _gap(xpre, d0, d1, w, lam)
    fcur = _gap(xcur, d0, d1, w, lam)
    if fpre == 0.0:
        return xpre
    if fcur == 0.0:
        return xcur
    for _ in range(BRENT_MAX_ITER):
        if fpre != 0.0 and fcur != 0.0 and (fpre < 0.0) != (fcur < 0.0):
            xblk, fblk = xpre, fpre
            spre = scur = xcur - xpre
        if abs(fblk) < abs(fcur):
            xpre, xcur, xblk = xcur, xblk, xcur
            fpre, fcur, fblk = fcur, fblk, fcur
        delta = (BRENT_XTOL_S + BRENT_RTOL * abs(xcur)) / 2.0
        sbis = (xblk - xcur) / 2.0
        if fcur == 0.0 or abs(sbis) < delta:
            return xcur
        if abs(spre) > delta and abs(fcur) < abs(fpre):
            if xpre == xblk:
                stry = -fcur * (xcur - xpre) / (fcur - fpre)  # interpolate
            else:
                dpre = (fpre - fcur) / (xpre - xcur)  # extrapolate
                dblk = (fblk - fcur) / (xblk - xcur)
                stry = -fcur * (fblk * dblk - fpre * dpre) / (dblk * dpre * (fblk - fpre))
            if 2.0 * abs(stry) < min(abs(spre), 3.0 * abs(sbis) - delta):
                spre, scur = scur, stry  # a good short step
            else:
                spre = scur = sbis
        else:
            spre = scur = sbis
        xpre, fpre = xcur, fcur
        xcur += scur if abs(scur) > delta else (delta if sbis > 0 else -delta)
        fcur = _gap(xcur, d0, d1, w, lam)
    return xcur


@njit(cache=True, error_model="numpy")
def _intrastep_terms(p: PlantMatrices, s: int, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                                        np.ndarray]:
    """``(p0, p1, z)`` of the intra-step solution of regime slot ``s`` from ``x`` with inputs ``u``.

    With the road linear over a step the state ``t`` into it is ``x(t) = p0 + p1 t +
    V exp(lam t) z``, ``z = V^-1 (x - p0)``, ``p1 = -A^-1 b_zr vr``, ``p0 = A^-1 (p1 - B u)``.
    (Loops, not ``@``: a BLAS call per 6 x 6 product cost more than the product.)
    """
    n = x.size
    p1 = np.empty(n)
    rhs = np.empty(n)
    for i in range(n):
        p1[i] = p.q1[s, i] * u[1]
        bu = 0.0
        for j in range(u.size):
            bu += p.b[s, i, j] * u[j]
        rhs[i] = p1[i] - bu
    p0 = np.zeros(n)
    for i in range(n):
        for j in range(n):
            p0[i] += p.a_inv[s, i, j] * rhs[j]
    z = np.zeros(n, dtype=np.complex128)
    for i in range(n):
        for j in range(n):
            z[i] += p.vinv[s, i, j] * (x[j] - p0[j])
    return p0, p1, z


@njit(cache=True, error_model="numpy")
def _intrastep_state(p: PlantMatrices, s: int, p0: np.ndarray, p1: np.ndarray, z: np.ndarray, t_s: float,
                     out: np.ndarray) -> None:
    """``out = x(t_s)`` of the intra-step solution (see :func:`_intrastep_terms`)."""
    n = out.size
    e = np.empty(n, dtype=np.complex128)
    for j in range(n):
        e[j] = np.exp(p.lam[s, j] * t_s) * z[j]
    for i in range(n):
        acc = 0j
        for j in range(n):
            acc += p.vec[s, i, j] * e[j]
        out[i] = p0[i] + p1[i] * t_s + acc.real


@njit(cache=True, error_model="numpy")
def _contact_step(p: PlantMatrices, x0: np.ndarray, zr0: float, vr: float, force_n: float, regime: int,
                  x_end: np.ndarray) -> tuple[int, int]:
    """Redo a step across which the contact regime changes, switching where it changes.

    Inside the step the state of a regime is known in closed form; the instant the SBDS
    deformation crosses the stroke is found by Brent's method on it, and the rest of the
    step runs in the new regime from there (repeated if it switches again). ``x_end``
    holds the end state without switching on entry and the end state on return (kept as
    is where a regime's intra-step solution is ill-conditioned: the regime is then decided
    at the step's end). Returns the regime at the step's end and how many times an end
    stop engaged within the step.
    """
    t = 0.0
    x = x0.copy()
    u = np.array((zr0, vr, force_n, 1.0))
    engagements = 0
    for i in range(MAX_SWITCHES_PER_STEP + 1):
        s = regime + 1
        if not p.located[s]:  # fall back on the decision at the step boundary
            new = _contact(p, x_end)
            return new, int(regime == 0 and new != 0)
        p0, p1, z = _intrastep_terms(p, s, x, u)
        rem = p.dt_s - t
        _intrastep_state(p, s, p0, p1, z, rem, x_end)
        target = _contact(p, x_end)
        if target == regime or i == MAX_SWITCHES_PER_STEP:
            return target, engagements + int(regime == 0 and target != 0)
        bound = p.stroke_m * (target if regime == 0 else regime)
        n = x.size
        w = np.zeros(n, dtype=np.complex128)  # the deformation's modal parts
        d0, d1 = -bound, 0.0
        for i in range(n):
            d0 += p.d_row[i] * p0[i]
            d1 += p.d_row[i] * p1[i]
            for j in range(n):
                w[j] += p.d_row[i] * p.vec[s, i, j]
        for j in range(n):
            w[j] *= z[j]
        lam = p.lam[s]
        instant = 0.0  # already past the stroke at the start (round-off at the boundary)
        if (_gap(0.0, d0, d1, w, lam) > 0) != (_gap(rem, d0, d1, w, lam) > 0):
            instant = _contact_instant(d0, d1, w, lam, 0.0, rem)
        _intrastep_state(p, s, p0, p1, z, instant, x)
        u[0] += u[1] * instant
        t += instant
        if regime == 0:
            engagements += 1
            regime = target
        else:
            regime = 0
    return regime, engagements  # not reached: the last pass returns


@njit(cache=True, error_model="numpy")
def _measure(cy: np.ndarray, dy: np.ndarray, x: np.ndarray, zr: float, vr: float, force_n: float,
             y: np.ndarray) -> None:
    """Measured outputs ``y = cy x + dy u`` (``cy``, ``dy`` of the state's regime)."""
    for r in range(y.size):
        acc = dy[r, 0] * zr + dy[r, 1] * vr + dy[r, 2] * force_n + dy[r, 3]
        for j in range(x.size):
            acc += cy[r, j] * x[j]
        y[r] = acc


@njit(cache=True, error_model="numpy")
def measure(p: PlantMatrices, plant_state: np.ndarray, x: np.ndarray, y: np.ndarray) -> None:
    """Measured outputs at the present state, with the inputs held over the last step."""
    ps = plant_state[0]
    s = ps.regime + 1
    _measure(p.cy[s], p.dy[s], x, ps.zr, ps.vr, ps.force_n, y)


@njit(cache=True, error_model="numpy")
def _run(p: PlantMatrices, c: CircuitConstants | None, plant_state: np.ndarray, x: np.ndarray,
         actuator_state: np.ndarray | None, zr: np.ndarray, force_n: np.ndarray | None, start: int, n: int,
         rows: np.ndarray | None, states: np.ndarray | None, regimes: np.ndarray | None,
         outputs: np.ndarray | None) -> None:
    """The loop every path runs: ``n`` plant steps along ``zr[start:start + n + 1]``.

    Step ``k`` goes from the plant's road now (``zr[start + k]``) to ``zr[start + k + 1]``
    with an absorber force held over it: the circuit's (given ``c``: the absorber's
    relative velocity at the step's start goes to the cycle-averaged circuit) or
    ``force_n[start + k]``. ``outputs[k]`` gets the measured outputs at the step's start
    with the step's inputs (a sample of the theory's time series); after the step,
    ``rows[k]`` gets the rig row (measured with the inputs just held: what a DAQ samples
    after a step) and ``states[k]``, ``regimes[k]`` the state and regime. None keeps
    nothing; numba compiles one loop for each combination of None arguments, without the
    branches they rule out.

    The step is written out here, once, rather than in a function per step: numba counts
    references to every array a call passes, which tripled the cost of a step.
    """
    ps = plant_state[0]
    nx = x.size
    x_new = np.empty_like(x)
    y = np.empty(p.cy.shape[1])
    # The regime's system is indexed by its slot s, not taken as views: a view made when
    # the regime changes costs every step its reference counts.
    phi, g, g1, cy, dy = p.phi, p.g, p.g1, p.cy, p.dy
    sel, d_row, dt, stroke, end_stops = p.sel, p.d_row, p.dt_s, p.stroke_m, p.end_stops
    regime, zr0, vr, f, engagements = ps.regime, ps.zr, ps.vr, ps.force_n, 0
    s = regime + 1
    v = i = link = duty = 0.0
    mode = 0
    for k in range(n):
        if c is not None and actuator_state is not None:
            a = actuator_state[0]
            v = 0.0
            for j in range(nx):
                v += sel[j] * x[j]
            mode, duty = a.mode, a.duty
            em, i, link = averaged_step(c, a, v, dt)
            f = em + c.c0 * v
        elif force_n is not None:
            f = force_n[start + k]
        zr1 = zr[start + k + 1]
        dz = zr1 - zr0
        vr = dz / dt
        if outputs is not None:  # the formula of _measure, written out (see above)
            for r in range(outputs.shape[1]):
                acc = dy[s, r, 0] * zr0 + dy[s, r, 1] * vr + dy[s, r, 2] * f + dy[s, r, 3]
                for j in range(nx):
                    acc += cy[s, r, j] * x[j]
                outputs[k, r] = acc
        for r in range(nx):
            acc = g[s, r, 0] * zr0 + g[s, r, 1] * vr + g[s, r, 2] * f + g[s, r, 3] + g1[s, r] * dz
            for j in range(nx):
                acc += phi[s, r, j] * x[j]
            x_new[r] = acc
        new = 0  # the contact regime at the step's end (as _contact decides it)
        if end_stops:
            d = 0.0
            for j in range(nx):
                d += d_row[j] * x_new[j]
            new = 1 if d > stroke else (-1 if d < -stroke else 0)
        if new != regime:
            new, engaged = _contact_step(p, x, zr0, vr, f, regime, x_new)
            engagements += engaged
            regime = new
            s = regime + 1
        for j in range(nx):
            x[j] = x_new[j]
        zr0 = zr1
        if states is not None and regimes is not None:
            for j in range(nx):
                states[k, j] = x[j]
            regimes[k] = regime
        if rows is not None and c is not None and actuator_state is not None:
            a = actuator_state[0]
            _measure(cy[s], dy[s], x, zr1, vr, f, y)
            row = rows[k]
            row[_ZR] = zr1
            row[_VR] = vr
            row[_V_REL] = v
            row[_FORCE] = f
            row[_CONTACT] = regime
            row[_MODE] = mode
            row[_DUTY] = duty
            row[_CURRENT] = i
            row[_LINK] = link
            row[_SOC] = a.storage_j / c.storage_capacity_j
            row[_LEDGER0 + 0] = a.mechanical_in_j
            row[_LEDGER0 + 1] = a.friction_j
            row[_LEDGER0 + 2] = a.motor_copper_j
            row[_LEDGER0 + 3] = a.diodes_j
            row[_LEDGER0 + 4] = a.rh_j
            row[_LEDGER0 + 5] = a.rb_j
            row[_LEDGER0 + 6] = a.converter_loss_j
            row[_LEDGER0 + 7] = a.conversion_j
            row[_LEDGER0 + 8] = a.stored_j
            row[_HEAT] = (a.friction_j + a.motor_copper_j + a.diodes_j + a.rh_j + a.rb_j + a.converter_loss_j
                          + a.conversion_j)
            for r in range(y.size):
                row[_MEASURED0 + r] = y[r]
    ps.regime = regime
    ps.zr = zr0
    ps.vr = vr
    ps.force_n = f
    ps.steps += n
    ps.engagements += engagements


def advance_forced(p: PlantMatrices, plant_state: np.ndarray, x: np.ndarray, zr: np.ndarray, force_n: np.ndarray,
                   start: int, n: int, states: np.ndarray | None = None, regimes: np.ndarray | None = None,
                   outputs: np.ndarray | None = None) -> None:
    """Advance ``n`` steps along ``zr[start:start + n + 1]`` with prescribed forces (the theory path).

    Step ``k`` has ``force_n[start + k]`` held. If given, ``outputs[k]`` gets the measured
    outputs at its start (with its inputs), ``states[k]`` and ``regimes[k]`` (int8) the
    state after it.
    """
    _run(p, None, plant_state, x, None, zr, force_n, start, n, None, states, regimes, outputs)


def advance_rig(p: PlantMatrices, c: CircuitConstants, plant_state: np.ndarray, x: np.ndarray,
                actuator_state: np.ndarray, zr: np.ndarray, start: int, n: int, rows: np.ndarray) -> None:
    """Co-simulate plant and circuit ``n`` steps along ``zr[start:start + n + 1]`` (the rig path).

    ``rows[k]`` gets the rig row after step ``k``: :data:`RIG_COLUMNS`, then the measured
    outputs of ``p`` (the DAQ, the log and the sensors read these).
    """
    _run(p, c, plant_state, x, actuator_state, zr, None, start, n, rows, None, None, None)
