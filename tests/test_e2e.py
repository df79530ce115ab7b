"""E2E Profile 1: counter, CRC, classification, state machine, and the codec's receive path."""

from __future__ import annotations

import logging

import can
import e2e.p01
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocols.can_codec import Codec, FrameError, load_database
from protocols.e2e import (
    COUNTER_MODULO,
    E2EConfig,
    E2EReceiver,
    E2ESender,
    E2EState,
    Status,
    counter_of,
    crc_ok,
    next_state,
)
from protocols.errors import ConfigError
from protocols.ratelog import RateLimitedLog
from protocols.value_tables import Mode
from tests.clocks import FakeClock
from runtime.config import from_mapping

DATA_ID = 0x5B01


def frames(n: int, *, data_id: int = DATA_ID, first: int = 0) -> list[bytes]:
    """``n`` protected 8-byte payloads with consecutive counters and distinct contents."""
    sender = E2ESender(data_id, first_counter=first)
    out = []
    for i in range(n):
        data = bytearray(8)
        data[2] = i & 0xFF
        sender.protect(data)
        out.append(bytes(data))
    return out


def feed(rx: E2EReceiver, payloads: list[bytes], t0: float = 0.0) -> list:
    return [rx.check(p, t0 + 0.001 * i) for i, p in enumerate(payloads)]


# --- sender -----------------------------------------------------------------------------

def test_counter_runs_0_to_14_and_wraps():
    payloads = frames(32)
    assert [counter_of(p) for p in payloads] == [i % COUNTER_MODULO for i in range(32)]
    assert all(crc_ok(p, DATA_ID) for p in payloads)


def test_crc_matches_the_package_and_covers_the_data_id():
    (payload,) = frames(1)
    assert e2e.p01.e2e_p01_check(bytearray(payload), DATA_ID)
    assert not crc_ok(payload, DATA_ID + 1)
    assert not crc_ok(payload[:1], DATA_ID)


def test_sender_rejects_bad_arguments():
    with pytest.raises(ConfigError, match="data ID 70000 out of range"):
        E2ESender(70000)
    with pytest.raises(ConfigError, match="counter 15 out of range"):
        E2ESender(1, first_counter=15)


# --- classification ---------------------------------------------------------------------

def test_in_sequence_frames_are_ok_across_the_wrap():
    rx = E2EReceiver(DATA_ID)
    results = feed(rx, frames(40))
    assert {r.status for r in results} == {Status.OK}
    assert results[-1].state is E2EState.VALID


def test_loss_within_max_delta_is_ok_some_lost_beyond_is_wrong_sequence():
    rx = E2EReceiver(DATA_ID, E2EConfig(max_delta_counter=2))
    payloads = frames(20)
    assert rx.check(payloads[0], 0).status is Status.OK
    assert rx.check(payloads[2], 0).status is Status.OK_SOME_LOST    # one lost
    assert rx.check(payloads[5], 0).status is Status.WRONG_SEQUENCE  # two lost
    assert rx.check(payloads[6], 0).status is Status.OK              # resynchronised
    assert rx.check(payloads[6], 0).status is Status.REPEATED
    assert rx.check(payloads[4], 0).status is Status.WRONG_SEQUENCE  # went back


