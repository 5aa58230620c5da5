"""Property tests of the ARC_TO / ARC_UNTIL_TO math (firmware_model.arcs) against first principles.

Where a property needs "does the front (rear) point at the goal here", it asks the test's own signed
pointing error on the oracle's arc points (tests/procedures/oracle.py), never `arcs.pointing_terms`,
which is part of the code under test.
"""

from __future__ import annotations

import math

import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from firmware_model import arcs, geometry
from tests.procedures import oracle

SETTINGS = settings(max_examples=250, deadline=None)

coord = st.floats(-20.0, 20.0, allow_nan=False)
length = st.floats(-20.0, 20.0, allow_nan=False).filter(lambda d: abs(d) > 1e-3)
heading = st.one_of(st.floats(-4 * math.pi, 4 * math.pi), st.floats(-1e-6, 1e-6), st.just(0.0))
disc = st.one_of(st.just(0.0), st.floats(0.0, 5.0))


def integrate_arc(d: float, theta: float, steps: int = 4000) -> tuple[float, float, float]:
    """Numerically integrate the unicycle x' = cos h, y' = sin h, h' = theta/d along |d| (midpoint rule)."""
    x = y = h = 0.0
    ds = d / steps
    dh = theta / steps
    for _ in range(steps):
        x += ds * math.cos(h + 0.5 * dh)
        y += ds * math.sin(h + 0.5 * dh)
        h += dh
    return x, y, h


def pointing_error(goal, x, y, h, rear: bool) -> float:
    """Angle (rad) between the front (or rear) direction at (x, y, h) and the direction to the goal."""
    facing = h + (math.pi if rear else 0.0)
    return abs(geometry.wrap_angle(math.atan2(goal[1] - y, goal[0] - x) - facing))


def signed_pointing_error(goal, d: float, theta: float, k: float = 1.0) -> float:
    """Signed angle (rad, wrapped) from the front (rear for d < 0) to the goal at fraction k of the arc,
    on the oracle's arc point. Pointing at the goal is a sign change of this with a jump below pi (a jump
    near 2 pi is the wrap where the rover faces away from the goal)."""
    x, y = oracle.arc_point(k * d, k * theta)
    facing = k * theta + (math.pi if d < 0 else 0.0)
    return math.remainder(math.atan2(goal[1] - y, goal[0] - x) - facing, 2.0 * math.pi)


def crosses_pointing(before: float, after: float) -> bool:
    """True when the signed pointing error changed sign through zero (not through the +-pi wrap)."""
    return (before > 0.0) != (after > 0.0) and abs(before - after) < math.pi


@SETTINGS
@given(d=length, theta=heading)
def test_arc_pose_matches_integration(d, theta):
    x, y, h = arcs.arc_pose(d, theta)
    xi, yi, hi = integrate_arc(d, theta)
    assert math.hypot(x - xi, y - yi) < 1e-5 * max(1.0, abs(d))
    assert h == pytest.approx(hi, abs=1e-9)


@SETTINGS
@given(xg=coord, yg=coord, d=st.one_of(length, st.just(0.0)), w=disc)
def test_arc_to_lands_where_claimed(xg, yg, d, w):
    goal = (xg, yg)
    plan = arcs.arc_to(goal, d, w)
    assert abs(plan.arc_length) <= abs(d) + 1e-12
    assert plan.arc_length == 0.0 or math.copysign(1.0, plan.arc_length) == math.copysign(1.0, d)
    if math.hypot(xg, yg) <= w:
        assert (plan.reason, plan.arc_length, plan.delta_heading) == ("inside_waydisc", 0.0, 0.0)
        return
    if d == 0.0:
        assert plan.reason == "turn_in_place"
        assert pointing_error(goal, 0.0, 0.0, plan.delta_heading, rear=False) < 1e-12
        return
    x, y, h = arcs.arc_pose(plan.arc_length, plan.delta_heading)
    xi, yi, _ = integrate_arc(plan.arc_length, plan.delta_heading)
    assert math.hypot(x - xi, y - yi) < 1e-5 * max(1.0, abs(plan.arc_length))
    distance = math.hypot(xg - x, yg - y)
    if plan.meets_waydisc:
        assert distance == pytest.approx(w, abs=1e-9 * max(1.0, math.hypot(xg, yg)))
    else:
        assert plan.arc_length == d
        assert distance >= w - 1e-9
    if plan.points_at_goal and distance > 1e-6:
        assert pointing_error(goal, x, y, h, rear=d < 0) < 1e-9
    if plan.reason != "no_solution":
        assert plan.points_at_goal


