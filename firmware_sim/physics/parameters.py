"""Suspension parameters: typed, validated, with unit and provenance for every value.

The shipped defaults live in ``suspension.toml`` beside this module; each entry says
where it comes from (``paper``, ``derived``, ``calibrated`` or ``assumed``, see
PHYSICS.md). ``sbds-theory calibrate`` rewrites the calibrated entries.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

from protocols.errors import ConfigError
from runtime.config import Quantity, QuantitySpec, dump_quantities, load_parsed, parse_quantities
from runtime.plant_params import SHARED_PLANT_SPECS

#: What a suspension parameter file may hold: SI unit and the physically allowed range.
#: Ranges are wide sanity bounds (positivity, finiteness); calibration bounds are
#: narrower and live in :mod:`firmware_sim.physics.calibration`.
PARAMETER_SPECS: dict[str, QuantitySpec] = {
    **SHARED_PLANT_SPECS,
    "cs": QuantitySpec("N*s/m", 0.0, 1e7, lo_open=False, doc="absorber damping coefficient"),
}

#: The parameters a user reads and sets (``sbds-theory params``); the end-stop contact
#: settings are numerical model choices, kept in the file but not in this list.
PUBLIC_KEYS = ("ms", "mu", "mr", "ks", "cs", "ku", "cu", "kh", "ch", "mh", "Mh")


@dataclasses.dataclass(frozen=True)
class SuspensionParameters:
    """One road-wheel station of the tracked vehicle, SI units.

    Attributes
    ----------
    ms, mu, mr, mh : float
        Sprung mass, unsprung mass, absorber inertance, SBDS node mass [kg].
    ks, ku, kh : float
        Torsion bar, wheel/track and SBDS stiffness [N/m].
    cs, cu, ch : float
        Absorber, wheel/track and SBDS damping [N*s/m].
    Mh : float
        SBDS stroke limit each way [m].
    stop_k, stop_c : float
        End-stop contact stiffness [N/m] and damping [N*s/m] past +-Mh.
    provenance : mapping
        For every field, its :class:`~runtime.config.Quantity` (unit, source, note).
    """

    ms: float
    mu: float
    mr: float
    ks: float
    cs: float
    ku: float
    cu: float
    kh: float
    ch: float
    mh: float
    Mh: float
    stop_k: float
    stop_c: float
    provenance: Mapping[str, Quantity] = dataclasses.field(default_factory=dict, compare=False, repr=False)

    def replace(self, **changes: float) -> SuspensionParameters:
        """Return a copy with ``changes`` applied and validated (provenance ``assumed``).

        Raises
        ------
        ConfigError
            Unknown key, NaN or out-of-range value.
        """
        values = {k: getattr(self, k) for k in PARAMETER_SPECS}
        unknown = [k for k in changes if k not in PARAMETER_SPECS]
        if unknown:
            raise ConfigError(f"unknown parameter; allowed: {', '.join(PARAMETER_SPECS)}", key=unknown[0])
        parsed = parse_quantities(changes, PARAMETER_SPECS, require_all=False)
        values.update({k: q.value for k, q in parsed.items()})
        prov = dict(self.provenance)
        prov.update(parsed)
        return SuspensionParameters(**values, provenance=prov)

    def as_quantities(self) -> dict[str, Quantity]:
        """Every parameter as a Quantity (value with unit and provenance)."""
        out = {}
        for key, spec in PARAMETER_SPECS.items():
            q = self.provenance.get(key)
            value = getattr(self, key)
            if q is None or q.value != value:
                q = Quantity(value, spec.unit, q.source if q else "assumed", q.note if q else "")
            out[key] = q
        return out

    @property
    def total_mass_kg(self) -> float:
        """ms + mu + mh, the static wheel load divided by g (SBDS fitted)."""
        return self.ms + self.mu + self.mh


def default_parameters_path() -> Path:
    """Path of the shipped parameter file."""
    return Path(str(resources.files("firmware_sim.physics") / "suspension.toml"))


def parameters_from_mapping(data: Mapping[str, Any], *, file: str | None = None,
                            text: str | None = None) -> SuspensionParameters:
    """Validate a parameter table (see ``suspension.toml``) into SuspensionParameters.

    Raises
    ------
    ConfigError
        Unknown or missing key, wrong unit or source, NaN, non-positive mass or stiffness.
    """
    q = parse_quantities(data, PARAMETER_SPECS, file=file, text=text)
    return SuspensionParameters(**{k: v.value for k, v in q.items()}, provenance=q)


def load_parameters(path: str | Path | None = None) -> SuspensionParameters:
    """Load suspension parameters from a TOML file (the shipped defaults when None).

    Raises
    ------
    ConfigError
        Missing file, TOML syntax error, or any invalid value (one line naming the key).
    """
    return load_parsed(path, default_parameters_path(), parameters_from_mapping)


def write_parameters(params: SuspensionParameters, path: str | Path, header: str = "") -> None:
    """Write ``params`` as TOML that :func:`load_parameters` reads back."""
    Path(path).write_text(dump_quantities(params.as_quantities(), header=header), encoding="utf-8")
