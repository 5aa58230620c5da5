"""Fuzzing at the wire: random CAN frames through the codec, random bytes through the MAVLink parser.

tests/wire has the hand-picked cases (one unknown ID, one short frame, one fake header); these
throw arbitrary input and check the invariants: nothing raises, every frame is counted exactly
once, what decodes is a known message with every signal inside its DBC range, and a valid IMU
packet is still found inside any junk around it.
"""

from __future__ import annotations

import math
import struct

import can
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from firmware_model.interface import ImuSample, VoFix
from wire.codec import Codec
from wire.imu_link import ImuLinkStats, ImuReceiver

CODEC = Codec()
KNOWN_IDS = sorted(CODEC.frame_id(name) for name in CODEC.message_names)


def _ranges() -> dict[str, dict[str, tuple[float, float]]]:
    """Per message name: per signal, the range any raw bit pattern can decode to (scale/offset)."""
    out: dict[str, dict[str, tuple[float, float]]] = {}
    for message in CODEC.database.messages:  # the DBC as cantools parsed it
        out[message.name] = {}
        for signal in message.signals:
            bits = signal.length
            if signal.is_signed:
                raw_lo, raw_hi = -(1 << (bits - 1)), (1 << (bits - 1)) - 1
            else:
                raw_lo, raw_hi = 0, (1 << bits) - 1
            a = raw_lo * signal.scale + signal.offset
            b = raw_hi * signal.scale + signal.offset
            out[message.name][signal.name] = (min(a, b), max(a, b))
    return out


RANGES = _ranges()

frames = st.builds(
    lambda arbitration_id, extended, data: (arbitration_id, extended, data),
    st.one_of(st.sampled_from(KNOWN_IDS), st.integers(0, 0x7FF), st.integers(0, 0x1FFFFFFF)),
    st.booleans(),
    st.binary(min_size=0, max_size=8),
)


@settings(max_examples=300, deadline=None)
@given(batch=st.lists(frames, min_size=1, max_size=40))
def test_random_frames_are_counted_once_and_decode_only_to_known_in_range_values(batch) -> None:
    codec = CODEC
    before = codec.stats.as_dict()
    ranges = RANGES
    decoded = 0
    for arbitration_id, extended, data in batch:
        extended = extended or arbitration_id > 0x7FF
        msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=extended, check=False)
        result = codec.decode(msg)  # must never raise
        if result is None:
            continue
        decoded += 1
        assert not extended and result.frame_id == arbitration_id
        assert codec.frame_id(result.name) == arbitration_id
        assert len(data) == msg.dlc
        for name, value in result.signals.items():
            lo, hi = ranges[result.name][name]
            assert math.isfinite(float(value)) and lo - 1e-9 <= float(value) <= hi + 1e-9, (result.name, name)
    after = codec.stats.as_dict()
    delta = {key: after[key] - before[key] for key in after}
    assert delta["decoded"] == decoded
    assert delta["decoded"] + delta["unknown_id"] + delta["bad_length"] + delta["bad_data"] == len(batch)


@settings(max_examples=200, deadline=None)
@given(arbitration_id=st.sampled_from(KNOWN_IDS), data=st.binary(min_size=0, max_size=8))
def test_a_known_id_decodes_exactly_when_its_length_is_right(arbitration_id: int, data: bytes) -> None:
    name = CODEC.name_of(arbitration_id)
    length = CODEC.database.get_message_by_name(name).length
    bad_before = CODEC.stats.bad_length
    result = CODEC.decode(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))
    if len(data) == length:
        assert result is not None and result.name == name
    else:
        assert result is None and CODEC.stats.bad_length == bad_before + 1


# ---------------------------------------------------------------- MAVLink bytes

_MAV = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)


def _imu_packet(time_usec: int, zgyro: float) -> bytes:
    return _MAV.highres_imu_encode(time_usec, 0.0, 0.0, -9.81, 0.0, 0.0, zgyro, 0, 0, 0, 0, 0, 0, 0,
                                   0x3F).pack(_MAV)


class _FeedOnly(ImuReceiver):
    """ImuReceiver's parser without its socket (feed() is the whole parser)."""

    def __init__(self) -> None:  # no socket: only feed() is used
        self._mav = mavlink2.MAVLink(None)
        self._attitude_by_ms: dict[int, tuple[float, float]] = {}
        self._latest_attitude = (0.0, 0.0)
        self.stats = ImuLinkStats()

    def close(self) -> None:
        pass


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.binary(min_size=0, max_size=600))
def test_random_bytes_never_raise_and_the_counters_agree_with_the_output(data: bytes) -> None:
    rx = _FeedOnly()
    out: list[ImuSample | VoFix] = []
    rx.feed(data, out)
    s = rx.stats
    assert s.imu + s.vo <= s.packets
    assert len(out) == s.imu + s.vo
    for item in out:  # whatever random bytes happened to form must still be a well-typed sample
        assert isinstance(item, ImuSample | VoFix)
    assert s.junk_bytes <= len(data)


junk_without_marker = st.binary(max_size=200).map(lambda b: b.replace(b"\xfd", b"\x00"))


@settings(max_examples=200, deadline=None)
@given(prefix=junk_without_marker, suffix=junk_without_marker,
       time_usec=st.integers(0, 2**40), zgyro=st.floats(-10.0, 10.0))
def test_a_valid_packet_inside_junk_is_recovered_exactly(prefix: bytes, suffix: bytes, time_usec: int,
                                                          zgyro: float) -> None:
    rx = _FeedOnly()
    out: list[ImuSample | VoFix] = []
    rx.feed(prefix + _imu_packet(time_usec, zgyro) + suffix, out)
    assert len(out) == 1 and isinstance(out[0], ImuSample)
    assert out[0].time_s == time_usec * 1e-6
    assert out[0].gyro_rad_s[2] == struct.unpack("<f", struct.pack("<f", zgyro))[0]
    assert rx.stats.junk_bytes == len(prefix) + len(suffix)
    assert rx.stats.bad_crc == 0


@settings(max_examples=200, deadline=None)
@given(junk=st.binary(max_size=120), count=st.integers(1, 6), cut=st.integers(0, 40))
def test_packets_after_arbitrary_junk_and_a_torn_packet_are_all_recovered(junk: bytes, count: int,
                                                                           cut: int) -> None:
    """Junk (markers allowed) and a packet cut short, then `count` valid packets: all `count` come out."""
    torn = _imu_packet(999, 0.5)[: max(1, min(cut, 40))]
    valid = b"".join(_imu_packet(1000 * (i + 1), 0.01 * i) for i in range(count))
    rx = _FeedOnly()
    out: list[ImuSample | VoFix] = []
    rx.feed(junk + torn + valid, out)
    times = [round(x.time_s * 1e6) for x in out if isinstance(x, ImuSample)]
    assert times[-count:] == [1000 * (i + 1) for i in range(count)]
