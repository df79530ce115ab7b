"""The live monitor's page: a bokeh document per browser session, fed from a :class:`BusFeed`.

Every :data:`UPDATE_INTERVAL_MS` the session streams what the feed received since its last
look into its plots (1 kHz streams peak-detected into :data:`BIN_S` bins, as a scope draws
them, so a peak is never lost between points), moves the shared time axis to now, and
sends new HTML for the status header and the event log (:class:`LiveHtml`, which the
browser writes in place: a Div's new text would lay the whole page out again). A mode
flipping between two modes is one row of the log (:class:`EventRow`). Pause freezes the
plots (pan and zoom stay free; the header and the log keep running: a fault must never
be hidden); resume fills the gap from the feed's history. Snapshot saves every plot as
one PNG through bokeh's SaveTool, in the browser.
"""

from __future__ import annotations

import dataclasses
import html
import math
import re
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from bokeh.core.properties import Float, String
from bokeh.document import Document
from bokeh.layouts import column, gridplot, row
from bokeh.model import DataModel
from bokeh.models import (
    Button,
    ColumnDataSource,
    CustomJS,
    DataRange1d,
    DatetimeTickFormatter,
    Div,
    FixedTicker,
    LinearAxis,
    LinearScale,
    Range1d,
    SaveTool,
    Select,
    Toggle,
)
from bokeh.palettes import Category10_10
from bokeh.plotting import figure

from bench.monitor.feed import HISTORY_S, MIN_DAMPING_SPEED_RAD_S, TABLES, BusFeed, Event, FeedStatus, Severity
from protocols.e2e import E2EState
from protocols.value_tables import Mode

#: Page refresh period [ms] (the issue asks for 10 Hz or faster).
UPDATE_INTERVAL_MS = 100
#: Windows offered [s]; the first plot shows :data:`DEFAULT_WINDOW_S` unless told otherwise.
WINDOWS_S = (5.0, 10.0, 30.0, 60.0)
DEFAULT_WINDOW_S = 10.0
#: Peak-detect bin of the fast streams: about one pixel column of a 10 s window on a plot
#: frame of ~580 px (derived); finer bins only give the browser more to draw.
BIN_S = 0.02
#: Tables drawn decimated (1 kHz streams); the 100 Hz and 10 Hz ones are drawn as they come.
DECIMATED = frozenset({"SensorFrame", "AbsorberFrame", "ControllerCommand", "Latency"})
#: Latency figures in the header cover this much of the newest commands [s] (assumed).
LATENCY_SPAN_S = 1.0
#: Monitor lag beyond which the header says the monitor is behind the bus [s] (assumed).
LAG_WARNING_S = 0.5
#: Run in the browser when the server sends new HTML for a Div (``target``): written into
#: the Div's element directly. A Div whose text changes makes bokeh lay out the whole page
#: again, all eight plots with it (scripts/bench_monitor_page.py measures the page's CPU
#: per update). The Div's text is set too, silently (no layout, nothing sent back), so a
#: view drawn later, or drawn again, shows the newest HTML.
LIVE_HTML_JS = """
target.setv({text: cb_obj[key]}, {silent: true});
const view = Bokeh.index.find_one(target);
if (view && view.markup_el) view.markup_el.innerHTML = cb_obj[key];
"""
#: Run in the browser after each new header: it shows how long ago the server rendered
#: what the page shows now (same clock on one machine; NTP-close on another) and, by
#: writing the header's stamp back to ``acked`` (the change syncs to the server),
#: acknowledges the update: :meth:`MonitorSession.update` keeps at most
#: :data:`MAX_UNACKED_S` of updates in flight, so a starved browser gets fewer updates
#: instead of a growing backlog.
PAGE_LAG_JS = """
const m = /data-rendered="([0-9.]+)"/.exec(cb_obj.header);
if (m) {
  const lag_s = Date.now() / 1000 - parseFloat(m[1]);
  const late = lag_s > warn_s;
  const text = '<span id="page-lag" style="font-size:13px;color:'
    + (late ? '#b45309;font-weight:700' : '#555') + '">page lag ' + Math.max(0, Math.round(lag_s * 1000))
    + ' ms' + (late ? ' (this browser is behind)' : '') + '</span>';
  lag.setv({text: text}, {silent: true});
  const lag_view = Bokeh.index.find_one(lag);
  if (lag_view && lag_view.markup_el) lag_view.markup_el.innerHTML = text;
  cb_obj.acked = parseFloat(m[1]);
}
"""
#: Updates sent but not yet shown by the browser, at most [s of updates] (assumed: two or
#: three updates); past :data:`ACK_TIMEOUT_S` without an acknowledgement one goes anyway.
MAX_UNACKED_S = 0.25
ACK_TIMEOUT_S = 5.0
#: Rows of the event log on the page, and its height [px].
EVENT_ROWS = 200
EVENT_LOG_HEIGHT = 180
PLOT_WIDTH = 660
PLOT_HEIGHT = 200
MODE_COLOURS = {Mode.PASSIVE: "#d97706", Mode.ENERGY: "#16a34a", Mode.REGEN: "#2563eb", Mode.OPEN: "#6b7280"}
STATE_COLOURS = {E2EState.VALID: "#16a34a", E2EState.INIT: "#6b7280", E2EState.INVALID: "#dc2626"}

