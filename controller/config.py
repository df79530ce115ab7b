"""The controller's configuration: one typed dataclass, one loader, stated precedence.

Precedence (python-can ``load_config`` style): command-line flags > environment
(``SBDS_CONTROLLER_*``) > config file > the defaults below (which equal the shipped
``controller/default.toml``; a test checks). Every source is validated on its own, so an
error names where the bad value came from: ``file:line: key: ...``, the environment
variable, or the flag's dotted key. Unknown keys are rejected everywhere.

Environment variables: ``SBDS_CONTROLLER_<KEY>`` for a top-level key
(``SBDS_CONTROLLER_RATE_HZ=1000``), ``__`` for a nested one
(``SBDS_CONTROLLER_MODES__ALLOW_REGEN=false``); the string is converted by the declared
type of the key (never guessed). ``SBDS_CONTROLLER_CONFIG`` names the config file.
"""

from __future__ import annotations

import dataclasses
import math
import os
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from controller import laws as _laws
from controller.estimator import DEFAULT_RELATIVE_VELOCITY_BANDWIDTH_HZ, DEFAULT_SPRUNG_VELOCITY_CORNER_HZ
from protocols.errors import ConfigError
from runtime.config import TomlLines, bounded, from_mapping, load_toml

#: Prefix of the controller's environment variables.
ENV_PREFIX = "SBDS_CONTROLLER_"
#: Environment variable naming the config file (not a config key).
ENV_CONFIG_FILE = ENV_PREFIX + "CONFIG"
#: Clock modes (SYSTEM.md "Two clocks").
CLOCKS = ("realtime", "lockstep")


def default_config_path() -> Path:
    """Path of the shipped ``controller/default.toml``."""
    return Path(__file__).with_name("default.toml")


@dataclasses.dataclass(frozen=True)
class EstimatorConfig:
    """Filter settings of :class:`controller.estimator.Estimator` and, for a model-based
    law, of :class:`controller.observer.StateObserver`."""

    sprung_velocity_corner_hz: float = bounded(DEFAULT_SPRUNG_VELOCITY_CORNER_HZ, lo=0.01, hi=1.0, unit="Hz",
                                               doc="corner of the leaky integration of a_s")
    relative_velocity_bandwidth_hz: float = bounded(DEFAULT_RELATIVE_VELOCITY_BANDWIDTH_HZ, lo=1.0, hi=1000.0,
                                                    unit="Hz", doc="low-pass of the travel derivative")
    road_velocity_psd_m2_per_s: float = bounded(
        0.01797, lo=1e-6, hi=10.0, unit="m^2/s",
        doc="observer: one-sided road velocity PSD it expects (derived: ISO 8608 class E geometric mean "
            "at 40 km/h, (2 pi n0)^2 Gd(n0) u, the middle bench road)")
    model_force_noise_n: float = bounded(
        1000.0, lo=0.0, hi=1e6, unit="N",
        doc="observer: RMS of a white force per node and period for what its model leaves out "
            "(assumed: a trade between the wheel and the sprung velocity estimates)")
    travel_noise_m: float = bounded(2.0e-5, lo=0.0, hi=1.0, lo_open=True, unit="m",
                                    doc="observer: travel noise (assumed: the wire sensor's 20 um)")
    stroke_noise_m: float = bounded(2.0e-5, lo=0.0, hi=1.0, lo_open=True, unit="m",
                                    doc="observer: rocker angle noise over k_theta (assumed: 5e-5 rad / 2.5 rad/m)")
    absorber_velocity_noise_m_s: float = bounded(
        4.2e-4, lo=0.0, hi=10.0, lo_open=True, unit="m/s",
        doc="observer: motor speed noise over i_g k_theta (assumed: 0.05 rad/s / 120 rad/m)")
    sprung_acc_noise_m_s2: float = bounded(0.02, lo=0.0, hi=100.0, lo_open=True, unit="m/s^2",
                                           doc="observer: accelerometer noise (assumed: a MEMS sensor's 0.02)")


