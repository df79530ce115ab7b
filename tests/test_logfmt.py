"""The one logging API: events and stdlib records as logfmt lines that parse back."""

from __future__ import annotations

import io
import logging
from collections.abc import Iterator

import pytest

from runtime.logfmt import get_logger, install_logging, parse_line


@pytest.fixture
def root_handlers() -> Iterator[None]:
    """install_logging replaces the root handlers; put pytest's back afterwards."""
    root = logging.getLogger()
    saved, level = root.handlers[:], root.level
    try:
        yield
    finally:
        root.handlers[:] = saved
        root.setLevel(level)


def lines(text: str) -> list[dict[str, str]]:
    return [parse_line(line) for line in text.splitlines() if line]


def test_an_event_is_one_logfmt_line_with_its_fields(capsys: pytest.CaptureFixture[str]) -> None:
    log = get_logger("test-proc")
    log.info("start", law="skyhook", rate_hz=500.0, note="two words", empty="")
    log.error("stop", code=2)
    start, stop = lines(capsys.readouterr().err)
    assert (start["proc"], start["level"], start["event"], start["law"], start["rate_hz"]) == \
        ("test-proc", "info", "start", "skyhook", "500")
    assert start["note"] == "two words" and start["empty"] == ""
    assert float(start["mono"]) <= float(stop["mono"]) and float(start["ts"]) > 1e9
    assert (stop["level"], stop["code"]) == ("error", "2")


def test_stdlib_records_become_lines_of_the_process_once_installed(capsys: pytest.CaptureFixture[str],
                                                                   root_handlers: None) -> None:
    install_logging("firmware")
    logging.getLogger("protocols.can_codec").warning("dropped %d frames", 3)
    get_logger("firmware").info("unlatch", plant_time_s=1.25)
    record, event = lines(capsys.readouterr().err)  # the event once, not again through the root
    assert (record["proc"], record["level"], record["event"], record["logger"], record["msg"]) == \
        ("firmware", "warning", "log", "protocols.can_codec", "dropped 3 frames")
    assert (event["event"], event["plant_time_s"]) == ("unlatch", "1.25")


def test_at_least_silences_lower_levels_and_restores(capsys: pytest.CaptureFixture[str]) -> None:
    log = get_logger("quiet")
    with log.at_least("warning"):
        assert log.min_level == "warning"
        log.info("hidden")
        log.warning("shown")
    assert log.min_level == "info"
    log.info("again")
    assert [e["event"] for e in lines(capsys.readouterr().err)] == ["shown", "again"]
    with pytest.raises(ValueError, match="log level 'loud'; allowed: info, warning, error"):
        with log.at_least("loud"):
            pass


def test_a_closed_stderr_drops_the_line(monkeypatch: pytest.MonkeyPatch) -> None:
    closed = io.StringIO()
    closed.close()
    monkeypatch.setattr("sys.stderr", closed)
    get_logger("safety").error("still_running")  # must not raise in a safety loop