NOTE = (
    "<b>What is plotted.</b> Every value is a DBC signal as decoded from the bus (E2E-checked) except three. "
    "<i>Delivered damping</i> is worked out from each ActuatorStatus frame: c = c0 + (i_g k_theta)^2 kt I / |w| "
    "(motor torque kt I through the gear and rocker over the absorber velocity w / (i_g k_theta)), with the "
    "constants and the friction c0 of the controller's actuator model; it is left out below {speed:g} rad/s, "
    "where the current's 0.5 A step swamps it. <i>Harvested power</i> is DcVoltage x MotorCurrent while the "
    "actuator is in REGEN (0 otherwise). <i>Sensor-to-command latency</i> is the bus stamp of the first "
    "ControllerCommand answering a SensorFrame (same PlantStep) minus that SensorFrame's bus stamp, both as "
    "stamped by the bus (bridge relay or kernel) when the monitor received them: it leaves out the last hop "
    "to the actuator (scripts/bench_loop.py measures that at the ECU). Period error and overruns are the "
    "controller's own, from its heartbeat. Fast streams are drawn peak-detected in {bin_ms:g} ms bins. "
    "The monitor never sends a frame; time is local."
)


def peak_decimate(t: np.ndarray, columns: dict[str, np.ndarray],
                  bin_s: float) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Keep the minimum and maximum of every column per ``bin_s`` of time, as a scope's peak detect.

    Each bin becomes two rows, stamped at its first and last sample: the minimum then the
    maximum of each column (NaN ignored; a column all NaN in a bin stays NaN).

    Parameters
    ----------
    t : ndarray
        Sample times, ascending [s].
    columns : dict of ndarray
        Values, each as long as ``t``.
    bin_s : float
        Bin width [s] (> 0).

    Returns
    -------
    tuple
        The kept times and columns.

    Raises
    ------
    ValueError
        ``bin_s`` not positive.
    """
    if not bin_s > 0:
        raise ValueError(f"bin_s {bin_s}; allowed: > 0")
    if t.size < 3:
        return t, columns
    bins = np.floor(t / bin_s)
    starts = np.flatnonzero(np.r_[True, bins[1:] != bins[:-1]])
    if starts.size * 2 >= t.size:
        return t, columns
    ends = np.r_[starts[1:], t.size] - 1
    t_out = np.empty(2 * starts.size)
    t_out[0::2], t_out[1::2] = t[starts], t[ends]
    out = {}
    for name, values in columns.items():
        both = np.empty(2 * starts.size)
        with np.errstate(invalid="ignore"):
            both[0::2] = np.fmin.reduceat(values, starts)
            both[1::2] = np.fmax.reduceat(values, starts)
        out[name] = both
    return t_out, out


def _local_ms(t_s: np.ndarray | float) -> Any:
    """Bus stamps (Unix seconds) as bokeh datetimes showing local time [ms]."""
    return (np.asarray(t_s) + time.localtime().tm_gmtoff) * 1000.0


def _rms(values: np.ndarray) -> float:
    finite = values[np.isfinite(values)]
    return float(np.sqrt(np.mean(finite ** 2))) if finite.size else math.nan


def _fmt(value: float | None, spec: str, unit: str = "") -> str:
    if value is None or not math.isfinite(value):
        return "&ndash;"
    return f"{value:{spec}}{unit}"


def _badge(text: str, colour: str, element_id: str | None = None, big: bool = False) -> str:
    ident = f' id="{element_id}"' if element_id else ""
    size = "font-size:22px;padding:4px 14px;" if big else "font-size:13px;padding:2px 8px;"
    return (f'<span{ident} style="display:inline-block;{size}margin:2px 4px 2px 0;border-radius:4px;'
            f'color:white;background:{colour};font-weight:600">{html.escape(text)}</span>')


def header_html(status: FeedStatus, *, bus_label: str, latency_us: np.ndarray, heartbeat: dict[str, float],
                soc: float | None, power_w: float | None, frames_per_s: float, paused: bool,
                rendered_s: float) -> str:
    """The status header: modes, controller state, E2E states, faults and headline figures.

    ``rendered_s`` (wall time of this rendering) rides along for the page's own check of how
    far behind the server it is (:data:`PAGE_LAG_JS`).
    """
    mode = status.mode
    mode_text = mode.name if mode is not None else "no status"
    requested = status.requested_mode.name if status.requested_mode is not None else "none"
    state = status.controller_state.name if status.controller_state is not None else "no heartbeat"
    e2e = "".join(_badge(f"{name} {st.name}", STATE_COLOURS[st], f"e2e-{name}") for name, st in status.e2e.items())
    act = [str(b.name) for b in type(status.actuator_faults) if b in status.actuator_faults]
    ctl = [str(b.name) for b in type(status.controller_faults) if b in status.controller_faults]
    if status.controller_fault_flag:
        ctl.append("ControllerFault")
    faults = "".join(_badge(f, "#dc2626") for f in act) or _badge("none", "#16a34a")
    cfaults = "".join(_badge(f, "#dc2626") for f in ctl) or _badge("none", "#16a34a")
    finite = latency_us[np.isfinite(latency_us)]
    lat = (f"{np.percentile(finite, 50):.0f} / {np.percentile(finite, 99):.0f} us"
           if finite.size else "&ndash;")
    beat = heartbeat
    errors = {k: v for k, v in status.e2e_errors.items() if v}
    error_text = "; ".join(f"{k}: " + ", ".join(f"{s} {n}" for s, n in v.items()) for k, v in errors.items())
    clock = time.strftime("%H:%M:%S", time.localtime(status.last_stamp_s)) \
        if math.isfinite(status.last_stamp_s) else "&ndash;"
    cell = 'style="padding:2px 14px 2px 0;vertical-align:middle"'
    return f"""
