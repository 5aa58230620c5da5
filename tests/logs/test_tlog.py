"""Raw MAVLink in the MCAP and `vstb review LOG --export-tlog FILE`: pymavlink reads it back frame for
frame."""

from __future__ import annotations

import json
import select
from pathlib import Path

import pytest
from mcap.reader import make_reader
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from firmware_model.interface import ImuSample, VoFix
from logs import schemas
from logs.errors import LogInputError
from logs.export import export_tlog
from logs.recorder import Recorder
from vstb.cli import main as vstb_main
from wire.imu_link import ImuReceiver, ImuSender

T0_NS = 1_797_000_000_123_456_000


def _recorded_link(path: Path, port: int) -> list[tuple[int, bytes]]:
    """Heartbeats, IMU samples, a VO fix, junk and a bad-CRC frame over a real UDP link, kept raw and
    recorded as the gateway does; returns what was recorded: (wall ns, frame bytes)."""
    recorded: list[tuple[int, bytes]] = []
    with ImuReceiver(port, keep_raw=True) as rx, ImuSender(port) as tx, Recorder(path) as rec:
        tx.send_heartbeat()
        for k in range(4):
            tx.send_imu(ImuSample(time_s=k * 0.125, gyro_rad_s=(0.0, 0.0, 0.1 * k),
                                  accel_m_s2=(0.0, 0.0, -3.71)))
        tx.send_raw(b"\xfd\x09junk that is not a frame")
        bad = bytearray(tx._mav.attitude_encode(1, 0, 0, 0, 0, 0, 0).pack(tx._mav))
        bad[-2] ^= 0x55
        tx.send_raw(bytes(bad))
        tx.send_vo_fix(VoFix(time_s=0.5, x_m=1.5, y_m=-0.25, heading_rad=0.75))
        tx.send_heartbeat()
        for _ in range(200):
            if rx.stats.datagrams >= 15:
                break
            select.select([rx.fileno()], [], [], 0.05)
            rx.poll()
        assert rx.stats.bad_crc >= 1 and rx.stats.junk_bytes > 0  # counted and dropped
        for i, frame in enumerate(rx.take_raw()):
            wall_ns = T0_NS + i * 1_000_123  # distinct, with sub-us digits the tlog's us truncate
            rec.record("/mavlink/raw", schemas.mavlink_raw(frame, 0.125 * i, wall_ns), log_time_ns=wall_ns)
            recorded.append((wall_ns, frame))
    return recorded


def test_export_tlog_reads_back_frame_for_frame_with_pymavlink(tmp_path, free_port, capsys) -> None:
    log = tmp_path / "run.mcap"
    recorded = _recorded_link(log, free_port())
    assert len(recorded) == 4 + 2 * 4 + 1  # 2 heartbeats x 2 components, ATTITUDE+HIGHRES_IMU x4, VO
    out = tmp_path / "run.tlog"
    assert vstb_main(["review", str(log), "--export-tlog", str(out)]) == 0
    assert f"exported {len(recorded)} MAVLink frames" in capsys.readouterr().out

    conn = mavutil.mavlink_connection(str(out))
    read = []
    while (msg := conn.recv_match()) is not None:
        read.append(msg)
    conn.close()
    assert [bytes(m.get_msgbuf()) for m in read] == [frame for _, frame in recorded]
    expected_s = [(ns // 1000) * 1e-6 for ns, _ in recorded]
    assert [m._timestamp for m in read] == pytest.approx(expected_s, abs=1e-7)
    types = [m.get_type() for m in read]
    assert types[:2] == ["HEARTBEAT", "HEARTBEAT"] and types.count("HIGHRES_IMU") == 4
    assert read[0].type == mavutil.mavlink.MAV_TYPE_GROUND_ROVER and read[0].get_srcComponent() == 1
    vo = next(m for m in read if m.get_type() == "VISION_POSITION_ESTIMATE")
    assert (vo.x, vo.y, vo.yaw) == pytest.approx((1.5, -0.25, 0.75))


def test_the_raw_channel_names_each_frame_and_keeps_both_times(tmp_path, free_port) -> None:
    log = tmp_path / "run.mcap"
    recorded = _recorded_link(log, free_port())
    with open(log, "rb") as f:
        messages = list(make_reader(f).iter_messages(topics=["/mavlink/raw"]))
    assert len(messages) == len(recorded)
    schema, channel, first = messages[0]
    assert schema.name == "vstb.MavlinkRaw" and schema.encoding == "jsonschema"
    assert channel.message_encoding == "json"
    obj = json.loads(first.data)
    assert obj["name"] == "HEARTBEAT" and (obj["sysid"], obj["compid"]) == (1, 1)
    assert obj["wall_time_ns"] == first.log_time == T0_NS and obj["time_s"] == 0.0
    assert bytes.fromhex(obj["data"]) == recorded[0][1]


def test_malformed_raw_records_are_counted_and_skipped(tmp_path) -> None:
    log = tmp_path / "bad.mcap"
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    frame = bytes(mav.heartbeat_encode(mavlink2.MAV_TYPE_GROUND_ROVER, 0, 0, 0, 4).pack(mav))
    with Recorder(log) as rec:
        rec.record("/mavlink/raw", {"time_s": 0.0, "wall_time_ns": T0_NS, "data": "zz"}, log_time_ns=T0_NS)
        rec.record("/mavlink/raw", {"time_s": 0.0, "data": frame}, log_time_ns=T0_NS)
        rec.record("/mavlink/raw", schemas.mavlink_raw(frame, 0.0, T0_NS + 1000), log_time_ns=T0_NS + 1000)
    result = export_tlog(log, tmp_path / "out.tlog")
    assert (result.frames, result.malformed, result.truncated) == (1, 2, False)
    assert (tmp_path / "out.tlog").read_bytes() == ((T0_NS + 1000) // 1000).to_bytes(8, "big") + frame


def test_export_tlog_refuses_another_extension_and_a_missing_log(tmp_path, capsys) -> None:
    with pytest.raises(LogInputError, match=r"must end in \.tlog"):
        export_tlog(tmp_path / "x.mcap", tmp_path / "x.bin")
    assert vstb_main(["review", str(tmp_path / "none.mcap"), "--export-tlog", str(tmp_path / "x.tlog")]) == 2
    assert "no such log file" in capsys.readouterr().err
