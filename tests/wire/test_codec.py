"""The codec: DBC round trips, range errors that name the signal, counted drops, angle unwrap."""

from __future__ import annotations

import math

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_model.geometry import STEERED, WHEELS
from wire.codec import (
    DRIVE_ANGLE_SPAN_RAD,
    DRIVE_CMD,
    DRIVE_STATUS,
    STEER_CMD,
    STEER_STATUS,
    AngleUnwrapper,
    Codec,
    DbcError,
    EncodeError,
    wrap_drive_angle,
)

_SHARED = Codec()


@pytest.fixture(scope="module")
def codec() -> Codec:
    return _SHARED


def test_name_maps_follow_geometry_order() -> None:
    assert list(DRIVE_CMD) == list(WHEELS)
    assert list(STEER_CMD) == list(STEERED)
    assert DRIVE_CMD["LF"] == "DRIVE_CMD_LF"
    assert DRIVE_STATUS["RR"] == "DRIVE_STATUS_RR"
    assert STEER_STATUS["LR"] == "STEER_STATUS_LR"


def test_frame_ids_and_estop_lowest(codec: Codec) -> None:
    assert codec.frame_id("SYNC") == 0x010
    assert codec.frame_id("ESTOP") == 0
    assert min(codec.frame_id(n) for n in codec.message_names) == codec.frame_id("ESTOP")
    assert all(codec.frame_id(n) < 0x800 for n in codec.message_names)
    with pytest.raises(KeyError, match="NOPE"):
        codec.frame_id("NOPE")


def test_drive_cmd_round_trip(codec: Codec) -> None:
    msg = codec.encode("DRIVE_CMD_LF", {"RATE_CMD": 0.1, "ENABLE": 1, "TICK": 7})
    assert isinstance(msg, can.Message)
    assert msg.arbitration_id == 0x020 and not msg.is_extended_id and msg.dlc == 6
    decoded = codec.decode(msg)
    assert decoded is not None
    assert decoded.name == "DRIVE_CMD_LF" and decoded.frame_id == 0x020
    assert decoded.signals["RATE_CMD"] == pytest.approx(0.1, abs=1e-4)
    assert decoded.signals["ENABLE"] == 1 and isinstance(decoded.signals["ENABLE"], int)
    assert decoded.signals["TICK"] == 7 and isinstance(decoded.signals["TICK"], int)
    assert codec.stats.decoded >= 1


@given(
    angle=st.floats(-21474.0, 21474.0),
    rate=st.floats(-3.2768, 3.2767),
    current=st.floats(0.0, 12.75),
    fault=st.integers(0, 255),
)
def test_drive_status_round_trip_within_one_count(
    angle: float, rate: float, current: float, fault: int
) -> None:
    codec = _SHARED
    msg = codec.encode("DRIVE_STATUS_RM", {"ANGLE": angle, "RATE": rate, "CURRENT": current, "FAULT": fault})
    decoded = codec.decode(msg)
    assert decoded is not None
    assert decoded.signals["ANGLE"] == pytest.approx(angle, rel=0, abs=5.1e-6)  # nearest count
    assert decoded.signals["RATE"] == pytest.approx(rate, rel=0, abs=5.1e-5)
    assert decoded.signals["CURRENT"] == pytest.approx(current, rel=0, abs=0.0251)
    assert decoded.signals["FAULT"] == fault


def test_out_of_range_names_message_signal_value_range(codec: Codec) -> None:
    with pytest.raises(EncodeError) as info:
        codec.encode("DRIVE_CMD_LF", {"RATE_CMD": 5.0, "ENABLE": 1, "TICK": 0})
    text = str(info.value)
    assert "DRIVE_CMD_LF" in text and "RATE_CMD" in text and "5.0" in text
    assert "-3.2768" in text and "3.2767" in text


def test_nan_missing_and_unknown_signals_rejected(codec: Codec) -> None:
    with pytest.raises(EncodeError, match="RATE_CMD"):
        codec.encode("DRIVE_CMD_LF", {"RATE_CMD": math.nan, "ENABLE": 1, "TICK": 0})
    with pytest.raises(EncodeError, match="TICK is missing"):
        codec.encode("DRIVE_CMD_LF", {"RATE_CMD": 0.0, "ENABLE": 1})
    with pytest.raises(EncodeError, match="RATE"):
        codec.encode("DRIVE_CMD_LF", {"RATE": 0.0, "RATE_CMD": 0.0, "ENABLE": 1, "TICK": 0})
    with pytest.raises(EncodeError, match="unknown message 'DRIVE_CMD_XX'"):
        codec.encode("DRIVE_CMD_XX", {})
    with pytest.raises(EncodeError, match="not a number"):
        codec.encode("DRIVE_CMD_LF", {"RATE_CMD": "fast", "ENABLE": 1, "TICK": 0})


