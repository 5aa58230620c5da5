"""`vstb foxglove`: a real Foxglove WebSocket client (websockets) subscribes to the relay and decodes what a
stand-in gateway published on zenoh: poses, TF, the scene, the plots and the log.

The client offers both names of the Foxglove WebSocket protocol; foxglove-sdk's server accepts only the
current one, `foxglove.sdk.v1` (the same protocol as `foxglove.websocket.v1`, renamed with the SDK)."""

from __future__ import annotations

import base64
import json
import math
import struct
import time
from collections.abc import Iterator

import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from firmware_model import geometry
from logs.foxglove_live import FoxgloveRelay, FoxgloveRelayError
from tests.logs.foxglove_client import SUBPROTOCOLS, message_class
from vstb.cli import main as vstb_main
from wire.keys import DEFAULT_KEYS as KEYS
from wire.keys import RigKeys
from wire.zenoh_config import open_session

MESSAGE_DATA = 0x01
TOPICS = ("/pose/estimate", "/pose/truth", "/tf", "/scene", "/rover/drive", "/rover/steer", "/events",
          "/telemetry")

TELEMETRY = {
    "time_s": 12.5, "tick": 100, "pose": {"x": 2.0, "y": 1.0, "heading": 0.5}, "goal": [6.0, 4.0],
    "active": {"id": 7, "command": "ARC_UNTIL_TO", "args": {"waydisc_m": 0.75, "goal_line": True}},
    "drive": [{"name": w, "angle_rad": 1.0, "rate_rad_s": 0.1 + i, "current_a": 1.0, "fault": 0,
               "rate_cmd_rad_s": 0.2, "enable": True} for i, w in enumerate(geometry.WHEELS)],
    "steer": [{"name": c, "angle_rad": 0.25 * (i + 1), "rate_rad_s": 0.0, "current_a": 0.5, "fault": 0,
               "angle_cmd_rad": 0.3, "enable": True} for i, c in enumerate(geometry.STEERED)],
    "umbilical": {"paid_out_m": 2.2, "length_m": 30.0, "tension_n": 4.0, "taut": False},
}
TRUTH = {"time_s": 12.5, "tick": 100, "x": 2.1, "y": 0.9, "z": 0.0, "heading": 0.45, "roll": 0.0,
         "pitch": 0.0, "wheel_slip": [0.0] * 6, "anchor": [-1.0, 0.5]}
EVENT = {"kind": "faulted", "time_s": 12.5, "command_id": 7, "command": "ARC_UNTIL_TO", "reason": "stall",
         "detail": {}}


def _listening_addresses(port: int) -> set[str]:
    """Local addresses of the TCP sockets listening on `port` (from /proc/net/tcp and tcp6)."""
    found = set()
    for path in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            with open(path) as f:
                lines = f.read().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            address, hex_port = local.split(":")
            if state == "0A" and int(hex_port, 16) == port:
                found.add(address)
    return found


@pytest.fixture
def stand_in_gateway(free_port) -> Iterator[tuple[int, object]]:
    """A zenoh listener on 127.0.0.1 in the gateway's place, with publishers on its three keys."""
    port = free_port()
    session = open_session(listen_port=port)
    try:
        yield port, session
    finally:
        session.close()


