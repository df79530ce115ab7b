"""Campaign files: which bench tests to run, in which configurations, with which defaults.

A campaign is one TOML file::

    [campaign]
    name = "paper"                      # file-name safe: letters, digits, '_', '-', '.'
    description = "..."
    out = "runs/{name}_{timestamp}"     # run directory; fields {name} and {timestamp}

    [campaign.defaults]
    control_law = "fixed"               # a controller law name (controller.laws)
    clock = "lockstep"                  # "lockstep" | "realtime"
    rate_hz = 10000.0                   # DAQ and plant rate [Hz]
    loop_rate_hz = 500.0                # controller loop rate [Hz]
    seed = 0                            # default of every procedure's ``seed``
    # damping_n_s_per_m = 7300.0        # fixed law's damping; left out: the suspension's cs
    # regen = false                     # the controller may regenerate (default: the study's load box)
    # harvest_weight = 0.0              # the law's harvest weight (bounded laws; 0: as designed)
    # preview_s = 0.0                   # the rig's road preview and the law's (lqr, mpc) [s]; 0: none

    [campaign.targets]                  # what the run must show: the report's verdict (optional)
    sprung_acc_change_pct = -5.0        # RMS, SBDS against original, every test run both ways [%]
    key_frequency_error_pct = 10.0      # every key frequency a road finds, against theory [%]
    # law = "lqr"                       # the law the control targets judge ('': the default, mpc: a
                                        # campaign without mpc tests names its law here)
    # law_sprung_acc_change_pct = -15.0 # RMS, law against the fixed damper, every road with SBDS [%]
    # ledger_residual_pct = 0.5         # |energy ledger residual| of every test [%]

    [[test]]
    protocol = "random_road"            # a procedure of bench.procedures.REGISTRY
    road = "E"                          # ... then that procedure's parameters
    speed_kmh = 40.0
    configurations = ["sbds", "original"]   # one test run each (default: the procedure's)
    # name = "..."                      # replaces the procedure name in the test names
    # control_law = "..."               # per-test override of the default
    # gains = {q_load = 1.8}            # the law's parameters for this test (controller --set)

A parameter listed in the procedure's ``sweep_keys`` may be a list (``frequency_hz = [1, 5]``):
one test per value; left out, it takes the procedure's sweep defaults (the paper's points).
Each run gets a unique name, ``<label>_<configuration>`` (``random_road_E40_sbds``).

A ``[test.matrix]`` table expands its test into every combination of its keys' values::

    [test.matrix]
    roads = [{road = "D", speed_kmh = 60.0}, {road = "E", speed_kmh = 40.0}]  # tables: set together
    kh = {factors = [0.5, 0.75, 1.25, 1.5]}   # a suspension parameter: factors of the run's value
    Mh = [0.03, 0.05]                          # ... or its values [SI]
    seed = [1, 2, 3]                           # a procedure parameter: its values
    control_law = ["fixed", "skyhook"]         # and control_law, damping_n_s_per_m, regen, harvest_weight,
                                               # preview_s

A key whose values are tables sets every key of each table together (its own name is only
a label). Test names get a suffix per matrix key that the procedure's label does not show
(``random_road_E40_kh0.5x_sbds``, ``..._seed2_...``, ``..._skyhook_...``, ``..._regen_...``,
``..._harvest0.5_...``, ``..._preview0.3s_...``).

Everything is validated before anything is written: unknown keys, wrong types, unknown
road classes or procedures, negative durations, missing replay files, duplicate test names
and drives the rig cannot play all end in one ConfigError naming the file, the line and
the key (``paper.toml:31: test[4].duration_s: ...``). Relative replay paths are relative to
the campaign file's folder; the ``out`` directory is relative to the working directory.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import itertools
import re
import string
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar

from bench.procedures import PROCEDURE_NAMES, procedure_class, procedure_classes
from bench.procedures.base import DAQ_RATE_HZ, Drive, Procedure
from controller.config import CLOCKS
from controller.laws import LAW_NAMES, MAX_LAW_PREVIEW_S, PREVIEW_LAWS, parse_law
from firmware_sim.physics.parameters import PUBLIC_KEYS, SuspensionParameters, load_parameters
from protocols.errors import ConfigError
from runtime.cli import ArgumentParser, add_debug_argument, run_main
from runtime.config import TomlLines, bounded, from_mapping, load_toml

#: Keys of a ``[[test]]`` table that are not procedure parameters.
TEST_KEYS: tuple[str, ...] = ("protocol", "name", "configurations", "control_law", "damping_n_s_per_m", "regen",
                              "harvest_weight", "preview_s", "gains", "matrix")
#: Keys of a ``[test.matrix]`` besides procedure and suspension parameters.
MATRIX_RUN_KEYS: tuple[str, ...] = ("control_law", "damping_n_s_per_m", "regen", "harvest_weight", "preview_s")

#: Law parameters a test sets with a key of its own, not through ``gains`` (``c`` for the
#: fixed law): the runner and the HIL's session key follow those keys.
DEDICATED_GAINS: Mapping[str, str] = {"c": "damping_n_s_per_m", "harvest_weight": "harvest_weight",
                                      "preview_s": "preview_s"}

#: Fields the ``out`` template may use.
OUT_FIELDS: tuple[str, ...] = ("name", "timestamp")

#: Format of ``{timestamp}`` in run directory names (sorts by time, no ':' for Windows).
TIMESTAMP_FORMAT = "%Y%m%dT%H%M%S"

_SAFE_NAME = re.compile(r"^[A-Za-z0-9_.-]+$")


@dataclasses.dataclass(frozen=True)
class CampaignDefaults:
    """What every test of a campaign runs with unless it says otherwise.

    Attributes
    ----------
    control_law : str
        Controller law (assumed default ``fixed``: the study compares passive suspensions).
    clock : str
        ``lockstep`` (deterministic, CI and campaigns) or ``realtime`` (SYSTEM.md "Two clocks").
    rate_hz : float
        DAQ and plant rate [Hz] (PHYSICS.md: the DH5929N at 10 kHz).
    loop_rate_hz : float
        Controller loop rate [Hz] (SYSTEM.md: default 500 Hz, up to 1 kHz).
    seed : int
        Default of every procedure's ``seed`` (assumed 0).
    damping_n_s_per_m : float, optional
        Damping the ``fixed`` law holds [N*s/m]; None: the suspension parameters' ``cs``
        (the damping the theory assumes).
    regen : bool
        The controller may regenerate (assumed false: the study's load box dissipated
        everything, and its comparisons must not depend on the storage).
    harvest_weight : float
        The law's harvest weight (``controller.laws.BoundedLaw``; 0: the law as designed).
    preview_s : float
        The rig's road preview (``sbds-firmware --preview-s``) and the law's
        (``laws.lqr.preview_s``) [s] (assumed 0: the study's rig has none).
    """

    control_law: str = bounded("fixed", choices=LAW_NAMES, doc="controller law")
    clock: str = bounded("lockstep", choices=CLOCKS, doc="clock mode")
    rate_hz: float = bounded(DAQ_RATE_HZ, lo=1000.0, hi=100_000.0, unit="Hz", doc="DAQ and plant rate")
    loop_rate_hz: float = bounded(500.0, lo=50.0, hi=1000.0, unit="Hz", doc="controller loop rate")
    seed: int = bounded(0, lo=0, hi=2**63 - 1, doc="default seed")
    damping_n_s_per_m: float | None = bounded(None, lo=0.0, hi=1e6, unit="N*s/m", doc="fixed law damping")
    regen: bool = bounded(False, doc="the controller may regenerate")
    harvest_weight: float = bounded(0.0, lo=0.0, hi=1.0, doc="the law's harvest weight")
    preview_s: float = bounded(0.0, lo=0.0, hi=MAX_LAW_PREVIEW_S, unit="s", doc="road preview of the rig and the law")


@dataclasses.dataclass(frozen=True)
class CampaignTargets:
    """What the run must show (``[campaign.targets]``): the report's verdict checks every
    target given here (none given: the report leads with its headline figures alone).

    Attributes
    ----------
    sprung_acc_change_pct, dynamic_load_change_pct, deflection_change_pct : float, optional
        Largest RMS change allowed with against without the SBDS, ``100 (SBDS / original -
        1)``, in every test run both ways [%]; negative: the SBDS must lower the output by at
        least that much.
    key_frequency_error_pct : float, optional
        Largest ``|100 (test / theory - 1)|`` allowed of every key frequency a road test
        finds [%].
    law : str
        The law the control targets judge (default: the controller daemon's default law).
    law_sprung_acc_change_pct, law_dynamic_load_change_pct, law_deflection_change_pct : float, optional
        Largest RMS change allowed of ``law`` against the fixed damper, ``100 (law /
        fixed - 1)``, means over the seeds of every road run with the SBDS and without
        regeneration [%] (issue 13: -15, +5, +5).
    ledger_residual_pct : float, optional
        Largest ``|residual|`` of the energy ledger of every test that has one [%].
    """

    sprung_acc_change_pct: float | None = bounded(None, lo=-100.0, hi=1000.0, unit="%",
                                                  doc="largest sprung acceleration RMS change, SBDS against original")
    dynamic_load_change_pct: float | None = bounded(None, lo=-100.0, hi=1000.0, unit="%",
                                                    doc="largest dynamic load RMS change, SBDS against original")
    deflection_change_pct: float | None = bounded(None, lo=-100.0, hi=1000.0, unit="%",
                                                  doc="largest deflection RMS change, SBDS against original")
    key_frequency_error_pct: float | None = bounded(None, lo=0.0, hi=1000.0, unit="%",
                                                    doc="largest key frequency error against theory")
    law: str = bounded("", choices=("", *LAW_NAMES), doc="the law the control targets judge, each of its settings "
                                                         "(preview, gains) on its own ('': the default)")
    law_sprung_acc_change_pct: float | None = bounded(None, lo=-100.0, hi=1000.0, unit="%",
                                                      doc="largest sprung acceleration RMS change, law against fixed")
    law_dynamic_load_change_pct: float | None = bounded(None, lo=-100.0, hi=1000.0, unit="%",
                                                        doc="largest dynamic load RMS change, law against fixed")
    law_deflection_change_pct: float | None = bounded(None, lo=-100.0, hi=1000.0, unit="%",
                                                      doc="largest deflection RMS change, law against fixed")
    ledger_residual_pct: float | None = bounded(None, lo=0.0, hi=100.0, unit="%",
                                                doc="largest |energy ledger residual| of a test")


@dataclasses.dataclass(frozen=True)
class CampaignHeader:
    """The ``[campaign]`` table.

    Attributes
    ----------
    name : str
        Campaign name (file-name safe).
    description : str
        What the campaign is for.
    out : str
        Run directory template with ``{name}`` and ``{timestamp}``.
    defaults : CampaignDefaults
    targets : CampaignTargets
    """

    name: str = bounded(doc="campaign name")
    description: str = bounded("", doc="free text")
    out: str = bounded("runs/{name}_{timestamp}", doc="run directory template")
    defaults: CampaignDefaults = bounded(default_factory=CampaignDefaults)
    targets: CampaignTargets = bounded(default_factory=CampaignTargets)


@dataclasses.dataclass(frozen=True)
class TestSpec:
    """One test run: a procedure with its parameters in one configuration.

    Attributes
    ----------
    name : str
        Unique within the campaign (``random_road_E40_sbds``).
    procedure : Procedure
        The procedure with its parameters.
    configuration : str
        ``sbds`` or ``original``.
    control_law, clock : str
    rate_hz, loop_rate_hz : float
    damping_n_s_per_m : float or None
    regen : bool
        The controller may regenerate.
    harvest_weight : float
        The law's harvest weight.
    preview_s : float
        The rig's road preview and the law's [s] (0: none).
    gains : tuple of (str, float)
        The law's parameters this test sets (its table's ``gains``; none: the shipped).
    index : int
        Position of its ``[[test]]`` table (0-based).
    line : int or None
        Line of that table's header in the campaign file.
    """

    __test__: ClassVar[bool] = False  # not a pytest test class

    name: str
    procedure: Procedure
    configuration: str
    control_law: str
    clock: str
    rate_hz: float
    loop_rate_hz: float
    damping_n_s_per_m: float | None = None
    index: int = 0
    line: int | None = None
    parameters: tuple[tuple[str, str, float], ...] = ()
    regen: bool = False
    harvest_weight: float = 0.0
    preview_s: float = 0.0
    gains: tuple[tuple[str, float], ...] = ()

    def suspension(self, params: SuspensionParameters) -> SuspensionParameters:
        """``params`` with this test's suspension parameters from its matrix applied:
        ``(name, "factor", f)`` scales the value, ``(name, "value", v)`` sets it.

        Raises
        ------
        ConfigError
            A resulting value out of the parameter's range.
        """
        if not self.parameters:
            return params
        changes = {name: getattr(params, name) * x if kind == "factor" else x for name, kind, x in self.parameters}
        return params.replace(**changes)

    @property
    def procedure_name(self) -> str:
        """The procedure's registry name (the campaign's ``protocol``)."""
        return type(self.procedure).name

    def drive(self, params: SuspensionParameters) -> Drive:
        """What the rig plays for this run (see :meth:`Procedure.drive`), for the run's
        ``params`` with this test's own (:meth:`suspension`) applied."""
        return self.procedure.drive(self.suspension(params), configuration=self.configuration,
                                    rate_hz=self.rate_hz)

    def meta(self, drive: Drive | None = None, params: SuspensionParameters | None = None) -> dict[str, Any]:
        """What the runner records as ``TestData.meta``: procedure parameters plus the run's settings.

        Parameters
        ----------
        drive : Drive, optional
            The drive played; adds ``settle_s`` and ``duration_s``.
        params : SuspensionParameters, optional
            The run's parameters: the matrix's suspension parameters are recorded with the
            values they took (``parameters: {name: {"factor"|"value": x, "value": v}}``).
        """
        out = self.procedure.meta()
        out.update(configuration=self.configuration, control_law=self.control_law, clock=self.clock,
                   rate_hz=self.rate_hz, loop_rate_hz=self.loop_rate_hz, regen=self.regen,
                   harvest_weight=self.harvest_weight, preview_s=self.preview_s)
        if self.gains:
            out["gains"] = dict(self.gains)
        if self.damping_n_s_per_m is not None:
            out["damping_n_s_per_m"] = self.damping_n_s_per_m
        if self.parameters:
            own = self.suspension(params) if params is not None else None
            out["parameters"] = {name: {kind: x, **({"value": getattr(own, name)} if own is not None else {})}
                                 for name, kind, x in self.parameters}
        if drive is not None:
            out.update(settle_s=drive.settle_s, duration_s=drive.duration_s)
        return out


