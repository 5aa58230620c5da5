"""The MAVLink IMU link: values survive, junk and bad CRC are counted and skipped, types filtered."""

from __future__ import annotations

import select
import struct
from collections.abc import Callable, Iterator

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from firmware_model import geometry
from firmware_model.interface import ImuSample, VoFix
from wire.imu_link import ImuLinkError, ImuReceiver, ImuSender, MavlinkForward


@pytest.fixture
def link(free_port: Callable[[], int]) -> Iterator[tuple[ImuSender, ImuReceiver]]:
    port = free_port()
    receiver = ImuReceiver(port)
    sender = ImuSender(port)
    try:
        yield sender, receiver
    finally:
        sender.close()
        receiver.close()


def _drain(receiver: ImuReceiver, datagrams: int) -> list[ImuSample | VoFix]:
    """Poll until `datagrams` datagrams have arrived (bounded by select, not by sleeping)."""
    out: list[ImuSample | VoFix] = []
    for _attempt in range(200):
        if receiver.stats.datagrams >= datagrams:
            break
        select.select([receiver.fileno()], [], [], 0.05)
        out.extend(receiver.poll())
    return out


def _packet(index: int) -> ImuSample:
    return ImuSample(
        time_s=index * 0.125,
        gyro_rad_s=(0.01 * index, -0.02, 0.25),
        accel_m_s2=(0.1, 0.0, -3.71),
        roll_rad=0.05,
        pitch_rad=-0.1 * index,
    )


def test_imu_and_vo_values_round_trip(link: tuple[ImuSender, ImuReceiver]) -> None:
    sender, receiver = link
    for i in range(3):
        sender.send_imu(_packet(i), yaw_rad=0.3)
    sender.send_vo_fix(VoFix(time_s=4.5, x_m=12.25, y_m=-3.5, heading_rad=1.25))
    got = _drain(receiver, 7)
    imu = [g for g in got if isinstance(g, ImuSample)]
    vo = [g for g in got if isinstance(g, VoFix)]
    assert len(imu) == 3 and len(vo) == 1
    assert imu[2].time_s == pytest.approx(0.25)
    assert imu[2].gyro_rad_s == pytest.approx((0.02, -0.02, 0.25), abs=1e-6)
    assert imu[2].accel_m_s2 == pytest.approx((0.1, 0.0, -3.71), abs=1e-6)
    assert imu[2].pitch_rad == pytest.approx(-0.2, abs=1e-6)  # paired with its own ATTITUDE
    assert imu[2].roll_rad == pytest.approx(0.05, abs=1e-6)
    assert (vo[0].time_s, vo[0].x_m, vo[0].y_m) == (pytest.approx(4.5), 12.25, -3.5)
    assert vo[0].heading_rad == pytest.approx(1.25, abs=1e-6)
    assert receiver.count == 3
    assert receiver.stats.attitude == 3 and receiver.stats.vo == 1
    assert receiver.stats.junk_bytes == 0 and receiver.stats.bad_crc == 0


def test_junk_is_counted_and_skipped(link: tuple[ImuSender, ImuReceiver]) -> None:
    sender, receiver = link
    sender.send_raw(b"\x00\x11junk!")
    sender.send_imu(_packet(1))
    got = _drain(receiver, 3)
    assert [g.time_s for g in got] == [pytest.approx(0.125)]
    assert receiver.stats.junk_bytes == 7


def test_fake_header_does_not_swallow_following_packets(link: tuple[ImuSender, ImuReceiver]) -> None:
    """Junk that starts like a MAVLink 2 header (claiming a long HIGHRES_IMU) in the same datagram
    as eight valid packets: every valid packet is recovered, the fake one counts as bad CRC."""
    sender, receiver = link
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    fake = (
        bytes([0xFD, 62, 0, 0, 0, 1, 1])
        + struct.pack("<I", mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU)[:3]
        + b"\x07" * 4
    )
    valid = b""
    for i in range(8):
        message = mav.highres_imu_encode(i * 125000, 0, 0, -3.71, 0, 0, 0.1 * i, 0, 0, 0, 0, 0, 0, 0, 0x3F)
        valid += message.pack(mav)
    sender.send_raw(fake + valid)
    got = _drain(receiver, 1)
    assert len(got) == 8
    assert [g.time_s for g in got] == [pytest.approx(i * 0.125) for i in range(8)]
    assert receiver.stats.bad_crc >= 1
    assert receiver.count == 8


def test_bad_crc_dropped(link: tuple[ImuSender, ImuReceiver]) -> None:
    sender, receiver = link
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    packet = bytearray(mav.highres_imu_encode(1000, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x3F).pack(mav))
    packet[-1] ^= 0xFF
    sender.send_raw(bytes(packet))
    sender.send_imu(_packet(2))
    got = _drain(receiver, 3)
    assert len(got) == 1 and got[0].time_s == pytest.approx(0.25)
    assert receiver.stats.bad_crc >= 1
    assert receiver.count == 1


def test_other_and_unknown_types_ignored_and_a_heartbeat_counted(link: tuple[ImuSender, ImuReceiver]) -> None:
    sender, receiver = link
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    heartbeat = mav.heartbeat_encode(mavlink2.MAV_TYPE_GROUND_ROVER, 0, 0, 0, 0).pack(mav)
    # a frame naming message ID 0xABCDE, which the common dialect does not have (no CRC check possible)
    unknown = bytes([0xFD, 4, 0, 0, 0, 1, 1, 0xDE, 0xBC, 0x0A]) + b"\x01\x02\x03\x04" + b"\x00\x00"
    sender.send_raw(heartbeat)
    sender.send_raw(unknown)
    sender.send_imu(_packet(3))
    got = _drain(receiver, 4)
    assert len(got) == 1 and isinstance(got[0], ImuSample)
    assert receiver.stats.ignored_types == 1
    assert receiver.stats.heartbeat == 1
    assert receiver.count == 1


