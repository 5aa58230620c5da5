"""Closed loop against the kinematic plant: ARC_TO and ARC_UNTIL_TO toward the nine goal regions of Figure 12
(eight directions and near the origin), forward and backward. The expected outcome of each case comes from the
arc math; the test checks the executive realises it on the (truth) plant."""

from __future__ import annotations

import math

import pytest

from firmware_model import arcs, geometry
from firmware_model.commands import parse_command
from firmware_model.executive import MobilityModel

REGIONS = {
    "front": (5.0, 0.5),
    "front_right": (4.0, 4.0),
    "right": (0.5, 5.0),
    "back_right": (-4.0, 4.0),
    "back": (-5.0, 0.5),
    "back_left": (-4.0, -4.0),
    "left": (0.5, -5.0),
    "front_left": (4.0, -4.0),
    "near_origin": (0.4, 0.3),
}
"""Goal per region in the rover frame at the start (= site frame: the rover starts at the origin)."""


def _completed(events, name):
    done = [e for e in events if e.kind in ("completed", "faulted", "rejected") and e.command == name]
    assert len(done) == 1, [(e.kind, e.command, e.reason) for e in events]
    return done[0]


def _submit(model, name, args):
    ack = model.submit(parse_command(name, args))
    assert ack.accepted, ack.reason


def _pointing_error(goal, x, y, heading, rear):
    facing = heading + (math.pi if rear else 0.0)
    return abs(geometry.wrap_angle(math.atan2(goal[1] - y, goal[0] - x) - facing))


@pytest.mark.parametrize("direction", ["forward", "backward"])
@pytest.mark.parametrize("region", list(REGIONS))
def test_arc_to_reaches_each_region(region, direction, plant, run):
    goal = REGIONS[region]
    sign = 1.0 if direction == "forward" else -1.0
    length, waydisc = (sign * 1.0, 0.0) if region == "near_origin" else (sign * 6.0, 0.5)
    plan = arcs.arc_to(goal, length, waydisc)
    model = MobilityModel()
    _submit(model, "NAV_GOAL", {"x_m": goal[0], "y_m": goal[1]})
    _submit(model, "ARC_TO", {"arc_length_m": length, "waydisc_m": waydisc})
    done = _completed(run(model, plant), "ARC_TO")
    assert (done.kind, done.reason) == ("completed", plan.reason)
    x, y, h = arcs.arc_pose(plan.arc_length, plan.delta_heading)
    tolerance = 0.02 + 0.005 * abs(plan.arc_length)
    assert math.hypot(plant.x - x, plant.y - y) < tolerance, (plant.x, plant.y, x, y)
    assert plant.heading == pytest.approx(h, abs=math.radians(1.0))
    distance = math.hypot(goal[0] - plant.x, goal[1] - plant.y)
    if plan.meets_waydisc:
        assert distance == pytest.approx(waydisc, abs=tolerance)
    else:
        assert distance > waydisc
        assert _pointing_error(goal, plant.x, plant.y, plant.heading, rear=sign < 0) < math.radians(1.0)


def _until_arc(goal, sign):
    """An arc (length m, heading change rad) curving toward the goal's side, with the goal outside its circle
    (radius 0.3 |g|^2 / |y_g|, well inside the 0.5 |g|^2 / |y_g| circle through the goal), so pointing is
    reachable when the goal is on the side the rover drives toward."""
    length = sign * (1.0 if max(abs(goal[0]), abs(goal[1])) < 1.0 else 8.0)
    side = 1.0 if goal[1] >= 0 else -1.0
    radius = 0.3 * (goal[0] ** 2 + goal[1] ** 2) / abs(goal[1])
    return length, length / (side * radius)


