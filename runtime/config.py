"""The one config loader: TOML in, typed and validated dataclasses out.

Precedence where a tool merges sources: flags > environment > file > defaults.
Unknown keys are rejected; every error names the file, the line (when it can be
found) and the dotted key, and says what is allowed.
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from protocols.errors import ConfigError

T = TypeVar("T")


def bounded(default: Any = dataclasses.MISSING, *, lo: float | None = None, hi: float | None = None,
            lo_open: bool = False, choices: tuple[Any, ...] | None = None, unit: str = "",
            doc: str = "", **kwargs: Any) -> Any:
    """A dataclass field with validation metadata.

    Parameters
    ----------
    default : Any
        Default value (omit for a required field).
    lo, hi : float, optional
        Allowed range (inclusive; ``lo_open`` makes the lower bound exclusive).
    choices : tuple, optional
        Allowed values.
    unit, doc : str
        Shown in error messages and documentation.
    """
    meta = {"lo": lo, "hi": hi, "lo_open": lo_open, "choices": choices, "unit": unit, "doc": doc}
    if default is dataclasses.MISSING and "default_factory" not in kwargs:
        return dataclasses.field(metadata=meta, **kwargs)
    if "default_factory" in kwargs:
        return dataclasses.field(metadata=meta, **kwargs)
    return dataclasses.field(default=default, metadata=meta, **kwargs)


def load_toml(path: str | Path) -> tuple[dict[str, Any], str]:
    """Read a TOML file.

    Returns
    -------
    data : dict
        The parsed document.
    text : str
        The file's text (for finding the line of a key in error messages).

    Raises
    ------
    ConfigError
        Missing file, unreadable file or TOML syntax error (with its line).
    """
    p = Path(path)
    if not p.is_file():
        raise ConfigError("file not found (expected a TOML file)", file=str(p))
    text = p.read_text(encoding="utf-8", errors="replace")
    try:
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as exc:
        m = re.search(r"line (\d+)", str(exc))
        raise ConfigError(f"TOML syntax error: {exc}", file=str(p),
                          line=int(m.group(1)) if m else None) from exc


_TABLE_HEADER = re.compile(r"^\s*\[(\[)?\s*([A-Za-z0-9_.\"' -]+?)\s*\]\]?\s*(#.*)?$")


class TomlLines:
    """Where keys and tables stand in one TOML text, for error messages that name a line.

    Parameters
    ----------
    text : str or None
        The TOML text (None or empty: every lookup gives None).
    """

    def __init__(self, text: str | None) -> None:
        self.lines = (text or "").splitlines()
        # (table name, occurrence for arrays of tables, first line, last line), 1-based.
        self.tables: list[tuple[str, int, int, int]] = []
        counts: dict[str, int] = {}
        for i, line in enumerate(self.lines, start=1):
            m = _TABLE_HEADER.match(line)
            if m:
                name = m.group(2).replace('"', "").replace("'", "").replace(" ", "")
                occurrence = counts.get(name, 0)
                counts[name] = occurrence + 1
                if self.tables:
                    t = self.tables[-1]
                    self.tables[-1] = (t[0], t[1], t[2], i - 1)
                self.tables.append((name, occurrence, i, len(self.lines)))

    def of(self, key: str) -> int | None:
        """First line naming the last component of dotted ``key`` (as a key or a table); best effort."""
        leaf = key.split(".")[-1].split("[")[0]
        pat = re.compile(rf"^\s*(\[+\s*)?[\"']?{re.escape(leaf)}[\"']?\s*(=|\]|\.)")
        return next((i for i, line in enumerate(self.lines, start=1) if pat.match(line)), None)

    def header(self, table: str, occurrence: int = 0) -> int | None:
        """Line of the header ``[table]`` (or of the ``occurrence``-th ``[[table]]``); None if absent."""
        return next((first for name, occ, first, _ in self.tables if name == table and occ == occurrence), None)

    def in_table(self, table: str, key: str, occurrence: int = 0) -> int | None:
        """Line of ``key`` inside one table: the table's header where the key is not written there,
        :meth:`of` where the table has no header (an inline table, or none)."""
        pat = re.compile(rf"^\s*[\"']?{re.escape(key)}[\"']?\s*=")
        for name, occ, first, last in self.tables:
            if name == table and occ == occurrence:
                return next((i for i in range(first, last + 1) if pat.match(self.lines[i - 1])), first)
        return self.of(key)


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp)).replace("typing.", "")


def _coerce(value: Any, tp: Any, where: str, err: Any) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        last: ConfigError | None = None
        for a in args:
            try:
                return _coerce(value, a, where, err)
            except ConfigError as exc:
                last = exc
        raise last if last else err(f"wrong type {type(value).__name__}")
    if origin is typing.Literal:
        allowed = typing.get_args(tp)
        if value not in allowed:
            raise err(f"{value!r} is not allowed; allowed: {', '.join(map(repr, allowed))}")
        return value
    if origin in (list, tuple):
        if not isinstance(value, list):
            raise err(f"wrong type {type(value).__name__}, expected a list")
        (inner, *_) = typing.get_args(tp) or (Any,)
        items = [_coerce(v, inner, f"{where}[{i}]", err) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise err(f"wrong type {type(value).__name__}, expected a table")
        return err.builder(tp, value, where)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise err(f"wrong type {type(value).__name__}, expected a number")
        if math.isnan(value) or math.isinf(value):
            raise err("must be a finite number")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise err(f"wrong type {type(value).__name__}, expected an integer")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise err(f"wrong type {type(value).__name__}, expected true or false")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise err(f"wrong type {type(value).__name__}, expected a string")
        return value
    if tp is Any:
        return value
    if isinstance(tp, type) and not isinstance(value, tp):
        raise err(f"wrong type {type(value).__name__}, expected {_type_name(tp)}")
    return value


def _check_range(value: Any, meta: Mapping[str, Any], err: Any) -> None:
    if value is None:
        return
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        shown = ('""' if choice == "" else str(choice) for choice in choices)  # "" is a choice too: say so
        raise err(f"{value!r} is not allowed; allowed: {', '.join(shown)}")
    lo, hi, lo_open = meta.get("lo"), meta.get("hi"), meta.get("lo_open")
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        unit = f" {meta.get('unit')}" if meta.get("unit") else ""
        rng = f"{'(' if lo_open else '['}{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]"
        if lo is not None and (value < lo or (lo_open and value == lo)):
            raise err(f"{value}{unit} is out of range; allowed: {rng}{unit}")
        if hi is not None and value > hi:
            raise err(f"{value}{unit} is out of range; allowed: {rng}{unit}")


def from_mapping(cls: type[T], data: Mapping[str, Any], *, file: str | None = None,
                 text: str | None = None, prefix: str = "") -> T:
    """Build dataclass ``cls`` from ``data``, rejecting unknown keys and bad values.

    Parameters
    ----------
    cls : type
        A dataclass; fields may carry :func:`bounded` metadata; nested dataclasses
        become nested tables.
    data : mapping
        Parsed TOML (or any mapping).
    file, text : str, optional
        Source file name and text, for error messages with line numbers.
    prefix : str
        Dotted prefix of ``data`` inside the file.

    Raises
    ------
    ConfigError
        Unknown key, missing key, wrong type or out-of-range value (one line).
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"expected a table, got {type(data).__name__}", file=file, key=prefix or None)
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}  # type: ignore[arg-type]
    for key in data:
        if key not in fields:
            full = f"{prefix}.{key}" if prefix else key
            raise ConfigError(f"unknown key; allowed: {', '.join(sorted(fields))}", file=file,
                              key=full, line=TomlLines(text).of(full))
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        full = f"{prefix}.{name}" if prefix else name

        def err(msg: str, _full: str = full) -> ConfigError:
            return ConfigError(msg, file=file, key=_full, line=TomlLines(text).of(_full))

        err.builder = lambda tp, v, w: from_mapping(tp, v, file=file, text=text, prefix=w)  # type: ignore[attr-defined]
        if name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:  # type: ignore[misc]
                raise err("missing required key")
            continue
        value = _coerce(data[name], hints[name], full, err)
        _check_range(value, f.metadata, err)
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        if exc.file is None:
            exc.file = file
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(str(exc), file=file, key=prefix or None) from exc