<div data-rendered="{rendered_s:.3f}" style="font-family:system-ui,sans-serif;font-size:14px;line-height:1.35">
 <div style="font-size:20px;font-weight:700">SBDS live monitor
  <span id="status-line" style="font-size:13px;font-weight:400;color:#555">&nbsp;bus {html.escape(bus_label)}
  &middot; last frame <span id="last-frame">{clock}</span> &middot; monitor lag {_fmt(status.lag_s * 1e3, '.0f', ' ms')}

  {'<b style="color:#b45309">(behind the bus: this machine is short of CPU for the monitor)</b>'
   if status.lag_s > LAG_WARNING_S else ''}
  {'&middot; <b style="color:#b45309">PAUSED</b> (plots frozen; header and log live)' if paused else ''}</span></div>
 <table style="border-collapse:collapse;margin-top:4px"><tr>
  <td {cell}><div style="font-size:11px;color:#555">ACTUATOR MODE</div>
   {_badge(mode_text, MODE_COLOURS.get(mode, "#6b7280") if mode is not None else "#6b7280", "actuator-mode", True)}</td>
  <td {cell}><div style="font-size:11px;color:#555">REQUESTED</div><span id="requested-mode"
   style="font-size:18px;font-weight:600">{requested}</span></td>
  <td {cell}><div style="font-size:11px;color:#555">CONTROLLER</div><span id="controller-state"
   style="font-size:18px;font-weight:600">{state}</span></td>
  <td {cell}><div style="font-size:11px;color:#555">LATENCY p50 / p99 (last {LATENCY_SPAN_S:g} s)</div>
   <span id="latency" style="font-size:18px;font-weight:600">{lat}</span></td>
  <td {cell}><div style="font-size:11px;color:#555">PERIOD ERROR p99 / max</div>
   <span style="font-size:18px;font-weight:600">{_fmt(beat.get('PeriodErrorP99Us'), '.0f')} /
   {_fmt(beat.get('PeriodErrorMaxUs'), '.0f', ' us')}</span></td>
  <td {cell}><div style="font-size:11px;color:#555">OVERRUNS (last heartbeat)</div>
   <span style="font-size:18px;font-weight:600">{_fmt(beat.get('Overruns'), '.0f')}</span></td>
  <td {cell}><div style="font-size:11px;color:#555">STORAGE SOC / HARVESTED</div>
   <span style="font-size:18px;font-weight:600">{_fmt(None if soc is None else soc * 100, '.0f', ' %')} /
   {_fmt(power_w, '.0f', ' W')}</span></td>
  <td {cell}><div style="font-size:11px;color:#555">FRAMES/S</div>
   <span style="font-size:18px;font-weight:600">{frames_per_s:.0f}</span></td>
 </tr></table>
 <div style="margin-top:2px"><span style="color:#555">E2E</span> {e2e}</div>
 <div><span style="color:#555">Actuator faults</span> <span id="actuator-faults">{faults}</span>
  <span style="color:#555;margin-left:12px">Controller faults</span> <span id="controller-faults">{cfaults}</span>
  {f'<span style="color:#b45309;margin-left:12px">{html.escape(error_text)}</span>' if error_text else ''}</div>
