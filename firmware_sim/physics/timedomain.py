"""Time domain: exact fixed-step simulation of a suspension network with SBDS end stops.

Between steps the road displacement is linear (first-order hold) and the road velocity,
external absorber force and damping are held; each step is then the exact solution of
the linear network (matrix exponential). Past +-Mh the SBDS meets a stiff spring + damper
contact (``stop_k``, ``stop_c``): three linear regimes (free, upper, lower). A step across
which the regime changes is redone with the contact instant located inside it (closed-form
intra-step solution, Brent's method on the SBDS deformation), so the piecewise-linear
system is solved to round-off, end stops included (``scripts/bench_sim.py`` checks it
against event-located DOP853).

Two ways to run the same discrete systems:

- :meth:`Plant.step` advances one step (the firmware process co-simulates the actuator
  circuit this way, with the absorber force as an input);
- :func:`simulate` runs a whole excitation, propagating blocks of steps in modal
  coordinates with ``scipy.signal.lfilter`` (a C loop) until the contact state changes.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping

import numpy as np
from scipy.linalg import expm
from scipy.optimize import brentq
from scipy.signal import lfilter

from firmware_sim.physics.network import ROAD, Element, Network, build_network
from firmware_sim.physics.parameters import SuspensionParameters
from protocols.errors import ConfigError

#: Default integration step [s] (PHYSICS.md: fixed step 1e-4 s, the DAQ's 10 kHz).
DEFAULT_DT_S = 1e-4

#: Input vector of every discrete system.
INPUTS = ("zr", "vr", "absorber_force", "one")

#: Largest eigenvector condition number for which modal block propagation is trusted;
#: above it :func:`simulate` steps directly.
MAX_MODAL_CONDITION = 1e7

#: Most contact switches located inside one step; past it the rest of the step keeps the
#: regime decided at its end (a contact grazing the stroke back and forth within 1e-4 s).
MAX_SWITCHES_PER_STEP = 4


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
    def modal(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        return _modal(self)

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


def _modal(sys: DiscreteSystem) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    lam, vec = np.linalg.eig(sys.Phi)
    return lam, vec, np.linalg.inv(vec), float(np.linalg.cond(vec))


@dataclasses.dataclass
class SimulationResult:
    """Channels of a time-domain run, one sample per step (``rate_hz`` = 1/dt).

    Attributes
    ----------
    t_s : ndarray
    channels : dict
        Every output of the network (``sprung_acc`` [m/s^2], ``dynamic_load`` [-],
        ``deflection`` [m], ``inertial_acc`` [m/s^2], ``inertial_force`` [N],
        ``absorber_force`` [N], ``sbds_deformation`` [m]), node displacements ``z_<node>``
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


