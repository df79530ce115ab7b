"""The live monitor's page in a real browser (issue 16): headless Chromium from Debian's
packages, driven by selenium through chromedriver, against a live HIL over the bridge.

What a person would check, checked by events (never by wall-clock assertions): the plots'
values change between two reads; the mode shown is the ActuatorStatus on the bus; killing
the controller shows PASSIVE (the time it took is printed, not asserted: when the page
applied it, by the browser's clock, and when the test's own read saw it); Pause freezes the
plots and Resume catches up; Snapshot saves one PNG of every plot. Screenshots of the run go
to ``SBDS_MONITOR_SCREENSHOTS`` (a directory) when set, else to the test's tmp_path.

``scripts/run-tests.sh`` installs chromium and chromium-driver where it runs as root;
elsewhere this module is skipped with the reason.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import pytest

from bench.launch import BusChoice, Hil
from protocols.can_codec import Codec
from tests.browser import chromium_problem, headless_chromium

#: Generous bounds on events (a loaded 2-core machine runs several HILs at once) [s].
PAGE_BOUND_S = 120.0
PASSIVE_BOUND_S = 60.0
#: How often the page is read while waiting for something to show [s].
READ_INTERVAL_S = 0.05

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(chromium_problem() is not None, reason=str(chromium_problem())),
]

#: Text of an element (by id) inside the Div model named ``arguments[1]``: bokeh renders a
#: Div's HTML in the shadow root of its view (found through Bokeh.index, not a DOM walk: a
#: busy page answers each script late enough as it is).
TEXT_JS = """
const doc = (window.Bokeh && Bokeh.documents.length) ? Bokeh.documents[0] : null;
const model = doc ? doc.get_model_by_name(arguments[1]) : null;
const view = model ? Bokeh.index.find_one(model) : null;
const el = view && view.el.shadowRoot ? view.el.shadowRoot.getElementById(arguments[0]) : null;
return el ? el.textContent.trim() : null;
"""
#: The newest plotted rows of a source, as the browser holds them.
DATA_JS = """
const doc = (window.Bokeh && Bokeh.documents.length) ? Bokeh.documents[0] : null;
if (!doc) return null;
const src = doc.get_model_by_name(arguments[0]);
if (!src) return null;
const t = src.data['t'], y = src.data[arguments[1]];
const n = t.length;
return {n: n, t: Array.from(t.slice(Math.max(0, n - 50))), y: Array.from(y.slice(Math.max(0, n - 50)))};
"""
#: Stamp (the browser's wall clock) the first header the page applies with the actuator in
#: PASSIVE: when the page showed it, apart from how late a script of the test gets to run
#: on a busy page.
PASSIVE_STAMP_JS = """
const live = Bokeh.documents[0].get_model_by_name('live-html');
window.sbdsPassiveShownS = null;
live.connect(live.properties.header.change, () => {
  if (window.sbdsPassiveShownS === null && live.header.includes('>PASSIVE<')) window.sbdsPassiveShownS = Date.now() / 1000;
});
"""
CLICK_JS = """
const model = Bokeh.documents[0].get_model_by_name(arguments[0]);
Bokeh.index.get_one(model).el.shadowRoot.querySelector('button').click();
"""


def _wait(what: str, bound_s: float, check):  # type: ignore[no-untyped-def]
    """Call ``check`` until it returns something truthy; fail naming ``what`` after ``bound_s``."""
    deadline = time.monotonic() + bound_s
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        time.sleep(READ_INTERVAL_S)
    pytest.fail(f"the page did not show {what} within {bound_s:g} s")


@pytest.fixture
def browser():
    with headless_chromium() as driver:
        yield driver


class BusWatch:
    """The test's own view of the bus: the latest ActuatorStatus.Mode, decoded through the DBC."""

    def __init__(self, hil: Hil) -> None:
        self.hil = hil
        self.codec = Codec(receives=["ActuatorStatus"])
        self.mode = None

    def drain(self) -> None:
        for _ in range(100_000):  # bounded: the bus keeps coming
            msg = self.hil.monitor.recv(timeout=0.0)
            if msg is None:
                return
            frame = self.codec.decode(msg)
            if frame is not None and frame.usable:
                self.mode = frame.signals["Mode"]


