"""One mechanical network builder for every suspension configuration.

A network is nodes (free ones with masses, plus the prescribed road node ``r``) joined by
two-terminal elements: springs, dampers and inerters. The same description yields

- the complex dynamic stiffness ``Z(w) = -w^2 M + j w C + K`` for the frequency domain
  (inerters enter like masses between two nodes), and
- the second-order matrices for the state-space model of the time domain.

Outputs (PHYSICS.md "Outputs") are linear combinations of node displacements, velocities
and accelerations, so one definition serves both domains.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping, Sequence
from typing import Literal

import numpy as np

from firmware_sim.physics.parameters import SuspensionParameters
from protocols.errors import ConfigError
from runtime.plant_params import GRAVITY_MPS2

ROAD = "r"
#: The fixed frame of the rig (a node held at zero displacement), e.g. a fixed sprung mass.
GROUND = "g"
ElementKind = Literal["spring", "damper", "inerter"]
Configuration = Literal["ideal", "original", "sbds", "sbds2"]

#: Configurations the builder knows (PHYSICS.md "Three suspensions to compare").
CONFIGURATIONS: tuple[str, ...] = ("ideal", "original", "sbds", "sbds2")

#: Outputs every configuration provides; SBDS deformation only where an SBDS is fitted.
OUTPUTS: tuple[str, ...] = ("sprung_acc", "dynamic_load", "deflection", "inertial_acc",
                            "inertial_force", "absorber_force", "sbds_deformation")
OUTPUT_UNITS: dict[str, str] = {
    "sprung_acc": "m/s^2", "dynamic_load": "-", "deflection": "m", "inertial_acc": "m/s^2",
    "inertial_force": "N", "absorber_force": "N", "sbds_deformation": "m",
}


@dataclasses.dataclass(frozen=True)
class Element:
    """A two-terminal element between nodes ``a`` and ``b``.

    The force it exerts on ``a`` is ``-value * (x_a - x_b)`` with x the displacement
    (spring), velocity (damper) or acceleration (inerter).
    """

    kind: ElementKind
    name: str
    a: str
    b: str
    value: float


@dataclasses.dataclass(frozen=True)
class Term:
    """``coeff * value(scale_by) * d^order x_node / dt^order``; the road node is allowed.

    ``scale_by`` names an element whose current value multiplies the term (absent
    element: 0), so outputs such as the absorber force follow a changed ``cs``.
    """

    node: str
    order: int
    coeff: float
    scale_by: str | None = None


@dataclasses.dataclass(frozen=True)
class Network:
    """A suspension as nodes and elements, plus its named outputs.

    Attributes
    ----------
    name : str
        Configuration name.
    nodes : tuple of str
        Free nodes, in state order.
    masses : mapping
        Node masses [kg].
    elements : tuple of Element
    outputs : mapping
        Output name -> list of terms (see :class:`Term`).
    absorber : tuple of str
        The nodes (upper, lower) the absorber (damper ``cs`` + inerter ``mr``) acts between;
        an external absorber force enters between them.
    sbds : tuple of str or None
        The nodes (upper ``h``, lower) of the SBDS whose end stops engage past +-Mh.
    """

    name: str
    nodes: tuple[str, ...]
    masses: Mapping[str, float]
    elements: tuple[Element, ...]
    outputs: Mapping[str, tuple[Term, ...]]
    absorber: tuple[str, str]
    sbds: tuple[str, str] | None = None

    def __post_init__(self) -> None:
        known = set(self.nodes) | {ROAD, GROUND}
        for e in self.elements:
            for n in (e.a, e.b):
                if n not in known:
                    raise ConfigError(f"element {e.name!r} joins unknown node {n!r}; nodes: {sorted(known)}")
            if not np.isfinite(e.value) or e.value < 0:
                raise ConfigError(f"element {e.name!r} has value {e.value}; allowed: finite, >= 0")
        for n in self.nodes:
            if not self.masses.get(n, 0.0) > 0:
                raise ConfigError(f"node {n!r} needs a positive mass, got {self.masses.get(n)}")

    def with_element(self, name: str, value: float) -> Network:
        """Copy with the value of element ``name`` replaced (e.g. a new damping ``cs``)."""
        if name not in {e.name for e in self.elements}:
            raise ConfigError(f"unknown element {name!r}; elements: {[e.name for e in self.elements]}")
        elems = tuple(dataclasses.replace(e, value=value) if e.name == name else e for e in self.elements)
        return dataclasses.replace(self, elements=elems)

    def extended(self, extra: Iterable[Element]) -> Network:
        """Copy with ``extra`` elements added (end-stop contact springs, for example)."""
        return dataclasses.replace(self, elements=self.elements + tuple(extra))

    def element_value(self, name: str) -> float:
        """Value of element ``name``; 0.0 where the network has no such element."""
        return next((e.value for e in self.elements if e.name == name), 0.0)

    def term_coefficient(self, term: Term) -> float:
        """The numeric coefficient of ``term`` in this network."""
        return term.coeff * (self.element_value(term.scale_by) if term.scale_by else 1.0)

    # -- matrices ---------------------------------------------------------------------------
    def matrices(self) -> dict[str, np.ndarray]:
        """Mass, damping and stiffness matrices over free nodes + road (last index).

        Returns
        -------
        dict
            ``M``, ``C``, ``K``: (n+1, n+1) arrays, the road node last.
        """
        index = {n: i for i, n in enumerate(self.nodes)}
        index[ROAD] = len(self.nodes)
        size = len(index)
        mats = {"M": np.zeros((size, size)), "C": np.zeros((size, size)), "K": np.zeros((size, size))}
        for n in self.nodes:
            mats["M"][index[n], index[n]] += self.masses[n]
        target = {"inerter": "M", "damper": "C", "spring": "K"}
        for e in self.elements:
            m = mats[target[e.kind]]
            # The ground node is held at zero: only the other end's diagonal term remains.
            i, j = index.get(e.a), index.get(e.b)
            if i is not None:
                m[i, i] += e.value
            if j is not None:
                m[j, j] += e.value
            if i is not None and j is not None:
                m[i, j] -= e.value
                m[j, i] -= e.value
        return mats

    def pair_vector(self, a: str, b: str) -> np.ndarray:
        """Generalised force vector over free nodes of a unit force pushing ``a`` and ``b`` apart
        (``-1`` on ``a``, ``+1`` on ``b`` for a force resisting compression of a toward b)."""
        v = np.zeros(len(self.nodes))
        if a in self.nodes:
            v[self.nodes.index(a)] -= 1.0
        if b in self.nodes:
            v[self.nodes.index(b)] += 1.0
        return v


# -- builders -------------------------------------------------------------------------------


def _outputs(p: SuspensionParameters, upper: str, lower: str, *, mh_in_load: float,
             sbds: tuple[str, str] | None) -> dict[str, tuple[Term, ...]]:
    weight = (p.ms + p.mu + mh_in_load) * GRAVITY_MPS2
    out: dict[str, tuple[Term, ...]] = {
        "sprung_acc": (Term("s", 2, 1.0),),
        "dynamic_load": (Term("u", 0, p.ku / weight), Term(ROAD, 0, -p.ku / weight),
                         Term("u", 1, p.cu / weight), Term(ROAD, 1, -p.cu / weight)),
        "deflection": (Term("s", 0, 1.0), Term("u", 0, -1.0)),
        "inertial_acc": (Term(upper, 2, 1.0), Term(lower, 2, -1.0)),
        "inertial_force": (Term(upper, 2, 1.0, "mr"), Term(lower, 2, -1.0, "mr")),
        "absorber_force": (Term(upper, 1, 1.0, "cs"), Term(lower, 1, -1.0, "cs"),
                           Term(upper, 2, 1.0, "mr"), Term(lower, 2, -1.0, "mr")),
    }
    if sbds is not None:
        out["sbds_deformation"] = (Term(sbds[0], 0, 1.0), Term(sbds[1], 0, -1.0))
    return out


def build_network(params: SuspensionParameters, configuration: str, *, sprung_fixed: bool = False,
                  torsion_bar: bool = True) -> Network:
    """Build the network of one suspension configuration.

    Parameters
    ----------
    params : SuspensionParameters
    configuration : {'ideal', 'original', 'sbds', 'sbds2'}
        ``ideal``: no inertial mass, no SBDS; ``original``: absorber with inertial mass
        between s and u; ``sbds``: configuration 1 (absorber between s and h, SBDS between
        h and u, ks between s and u); ``sbds2``: configuration 2 (ks and absorber between s
        and h, SBDS between h and u).
    sprung_fixed : bool
        Rig set-up with the sprung mass clamped to the frame (node s becomes the fixed
        ground; outputs of s read zero).
    torsion_bar : bool
        False: torsion bar disconnected (no ks).

    Returns
    -------
    Network

    Raises
    ------
    ConfigError
        Unknown configuration.
    """
    p = params
    wheel = [Element("spring", "ku", "u", ROAD, p.ku), Element("damper", "cu", "u", ROAD, p.cu)]
    if configuration in ("ideal", "original"):
        mr = 0.0 if configuration == "ideal" else p.mr
        elems = [Element("spring", "ks", "s", "u", p.ks), Element("damper", "cs", "s", "u", p.cs)]
        if mr > 0:
            elems.append(Element("inerter", "mr", "s", "u", mr))
        net = Network(configuration, ("s", "u"), {"s": p.ms, "u": p.mu}, tuple(elems + wheel),
                      _outputs(p, "s", "u", mh_in_load=0.0, sbds=None), ("s", "u"))
        return _rig_variant(net, sprung_fixed, torsion_bar)
    if configuration in ("sbds", "sbds2"):
        ks_lower = "u" if configuration == "sbds" else "h"
        elems = [Element("spring", "ks", "s", ks_lower, p.ks),
                 Element("damper", "cs", "s", "h", p.cs),
                 Element("spring", "kh", "h", "u", p.kh),
                 Element("damper", "ch", "h", "u", p.ch)]
        if p.mr > 0:
            elems.append(Element("inerter", "mr", "s", "h", p.mr))
        net = Network(configuration, ("s", "u", "h"), {"s": p.ms, "u": p.mu, "h": p.mh},
                      tuple(elems + wheel),
                      _outputs(p, "s", "h", mh_in_load=p.mh, sbds=("h", "u")),
                      ("s", "h"), sbds=("h", "u"))
        return _rig_variant(net, sprung_fixed, torsion_bar)
    raise ConfigError(f"unknown configuration {configuration!r}; allowed: {', '.join(CONFIGURATIONS)}")


def _rig_variant(net: Network, sprung_fixed: bool, torsion_bar: bool) -> Network:
    if torsion_bar and not sprung_fixed:
        return net
    elems = tuple(e for e in net.elements if torsion_bar or e.name != "ks")
    if not sprung_fixed:
        return dataclasses.replace(net, elements=elems)
    ren = {"s": GROUND}
    elems = tuple(dataclasses.replace(e, a=ren.get(e.a, e.a), b=ren.get(e.b, e.b)) for e in elems)
    outputs = {k: tuple(t for t in terms if t.node != "s") for k, terms in net.outputs.items()}
    nodes = tuple(n for n in net.nodes if n != "s")
    masses = {n: m for n, m in net.masses.items() if n != "s"}
    absorber = tuple(ren.get(n, n) for n in net.absorber)
    return dataclasses.replace(net, name=f"{net.name}-fixed", nodes=nodes, masses=masses, elements=elems,
                               outputs=outputs, absorber=absorber)  # type: ignore[arg-type]


def build_networks(params: SuspensionParameters, configurations: Sequence[str] = ("ideal", "original", "sbds")
                   ) -> dict[str, Network]:
    """Build several configurations at once (name -> Network)."""
    return {c: build_network(params, c) for c in configurations}