class Plant:
    """Discrete-time plant of one suspension network, with SBDS end stops.

    Parameters
    ----------
    net : Network
    dt_s : float
        Step [s].
    stroke_m, stop_k, stop_c : float
        SBDS stroke Mh [m] and contact stiffness/damping; ignored without an SBDS.
    end_stops : bool
        Whether the SBDS stroke is limited (False: linear network throughout).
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
        self._blocks: dict[tuple[int, int, bytes], FeedbackBlock] = {}
        n = len(net.nodes)
        self._n = n
        if net.sbds is not None:
            self._d_row = np.zeros(2 * n)
            self._d_row[net.nodes.index(net.sbds[0])] = 1.0
            if net.sbds[1] in net.nodes:
                self._d_row[net.nodes.index(net.sbds[1])] = -1.0
        else:
            self._d_row = None
        self.reset()

    @classmethod
    def from_parameters(cls, params: SuspensionParameters, configuration: str, dt_s: float = DEFAULT_DT_S,
                        end_stops: bool = True, *, sprung_fixed: bool = False, torsion_bar: bool = True) -> Plant:
        """Plant of one configuration (rig set-up optional) with the parameters' stroke and stops."""
        net = build_network(params, configuration, sprung_fixed=sprung_fixed, torsion_bar=torsion_bar)
        return cls(net, dt_s, stroke_m=params.Mh, stop_k=params.stop_k, stop_c=params.stop_c, end_stops=end_stops)

    # -- systems --------------------------------------------------------------------------
    def system(self, regime: int = 0, cs: float | None = None) -> DiscreteSystem:
        """The discrete system of a contact regime at damping ``cs`` (cached)."""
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

    def feedback_block(self, regime: int, n: int, sel: np.ndarray) -> FeedbackBlock:
        """:func:`feedback_block` of ``n`` steps in ``regime`` with no damper of its own (cached)."""
        key = (regime, n, sel.tobytes())
        block = self._blocks.get(key)
        if block is None:
            if len(self._blocks) > 64:  # bounded: a few regimes x block lengths in practice
                self._blocks.clear()
            block = self._blocks[key] = feedback_block(self.system(regime, 0.0), n, self.dt_s, sel,
                                                       self._d_row if self.end_stops else None)
        return block

    def contact(self, x: np.ndarray, current: int = 0) -> int:
        """Contact regime for state ``x``: 1 past +Mh, -1 past -Mh, else 0."""
        if not self.end_stops:
            return 0
        d = float(self._d_row @ x)
        return 1 if d > self.stroke_m else (-1 if d < -self.stroke_m else 0)

    # -- stepping ------------------------------------------------------------------------
    def reset(self, zr0_m: float = 0.0) -> None:
        """Rest at static equilibrium on a road at height ``zr0_m`` (all nodes translated)."""
        self.x = np.concatenate([np.full(self._n, float(zr0_m)), np.zeros(self._n)])
        self.zr = float(zr0_m)
        self.vr = 0.0
        self.force_n = 0.0
        self.regime = 0
        self.cs = self.cs_nominal
        self.steps = 0

    def step(self, zr_next_m: float, force_n: float = 0.0, cs: float | None = None) -> None:
        """Advance one step to road height ``zr_next_m`` with absorber force ``force_n`` held.

        ``force_n`` is the external absorber force (same sign as ``cs * (v_upper - v_lower)``);
        ``cs`` the damping of the network's own absorber damper over this step.
        """
        sys = self.system(self.regime, cs)
        dz = zr_next_m - self.zr
        self.vr = dz / self.dt_s
        self.force_n = float(force_n)
        self.cs = sys.cs
        u = np.array((self.zr, self.vr, self.force_n, 1.0))
        x0 = self.x
        self.x = sys.Phi @ x0 + sys.G @ u + sys.G1 * dz
        self.zr = float(zr_next_m)
        new = self.contact(self.x, self.regime)
        if new != self.regime:
            self.x, new, _ = self.contact_step(x0, u, self.regime, sys.cs, self.x)
        self.regime = new
        self.steps += 1

    def contact_step(self, x0: np.ndarray, u: np.ndarray, regime: int, cs: float,
                     x_end: np.ndarray) -> tuple[np.ndarray, int, int]:
        """Redo a step across which the contact regime changes, switching where it changes.

        Inside the step the state of a regime is known in closed form (see
        :attr:`DiscreteSystem.intrastep`); the instant the SBDS deformation crosses the
        stroke is found by Brent's method on it, and the rest of the step runs in the new
        regime from there (repeated if it switches again).

        Parameters
        ----------
        x0 : ndarray
            State at the start of the step.
        u : ndarray
            Inputs ``[zr, vr, absorber_force, 1]`` at the start of the step.
        regime : int
            Regime at the start of the step.
        cs : float
            Absorber damping over the step.
        x_end : ndarray
            End state without switching (returned as is if the systems are ill-conditioned).

        Returns
        -------
        x : ndarray
            State at the end of the step.
        regime : int
            Regime at the end of the step.
        engagements : int
            How many times an end stop engaged within the step.
        """
        t, x, u = 0.0, x0, np.array(u, dtype=float)
        engagements = 0
        for i in range(MAX_SWITCHES_PER_STEP + 1):
            sys = self.system(regime, cs)
            data = sys.intrastep
            if data is None:  # fall back on the decision at the step boundary
                new = self.contact(x_end)
                return x_end, new, int(regime == 0 and new != 0)
            lam, vec, vinv, a_inv, q1 = data
            p1 = q1 * u[1]
            p0 = a_inv @ (p1 - sys.B @ u)
            z = vinv @ (x - p0)
            rem = self.dt_s - t
            x_end = p0 + p1 * rem + (vec @ (np.exp(lam * rem) * z)).real
            target = self.contact(x_end)
            if target == regime or i == MAX_SWITCHES_PER_STEP:
                return x_end, target, engagements + int(regime == 0 and target != 0)
            bound = self.stroke_m * (target if regime == 0 else regime)
            w = (self._d_row @ vec) * z
            d0 = float(self._d_row @ p0) - bound
            d1 = float(self._d_row @ p1)

            def gap(s: float) -> float:
                return d0 + d1 * s + float((w @ np.exp(lam * s)).real)

            s = 0.0  # already past the stroke at the start (round-off at the boundary)
            if (gap(0.0) > 0) != (gap(rem) > 0):
                s = brentq(gap, 0.0, rem, xtol=1e-18, rtol=4 * np.finfo(float).eps)
            x = p0 + p1 * s + (vec @ (np.exp(lam * s) * z)).real
            u[0] += u[1] * s
            t += s
            if regime == 0:
                engagements += 1
                regime = target
            else:
                regime = 0
        raise AssertionError("unreachable")

    def outputs_now(self) -> dict[str, float]:
        """Outputs at the present state (inputs held from the last step)."""
        sys = self.system(self.regime, self.cs)
        y = sys.C @ self.x + sys.D @ np.array((self.zr, self.vr, self.force_n, 1.0))
        return dict(zip(self.outputs, y.tolist()))

    def node(self, name: str, derivative: int = 0) -> float:
        """Displacement (0) or velocity (1) of a node at the present state."""
        i = self.net.nodes.index(name)
        return float(self.x[i + derivative * self._n])