def test_decode_drops_are_counted_never_raised() -> None:
    codec = Codec()
    assert codec.decode(can.Message(arbitration_id=0x5FF, data=b"\x00" * 8, is_extended_id=False)) is None
    assert codec.decode(can.Message(arbitration_id=0x020, data=b"\x00" * 6, is_extended_id=True)) is None
    assert codec.decode(can.Message(arbitration_id=0x020, data=b"\x00\x01", is_extended_id=False)) is None
    assert (
        codec.decode(can.Message(arbitration_id=0x100, data=b"\x00" * 9, is_extended_id=False, check=False))
        is None
    )
    assert codec.stats.unknown_id == 2
    assert codec.stats.bad_length == 2
    assert codec.stats.decoded == 0
    assert codec.stats.as_dict()["unknown_id"] == 2


def test_missing_dbc_names_the_path(tmp_path) -> None:
    path = tmp_path / "absent.dbc"
    with pytest.raises(DbcError, match="absent.dbc"):
        Codec(str(path))


def test_unparsable_dbc_names_the_path(tmp_path) -> None:
    path = tmp_path / "broken.dbc"
    path.write_text('BO_ 16 SYNC: 8 VSTB\n SG_ TICK : 0|99@1+ (1,0) [0|1] "" GATEWAY\n')
    with pytest.raises(DbcError, match="broken.dbc"):
        Codec(str(path))


def test_wrap_keeps_angle_encodable(codec: Codec) -> None:
    big = 30000.0
    wrapped = wrap_drive_angle(big)
    assert wrapped == pytest.approx(big - DRIVE_ANGLE_SPAN_RAD, rel=0, abs=1e-5)
    msg = codec.encode("DRIVE_STATUS_LF", {"ANGLE": wrapped, "RATE": 0.0, "CURRENT": 0.0, "FAULT": 0})
    assert codec.decode(msg) is not None


def test_unwrapper_follows_a_wheel_past_the_wire_range(codec: Codec) -> None:
    unwrapper = AngleUnwrapper()
    true_angle = 21000.0
    results = []
    for _step in range(12):  # 12 x 150 rad crosses +21474.8 rad where the wire value wraps
        msg = codec.encode(
            "DRIVE_STATUS_LF",
            {"ANGLE": wrap_drive_angle(true_angle), "RATE": 0.0, "CURRENT": 0.0, "FAULT": 0},
        )
        decoded = codec.decode(msg)
        assert decoded is not None
        results.append((true_angle, unwrapper.unwrap("LF", decoded.signals["ANGLE"])))
        true_angle += 150.0
    assert any(wire < 0 for wire in [wrap_drive_angle(t) for t, _ in results])
    for true_value, unwrapped in results:
        assert unwrapped == pytest.approx(true_value, rel=0, abs=1e-5)


def test_unwrapper_backwards_and_per_wheel() -> None:
    unwrapper = AngleUnwrapper()
    assert unwrapper.unwrap("LF", -21474.0) == pytest.approx(-21474.0, rel=0, abs=1e-5)
    assert unwrapper.unwrap("LF", wrap_drive_angle(-21475.0)) == pytest.approx(-21475.0, rel=0, abs=1e-5)
    assert unwrapper.unwrap("RF", 5.0) == pytest.approx(5.0, rel=0, abs=1e-5)
    unwrapper.reset("LF")
    assert unwrapper.unwrap("LF", 1.0) == pytest.approx(1.0, rel=0, abs=1e-5)


# ---- the precompiled layouts give exactly what cantools gives -------------------------------------

_MESSAGES = sorted(_SHARED.message_names)


def _value(signal, draw) -> float | int:
    """A value within the signal's DBC range: integers for integer signals, the ends included."""
    lo, hi = float(signal.minimum), float(signal.maximum)
    if signal.scale == 1 and signal.offset == 0:
        return draw(st.integers(int(lo), int(hi)))
    return draw(st.one_of(st.sampled_from([lo, hi, 0.0]), st.floats(lo, hi, allow_nan=False)))


@given(st.data())
def test_every_message_encodes_to_the_bytes_cantools_gives(data) -> None:
    name = data.draw(st.sampled_from(_MESSAGES))
    message = _SHARED.database.get_message_by_name(name)
    signals = {s.name: _value(s, data.draw) for s in message.signals}
    ours = bytes(_SHARED.encode(name, signals).data)
    assert ours == message.encode(signals, scaling=True, padding=False, strict=False), (name, signals)


@given(st.sampled_from(_MESSAGES), st.data())
def test_every_message_decodes_to_the_values_cantools_gives(name, data) -> None:
    message = _SHARED.database.get_message_by_name(name)
    payload = data.draw(st.binary(min_size=message.length, max_size=message.length))
    frame = can.Message(arbitration_id=message.frame_id, data=payload, is_extended_id=False)
    ours = _SHARED.decode(frame)
    theirs = message.decode(payload, decode_choices=False, scaling=True)
    assert ours is not None and ours.signals == theirs
    assert {k: type(v) for k, v in ours.signals.items()} == {k: type(v) for k, v in theirs.items()}


def test_every_message_of_the_dbc_has_a_precompiled_layout() -> None:
    """The VSTB DBC is all little-endian integer signals: none falls back to cantools per frame."""
    assert [name for name in _MESSAGES if _SHARED._by_name[name].fields is None] == []
