"""The zenoh interface per DESIGN.md over loopback: authority, commands, panic, events, log-only keys."""

from __future__ import annotations

import json
import socket
import threading

import pytest

from firmware_model.errors import QUOTE_MAX_CHARS
from gateway.ground import Authority, GroundServer
from gateway.stack import wait_for
from logs.review import read_log
from wire.codec import frame_id
from wire.keys import DEFAULT_KEYS as KEYS
from wire.request import MAX_REQUEST_BYTES
from wire.zenoh_config import open_session


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Ground:
    """A gateway rig with its GroundServer on a router session and one client session."""

    def __init__(self, rig) -> None:
        self.rig = rig
        port = _free_tcp_port()
        self.router = open_session(listen_port=port)
        self.server = GroundServer(self.router, rig.gateway, Authority(timeout_s=30.0))
        rig.gateway.publisher = self.server
        self.client = open_session(connect_port=port)
        self.events: list[dict] = []
        self.telemetry: list[dict] = []
        self._lock = threading.Lock()
        self._subs = [
            self.client.declare_subscriber(KEYS.events, lambda s: self._keep(self.events, s)),
            self.client.declare_subscriber(KEYS.telemetry, lambda s: self._keep(self.telemetry, s)),
        ]

    def _keep(self, into: list, sample) -> None:
        with self._lock:
            into.append(json.loads(sample.payload.to_string()))

    def ask(self, key: str, request: dict | str, as_client: str | None = None) -> dict:
        """Query `key` (sent to `<key>/<client>`, the client from `as_client` or the request)."""
        payload = request if isinstance(request, str) else json.dumps(request)
        client = as_client or (request.get("client") if isinstance(request, dict) else None) or "tc"
        if key in KEYS.client_keys:
            key = KEYS.for_client(key, client)
        for reply in self.client.get(key, payload=payload, timeout=5.0):
            assert reply.ok is not None, reply.err.payload.to_string()
            return json.loads(reply.ok.payload.to_string())
        raise AssertionError(f"no reply on {key}")

    def ask_bytes(self, key: str, payload: bytes) -> dict:
        key = KEYS.for_client(key, "tc") if key in KEYS.client_keys else key
        for reply in self.client.get(key, payload=payload, timeout=5.0):
            assert reply.ok is not None, reply.err.payload.to_string()
            return json.loads(reply.ok.payload.to_string())
        raise AssertionError(f"no reply on {key}")

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self.client.close()
        self.server.close()
        self.router.close()


@pytest.fixture
def ground(make_rig):
    g = Ground(make_rig())
    yield g
    g.close()


def test_commands_need_authority_and_a_second_client_is_refused(ground):
    arc = {"command": "ARC", "args": {"arc_length_m": 0.5, "delta_heading_rad": 0.0}}
    assert ground.ask(KEYS.cmd, {"client": "tc", **arc}) == {"status": "rejected",
                                                                 "reason": "no command authority"}
    assert ground.ask(KEYS.authority, {"client": "tc", "action": "take"})["status"] == "granted"
    refused = ground.ask(KEYS.authority, {"client": "intruder", "action": "take"})
    assert refused["status"] == "refused" and refused["holder"] == "tc"
    assert ground.ask(KEYS.cmd, {"client": "intruder", **arc})["reason"] == "no command authority"
    accepted = ground.ask(KEYS.cmd, {"client": "tc", **arc})
    assert accepted["status"] == "accepted" and isinstance(accepted["command_id"], int)
    bad = ground.ask(KEYS.cmd, {"client": "tc", "command": "ARC", "args": {"arc_length_m": "far"}})
    assert bad["status"] == "rejected" and "arc_length_m" in bad["reason"]
    assert ground.ask(KEYS.reset, {"client": "intruder"}) == {"status": "rejected",
                                                               "reason": "no command authority"}


def test_events_and_telemetry_are_published_as_they_happen(ground):
    ground.ask(KEYS.authority, {"client": "tc", "action": "take"})
    reply = ground.ask(KEYS.cmd, {"client": "tc", "command": "ARC",
                                    "args": {"arc_length_m": 0.05, "delta_heading_rad": 0.0}})
    for _ in range(60):
        ground.rig.testbed.step()
    assert wait_for(lambda: any(e["kind"] == "completed" for e in ground.events), 5.0)
    mine = [e["kind"] for e in ground.events if e["command_id"] == reply["command_id"]]
    assert mine[:2] == ["accepted", "started"] and mine[-1] == "completed"
    assert wait_for(lambda: len(ground.telemetry) >= 60, 5.0)
    last = ground.telemetry[-1]
    assert last["tick"] == 59 and last["pose"]["x"] == pytest.approx(0.05, abs=0.01)
    assert [d["name"] for d in last["drive"]] == ["LF", "LM", "LR", "RF", "RM", "RR"]
    assert [s["name"] for s in last["steer"]] == ["LF", "LR", "RF", "RR"]
    assert last["drive"][0]["current_a"] == pytest.approx(1.0) and last["drive"][0]["enable"] is False
    assert last["umbilical"] == {"paid_out_m": pytest.approx(2.0), "length_m": pytest.approx(30.0),
                                 "tension_n": pytest.approx(4.0), "taut": False}
    driving = next(t for t in ground.telemetry if t["active"])
    assert all(d["enable"] and d["rate_cmd_rad_s"] > 0 for d in driving["drive"])
    status = ground.ask(KEYS.status, {})
    assert status["tick"] == 59 and status["authority"] == "tc"
    assert status["gateway"]["ticks"] == 60 and status["gateway"]["recorder_dropped"] == 0


