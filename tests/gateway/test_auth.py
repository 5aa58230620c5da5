"""--auth: zenoh usrpwd sign-in and access control per role on the gateway's router (wire.zenoh_auth).

A real router session with the gateway's GroundServer, the emulator's SimZenoh signed in as the
testbed user, and clients signed in as a conductor, a second conductor, an observer and a guest, all
on 127.0.0.1.
"""

from __future__ import annotations

import json

import can
import pytest

from gateway.ground import Authority, GroundServer
from gateway.stack import Stack, wait_for
from procedures.client import NOT_PERMITTED, GroundClient, GroundClientError
from vstb_sim.emulator import Emulator
from vstb_sim.kinematic import KinematicPlant
from vstb_sim.zenoh_io import NOT_HOLDER, SimZenoh
from wire.keys import DEFAULT_KEYS as KEYS
from wire.ports import free_port
from wire.zenoh_auth import AuthFile, AuthFileError, Credential
from wire.zenoh_config import ZenohConfigError, open_session

USERS = """\
# user:password:role
tc:tc-secret:conductor
tc2:tc2-secret:conductor
obs:obs-secret:observer
guest:guest-secret:guest
bed:bed-secret:testbed
"""
ARC = {"arc_length_m": 0.5, "delta_heading_rad": 0.0}


class AuthRig:
    """The gateway's router with --auth, its GroundServer, and the emulator signed in as `bed`."""

    def __init__(self, rig, auth: AuthFile) -> None:
        self.rig, self.auth = rig, auth
        self.port = free_port()
        self.router = open_session(listen_port=self.port, auth=auth)
        self.server = GroundServer(self.router, rig.gateway, Authority(timeout_s=30.0))
        rig.gateway.publisher = self.server
        self.bus = can.Bus(interface="virtual", channel=f"vstb-auth-sim-{self.port}")
        self.emulator = Emulator(KinematicPlant(), self.bus)
        self.sim = SimZenoh(self.emulator, self.port, credential=auth.first("testbed"))
        self.clients: list[GroundClient] = []
        # the emulator's queryable reaches the router a moment after its session opens (the router's own
        # session is not subject to the policy, so it can ask)
        state_key = KEYS.for_client(KEYS.sim_control, "tc")
        assert wait_for(lambda: list(self.router.get(state_key, payload='{"action": "state"}', timeout=1.0)),
                        20.0), "the emulator's sim/control never reached the router"

    def client(self, user: str) -> GroundClient:
        client = GroundClient(self.port, user, query_timeout_s=2.0, credential=self.auth.user(user))
        self.clients.append(client)
        return client

    def close(self) -> None:
        for client in self.clients:
            client.close()
        self.sim.close()
        self.bus.shutdown()
        self.server.close()
        self.router.close()


@pytest.fixture
def auth(tmp_path) -> AuthFile:
    path = tmp_path / "users.txt"
    path.write_text(USERS, encoding="utf-8")
    return AuthFile.load(path)


@pytest.fixture
def secured(make_rig, auth):
    rig = AuthRig(make_rig(), auth)
    yield rig
    rig.close()


def test_a_wrong_password_or_no_credentials_is_refused_when_the_session_opens(secured):
    for credential in (Credential("tc", "not-the-password", "conductor"), None):
        with pytest.raises(ZenohConfigError, match="cannot open zenoh session"):
            open_session(connect_port=secured.port, credential=credential).close()
    # the router read its users when it opened (open_session deletes the file right after)
    right = secured.client("tc")
    assert right.status()["authority"] is None


def test_an_observer_hears_everything_and_cannot_command(secured):
    obs = secured.client("obs")
    telemetry: list[dict] = []
    obs.on_telemetry(telemetry.append)
    queries_before = secured.server.stats.queries
    for ask in (lambda: obs.take_authority(), lambda: obs.command("ARC", ARC), lambda: obs.reset(),
                lambda: obs.advance(1), lambda: obs.sim_control("state")):
        with pytest.raises(GroundClientError, match=NOT_PERMITTED.replace("(", r"\(").replace(")", r"\)")):
            ask()
    assert secured.server.stats.queries == queries_before  # the router dropped them: none reached us
    assert obs.status()["authority"] is None  # status is an observer's
    assert wait_for(lambda: (secured.rig.testbed.step() or True) and len(telemetry) >= 3, 10.0)
    assert telemetry[-1]["tick"] >= 2


def test_truth_reaches_the_signed_in_and_verdicts_reach_the_gateway(secured):
    tc, obs = secured.client("tc"), secured.client("obs")
    truths: list[dict] = []
    obs.on_truth(truths.append)
    verdicts: list[dict] = []
    sub = secured.router.declare_subscriber(
        KEYS.verdict, lambda s: verdicts.append(json.loads(s.payload.to_string())))
    try:
        # declarations propagate asynchronously: publish until heard, bounded
        assert wait_for(lambda: secured.sim.publish_truth({"tick": 1}) or truths, 10.0)
        assert wait_for(lambda: tc.publish_verdict({"test": "T1", "passed": True}) or verdicts, 10.0)
        assert truths[-1] == {"tick": 1} and verdicts[-1] == {"test": "T1", "passed": True}
        assert secured.sim.publish_errors == 0
    finally:
        sub.undeclare()


