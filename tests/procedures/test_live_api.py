"""The procedure API against a live stack: `vstb sim` (kinematic plant) and `vstb gateway` as processes.

One stack for the module: the tests run one after another on it, as legs in the Mars Yard do,
each placing its goal relative to where the rover is.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import pytest

from gateway.stack import Stack
from procedures.api import CommandOutcomeError, Conductor, SimTimeout, TestBuddies
from procedures.client import GroundClient
from procedures.frames import RoverPoint, SitePoint, rover_to_site
from vstb_sim.zenoh_io import NOT_HOLDER


@pytest.fixture(scope="module")
def stack(tmp_path_factory) -> Iterator[Stack]:
    run_dir = tmp_path_factory.mktemp("live-api")
    # --silence 10 and a 60 s authority: the defaults (1 s, 5 s of wall) trip when a loaded machine stalls the
    # emulator or the conductor's keepalive (procedures/campaign.py says the same of the silence); the 5 s
    # in gateway_args is there to be overridden by authority_timeout_s (see the test below)
    with Stack(plant="kinematic", terrain="flat", seed=3, run_dir=run_dir,
               gateway_args=["--silence", "10", "--authority-timeout", "5"],
               authority_timeout_s=60.0) as running:
        yield running


@pytest.fixture(scope="module")
def tc(stack: Stack) -> Iterator[Conductor]:
    with Conductor.connect(stack.zenoh_port, client_id="live-tc", log_path=str(stack.log_path)) as conductor:
        yield conductor


@pytest.fixture(scope="module")
def buddies(stack: Stack) -> Iterator[TestBuddies]:
    # the buddies act for the conductor: moving the anchor needs the authority holder's id
    with GroundClient(stack.zenoh_port, "live-tc") as client:
        yield TestBuddies(client, log_path=str(stack.log_path))


def _set_goal(tc: Conductor, goal: RoverPoint) -> SitePoint:
    """NAV_GOAL at `goal` in the rover frame now; returns the goal placed the same way on truth."""
    site = rover_to_site(goal, tc.estimate())
    reply = tc.send_and_assert("NAV_GOAL", {"x_m": site.x, "y_m": site.y})
    assert reply.command_id is not None
    tc.await_completion(reply.command_id, timeout_sim_s=10.0)
    return rover_to_site(goal, tc.truth_pose())


def test_the_stacks_own_authority_timeout_wins_over_one_in_its_gateway_args(tc: Conductor) -> None:
    # Monte Carlo stacks pass the campaign's gateway arguments (20 s) and ask for 30 s; they used to get 20
    assert tc.client.authority_timeout_s == 60.0


def test_arc_to_ends_pointing_at_the_goal(tc: Conductor) -> None:
    goal = _set_goal(tc, RoverPoint(3.0, 1.2))
    reply = tc.send_and_assert("ARC_TO", {"arc_length_m": 1.2, "waydisc_m": 0.0})
    assert reply.command_id is not None
    event = tc.await_completion(reply.command_id, timeout_sim_s=200.0, reason_contains="pointing")
    assert event["command"] == "ARC_TO"
    tc.await_stopped()
    error = tc.assert_pointing(goal, end="front", tol_rad=math.radians(1.0))
    assert abs(error) <= math.radians(1.0)


def test_invalid_command_is_rejected_and_nothing_moves(tc: Conductor) -> None:
    _set_goal(tc, RoverPoint(2.0, 0.5))
    reply = tc.send_and_assert(
        "ARC_UNTIL_TO",
        {"arc_length_m": 2.0, "delta_heading_rad": 0.1, "standoff_m": -1.0},
        outcome="rejected",
        reason_contains="standoff_m",
    )
    assert reply.command_id is None
    tc.assert_no_motion(3.0)
    with pytest.raises(CommandOutcomeError, match="expected accepted; seen rejected"):
        tc.send_and_assert("ARC_TO", {"arc_length_m": 99.0})


def test_panic_from_a_buddy_stops_latches_and_resets(tc: Conductor, buddies: TestBuddies) -> None:
    _set_goal(tc, RoverPoint(4.0, 0.4))
    reply = tc.send_and_assert("ARC_TO", {"arc_length_m": 3.0, "waydisc_m": 0.0})
    assert reply.command_id is not None
    tc.await_event(kind="started", command_id=reply.command_id, timeout_sim_s=20.0)
    tc.wait_sim_s(8.0)
    latched = buddies.press_panic()
    event = tc.await_completion(
        reply.command_id, timeout_sim_s=10.0, expect="faulted", reason_contains="panic stop"
    )
    stopped_at = tc.await_stopped(timeout_sim_s=5.0, since_s=float(latched["time_s"]))
    assert stopped_at - float(latched["time_s"]) <= 1.0, (
        f"expected every wheel stopped within 1 s of the panic at {latched['time_s']}; "
        f"seen stopped at {stopped_at} (event {event}); log {tc.log_path}"
    )
    tc.assert_no_motion(5.0)
    tc.send_and_assert(
        "ARC", {"arc_length_m": 0.5, "delta_heading_rad": 0.0}, outcome="rejected", reason_contains="panic"
    )
    tc.reset()
    again = tc.send_and_assert("ARC", {"arc_length_m": 0.3, "delta_heading_rad": 0.0})
    assert again.command_id is not None
    tc.await_completion(again.command_id, timeout_sim_s=60.0)


def test_a_client_without_authority_is_refused(stack: Stack, tc: Conductor) -> None:
    with GroundClient(stack.zenoh_port, "intruder") as other:
        refused = other.take_authority()
        assert (refused.status, refused.holder) == ("refused", "live-tc")
        reply = other.command("ARC", {"arc_length_m": 1.0, "delta_heading_rad": 0.0})
        assert (reply.status, reply.reason) == ("rejected", "no command authority")
        moved = other.sim_control("move_anchor", x=1.0, y=1.0)  # nor change the testbed
        assert moved == {"status": "rejected", "reason": NOT_HOLDER}


def test_a_wait_that_cannot_be_met_times_out_in_sim_time(tc: Conductor) -> None:
    start = tc.sim_time_s
    with pytest.raises(SimTimeout) as failure:
        tc.await_event(kind="completed", command_id=987654, timeout_sim_s=2.0)
    assert tc.sim_time_s is not None and start is not None and tc.sim_time_s - start >= 2.0
    assert f"log: {tc.log_path}" in str(failure.value)


def test_buddies_walk_the_anchor(tc: Conductor, buddies: TestBuddies) -> None:
    pose = tc.truth_pose()
    buddies.walk_umbilical_to(SitePoint(pose.x - 2.0, pose.y + 1.0))
    tc.wait_sim_s(0.5)
    state = buddies.client.sim_control("state")
    assert state["anchor"] == pytest.approx([pose.x - 2.0, pose.y + 1.0], abs=1e-9), state["anchor"]