def test_panic_from_anyone_latches_and_reset_needs_authority(ground):
    ground.rig.testbed.step()
    answer = ground.ask(KEYS.panic, {"client": "buddy", "source": "panic button"})
    assert answer["status"] == "latched" and answer["time_s"] == pytest.approx(0.0)
    estop = frame_id("ESTOP")
    got = ground.rig.testbed.collect(lambda m: m.arbitration_id == estop, timeout_s=2.0)
    assert got and got[-1].arbitration_id == estop
    ground.ask(KEYS.authority, {"client": "tc", "action": "take"})
    refused = ground.ask(KEYS.cmd, {"client": "tc", "command": "TURN", "args": {"delta_heading_rad": 0.1}})
    assert refused["status"] == "rejected" and "panic" in refused["reason"]
    assert ground.ask(KEYS.reset, {"client": "tc"}) == {"status": "reset"}
    ok = ground.ask(KEYS.cmd, {"client": "tc", "command": "TURN", "args": {"delta_heading_rad": 0.1}})
    assert ok["status"] == "accepted"


def test_malformed_requests_are_answered_with_the_reason(ground):
    not_json = ground.ask(KEYS.cmd, "{not json")
    assert not_json["status"] == "rejected" and "not JSON" in not_json["reason"]
    no_action = ground.ask(KEYS.authority, {"client": "tc"})
    assert no_action["status"] == "rejected" and "missing 'action'" in no_action["reason"]
    no_client = ground.client.get(KEYS.authority + "/*", payload='{"action": "take"}', timeout=5.0)
    reasons = [json.loads(r.ok.payload.to_string())["reason"] for r in no_client]
    assert len(reasons) == 1 and "client id '*' must be 1-64 letters" in reasons[0]
    assert ground.server.stats.bad_requests == 3
    assert ground.rig.gateway.running


def test_verdicts_and_truth_go_to_the_log_only(ground):
    ground.client.put(KEYS.verdict, json.dumps({"test": "T-ARC_TO-1", "passed": False, "reason": "missed"}))
    ground.client.put(KEYS.truth, json.dumps({"time_s": 0.5, "tick": 4, "x": 1.0, "y": 2.0, "z": 0.0,
                                                    "heading": 0.3, "roll": 0.0, "pitch": 0.0,
                                                    "wheel_slip": [0.0] * 6}))
    ground.client.put(KEYS.verdict, "garbage")
    assert wait_for(lambda: ground.server.stats.bad_samples == 1, 5.0)
    assert wait_for(lambda: ground.rig.recorder.stats.written >= 4, 5.0)
    ground.rig.gateway.stop(send_stop=False)
    ground.rig.recorder.close()
    data = read_log(ground.rig.recorder.path)
    assert data.verdicts == [{"test": "T-ARC_TO-1", "passed": False, "reason": "missed"}]
    assert len(data.truth) == 1 and data.truth[0].x_m == 1.0
    assert data.truth[0].heading_rad == pytest.approx(0.3)
    assert ground.rig.model.seen == []  # nothing of the truth reached the model (no tick ran at all)


def test_pace_comes_with_authority_advance_needs_it_and_release_ends_pace(ground):
    gateway = ground.rig.gateway
    taken = ground.ask(KEYS.authority, {"client": "tc", "action": "take", "pace": True})
    assert taken["status"] == "granted" and taken["pace"] is True and gateway.pace
    assert ground.ask(KEYS.advance, {"client": "intruder", "ticks": 1})["reason"] == "no command authority"
    assert ground.ask(KEYS.advance, {"client": "tc", "ticks": 0})["status"] == "rejected"
    advancing: list[dict] = []
    thread = threading.Thread(target=lambda: advancing.append(ground.ask(KEYS.advance,
                                                                         {"client": "tc", "ticks": 2})))
    thread.start()
    ground.rig.testbed.step()
    ground.rig.testbed.step()
    thread.join(timeout=10.0)
    assert advancing and advancing[0]["status"] == "ok" and advancing[0]["tick"] == 1, advancing
    assert ground.ask(KEYS.status, {})["pace"] is True
    off = ground.ask(KEYS.authority, {"client": "tc", "action": "pace", "pace": False})
    assert off["status"] == "ok" and off["pace"] is False and not gateway.pace
    ground.ask(KEYS.authority, {"client": "tc", "action": "pace", "pace": True})
    assert ground.ask(KEYS.authority, {"client": "tc", "action": "release"})["status"] == "released"
    assert not gateway.pace