def test_a_forged_client_id_gains_nothing(secured):
    tc, tc2 = secured.client("tc"), secured.client("tc2")
    assert tc.take_authority().status == "granted"
    # another signed-in user cannot reach tc's keys at all ...
    for key in (KEYS.cmd, KEYS.authority, KEYS.reset):
        replies = list(tc2._session.get(KEYS.for_client(key, "tc"), payload=json.dumps(
            {"client": "tc", "command": "ARC", "args": ARC, "action": "release"}), timeout=2.0))
        assert replies == []
    # ... and on its own keys, writing tc's id into the payload changes nothing
    forged = list(tc2._session.get(KEYS.for_client(KEYS.cmd, "tc2"), payload=json.dumps(
        {"client": "tc", "command": "ARC", "args": ARC}), timeout=2.0))
    assert [json.loads(r.ok.payload.to_string()) for r in forged] == [
        {"status": "rejected", "reason": "no command authority"}]
    assert tc2.take_authority().status == "refused"
    # nor can it announce itself as the holder to the emulator: only the gateway publishes there
    for _ in range(20):
        tc2._session.put(KEYS.holder, json.dumps({"holder": "tc2", "valid_s": 60.0}))
    assert not wait_for(lambda: secured.sim.holder.holds("tc2"), 1.0)  # 1 s: it never comes
    assert tc2.sim_control("move_anchor", x=1.0, y=2.0) == {"status": "rejected", "reason": NOT_HOLDER}
    assert secured.server.authority.holder == "tc"
    assert tc.command("ARC", ARC).accepted


def test_panic_works_for_everyone(secured):
    for user in ("guest", "obs", "tc2", "tc"):
        secured.rig.testbed.step()
        answer = secured.client(user).panic(source=f"{user}'s button")
        assert answer["status"] == "latched", (user, answer)
    guest = secured.clients[0]
    with pytest.raises(GroundClientError, match="not permitted"):
        guest.status()  # a guest may panic, and nothing else


def test_only_the_authority_holder_changes_the_testbed(secured):
    tc = secured.client("tc")
    assert tc.sim_control("state")["status"] == "ok"  # reading is anyone's who may ask
    refused = tc.sim_control("inject_fault", kind="drive_stall", node="LF")
    assert refused == {"status": "rejected", "reason": NOT_HOLDER}
    assert tc.take_authority().status == "granted"
    assert wait_for(lambda: secured.sim.holder.holds("tc"), 5.0)
    assert tc.sim_control("move_anchor", x=1.0, y=2.0)["status"] == "ok"
    tc.release_authority()
    assert wait_for(lambda: not secured.sim.holder.holds("tc"), 5.0)
    assert tc.sim_control("move_anchor", x=3.0, y=2.0)["reason"] == NOT_HOLDER


@pytest.mark.parametrize(("text", "needle"), [
    ("tc:pw\n", "line 1: expected USER:PASSWORD:ROLE"),
    ("tc:pw:admin\n", "role 'admin' is not one of conductor, observer, testbed, guest"),
    ("tc::conductor\n", "empty password"),
    ("t/c:pw:conductor\n", "user 't/c' must be"),
    ("tc:a:conductor\ntc:b:observer\n", "line 2: user tc is listed twice"),
    ("# nobody\n", "no users"),
])
def test_a_bad_auth_file_is_refused_naming_the_line(tmp_path, text, needle):
    path = tmp_path / "users.txt"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(AuthFileError, match=needle.replace("(", r"\(")):
        AuthFile.load(path)


def test_a_stack_with_auth_signs_everyone_in(tmp_path, auth):
    """The real gateway and emulator processes with --auth: the conductor and the buddies sign in as
    the first conductor, the emulator as the testbed user, and a session without credentials is
    refused."""
    from procedures.session import StackSession

    with Stack(plant="kinematic", terrain="flat", run_dir=tmp_path, auth=auth.path,
               gateway_args=("--pace",)) as stack:
        assert " auth=on " in stack.gateway.ready_line
        with pytest.raises(ZenohConfigError):
            open_session(connect_port=stack.zenoh_port).close()
        session = StackSession(stack, client_id="ignored-when-signed-in")
        try:
            assert session.conductor.client.client_id == "tc"
            assert session.cable_length_m > 0.0  # read from the emulator over sim/control
            assert session.buddy_client.sim_control("move_anchor", x=0.5, y=0.0)["status"] == "ok"
            assert session.conductor.client.command("TURN", {"delta_heading_rad": 0.1}).accepted
        finally:
            session.close()