@pytest.mark.parametrize("direction", ["forward", "backward"])
@pytest.mark.parametrize("region", list(REGIONS))
def test_arc_until_to_stops_as_planned_in_each_region(region, direction, plant, run):
    goal = REGIONS[region]
    sign = 1.0 if direction == "forward" else -1.0
    length, theta = _until_arc(goal, sign)
    stop = arcs.arc_until_to(goal, length, theta, 0.3, goal_line=True)
    model = MobilityModel()
    _submit(model, "NAV_GOAL", {"x_m": goal[0], "y_m": goal[1]})
    _submit(model, "ARC_UNTIL_TO", {"arc_length_m": length, "delta_heading_rad": theta, "waydisc_m": 0.3})
    done = _completed(run(model, plant), "ARC_UNTIL_TO")
    assert (done.kind, done.reason) == ("completed", stop.reason)
    x, y, h = arcs.arc_pose(length, theta, stop.fraction)
    assert math.hypot(plant.x - x, plant.y - y) < 0.02 + 0.005 * abs(stop.fraction * length)
    if stop.fraction == 0.0:
        assert model.telemetry()["wear"]["wheel_deg"] == 0.0
    if stop.reason == "pointing":
        assert _pointing_error(goal, plant.x, plant.y, plant.heading, rear=sign < 0) < math.radians(0.5)
    if stop.reason == "waydisc":
        assert math.hypot(goal[0] - plant.x, goal[1] - plant.y) == pytest.approx(0.3, abs=0.02)


def test_the_regions_cover_motion_and_no_motion_outcomes():
    """Toward the goal's half-plane the ARC_UNTIL_TO cases point at the goal (Table 4 rows 4, 7); away from it
    they refuse to move (row 10)."""
    for region, goal in REGIONS.items():
        for sign in (1.0, -1.0):
            stop = arcs.arc_until_to(goal, *_until_arc(goal, sign), 0.3)
            expected = "pointing" if sign * goal[0] > 0 else "moving_away"
            assert stop.reason == expected, (region, sign, stop)


def test_arc_to_a_goal_dead_ahead_drives_its_distance_despite_gyro_noise(plant, run):
    """A goal a hair off the axis makes a 'pointing' plan that barely turns; gyro noise then flips the
    goal's side every tick. That must not read as the front sweeping past the goal (it stopped at once)."""
    import random

    rng = random.Random(3)

    class NoisyGyroPlant(type(plant)):
        def sensors(self):
            s = super().sensors()
            noisy = tuple(type(i)(i.time_s, (0.0, 0.0, i.gyro_rad_s[2] + rng.gauss(0.0, 1e-4)), i.accel_m_s2)
                          for i in s.imu)
            return type(s)(s.time_s, s.tick, s.drive, s.steer, noisy, s.umbilical, s.hazards, s.vo_fixes)

    noisy_plant = NoisyGyroPlant()
    goal = (2.5, 1e-4)
    assert arcs.arc_to(goal, 2.5, 0.0).reason == "pointing"
    model = MobilityModel()
    _submit(model, "NAV_GOAL", {"x_m": goal[0], "y_m": goal[1]})
    _submit(model, "ARC_TO", {"arc_length_m": 2.5, "waydisc_m": 0.0})
    done = _completed(run(model, noisy_plant), "ARC_TO")
    assert done.kind == "completed"
    assert noisy_plant.x == pytest.approx(2.5, abs=0.03)


@pytest.mark.parametrize("slip", [0.1, 0.3])
def test_arc_to_re_plans_from_the_estimate_so_slip_does_not_leave_it_pointing_off(slip, make_plant, run):
    """Slip the open-loop arc cannot see (the estimate counts wheel turns) would leave an arc planned once
    6 deg (10 % slip) to 15 deg (30 %) off pointing; re-planned each tick from the estimate it points."""
    goal = (4.0, 2.0)
    plant = make_plant(slip=slip)
    model = MobilityModel()
    _submit(model, "NAV_GOAL", {"x_m": goal[0], "y_m": goal[1]})
    _submit(model, "ARC_TO", {"arc_length_m": 3.0, "waydisc_m": 0.0})
    done = _completed(run(model, plant), "ARC_TO")
    assert done.kind == "completed"
    pose = model.telemetry()["pose"]
    # the last arc_to_replan_min_m is driven as planned, so the error left grows with the slip
    assert _pointing_error(goal, pose["x"], pose["y"], pose["heading"], rear=False) < math.radians(10 * slip)
    # truth is further off: the estimate cannot see where slip left the rover (no slip knowledge, as on MSL)
    assert _pointing_error(goal, plant.x, plant.y, plant.heading, rear=False) < math.radians(40 * slip)