</div>"""


class LiveHtml(DataModel):
    """The page's live HTML, sent by the server each tick; the browser writes it into the
    header's and the event log's elements (:data:`LIVE_HTML_JS`).

    Attributes
    ----------
    header, events : str
        The status header's and the event log's HTML (:func:`header_html`, :func:`events_html`).
    acked : float
        Set by the browser: the rendering stamp of the header it showed last (:data:`PAGE_LAG_JS`).
    """

    header = String(default="")
    events = String(default="")
    acked = Float(default=0.0)


#: A mode change as the feed words it ("requested mode ENERGY -> REGEN").
_MODE_CHANGE = re.compile(r"^(?P<what>.*mode) (?P<old>\w+) -> (?P<new>\w+)$")
#: Mode changes that always get a row of their own: the fail-safe state's.
_NEVER_FLIPS = frozenset({Mode.PASSIVE.name})


@dataclasses.dataclass
class EventRow:
    """One row of the page's event log: an event, or a mode flipping between two modes.

    The regenerative law switches between ENERGY and REGEN every few periods; each switch
    is an event, and a row per switch would push a fault out of the log's 200 rows within
    two seconds. So an INFO mode change (to or from PASSIVE excepted) joins the open row
    of its stream's flips between the same two modes, which counts them and moves to the
    top. Any other event of the stream closes its row, and a warning or a fault closes
    every row, so what follows shows above it.

    Attributes
    ----------
    event : Event
        The newest event of the row.
    first : Event
        Its first event (``event`` itself unless given).
    count : int
        Events in the row.
    open : bool
        Whether the next flip of its kind joins it.
    """

    event: Event
    first: Event | None = None
    count: int = 1
    open: bool = False

    def __post_init__(self) -> None:
        if self.first is None:
            self.first = self.event

    @property
    def flip(self) -> tuple[str, str, frozenset[str]] | None:
        """(source, what, the two modes) of an INFO mode change that may join a row, else None."""
        m = _MODE_CHANGE.match(self.event.text)
        if self.event.severity is not Severity.INFO or m is None or {m["old"], m["new"]} & _NEVER_FLIPS:
            return None
        return self.event.source, m["what"], frozenset((m["old"], m["new"]))

    @property
    def text(self) -> str:
        """The row's text: the event's, or for a flip the two modes as the first change
        named them, the count, since when and where it is now."""
        if self.count == 1:
            return self.event.text
        first, now = _MODE_CHANGE.match(self.first.text), _MODE_CHANGE.match(self.event.text)
        assert first is not None and now is not None  # only flips count
        return (f"{first['what']} {first['old']} <-> {first['new']}: {self.count} changes since "
                f"{_clock_ms(self.first.t_s)}, now {now['new']}")


def add_events(rows: list[EventRow], fresh: Sequence[Event], keep: int = EVENT_ROWS) -> list[EventRow]:
    """The log's rows, newest first, after ``fresh`` events (oldest first): see :class:`EventRow`.

    Parameters
    ----------
    rows : list of EventRow
        The rows so far, newest first. The rows themselves change in place: a joined row's
        ``event`` and ``count``, a closed row's ``open``.
    fresh : sequence of Event
        The events since, oldest first.
    keep : int
        Rows kept at most.

    Returns
    -------
    list of EventRow
        The rows, newest first.
    """
    rows = list(rows)
    for event in fresh:
        row_ = EventRow(event)
        flip = row_.flip
        joined = next((r for r in rows if r.open and r.flip == flip), None) if flip is not None else None
        for r in rows:  # a warning or a fault closes every row; anything else from a stream, its own
            if r.open and r is not joined and (event.severity is not Severity.INFO
                                               or r.event.source == event.source):
                r.open = False
        if joined is not None:
            rows.remove(joined)
            joined.event, joined.count = event, joined.count + 1
            row_ = joined
        row_.open = flip is not None
        rows.insert(0, row_)
    return rows[:keep]


class MonitorSession:
    """One browser session's document: its sources, plots and the periodic update.

    Parameters
    ----------
    doc : Document
        The session's document (filled here).
    feed : BusFeed
    bus_label : str
        What the header names as the bus.
    window_s : float
        Initial rolling window.
    """

    def __init__(self, doc: Document, feed: BusFeed, *, bus_label: str, window_s: float = DEFAULT_WINDOW_S) -> None:
        self.doc = doc
        self.feed = feed
        self.bus_label = bus_label
        self.window_s = float(window_s)
        self.paused = False
        self.last_t = {name: -math.inf for name in TABLES}
        self.events_seen = 0
        self.events: list[EventRow] = []
        self._events_shown = True
        self._frames_before: tuple[float, int] | None = None
        self.sent_s = -math.inf  # wall time of the last update sent, and of the last the browser showed
        self.acked_s = -math.inf
        self.skipped = 0
        self.frames_per_s = 0.0
        self.sources = {name: ColumnDataSource(self._empty(name), name=f"source-{name}") for name in TABLES}
        now_ms = float(_local_ms(time.time()))
        self.x_range = Range1d(now_ms - self.window_s * 1000.0, now_ms)
        self.plots: dict[str, Any] = {}
        self._build()
        doc.add_periodic_callback(self.update, UPDATE_INTERVAL_MS)
        self._served = False
        self.update()
        self._served = True
        self.sent_s = -math.inf  # that one is in the document the browser loads: nothing to wait for

    # -- layout ----------------------------------------------------------------------------
    def _empty(self, table: str) -> dict[str, list[float]]:
        columns = (*self.feed.tables[table].columns, *_VIEW_COLUMNS.get(table, ()))
        return {"t": [], **{c: [] for c in columns}}

    def _figure(self, key: str, title: str, y_label: str, **kwargs: Any) -> Any:
        p = figure(title=title, x_axis_type="datetime", x_range=self.x_range, width=PLOT_WIDTH, height=PLOT_HEIGHT,
                   tools="xpan,xwheel_zoom,box_zoom,reset,save", active_scroll=None, name=f"plot-{key}", **kwargs)
        p.xaxis.formatter = DatetimeTickFormatter(seconds="%H:%M:%S", minsec="%H:%M:%S", minutes="%H:%M",
                                                  milliseconds="%H:%M:%S.%3N")
        p.yaxis.axis_label = y_label
        p.title.text_font_size = "12px"
        p.toolbar.logo = None
        self.plots[key] = p
        return p

    def _line(self, p: Any, table: str, column_name: str, legend: str, colour: str, **kwargs: Any) -> Any:
        return p.line("t", column_name, source=self.sources[table], color=colour, legend_label=legend,
                      line_width=1.5, **kwargs)

    def _build(self) -> None:
        c = Category10_10
        acc = self._figure("acc", "Sprung acceleration", "m/s^2")
        self._line(acc, "SensorFrame", "SprungAcc", "SprungAcc", c[0])
        travel = self._figure("travel", "Suspension travel", "mm")
        travel.line("t", "travel_mm", source=self.sources["SensorFrame"], color=c[1], legend_label="Travel",
                    line_width=1.5)
        duty = self._figure("duty", "Duty", "duty", y_range=Range1d(-0.05, 1.05))
        self._line(duty, "ControllerCommand", "Duty", "commanded (ControllerCommand)", c[0])
        duty.step("t", "AppliedDuty", source=self.sources["ActuatorStatus"], color=c[3], mode="after",
                  legend_label="applied (ActuatorStatus)", line_width=1.5)
        damping = self._figure("damping", "Damping", "kN*s/m")
        damping.line("t", "target_kns", source=self.sources["ControllerCommand"], color=c[0],
                     legend_label="target (ControllerCommand)", line_width=1.5)
        damping.scatter("t", "delivered_kns", source=self.sources["ActuatorStatus"], color=c[3], size=3,
                        legend_label="delivered (from current and speed)")
        mode = self._figure("mode", "Mode", "", y_range=Range1d(-0.4, 3.4))
        mode.step("t", "Mode", source=self.sources["ActuatorStatus"], color=c[3], mode="after", line_width=3,
                  legend_label="actuator (ActuatorStatus)")
        mode.step("t", "RequestedMode", source=self.sources["ControllerCommand"], color=c[0], mode="after",
                  line_width=1.5, line_dash="dashed", legend_label="requested (ControllerCommand)")
        mode.yaxis.ticker = FixedTicker(ticks=[m.value for m in Mode])
        mode.yaxis.major_label_overrides = {m.value: m.name for m in Mode}
        energy = self._figure("energy", "Energy", "state of charge %", y_range=Range1d(-2, 102))
        energy.step("t", "soc_pct", source=self.sources["ActuatorStatus"], color=c[2], mode="after",
                    legend_label="StorageSoc", line_width=1.5)
        energy.extra_y_ranges = {"power": DataRange1d(start=0)}
        energy.add_layout(LinearAxis(y_range_name="power", axis_label="harvested W"), "right")
        power = energy.line("t", "HarvestedPower", source=self.sources["ActuatorStatus"], color=c[4],
                            y_range_name="power", legend_label="harvested power (REGEN)", line_width=1.5)
        energy.extra_y_ranges["power"].renderers = [power]
        # Log scale: latency (~1 ms) and period error (tens of us, up to 65 ms saturated) on one axis.
        timing = self._figure("timing", "Loop timing", "us", y_axis_type="log")
        timing.scatter("t", "LatencyUs", source=self.sources["Latency"], color=c[0], size=2, alpha=0.6,
                       legend_label="sensor-to-command latency (bus stamps)")
        timing.step("t", "p99_us", source=self.sources["ControllerHeartbeat"], color=c[1], mode="before",
                    line_width=1.5, legend_label="period error p99 (heartbeat)")
        timing.step("t", "max_us", source=self.sources["ControllerHeartbeat"], color=c[3], mode="before",
                    line_width=1, line_dash="dotted", legend_label="period error max")
        timing.extra_y_ranges = {"overruns": DataRange1d(start=0)}
        timing.extra_y_scales = {"overruns": LinearScale()}
        timing.add_layout(LinearAxis(y_range_name="overruns", axis_label="overruns"), "right")
        overruns = timing.scatter("t", "Overruns", source=self.sources["ControllerHeartbeat"], color=c[6], size=6,
                                  marker="triangle", y_range_name="overruns", legend_label="overruns per heartbeat")
        timing.extra_y_ranges["overruns"].renderers = [overruns]
        absorber = self._figure("absorber", "Absorber", "motor speed rad/s")
        self._line(absorber, "AbsorberFrame", "MotorSpeed", "MotorSpeed", c[5])
        absorber.extra_y_ranges = {"angle": DataRange1d()}
        absorber.add_layout(LinearAxis(y_range_name="angle", axis_label="rocker angle mrad"), "right")
        angle = absorber.line("t", "angle_mrad", source=self.sources["AbsorberFrame"], color=c[9], y_range_name="angle",
                              legend_label="RockerAngle", line_width=1.5)
        absorber.extra_y_ranges["angle"].renderers = [angle]
        for p in self.plots.values():
            p.legend.location = "top_left"
            p.legend.label_text_font_size = "10px"
            p.legend.background_fill_alpha = 0.6
            p.legend.padding = 2
            p.legend.spacing = 0
            p.legend.click_policy = "hide"
        grid = gridplot([acc, travel, duty, damping, mode, energy, timing, absorber], ncols=2,
                        toolbar_location="right")
        self.save_tool = next(t for t in grid.toolbar.tools if isinstance(t, SaveTool))
        self.save_tool.filename = "sbds-monitor"
        pause = Toggle(label="Pause", button_type="warning", width=100, name="pause")
        pause.on_change("active", lambda attr, old, new: self.set_paused(bool(new)))
        window = Select(title="", value=f"{self.window_s:g}", width=130, name="window",
                        options=[(f"{w:g}", f"{w:g} s window") for w in WINDOWS_S])
        window.on_change("value", lambda attr, old, new: self.set_window(float(new)))
        snapshot = Button(label="Snapshot PNG", button_type="primary", width=130, name="snapshot")
        snapshot.js_on_click(CustomJS(args={"tool": self.save_tool}, code="""
            const stamp = new Date().toISOString().replace(/[:.]/g, '-').slice(0, 19);
            tool.filename = 'sbds-monitor-' + stamp;
            tool.do.emit('save');
        """))
        self.header = Div(text="", name="header", width=2 * PLOT_WIDTH + 40)
        page_lag = Div(text="", name="page-lag", width=360)
        self.event_log = Div(text="", name="event-log", width=2 * PLOT_WIDTH, height=EVENT_LOG_HEIGHT,
                             styles={"overflow-y": "auto", "border": "1px solid #ddd"})
        self.live = LiveHtml(name="live-html")
        for key, div in (("header", self.header), ("events", self.event_log)):
            self.live.js_on_change(key, CustomJS(args={"target": div, "key": key}, code=LIVE_HTML_JS))
        self.live.js_on_change("header", CustomJS(args={"lag": page_lag, "warn_s": LAG_WARNING_S},
                                                  code=PAGE_LAG_JS))
        self.live.on_change("acked", lambda attr, old, new: self._acknowledged(new))
        note = Div(text=NOTE.format(speed=MIN_DAMPING_SPEED_RAD_S, bin_ms=BIN_S * 1e3), width=2 * PLOT_WIDTH,
                   styles={"font-size": "12px", "color": "#444"})
        events_title = Div(text="<b>Events</b> (newest first: mode and state changes, fault bits, E2E)",
                           styles={"font-size": "13px"})
        self.doc.add_root(column(self.header, row(pause, window, snapshot, page_lag), grid, events_title,
                                 self.event_log, note))
        self.doc.add_root(self.live)
        self.doc.title = "SBDS live monitor"

    # -- controls --------------------------------------------------------------------------
    def set_paused(self, paused: bool) -> None:
        """Freeze (True) or resume the plots; resuming catches up from the feed's history."""
        self.paused = paused
        if not paused:
            self.update(force=True)

    def set_window(self, window_s: float) -> None:
        """Show the last ``window_s`` seconds: the plots are refilled from the feed's history."""
        self.window_s = window_s
        for name, source in self.sources.items():
            source.data = self._empty(name)
            self.last_t[name] = -math.inf
        self.update(force=True)

    # -- the periodic update ---------------------------------------------------------------
    def _rollover(self, table: str) -> int:
        cycle = self.feed.tables[table].capacity / HISTORY_S
        rate = min(cycle, 2.0 / BIN_S) if table in DECIMATED else cycle
        return int(rate * self.window_s * 1.2) + 10

    def update(self, force: bool = False) -> None:
        """Stream what is new into the plots, move the window, rewrite header and log.

        All of a tick's changes go to the browser as one message (``Document.hold``), so the
        page draws once per tick, not once per change. A tick is skipped while the browser
        has not shown the updates sent :data:`MAX_UNACKED_S` ago (``force``: a user's
        action, answered at once).
        """
        now = time.time()
        in_flight = self.sent_s - self.acked_s
        if not force and in_flight > MAX_UNACKED_S and now - self.sent_s < ACK_TIMEOUT_S:
            self.skipped += 1  # nothing is lost: the next update streams all since last_t,
            self._take_events()  # and the events are taken now (the feed keeps only so many)
            return
        self.doc.hold("combine")
        try:
            self._update()
        finally:
            self.doc.unhold()
        self.sent_s = now

    def _acknowledged(self, stamp_s: float) -> None:
        self.acked_s = max(self.acked_s, float(stamp_s))

    def _show(self, key: str, text: str) -> None:
        """New HTML for the header or the event log (``key``), as :class:`LiveHtml` sends it;
        until the document is served it is also the Div's text, which the page loads with."""
        setattr(self.live, key, text)
        if not self._served:
            {"header": self.header, "events": self.event_log}[key].text = text

    def _update(self) -> None:
        now = time.time()
        status = self.feed.status()
        total = sum(n for k, n in status.frames.items())
        if self._frames_before is not None:
            t0, n0 = self._frames_before
            if now > t0:
                self.frames_per_s = (total - n0) / (now - t0)
        self._frames_before = (now, total)
        if not self.paused:
            t_end = now if math.isfinite(status.last_stamp_s) and abs(now - status.last_stamp_s) < 60.0 \
                else (status.last_stamp_s if math.isfinite(status.last_stamp_s) else now)
            for name in TABLES:
                self._stream(name, max(self.last_t[name], t_end - self.window_s))
            end_ms = float(_local_ms(t_end))
            self.x_range.start, self.x_range.end = end_ms - self.window_s * 1000.0, end_ms
            self._titles(t_end)
        _, lat = self.feed.since("Latency", status.last_stamp_s - LATENCY_SPAN_S)
        actuator = self.feed.last("ActuatorStatus")
        self._show("header", header_html(
            status, bus_label=self.bus_label, latency_us=lat["LatencyUs"],
            heartbeat=self.feed.last("ControllerHeartbeat"), soc=actuator.get("StorageSoc"),
            power_w=actuator.get("HarvestedPower"), frames_per_s=self.frames_per_s, paused=self.paused,
            rendered_s=time.time()))
        self._events()

    def _stream(self, name: str, t0: float) -> None:
        t, cols = self.feed.since(name, t0)
        if not t.size:
            return
        self.last_t[name] = float(t[-1])
        if name in DECIMATED:
            t, cols = peak_decimate(t, cols, BIN_S)
        data = {"t": _local_ms(t), **cols, **_view_columns(name, cols)}
        self.sources[name].stream(data, rollover=self._rollover(name))

    def _titles(self, t_end: float) -> None:
        _, sensor = self.feed.since("SensorFrame", t_end - self.window_s)
        self.plots["acc"].title.text = (f"Sprung acceleration (SensorFrame.SprungAcc): RMS over the window "
                                        f"{_fmt(_rms(sensor['SprungAcc']), '.3f', ' m/s^2')}")
        self.plots["travel"].title.text = (f"Suspension travel (SensorFrame.Travel): RMS "
                                           f"{_fmt(_rms(sensor['Travel']) * 1e3, '.2f', ' mm')}")
        status = self.feed.status()
        mode = status.mode.name if status.mode is not None else "-"
        requested = status.requested_mode.name if status.requested_mode is not None else "-"
        self.plots["mode"].title.text = f"Mode: actuator {mode}, requested {requested}"
        stamp = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(t_end))
        self.plots["duty"].title.text = f"Duty: commanded and applied ({stamp})"

    def _take_events(self) -> None:
        fresh, self.events_seen = self.feed.events_since(self.events_seen)
        if fresh:
            self.events = add_events(self.events, fresh)
            self._events_shown = False

    def _events(self) -> None:
        self._take_events()
        if not self._events_shown:
            self._show("events", events_html(self.events))
            self._events_shown = True