@dataclasses.dataclass(frozen=True)
class Campaign:
    """A validated campaign.

    Attributes
    ----------
    header : CampaignHeader
        The ``[campaign]`` table.
    tests : tuple of TestSpec
        In file order, sweeps and configurations expanded.
    file : str or None
        Where it was loaded from.
    text : str
        The file's text (copied into the run directory as run).
    """

    header: CampaignHeader
    tests: tuple[TestSpec, ...]
    file: str | None = None
    text: str = ""

    @property
    def name(self) -> str:
        """Campaign name."""
        return self.header.name

    @property
    def description(self) -> str:
        """Campaign description."""
        return self.header.description

    def test(self, name: str) -> TestSpec:
        """The test run called ``name``.

        Raises
        ------
        KeyError
            No such test.
        """
        for t in self.tests:
            if t.name == name:
                return t
        raise KeyError(name)

    def run_dir(self, now: datetime.datetime | None = None) -> Path:
        """The run directory this campaign would write (nothing is created)."""
        stamp = (now or datetime.datetime.now()).strftime(TIMESTAMP_FORMAT)
        return Path(self.header.out.format(name=self.header.name, timestamp=stamp))


def _relocate(exc: ConfigError, file: str, lines: TomlLines, table: str, occurrence: int, prefix: str) -> ConfigError:
    """Give an error from inside one table its file, its dotted key and the right line."""
    leaf = (exc.key or "").split(".")[-1].split("[")[0]
    if not (exc.key or "").startswith(prefix):
        exc.key = f"{prefix}.{exc.key}" if exc.key else prefix
    exc.file = file
    exc.line = lines.in_table(table, leaf, occurrence) if leaf else lines.header(table, occurrence)
    return exc