def load_dataclass(cls: type[T], path: str | Path, *, section: str | None = None) -> T:
    """Load ``cls`` from TOML file ``path`` (optionally one ``[section]`` of it)."""
    data, text = load_toml(path)
    if section is not None:
        if section not in data:
            raise ConfigError("missing section", file=str(path), key=section)
        data = data[section]
    return from_mapping(cls, data, file=str(path), text=text, prefix=section or "")


# --- parameters with provenance ---------------------------------------------------------

SOURCES = ("paper", "derived", "calibrated", "assumed")


@dataclasses.dataclass(frozen=True)
class Quantity:
    """One parameter value with its unit and provenance.

    Attributes
    ----------
    value : float
        The value in SI units (``unit``).
    unit : str
        SI unit as written in the file.
    source : str
        One of ``paper``, ``derived``, ``calibrated``, ``assumed``.
    note : str
        Where exactly it comes from (figure, formula, script).
    """

    value: float
    unit: str
    source: str
    note: str = ""


@dataclasses.dataclass(frozen=True)
class QuantitySpec:
    """What a parameter file may hold for one key: its unit and allowed range."""

    unit: str
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = True
    doc: str = ""

    def allowed(self) -> str:
        lo = "-inf" if self.lo is None else f"{self.lo:g}"
        hi = "inf" if self.hi is None else f"{self.hi:g}"
        return f"{'(' if self.lo_open else '['}{lo}, {hi}] {self.unit}".strip()