def test_a_websocket_client_subscribes_and_decodes_the_scene(stand_in_gateway) -> None:
    zenoh_port, session = stand_in_gateway
    publishers = {key: session.declare_publisher(key) for key in (KEYS.telemetry, KEYS.truth,
                                                                     KEYS.events)}
    with FoxgloveRelay(zenoh_port, port=0) as relay:
        assert _listening_addresses(relay.port) == {"0100007F"}  # 127.0.0.1 only
        with connect(f"ws://127.0.0.1:{relay.port}", subprotocols=SUBPROTOCOLS, open_timeout=30) as ws:
            assert ws.subprotocol == "foxglove.sdk.v1"
            channels: dict[str, dict] = {}
            deadline = time.monotonic() + 60
            while set(TOPICS) - set(channels) and time.monotonic() < deadline:
                msg = json.loads(ws.recv(timeout=30))
                if msg["op"] == "advertise":
                    channels.update({c["topic"]: c for c in msg["channels"]})
            assert set(TOPICS) <= set(channels)
            by_sub = {i: channels[t] for i, t in enumerate(TOPICS, start=1)}
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": i, "channelId": c["id"]} for i, c in by_sub.items()]}))
            got: dict[str, tuple[int, bytes]] = {}
            publishers[KEYS.telemetry].put(b"not json")  # counted and dropped; the relay goes on
            rounds_with_truth = 0  # the scene's umbilical needs a truth relayed before the telemetry
            for _attempt in range(300):  # until the subscriptions and zenoh routes are up: bounded
                if set(got) == set(TOPICS) and rounds_with_truth >= 2:
                    break
                rounds_with_truth += relay.stats.truth > 0
                publishers[KEYS.truth].put(json.dumps(TRUTH))
                publishers[KEYS.telemetry].put(json.dumps(TELEMETRY))
                publishers[KEYS.events].put(json.dumps(EVENT))
                try:
                    while True:
                        frame = ws.recv(timeout=0.1)
                        if isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
                            sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
                            got[by_sub[sub_id]["topic"]] = (log_time, frame[13:])  # the latest: a scene
                            # made before the first truth has no umbilical yet
                except TimeoutError:
                    pass
                except ConnectionClosed:
                    break
        assert relay.stats.dropped >= 1 and KEYS.telemetry in relay.stats.last_drop_reason
    assert set(got) == set(TOPICS), f"missing {set(TOPICS) - set(got)}"
    sim_ns = 12_500_000_000
    assert {log_time for log_time, _ in got.values()} == {sim_ns}  # the timeline is testbed time

    def decode(topic: str):
        channel = channels[topic]
        assert channel["encoding"] == "protobuf" and channel["schemaEncoding"] == "protobuf"
        cls = message_class(channel["schemaName"], base64.b64decode(channel["schema"]))
        return cls.FromString(got[topic][1])

    estimate = decode("/pose/estimate")
    assert channels["/pose/estimate"]["schemaName"] == "foxglove.PoseInFrame"
    assert estimate.frame_id == "site"
    assert (estimate.pose.position.x, estimate.pose.position.y) == (2.0, 1.0)
    q = estimate.pose.orientation
    assert 2 * math.atan2(q.z, q.w) == pytest.approx(0.5)
    assert (estimate.timestamp.seconds, estimate.timestamp.nanos) == (12, 500_000_000)
    truth = decode("/pose/truth")
    assert (truth.pose.position.x, truth.pose.position.y) == pytest.approx((2.1, 0.9))

    tf = decode("/tf")
    pairs = {(t.parent_frame_id, t.child_frame_id) for t in tf.transforms}
    assert ("world", "site") in pairs
    assert ("site", "rover_estimate") in pairs or ("site", "rover_truth") in pairs

    update = decode("/scene")
    assert channels["/scene"]["schemaName"] == "foxglove.SceneUpdate"
    entities = {e.id: e for e in update.entities}
    assert set(entities) == {"rover", "goal", "waydisc", "goal_line", "umbilical"}
    assert not update.deletions
    rover = entities["rover"]
    assert rover.frame_id == "rover_estimate" and rover.frame_locked
    assert len(rover.cylinders) == len(geometry.WHEELS) and len(rover.cubes) == 1
    wheel_xy = sorted((round(c.pose.position.x, 3), round(c.pose.position.y, 3)) for c in rover.cylinders)
    assert wheel_xy == sorted(geometry.WHEEL_POSITION_M.values())
    assert {round(c.size.x, 6) for c in rover.cylinders} == {2 * geometry.WHEEL_RADIUS_M}
    goal = entities["goal"].cylinders[0].pose.position
    assert (goal.x, goal.y) == (6.0, 4.0)
    assert entities["waydisc"].cylinders[0].size.x == pytest.approx(1.5)  # 2 x waydisc_m
    a, b = entities["goal_line"].lines[0].points
    assert ((a.x + b.x) / 2, (a.y + b.y) / 2) == pytest.approx((6.0, 4.0))  # through the goal
    # square to where the command started (the first telemetry with command 7: (2, 1)) -> goal
    assert (b.x - a.x) * (6.0 - 2.0) + (b.y - a.y) * (4.0 - 1.0) == pytest.approx(0.0, abs=1e-9)
    u0, u1 = entities["umbilical"].lines[0].points
    assert (u0.x, u0.y, u1.x, u1.y) == pytest.approx((-1.0, 0.5, 2.1, 0.9))  # anchor -> truth rover

    drive = json.loads(got["/rover/drive"][1])
    assert channels["/rover/drive"]["encoding"] == "json"
    assert drive["rate_rad_s"] == {w: pytest.approx(0.1 + i) for i, w in enumerate(geometry.WHEELS)}
    assert drive["rate_cmd_rad_s"]["RM"] == 0.2 and drive["time_s"] == 12.5
    steer = json.loads(got["/rover/steer"][1])
    assert steer["angle_rad"] == {c: pytest.approx(0.25 * (i + 1)) for i, c in enumerate(geometry.STEERED)}
    steer_schema = json.loads(channels["/rover/steer"]["schema"])
    assert set(steer_schema["properties"]["angle_cmd_rad"]["properties"]) == set(geometry.STEERED)

    assert json.loads(got["/telemetry"][1]) == TELEMETRY  # as published, for Raw Messages
    log = decode("/events")
    assert channels["/events"]["schemaName"] == "foxglove.Log"
    assert log.level == 4 and log.message == "faulted ARC_UNTIL_TO #7 : stall" and log.name == "gateway"