# -- loading -----------------------------------------------------------------------------------


def _header(data: Mapping[str, Any], file: str, text: str, lines: TomlLines) -> CampaignHeader:
    if "campaign" not in data:
        raise ConfigError("missing table [campaign]; it needs at least name = \"...\"", file=file, key="campaign")
    raw = data["campaign"]
    try:
        head = from_mapping(CampaignHeader, raw, file=file, text=text, prefix="campaign")
    except ConfigError as exc:
        # [campaign.defaults] may be its own table or an inline table inside [campaign].
        sub = next((t for t in ("campaign.defaults", "campaign.targets") if (exc.key or "").startswith(t + ".")), None)
        table = sub if sub and lines.header(sub) else "campaign"
        raise _relocate(exc, file, lines, table, 0, "campaign") from None
    if not _SAFE_NAME.match(head.name):
        raise ConfigError(f"{head.name!r} is not allowed; allowed: letters, digits, '_', '-', '.'", file=file,
                          key="campaign.name", line=lines.in_table("campaign", "name"))
    try:
        fields = {f for _, f, _, _ in string.Formatter().parse(head.out) if f is not None}
    except ValueError as exc:
        raise ConfigError(f"bad template ({exc}); allowed fields: {', '.join(OUT_FIELDS)}", file=file,
                          key="campaign.out", line=lines.in_table("campaign", "out")) from None
    unknown = sorted(fields - set(OUT_FIELDS))
    if unknown:
        raise ConfigError(f"unknown field {{{unknown[0]}}}; allowed: {', '.join('{' + f + '}' for f in OUT_FIELDS)}",
                          file=file, key="campaign.out", line=lines.in_table("campaign", "out"))
    return head