@SETTINGS
@given(xg=coord, yg=coord, d=length, w=disc)
def test_arc_to_prefers_the_waydisc_when_reachable(xg, yg, d, w):
    """If the commanded length is enough to meet the waydisc, the plan meets it (paper: 'greater' erratum)."""
    assume(math.hypot(xg, yg) > w + 1e-6)
    long_plan = arcs.arc_to((xg, yg), math.copysign(50.0, d), w)
    assume(long_plan.meets_waydisc)
    plan = arcs.arc_to((xg, yg), d, w)
    assert plan.meets_waydisc == (abs(long_plan.arc_length) <= abs(d))


@SETTINGS
@given(xg=coord, yg=coord, d=length, w=disc)
def test_arc_to_takes_the_smallest_heading_change(xg, yg, d, w):
    """Policy: no arc of the commanded length with a smaller |theta| points (front/rear) at the goal."""
    plan = arcs.arc_to((xg, yg), d, w)
    assume(plan.reason == "pointing" and abs(plan.delta_heading) > 1e-6)
    bound = abs(plan.delta_heading) - max(1e-6 * abs(plan.delta_heading), 1e-9)  # 1e-9 rad: a rounding tie
    for direction in (1.0, -1.0):
        n = 2000
        prev = signed_pointing_error((xg, yg), d, 0.0)
        for i in range(1, n + 1):
            t = direction * bound * i / n
            cur = signed_pointing_error((xg, yg), d, t)
            if crosses_pointing(prev, cur):
                pytest.fail(f"theta={t} also points at the goal, smaller than {plan.delta_heading}")
            prev = cur


def _conditions(goal, d, theta, w, k, normal):
    """(distance to goal, signed distance past the goal line or None, signed pointing error) at fraction k."""
    x, y = oracle.arc_point(k * d, k * theta)
    past = None if normal is None else (x - goal[0]) * normal[0] + (y - goal[1]) * normal[1]
    return math.hypot(goal[0] - x, goal[1] - y), past, signed_pointing_error(goal, d, theta, k)


@settings(max_examples=250, deadline=None)
@given(xg=coord, yg=coord, d=length, theta=heading, w=disc, goal_line=st.booleans())
@example(xg=4.0, yg=1.192092896e-07, d=7.0, theta=1.192092896e-07, w=0.0, goal_line=False)  # CI, stop 19
def test_arc_until_to_returns_the_first_stop(xg, yg, d, theta, w, goal_line):
    goal = (xg, yg)
    rho = math.hypot(xg, yg)
    assume(rho > 1e-3 and abs(rho - w) > 1e-6)
    stop = arcs.arc_until_to(goal, d, theta, w, goal_line=goal_line)
    assert 0.0 <= stop.fraction <= 1.0
    if stop.fraction == 0.0:
        assert stop.reason in ("inside_waydisc", "already_pointing", "moving_away")
        if stop.reason == "moving_away":
            assert math.copysign(1.0, d) * xg <= 1e-12 * rho
        if stop.reason == "inside_waydisc":
            assert rho <= w
        return
    normal = (xg / rho, yg / rho) if goal_line else None
    dist, past, _ = _conditions(goal, d, theta, w, stop.fraction, normal)
    x, y, hd = arcs.arc_pose(d, theta, stop.fraction)
    scale = max(1.0, rho, abs(d))
    if stop.reason == "pointing":
        assert pointing_error(goal, x, y, hd, rear=d < 0) < 1e-9 * max(1.0, scale / dist)
    elif stop.reason == "waydisc":
        assert dist == pytest.approx(w, abs=1e-8 * scale)
    elif stop.reason == "goal_line":
        assert past == pytest.approx(0.0, abs=1e-8 * scale)
    elif stop.reason == "closest_approach":
        before = _conditions(goal, d, theta, w, max(0.0, stop.fraction - 1e-4), normal)[0]
        after = _conditions(goal, d, theta, w, min(1.0, stop.fraction + 1e-4), normal)[0]
        assert dist <= before + 1e-9 * scale and (stop.fraction == 1.0 or dist <= after + 1e-9 * scale)
    else:
        assert stop.reason == "complete" and stop.fraction == 1.0
    # No earlier fraction meets any condition (sampled finely; margins keep the check robust).
    n = 400
    prev = _conditions(goal, d, theta, w, 0.0, normal)
    for i in range(1, n):
        k = stop.fraction * i / n
        cur = _conditions(goal, d, theta, w, k, normal)
        assert cur[0] > w - 1e-7 * scale, f"inside the waydisc at k={k} before stop {stop}"
        if normal is not None:
            assert cur[1] < 1e-7 * scale, f"past the goal line at k={k} before stop {stop}"
        assert cur[0] <= prev[0] + 1e-7 * scale, f"moving away at k={k} before stop {stop}"
        if crosses_pointing(prev[2], cur[2]):
            pytest.fail(f"pointed at the goal between k={k - stop.fraction / n} and {k} before stop {stop}")
        prev = cur


@SETTINGS
@given(xg=coord, yg=coord, d=length,
       theta=st.floats(-4 * math.pi, 4 * math.pi).filter(lambda t: abs(t) > 1e-3))