def test_every_single_bit_flip_is_wrong_crc():
    (payload,) = frames(1)
    for bit in range(64):
        bad = bytearray(payload)
        bad[bit // 8] ^= 1 << (bit % 8)
        rx = E2EReceiver(DATA_ID)
        assert rx.check(bytes(bad), 0).status is Status.WRONG_CRC, bit


def test_wrong_data_id_is_wrong_crc_and_never_valid():
    rx = E2EReceiver(DATA_ID)
    results = feed(rx, frames(30, data_id=DATA_ID + 1))
    assert {r.status for r in results} == {Status.WRONG_CRC}
    assert not any(r.usable for r in results)
    assert rx.state is E2EState.INVALID


def test_forged_counter_15_is_not_accepted():
    data = bytearray(8)
    data[1] = 0x0F
    e2e.p01.e2e_p01_protect(data, DATA_ID, increment_counter=False)
    assert not crc_ok(data, DATA_ID)  # the package refuses counter 15 whatever the CRC
    rx = E2EReceiver(DATA_ID)
    assert rx.check(bytes(data), 0).status is Status.WRONG_CRC


# --- stuck and replayed counters: nothing applied ---------------------------------------

def test_stuck_frame_replayed_is_never_applied_and_invalidates_the_stream():
    rx = E2EReceiver(DATA_ID)
    live = frames(10)
    assert feed(rx, live)[-1].state is E2EState.VALID
    replays = [rx.check(live[-1], 1.0 + i) for i in range(20)]
    assert {r.status for r in replays} == {Status.REPEATED}
    assert sum(r.usable for r in replays) == 0
    assert rx.state is E2EState.INVALID


def test_stuck_counter_with_changing_payload_is_never_applied():
    rx = E2EReceiver(DATA_ID)
    feed(rx, frames(10))
    sender = E2ESender(DATA_ID, first_counter=counter_of(frames(10)[-1]))
    applied = 0
    for i in range(20):
        sender.counter = counter_of(frames(10)[-1])  # a transmitter that stopped counting
        data = bytearray(8)
        data[3] = i
        sender.protect(data)
        applied += rx.check(bytes(data), 1.0).usable
    assert applied == 0 and rx.state is E2EState.INVALID


def test_old_frames_interleaved_with_the_live_stream_are_never_applied():
    rx = E2EReceiver(DATA_ID)
    recorded = frames(60)
    feed(rx, recorded[:30])
    replay_applied = 0
    for k in range(30, 60):
        rx.check(recorded[k], 0.0)
        replay_applied += rx.check(recorded[k - 5], 0.0).usable
    assert replay_applied == 0
    assert rx.state is E2EState.INVALID


def test_recovery_needs_fresh_counters():
    config = E2EConfig()
    rx = E2EReceiver(DATA_ID, config)
    live = frames(60)
    feed(rx, live[:10])
    for _ in range(config.window_size):
        rx.check(live[9], 0.0)
    assert rx.state is E2EState.INVALID
    results = feed(rx, live[10:30])
    first_valid = next(i for i, r in enumerate(results) if r.state is E2EState.VALID)
    assert first_valid + 1 == config.min_ok_invalid
    assert not any(r.usable for r in results[:first_valid])


# --- state machine ----------------------------------------------------------------------

OK, LOST, REP, SEQ, CRC, NONE = (Status.OK, Status.OK_SOME_LOST, Status.REPEATED, Status.WRONG_SEQUENCE,
                                 Status.WRONG_CRC, Status.NO_NEW_DATA)
CONFIG = E2EConfig(window_size=5, min_ok_init=2, max_error_init=0, min_ok_valid=2, max_error_valid=1,
                   min_ok_invalid=3, max_error_invalid=0)


@pytest.mark.parametrize("state, window, expected", [
    (E2EState.INIT, [OK], E2EState.INIT),
    (E2EState.INIT, [OK, LOST], E2EState.VALID),
    (E2EState.INIT, [OK, REP, REP, REP, REP], E2EState.INIT),
    (E2EState.INIT, [OK, CRC], E2EState.INVALID),
    (E2EState.VALID, [OK, OK, SEQ, OK, OK], E2EState.VALID),
    (E2EState.VALID, [OK, OK, SEQ, CRC, OK], E2EState.INVALID),
    (E2EState.VALID, [OK, REP, REP, NONE, REP], E2EState.INVALID),
    (E2EState.VALID, [REP, OK, REP, OK, NONE], E2EState.VALID),
    (E2EState.INVALID, [CRC, OK, OK, OK, OK], E2EState.INVALID),
    (E2EState.INVALID, [REP, OK, OK, OK, NONE], E2EState.VALID),
    (E2EState.INVALID, [OK, OK], E2EState.INVALID),
])
def test_state_machine_transitions(state, window, expected):
    assert next_state(state, window, CONFIG) is expected


def test_no_new_data_after_timeout_only():
    rx = E2EReceiver(DATA_ID, E2EConfig(no_data_timeout_s=0.05), now_s=0.0)
    feed(rx, frames(10))
    assert rx.state is E2EState.VALID
    assert rx.poll(0.040) is None
    statuses = [rx.poll(0.1 + 0.002 * i) for i in range(10)]
    assert all(r is not None and r.status is Status.NO_NEW_DATA for r in statuses)
    assert rx.state is E2EState.INVALID


def test_reset_returns_to_init():
    rx = E2EReceiver(DATA_ID)
    feed(rx, frames(10))
    rx.reset(5.0)
    assert rx.state is E2EState.INIT
    assert rx.check(frames(3)[2], 5.0).status is Status.OK  # any authentic counter starts anew


def test_config_loads_from_a_mapping_and_rejects_bad_thresholds():
    config = from_mapping(E2EConfig, {"window_size": 10, "min_ok_valid": 4})
    assert config.window_size == 10 and config.min_ok_valid == 4
    with pytest.raises(ConfigError, match="max_delta_counter: 15 is out of range; allowed: \\[1, 14\\]"):
        from_mapping(E2EConfig, {"max_delta_counter": 15})
    with pytest.raises(ConfigError, match="min_ok_invalid: 9 exceeds window_size 8"):
        E2EConfig(min_ok_invalid=9)
    with pytest.raises(ConfigError, match="unknown key"):
        from_mapping(E2EConfig, {"windw_size": 3})


# --- codec receive path -----------------------------------------------------------------

COMMAND = {"RequestedMode": Mode.ENERGY, "ControllerFault": 0, "Duty": 0.25, "TargetDamping": 2000,
           "PlantStep": 1}


def test_codec_stuck_replayed_corrupted_and_masqueraded_commands_apply_nothing():
    tx, rx = Codec(), Codec(receives=["ControllerCommand"])
    live = [tx.encode("ControllerCommand", COMMAND) for _ in range(10)]
    assert [rx.decode(m).usable for m in live][-1]
    applied = 0
    for _ in range(10):  # replayed
        applied += rx.decode(live[-1]).usable
    corrupted = tx.encode("ControllerCommand", COMMAND)
    corrupted.data[4] ^= 0x10
    verdict = rx.decode(corrupted)
    assert verdict.status is Status.WRONG_CRC and verdict.signals == {}
    applied += verdict.usable
    masquerade = tx.encode("SensorFrame", {"Travel": 0, "SprungAcc": 0, "AccClipped": 0, "TravelClipped": 0,
                                           "SensorFault": 0, "PlantStep": 0})
    masquerade.arbitration_id = tx.frame_id("ControllerCommand")  # right ID, wrong data ID
    applied += rx.decode(masquerade).usable
    assert applied == 0
    assert rx.counters["repeated"] == 10 and rx.counters["wrong_crc"] == 2


def test_codec_counts_and_drops_every_kind_of_bad_frame():
    codec = Codec(receives=["SensorFrame"])
    cmd_id = codec.frame_id("ControllerCommand")
    sensor_id = codec.frame_id("SensorFrame")
    assert codec.decode(can.Message(is_error_frame=True, arbitration_id=sensor_id, is_extended_id=False)) is None
    assert codec.decode(can.Message(is_remote_frame=True, arbitration_id=sensor_id, is_extended_id=False,
                                    dlc=8)) is None
    assert codec.decode(can.Message(arbitration_id=0x7FF, data=bytes(8), is_extended_id=False)) is None
    assert codec.decode(can.Message(arbitration_id=sensor_id, data=bytes(8), is_extended_id=True)) is None
    assert codec.decode(can.Message(arbitration_id=sensor_id, data=bytes(7), is_extended_id=False)) is None
    assert codec.decode(can.Message(arbitration_id=sensor_id, data=bytes(12), is_extended_id=False,
                                    is_fd=True)) is None
    assert codec.decode(can.Message(arbitration_id=cmd_id, data=bytes(8), is_extended_id=False)) is None
    assert dict(codec.counters) == {"error_frame": 1, "remote_frame": 1, "unknown_id": 2, "wrong_dlc": 2,
                                    "ignored": 1}


def test_codec_poll_reports_silent_streams():
    clock = FakeClock(0.0)
    codec = Codec(receives=["SensorFrame"], clock=clock)
    clock.now_s = 1.0
    # A stream that never started stays INIT: nothing to report yet.
    assert codec.poll() == {} and codec.state("SensorFrame") is E2EState.INIT
    frame = Codec().encode("SensorFrame", {"Travel": 0.0, "SprungAcc": 0.0, "AccClipped": 0, "TravelClipped": 0,
                                           "SensorFault": 0, "PlantStep": 0})
    codec.decode(frame)
    clock.now_s = 2.0
    assert set(codec.poll()) == {"SensorFrame"}
    assert codec.counters["no_new_data"] == 1


def test_codec_resets_its_receive_streams_afresh():
    tx, rx = Codec(), Codec(receives=["ControllerCommand", "ControllerHeartbeat"])
    for _ in range(5):
        rx.decode(tx.encode("ControllerCommand", COMMAND))
    assert rx.state("ControllerCommand") is E2EState.VALID
    rx.reset_receivers(1.0, ["ControllerCommand"])
    assert rx.state("ControllerCommand") is E2EState.INIT
    with pytest.raises(FrameError, match="allowed: ControllerCommand, ControllerHeartbeat"):
        rx.reset_receivers(1.0, ["SensorFrame"])


def test_rate_limited_log_suppresses_and_reports_counts(caplog):
    clock = FakeClock(0.0)
    log = RateLimitedLog(logging.getLogger("test.ratelog"), interval_s=1.0, clock=clock)
    with caplog.at_level(logging.WARNING, logger="test.ratelog"):
        emitted = [log("k", logging.WARNING, "bad frame %d", i) for i in range(5)]
        clock.now_s = 1.5
        emitted.append(log("k", logging.WARNING, "bad frame %d", 5))
        emitted.append(log("other", logging.WARNING, "other"))
    assert emitted == [True, False, False, False, False, True, True]
    assert [r.getMessage() for r in caplog.records] == ["bad frame 0", "bad frame 5 (4 similar suppressed)",
                                                         "other"]


# --- fuzz: random frames on every DBC ID and random IDs ---------------------------------

DB = load_database()
DBC_IDS = [m.frame_id for m in DB.messages]


@st.composite
def random_frames(draw):
    kind = draw(st.sampled_from(["dbc", "dbc", "dbc", "random", "error"]))
    arbitration_id = draw(st.sampled_from(DBC_IDS)) if kind != "random" else draw(st.integers(0, 0x1FFFFFFF))
    extended = arbitration_id > 0x7FF or (kind == "random" and draw(st.booleans()))
    length = draw(st.sampled_from([8, 8, 8, 0, 1, 7])) if kind != "random" else draw(st.integers(0, 8))
    data = draw(st.binary(min_size=length, max_size=length))
    return can.Message(arbitration_id=arbitration_id, is_extended_id=extended, data=data,
                       is_error_frame=kind == "error", is_remote_frame=draw(st.booleans()) and kind == "random")


FUZZ_CODEC = Codec()
FUZZ_TX = Codec()
GENUINE = {
    "ControllerCommand": COMMAND,
    "SensorFrame": {"Travel": 0.01, "SprungAcc": 1.0, "AccClipped": 0, "TravelClipped": 0, "SensorFault": 0,
                    "PlantStep": 7},
    "ActuatorStatus": {"Mode": Mode.ENERGY, "FaultBits": 0, "AppliedDuty": 0.25, "MotorSpeed": 10.0,
                       "MotorCurrent": 2.0, "DcVoltage": 24.0, "StorageSoc": 0.5},
    "ControllerHeartbeat": {"State": 1, "PeriodErrorP99Us": 10, "PeriodErrorMaxUs": 50, "Overruns": 0,
                            "FaultBits": 0},
}


@settings(max_examples=2500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(frame=random_frames(), interleave=st.sampled_from(list(GENUINE)))
def test_fuzz_random_frames_never_raise_and_bad_checks_are_never_applied(frame, interleave):
    # Keep a genuine stream going so the receivers are VALID and a forged frame *could* be applied.
    FUZZ_CODEC.decode(FUZZ_TX.encode(interleave, GENUINE[interleave]))
    errors_before = FUZZ_CODEC.counters["error_frame"]
    verdict = FUZZ_CODEC.decode(frame)
    if frame.is_error_frame:
        assert verdict is None and FUZZ_CODEC.counters["error_frame"] == errors_before + 1
        return
    if verdict is None:
        return
    message = DB.get_message_by_frame_id(frame.arbitration_id)
    assert not frame.is_extended_id and len(frame.data) == message.length
    if verdict.usable:
        assert crc_ok(frame.data, FUZZ_CODEC.data_id(verdict.name))
        for sig in message.signals:
            if sig.name in verdict.signals:
                assert sig.minimum <= verdict.signals[sig.name] <= sig.maximum
        if verdict.name == "ControllerCommand":
            assert 0.0 <= verdict.signals["Duty"] <= 1.0
    if verdict.status is Status.WRONG_CRC:
        assert verdict.signals == {} and not verdict.usable