def _configurations(raw: Any, cls: type[Procedure], err: Any) -> tuple[str, ...]:
    if raw is None:
        return cls.default_configurations
    if not isinstance(raw, list) or not raw or not all(isinstance(c, str) for c in raw):
        raise err("configurations", f"expected a non-empty list of strings; allowed values: "
                                    f"{', '.join(cls.allowed_configurations)}")
    for c in raw:
        if c not in cls.allowed_configurations:
            why = " (the buffer specimen is the SBDS itself)" if cls.allowed_configurations == ("sbds",) else ""
            raise err("configurations", f"{c!r} is not allowed for {cls.name}{why}; allowed: "
                                        f"{', '.join(cls.allowed_configurations)}")
    if len(set(raw)) != len(raw):
        raise err("configurations", "a configuration is listed twice; allowed: each once")
    return tuple(raw)


def _expand(table: Mapping[str, Any], cls: type[Procedure]) -> list[dict[str, Any]]:
    """Parameter sets of one table: the cartesian product of its swept keys (in file order)."""
    sets: list[dict[str, Any]] = [{}]
    params = {k: v for k, v in table.items() if k not in TEST_KEYS}
    for key, default in cls.sweep_keys.items():
        if key not in params:
            params[key] = list(default)
    for key, value in params.items():
        values = value if key in cls.sweep_keys and isinstance(value, list) else [value]
        sets = [{**s, key: v} for s in sets for v in values]
    return sets