def test_port_in_use_is_a_clear_error(link: tuple[ImuSender, ImuReceiver]) -> None:
    _sender, receiver = link
    with pytest.raises(ImuLinkError, match="already in use.*another --imu"):
        ImuReceiver(receiver.port)
    with pytest.raises(ImuLinkError, match="not a port number"):
        ImuReceiver(70000)


def test_poll_never_blocks_when_empty(link: tuple[ImuSender, ImuReceiver]) -> None:
    _sender, receiver = link
    assert receiver.poll() == []
    assert receiver.stats.datagrams == 0


def test_heartbeat_names_a_ground_rover_from_the_autopilot_and_the_imu_component(free_port) -> None:
    port = free_port()
    with ImuReceiver(port, keep_raw=True) as receiver, ImuSender(port) as sender:
        sender.send_heartbeat()
        sender.send_imu(_packet(1))
        _drain(receiver, 4)
        raw = receiver.take_raw()
        assert receiver.take_raw() == []  # taken once
    assert receiver.stats.heartbeat == 2 and receiver.count == 1
    assert len(raw) == 4  # 2 heartbeats, ATTITUDE, HIGHRES_IMU: every accepted frame, byte for byte
    parser = mavlink2.MAVLink(None)
    decoded = [parser.decode(bytearray(frame)) for frame in raw]
    assert [m.get_type() for m in decoded] == ["HEARTBEAT", "HEARTBEAT", "ATTITUDE", "HIGHRES_IMU"]
    vehicle, imu = decoded[0], decoded[1]
    assert (vehicle.get_srcSystem(), vehicle.get_srcComponent()) == (1, mavlink2.MAV_COMP_ID_AUTOPILOT1)
    assert vehicle.type == mavlink2.MAV_TYPE_GROUND_ROVER
    assert vehicle.autopilot == mavlink2.MAV_AUTOPILOT_GENERIC
    assert vehicle.system_status == mavlink2.MAV_STATE_ACTIVE
    assert (imu.get_srcSystem(), imu.get_srcComponent()) == (1, mavlink2.MAV_COMP_ID_IMU)
    assert imu.autopilot == mavlink2.MAV_AUTOPILOT_INVALID


def test_raw_frames_keep_only_accepted_packets(free_port) -> None:
    port = free_port()
    with ImuReceiver(port, keep_raw=True) as receiver, ImuSender(port) as sender:
        mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        bad = bytearray(mav.highres_imu_encode(1000, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x3F).pack(mav))
        bad[-1] ^= 0xFF
        sender.send_raw(b"\x00junk\xfd\x01")
        sender.send_raw(bytes(bad))
        sender.send_vo_fix(VoFix(time_s=1.0, x_m=1.0, y_m=2.0, heading_rad=0.5))
        _drain(receiver, 3)
        raw = receiver.take_raw()
    assert receiver.stats.bad_crc >= 1 and receiver.stats.junk_bytes > 0
    assert len(raw) == 1
    assert mavlink2.MAVLink(None).decode(bytearray(raw[0])).get_type() == "VISION_POSITION_ESTIMATE"


def test_a_forward_port_must_be_a_port() -> None:
    with pytest.raises(ImuLinkError, match="not a port number"):
        MavlinkForward(70000)


def test_values_no_sensor_could_send_are_counted_and_dropped(link: tuple[ImuSender, ImuReceiver]) -> None:
    """A gyro rate beyond full scale, a non-finite acceleration, an attitude beyond 2 pi and a VO fix beyond
    the site are well-formed MAVLink but not measurements: each is counted in `implausible` and dropped,
    and a good packet after them still arrives."""
    sender, receiver = link
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    full_scale = geometry.IMU_GYRO_RANGE_RAD_S
    bad = [
        mav.highres_imu_encode(1000, 0, 0, 0, 0, 0, 1e20, 0, 0, 0, 0, 0, 0, 0, 0x3F),
        mav.highres_imu_encode(1000, 0, 0, 0, 0, -1.01 * full_scale, 0, 0, 0, 0, 0, 0, 0, 0, 0x3F),
        mav.highres_imu_encode(1000, float("nan"), 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x3F),
        mav.attitude_encode(1, 1e30, 0.0, 0.0, 0, 0, 0),
        mav.vision_position_estimate_encode(1000, 2.0 * geometry.MAX_SITE_COORD_M, 0.0, 0, 0, 0, 0.0),
        mav.vision_position_estimate_encode(1000, 1.0, 1.0, 0, 0, 0, 100.0),
    ]
    for message in bad:
        sender.send_raw(message.pack(mav))
    in_range = mav.highres_imu_encode(2000, 0, 0, -3.71, 0, 0, 0.99 * full_scale, 0, 0, 0, 0, 0, 0, 0, 0x3F)
    sender.send_raw(in_range.pack(mav))
    got = _drain(receiver, len(bad) + 1)
    assert receiver.stats.implausible == len(bad)
    assert len(got) == 1 and isinstance(got[0], ImuSample)
    assert got[0].gyro_rad_s[2] == pytest.approx(0.99 * full_scale, rel=1e-6)
    assert receiver.stats.imu == 1 and receiver.stats.attitude == 0 and receiver.stats.vo == 0