@dataclasses.dataclass(frozen=True)
class FeedbackBlock:
    """``n`` steps of one regime as linear maps, for a force fed back from one velocity.

    Step ``k`` is ``x[k+1] = Phi x[k] + G u[k] + G1 (z[k+1] - z[k])`` with ``u[k] =
    [z[k], (z[k+1] - z[k]) / dt, f[k], 1]``: linear in the stacked vector ``q = [x[0],
    z[0..n], f[0..n-1], 1]``. The force ``f[k]`` may be any function of the velocity
    ``v[k] = sel . x[k]``, because ``v[k]`` depends only on the forces before it:
    ``v[k] = free_v[k] . q + sum_j taps[k][j] f[j]`` over ``j < k`` (``free_v`` has zero
    force columns). Once the forces are known, ``out @ q`` gives ``x[n]`` (the first
    rows) and the SBDS deformation after every step (the last ``n`` rows, zero without an
    SBDS).
    """

    n: int
    free_v: np.ndarray
    taps: tuple[tuple[float, ...], ...]
    out: np.ndarray

    @property
    def force_columns(self) -> slice:
        """Where ``f[0..n-1]`` sit in ``q``."""
        start = self.out.shape[1] - 1 - self.n
        return slice(start, start + self.n)

    def stacked(self, x0: np.ndarray, z0: float, z_next: np.ndarray) -> np.ndarray:
        """``q`` for state ``x0``, road ``z0`` now and ``z_next`` (``z[1..n]``), forces 0."""
        ns = len(x0)
        q = np.zeros(self.out.shape[1])
        q[:ns] = x0
        q[ns] = z0
        q[ns + 1:ns + 1 + self.n] = z_next
        q[-1] = 1.0
        return q


def feedback_block(sys: DiscreteSystem, n: int, dt_s: float, sel: np.ndarray,
                   d_row: np.ndarray | None) -> FeedbackBlock:
    """The :class:`FeedbackBlock` of ``n`` steps of ``sys`` (state powers built once).

    Parameters
    ----------
    sys : DiscreteSystem
        One regime at one damping.
    n : int
        Steps per block (>= 1).
    dt_s : float
        The step the system was discretised with [s].
    sel : ndarray
        Row giving the fed-back velocity from the state.
    d_row : ndarray or None
        Row giving the SBDS deformation from the state (None: no SBDS).
    """
    ns = sys.Phi.shape[0]
    zc, fc = ns, ns + n + 1  # column offsets of z[0..n] and f[0..n-1] in q
    width = fc + n + 1
    e1 = sys.G[:, 1] / dt_s + sys.G1  # on z[k+1]: the ramp and the road velocity
    e0 = sys.G[:, 0] - e1  # on z[k]
    lin = np.zeros((ns, width))
    lin[:, :ns] = np.eye(ns)
    v_rows, d_rows = [], []
    for k in range(n):
        v_rows.append(sel @ lin)
        lin = sys.Phi @ lin
        lin[:, zc + k] += e0
        lin[:, zc + k + 1] += e1
        lin[:, fc + k] += sys.G[:, 2]
        lin[:, -1] += sys.G[:, 3]
        d_rows.append(d_row @ lin if d_row is not None else np.zeros(width))
    v = np.array(v_rows)
    taps = tuple(tuple(float(t) for t in v[k, fc:fc + k]) for k in range(n))  # strictly lower triangle
    free = v.copy()
    free[:, fc:fc + n] = 0.0
    return FeedbackBlock(n, free, taps, np.vstack([lin, np.array(d_rows)]))


