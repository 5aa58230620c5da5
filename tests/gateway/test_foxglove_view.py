"""A gateway run's MCAP and its Foxglove view (`vstb review LOG --foxglove`), opened with the mcap reader:
every channel's schema (the SDK types, one generated from the DBC per message), testbed log times with the
wall time beside them, the scene, and the DBC and URDF attachments in both files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from mcap.reader import make_reader

from logs.foxglove_offline import URDF_PATH, contract_files, derived_path
from tests.logs.foxglove_client import message_class
from vstb.cli import main as vstb_main
from wire.codec import DEFAULT_DBC_PATH, Codec

TYPED = {"/pose/estimate": "foxglove.PoseInFrame", "/tf": "foxglove.FrameTransforms",
         "/scene": "foxglove.SceneUpdate", "/events": "foxglove.Log"}
JSON = {"/rover/drive": "vstb.DrivePlot", "/rover/steer": "vstb.SteerPlot", "/telemetry": "vstb.Telemetry",
        "/commands": "vstb.Command", "/imu": "vstb.Imu", "/vo": "vstb.VoFix", "/verdicts": "vstb.Verdict"}
WALL_2020_NS = 1_577_836_800 * 10**9


@pytest.fixture
def run_log(make_rig) -> Path:
    """A short run: NAV_GOAL then ARC_TO (waydisc 0.5 m) for 16 ticks, with a truth and a verdict
    recorded as the gateway records them, the DBC and URDF attached at close."""
    rig = make_rig()
    for name, media_type, data in contract_files():
        rig.recorder.attach_at_close(name, media_type, data)
    rig.testbed.step()
    assert rig.gateway.submit("tc", "NAV_GOAL", {"x_m": 3.0, "y_m": 1.0})["status"] == "accepted"
    rig.testbed.step()
    assert rig.gateway.submit("tc", "ARC_TO", {"arc_length_m": 2.0, "waydisc_m": 0.5})["status"] == "accepted"
    for _ in range(10):
        rig.testbed.step()
    rig.gateway.record_external("truth", {"time_s": 1.375, "tick": 11, "x": 0.2, "y": 0.0, "z": 0.0,
                                          "heading": 0.0, "roll": 0.0, "pitch": 0.0, "anchor": [-2.0, 0.0]})
    for _ in range(4):
        rig.testbed.step()
    rig.gateway.record_external("/verdicts", {"test": "T0/demo", "passed": True, "reason": ""})
    rig.gateway.stop(send_stop=False)
    rig.recorder.close()
    return Path(rig.recorder.path)


def test_the_raw_log_carries_the_dbc_and_the_urdf(run_log) -> None:
    with open(run_log, "rb") as f:
        attachments = {a.name: a for a in make_reader(f).iter_attachments()}
    assert set(attachments) == {"vstb.dbc", "rover.urdf"}
    assert attachments["vstb.dbc"].data == Path(DEFAULT_DBC_PATH).read_bytes()
    assert attachments["rover.urdf"].data == URDF_PATH.read_bytes()


def test_the_foxglove_view_has_every_schema_testbed_time_and_the_attachments(run_log, capsys) -> None:
    assert vstb_main(["review", str(run_log), "--foxglove"]) == 0
    out = derived_path(run_log)
    assert f"wrote {out}" in capsys.readouterr().out and out.is_file()
    codec = Codec()
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        channels = {c.topic: c for c in summary.channels.values()}
        schemas = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
        messages: dict[str, list] = {}
        for _s, channel, message in reader.iter_messages():
            messages.setdefault(channel.topic, []).append(message)
        attachments = {a.name: a for a in reader.iter_attachments()}

    assert attachments["vstb.dbc"].data == Path(DEFAULT_DBC_PATH).read_bytes()
    assert attachments["rover.urdf"].data == URDF_PATH.read_bytes()

    can_topics = {f"/can/{name}" for name in codec.message_names}
    assert set(channels) == can_topics | set(TYPED) | set(JSON) | {"/pose/truth"}
    for topic, name in TYPED.items():
        assert (schemas[topic].name, schemas[topic].encoding, channels[topic].message_encoding) == (
            name, "protobuf", "protobuf"), topic
    for topic, name in JSON.items():
        assert (schemas[topic].name, schemas[topic].encoding, channels[topic].message_encoding) == (
            name, "jsonschema", "json"), topic
    for name in codec.message_names:  # the schema is the DBC's: every signal with its unit and range
        topic = f"/can/{name}"
        assert schemas[topic].name == f"vstb.can.{name}" and channels[topic].message_encoding == "json"
        props = json.loads(schemas[topic].data)["properties"]
        for signal in codec.database.get_message_by_name(name).signals:
            assert props[signal.name]["minimum"] == float(signal.minimum), (name, signal.name)
            assert props[signal.name]["maximum"] == float(signal.maximum), (name, signal.name)
            assert props[signal.name].get("unit") == (signal.unit or None), (name, signal.name)
    rate = json.loads(schemas["/can/DRIVE_STATUS_LF"].data)["properties"]["RATE"]
    assert rate["unit"] == "rad/s" and rate["maximum"] > 0

    # testbed time on the timeline, the wall clock in publish_time and in each JSON message
    syncs = messages["/can/SYNC"]
    assert len(syncs) == 16
    for m in syncs:
        obj = json.loads(m.data)
        assert m.log_time == obj["SIM_TIME_MS"] * 1_000_000 and obj["dir"] == "rx"
        assert m.publish_time == obj["wall_time_ns"] > WALL_2020_NS
    status = messages["/can/DRIVE_STATUS_LF"]
    assert [m.log_time for m in status] == [m.log_time for m in syncs]  # each burst on its SYNC's tick
    for m in messages["/can/DRIVE_CMD_LF"]:
        obj = json.loads(m.data)
        assert obj["dir"] == "tx" and m.log_time == obj["TICK"] * 125_000_000  # the tick that sent it
    times = [m.log_time for m in messages["/pose/estimate"]]
    assert times == sorted(times) and times[-1] == 15 * 125_000_000
    assert messages["/verdicts"][0].log_time == times[-1]  # no time of its own: the last tick before it
    drive = json.loads(messages["/rover/drive"][-1].data)
    assert set(drive["rate_cmd_rad_s"]) == {"LF", "LM", "LR", "RF", "RM", "RR"} and drive["time_s"] == 1.875

    scene_class = message_class(schemas["/scene"].name, schemas["/scene"].data)
    last = scene_class.FromString(messages["/scene"][-1].data)
    entities = {e.id: e for e in last.entities}
    assert {"rover", "goal", "umbilical"} <= set(entities)
    goal = entities["goal"].cylinders[0].pose.position
    assert (goal.x, goal.y) == (3.0, 1.0)
    during_arc = [scene_class.FromString(m.data) for m in messages["/scene"]]
    waydiscs = [e for s in during_arc for e in s.entities if e.id == "waydisc"]
    assert waydiscs and waydiscs[0].cylinders[0].size.x == pytest.approx(1.0)  # 2 x waydisc_m
    u0, u1 = entities["umbilical"].lines[0].points
    assert (u0.x, u0.y, u1.x, u1.y) == pytest.approx((-2.0, 0.0, 0.2, 0.0))
    log_class = message_class(schemas["/events"].name, schemas["/events"].data)
    events = [log_class.FromString(m.data).message for m in messages["/events"]]
    assert any(e.startswith("accepted ARC_TO") for e in events), events


def test_a_log_that_is_not_an_mcap_is_a_clear_error(tmp_path, capsys) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap at all")
    assert vstb_main(["review", str(junk), "--foxglove", str(tmp_path / "x.mcap")]) == 2
    assert "junk.mcap" in capsys.readouterr().err
    assert not (tmp_path / "x.mcap").exists()


def test_a_folder_of_logs_gets_a_view_beside_each_log(run_log, tmp_path, capsys) -> None:
    folder = tmp_path / "campaign" / "logs"
    folder.mkdir(parents=True)
    first, second = folder / "gateway-a.mcap", folder / "gateway-b.mcap"
    first.write_bytes(run_log.read_bytes())
    second.write_bytes(run_log.read_bytes())
    assert vstb_main(["review", str(folder.parent), "--foxglove"]) == 0
    assert derived_path(first).is_file() and derived_path(second).is_file()
    assert capsys.readouterr().out.count("wrote ") == 2
    assert vstb_main(["review", str(folder.parent), "--foxglove"]) == 0  # the views themselves are not logs
    assert sorted(p.name for p in folder.iterdir()) == [
        "gateway-a.foxglove.mcap", "gateway-a.mcap", "gateway-b.foxglove.mcap", "gateway-b.mcap"]
    assert vstb_main(["review", str(folder), "--foxglove", "x.mcap"]) == 2
    assert "takes no FILE for a folder" in capsys.readouterr().err
