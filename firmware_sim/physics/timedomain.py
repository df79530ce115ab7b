"""Time domain: exact fixed-step simulation of a suspension network with SBDS end stops.

Between steps the road displacement is linear (first-order hold) and the road velocity,
external absorber force and damping are held; each step is then the exact solution of
the linear network (matrix exponential). Past +-Mh the SBDS meets a stiff spring + damper
contact (``stop_k``, ``stop_c``): three linear regimes (free, upper, lower). A step across
which the regime changes is redone with the contact instant located inside it (closed-form
intra-step solution, Brent's method on the SBDS deformation), so the piecewise-linear
system is solved to round-off, end stops included (``scripts/bench_sim.py`` checks it
against event-located DOP853).

This module builds the discrete systems (:class:`Plant`); the steps themselves run in the
compiled kernel (:mod:`firmware_sim.kernel`), the same code the firmware co-simulates the
actuator circuit with: :meth:`Plant.step` advances one step, :func:`simulate` a whole
excitation with prescribed absorber forces.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping

import numpy as np
from scipy.linalg import expm

from firmware_sim import kernel
from firmware_sim.physics.network import ROAD, Element, Network, build_network
from firmware_sim.physics.parameters import SuspensionParameters
from protocols.errors import ConfigError

#: Default integration step [s] (PHYSICS.md: fixed step 1e-4 s, the DAQ's 10 kHz).
DEFAULT_DT_S = 1e-4

#: Input vector of every discrete system.
INPUTS = ("zr", "vr", "absorber_force", "one")

#: Largest eigenvector condition number for which the closed-form intra-step solution is
#: trusted to locate a contact inside a step; above it the regime is decided at step ends.
MAX_MODAL_CONDITION = 1e7

#: The contact regimes in the order of the kernel's per-regime arrays (``regime + 1``).
REGIMES = (-1, 0, 1)


@dataclasses.dataclass(frozen=True)
class ContinuousModel:
    """``dx/dt = A x + B u``, ``y = C x + D u`` with ``u = [zr, vr, absorber_force, 1]``.

    State ``x = [q, dq/dt]`` over the network's free nodes.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    outputs: tuple[str, ...]
    nodes: tuple[str, ...]


def _regime_network(net: Network, regime: int, stop_k: float, stop_c: float) -> Network:
    if regime == 0 or net.sbds is None:
        return net
    h, lower = net.sbds
    return net.extended([Element("spring", "stop_k", h, lower, stop_k),
                         Element("damper", "stop_c", h, lower, stop_c)])


def continuous_model(net: Network, *, regime: int = 0, stop_k: float = 0.0, stop_c: float = 0.0,
                     stroke_m: float = np.inf, outputs: tuple[str, ...] | None = None) -> ContinuousModel:
    """State-space model of ``net`` in one contact regime.

    Parameters
    ----------
    net : Network
    regime : {0, 1, -1}
        SBDS free, against the upper stop (deformation > Mh), against the lower stop.
    stop_k, stop_c : float
        Contact stiffness [N/m] and damping [N*s/m] of the end stops.
    stroke_m : float
        Mh [m], where contact starts.
    outputs : tuple of str, optional
        Output names (default all of the network's).

    Returns
    -------
    ContinuousModel

    Raises
    ------
    ConfigError
        An inerter to the road node (needs road acceleration, not an input here).
    """
    rnet = _regime_network(net, regime, stop_k, stop_c)
    mats = rnet.matrices()
    n = len(net.nodes)
    if np.any(mats["M"][:n, n] != 0):
        raise ConfigError("an inerter to the road node is not supported in the time domain")
    m_inv = np.linalg.inv(mats["M"][:n, :n])
    k, c = mats["K"][:n, :n], mats["C"][:n, :n]
    # Generalised forces from the inputs [zr, vr, absorber force, 1].
    f = np.zeros((n, len(INPUTS)))
    f[:, 0] = -mats["K"][:n, n]
    f[:, 1] = -mats["C"][:n, n]
    f[:, 2] = net.pair_vector(*net.absorber)
    if regime != 0 and net.sbds is not None:
        h, lower = net.sbds
        # Contact spring force on h is -k (d - regime*Mh): its constant part.
        f[:, 3] = -regime * stop_k * stroke_m * net.pair_vector(h, lower)
    a = np.zeros((2 * n, 2 * n))
    a[:n, n:] = np.eye(n)
    a[n:, :n] = -m_inv @ k
    a[n:, n:] = -m_inv @ c
    b = np.zeros((2 * n, len(INPUTS)))
    b[n:, :] = m_inv @ f
    names = tuple(net.outputs) if outputs is None else outputs
    cy = np.zeros((len(names), 2 * n))
    dy = np.zeros((len(names), len(INPUTS)))
    for row, name in enumerate(names):
        for t in net.outputs[name]:
            coeff = net.term_coefficient(t)
            if t.node == ROAD:
                if t.order > 1:
                    raise ConfigError(f"output {name!r} needs road acceleration; not an input here")
                dy[row, t.order] += coeff
                continue
            i = net.nodes.index(t.node)
            if t.order == 0:
                cy[row, i] += coeff
            elif t.order == 1:
                cy[row, n + i] += coeff
            else:
                cy[row] += coeff * a[n + i]
                dy[row] += coeff * b[n + i]
        if name == "absorber_force":
            dy[row, 2] += 1.0  # the external (circuit) force acts through the absorber too
    return ContinuousModel(a, b, cy, dy, names, net.nodes)