def _propagate_block(sys: DiscreteSystem, x0: np.ndarray, u: np.ndarray, dz: np.ndarray) -> np.ndarray:
    """States x_1..x_N from x_0 under ``sys`` for inputs ``u`` (N, 4) and zr ramps ``dz`` (N,)."""
    g = u @ sys.G.T + dz[:, None] * sys.G1[None, :]
    lam, vec, vinv, cond = sys.modal
    if cond > MAX_MODAL_CONDITION:
        out = np.empty((len(u), len(x0)))
        x = x0
        for k in range(len(u)):
            x = sys.Phi @ x + g[k]
            out[k] = x
        return out
    w = g.astype(complex) @ vinv.T  # cast first: the mixed real @ complex product is slower
    z0 = vinv @ x0
    z = np.empty_like(w)
    for i, li in enumerate(lam):
        z[:, i] = lfilter([1.0], [1.0, -li], w[:, i], zi=[li * z0[i]])[0]
    return (z @ vec.T).real


def simulate(plant: Plant, zr_m: np.ndarray, *, force_n: np.ndarray | float = 0.0,
             cs: np.ndarray | float | None = None, progress: bool = False) -> SimulationResult:
    """Run ``plant`` over a road displacement history sampled at the plant step.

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
    """
    zr = np.asarray(zr_m, dtype=float)
    if zr.ndim != 1 or len(zr) < 2 or not np.all(np.isfinite(zr)):
        raise ConfigError("road displacement must be a finite 1-D array of at least 2 samples")
    n_s = len(zr)
    f = np.broadcast_to(np.asarray(force_n, dtype=float), (n_s,)).copy()
    c = np.broadcast_to(np.asarray(plant.cs_nominal if cs is None else cs, dtype=float), (n_s,)).copy()
    if not np.all(np.isfinite(f)):
        raise ConfigError("absorber force must be finite")
    if not (np.all(np.isfinite(c)) and np.all(c >= 0)):
        raise ConfigError("damping cs must be finite and >= 0")
    dt = plant.dt_s
    dz = np.diff(zr)
    vr = np.append(dz / dt, dz[-1] / dt)
    u = np.column_stack([zr, vr, f, np.ones(n_s)])
    nx = 2 * plant._n
    x = np.empty((n_s, nx))
    regime = np.zeros(n_s, dtype=np.int8)
    plant.reset(zr[0])
    x[0] = plant.x
    # Block boundaries where the damping changes.
    change = np.flatnonzero(np.diff(c[:-1]) != 0) + 1
    seg_ends = np.append(change, n_s - 1)
    k, block, engagements = 0, 512, 0
    reg = 0
    seg = 0
    while k < n_s - 1:
        while seg_ends[seg] <= k:
            seg += 1
        end = min(k + block, seg_ends[seg])
        sys = plant.system(reg, float(c[k]))
        xs = _propagate_block(sys, x[k], u[k:end], dz[k:end])
        if plant.end_stops:
            d = xs @ plant._d_row
            new = np.where(d > plant.stroke_m, 1, np.where(d < -plant.stroke_m, -1, 0))
            bad = np.flatnonzero(new != reg)
            if bad.size:
                # The regime changes within step k+j: redo it switching where it changes.
                j = int(bad[0])
                x[k + 1:k + j + 1] = xs[:j]
                regime[k + 1:k + j + 1] = reg
                x[k + j + 1], reg, entered = plant.contact_step(x[k + j], u[k + j], reg, float(c[k]), xs[j])
                engagements += entered
                regime[k + j + 1] = reg
                k = k + j + 1
                block = max(64, 2 * (j + 1))
                continue
        x[k + 1:end + 1] = xs
        regime[k + 1:end + 1] = reg
        k = end
        block = min(block * 2, 1 << 16)
    # Outputs per (regime, cs) group.
    y = np.empty((n_s, len(plant.outputs)))
    c_values, c_index = np.unique(c, return_inverse=True)
    group = c_index.ravel() * 3 + (regime + 1)
    order = np.argsort(group, kind="stable")
    cuts = np.flatnonzero(np.diff(group[order])) + 1
    for idx in np.split(order, cuts):
        g = int(group[idx[0]])
        sys = plant.system(g % 3 - 1, float(c_values[g // 3]))
        y[idx] = x[idx] @ sys.C.T + u[idx] @ sys.D.T
    channels: dict[str, np.ndarray] = {name: y[:, i] for i, name in enumerate(plant.outputs)}
    n = plant._n
    for i, node in enumerate(plant.net.nodes):
        channels[f"z_{node}"] = x[:, i]
        channels[f"v_{node}"] = x[:, n + i]
    channels["zr"] = zr
    channels["vr"] = vr
    channels["contact"] = regime
    plant.x = x[-1].copy()
    plant.zr = float(zr[-1])
    plant.regime = int(regime[-1])
    t = np.arange(n_s) * dt
    return SimulationResult(t, channels, plant.net.name, dt, engagements)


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
