"""The DBC contract: layout, value tables, round trip within resolution, bus load."""

from __future__ import annotations

import importlib.resources
import math

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocols import busload
from protocols.can_codec import HEADER_SIGNALS, Codec, FrameError, load_database, signal_resolutions
from protocols.e2e import Status
from protocols.errors import ConfigError
from protocols.value_tables import ENUM_SIGNALS, ControllerState, Mode

DB = load_database()
NAMES = [m.name for m in DB.messages]


def test_six_messages_classic_frames_with_unique_ids_and_data_ids():
    codec = Codec()
    assert set(NAMES) == {"ControllerCommand", "SensorFrame", "AbsorberFrame", "RoadPreview", "ActuatorStatus",
                          "ControllerHeartbeat"}
    for m in DB.messages:
        assert not m.is_extended_frame and m.frame_id <= 0x7FF
        assert m.length <= 8
        used = sum(s.length for s in m.signals)
        assert used <= 8 * m.length
        assert m.cycle_time and m.cycle_time > 0
    assert len({m.frame_id for m in DB.messages}) == len(NAMES)
    assert len({codec.data_id(n) for n in NAMES}) == len(NAMES)


def test_signals_do_not_overlap():
    for m in DB.messages:
        bits: set[int] = set()
        for s in m.signals:
            span = set(range(s.start, s.start + s.length))  # little-endian: contiguous bit numbers
            assert not bits & span, f"{m.name}.{s.name} overlaps"
            bits |= span


@pytest.mark.parametrize("name", NAMES)
def test_e2e_header_where_profile_1_puts_it(name):
    m = DB.get_message_by_name(name)
    crc, counter = m.get_signal_by_name("E2E_CRC"), m.get_signal_by_name("AliveCounter")
    assert (crc.start, crc.length) == (0, 8)
    assert (counter.start, counter.length, counter.maximum) == (8, 4, 14)


def test_cycle_times_as_specified():
    codec = Codec()
    assert codec.cycle_time_s("ControllerCommand") == pytest.approx(0.002)
    assert codec.cycle_time_s("SensorFrame") == pytest.approx(0.001)
    assert codec.cycle_time_s("ActuatorStatus") == pytest.approx(0.010)
    assert codec.cycle_time_s("ControllerHeartbeat") == pytest.approx(0.100)


def test_value_tables_match_the_python_enums():
    for m in DB.messages:
        for s in m.signals:
            if s.choices:
                enum_type = ENUM_SIGNALS[s.name]
                assert {int(k): str(v) for k, v in s.choices.items()} == {e.value: e.name for e in enum_type}
    assert ENUM_SIGNALS["RequestedMode"] is Mode and ENUM_SIGNALS["State"] is ControllerState


def test_resolutions_meet_the_brief():
    res = signal_resolutions()
    assert res["ControllerCommand"]["Duty"] <= 1e-3
    assert res["ControllerCommand"]["TargetDamping"] <= 2.0
    assert res["SensorFrame"]["SprungAcc"] <= 0.01
    assert res["SensorFrame"]["Travel"] <= 1e-5
    assert all(sig not in HEADER_SIGNALS for sigs in res.values() for sig in sigs)
    sensor = DB.get_message_by_name("SensorFrame")
    assert sensor.get_signal_by_name("SprungAcc").maximum >= 200
    assert sensor.get_signal_by_name("Travel").maximum >= 0.5
    assert DB.get_message_by_name("ControllerCommand").get_signal_by_name("TargetDamping").maximum >= 100_000


def test_every_signal_has_a_range_its_bits_hold():
    # The codec checks values against this range and then packs them unchecked
    # (Codec.encode): a signal without one, or wider than its bits, could wrap silently.
    for m in DB.messages:
        for sig in m.signals:
            assert sig.minimum is not None and sig.maximum is not None, (m.name, sig.name)
            raw = [round((v - sig.offset) / sig.scale) for v in (sig.minimum, sig.maximum)]
            lo, hi = (-(1 << sig.length - 1), (1 << sig.length - 1) - 1) if sig.is_signed else (0, (1 << sig.length) - 1)
            assert lo <= min(raw) and max(raw) <= hi, (m.name, sig.name, raw, (lo, hi))