@dataclasses.dataclass(frozen=True)
class MatrixPoint:
    """One combination of a ``[test.matrix]``: what it sets, and the name suffix it adds."""

    values: Mapping[str, Any]
    parameters: tuple[tuple[str, str, float], ...] = ()
    suffix: str = ""


def _number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _suffix(key: str, value: Any) -> str:
    """What a matrix value adds to a test name (``_skyhook``, ``_regen``/``_noregen``, ``_seed2``)."""
    if key == "control_law":
        return f"_{value}"
    if key == "regen":
        return "_regen" if value else "_noregen"
    if key == "harvest_weight":
        return f"_harvest{value:g}" if _number(value) else f"_harvest{value}"
    if key == "preview_s":
        return f"_preview{value:g}s" if _number(value) else f"_preview{value}"
    return f"_{key}{value}"


def _matrix_points(raw: Any, cls: type[Procedure], err: Any) -> list[MatrixPoint]:
    """Every combination of a ``[test.matrix]`` table (module docstring), in file order.

    Raises
    ------
    ConfigError
        (through ``err``) Not a table, an empty value list, an unknown key, a value of the
        wrong kind.
    """
    if raw is None:
        return [MatrixPoint({})]
    if not isinstance(raw, Mapping) or not raw:
        raise err("matrix", "expected a table of keys, each with a list of values")
    fields = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    allowed = (f"{cls.name}'s parameters ({', '.join(sorted(fields))}), {', '.join(MATRIX_RUN_KEYS)}, "
               f"suspension parameters ({', '.join(PUBLIC_KEYS)}), or a label whose values are tables")
    axes: list[list[MatrixPoint]] = []
    for key, value in raw.items():
        where = f"matrix.{key}"
        factors = isinstance(value, Mapping)
        if factors:
            if key not in PUBLIC_KEYS or set(value) != {"factors"}:
                raise err(where, "a table here must be {factors = [...]} of a suspension parameter "
                          f"({', '.join(PUBLIC_KEYS)})")
            value = value["factors"]
        if not isinstance(value, list) or not value:
            raise err(where, "an empty or missing value list; allowed: a list of at least one value")
        points: list[MatrixPoint] = []
        if all(isinstance(v, Mapping) for v in value):  # a label: each table sets its keys together
            for table in value:
                bad = [k for k in table if k not in fields and k not in MATRIX_RUN_KEYS]
                if bad or not table:
                    raise err(where, f"{bad[0] if bad else 'an empty table'} is not allowed in its tables; allowed: "
                              f"{cls.name}'s parameters ({', '.join(sorted(fields))}), {', '.join(MATRIX_RUN_KEYS)}")
                points.append(MatrixPoint(dict(table)))
        elif key in PUBLIC_KEYS and key not in fields:
            if not all(_number(v) and v > 0 for v in value):
                raise err(where, f"{'factors' if factors else 'values'} must be numbers > 0")
            kind = "factor" if factors else "value"
            points = [MatrixPoint({}, ((key, kind, float(v)),), f"_{key}{v:g}" + ("x" if factors else ""))
                      for v in value]
        elif key in fields or key in MATRIX_RUN_KEYS:
            shown = key in cls.label_keys
            points = [MatrixPoint({key: v}, (), "" if shown else _suffix(key, v)) for v in value]
        else:
            raise err(where, f"unknown key; allowed: {allowed}")
        axes.append(points)
    out = []
    for combo in itertools.product(*axes):
        values: dict[str, Any] = {}
        for point in combo:
            values.update(point.values)
        out.append(MatrixPoint(values, tuple(x for point in combo for x in point.parameters),
                               "".join(point.suffix for point in combo)))
    return out


