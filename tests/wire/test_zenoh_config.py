"""zenoh: the gateway (router) relays publications and queries between clients, on loopback only."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from collections.abc import Callable

import pytest
import zenoh

from wire.keys import DEFAULT_KEYS as KEYS
from wire.keys import RigKeys
from wire.zenoh_auth import AuthFile, Credential
from wire.zenoh_config import CONNECT_MODE, LISTEN_MODE, ZenohConfigError, make_config, open_session

ZENOH_SCOUTING_GROUP_HEX = "E00000E0"  # 224.0.0.224 as /proc/net/igmp prints it (little-endian hex)


def _own_socket_inodes() -> set[str]:
    inodes = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[len("socket:[") : -1])
    return inodes


def _own_inet_sockets(table: str, inodes: set[str]) -> list[tuple[str, str]]:
    """(local address hex, state) of this process's sockets in /proc/net/<table>."""
    rows = []
    with open(f"/proc/net/{table}") as handle:
        next(handle)
        for line in handle:
            fields = line.split()
            if fields[9] in inodes:
                rows.append((fields[1], fields[3]))
    return rows


def test_config_builder_settings() -> None:
    listen = json.loads(str(make_config(listen_port=7447)))
    assert listen["mode"] == LISTEN_MODE == "router"
    assert listen["listen"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    assert listen["scouting"]["multicast"]["enabled"] is False
    assert listen["scouting"]["gossip"]["enabled"] is False
    assert listen["scouting"]["delay"] == 0  # nothing to scout for: open does not wait for it
    connect = json.loads(str(make_config(connect_port=7447)))
    assert connect["mode"] == CONNECT_MODE == "client"
    assert connect["connect"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    assert connect["listen"]["endpoints"] == []


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({}, "exactly one"),
        ({"listen_port": 1, "connect_port": 2}, "exactly one"),
        ({"connect_port": 0}, "port 0"),
    ],
)
def test_config_builder_rejects(kwargs: dict, needle: str) -> None:
    with pytest.raises(ZenohConfigError, match=needle):
        make_config(**kwargs)


def test_clients_exchange_through_listener_on_loopback_only(free_port: Callable[[], int]) -> None:
    port = free_port()
    before = _own_socket_inodes()  # sockets other tests in this process may still hold
    gateway = open_session(listen_port=port)
    sim = open_session(connect_port=port)
    console = open_session(connect_port=port)
    try:
        received: list[dict] = []
        got_three = threading.Event()

        def on_truth(sample: zenoh.Sample) -> None:
            received.append(json.loads(sample.payload.to_bytes()))
            if len(received) >= 3:
                got_three.set()

        def on_control(query: zenoh.Query) -> None:
            request = json.loads(query.payload.to_bytes()) if query.payload else {}
            query.reply(query.key_expr, json.dumps({"status": "ok", "echo": request.get("action")}))

        subscriber = console.declare_subscriber(KEYS.truth, on_truth)
        queryable = sim.declare_queryable(KEYS.sim_control, on_control)
        # Interest propagation is asynchronous: publish until the console hears three, bounded.
        tick = 0
        while not got_three.is_set() and tick < 200:
            sim.put(KEYS.truth, json.dumps({"tick": tick}))
            tick += 1
            got_three.wait(0.05)
        assert len(received) >= 3
        ticks = [r["tick"] for r in received]
        assert ticks == sorted(ticks)

        replies = []
        for _attempt in range(20):
            replies = [
                json.loads(r.ok.payload.to_bytes())
                for r in console.get(KEYS.sim_control, payload=json.dumps({"action": "state"}), timeout=2.0)
                if r.ok is not None
            ]
            if replies:
                break
        assert replies == [{"status": "ok", "echo": "state"}]

        inodes = _own_socket_inodes() - before
        tcp = _own_inet_sockets("tcp", inodes)
        assert tcp, "the sessions should hold TCP sockets"
        assert all(local.startswith("0100007F:") for local, _state in tcp), tcp  # 127.0.0.1
        assert _own_inet_sockets("tcp6", inodes) == []
        assert _own_inet_sockets("udp", inodes) == []
        assert _own_inet_sockets("udp6", inodes) == []
        # A multicast membership needs a UDP or raw socket: with none, this process has none.
        assert _own_inet_sockets("raw", inodes) == []
        assert _own_inet_sockets("raw6", inodes) == []
        with open("/proc/net/igmp") as handle:
            assert ZENOH_SCOUTING_GROUP_HEX not in handle.read()
        subscriber.undeclare()
        queryable.undeclare()
    finally:
        console.close()
        sim.close()
        gateway.close()