def _value_strategy(sig):
    if sig.name in ENUM_SIGNALS:
        return st.sampled_from(list(ENUM_SIGNALS[sig.name]))
    if sig.scale == 1 and sig.offset == 0:
        return st.integers(int(sig.minimum), int(sig.maximum))
    return st.floats(float(sig.minimum), float(sig.maximum), allow_nan=False)


def _message_strategy(name):
    m = DB.get_message_by_name(name)
    return st.fixed_dictionaries({s.name: _value_strategy(s) for s in m.signals if s.name not in HEADER_SIGNALS})


@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_round_trip_within_resolution(name, data):
    codec = Codec()
    signals = data.draw(_message_strategy(name))
    frame = codec.encode(name, signals)
    assert frame.arbitration_id == codec.frame_id(name) and not frame.is_extended_id and len(frame.data) == 8
    decoded = codec.decode(frame)
    assert decoded is not None and decoded.name == name and decoded.status is Status.OK
    for sig in DB.get_message_by_name(name).signals:
        if sig.name in HEADER_SIGNALS:
            continue
        sent, got = signals[sig.name], decoded.signals[sig.name]
        assert abs(got - sent) <= sig.scale / 2 * (1 + 1e-9) + 1e-12, sig.name
        assert sig.minimum <= got <= sig.maximum


def _protected(codec, name, raw_signals):
    """A frame with authentic E2E whose raw values may lie outside the DBC range."""
    m = DB.get_message_by_name(name)
    data = bytearray(m.encode({"E2E_CRC": 0, "AliveCounter": 0, **raw_signals}, scaling=False, strict=False))
    codec.sender(name).protect(data)
    return can.Message(arbitration_id=m.frame_id, data=data, is_extended_id=False)


def test_one_raw_step_beyond_the_range_is_dropped_not_applied():
    codec = Codec()
    raw = {"RequestedMode": 1, "ControllerFault": 0, "TargetDamping": 0, "PlantStep": 0}
    at_max = codec.decode(_protected(codec, "ControllerCommand", {**raw, "Duty": 50_000}))
    assert at_max is not None and at_max.signals["Duty"] == 1.0 and at_max.signals["RequestedMode"] is Mode.ENERGY
    assert codec.decode(_protected(codec, "ControllerCommand", {**raw, "Duty": 50_001})) is None
    assert codec.decode(_protected(codec, "ControllerCommand", {**raw, "Duty": 0, "TargetDamping": 50_001})) is None
    assert codec.counters["out_of_range"] == 2
    state_raw = {"PeriodErrorP99Us": 0, "PeriodErrorMaxUs": 0, "Overruns": 0, "FaultBits": 0}
    assert codec.decode(_protected(codec, "ControllerHeartbeat", {**state_raw, "State": 5})) is None
    assert codec.counters["out_of_range"] == 3


COMMAND = {"RequestedMode": Mode.PASSIVE, "ControllerFault": 0, "Duty": 0.5, "TargetDamping": 1000.0,
           "PlantStep": 0}


@pytest.mark.parametrize("change, words", [
    ({"Duty": 1.5}, "Duty = 1.5 is out of range; allowed: [0, 1]"),
    ({"Duty": math.nan}, "not finite"),
    ({"Duty": "0.5"}, "expected a number"),
    ({"Bogus": 1}, "unknown signal 'Bogus'"),
    ({"E2E_CRC": 3}, "unknown signal 'E2E_CRC'"),
])
def test_encode_rejects_bad_signals_in_one_line(change, words):
    with pytest.raises(FrameError) as info:
        Codec().encode("ControllerCommand", {**COMMAND, **change})
    assert words in str(info.value) and "\n" not in str(info.value)


def test_encode_names_missing_signals_and_unknown_messages():
    codec = Codec()
    partial = dict(COMMAND)
    del partial["PlantStep"]
    with pytest.raises(FrameError, match="missing signal.*PlantStep"):
        codec.encode("ControllerCommand", partial)
    with pytest.raises(FrameError, match="unknown message 'Nope'; allowed: ControllerCommand"):
        codec.encode("Nope", {})


