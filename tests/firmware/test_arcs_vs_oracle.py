"""The two readings of the paper agree: firmware_model.arcs (closed forms, eqs. 3-6) against the brute-force
oracle in tests/procedures/oracle.py (dense sampling and bisection, no shared code), on random goals.

Tolerances: the oracle samples theta over [-2 pi, 2 pi] (ARC_TO) or the arc fraction (ARC_UNTIL_TO) at
oracle.SAMPLES points and bisects each bracket, so a root is exact to ~1e-12 once bracketed; a stop found
by sampling alone (closest approach) is exact to one sample, 1 / SAMPLES of the arc.
"""

from __future__ import annotations

import math

import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from firmware_model import arcs
from tests.procedures import oracle

SETTINGS = settings(max_examples=200, deadline=None)

coord = st.floats(-20.0, 20.0, allow_nan=False)
length = st.floats(-20.0, 20.0, allow_nan=False).filter(lambda d: abs(d) > 1e-2)
disc = st.one_of(st.just(0.0), st.floats(0.0, 5.0))
heading = st.floats(-2.0 * math.pi, 2.0 * math.pi, allow_nan=False)
ROOT_TOL_RAD = 1e-6
SAMPLE_FRACTION = 1.0 / oracle.SAMPLES


@SETTINGS
@given(xg=coord, yg=coord, d=length, w=disc)
def test_arc_to_agrees_with_the_oracle(xg, yg, d, w):
    goal = (xg, yg)
    rho = math.hypot(xg, yg)
    assume(rho > 0.05 and abs(rho - w) > 1e-6)  # not on the disc's rim, not on top of the goal
    plan = arcs.arc_to(goal, d, w)
    expected = oracle.arc_to(goal, d, w)
    if not expected.moves:
        assert plan.reason in ("inside_waydisc", "no_solution"), (plan, expected)
        return
    assert plan.reason not in ("inside_waydisc", "no_solution"), (plan, expected)
    end = oracle.arc_point(plan.arc_length, plan.delta_heading)
    # An arc that ends on the goal itself has no direction to point in: the pointing error jumps by pi
    # there, which the oracle (rightly) does not count as a root. Not a disagreement about the paper.
    assume(math.hypot(xg - end[0], yg - end[1]) > 1e-3 * max(1.0, rho))
    if plan.meets_waydisc != expected.meets_waydisc:
        # Only at the boundary: the waydisc arc needs exactly the commanded length (within rounding).
        waydisc_length = abs(oracle.arc_to(goal, math.copysign(50.0, d), w).arc_length_m)
        assert waydisc_length == pytest.approx(abs(d), rel=1e-6), (plan, expected)
        return
    # The smallest |heading change|: a goal on the axis has two, +-theta, and either is the answer.
    assert abs(plan.delta_heading) == pytest.approx(abs(expected.delta_heading_rad), abs=ROOT_TOL_RAD), (
        plan, expected)
    if plan.delta_heading * expected.delta_heading_rad < 0.0:
        assert abs(yg) < 1e-9 * max(1.0, rho), (plan, expected)  # only a goal on the axis is a tie
    assert plan.arc_length == pytest.approx(expected.arc_length_m, abs=1e-6 * max(1.0, abs(d))), (
        plan, expected)


@SETTINGS
@given(xg=coord, yg=coord, w=disc)
def test_zero_length_arc_to_turns_in_place_as_the_oracle_says(xg, yg, w):
    assume(math.hypot(xg, yg) > w + 1e-6)
    plan = arcs.arc_to((xg, yg), 0.0, w)
    expected = oracle.arc_to((xg, yg), 0.0, w)
    assert expected.turn_in_place and plan.reason == "turn_in_place"
    assert plan.delta_heading == pytest.approx(expected.delta_heading_rad, abs=1e-12)


@SETTINGS
@given(xg=coord, yg=coord, d=length, theta=heading, w=disc, goal_line=st.booleans(),
       deadband=st.one_of(st.just(0.0), st.floats(0.0, 0.5)))
# found by make test 2026-12-18: a straight drive past a goal almost abeam, its closest approach at
# x = 6.1e-5 m, inside the oracle's first sample (1/4000 of the metre): the oracle reads 0, arcs the root
@example(xg=6.103515625e-05, yg=0.0546875, d=1.0, theta=0.0, w=0.0, goal_line=False, deadband=0.0)
def test_arc_until_to_agrees_with_the_oracle(xg, yg, d, theta, w, goal_line, deadband):
    goal = (xg, yg)
    rho = math.hypot(xg, yg)
    assume(rho > 0.05 and abs(rho - w) > 1e-6)
    # A goal abeam (x = 0) is a first-order tie for "the first step takes the rover away": arcs calls it
    # moving away, the oracle looks at the distance after a 1e-6 step, i.e. at the curvature. Off the tie
    # both must agree.
    assume(abs(xg) > 1e-3 * rho)
    # Already pointing within the deadband: arcs allows a rounding margin the oracle does not; off it both
    # must agree.
    off_rad = abs(math.remainder(math.atan2(yg, xg) - (math.pi if d < 0 else 0.0), 2.0 * math.pi))
    assume(abs(off_rad - deadband) > 1e-6)
    stop = arcs.arc_until_to(goal, d, theta, w, goal_line=goal_line, deadband=deadband)
    expected = oracle.arc_until_to(goal, d, theta, w, goal_line=goal_line, deadband_rad=deadband)
    if not expected.moves:
        assert stop.fraction == 0.0 and stop.reason == expected.reason, (stop, expected)
        return
    tolerance = SAMPLE_FRACTION if expected.reason == "closest_approach" else 1e-6
    # Two conditions met within one sample of each other may be reported in either order: the oracle
    # tests them sample by sample, arcs solves each and takes the smallest fraction.
    if stop.reason != expected.reason:
        assert stop.fraction == pytest.approx(expected.fraction, abs=SAMPLE_FRACTION), (stop, expected)
        return
    assert stop.fraction == pytest.approx(expected.fraction, abs=tolerance), (stop, expected)


def test_a_straight_drive_that_clips_the_waydisc_stops_on_entering_it() -> None:
    """Found by the cross-check: backing 20 m past a goal 0.375 m abeam, a 0.390625 m waydisc is entered
    over a chord shorter than the scan step; the stop is the disc's edge (x = -2 + sqrt(w^2 - y^2)), not
    the closest approach beyond it."""
    stop = arcs.arc_until_to((-2.0, 0.375), -20.0, 0.0, 0.390625, goal_line=False, deadband=0.0)
    assert stop.reason == "waydisc"
    assert stop.fraction == pytest.approx((2.0 - math.sqrt(0.390625**2 - 0.375**2)) / 20.0, abs=1e-9)