@dataclasses.dataclass(frozen=True)
class ModeConfig:
    """Thresholds of :class:`controller.modes.ModeManager`.

    Raises
    ------
    ConfigError
        ``regen_soc_low`` not below ``regen_soc_high``.
    """

    allow_regen: bool = bounded(True, doc="request REGEN when the storage can take charge and the target lies in "
                                          "its range (measured: the same damping as ENERGY, the energy stored "
                                          "instead of burnt in Rh; false: ENERGY only, as the study's load box)")
    regen_soc_high: float = bounded(0.95, lo=0.0, hi=1.0, doc="REGEN stops at or above this state of charge")
    regen_soc_low: float = bounded(0.90, lo=0.0, hi=1.0, doc="REGEN allowed again at or below this")

    def __post_init__(self) -> None:
        if self.regen_soc_low >= self.regen_soc_high:
            raise ConfigError(f"regen_soc_low {self.regen_soc_low:g} must be below regen_soc_high "
                              f"{self.regen_soc_high:g} (hysteresis)", key="modes.regen_soc_low")


def _law_default(name: str) -> Any:
    return dataclasses.field(default_factory=_laws.LAWS[name])


@dataclasses.dataclass(frozen=True)
class LawTables:
    """Parameters of every law (``[laws.<name>]``); only ``ControllerConfig.law`` is used,
    all are validated, so switching law by flag never meets a stale typo later."""

    fixed: _laws.FixedDamping = _law_default("fixed")
    skyhook_onoff: _laws.SkyhookOnOff = _law_default("skyhook_onoff")
    skyhook: _laws.Skyhook = _law_default("skyhook")
    groundhook: _laws.Groundhook = _law_default("groundhook")
    hybrid: _laws.Hybrid = _law_default("hybrid")
    add: _laws.AccelerationDriven = _law_default("add")
    lqr: _laws.ClippedLqr = _law_default("lqr")
    mpc: _laws.RecedingHorizon = _law_default("mpc")


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """Everything the control core and the daemon's loop need.

    Raises
    ------
    ConfigError
        A cross-key rule is broken (differentiator bandwidth at or above Nyquist).
    """

    rate_hz: float = bounded(500.0, lo=50.0, hi=1000.0, unit="Hz", doc="control loop rate (1 kHz keeps the DBC frame set within half of 1 Mbit/s)")
    clock: str = bounded("realtime", choices=CLOCKS,
                         doc="realtime: own absolute deadlines; lockstep: the plant is time master")
    law: str = bounded("mpc", choices=_laws.LAW_NAMES, doc="control law used (tuned: the shortest preview of "
                                                          "the best law measured that reaches -15 %, "
                                                          "sbds-theory tune --check)")
    preview_fallback: str = bounded("lqr", choices=("", *_laws.LAW_NAMES),
                                    doc="law acting, without a preview, while the RoadPreview does not cover a "
                                        "preview law's window (none comes, or it began less than that ago); "
                                        "empty: that law itself, the road not seen counting as flat")
    laws: LawTables = dataclasses.field(default_factory=LawTables)
    estimator: EstimatorConfig = dataclasses.field(default_factory=EstimatorConfig)
    modes: ModeConfig = dataclasses.field(default_factory=ModeConfig)
    sensor_timeout_periods: int = bounded(5, lo=1, hi=1000,
                                          doc="no usable sensor frame for this many periods -> PASSIVE + fault")
    overrun_limit: int = bounded(5, lo=1, hi=1000, doc="consecutive loop overruns -> PASSIVE + fault")
    overrun_recovery_periods: int = bounded(250, lo=0, hi=1_000_000,
                                            doc="on-time periods that clear the overrun fault (0: latched)")
    bus_error_hold_periods: int = bounded(50, lo=1, hi=1_000_000,
                                          doc="periods PASSIVE is held after the last bus error frame")
    actuator_status_timeout_s: float = bounded(0.05, lo=0.0, hi=10.0, lo_open=True, unit="s",
                                               doc="ActuatorStatus older than this -> fault (5 x 10 ms)")
    warmup_periods: int = bounded(25, lo=0, hi=100_000,
                                  doc="usable samples after an estimator reset before the law is used")
    actuator_model: str = bounded("", doc="actuator model TOML; empty: the shipped controller/actuator_model.toml")
    plant_model: str = bounded("", doc="plant model TOML; empty: the shipped controller/plant_model.toml")
    sbds: bool = bounded(True, doc="the SBDS is fitted (the absorber's lower node is the SBDS node); "
                                   "false: the original suspension")
    heartbeat_period_s: float = bounded(0.1, lo=0.01, hi=10.0, unit="s", doc="ControllerHeartbeat period")
    log_interval_s: float = bounded(1.0, lo=0.0, hi=3600.0, unit="s",
                                    doc="at most one log record per kind and interval")
    stats_window: int = bounded(10_000, lo=1, hi=10_000_000, doc="ticks kept for period error statistics")
    phase_lock: bool = bounded(True, doc="realtime: slew the deadlines to come phase_lead_s after the "
                                         "SensorFrame arrivals (when the period is a multiple of its cycle time)")
    phase_lead_s: float = bounded(1e-4, lo=0.0, hi=0.5e-3, unit="s",
                                  doc="wanted time from a SensorFrame's bus stamp to the next deadline")
    sample_wait_s: float = bounded(3e-4, lo=0.0, hi=0.5e-3, unit="s",
                                   doc="phase lock: how long past its deadline a tick waits for a late "
                                       "SensorFrame, at most half a period; off on one CPU (0: act on the previous one)")

    def __post_init__(self) -> None:
        nyquist_hz = 0.5 * self.rate_hz
        if self.estimator.relative_velocity_bandwidth_hz >= nyquist_hz:
            raise ConfigError(f"{self.estimator.relative_velocity_bandwidth_hz:g} Hz is at or above the "
                              f"Nyquist frequency {nyquist_hz:g} Hz of rate_hz {self.rate_hz:g}; "
                              f"allowed: below rate_hz / 2", key="estimator.relative_velocity_bandwidth_hz")

    @property
    def period_s(self) -> float:
        """Control period [s]."""
        return 1.0 / self.rate_hz

    @property
    def sensor_timeout_s(self) -> float:
        """Sensor timeout [s]."""
        return self.sensor_timeout_periods * self.period_s

    def law_params(self) -> _laws.Law:
        """The selected law's parameters (bounds possibly unset: see ``make_law``)."""
        return typing.cast(_laws.Law, getattr(self.laws, self.law))

    def fallback_params(self) -> _laws.Law | None:
        """The :attr:`preview_fallback` law's parameters, with no preview of its own (None:
        no fallback, or the selected law takes no preview)."""
        if not self.preview_fallback or not getattr(self.law_params(), "preview_s", 0.0):
            return None
        law = typing.cast(_laws.Law, getattr(self.laws, self.preview_fallback))
        return dataclasses.replace(law, preview_s=0.0) if hasattr(law, "preview_s") else law

    def needs_plant(self) -> bool:
        """Whether the law or its fallback acts on the observer's state (the plant model's)."""
        fallback = self.fallback_params()
        return self.law_params().needs_state or (fallback is not None and fallback.needs_state)

    def actuator_model_path(self) -> Path:
        """The actuator model file to load."""
        if self.actuator_model:
            return Path(self.actuator_model)
        from controller.damping import default_model_path  # lazy: damping pulls numpy
        return default_model_path()

    def plant_model_path(self) -> Path:
        """The plant model file to load."""
        if self.plant_model:
            return Path(self.plant_model)
        from controller.plant_model import default_plant_model_path  # lazy: pulls scipy
        return default_plant_model_path()


