"""Headless Chromium from Debian's packages, driven by selenium through chromedriver: how the
page test and ``scripts/bench_loop.py --live-monitor`` open the live monitor's page.

``scripts/run-tests.sh`` installs ``chromium`` and ``chromium-driver`` where it runs as root;
:func:`chromium_problem` says why a browser cannot be had elsewhere.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from typing import Any

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
#: Chromium as root on a machine without network: no sandbox, and none of its own
#: connections (they would be refused, and slow it down), in an empty profile.
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--window-size=1420,1600")


def chromium_problem() -> str | None:
    """Why headless Chromium cannot be driven here, or None when it can."""
    missing = [p for p in (CHROMIUM, CHROMEDRIVER) if not os.access(p, os.X_OK)]
    if missing:
        return (f"Debian's chromium and chromium-driver are not installed ({', '.join(missing)} missing; "
                f"scripts/run-tests.sh installs them with apt-get where it runs as root)")
    return None


@contextlib.contextmanager
def headless_chromium() -> Iterator[Any]:
    """A selenium Chrome driver on Debian's chromium, quit (and its profile removed) on exit.

    Raises
    ------
    RuntimeError
        :func:`chromium_problem` has a reason.
    """
    problem = chromium_problem()
    if problem:
        raise RuntimeError(problem)
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    for flag in CHROMIUM_FLAGS:
        options.add_argument(flag)
    options.binary_location = CHROMIUM
    with tempfile.TemporaryDirectory(prefix="sbds-chromium-") as profile:
        options.add_argument(f"--user-data-dir={profile}")
        driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
        try:
            yield driver
        finally:
            driver.quit()