def test_a_payload_that_is_not_utf8_is_answered_so(ground):
    reply = ground.ask_bytes(KEYS.cmd, b'{"client": "tc", "command": "\xff\xfe"}')
    assert reply["status"] == "rejected"
    assert "request is not UTF-8" in reply["reason"] and "invalid start byte" in reply["reason"]
    assert ground.server.stats.bad_requests == 1


@pytest.mark.parametrize("key", [KEYS.cmd, KEYS.authority, KEYS.panic, KEYS.reset, KEYS.advance,
                                 KEYS.status])
def test_every_request_over_64_kib_is_refused_and_the_gateway_goes_on(ground, key):
    huge = json.dumps({"client": "tc", "action": "take", "command": "ARC", "pad": "x" * 1_000_000})
    reply = ground.ask(key, huge)
    assert reply["status"] == "rejected"
    assert f"is {len(huge)} bytes; at most {MAX_REQUEST_BYTES}" in reply["reason"]
    assert len(reply["reason"]) < 200
    assert ground.rig.gateway.running
    assert ground.ask(KEYS.authority, {"client": "tc", "action": "take"})["status"] == "granted"


def test_a_reason_quotes_at_most_80_characters_of_the_input(ground):
    ground.ask(KEYS.authority, {"client": "tc", "action": "take"})
    long_text = "far" * 20_000  # 60 kB: under the size cap, so it reaches the command parser
    bad_arg = ground.ask(KEYS.cmd, {"client": "tc", "command": "ARC",
                                      "args": {"arc_length_m": long_text, "delta_heading_rad": 0.0}})
    assert bad_arg["status"] == "rejected" and "arc_length_m" in bad_arg["reason"]
    assert f"... ({len(long_text) + 2} chars)" in bad_arg["reason"]
    bad_name = ground.ask(KEYS.cmd, {"client": "tc", "command": long_text, "args": {}})
    bad_action = ground.ask(KEYS.authority, {"client": "tc", "action": long_text})
    for reply in (bad_arg, bad_name, bad_action):
        assert reply["status"] == "rejected"
        assert "far" * 20 in reply["reason"]  # the start of the input is quoted ...
        assert len(reply["reason"]) < QUOTE_MAX_CHARS + 150  # ... and only the start
    not_json = ground.ask(KEYS.cmd, "{" + long_text)
    assert "not JSON" in not_json["reason"] and len(not_json["reason"]) < QUOTE_MAX_CHARS + 150


def test_the_requester_is_the_key_chunk_and_a_forged_payload_client_gains_nothing(ground):
    assert ground.ask(KEYS.authority, {"client": "tc", "action": "take"})["status"] == "granted"
    arc = {"command": "ARC", "args": {"arc_length_m": 0.5, "delta_heading_rad": 0.0}}
    forged = {"client": "tc", **arc}  # the intruder writes tc's id into its payload ...
    assert ground.ask(KEYS.cmd, forged, as_client="intruder") == {"status": "rejected",
                                                                 "reason": "no command authority"}
    assert ground.ask(KEYS.reset, {"client": "tc"}, as_client="intruder")["reason"] == "no command authority"
    released = ground.ask(KEYS.authority, {"client": "tc", "action": "release"}, as_client="intruder")
    assert released["status"] == "refused" and released["holder"] == "tc"
    accepted = ground.ask(KEYS.cmd, {"client": "someone-else", **arc}, as_client="tc")  # ... the key decides
    assert accepted["status"] == "accepted"
    assert ground.ask(KEYS.status, {})["authority"] == "tc"


def test_every_authority_answer_announces_the_holder(ground):
    seen: list[dict] = []
    sub = ground.client.declare_subscriber(
        KEYS.holder, lambda s: seen.append(json.loads(s.payload.to_string())))
    keepalive = {"client": "tc", "action": "keepalive"}
    try:
        assert wait_for(lambda: ground.ask(KEYS.authority, keepalive) and seen, 5.0)
        assert seen[-1] == {"holder": None, "valid_s": 30.0}
        ground.ask(KEYS.authority, {"client": "tc", "action": "take"})
        assert wait_for(lambda: seen[-1]["holder"] == "tc", 5.0)
        before = len(seen)  # a command of the holder renews it at the emulator too
        ground.ask(KEYS.cmd, {"client": "tc", "command": "TURN", "args": {"delta_heading_rad": 0.1}})
        assert wait_for(lambda: len(seen) > before, 5.0) and seen[-1]["holder"] == "tc"
        ground.ask(KEYS.authority, {"client": "tc", "action": "release"})
        assert wait_for(lambda: seen[-1]["holder"] is None, 5.0)
    finally:
        sub.undeclare()
