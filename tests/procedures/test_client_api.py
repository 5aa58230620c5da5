"""GroundClient and Conductor against a scripted stand-in gateway (no emulator, no model).

These pin the client's request shapes to DESIGN.md's zenoh table and the procedure API's
waiting and failure behaviour; the live-stack tests (test_live_api.py) check the same API
against the real gateway and emulator.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable, Iterator

import pytest

from procedures.api import (
    CommandOutcomeError,
    Conductor,
    MotionAssertionError,
    PoseAssertionError,
    SimTimeout,
    TestBuddies,
    WallClockTimeout,
)
from procedures.client import AuthorityLostError, GroundClient
from procedures.errors import ProcedureError
from procedures.frames import (
    FrameError,
    Pose,
    RoverPoint,
    SitePoint,
    pointing_error_rad,
    rover_to_site,
    site_to_rover,
)
from tests.procedures.ticker import Ticker
from wire.keys import DEFAULT_KEYS as KEYS


def _wait_for(condition: Callable[[], bool], what: str, attempts: int = 400) -> None:
    """Poll `condition` (bounded, not timed: the count only guards against hanging)."""
    event = threading.Event()
    for _ in range(attempts):
        if condition():
            return
        event.wait(0.01)
    raise AssertionError(f"expected {what}; never seen after {attempts} polls")


@pytest.fixture
def conductor(fake_gateway) -> Iterator[Conductor]:
    with Ticker(fake_gateway):
        tc = Conductor.connect(fake_gateway.port, client_id="tc", log_path="/runs/x/run.mcap")
    try:
        yield tc
    finally:
        tc.close()


def test_command_needs_authority_and_keepalive_runs_while_held(fake_gateway) -> None:
    with GroundClient(fake_gateway.port, "tc", keepalive_s=0.02) as client:
        refused = client.command("ARC", {"arc_length_m": 1.0, "delta_heading_rad": 0.0})
        assert (refused.status, refused.reason) == ("rejected", "no command authority")
        assert client.take_authority().status == "granted"
        accepted = client.command("ARC", {"arc_length_m": 1.0, "delta_heading_rad": 0.0})
        assert accepted.accepted and accepted.command_id == 1
        assert fake_gateway.requests[KEYS.cmd][-1] == {
            "client": "tc",
            "command": "ARC",
            "args": {"arc_length_m": 1.0, "delta_heading_rad": 0.0},
        }
        _wait_for(
            lambda: fake_gateway.count(KEYS.authority, action="keepalive", client="tc") >= 2,
            "two keepalives while authority is held",
        )
        assert client.release_authority().status == "released"
        assert fake_gateway.holder is None


def test_keepalive_on_a_dead_gateway_warns_once_then_reports_authority_lost(fake_gateway, caplog) -> None:
    fake_gateway.grant_timeout_s = 1.0
    lost: list[str] = []
    called = threading.Event()

    def on_lost(reason: str) -> None:
        lost.append(reason)
        called.set()

    client = GroundClient(fake_gateway.port, "tc", keepalive_s=0.05, query_timeout_s=0.2,
                          on_authority_lost=on_lost)
    tc = Conductor(client)
    try:
        assert client.take_authority().status == "granted"
        assert client.authority_timeout_s == 1.0, "the client takes the timeout its grant announces"
        caplog.set_level(logging.WARNING, logger="procedures.client")
        fake_gateway.close()  # the gateway dies: keepalives get no answer
        assert called.wait(60.0), "authority_lost after the authority timeout without an answer"
        assert len(lost) == 1 and lost[0].startswith("no keepalive answered for ")
        assert "the authority timeout is 1 s" in lost[0]
        assert client.authority_lost == lost[0] and tc.authority_lost == lost[0]
        with pytest.raises(AuthorityLostError, match="tc: command authority lost: no keepalive answered"):
            client.check_authority()
        with pytest.raises(AuthorityLostError):  # every wait of the conductor fails at once, saying why
            tc.wait_until("anything", lambda: None, timeout_sim_s=1.0)
        no_answer = [r for r in caplog.records if "got no answer" in r.getMessage()]
        assert len(no_answer) == 1, [r.getMessage() for r in no_answer]  # once, not every 0.05 s
    finally:
        tc.close()
        client.close()


def test_a_refused_keepalive_reports_authority_lost_once(fake_gateway) -> None:
    lost: list[str] = []
    with GroundClient(fake_gateway.port, "tc", keepalive_s=0.02, on_authority_lost=lost.append) as client:
        assert client.take_authority().status == "granted"
        fake_gateway.holder = "intruder"  # the gateway gave authority away (it expired, another took it)
        _wait_for(lambda: bool(lost), "authority_lost after a refused keepalive")
        assert lost == ["keepalive refused (holder intruder): not the holder"]
        assert client.authority_lost == lost[0]


def test_revoked_authority_ends_a_conductor_wait_at_once_and_is_reported_once(fake_gateway) -> None:
    """A supervisor (the console quitting) ends the procedure that commands through this client."""
    lost: list[str] = []
    with GroundClient(fake_gateway.port, "tc", on_authority_lost=lost.append) as client:
        assert client.take_authority().status == "granted"
        tc = Conductor(client)
        waiting: list[BaseException] = []

        def wait_forever() -> None:
            try:
                tc.wait_until("wait for nothing", lambda: False, timeout_sim_s=1e6)
            except BaseException as exc:  # noqa: BLE001 - what ended the wait is the result
                waiting.append(exc)

        waiter = threading.Thread(target=wait_forever)
        waiter.start()
        client.revoke_authority("the console quit")
        client.revoke_authority("a second time")
        waiter.join(timeout=10.0)
        assert not waiter.is_alive() and len(waiting) == 1 and isinstance(waiting[0], AuthorityLostError)
        assert "command authority lost: the console quit" in str(waiting[0])
        assert lost == ["the console quit"] and client.authority_lost == "the console quit"


def test_second_client_is_refused_while_one_holds_authority(fake_gateway) -> None:
    with GroundClient(fake_gateway.port, "tc") as first, GroundClient(fake_gateway.port, "other") as second:
        assert first.take_authority().status == "granted"
        refused = second.take_authority()
        assert (refused.status, refused.holder) == ("refused", "tc")
        assert not second.command("TURN", {"delta_heading_rad": 0.1}).accepted


def test_close_releases_authority(fake_gateway) -> None:
    client = GroundClient(fake_gateway.port, "tc")
    client.take_authority()
    client.close()
    assert fake_gateway.holder is None, (
        f"expected authority released on close; holder is {fake_gateway.holder}"
    )


def test_subscriptions_verdicts_and_sim_control(fake_gateway) -> None:
    with GroundClient(fake_gateway.port, "tc") as client:
        seen: list[dict] = []
        client.on_telemetry(seen.append)
        client.publish_verdict({"test": "t1", "passed": True, "reason": ""})
        _wait_for(
            lambda: fake_gateway.verdicts == [{"test": "t1", "passed": True, "reason": ""}],
            "the verdict at the gateway",
        )
        with Ticker(fake_gateway):
            _wait_for(lambda: len(seen) >= 3, "three telemetry messages")
        assert seen[0]["pose"] == {"x": 0, "y": 0, "heading": 0}
        assert client.sim_control("move_anchor", x=1.0, y=2.0)["status"] == "ok"
        assert fake_gateway.requests[KEYS.sim_control][-1] == {"action": "move_anchor", "x": 1.0, "y": 2.0}


def test_send_and_assert_reports_expected_and_seen(conductor, fake_gateway) -> None:
    fake_gateway.reject_commands["ARC_TO"] = "waydisc_m must be >= 0 (got -1)"
    reply = conductor.send_and_assert(
        "ARC_TO", {"arc_length_m": 1.0, "waydisc_m": -1.0}, outcome="rejected", reason_contains="waydisc_m"
    )
    assert reply.reason.startswith("waydisc_m")
    with pytest.raises(CommandOutcomeError) as failure:
        conductor.send_and_assert("ARC_TO", {"arc_length_m": 1.0, "waydisc_m": -1.0})
    message = str(failure.value)
    assert "expected accepted" in message and "seen rejected waydisc_m" in message
    assert "log: /runs/x/run.mcap" in message


def test_await_completion_and_fault_are_told_apart(conductor, fake_gateway) -> None:
    reply = conductor.send_and_assert("ARC", {"arc_length_m": 1.0, "delta_heading_rad": 0.0})
    fake_gateway.publish_event("completed", 2.0, reply.command_id, "complete")
    event = conductor.await_completion(reply.command_id, timeout_sim_s=5.0)
    assert event["reason"] == "complete"
    second = conductor.send_and_assert("ARC", {"arc_length_m": 1.0, "delta_heading_rad": 0.0})
    fake_gateway.publish_event("faulted", 3.0, second.command_id, "panic stop")
    with pytest.raises(
        CommandOutcomeError, match="expected completed; seen faulted ARC_TO#2 at 3.0: panic stop"
    ):
        conductor.await_completion(second.command_id, timeout_sim_s=5.0)
    assert conductor.await_completion(second.command_id, expect="faulted", reason_contains="panic")


def test_wait_times_out_in_sim_time(conductor, fake_gateway) -> None:
    with Ticker(fake_gateway), pytest.raises(SimTimeout) as failure:
        conductor.await_event(kind="completed", command_id=99, timeout_sim_s=2.0)
    assert "within 2.0 s of sim time" in str(failure.value)
    assert conductor.sim_time_s is not None


def test_wait_gives_up_on_the_wall_clock_when_the_testbed_stops_ticking(conductor) -> None:
    conductor.stall_wall_s = 0.3
    with pytest.raises(WallClockTimeout, match="no sim-time progress"):
        conductor.await_event(kind="completed", timeout_sim_s=1000.0)


def test_assert_no_motion_catches_a_drift(conductor, fake_gateway) -> None:
    with Ticker(fake_gateway, pose_at=lambda t: (0.0, 0.0, 0.0)):
        conductor.assert_no_motion(1.0)
    with (
        Ticker(fake_gateway, pose_at=lambda t: (0.01 * t, 0.0, 0.0)),
        pytest.raises(MotionAssertionError) as failure,
    ):
        conductor.assert_no_motion(30.0)
    assert "expected no motion for 30.0 s" in str(failure.value) and "moved" in str(failure.value)


def test_assert_pointing_front_and_rear(conductor, fake_gateway) -> None:
    with Ticker(fake_gateway, pose_at=lambda t: (1.0, 1.0, math.pi / 4)):
        conductor.wait_sim_s(0.5)
    assert abs(conductor.assert_pointing(SitePoint(3.0, 3.0), end="front", tol_rad=1e-6)) < 1e-9
    assert abs(conductor.assert_pointing(SitePoint(0.0, 0.0), end="rear", tol_rad=1e-6)) < 1e-9
    with pytest.raises(PoseAssertionError, match="pointing error within 1.00 deg") as failure:
        conductor.assert_pointing(SitePoint(3.0, 1.0), end="front", tol_rad=math.radians(1.0))
    assert isinstance(failure.value, ProcedureError) and isinstance(failure.value, AssertionError)


def test_pose_frames_round_trip() -> None:
    pose = Pose(2.0, -1.0, math.radians(30.0))
    site = rover_to_site(RoverPoint(1.5, -0.5), pose)
    back = site_to_rover(site, pose)
    assert isinstance(site, SitePoint) and isinstance(back, RoverPoint)
    assert back.as_list() == pytest.approx([1.5, -0.5], abs=1e-12)
    assert rover_to_site(RoverPoint(1.0, 0.0), pose).as_list() == pytest.approx(
        [2.0 + math.cos(pose.heading), -1.0 + math.sin(pose.heading)]
    )
    # A goal to the right (+y in RNAV) of a rover facing +x is at +90 deg from its front.
    assert pointing_error_rad(Pose(0, 0, 0), SitePoint(0.0, 1.0)) == pytest.approx(math.pi / 2)


def test_a_point_in_the_wrong_frame_is_refused_naming_both_frames() -> None:
    pose = Pose(0.0, 0.0, 0.0)
    with pytest.raises(FrameError, match=r"rover_to_site: expected a RoverPoint, got SitePoint\(x=1.0"):
        rover_to_site(SitePoint(1.0, 2.0), pose)  # type: ignore[arg-type]
    with pytest.raises(FrameError, match="site_to_rover: expected a SitePoint, got RoverPoint"):
        site_to_rover(RoverPoint(1.0, 2.0), pose)  # type: ignore[arg-type]
    with pytest.raises(FrameError, match=r"pointing_error_rad: expected a SitePoint, got \(3.0, 1.0\)"):
        pointing_error_rad(pose, (3.0, 1.0))  # type: ignore[arg-type]
    assert isinstance(FrameError("x"), TypeError) and isinstance(FrameError("x"), ProcedureError)


def test_buddies_walk_the_anchor_and_press_panic(fake_gateway) -> None:
    with GroundClient(fake_gateway.port, "buddies") as client:
        buddies = TestBuddies(client)
        assert buddies.walk_umbilical_to(SitePoint(3.0, -1.0))["status"] == "ok"
        assert fake_gateway.requests[KEYS.sim_control][-1] == {"action": "move_anchor", "x": 3.0, "y": -1.0}
        assert buddies.press_panic()["status"] == "latched"
        assert fake_gateway.requests[KEYS.panic][-1] == {"client": "buddies", "source": "test buddy"}


def test_a_publication_is_read_with_orjson_and_a_json_module_nan_still_reads() -> None:
    """The conductor parses every tick's telemetry with orjson; a publisher that wrote NaN with the json
    module (not JSON, which orjson refuses) is still read, and what is no JSON at all is still refused."""
    from procedures.client import _loads

    parsed = _loads(b'{"tick":3,"pose":{"x":0.00001,"y":1e+16}}')
    assert parsed == {"tick": 3, "pose": {"x": 1e-05, "y": 1e16}}
    nan = _loads(b'{"x": NaN, "y": Infinity}')
    assert math.isnan(nan["x"]) and nan["y"] == math.inf
    with pytest.raises(ValueError):
        _loads(b'{"x": ')