def test_connect_without_listener_and_port_in_use(free_port: Callable[[], int]) -> None:
    port = free_port()
    with pytest.raises(ZenohConfigError, match="is the gateway running"):
        open_session(connect_port=port)
    first = open_session(listen_port=port)
    try:
        with pytest.raises(ZenohConfigError, match="already listening"):
            open_session(listen_port=port)
    finally:
        first.close()


def _every_config_we_build(tmp_path) -> list[tuple[str, zenoh.Config]]:
    users = tmp_path / "users.txt"
    users.write_text("tc:pw:conductor\nbed:pw2:testbed\n", encoding="utf-8")
    auth = AuthFile.load(users)
    return [
        ("router", make_config(listen_port=7447)),
        ("client", make_config(connect_port=7447)),
        ("router --auth", make_config(listen_port=7447, auth=auth, dictionary_file=str(users),
                                      keys=RigKeys("rig-7"))),
        ("client --auth", make_config(connect_port=7447, credential=auth.first("conductor"))),
    ]


def test_every_config_we_build_is_loopback_tcp_without_scouting_or_gossip(tmp_path) -> None:
    for name, config in _every_config_we_build(tmp_path):
        settings = json.loads(str(config))
        assert settings["scouting"]["multicast"]["enabled"] is False, name
        assert settings["scouting"]["gossip"]["enabled"] is False, name
        assert settings["transport"]["shared_memory"]["enabled"] is False, name
        endpoints = settings["listen"]["endpoints"] + settings["connect"]["endpoints"]
        assert len(endpoints) == 1, (name, endpoints)
        assert all(e.startswith("tcp/127.0.0.1:") for e in endpoints), (name, endpoints)


def test_auth_turns_on_usrpwd_and_a_default_deny_policy(tmp_path) -> None:
    built = dict(_every_config_we_build(tmp_path))
    router = json.loads(str(built["router --auth"]))
    assert router["transport"]["auth"]["usrpwd"]["dictionary_file"] == str(tmp_path / "users.txt")
    acl = router["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    conduct = {r["id"]: r for r in acl["rules"] if r["id"].startswith("conduct-tc")}
    assert conduct["conduct-tc-in"]["key_exprs"] == [f"vstb/rig-7/{k}/tc" for k in
                                                     ("cmd", "authority", "reset", "advance", "sim/control")]
    asks, answers = conduct["conduct-tc-in"], conduct["conduct-tc-out"]
    assert (asks["flows"], asks["messages"]) == (["ingress"], ["query"])
    assert (answers["flows"], answers["messages"]) == (["egress"], ["reply"])
    # listeners only hear: they may not publish on what the gateway and the emulator publish
    listen_in = next(r for r in acl["rules"] if r["id"] == "listen-in")
    assert listen_in["messages"] == ["declare_subscriber"] and "vstb/rig-7/holder" in listen_in["key_exprs"]
    client = json.loads(str(built["client --auth"]))
    assert client["transport"]["auth"]["usrpwd"]["user"] == "tc"
    assert "access_control" not in client or not client["access_control"].get("enabled")
    plain = json.loads(str(built["router"]))
    assert not plain.get("access_control", {}).get("enabled")


def test_a_config_file_does_not_mix_with_auth(tmp_path) -> None:
    with pytest.raises(ZenohConfigError, match="do not mix"):
        open_session(connect_port=7447, config_file=tmp_path / "x.json5",
                     credential=Credential("tc", "pw", "conductor"))


_THREADS_OF_A_ROUTER_AND_A_CLIENT = """
import os, sys
from wire.zenoh_config import open_session
router = open_session(listen_port=int(sys.argv[1]))
client = open_session(connect_port=int(sys.argv[1]))
tasks = os.listdir("/proc/self/task")
print(" ".join(open(f"/proc/self/task/{t}/comm").read().strip() for t in tasks))
client.close()
router.close()
"""


@pytest.mark.parametrize("environment, expected, absent", [
    (None, {"app-0"}, {"rx-0", "rx-1", "acc-0", "acc-1"}),  # rx and acc handed over to app
    ("(rx: (worker_threads: 1))", {"acc-0"}, {"rx-1"}),  # the environment's own setting wins
])
def test_sessions_run_on_the_projects_zenoh_runtime_unless_the_environment_says_otherwise(
        free_port: Callable[[], int], environment: str | None, expected: set[str], absent: set[str]) -> None:
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    if environment is not None:
        env["ZENOH_RUNTIME"] = environment
    out = subprocess.run([sys.executable, "-c", _THREADS_OF_A_ROUTER_AND_A_CLIENT, str(free_port())],
                         env=env, capture_output=True, text=True, timeout=60, check=True).stdout
    threads = set(out.split())
    assert expected <= threads and not absent & threads, threads
