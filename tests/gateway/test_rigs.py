"""Two rigs on one shared zenoh router (a router session in this process, on 127.0.0.1): each rig's
keys carry its name (wire.keys), so neither sees the other's commands. One rig's gateway joins with a
`--zenoh-config` JSON5 file, as it would join a shared zenohd. Payloads declare JSON."""

from __future__ import annotations

import json
import threading

import pytest
import zenoh

from gateway.ground import Authority, GroundServer
from gateway.stack import wait_for
from procedures.client import GroundClient
from wire.keys import KeyNameError, RigKeys
from wire.ports import free_port
from wire.zenoh_config import ZenohConfigError, load_config_file, open_session

ARC = {"arc_length_m": 0.05, "delta_heading_rad": 0.0}


def _client_config_file(path, port: int) -> str:
    """A zenoh JSON5 config (with comments) for a client of the router on 127.0.0.1:port."""
    path.write_text(f"""{{
  // a client of the shared router, loopback only, nothing discovered
  mode: "client",
  connect: {{ endpoints: ["tcp/127.0.0.1:{port}"] }},
  listen: {{ endpoints: [] }},
  scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }},
}}
""", encoding="utf-8")
    return str(path)


def _step(rig) -> bool:
    """One testbed tick (for a wait_for that ticks while it waits)."""
    rig.testbed.step()
    return True


class SharedRouter:
    """A router, rig A's gateway connecting with our builder, rig B's with a --zenoh-config file."""

    def __init__(self, make_rig, tmp_path) -> None:
        self.port = free_port()
        self.router = open_session(listen_port=self.port)
        self.sessions, self.servers, self.rigs, self.clients = [], [], [], []
        config_file = _client_config_file(tmp_path / "shared.json5", self.port)
        for name, how in (("rig-a", {"connect_port": self.port}), ("rig-b", {"config_file": config_file})):
            rig = make_rig()
            session = open_session(**how)
            server = GroundServer(session, rig.gateway, Authority(timeout_s=30.0), RigKeys(name))
            rig.gateway.publisher = server
            self.sessions.append(session)
            self.servers.append(server)
            self.rigs.append(rig)

    def client(self, rig: str, client_id: str = "tc") -> GroundClient:
        client = GroundClient(self.port, client_id, query_timeout_s=5.0, rig=rig)
        self.clients.append(client)
        return client

    def close(self) -> None:
        for client in self.clients:
            client.close()
        for server, session in zip(self.servers, self.sessions, strict=True):
            server.close()
            session.close()
        self.router.close()


@pytest.fixture
def shared(make_rig, tmp_path):
    s = SharedRouter(make_rig, tmp_path)
    yield s
    s.close()


def test_two_rigs_on_one_router_do_not_see_each_others_commands(shared):
    (gw_a, gw_b), (rig_a, rig_b) = shared.servers, shared.rigs
    a, b = shared.client("rig-a"), shared.client("rig-b")  # the same client id on both rigs
    heard_on_a: list[dict] = []
    heard_on_b: list[dict] = []
    a.on_event(heard_on_a.append)
    b.on_event(heard_on_b.append)
    for rig in (rig_a, rig_b):
        rig.testbed.step()
    assert wait_for(lambda: a.status().get("rig") == "rig-a" and b.status().get("rig") == "rig-b", 10.0)
    queries_b = gw_b.stats.queries
    assert a.take_authority().status == "granted"
    assert a.command("ARC", ARC).accepted
    assert wait_for(lambda: _step(rig_a) and any(e["kind"] == "started" for e in heard_on_a), 10.0)
    # rig B: no query of A's reached its gateway, nobody holds its authority, it heard no event
    assert gw_b.stats.queries == queries_b
    assert gw_b.authority.holder is None and gw_a.authority.holder == "tc"
    assert heard_on_b == []
    # tc on rig B must take rig B's authority for itself, and then hears rig B's own events only
    assert b.command("ARC", ARC).reason == "no command authority"
    assert b.take_authority().status == "granted"
    assert b.command("ARC", ARC).accepted
    assert wait_for(lambda: _step(rig_b) and any(e["kind"] == "started" for e in heard_on_b), 10.0)
    a_ids = {e["command_id"] for e in heard_on_a}
    assert len([e for e in heard_on_b if e["kind"] == "accepted"]) == 1
    assert len([e for e in heard_on_a if e["kind"] == "accepted"]) == 1 and a_ids


def test_every_payload_declares_json(shared):
    a = shared.client("rig-a")
    encodings: list[str] = []
    got = threading.Event()

    def keep(sample: zenoh.Sample) -> None:
        encodings.append(str(sample.encoding))
        got.set()

    raw = shared.sessions[0]
    sub = raw.declare_subscriber(RigKeys("rig-a").telemetry, keep)
    try:
        assert wait_for(lambda: _step(shared.rigs[0]) and got.is_set(), 10.0)
        replies = list(raw.get(RigKeys("rig-a").status, payload="{}", timeout=5.0))
        assert [str(r.ok.encoding) for r in replies] == [str(zenoh.Encoding.APPLICATION_JSON)]
        assert set(encodings) == {str(zenoh.Encoding.APPLICATION_JSON)}
        assert json.loads(replies[0].ok.payload.to_string())["rig"] == "rig-a"
        assert a.status()["rig"] == "rig-a"
    finally:
        sub.undeclare()


@pytest.mark.parametrize("name", ["", "vstb/x", "a*", "$x", "x" * 65, "-lead"])
def test_a_rig_name_must_be_one_plain_key_chunk(name):
    with pytest.raises(KeyNameError, match="rig name"):
        RigKeys(name)


def test_a_zenoh_config_file_that_is_missing_or_not_json5_is_named(tmp_path):
    with pytest.raises(ZenohConfigError, match="no such file"):
        load_config_file(tmp_path / "absent.json5")
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ", encoding="utf-8")
    with pytest.raises(ZenohConfigError, match=f"--zenoh-config {bad}: not a usable zenoh config"):
        load_config_file(bad)
