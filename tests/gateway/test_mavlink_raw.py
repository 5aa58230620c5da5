"""The gateway keeps every accepted MAVLink frame of the IMU link on /mavlink/raw, with both times, and
forwards it live to a ground station's port when asked."""

from __future__ import annotations

import json
import socket

from mcap.reader import make_reader
from pymavlink.dialects.v20 import common as mavlink2

from wire.imu_link import MavlinkForward


def test_every_imu_link_frame_is_on_the_raw_channel_in_tick_order(make_rig):
    rig = make_rig()
    for _ in range(10):
        rig.testbed.step()
    rig.gateway.stop(send_stop=False)
    rig.recorder.close()
    with open(rig.recorder.path, "rb") as f:
        raw = [json.loads(m.data) for _s, _c, m in make_reader(f).iter_messages(topics=["/mavlink/raw"])]
    assert [r["name"] for r in raw] == ["ATTITUDE", "HIGHRES_IMU"] * 10  # the stand-in's two datagrams a tick
    assert all((r["sysid"], r["compid"]) == (1, 200) for r in raw)
    times = [r["time_s"] for r in raw]
    # tick 9's packets came while tick 8 was the last one run
    assert times == sorted(times) and times[-1] == 8 * 0.125
    assert all(r["wall_time_ns"] > 1_700_000_000 * 10**9 for r in raw)


def test_a_ground_station_on_the_forward_port_gets_every_frame_live(make_rig):
    ground = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ground.bind(("127.0.0.1", 0))
    ground.settimeout(5.0)
    rig = make_rig()
    try:
        with MavlinkForward(ground.getsockname()[1]) as forward:
            rig.gateway.mavlink_forward = forward.send
            for _ in range(4):
                rig.testbed.step()
            rig.gateway.stop(send_stop=False)
            rig.recorder.close()
            received = [ground.recv(65535) for _ in range(forward.sent)]
            assert forward.sent == 8 and forward.errors == 0
    finally:
        ground.close()
    with open(rig.recorder.path, "rb") as f:
        raw = [bytes.fromhex(json.loads(m.data)["data"])
               for _s, _c, m in make_reader(f).iter_messages(topics=["/mavlink/raw"])]
    assert received == raw  # the same frames, in order, byte for byte
    parsed = [mavlink2.MAVLink(None).decode(bytearray(frame)).get_type() for frame in received]
    assert parsed == ["ATTITUDE", "HIGHRES_IMU"] * 4
