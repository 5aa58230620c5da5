"""Closed loop against the kinematic plant: ARC_TO and ARC_UNTIL_TO toward the nine goal regions of Figure 12
(eight directions and near the origin), forward and backward. The expected outcome of each case comes from the
arc math; the test checks the executive realises it on the (truth) plant."""

from __future__ import annotations

import dataclasses
import math

import pytest

from firmware_model import arcs, geometry
from firmware_model.commands import parse_command
from firmware_model.config import ModelConfig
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


SLIP_TRUTH_BOUND_RAD = {0.1: math.radians(3.35), 0.3: math.radians(8.7)}
"""Truth pointing error bound after ARC_TO (4, 2) over 3 m, per slip, set between the two figures measured
on tests/firmware/conftest.py's plant: re-planning on 3.01 deg (0.1) / 7.63 deg (0.3), re-planning off
(arc_to_replan_min_m = 1e9) 3.71 / 9.73 deg. The old bounds (40 deg x slip: 4 / 12 deg) passed either way."""
SLIP_ESTIMATE_BOUND_RAD = {0.1: math.radians(1.0), 0.3: math.radians(3.0)}
"""The same for the estimate (10 deg x slip): on 0.32 / 1.62 deg, off 7.54 / 21.77 deg."""


def _arc_to_with_slip(slip: float, make_plant, run, config: ModelConfig | None = None):
    goal = (4.0, 2.0)
    plant = make_plant(slip=slip)
    model = MobilityModel(config)
    _submit(model, "NAV_GOAL", {"x_m": goal[0], "y_m": goal[1]})
    _submit(model, "ARC_TO", {"arc_length_m": 3.0, "waydisc_m": 0.0})
    done = _completed(run(model, plant), "ARC_TO")
    assert done.kind == "completed"
    pose = model.telemetry()["pose"]
    estimate = _pointing_error(goal, pose["x"], pose["y"], pose["heading"], rear=False)
    return estimate, _pointing_error(goal, plant.x, plant.y, plant.heading, rear=False)


@pytest.mark.parametrize("slip", [0.1, 0.3])
def test_arc_to_re_plans_from_the_estimate_so_slip_does_not_leave_it_pointing_off(slip, make_plant, run):
    """Slip the open-loop arc cannot see (the estimate counts wheel turns) would leave an arc planned once
    7.5 deg (10 % slip) to 22 deg (30 %) off pointing by the estimate; re-planned each tick it points.
    The last arc_to_replan_min_m is driven as planned, so the error left grows with the slip; truth is further
    off: the estimate cannot see where slip left the rover (no slip knowledge, as on MSL)."""
    estimate, truth = _arc_to_with_slip(slip, make_plant, run)
    assert estimate < SLIP_ESTIMATE_BOUND_RAD[slip], math.degrees(estimate)
    assert truth < SLIP_TRUTH_BOUND_RAD[slip], math.degrees(truth)


@pytest.mark.parametrize("slip", [0.1, 0.3])
def test_the_slip_bounds_fail_with_re_planning_off(slip, make_plant, run):
    """The bounds above discriminate: the same case planned once (never re-planned) breaks both."""
    never = dataclasses.replace(ModelConfig(), arc_to_replan_min_m=1e9)
    estimate, truth = _arc_to_with_slip(slip, make_plant, run, never)
    assert estimate > SLIP_ESTIMATE_BOUND_RAD[slip], math.degrees(estimate)
    assert truth > SLIP_TRUTH_BOUND_RAD[slip], math.degrees(truth)


def _arc_to_steer_near_goal(config: ModelConfig, make_plant) -> tuple[float, float]:
    """ARC_TO (4, 2) over 5 m at 30 % slip: (sum of steer setpoint changes while driving within 1 m of the
    goal by the estimate, steer_cmd_deg wear), both in deg."""
    goal = (4.0, 2.0)
    plant = make_plant(slip=0.3)
    model = MobilityModel(config)
    _submit(model, "NAV_GOAL", {"x_m": goal[0], "y_m": goal[1]})
    _submit(model, "ARC_TO", {"arc_length_m": 5.0, "waydisc_m": 0.0})
    previous, near_swing_rad = None, 0.0
    for _ in range(20000):
        sp, _events = model.tick(plant.sensors())
        plant.step(sp)
        telemetry = model.telemetry()
        pose = telemetry["pose"]
        if previous is not None and any(sp.drive_enable) and math.hypot(goal[0] - pose["x"],
                                                                          goal[1] - pose["y"]) < 1.0:
            near_swing_rad += max(abs(a - b) for a, b in zip(sp.steer_angle_rad, previous, strict=True))
        previous = sp.steer_angle_rad
        if telemetry["active"] is None and not telemetry["queue"]:
            return math.degrees(near_swing_rad), telemetry["wear"]["steer_cmd_deg"]
    raise AssertionError("ARC_TO still busy")


def test_arc_to_stops_re_planning_within_the_clearance_so_the_steer_holds_near_the_goal(make_plant):
    """arc_to_replan_clearance_m (1 m): close to the goal the ARC_TO solution swings with centimetres of
    position, so the last metre is driven on the held arc. Measured: within 1 m of the goal the steer
    setpoints change 0 deg with the clearance, 35.2 deg without (clearance 0); steer_cmd wear 135.1 vs
    216.7 deg."""
    near_deg, wear_deg = _arc_to_steer_near_goal(ModelConfig(), make_plant)
    assert near_deg == pytest.approx(0.0, abs=1e-9) and wear_deg < 176.0, (near_deg, wear_deg)
    without = dataclasses.replace(ModelConfig(), arc_to_replan_clearance_m=0.0)
    near_off_deg, wear_off_deg = _arc_to_steer_near_goal(without, make_plant)
    assert near_off_deg > 10.0 and wear_off_deg > 176.0, (near_off_deg, wear_off_deg)