def test_no_goal_deletes_the_goal_entities_and_a_bad_payload_is_refused(stand_in_gateway) -> None:
    zenoh_port, _session = stand_in_gateway
    with FoxgloveRelay(zenoh_port, port=0) as relay:
        relay.on_telemetry(TELEMETRY)
        assert relay._scene.shown == ("rover", "goal", "waydisc", "goal_line")  # no truth yet: no umbilical
        relay.on_telemetry({**TELEMETRY, "goal": None, "active": None})
        assert relay._scene.shown == ("rover",)
        assert relay.stats.telemetry == 2
        with pytest.raises(ValueError, match="telemetry without a numeric time_s and pose"):
            relay.on_telemetry({"time_s": "soon"})


def test_vstb_foxglove_prints_ready_serves_and_stops_on_sigterm(stand_in_gateway) -> None:
    import signal
    import subprocess
    import sys

    zenoh_port, _session = stand_in_gateway
    proc = subprocess.Popen([sys.executable, "-m", "vstb.cli", "foxglove", "--zenoh", str(zenoh_port),
                             "--port", "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready = proc.stdout.readline()
        assert ready.startswith("vstb foxglove ready ws=ws://127.0.0.1:"), (ready, proc.stderr.read())
        url = ready.split()[3].removeprefix("ws=")
        with connect(url, subprotocols=SUBPROTOCOLS, open_timeout=30) as ws:
            assert json.loads(ws.recv(timeout=30))["op"] == "serverInfo"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 0
        assert "relayed 0 telemetry" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_a_port_in_use_is_a_clear_startup_error(stand_in_gateway) -> None:
    zenoh_port, _session = stand_in_gateway
    relay = FoxgloveRelay(zenoh_port, port=0)
    try:
        with pytest.raises(FoxgloveRelayError, match="is another relay running"):
            FoxgloveRelay(zenoh_port, port=relay.port)
        assert vstb_main(["foxglove", "--zenoh", str(zenoh_port), "--port", str(relay.port)]) == 1
    finally:
        relay.close()
    assert vstb_main(["foxglove", "--zenoh", str(zenoh_port), "--port", "70000"]) == 2  # usage


def test_the_relay_watches_only_its_own_rig(stand_in_gateway) -> None:
    """Two rigs on one router: a relay for rig-b relays rig-b's telemetry and none of rig vstb0's."""
    zenoh_port, session = stand_in_gateway
    rig_b = RigKeys("rig-b")
    ours = session.declare_publisher(rig_b.telemetry)
    theirs = session.declare_publisher(KEYS.telemetry)
    with FoxgloveRelay(zenoh_port, port=0, keys=rig_b) as relay:
        deadline = time.monotonic() + 30.0  # generous: the subscription reaches the router asynchronously
        while relay.stats.telemetry == 0 and time.monotonic() < deadline:
            ours.put(json.dumps(TELEMETRY))
            time.sleep(0.05)
        assert relay.stats.telemetry > 0, "the relay never heard its own rig"
        time.sleep(0.5)  # the warm-up puts still in flight land before the count
        before = relay.stats.telemetry
        for _ in range(5):
            theirs.put(json.dumps(TELEMETRY))
            ours.put(json.dumps(TELEMETRY))
            theirs.put(json.dumps(TELEMETRY))
        deadline = time.monotonic() + 30.0
        while relay.stats.telemetry < before + 5 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)  # room for any of vstb0's ten to (wrongly) arrive
        assert relay.stats.telemetry == before + 5, relay.stats
        assert relay.stats.dropped == 0, relay.stats.last_drop_reason


def test_vstb_foxglove_refuses_a_bad_rig_name_as_usage(capsys) -> None:
    assert vstb_main(["foxglove", "--zenoh", "1", "--rig", "a/b", "--port", "0"]) == 2
    assert "rig name" in capsys.readouterr().err
