"""The gateway keeps every accepted MAVLink frame of the IMU link on /mavlink/raw, with both times."""

from __future__ import annotations

import json

from mcap.reader import make_reader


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