def _tests(data: Mapping[str, Any], head: CampaignHeader, file: str, text: str, lines: TomlLines,
           base: Path) -> tuple[TestSpec, ...]:
    raw_tests = data.get("test")
    if raw_tests is None:
        raise ConfigError("no [[test]] table; a campaign needs at least one", file=file, key="test")
    if not isinstance(raw_tests, list) or not all(isinstance(t, Mapping) for t in raw_tests):
        raise ConfigError("expected [[test]] tables", file=file, key="test", line=lines.of("test"))
    d = head.defaults
    out: list[TestSpec] = []
    seen: dict[str, int] = {}
    for i, table in enumerate(raw_tests):
        prefix = f"test[{i}]"

        def err(key: str, msg: str, _i: int = i, _p: str = prefix) -> ConfigError:
            return ConfigError(msg, file=file, key=f"{_p}.{key}", line=lines.in_table("test", key, _i))

        if "protocol" not in table:
            raise ConfigError(f"missing key 'protocol'; allowed: {', '.join(PROCEDURE_NAMES)}", file=file,
                              key=f"{prefix}.protocol", line=lines.header("test", i))
        try:
            cls = procedure_class(table["protocol"])
        except ConfigError as exc:
            raise err("protocol", exc.message) from None
        configurations = _configurations(table.get("configurations"), cls, err)
        stem_name = table.get("name")
        if stem_name is not None and (not isinstance(stem_name, str) or not _SAFE_NAME.match(stem_name)):
            raise err("name", f"{stem_name!r} is not allowed; allowed: a string of letters, digits, '_', '-', '.'")
        fields = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        for point in _matrix_points(table.get("matrix"), cls, err):
            run = {**table, **point.values}
            law = run.get("control_law", d.control_law)
            if law not in LAW_NAMES:
                raise err("control_law", f"{law!r} is not allowed; allowed: {', '.join(LAW_NAMES)}")
            damping = run.get("damping_n_s_per_m", d.damping_n_s_per_m)
            if damping is not None and (isinstance(damping, bool) or not isinstance(damping, (int, float))
                                        or not 0.0 <= damping <= 1e6):
                raise err("damping_n_s_per_m", f"{damping!r} is not allowed; allowed: a number in [0, 1e6] N*s/m")
            regen = run.get("regen", d.regen)
            if not isinstance(regen, bool):
                raise err("regen", f"{regen!r} is not allowed; allowed: true or false")
            harvest = run.get("harvest_weight", d.harvest_weight)
            if not _number(harvest) or not 0.0 <= harvest <= 1.0:
                raise err("harvest_weight", f"{harvest!r} is not allowed; allowed: a number in [0, 1]")
            if harvest and law == "fixed":
                raise err("harvest_weight", "the fixed law has no harvest weight; allowed: 0 with control_law "
                          "'fixed', a number in [0, 1] with the others")
            preview = run.get("preview_s", d.preview_s)
            if not _number(preview) or not 0.0 <= preview <= MAX_LAW_PREVIEW_S:
                raise err("preview_s", f"{preview!r} is not allowed; allowed: a number in [0, {MAX_LAW_PREVIEW_S:g}] s")
            gains = run.get("gains", {})
            odd = (repr(gains) if not isinstance(gains, dict) else
                   next((f"{k} = {v!r}" for k, v in gains.items() if not _number(v)), None))
            if odd is not None:
                raise err("gains", f"{odd} is not allowed; allowed: a table of the law's parameters and numbers, "
                          "e.g. {q_load = 1.8}")
            own_key = next((k for k in gains if k in DEDICATED_GAINS and (k != "c" or law == "fixed")), None)
            if own_key is not None:
                raise err("gains", f"{own_key} has a key of its own; allowed: {DEDICATED_GAINS[own_key]} instead, "
                          "and the law's other parameters here")
            try:
                parse_law(law, gains, prefix="gains")
            except ConfigError as exc:
                raise err("gains", f"{exc.key.removeprefix('gains.')}: {exc.message}" if exc.key
                          else exc.message) from None
            if preview and law not in PREVIEW_LAWS:
                raise err("preview_s", f"the {law} law takes no road preview; allowed: 0 with control_law "
                          f"{law!r}, a number in [0, {MAX_LAW_PREVIEW_S:g}] s with {', '.join(PREVIEW_LAWS)}")
            for values in _expand(run, cls):
                if "seed" in fields and "seed" not in values:
                    values["seed"] = d.seed
                try:
                    proc = from_mapping(cls, values, file=file, text=text, prefix=prefix).resolve_paths(base)
                    proc.check(d.rate_hz)
                except ConfigError as exc:
                    raise _relocate(exc, file, lines, "test", i, prefix) from None
                label = proc.label()
                stem = (stem_name + label[len(cls.name):] if stem_name else label) + point.suffix
                for conf in configurations:
                    name = f"{stem}_{conf}"
                    if name in seen:
                        raise ConfigError(f"duplicate test name {name!r} (also from test[{seen[name]}]); give the "
                                          "tables different parameters or names", file=file, key=f"{prefix}.name",
                                          line=lines.in_table("test", "name", i))
                    seen[name] = i
                    out.append(TestSpec(name, proc, conf, law, d.clock, d.rate_hz, d.loop_rate_hz,
                                        None if damping is None else float(damping), i, lines.header("test", i),
                                        point.parameters, regen, float(harvest), float(preview),
                                        tuple((k, float(v)) for k, v in gains.items())))
    return tuple(out)