def check_quantity(key: str, value: Any, spec: QuantitySpec, *, file: str | None = None,
                   line: int | None = None) -> float:
    """Validate one numeric value against ``spec``; return it as float.

    Raises
    ------
    ConfigError
        Not a number, NaN/inf, or out of the allowed range.
    """
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"expected a number, got {type(value).__name__}; allowed: {spec.allowed()}",
                          file=file, key=key, line=line)
    v = float(value)
    if not math.isfinite(v):
        raise ConfigError(f"{value} is not a finite number; allowed: {spec.allowed()}", file=file,
                          key=key, line=line)
    below = spec.lo is not None and (v < spec.lo or (spec.lo_open and v == spec.lo))
    above = spec.hi is not None and v > spec.hi
    if below or above:
        raise ConfigError(f"{v:g} is out of range; allowed: {spec.allowed()}", file=file, key=key, line=line)
    return v


def parse_quantities(data: Mapping[str, Any], specs: Mapping[str, QuantitySpec], *,
                     file: str | None = None, text: str | None = None,
                     require_all: bool = True) -> dict[str, Quantity]:
    """Validate a table of ``key = {value, unit, source, note}`` entries.

    Each entry may also be a bare number (then unit is the spec's, source ``assumed``),
    which is how overrides on the command line or in a campaign are given.

    Raises
    ------
    ConfigError
        Unknown or missing key, wrong unit, unknown source, NaN or out-of-range value.
    """
    out: dict[str, Quantity] = {}
    lines = TomlLines(text)
    for key, entry in data.items():
        line = lines.of(key)
        if key not in specs:
            raise ConfigError(f"unknown parameter; allowed: {', '.join(specs)}", file=file, key=key, line=line)
        spec = specs[key]
        if isinstance(entry, Mapping):
            extra = set(entry) - {"value", "unit", "source", "note"}
            if extra:
                raise ConfigError(f"unknown field {sorted(extra)[0]!r}; allowed: value, unit, source, note",
                                  file=file, key=key, line=line)
            if "value" not in entry:
                raise ConfigError("missing field 'value'", file=file, key=key, line=line)
            unit = entry.get("unit", spec.unit)
            if unit != spec.unit:
                raise ConfigError(f"unit {unit!r} is not allowed; allowed: {spec.unit!r} (SI)", file=file,
                                  key=key, line=line)
            source = entry.get("source", "assumed")
            if source not in SOURCES:
                raise ConfigError(f"source {source!r} is not allowed; allowed: {', '.join(SOURCES)}",
                                  file=file, key=key, line=line)
            value = check_quantity(key, entry["value"], spec, file=file, line=line)
            out[key] = Quantity(value, unit, source, str(entry.get("note", "")))
        else:
            out[key] = Quantity(check_quantity(key, entry, spec, file=file, line=line), spec.unit, "assumed",
                                "given as a bare number")
    if require_all:
        missing = [k for k in specs if k not in out]
        if missing:
            raise ConfigError(f"missing parameter(s): {', '.join(missing)}", file=file, key=missing[0])
    return out


def load_quantities(path: str | Path, specs: Mapping[str, QuantitySpec]) -> dict[str, Quantity]:
    """Load and validate a parameter TOML file (see :func:`parse_quantities`)."""
    data, text = load_toml(path)
    return parse_quantities(data, specs, file=str(path), text=text)


def dump_quantities(quantities: Mapping[str, Quantity], header: str = "") -> str:
    """Render quantities as the TOML that :func:`load_quantities` reads back."""
    lines = [f"# {h}" for h in header.splitlines()] + ([""] if header else [])
    for key, q in quantities.items():
        note = q.note.replace("\\", "\\\\").replace('"', '\\"')
        lines.append(f"[{key}]")
        lines.append(f"value = {q.value!r}")
        lines.append(f'unit = "{q.unit}"')
        lines.append(f'source = "{q.source}"')
        if note:
            lines.append(f'note = "{note}"')
        lines.append("")
    return "\n".join(lines)


def load_parsed(path: str | Path | None, default_path: Path, parse: Any) -> Any:
    """Read TOML ``path`` (``default_path`` when None) and hand it to ``parse(data, file=, text=)``.

    The one reading path of every parameter file (suspension, datasheet, actuator model).

    Raises
    ------
    ConfigError
        Missing file, TOML syntax error, or whatever ``parse`` rejects.
    """
    p = Path(path) if path is not None else default_path
    data, text = load_toml(p)
    return parse(data, file=str(p), text=text)
