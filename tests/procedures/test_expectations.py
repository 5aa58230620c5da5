"""The predicates on hand-made observations: each one passes where it should and fails saying why."""

from __future__ import annotations

import math
from dataclasses import replace

from procedures.cases import TestCase
from procedures.expectations import Observation, evaluate
from procedures.frames import Pose, RoverPoint, SitePoint
from procedures.matrix import TOLERANCE_KEYS

ORIGIN = Pose(0.0, 0.0, 0.0)


def _test(expect: dict, args: dict | None = None) -> TestCase:
    return TestCase(
        scenario_id="X1",
        table=3,
        scenario=1,
        name="t",
        command="ARC_TO",
        args=args or {"arc_length_m": 3.0, "waydisc_m": 0.5},
        goal_name=None,
        goal_rover_m=RoverPoint(3.0, 0.0),
        setup=(),
        during=(),
        teardown=(),
        expect={"outcome": "completed", **expect},
        tolerances=dict(TOLERANCE_KEYS),
        timeout_sim_s=None,
    )


def _obs(
    end: Pose, path_m: float = 2.5, kind: str = "completed", estimate: Pose | None = None
) -> Observation:
    return Observation(
        reply_status="accepted",
        reply_reason="",
        ending={"kind": kind, "reason": "waydisc"},
        start_truth=ORIGIN,
        end_truth=end,
        start_estimate=ORIGIN,
        end_estimate=estimate or end,
        goal_truth=SitePoint(3.0, 0.0),
        goal_estimate=SitePoint(3.0, 0.0),
        path_m=path_m,
        max_translation_m=math.hypot(end.x, end.y),
        max_turn_rad=abs(end.heading),
    )


def _failed(test: TestCase, obs: Observation) -> list[str]:
    return [str(c) for c in evaluate(test, obs) if not c.passed]


def test_on_waydisc_and_pointing_pass_on_both_views() -> None:
    test = _test({"points": "front", "on_waydisc": True, "less_distance": True, "moved": True})
    assert _failed(test, _obs(Pose(2.5, 0.0, 0.0))) == []


def test_less_distance_fails_on_a_drive_of_the_full_length_and_says_what_it_saw() -> None:
    assert _failed(_test({"less_distance": True}), _obs(Pose(2.95, 0.0, 0.0), path_m=2.95)) == [
        "less_distance: expected less than the commanded 3.00 m by more than 0.1 m; "
        "seen drove 2.950 m of truth track"]
    assert _failed(_test({"less_distance": False}), _obs(Pose(2.5, 0.0, 0.0), path_m=2.5)) == [
        "less_distance: expected no less than the commanded 3.00 m, within 0.1 m; "
        "seen drove 2.500 m of truth track"]
    assert _failed(_test({"less_distance": False}), _obs(Pose(2.95, 0.0, 0.0), path_m=2.95)) == []


def test_waydisc_miss_is_reported_with_what_was_seen() -> None:
    failures = _failed(_test({"on_waydisc": True}), _obs(Pose(1.5, 0.0, 0.0)))
    assert failures == [
        "on_waydisc: expected 0.50 m from the goal within 0.100 m; seen 1.500 m from the goal",
        "on_waydisc (truth): expected 0.50 m from the goal within 0.225 m; seen 1.500 m from the goal",
    ]


def test_pointing_near_the_goal_is_judged_by_the_offset_from_the_axis() -> None:
    test = _test({"points": "front"})
    # 0.5 m from the goal, heading 8 deg off: the goal is 7 cm off the axis, within position_tol_m.
    assert _failed(test, _obs(Pose(2.5, 0.0, math.radians(8.0)))) == []
    # 2 m from the goal, 8 deg off: 28 cm off the axis, beyond both tolerances.
    failures = _failed(test, _obs(Pose(1.0, 0.0, math.radians(8.0))))
    assert len(failures) == 2 and failures[0].startswith("points_front: expected the front pointing"), (
        failures
    )


def test_truth_gets_the_odometry_allowance_and_the_estimate_does_not() -> None:
    test = _test({"at_goal": True}, args={"arc_length_m": 4.0, "waydisc_m": 0.0})
    obs = _obs(Pose(2.82, 0.0, 0.0), path_m=3.0, estimate=Pose(3.0, 0.0, 0.0))
    # Truth 18 cm short: beyond 0.10 m but within 0.10 + 0.05 x 3 m; the estimate is on the goal.
    assert _failed(test, obs) == []
    failures = _failed(test, replace(obs, end_estimate=Pose(2.82, 0.0, 0.0)))
    assert failures == ["at_goal: expected on the goal within 0.100 m; seen 0.180 m from the goal"]


def test_refused_needs_no_motion_and_a_refusal() -> None:
    test = _test({"reason_contains": "obstacle"})
    test = replace(test, expect={"outcome": "refused", "reason_contains": "obstacle", "moved": False})
    refused = replace(
        _obs(ORIGIN, path_m=0.0),
        reply_status="rejected",
        reply_reason="GUARDED: obstacle at ...",
        ending=None,
    )
    assert _failed(test, refused) == []
    drove = replace(
        _obs(Pose(0.5, 0.0, 0.0), path_m=0.5), ending={"kind": "faulted", "reason": "GUARDED: obstacle"}
    )
    failures = _failed(test, drove)
    assert failures[0].startswith(
        "outcome: expected refused; seen faulted (GUARDED: obstacle), moved up to 0.500 m"
    )
    assert failures[1].startswith("moved: expected no motion; seen moved up to 0.500 m")


def test_stop_latency_and_latch_probe() -> None:
    test = _test({"stops_within_s": 1.0, "rejected_while_latched": True})
    obs = replace(
        _obs(Pose(0.6, 0, 0)), stop_latency_s=0.5, rejected_while_latched="rejected: panic stop latched"
    )
    assert _failed(test, obs) == []
    late = replace(obs, stop_latency_s=1.5, rejected_while_latched="accepted")
    assert _failed(test, late) == [
        "stops_within_s: expected every wheel stopped within 1.00 s; "
        "seen stopped 1.500 s after the interruption",
        "rejected_while_latched: expected a command during the latch rejected; seen accepted",
    ]


def test_full_distance_allows_the_odometry_fraction_of_the_commanded_length() -> None:
    """full_distance judges the truth path, so slip may shorten it by odometry_tol_frac of the commanded
    length on top of distance_tol_m. Just inside passes only because of that allowance; just outside fails."""
    commanded_m = 4.0
    test = _test({"full_distance": True}, args={"arc_length_m": -commanded_m, "waydisc_m": 0.0})
    tol = TOLERANCE_KEYS["distance_tol_m"]
    allowance = TOLERANCE_KEYS["odometry_tol_frac"] * commanded_m
    inside = _obs(Pose(0.0, 0.0, 0.0), path_m=commanded_m - tol - allowance + 0.005)
    outside = replace(inside, path_m=commanded_m - tol - allowance - 0.005)
    assert commanded_m - inside.path_m > tol  # without the allowance this one would fail
    assert _failed(test, inside) == []
    failures = _failed(test, outside)
    assert len(failures) == 1 and failures[0].startswith(
        f"full_distance: expected the commanded {commanded_m:.2f} m within {tol + allowance:.2f} m"), failures
    # and the negation: "full_distance": False passes exactly where True fails
    negated = _test({"full_distance": False}, args={"arc_length_m": commanded_m, "waydisc_m": 0.0})
    assert _failed(negated, outside) == [] and len(_failed(negated, inside)) == 1
