"""The bench's test procedures, as on the real rig (PHYSICS.md "Bench protocols"), registered by name.

Each procedure is one module of this package holding one subclass of
:class:`~bench.procedures.base.Procedure`: its parameters, its drive, its analysis, its
``results.json`` fields and its report section. The names are the ``protocol`` values of a
campaign file and of a recording. Adding a procedure is one new module and its row in
:data:`REGISTRY`, as python-can registers its interfaces (``can.interfaces.BACKENDS``).
"""

from __future__ import annotations

import functools
import importlib
import types
from collections.abc import Mapping

from bench.procedures.base import Procedure
from protocols.errors import ConfigError

#: Procedure name -> (module, class), in the order ``sbds-bench list`` and the report show them.
REGISTRY: Mapping[str, tuple[str, str]] = types.MappingProxyType({
    "sbds_characterisation": ("bench.procedures.sbds_characterisation", "SbdsCharacterisation"),
    "force_displacement": ("bench.procedures.force_displacement", "ForceDisplacement"),
    "frequency_point": ("bench.procedures.frequency_point", "FrequencyPoint"),
    "random_road": ("bench.procedures.random_road", "RandomRoad"),
    "duty_sweep": ("bench.procedures.duty_sweep", "DutySweep"),
    "replay": ("bench.procedures.replay", "Replay"),
})

#: Procedure names, in registry order.
PROCEDURE_NAMES: tuple[str, ...] = tuple(REGISTRY)


@functools.cache
def _load(name: str) -> type[Procedure]:
    module, attr = REGISTRY[name]
    cls = getattr(importlib.import_module(module), attr)
    if not (isinstance(cls, type) and issubclass(cls, Procedure) and cls.name == name):
        raise TypeError(f"{module}.{attr} is not the Procedure registered as {name!r}")
    return cls


def procedure_class(name: str) -> type[Procedure]:
    """The procedure registered as ``name``.

    Raises
    ------
    ConfigError
        Unknown name (the message lists the allowed ones).
    """
    if not isinstance(name, str) or name not in REGISTRY:
        raise ConfigError(f"unknown protocol {name!r}; allowed: {', '.join(PROCEDURE_NAMES)}", key="protocol")
    return _load(name)


def procedure_classes() -> tuple[type[Procedure], ...]:
    """Every registered procedure, in registry order."""
    return tuple(_load(name) for name in PROCEDURE_NAMES)


__all__ = ["PROCEDURE_NAMES", "REGISTRY", "procedure_class", "procedure_classes"]