def test_closed_form_pointing_agrees_with_bisection(xg, yg, d, theta):
    """The closed form (eq. 6) finds the same first pointing fraction as a brute-force bracket + bisection."""
    assume(math.hypot(xg, yg) > 0.1 and math.copysign(1.0, d) * xg > 0.05)
    stop = arcs.arc_until_to((xg, yg), d, theta, 0.0, goal_line=False)
    n = 20000
    found = None
    prev = signed_pointing_error((xg, yg), d, theta, 0.0)
    for i in range(1, n + 1):
        k = i / n
        cur = signed_pointing_error((xg, yg), d, theta, k)
        if crosses_pointing(prev, cur):
            found = k
            break
        prev = cur
    if stop.reason == "pointing":
        assert found is not None and abs(found - stop.fraction) <= 1.0 / n + 1e-9
    elif found is not None:
        assert stop.fraction <= found + 1.0 / n


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: arcs.arc_to((1.0, 1.0), math.nan, 0.0), "arc_length must be a finite number"),
        (lambda: arcs.arc_to((1.0, math.inf), 1.0, 0.0), "goal y must be a finite number"),
        (lambda: arcs.arc_to((1.0, 1.0), 1.0, -0.5), "waydisc=-0.5 m must not be negative"),
        (lambda: arcs.arc_to((1.0, 1.0), 51.0, 0.0), "arc_length=51 m beyond the command limit 50 m"),
        (lambda: arcs.arc_until_to((1.0, 1.0), 1.0, 20.0, 0.0), "delta_heading=20 rad beyond the command"),
        (lambda: arcs.arc_until_to((1.0, 1.0), 1.0, 0.1, 0.0, deadband=-0.1), "deadband=-0.1 rad outside"),
        (lambda: arcs.arc_to(5.0, 1.0, 0.0), "goal must be (x, y) in m, got 5.0"),
        (lambda: arcs.arc_until_to((1.0, 1.0), 1.0, 0.1, 0.0, goal_line_origin=(0.0, math.nan)),
         "goal_line_origin y must be a finite number"),
    ],
)
def test_invalid_arguments_raise_one_error_type_naming_the_argument(call, message):
    with pytest.raises(arcs.ArcArgumentError) as info:
        call()
    assert message in str(info.value)


def test_waydisc_closed_form_matches_paper_eq3_and_chord():
    """Front goal at (4, 3), waydisc 1: theta = 2 atan2(3, 5); the arc ends 1 m short, pointing."""
    plan = arcs.arc_to((4.0, 3.0), 10.0, 1.0)
    assert plan.meets_waydisc and plan.reason == "waydisc"
    assert plan.delta_heading == pytest.approx(2 * math.atan2(3.0, 5.0), abs=1e-15)
    x, y, h = arcs.arc_pose(plan.arc_length, plan.delta_heading)
    assert (x + math.cos(h), y + math.sin(h)) == pytest.approx((4.0, 3.0), abs=1e-12)


def test_backward_waydisc_uses_the_rear():
    """Goal behind-right at (-4, 3), waydisc 1, backward: the rear points at the goal from 1 m away."""
    plan = arcs.arc_to((-4.0, 3.0), -10.0, 1.0)
    assert plan.meets_waydisc and plan.arc_length < 0
    assert plan.delta_heading == pytest.approx(2 * math.atan2(-3.0, 5.0), abs=1e-15)
    x, y, h = arcs.arc_pose(plan.arc_length, plan.delta_heading)
    assert (x - math.cos(h), y - math.sin(h)) == pytest.approx((-4.0, 3.0), abs=1e-12)


def test_near_straight_arc_is_stable():
    """Heading changes of 0, 1e-12 and 1e-8 rad behave as the straight line: waydisc at x = 5 - sqrt(0.75)."""
    expected = (5.0 - math.sqrt(0.75)) / 10.0
    for theta in (0.0, 1e-12, 1e-8):
        stop = arcs.arc_until_to((5.0, 0.5), 10.0, theta, 1.0, goal_line=False)
        assert stop.reason == "waydisc" and stop.fraction == pytest.approx(expected, abs=1e-6)
    assert arcs.arc_until_to((5.0, 0.0), 10.0, 0.0, 1.0).reason == "already_pointing"


def test_several_revolutions_point_on_the_first_pass():
    """A tight 1.75-revolution arc (r = 2 m) with a goal outside its circle stops at the first pointing."""
    theta = 3.5 * math.pi
    d = 2.0 * theta
    stop = arcs.arc_until_to((1.0, 6.0), d, theta, 0.0, goal_line=False)
    assert stop.reason == "pointing"
    x, y, h = arcs.arc_pose(d, theta, stop.fraction)
    assert pointing_error((1.0, 6.0), x, y, h, rear=False) < 1e-9
    assert stop.fraction * theta < math.pi  # first pass, not a later revolution