# --- building from sources ----------------------------------------------------------

def _flatten(data: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in data.items():
        full = f"{prefix}.{key}" if prefix else key
        if isinstance(value, Mapping):
            out.update(_flatten(value, full))
        else:
            out[full] = value
    return out


def _nest(flat: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for dotted, value in flat.items():
        node = out
        *parents, leaf = dotted.split(".")
        for p in parents:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError("is a value, not a table", key=p)
        node[leaf] = value
    return out


def _check_layer(data: Mapping[str, Any], *, file: str | None, text: str | None) -> None:
    """Validate one source alone, so an error names that source."""
    tables = data.get("laws")
    if isinstance(tables, Mapping):
        # The laws first, with their own table-aware line lookup and full keys.
        for name, params in tables.items():
            if name not in _laws.LAWS:
                raise ConfigError(f"unknown law table; allowed: {', '.join(_laws.LAW_NAMES)}", file=file,
                                  key=f"laws.{name}", line=TomlLines(text).header(f"laws.{name}"))
            if not isinstance(params, Mapping):
                raise ConfigError(f"wrong type {type(params).__name__}, expected a table", file=file,
                                  key=f"laws.{name}", line=TomlLines(text).of(name))
            _laws.parse_law(name, params, file=file, text=text, prefix=f"laws.{name}")
    try:
        from_mapping(ControllerConfig, data, file=file, text=text)
    except ConfigError as exc:
        if exc.line is None and exc.key:
            exc.line = TomlLines(text).of(exc.key)
        exc.args = (str(exc),)
        raise


def _leaf_type(dotted: str) -> Any:
    cls: Any = ControllerConfig
    parts = dotted.split(".")
    for i, part in enumerate(parts):
        hints = typing.get_type_hints(cls)
        names = [f.name for f in dataclasses.fields(cls) if f.init]  # not a law's bound plan (init=False)
        if part not in names:
            where = ".".join(parts[:i]) or "the top level"
            raise KeyError(f"{part!r} is not a key of {where}; allowed: {', '.join(names)}")
        cls = hints[part]
    if dataclasses.is_dataclass(cls):
        raise KeyError(f"{dotted!r} is a table, not a value")
    return cls


def _from_env_string(raw: str, tp: Any, var: str) -> Any:
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    if args:  # Optional[X]: the env can only set X
        tp = args[0]
    try:
        if tp is bool:
            low = raw.strip().lower()
            if low not in ("true", "false", "1", "0", "yes", "no", "on", "off"):
                raise ValueError("expected true or false")
            return low in ("true", "1", "yes", "on")
        if tp is int:
            return int(raw)
        if tp is float:
            value = float(raw)
            if not math.isfinite(value):
                raise ValueError("must be a finite number")
            return value
    except ValueError as exc:
        raise ConfigError(f"{raw!r}: {exc}", key=var) from exc
    return raw


def env_overrides(environ: Mapping[str, str]) -> dict[str, Any]:
    """The config keys set by ``SBDS_CONTROLLER_*`` variables, typed, as a nested mapping.

    Raises
    ------
    ConfigError
        A variable names no config key, or its value does not convert to the key's type.
    """
    flat: dict[str, Any] = {}
    for var, raw in sorted(environ.items()):
        if not var.startswith(ENV_PREFIX) or var == ENV_CONFIG_FILE:
            continue
        dotted = var[len(ENV_PREFIX):].lower().replace("__", ".")
        try:
            tp = _leaf_type(dotted)
        except KeyError as exc:
            raise ConfigError(f"unknown variable: {exc.args[0]}", key=var) from exc
        flat[dotted] = _from_env_string(raw, tp, var)
    return _nest(flat)


def _merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def load_config(path: str | Path | None = None, *, environ: Mapping[str, str] | None = None,
                flags: Mapping[str, Any] | None = None) -> ControllerConfig:
    """Merge defaults < file < environment < flags into a :class:`ControllerConfig`.

    Parameters
    ----------
    path : path, optional
        Config TOML; when None, ``$SBDS_CONTROLLER_CONFIG`` if set, else defaults only.
    environ : mapping, optional
        Environment to read ``SBDS_CONTROLLER_*`` from (``os.environ`` when None; pass
        ``{}`` to ignore the environment).
    flags : mapping, optional
        Dotted key -> typed value from the command line (``{"rate_hz": 1000.0,
        "modes.allow_regen": False}``); None values mean "flag not given".

    Returns
    -------
    ControllerConfig
        The validated configuration. A relative ``actuator_model`` or ``plant_model`` from
        the file is taken relative to the file's folder.

    Raises
    ------
    ConfigError
        Missing file, TOML syntax error, unknown key, wrong type, out-of-range value,
        unknown law; one line naming the source and the key.
    """
    env = os.environ if environ is None else environ
    if path is None and env.get(ENV_CONFIG_FILE):
        path = env[ENV_CONFIG_FILE]
    # Each source is checked merged onto the ones below it: a key error names that
    # source, and a cross-key rule (c_min <= c_max, soc hysteresis) sees the full picture.
    merged: dict[str, Any] = {}
    if path is not None:
        data, text = load_toml(path)
        _check_layer(data, file=str(path), text=text)
        for key in ("actuator_model", "plant_model"):
            model = data.get(key)
            if isinstance(model, str) and model and not Path(model).is_absolute():
                data = {**data, key: str(Path(path).parent / model)}
        merged = _merge(merged, data)
    env_data = env_overrides(env)
    if env_data:
        merged = _merge(merged, env_data)
        _check_layer(merged, file="environment", text=None)
    if flags:
        given = {k: v for k, v in flags.items() if v is not None}
        for dotted in given:
            try:
                _leaf_type(dotted)
            except KeyError as exc:
                raise ConfigError(f"unknown key: {exc.args[0]}", file="command line", key=dotted) from exc
        merged = _merge(merged, _nest(given))
        _check_layer(merged, file="command line", text=None)
    return from_mapping(ControllerConfig, merged, file="merged config")