@dataclasses.dataclass(frozen=True)
class DiscreteSystem:
    """One step of one regime: ``x+ = Phi x + G u + G1 (zr+ - zr)``; ``y = C x + D u``.

    ``A``, ``B`` are the continuous model, used to locate contact instants inside a step.
    """

    Phi: np.ndarray
    G: np.ndarray
    G1: np.ndarray
    C: np.ndarray
    D: np.ndarray
    regime: int
    cs: float
    A: np.ndarray | None = None
    B: np.ndarray | None = None

    @functools.cached_property
    def intrastep(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """``(lam, V, V^-1, A^-1, -A^-1 b_zr)`` of the continuous model, or None if ill-conditioned.

        With the road linear over a step (``u = u0 + e_zr vr t``) the state inside it is
        ``x(t) = p0 + p1 t + V exp(lam t) V^-1 (x0 - p0)``, ``p1 = -A^-1 b_zr vr``,
        ``p0 = A^-1 (p1 - B u0)``.
        """
        if self.A is None or self.B is None or np.linalg.cond(self.A) > 1e12:
            return None
        lam, vec = np.linalg.eig(self.A)
        if np.linalg.cond(vec) > MAX_MODAL_CONDITION:
            return None
        a_inv = np.linalg.inv(self.A)
        return lam, vec, np.linalg.inv(vec), a_inv, -a_inv @ self.B[:, 0]


def discretise(model: ContinuousModel, dt_s: float, regime: int = 0, cs: float = 0.0) -> DiscreteSystem:
    """Exact discretisation with a first-order hold on ``zr`` and a zero-order hold on the rest."""
    n, m = model.B.shape
    big = np.zeros((n + 2 * m, n + 2 * m))
    big[:n, :n] = model.A * dt_s
    big[:n, n:n + m] = model.B * dt_s
    big[n:n + m, n + m:] = np.eye(m)
    e = expm(big)
    phi = e[:n, :n]
    g = e[:n, n:n + m]
    g1 = e[:n, n + m]  # response to a unit rise of zr over the step (first input's ramp)
    return DiscreteSystem(phi, g, g1, model.C, model.D, regime, cs, model.A, model.B)


@dataclasses.dataclass
class SimulationResult:
    """Channels of a time-domain run, one sample per step (``rate_hz`` = 1/dt).

    Attributes
    ----------
    t_s : ndarray
    channels : dict
        Every output of the network (``sprung_acc`` [m/s^2], ``dynamic_load`` [-],
        ``deflection`` [m], ``inertial_acc`` [m/s^2], ``inertial_force`` [N],
        ``absorber_force`` [N]: damper, inerter and the external force, ``sbds_deformation``
        [m]), node displacements ``z_<node>``
        and velocities ``v_<node>``, the road ``zr``/``vr`` and ``contact`` (-1, 0, 1).
    configuration : str
    dt_s : float
    stop_engagements : int
        How many times an end stop engaged.
    """

    t_s: np.ndarray
    channels: dict[str, np.ndarray]
    configuration: str
    dt_s: float
    stop_engagements: int = 0

    @property
    def rate_hz(self) -> float:
        return 1.0 / self.dt_s

    def rms(self, names: tuple[str, ...] = ("inertial_force", "sprung_acc", "dynamic_load", "deflection"),
            skip_s: float = 0.0) -> dict[str, float]:
        """RMS of channels after ``skip_s`` seconds (zero-mean not enforced)."""
        i0 = int(round(skip_s / self.dt_s))
        return {k: float(np.sqrt(np.mean(self.channels[k][i0:] ** 2))) for k in names}


#: Rows of extra measured outputs a caller adds to a plant's own: (name, C row, D row).
ExtraOutputs = tuple[tuple[str, np.ndarray, np.ndarray], ...]


class Plant:
    """Discrete-time plant of one suspension network, with SBDS end stops.

    Holds the discrete systems and the plant's state (:attr:`x` and the kernel record
    :attr:`state`); the kernel steps it in place.

    Parameters
    ----------
    net : Network
    dt_s : float
        Step [s].
    stroke_m, stop_k, stop_c : float
        SBDS stroke Mh [m] and contact stiffness/damping; ignored without an SBDS.
    end_stops : bool
        Whether the SBDS stroke is limited (False: linear network throughout).

    Raises
    ------
    ConfigError
        A step outside (0, 0.01] s.
    """

    def __init__(self, net: Network, dt_s: float = DEFAULT_DT_S, *, stroke_m: float = np.inf,
                 stop_k: float = 0.0, stop_c: float = 0.0, end_stops: bool = True) -> None:
        if not (np.isfinite(dt_s) and 0 < dt_s <= 0.01):
            raise ConfigError(f"time step {dt_s} s; allowed: (0, 0.01] s")
        self.net = net
        self.dt_s = float(dt_s)
        self.stroke_m = float(stroke_m)
        self.stop_k = float(stop_k)
        self.stop_c = float(stop_c)
        self.end_stops = bool(end_stops and net.sbds is not None and np.isfinite(stroke_m))
        self.outputs = tuple(net.outputs)
        self.cs_nominal = net.element_value("cs")
        self._cache: dict[tuple[int, float], DiscreteSystem] = {}
        self._matrices: dict[float, kernel.PlantMatrices] = {}
        n = len(net.nodes)
        self._n = n
        self._d_row = np.zeros(2 * n)
        if net.sbds is not None:
            self._d_row[net.nodes.index(net.sbds[0])] = 1.0
            if net.sbds[1] in net.nodes:
                self._d_row[net.nodes.index(net.sbds[1])] = -1.0
        #: Absorber velocity (upper minus lower end) from the state; a clamped end reads 0.
        self.absorber_velocity_row = np.zeros(2 * n)
        for node, sign in zip(net.absorber, (1.0, -1.0)):
            if node in net.nodes:
                self.absorber_velocity_row[n + net.nodes.index(node)] = sign
        #: The kernel's record of the scalar state (regime, road, held inputs, counts).
        self.state = kernel.new_plant_state()
        #: State vector ``[q, dq/dt]`` over the free nodes (updated in place by the kernel).
        self.x = np.zeros(2 * n)
        self.reset()

    @classmethod
    def from_parameters(cls, params: SuspensionParameters, configuration: str, dt_s: float = DEFAULT_DT_S,
                        end_stops: bool = True, *, sprung_fixed: bool = False, torsion_bar: bool = True) -> Plant:
        """Plant of one configuration (rig set-up optional) with the parameters' stroke and stops."""
        net = build_network(params, configuration, sprung_fixed=sprung_fixed, torsion_bar=torsion_bar)
        return cls(net, dt_s, stroke_m=params.Mh, stop_k=params.stop_k, stop_c=params.stop_c, end_stops=end_stops)

    # -- state ----------------------------------------------------------------------------
    @property
    def regime(self) -> int:
        """Contact regime now: 1 past +Mh, -1 past -Mh, 0 free."""
        return int(self.state[0]["regime"])

    @property
    def zr(self) -> float:
        """Road displacement now [m]."""
        return float(self.state[0]["zr"])

    @property
    def vr(self) -> float:
        """Road velocity over the last step [m/s]."""
        return float(self.state[0]["vr"])

    @property
    def force_n(self) -> float:
        """External absorber force held over the last step [N]."""
        return float(self.state[0]["force_n"])

    @property
    def steps(self) -> int:
        """Steps since the last :meth:`reset`."""
        return int(self.state[0]["steps"])

    @property
    def stop_engagements(self) -> int:
        """End-stop engagements since the last :meth:`reset`."""
        return int(self.state[0]["engagements"])

    # -- systems --------------------------------------------------------------------------
    def system(self, regime: int = 0, cs: float | None = None) -> DiscreteSystem:
        """The discrete system of a contact regime at damping ``cs`` (cached).

        Raises
        ------
        ConfigError
            ``cs`` not finite and >= 0.
        """
        c = self.cs_nominal if cs is None else float(cs)
        key = (regime, c)
        sys = self._cache.get(key)
        if sys is None:
            if not (np.isfinite(c) and c >= 0):
                raise ConfigError(f"damping cs {cs} N*s/m; allowed: finite, >= 0")
            net = self.net if c == self.cs_nominal else self.net.with_element("cs", c)
            model = continuous_model(net, regime=regime, stop_k=self.stop_k, stop_c=self.stop_c,
                                     stroke_m=self.stroke_m, outputs=self.outputs)
            sys = discretise(model, self.dt_s, regime, c)
            if len(self._cache) > 4096:  # bounded: a controller may ask for many values
                self._cache.clear()
            self._cache[key] = sys
        return sys

    def matrices(self, cs: float | None = None, extra: ExtraOutputs = ()) -> kernel.PlantMatrices:
        """The kernel's :class:`~firmware_sim.kernel.PlantMatrices` at damping ``cs``.

        Measured outputs: the network's (:attr:`outputs`), then ``extra`` (rows of the state
        and the inputs, the same in every regime). Cached without ``extra``.

        Raises
        ------
        ConfigError
            ``cs`` not finite and >= 0.
        """
        c = self.cs_nominal if cs is None else float(cs)
        if not extra and c in self._matrices:
            return self._matrices[c]
        free = self.system(0, c)
        systems = [self.system(r, c) if self.end_stops else free for r in REGIMES]
        ns, n_in = free.G.shape
        n_out = len(self.outputs) + len(extra)
        located = np.zeros(3, dtype=np.bool_)
        lam = np.zeros((3, ns), dtype=np.complex128)
        vec = np.zeros((3, ns, ns), dtype=np.complex128)
        vinv = np.zeros((3, ns, ns), dtype=np.complex128)
        a_inv, q1 = np.zeros((3, ns, ns)), np.zeros((3, ns))
        cy, dy = np.zeros((3, n_out, ns)), np.zeros((3, n_out, n_in))
        for s, sys in enumerate(systems):
            data = sys.intrastep
            if data is not None:
                located[s] = True
                lam[s], vec[s], vinv[s], a_inv[s], q1[s] = data
            m = len(self.outputs)
            cy[s, :m], dy[s, :m] = sys.C, sys.D
            for r, (_, c_row, d_row) in enumerate(extra, start=m):
                cy[s, r], dy[s, r] = c_row, d_row
        mats = kernel.PlantMatrices(
            dt_s=self.dt_s, phi=np.stack([s.Phi for s in systems]), g=np.stack([s.G for s in systems]),
            g1=np.stack([s.G1 for s in systems]), located=located, lam=lam, vec=vec, vinv=vinv, a_inv=a_inv,
            b=np.stack([s.B for s in systems]), q1=q1, end_stops=self.end_stops, stroke_m=self.stroke_m,
            d_row=self._d_row.copy(), sel=self.absorber_velocity_row.copy(), cy=cy, dy=dy)
        if not extra:
            if len(self._matrices) > 64:  # bounded, as the systems
                self._matrices.clear()
            self._matrices[c] = mats
        return mats

    # -- stepping ------------------------------------------------------------------------
    def reset(self, zr0_m: float = 0.0) -> None:
        """Rest at static equilibrium on a road at height ``zr0_m`` (all nodes translated)."""
        self.x[:self._n] = float(zr0_m)
        self.x[self._n:] = 0.0
        self.state[0] = 0
        self.state[0]["zr"] = float(zr0_m)
        self.cs = self.cs_nominal

    def step(self, zr_next_m: float, force_n: float = 0.0, cs: float | None = None) -> None:
        """Advance one step to road height ``zr_next_m`` with absorber force ``force_n`` held.

        ``force_n`` is the external absorber force (same sign as ``cs * (v_upper - v_lower)``);
        ``cs`` the damping of the network's own absorber damper over this step.
        """
        mats = self.matrices(cs)
        self.cs = self.cs_nominal if cs is None else float(cs)
        kernel.advance_forced(mats, self.state, self.x, np.array((self.zr, float(zr_next_m))),
                              np.array((float(force_n),)), 0, 1)

    def outputs_now(self) -> dict[str, float]:
        """Outputs at the present state (inputs held from the last step)."""
        y = np.empty(len(self.outputs))
        kernel.measure(self.matrices(self.cs), self.state, self.x, y)
        return dict(zip(self.outputs, y.tolist()))

    def node(self, name: str, derivative: int = 0) -> float:
        """Displacement (0) or velocity (1) of a node at the present state."""
        i = self.net.nodes.index(name)
        return float(self.x[i + derivative * self._n])


def simulate(plant: Plant, zr_m: np.ndarray, *, force_n: np.ndarray | float = 0.0,
             cs: np.ndarray | float | None = None) -> SimulationResult:
    """Run ``plant`` over a road displacement history sampled at the plant step.

    Sample ``k`` of every output is at ``t = k dt`` with the inputs of the step that starts
    there (the road's slope to the next sample, ``force_n[k]``, ``cs[k]``).

    Parameters
    ----------
    plant : Plant
        Reset to rest at ``zr_m[0]`` first.
    zr_m : ndarray
        Road displacement at t = 0, dt, 2 dt, ... [m].
    force_n : float or ndarray
        External absorber force per step [N] (held over each step).
    cs : float or ndarray, optional
        Absorber damping per step [N*s/m] (default: the network's ``cs``).

    Returns
    -------
    SimulationResult
        One sample per road sample.

    Raises
    ------
    ConfigError
        A road that is not a finite 1-D array of at least 2 samples, a force that is not
        finite, a damping that is not finite and >= 0.
    """
    zr = np.ascontiguousarray(zr_m, dtype=float)
    if zr.ndim != 1 or len(zr) < 2 or not np.all(np.isfinite(zr)):
        raise ConfigError("road displacement must be a finite 1-D array of at least 2 samples")
    n_s = len(zr)
    f = np.ascontiguousarray(np.broadcast_to(np.asarray(force_n, dtype=float), (n_s,)))
    c = np.broadcast_to(np.asarray(plant.cs_nominal if cs is None else cs, dtype=float), (n_s,))
    if not np.all(np.isfinite(f)):
        raise ConfigError("absorber force must be finite")
    if not (np.all(np.isfinite(c)) and np.all(c >= 0)):
        raise ConfigError("damping cs must be finite and >= 0")
    dt = plant.dt_s
    dz = np.diff(zr)
    vr = np.append(dz / dt, dz[-1] / dt)
    x = np.empty((n_s, 2 * plant._n))
    regime = np.zeros(n_s, dtype=np.int8)
    plant.reset(zr[0])
    x[0] = plant.x
    # Stretches of constant damping: step k runs at c[k].
    cuts = np.flatnonzero(np.diff(c[:-1]) != 0) + 1 if c.strides[0] else np.zeros(0, dtype=int)
    bounds = [0, *cuts.tolist(), n_s - 1]
    y = np.empty((n_s, len(plant.outputs)))
    for k0, k1 in zip(bounds[:-1], bounds[1:]):
        kernel.advance_forced(plant.matrices(float(c[k0])), plant.state, plant.x, zr, f, k0, k1 - k0,
                              x[k0 + 1:k1 + 1], regime[k0 + 1:k1 + 1], y[k0:k1])
    # The last sample, with the last step's road velocity and its own force and damping.
    plant.state[0]["force_n"] = f[-1]
    kernel.measure(plant.matrices(float(c[-1])), plant.state, plant.x, y[-1])
    plant.cs = float(c[-1])
    channels: dict[str, np.ndarray] = {name: y[:, i] for i, name in enumerate(plant.outputs)}
    n = plant._n
    for i, node in enumerate(plant.net.nodes):
        channels[f"z_{node}"] = x[:, i]
        channels[f"v_{node}"] = x[:, n + i]
    channels["zr"] = zr
    channels["vr"] = vr
    channels["contact"] = regime
    t = np.arange(n_s) * dt
    return SimulationResult(t, channels, plant.net.name, dt, plant.stop_engagements)

def steady_state_amplitude(result: SimulationResult, name: str, freq_hz: float, cycles: int = 4) -> float:
    """Amplitude of the fundamental of channel ``name`` over the last ``cycles`` periods."""
    n_per = int(round(result.rate_hz / freq_hz))
    seg = result.channels[name][-cycles * n_per:]
    t = result.t_s[-cycles * n_per:]
    w = 2 * np.pi * freq_hz
    basis = np.column_stack([np.cos(w * t), np.sin(w * t), np.ones_like(t)])
    coef, *_ = np.linalg.lstsq(basis, seg, rcond=None)
    return float(np.hypot(coef[0], coef[1]))


def as_mapping(result: SimulationResult) -> Mapping[str, np.ndarray]:
    """Channels with the time base, ready for recording."""
    return {"t_s": result.t_s, **result.channels}
