"""The real `vstb gateway --foxglove-mcap` process under Stack: at SIGTERM its raw log has the DBC and URDF
attached and every MAVLink frame on /mavlink/raw (a tlog pymavlink replays), and its Foxglove view is
written beside it."""

from __future__ import annotations

import json
import signal

import pytest
from mcap.reader import make_reader
from pymavlink import mavutil

from gateway.stack import Stack
from logs.export import export_tlog
from logs.foxglove_offline import derived_path
from vstb_sim.standin.testbed import ScriptedTestbed
from wire.netns import namespaces_supported
from wire.transport import open_bus

pytestmark = [pytest.mark.netns,
              pytest.mark.skipif(not namespaces_supported()[0], reason=namespaces_supported()[1])]


def test_a_gateway_run_gives_raw_mavlink_a_tlog_attachments_and_its_foxglove_view(tmp_path) -> None:
    with Stack(start_sim=False, run_dir=tmp_path, gateway_args=["--foxglove-mcap"]) as stack:
        bus = open_bus(stack.can_spec)
        testbed = ScriptedTestbed(bus, stack.imu_port)
        try:
            testbed.imu.send_heartbeat()  # the emulator sends these once a second of sim time
            for _ in range(6):
                testbed.step()
        finally:
            testbed.close()
            bus.shutdown()
        assert stack.kill_gateway(signal.SIGTERM) == 0
        raw = stack.log_path
    with open(raw, "rb") as f:
        reader = make_reader(f)
        attachments = {a.name for a in reader.iter_attachments()}
        names = [json.loads(m.data)["name"] for _s, _c, m in reader.iter_messages(topics=["/mavlink/raw"])]
    assert attachments == {"vstb.dbc", "rover.urdf"}
    assert names[:2] == ["HEARTBEAT", "HEARTBEAT"] and names.count("HIGHRES_IMU") == 6

    tlog = tmp_path / "run.tlog"
    assert export_tlog(raw, tlog).frames == len(names)
    conn = mavutil.mavlink_connection(str(tlog))
    heartbeat = conn.recv_match(type="HEARTBEAT")
    conn.close()
    assert heartbeat.type == mavutil.mavlink.MAV_TYPE_GROUND_ROVER

    view = derived_path(raw)
    assert view.is_file()
    with open(view, "rb") as f:
        reader = make_reader(f)
        syncs = [m for _s, _c, m in reader.iter_messages(topics=["/can/SYNC"])]
        assert {a.name for a in reader.iter_attachments()} == {"vstb.dbc", "rover.urdf"}
    assert [m.log_time for m in syncs] == [k * 125_000_000 for k in range(6)]