def _clock_ms(t_s: float) -> str:
    """A bus stamp as local time of day to the millisecond."""
    return time.strftime("%H:%M:%S", time.localtime(t_s)) + f".{int(t_s * 1000) % 1000:03d}"


def events_html(rows: Sequence[EventRow]) -> str:
    """The event log's HTML table, newest first: time, stream, severity, text (faults in red).

    Parameters
    ----------
    rows : sequence of EventRow
        Newest first (:func:`add_events`).

    Returns
    -------
    str
    """
    colours = {Severity.INFO: "#222", Severity.WARNING: "#b45309", Severity.FAULT: "#dc2626"}
    out = []
    for r in rows:
        e = r.event
        mark = "" if e.severity is Severity.INFO else e.severity.name
        out.append(f'<tr style="color:{colours[e.severity]}"><td style="padding:1px 12px 1px 4px">'
                   f'{_clock_ms(e.t_s)}</td><td style="padding:1px 12px 1px 0">{html.escape(e.source)}</td>'
                   f'<td style="padding:1px 12px 1px 0;font-weight:600">{mark}</td>'
                   f'<td>{html.escape(r.text)}</td></tr>')
    return ('<table class="events" style="font-family:monospace;font-size:12px;border-collapse:collapse">'
            + "".join(out) + "</table>")


#: Columns computed for the plots from a table's columns (unit changes for the axes).
_VIEW_COLUMNS: dict[str, Sequence[str]] = {
    "SensorFrame": ("travel_mm",), "AbsorberFrame": ("angle_mrad",), "ControllerCommand": ("target_kns",),
    "ActuatorStatus": ("delivered_kns", "soc_pct"), "ControllerHeartbeat": ("p99_us", "max_us"),
}


def _view_columns(table: str, cols: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    if table == "SensorFrame":
        return {"travel_mm": cols["Travel"] * 1e3}
    if table == "AbsorberFrame":
        return {"angle_mrad": cols["RockerAngle"] * 1e3}
    if table == "ControllerCommand":
        return {"target_kns": cols["TargetDamping"] / 1e3}
    if table == "ActuatorStatus":
        return {"delivered_kns": cols["DeliveredDamping"] / 1e3, "soc_pct": cols["StorageSoc"] * 100}
    if table == "ControllerHeartbeat":  # the log axis cannot show 0 us
        return {"p99_us": np.maximum(cols["PeriodErrorP99Us"], 1.0),
                "max_us": np.maximum(cols["PeriodErrorMaxUs"], 1.0)}
    return {}