def parse_campaign(data: Mapping[str, Any], *, file: str = "<campaign>", text: str = "",
                   base_dir: str | Path = ".") -> Campaign:
    """Validate a parsed campaign document.

    Parameters
    ----------
    data : mapping
        The parsed TOML.
    file, text : str
        Its file name and text (for errors with line numbers; copied into the run).
    base_dir : path
        Folder relative replay paths are resolved against.

    Raises
    ------
    ConfigError
        Any invalid value (one line naming file, line and key).
    """
    lines = TomlLines(text)
    unknown = [k for k in data if k not in ("campaign", "test")]
    if unknown:
        raise ConfigError("unknown key; allowed: campaign, test", file=file, key=unknown[0],
                          line=lines.of(unknown[0]))
    head = _header(data, file, text, lines)
    return Campaign(head, _tests(data, head, file, text, lines, Path(base_dir)), file, text)


def check_drives(campaign: Campaign, params: SuspensionParameters) -> None:
    """Build every test's drive once, so a drive the rig cannot play fails before any output.

    Raises
    ------
    ConfigError
        The first drive that cannot be built (settling longer than the record, ...),
        naming the campaign file, the test table's line and the key.
    """
    for t in campaign.tests:
        try:
            t.drive(params)
        except ConfigError as exc:
            raise _relocate(exc, campaign.file or "<campaign>", TomlLines(campaign.text), "test", t.index,
                            f"test[{t.index}]") from None