def test_the_page_shows_the_live_hil_and_the_controllers_death(browser, tmp_path):
    shots = Path(os.environ.get("SBDS_MONITOR_SCREENSHOTS") or tmp_path)
    shots.mkdir(parents=True, exist_ok=True)
    downloads = tmp_path / "downloads"
    downloads.mkdir()
    browser.execute_cdp_cmd("Page.setDownloadBehavior", {"behavior": "allow", "downloadPath": str(downloads)})
    # A loaded machine overruns the loop now and then: the controller must stay in RUN
    # (not fall back to PASSIVE by itself) for the kill to mean anything.
    ctl = ["--clock", "realtime", "--set", "overrun_limit=1000", "--set", "sensor_timeout_periods=1000"]
    with Hil(tmp_path / "hil", bus=BusChoice("remote"), firmware_args=["--clock", "realtime"], controller_args=ctl,
             live_monitor=True, monitor_messages=["ActuatorStatus"]) as hil:
        watch = BusWatch(hil)
        browser.get(hil.live_monitor_url)

        def text(element_id: str, div: str = "header") -> str:
            return browser.execute_script(TEXT_JS, element_id, div) or ""

        # 1. The plots show values that change between two reads.
        def fresh(source: str, column: str, after: float = float("-inf")):  # type: ignore[no-untyped-def]
            data = browser.execute_script(DATA_JS, source, column)
            return data if data and data["n"] and data["t"][-1] > after else None

        first = {(s, c): _wait(f"{s}.{c}", PAGE_BOUND_S, lambda s=s, c=c: fresh(s, c))
                 for s, c in (("source-SensorFrame", "SprungAcc"), ("source-AbsorberFrame", "MotorSpeed"),
                              ("source-ActuatorStatus", "MotorCurrent"))}
        for (source, column), before in first.items():
            after = _wait(f"new {column}", PAGE_BOUND_S, lambda s=source, c=column, b=before: fresh(s, c, b["t"][-1]))
            assert after["y"] != before["y"], f"{column} did not change between two reads"
        browser.save_screenshot(str(shots / "monitor-running.png"))

        # 2. The mode shown is the ActuatorStatus on the bus (the page updates at 10 Hz:
        # read until both agree, which they do as soon as the mode holds for a moment), and
        # the HIL is out of PASSIVE (a loaded machine trips the ECU's watchdog now and then;
        # it unlatches by itself), or the kill below would prove nothing.
        def same_running_mode():  # type: ignore[no-untyped-def]
            watch.drain()
            shown = text("actuator-mode")
            return watch.mode is not None and shown == watch.mode.name and shown != "PASSIVE" and shown

        running_mode = _wait("the bus's ActuatorStatus mode out of PASSIVE", PAGE_BOUND_S, same_running_mode)

        # 3. Pause freezes the plots; resuming catches up.
        browser.execute_script(CLICK_JS, "pause")
        _wait("PAUSED", PAGE_BOUND_S, lambda: "PAUSED" in text("status-line"))
        frozen = browser.execute_script(DATA_JS, "source-SensorFrame", "SprungAcc")
        assert text("page-lag", "page-lag").startswith("page lag ")
        clock = text("last-frame")
        _wait("the header moving on while paused", PAGE_BOUND_S, lambda: text("last-frame") != clock)
        assert browser.execute_script(DATA_JS, "source-SensorFrame", "SprungAcc") == frozen
        browser.execute_script(CLICK_JS, "pause")
        _wait("resumed plots", PAGE_BOUND_S, lambda: fresh("source-SensorFrame", "SprungAcc", frozen["t"][-1]))

        # 4. Snapshot: one PNG of every plot, saved by the browser.
        browser.execute_script(CLICK_JS, "snapshot")
        png = _wait("a snapshot download", PAGE_BOUND_S,
                    lambda: next((p for p in downloads.glob("sbds-monitor-*.png") if p.stat().st_size), None))
        with png.open("rb") as fh:
            assert fh.read(8) == b"\x89PNG\r\n\x1a\n"
        import matplotlib.image

        height, width = matplotlib.image.imread(png).shape[:2]
        assert width > 1000 and height > 700, f"snapshot {width}x{height} is not the whole grid of plots"
        shutil.copy(png, shots / "monitor-snapshot.png")

        # 5. Kill the controller: the page shows PASSIVE (the ECU's watchdog), and the
        # command stream's E2E state INVALID.
        before, page_lag = text("status-line"), text("page-lag", "page-lag")
        browser.execute_script(PASSIVE_STAMP_JS)
        killed_at = time.monotonic()
        killed_wall_s = time.time()  # the browser's clock too: same machine
        hil.children["controller"].proc.kill()
        _wait("PASSIVE", PASSIVE_BOUND_S, lambda: text("actuator-mode") == "PASSIVE")
        read_after_s = time.monotonic() - killed_at
        shown_after_s = browser.execute_script("return window.sbdsPassiveShownS;") - killed_wall_s
        _wait("ControllerCommand INVALID", PASSIVE_BOUND_S,
              lambda: text("e2e-ControllerCommand") == "ControllerCommand INVALID")
        watch.drain()
        assert watch.mode is not None and watch.mode.name == "PASSIVE"
        browser.save_screenshot(str(shots / "monitor-controller-killed.png"))
        lag = before.split("monitor lag", 1)[-1].split("ms", 1)[0].strip()
        print(f"\nsbds-monitor: PASSIVE on the page {shown_after_s * 1e3:.0f} ms after SIGKILL of the controller, "
              f"read by the test after {read_after_s * 1e3:.0f} ms (was {running_mode}; before the kill: monitor "
              f"lag {lag} ms, {page_lag}); screenshots in {shots}")
