"""The controller's own model of the plant: a linear state space of one road-wheel station.

What a model-based law and the state observer are designed on. The values are the
controller's belief (``plant_model.toml``, derived from the firmware's nominal
suspension; a test checks they agree); the firmware's plant, end stops included, is the
truth they are tested against. The controller never imports ``firmware_sim``: this is
its own small network, written for the two suspensions it can be fitted to.

The state is relative to the road, so a stationary road velocity gives a stationary
state (the absolute road height never enters):

- with the SBDS (PHYSICS.md configuration 1: ks between s and u, the absorber between s
  and the SBDS node h, kh and ch between h and u): ``x = [zs - zu, zu - zr, zh - zu, vs,
  vu, vh]``;
- without it (the original suspension, absorber between s and u): ``x = [zs - zu,
  zu - zr, vs, vu]``.

Inputs: the absorber's damper force ``F`` (``Fc`` convention: ``-F`` on the upper node,
``+F`` on the lower one, so ``F = c * v_abs`` dissipates) and the road velocity ``vr``.
The inerter ``mr`` between the absorber's ends is part of the plant: its force passes
whatever damping is asked for. Past ``+-Mh`` the SBDS meets its end stops (a stiff
spring ``stop_k`` and damper ``stop_c``, as the firmware models them): one linear model
per contact regime, the stop's preload an affine input, so the observer can follow the
plant through a contact.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt
import scipy.linalg

from protocols.errors import ConfigError
from runtime.config import Quantity, load_parsed, parse_quantities
from runtime.plant_params import GRAVITY_MPS2, SHARED_PLANT_SPECS

__all__ = [
    "GRAVITY_MPS2",
    "OUTPUTS",
    "LinearPlant",
    "OutputRow",
    "PlantModel",
    "default_plant_model_path",
    "load_plant_model",
]

FloatArray = npt.NDArray[np.float64]

#: Outputs every :class:`LinearPlant` has, as rows ``y = C x + D_force F + D_road vr``.
OUTPUTS = ("sprung_acc", "dynamic_load", "deflection", "sbds_deformation", "absorber_stroke",
           "absorber_velocity", "sprung_velocity", "wheel_velocity", "sbds_rate")


class OutputRow(NamedTuple):
    """One output ``y = state . x + force F + road vr + const`` of a :class:`LinearPlant`."""

    state: FloatArray
    force: float
    road: float
    const: float


@dataclasses.dataclass(frozen=True)
class LinearPlant:
    """``dx/dt = A x + b_force F + b_road vr``; outputs ``y = C x + d_force F + d_road vr``.

    Attributes
    ----------
    A : ndarray
        System matrix (n, n).
    b_force, b_road : ndarray
        Input columns of the absorber force [N] and the road velocity [m/s] (n,).
    C : ndarray
        Output rows (len(OUTPUTS), n), in :data:`OUTPUTS` order.
    d_force, d_road : ndarray
        Feedthrough of the force and the road velocity into the outputs.
    d_const : ndarray
        Feedthrough of the constant input into the outputs.
    b_const : ndarray
        Constant input of the regime (an end stop's preload; zero when free) (n,).
    states : tuple of str
        State names.
    inverse_mass : ndarray
        Node accelerations per unit node force (the inerter couples the absorber's ends),
        nodes in the order of the velocity states.
    sbds : bool
        Whether the SBDS is fitted.
    c_base_n_s_per_m : float
        Damping folded into ``A`` (the force input comes on top of ``c_base * v_abs``).
    """

    A: FloatArray
    b_force: FloatArray
    b_road: FloatArray
    C: FloatArray
    d_force: FloatArray
    d_road: FloatArray
    states: tuple[str, ...]
    inverse_mass: FloatArray
    sbds: bool
    b_const: FloatArray
    d_const: FloatArray
    regime: int = 0
    c_base_n_s_per_m: float = 0.0

    def row(self, output: str) -> OutputRow:
        """How ``output`` depends on the state and the inputs.

        Raises
        ------
        KeyError
            Unknown output (the message lists the allowed ones).
        """
        try:
            i = OUTPUTS.index(output)
        except ValueError:
            raise KeyError(f"unknown output {output!r}; allowed: {', '.join(OUTPUTS)}") from None
        return OutputRow(self.C[i], float(self.d_force[i]), float(self.d_road[i]), float(self.d_const[i]))

    def zoh(self, dt_s: float) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Zero-order-hold discretisation over ``dt_s``, every input held over the step.

        Returns
        -------
        Ad : ndarray
            ``exp(A dt)``.
        bd_force, bd_road, bd_const : ndarray
            What a unit force, a unit road velocity and the regime's constant input add
            over one step.

        Raises
        ------
        ValueError
            ``dt_s`` not finite and positive.
        """
        if not (np.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"step {dt_s!r} s; allowed: finite and > 0")
        n = self.A.shape[0]
        big = np.zeros((n + 3, n + 3))
        big[:n, :n] = self.A * dt_s
        big[:n, n] = self.b_force * dt_s
        big[:n, n + 1] = self.b_road * dt_s
        big[:n, n + 2] = self.b_const * dt_s
        e = scipy.linalg.expm(big)
        return e[:n, :n], e[:n, n], e[:n, n + 1], e[:n, n + 2]

    def discretise(self, dt_s: float) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Zero-order-hold discretisation over ``dt_s`` with a white road velocity.

        Returns
        -------
        Ad : ndarray
            ``exp(A dt)``.
        bd_force : ndarray
            Force column with the force held over the step.
        bd_const : ndarray
            What the regime's constant input adds over one step.
        Qd : ndarray
            State covariance one step of a unit-intensity white road velocity adds
            (Van Loan), for the observer's process noise.

        Raises
        ------
        ValueError
            ``dt_s`` not finite and positive.
        """
        ad, bd, _, bc = self.zoh(dt_s)
        n = self.A.shape[0]
        g = self.b_road.reshape(-1, 1)
        van = np.zeros((2 * n, 2 * n))
        van[:n, :n] = -self.A * dt_s
        van[:n, n:] = (g @ g.T) * dt_s
        van[n:, n:] = self.A.T * dt_s
        ev = scipy.linalg.expm(van)
        qd = ev[n:, n:].T @ ev[:n, n:]
        return ad, bd, bc, 0.5 * (qd + qd.T)


@dataclasses.dataclass(frozen=True)
class PlantModel:
    """The controller's belief of one road-wheel station (keys and units as in
    ``runtime.plant_params.SHARED_PLANT_SPECS``).

    Attributes
    ----------
    ms, mu, mr, mh : float
        Sprung, unsprung, inertial (absorber inertance) and SBDS node mass [kg].
    ks, ku, kh : float
        Torsion bar, wheel/track and SBDS stiffness [N/m].
    cu, ch : float
        Wheel/track and SBDS damping [N*s/m].
    Mh : float
        SBDS stroke each way before its end stops [m].
    stop_k, stop_c : float
        End-stop contact stiffness [N/m] and damping [N*s/m] past ``+-Mh``.
    provenance : mapping
        For every field, its :class:`~runtime.config.Quantity`.
    """

    ms: float
    mu: float
    mr: float
    ks: float
    ku: float
    cu: float
    kh: float
    ch: float
    mh: float
    Mh: float
    stop_k: float
    stop_c: float
    provenance: Mapping[str, Quantity] = dataclasses.field(default_factory=dict, compare=False, repr=False)

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], *, file: str | None = None,
                     text: str | None = None) -> PlantModel:
        """Build from ``key -> number | Quantity | {value, unit, source, note}``.

        Raises
        ------
        ConfigError
            Unknown or missing key, wrong unit or source, NaN or out-of-range value.
        """
        data = {k: dataclasses.asdict(v) if isinstance(v, Quantity) else v for k, v in values.items()}
        q = parse_quantities(data, SHARED_PLANT_SPECS, file=file, text=text)
        return cls(**{k: v.value for k, v in q.items()}, provenance=q)

    def weight_n(self, sbds: bool) -> float:
        """Static wheel load the relative dynamic load is divided by [N] (mh only with the SBDS)."""
        return (self.ms + self.mu + (self.mh if sbds else 0.0)) * GRAVITY_MPS2

    def linear(self, *, sbds: bool = True, c_base_n_s_per_m: float = 0.0, regime: int = 0) -> LinearPlant:
        """The linear state space of the suspension (module docstring).

        Parameters
        ----------
        sbds : bool
            SBDS fitted (configuration 1) or not (the original suspension).
        c_base_n_s_per_m : float
            Damping folded into the plant (0: the force input is the whole damper force).
        regime : {0, 1, -1}
            SBDS free, against its upper stop (deformation above ``Mh``) or its lower one.

        Returns
        -------
        LinearPlant

        Raises
        ------
        ConfigError
            A negative or non-finite base damping; a contact regime without the SBDS or
            other than -1, 0, 1.
        """
        c = float(c_base_n_s_per_m)
        if not (np.isfinite(c) and c >= 0.0):
            raise ConfigError(f"base damping {c_base_n_s_per_m!r} N*s/m; allowed: finite, >= 0",
                              key="c_base_n_s_per_m")
        if regime not in (-1, 0, 1) or (regime and not sbds):
            raise ConfigError(f"regime {regime!r}; allowed: 0, and -1 or 1 with the SBDS", key="regime")
        k_stop, c_stop = (self.stop_k, self.stop_c) if regime else (0.0, 0.0)
        # Generalised coordinates q (relative displacements) and node velocities v: the
        # node accelerations solve M a = f(q, v, F, vr); f is linear, written as matrices.
        if sbds:
            nodes, states = ("s", "u", "h"), ("zs-zu", "zu-zr", "zh-zu", "vs", "vu", "vh")
            mass = np.array([[self.ms + self.mr, 0.0, -self.mr],
                             [0.0, self.mu, 0.0],
                             [-self.mr, 0.0, self.mh + self.mr]])
            # f = Kq q + Cv v + fF F + fr vr, q = [zs-zu, zu-zr, zh-zu]
            kh, ch = self.kh + k_stop, self.ch + c_stop
            kq = np.array([[-self.ks, 0.0, 0.0],
                           [self.ks, -self.ku, kh],
                           [0.0, 0.0, -kh]])
            cv = np.array([[-c, 0.0, c],
                           [0.0, -self.cu - ch, ch],
                           [c, ch, -ch - c]])
            f_force = np.array([-1.0, 0.0, 1.0])
            f_road = np.array([0.0, self.cu, 0.0])
            # The stop pushes on (zh - zu) - regime Mh: its constant part, on h and on u.
            f_const = regime * k_stop * self.Mh * np.array([0.0, -1.0, 1.0])
            # dq/dt = Tv v - e_zr vr
            tv = np.array([[1.0, -1.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 1.0]])
        else:
            nodes, states = ("s", "u"), ("zs-zu", "zu-zr", "vs", "vu")
            mass = np.array([[self.ms + self.mr, -self.mr], [-self.mr, self.mu + self.mr]])
            kq = np.array([[-self.ks, 0.0], [self.ks, -self.ku]])
            cv = np.array([[-c, c], [c, -self.cu - c]])
            f_force = np.array([-1.0, 1.0])
            f_road = np.array([0.0, self.cu])
            f_const = np.zeros(2)
            tv = np.array([[1.0, -1.0], [0.0, 1.0]])
        m = len(nodes)
        minv = np.linalg.inv(mass)
        a = np.zeros((2 * m, 2 * m))
        a[:m, m:] = tv
        a[m:, :m] = minv @ kq
        a[m:, m:] = minv @ cv
        b_force = np.concatenate([np.zeros(m), minv @ f_force])
        e_zr = np.zeros(m)
        e_zr[1] = 1.0
        b_road = np.concatenate([-e_zr, minv @ f_road])
        b_const = np.concatenate([np.zeros(m), minv @ f_const])
        lower = 2 if sbds else 1  # the absorber's lower node: h with the SBDS, else u
        s, u = 0, 1
        rows, d_f, d_r, d_c = [], [], [], []

        def add(c_row: FloatArray, df: float = 0.0, dr: float = 0.0, dc: float = 0.0) -> None:
            rows.append(c_row)
            d_f.append(df)
            d_r.append(dr)
            d_c.append(dc)

        def unit(i: int) -> FloatArray:
            r = np.zeros(2 * m)
            r[i] = 1.0
            return r

        weight = self.weight_n(sbds)
        add(a[m + s], float(b_force[m + s]), float(b_road[m + s]), float(b_const[m + s]))  # sprung_acc
        add((self.ku * unit(1) + self.cu * unit(m + u)) / weight, 0.0, -self.cu / weight)  # dynamic_load
        add(unit(0))                                                              # deflection
        add(unit(2) if sbds else np.zeros(2 * m))                                 # sbds_deformation
        add(unit(0) - unit(2) if sbds else unit(0))                               # absorber_stroke
        add(unit(m + s) - unit(m + lower))                                        # absorber_velocity
        add(unit(m + s))                                                          # sprung_velocity
        add(unit(m + u))                                                          # wheel_velocity
        add(unit(m + 2) - unit(m + u) if sbds else np.zeros(2 * m))               # sbds_rate
        return LinearPlant(a, b_force, b_road, np.array(rows), np.array(d_f), np.array(d_r), states, minv, sbds,
                           b_const, np.array(d_c), regime, c)


def default_plant_model_path() -> Path:
    """Path of the controller's shipped plant model."""
    return Path(__file__).with_name("plant_model.toml")


def load_plant_model(path: str | Path | None = None) -> PlantModel:
    """Load the controller's plant model (the shipped file when None).

    Raises
    ------
    ConfigError
        Missing file, TOML syntax error, or any invalid value (one line naming the key).
    """
    return load_parsed(path, default_plant_model_path(), PlantModel.from_mapping)