def load_campaign(path: str | Path, *, params: SuspensionParameters | None = None,
                  drives: bool = True) -> Campaign:
    """Load and validate a campaign file; nothing is written.

    Parameters
    ----------
    path : path
        The campaign TOML.
    params : SuspensionParameters, optional
        Suspension for the drive check (default: the shipped parameters).
    drives : bool
        Also build every drive once (:func:`check_drives`).

    Returns
    -------
    Campaign

    Raises
    ------
    ConfigError
        Missing file, TOML syntax error, or any invalid value (one line naming file, line, key).
    """
    p = Path(path)
    data, text = load_toml(p)
    campaign = parse_campaign(data, file=str(p), text=text, base_dir=p.resolve().parent)
    if drives:
        check_drives(campaign, params or load_parameters())
    return campaign


def create_run_dir(campaign: Campaign, *, now: datetime.datetime | None = None) -> Path:
    """Create the run directory of a validated campaign and copy the campaign file into it.

    Raises
    ------
    FileExistsError
        The directory exists already (runs are never overwritten).
    """
    run = campaign.run_dir(now)
    run.mkdir(parents=True, exist_ok=False)
    (run / "campaign.toml").write_text(campaign.text, encoding="utf-8")
    return run


# -- command line ------------------------------------------------------------------------------


def describe_procedures() -> str:
    """Every procedure with its parameters, defaults and units (``sbds-bench list``)."""
    out = []
    for cls in procedure_classes():
        out.append(f"{cls.name}: {(cls.__doc__ or '').strip().splitlines()[0]}")
        out.append(f"  configurations: {', '.join(cls.allowed_configurations)} "
                   f"(default {', '.join(cls.default_configurations)})")
        for f in dataclasses.fields(cls):  # type: ignore[arg-type]
            default = "required" if f.default is dataclasses.MISSING else repr(f.default)
            unit = f" [{f.metadata.get('unit')}]" if f.metadata.get("unit") else ""
            sweep = " (list allowed)" if f.name in cls.sweep_keys else ""
            out.append(f"  {f.name}{unit} = {default}{sweep}  {f.metadata.get('doc', '')}".rstrip())
    return "\n".join(out)


def build_parser() -> argparse.ArgumentParser:
    """Parser of ``python -m bench.campaign``: ``check FILE`` and ``list``."""
    parser = ArgumentParser(prog="python -m bench.campaign", description="Validate campaign files, list procedures.")
    add_debug_argument(parser)
    sub = parser.add_subparsers(dest="command", required=True)
    check = sub.add_parser("check", help="validate a campaign file and list its test runs")
    check.add_argument("campaign", help="campaign TOML")
    sub.add_parser("list", help="list the procedures and their parameters")
    return parser


def _body(args: argparse.Namespace) -> int:
    if args.command == "list":
        print(describe_procedures())
        return 0
    campaign = load_campaign(args.campaign)
    print(f"{campaign.name}: {len(campaign.tests)} test runs -> {campaign.run_dir()}")
    for t in campaign.tests:
        print(f"  {t.name}  ({t.procedure_name}, {t.configuration}, {t.control_law})")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; user errors end in one line and exit code 2."""
    return run_main(_body, build_parser(), argv)


__all__ = ["Campaign", "CampaignDefaults", "CampaignHeader", "CampaignTargets", "OUT_FIELDS", "TEST_KEYS",
           "TestSpec", "check_drives", "create_run_dir", "describe_procedures", "load_campaign", "main",
           "parse_campaign"]

if __name__ == "__main__":
    raise SystemExit(main())