def test_saturate_clips_to_the_dbc_range():
    codec = Codec()
    frame = codec.encode("SensorFrame", {"Travel": 0.9, "SprungAcc": -500.0, "AccClipped": True,
                                         "TravelClipped": True, "SensorFault": False, "PlantStep": 1},
                         saturate=True)
    decoded = codec.decode(frame)
    assert decoded.signals["Travel"] == pytest.approx(0.5) and decoded.signals["SprungAcc"] == pytest.approx(-200)
    assert decoded.signals["AccClipped"] == 1 and decoded.signals["SensorFault"] == 0


def test_bad_dbc_path_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        Codec(tmp_path / "missing.dbc")
    bad = tmp_path / "bad.dbc"
    bad.write_text("this is not a dbc")
    with pytest.raises(ConfigError, match="not a valid DBC"):
        Codec(bad)


def test_messages_without_data_id_are_rejected(tmp_path):
    text = importlib.resources.files("protocols").joinpath("suspension.dbc").read_text()
    stripped = tmp_path / "no_id.dbc"
    stripped.write_text("\n".join(ln for ln in text.splitlines() if not ln.startswith('BA_ "E2EDataID" BO_ 288')))
    with pytest.raises(ConfigError, match="ActuatorStatus lacks a E2EDataID"):
        Codec(stripped)


# --- bus load ---------------------------------------------------------------------------

def test_worst_case_frame_bits_formula():
    assert busload.worst_case_frame_bits(0) == 47 + 33 // 4
    assert busload.worst_case_frame_bits(8) == 64 + 47 + 97 // 4 == 135
    with pytest.raises(ConfigError, match="allowed: 0..8"):
        busload.worst_case_frame_bits(9)


def test_the_road_previews_constants_are_the_dbcs():
    from controller.core import PREVIEW_CYCLE_S
    from firmware_sim.process import PREVIEW_EVERY, SENSOR_PERIOD_S
    from firmware_sim.sensors import ROAD_PREVIEW
    from firmware_sim.simulator import MAX_PREVIEW_S

    codec = Codec()
    message = DB.get_message_by_name("RoadPreview")
    ahead, height = message.get_signal_by_name("Ahead"), message.get_signal_by_name("RoadHeight")
    assert MAX_PREVIEW_S == ahead.maximum and codec.cycle_time_s("RoadPreview") == PREVIEW_CYCLE_S
    assert PREVIEW_EVERY * SENSOR_PERIOD_S == pytest.approx(PREVIEW_CYCLE_S)
    assert ROAD_PREVIEW.lsb == pytest.approx(height.scale) and ROAD_PREVIEW.full_scale == pytest.approx(-height.minimum)


@pytest.mark.parametrize("rate_hz", [busload.DEFAULT_CONTROL_RATE_HZ, 1000.0])
def test_bus_load_at_most_half_of_1_mbit(rate_hz):
    load = busload.bus_load(rate_hz, 1_000_000)
    print("\n" + load.table())
    print(busload.bus_load(rate_hz, 500_000).table())
    assert load.fraction <= busload.MAX_LOAD_FRACTION
    assert {f.name for f in load.frames} == set(NAMES)
    command = next(f for f in load.frames if f.name == "ControllerCommand")
    assert command.rate_hz == rate_hz


def test_bus_load_rejects_nonsense():
    with pytest.raises(ConfigError, match="control rate"):
        busload.bus_load(0.0)
    with pytest.raises(ConfigError, match="bitrate"):
        busload.bus_load(500.0, 0)


def test_codec_frames_are_python_can_messages():
    frame = Codec().encode("ControllerHeartbeat", {"State": ControllerState.RUN, "PeriodErrorP99Us": 12,
                                                   "PeriodErrorMaxUs": 80, "Overruns": 0, "FaultBits": 0})
    assert isinstance(frame, can.Message) and frame.dlc == 8 and not frame.is_fd
