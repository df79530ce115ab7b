"""The SBDS buffer specimen on its own: the parameters of the single-DOF bench test.

The shipped values live in ``buffer.toml`` beside this module, in the format of
``suspension.toml`` (value, unit, source, note per key). The buffer's stiffness and
damping are given in the buffer's own coordinate; ``hb`` converts them to the
suspension coordinate (PHYSICS.md: 386 N/mm * 0.61 = 235 N/mm).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

from runtime.config import Quantity, QuantitySpec, load_parsed, parse_quantities

#: What a buffer parameter file may hold: SI unit and the physically allowed range
#: (wide sanity bounds: positivity, finiteness).
BUFFER_SPECS: dict[str, QuantitySpec] = {
    "kb": QuantitySpec("N/m", 0.0, 1e10, doc="buffer stiffness in its own coordinate"),
    "cb": QuantitySpec("N*s/m", 0.0, 1e7, lo_open=False, doc="buffer damping in its own coordinate"),
    "hb": QuantitySpec("1", 0.0, 10.0, doc="buffer-to-suspension equivalent conversion coefficient"),
    "mb": QuantitySpec("kg", 0.0, 1e3, lo_open=False, doc="moving mass between the exciter and the specimen"),
}


@dataclasses.dataclass(frozen=True)
class BufferSpecimen:
    """The SBDS buffer alone, SI units.

    Attributes
    ----------
    kb : float
        Stiffness in the buffer's coordinate [N/m].
    cb : float
        Damping in the buffer's coordinate [N*s/m].
    hb : float
        Conversion coefficient to the suspension coordinate [-].
    mb : float
        Moving plate mass weighed by the exciter's load cell [kg].
    provenance : mapping
        For every field, its :class:`~runtime.config.Quantity` (unit, source, note).
    """

    kb: float
    cb: float
    hb: float
    mb: float
    provenance: Mapping[str, Quantity] = dataclasses.field(default_factory=dict, compare=False, repr=False)

    @property
    def k_suspension_n_per_m(self) -> float:
        """Stiffness at the suspension coordinate, ``hb * kb`` [N/m]."""
        return self.hb * self.kb

    @property
    def c_suspension_ns_per_m(self) -> float:
        """Damping at the suspension coordinate, ``hb * cb`` [N*s/m]."""
        return self.hb * self.cb


def default_buffer_path() -> Path:
    """Path of the shipped buffer parameter file."""
    return Path(str(resources.files("firmware_sim.physics") / "buffer.toml"))


def buffer_from_mapping(data: Mapping[str, Any], *, file: str | None = None,
                        text: str | None = None) -> BufferSpecimen:
    """Validate a buffer parameter table (see ``buffer.toml``) into a BufferSpecimen.

    Raises
    ------
    ConfigError
        Unknown or missing key, wrong unit or source, NaN or out-of-range value.
    """
    q = parse_quantities(data, BUFFER_SPECS, file=file, text=text)
    return BufferSpecimen(**{k: v.value for k, v in q.items()}, provenance=q)


def load_buffer(path: str | Path | None = None) -> BufferSpecimen:
    """Load the buffer specimen's parameters (the shipped ``buffer.toml`` when None).

    Raises
    ------
    ConfigError
        Missing file, TOML syntax error, unknown or missing key, wrong unit or source,
        NaN or out-of-range value (one line naming the file and key).
    """
    return load_parsed(path, default_buffer_path(), buffer_from_mapping)


__all__ = ["BUFFER_SPECS", "BufferSpecimen", "buffer_from_mapping", "default_buffer_path", "load_buffer"]
