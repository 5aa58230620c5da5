"""The executive, command by command, against the kinematic plant: queueing, steer before drive, speed limits,
closed-loop turns, open-loop arcs, deadbands, modes, VO fixes, state-dependent rejections, wear counters."""

from __future__ import annotations

import math

import pytest

from firmware_model import geometry, kinematics
from firmware_model.commands import parse_command
from firmware_model.executive import MobilityModel, ModelConfig
from firmware_model.interface import Obstacle, UmbilicalStatus, VoFix


def submit(model, name, **args):
    return model.submit(parse_command(name, args))


def outcomes(events):
    return [(e.kind, e.command, e.reason) for e in events if e.kind in ("completed", "faulted", "rejected")]


def test_commands_queue_run_in_order_and_report_events(plant, run):
    model = MobilityModel()
    acks = [submit(model, "ARC", arc_length_m=1.0, delta_heading_rad=0.0),
            submit(model, "TURN", delta_heading_rad=0.5),
            submit(model, "ARC", arc_length_m=-0.5, delta_heading_rad=0.0)]
    assert [a.command_id for a in acks] == [1, 2, 3] and all(a.accepted for a in acks)
    assert [q["command"] for q in model.telemetry()["queue"]] == ["ARC", "TURN", "ARC"]
    events = run(model, plant)
    assert [e.kind for e in events if e.command_id == 2] == ["accepted", "started", "completed"]
    assert outcomes(events) == [("completed", "ARC", "distance"), ("completed", "TURN", "heading_reached"),
                                ("completed", "ARC", "distance")]
    assert (plant.x, plant.y) == pytest.approx((1.0 - 0.5 * math.cos(0.5), -0.5 * math.sin(0.5)), abs=0.01)
    assert plant.heading == pytest.approx(0.5, abs=math.radians(0.2))


def test_steer_before_drive_and_never_beyond_top_wheel_rate(plant):
    model = MobilityModel()
    submit(model, "ARC", arc_length_m=2.0, delta_heading_rad=1.0)
    targets = kinematics.arc_steer_angles(0.5)
    rolled_before_steered = False
    top = 0.0
    for _ in range(400):
        sp, _ = model.tick(plant.sensors())
        steered = all(abs(a - t) <= math.radians(1.0)
                      for a, t in zip(plant.steer_angle, targets, strict=True))
        if any(r != 0.0 for r in sp.drive_rate_rad_s) and not steered:
            rolled_before_steered = True
        top = max(top, *map(abs, sp.drive_rate_rad_s))
        plant.step(sp)
    assert not rolled_before_steered
    assert top == pytest.approx(geometry.TOP_WHEEL_RATE_RAD_S, rel=1e-9)


def test_turn_is_closed_loop_on_the_imu_and_arc_is_open_loop(run, make_plant):
    """With 20 % slip a TURN still reaches its heading (IMU), an ARC falls short (wheel rotation only)."""
    slippy = make_plant(slip=0.2)
    model = MobilityModel()
    submit(model, "TURN", delta_heading_rad=1.0)
    run(model, slippy)
    assert slippy.heading == pytest.approx(1.0, abs=math.radians(0.2))
    start_heading = slippy.heading
    submit(model, "ARC", arc_length_m=2.0, delta_heading_rad=0.0)
    run(model, slippy)
    travelled = math.hypot(slippy.x, slippy.y)
    assert travelled == pytest.approx(0.8 * 2.0, abs=0.02)
    assert model.telemetry()["odometer_m"] == pytest.approx(2.0, abs=0.01)
    assert slippy.heading == pytest.approx(start_heading, abs=1e-6)


def test_turn_to_heading_goal_and_deadband(plant, run):
    model = MobilityModel()
    submit(model, "TURN_TO", heading_rad=0.01, deadband_rad=0.02)
    assert outcomes(run(model, plant)) == [("completed", "TURN_TO", "within_deadband")]
    assert model.telemetry()["wear"]["wheel_deg"] == 0.0
    submit(model, "TURN_TO", goal=[0.0, -3.0])
    run(model, plant)
    assert plant.heading == pytest.approx(-math.pi / 2, abs=math.radians(0.2))
    submit(model, "NAV_GOAL", x_m=-2.0, y_m=0.0)
    submit(model, "TURN_TO")
    assert outcomes(run(model, plant))[-1] == ("completed", "TURN_TO", "heading_reached")
    assert abs(math.remainder(plant.heading - math.pi, 2 * math.pi)) < math.radians(0.2)


def test_turn_to_the_rovers_own_position_is_refused_at_start(plant, run):
    model = MobilityModel()
    submit(model, "TURN_TO", goal=[0.0, 0.0])
    assert outcomes(run(model, plant)) == [("rejected", "TURN_TO", "TURN_TO: point (0, 0) has no direction "
                                            "from here")]


def test_go_to_stops_within_tolerance(plant, run):
    model = MobilityModel()
    submit(model, "GO_TO", goal=[4.0, 3.0], tolerance_m=0.3)
    assert outcomes(run(model, plant)) == [("completed", "GO_TO", "within_tolerance")]
    assert math.hypot(4.0 - plant.x, 3.0 - plant.y) <= 0.3 + 0.01


def test_go_to_behind_turns_to_face_first(plant, run):
    model = MobilityModel()
    submit(model, "GO_TO", goal=[-3.0, 0.5], tolerance_m=0.3)
    run(model, plant)
    assert math.hypot(-3.0 - plant.x, 0.5 - plant.y) <= 0.31
    assert model.telemetry()["wear"]["steer_deg"] > 300.0  # it went through the turn-in-place configuration


def test_zero_length_arc_to_turns_in_place_to_face_the_goal(plant, run):
    """Table 3 row 7."""
    model = MobilityModel()
    submit(model, "NAV_GOAL", x_m=2.0, y_m=2.0)
    submit(model, "ARC_TO", arc_length_m=0.0)
    assert outcomes(run(model, plant))[-1] == ("completed", "ARC_TO", "pointing")
    # 1 mm, not 1e-9: the turn-in-place angles (48.1 / 45.3 deg, to 0.1 deg) are not exactly normal to each
    # corner's radius, so the rigid body fitted to six rolling wheels (tests/firmware/conftest.py) creeps
    # ~0.2 mm over this eighth of a turn. The old plant shared the firmware's fit and could not move at all.
    assert (plant.x, plant.y) == pytest.approx((0.0, 0.0), abs=1e-3)
    assert plant.heading == pytest.approx(math.pi / 4, abs=math.radians(0.2))


def test_arc_to_inside_the_waydisc_does_not_move(plant, run):
    model = MobilityModel()
    submit(model, "NAV_GOAL", x_m=1.0, y_m=0.5)
    submit(model, "ARC_TO", arc_length_m=3.0, waydisc_m=2.0)
    assert outcomes(run(model, plant))[-1] == ("completed", "ARC_TO", "inside_waydisc")
    assert model.telemetry()["wear"] == {"wheel_deg": 0.0, "steer_deg": 0.0, "steer_cmd_deg": 0.0}


@pytest.mark.parametrize(
    ("args", "reason"),
    [
        ({"arc_length_m": 0.0, "delta_heading_rad": 0.0}, "zero_distance"),             # Table 4 row 9
        ({"arc_length_m": 3.0, "delta_heading_rad": 0.2, "deadband_rad": 0.2}, "already_pointing"),  # row 3
        ({"arc_length_m": -3.0, "delta_heading_rad": 0.2}, "moving_away"),              # row 10
        ({"arc_length_m": 3.0, "delta_heading_rad": 0.2, "standoff_m": 6.0}, "inside_standoff"),  # row 12
        ({"arc_length_m": 3.0, "delta_heading_rad": 0.2, "waydisc_m": 6.0}, "inside_waydisc"),
    ],
)
def test_arc_until_to_no_motion_cases(args, reason, plant, run):
    model = MobilityModel()
    submit(model, "NAV_GOAL", x_m=5.0, y_m=0.5)  # 5.7 deg right of the front
    submit(model, "ARC_UNTIL_TO", **args)
    assert outcomes(run(model, plant))[-1] == ("completed", "ARC_UNTIL_TO", reason)
    assert model.telemetry()["wear"] == {"wheel_deg": 0.0, "steer_deg": 0.0, "steer_cmd_deg": 0.0}


def test_arc_until_to_backward_deadband_uses_the_rear(plant, run):
    """Table 4 row 6: goal 3 deg off the rear, deadband 5 deg: no motion."""
    model = MobilityModel()
    submit(model, "NAV_GOAL", x_m=-5.0, y_m=5.0 * math.tan(math.radians(3.0)))
    submit(model, "ARC_UNTIL_TO", arc_length_m=-3.0, delta_heading_rad=0.3, deadband_rad=math.radians(5.0))
    assert outcomes(run(model, plant))[-1] == ("completed", "ARC_UNTIL_TO", "already_pointing")


def test_arc_until_to_standoff_stops_short(plant, run):
    model = MobilityModel()
    submit(model, "NAV_GOAL", x_m=6.0, y_m=0.0)
    submit(model, "ARC_UNTIL_TO", arc_length_m=10.0, delta_heading_rad=0.0, standoff_m=1.5, deadband_rad=0.0,
           goal_line=False)
    # Straight at a goal dead ahead: already pointing, so no motion.
    assert outcomes(run(model, plant))[-1] == ("completed", "ARC_UNTIL_TO", "already_pointing")
    submit(model, "NAV_GOAL", x_m=6.0, y_m=0.3)
    submit(model, "ARC_UNTIL_TO", arc_length_m=10.0, delta_heading_rad=-0.01, standoff_m=1.5, goal_line=False)
    assert outcomes(run(model, plant))[-1] == ("completed", "ARC_UNTIL_TO", "standoff")
    assert math.hypot(6.0 - plant.x, 0.3 - plant.y) == pytest.approx(1.5, abs=0.01)


def test_arc_until_legacy_stops_on_the_goal_line(plant, run):
    """Table 4 row 11: the goal line passes through the goal, normal to the start-to-goal direction."""
    model = MobilityModel()
    submit(model, "NAV_GOAL", x_m=4.0, y_m=1.0)
    submit(model, "ARC_UNTIL", arc_length_m=10.0, delta_heading_rad=-0.3, goal_line=True)
    assert outcomes(run(model, plant))[-1] == ("completed", "ARC_UNTIL", "goal_line")
    normal = (4.0 / math.hypot(4.0, 1.0), 1.0 / math.hypot(4.0, 1.0))
    assert (plant.x - 4.0) * normal[0] + (plant.y - 1.0) * normal[1] == pytest.approx(0.0, abs=0.01)


@pytest.mark.parametrize("name", ["ARC_TO", "ARC_UNTIL_TO", "ARC_UNTIL", "TURN_TO"])
def test_goal_commands_need_a_navigation_goal(name):
    args = {"ARC_TO": {"arc_length_m": 1.0}, "TURN_TO": {},
            "ARC_UNTIL_TO": {"arc_length_m": 1.0, "delta_heading_rad": 0.0},
            "ARC_UNTIL": {"arc_length_m": 1.0, "delta_heading_rad": 0.0}}[name]
    model = MobilityModel()
    ack = submit(model, name, **args)
    assert not ack.accepted and ack.command_id is None
    assert ack.reason == f"{name}: no navigation goal (send NAV_GOAL first)"
    submit(model, "NAV_GOAL", x_m=3.0, y_m=1.0)
    assert submit(model, name, **args).accepted  # the queued NAV_GOAL counts


def test_guarded_refuses_a_path_through_an_obstacle_but_not_beside_it(plant):
    """Table 3 row 12 / Table 4 row 13."""
    model = MobilityModel()
    plant.hazards = (Obstacle(3.0, 0.0, 0.3),)
    model.tick(plant.sensors())
    assert submit(model, "ARC", arc_length_m=4.0, delta_heading_rad=0.0).accepted  # not guarded yet
    model = MobilityModel()
    model.tick(plant.sensors())
    submit(model, "GUARDED", enable=True)
    ack = submit(model, "ARC", arc_length_m=4.0, delta_heading_rad=0.0)
    assert not ack.accepted and "GUARDED: obstacle at (3.00, 0.00) m" in ack.reason
    model = MobilityModel()
    model.tick(plant.sensors())
    submit(model, "GUARDED", enable=True)
    assert submit(model, "ARC", arc_length_m=1.0, delta_heading_rad=0.0).accepted  # stops 0.4 m short of it
    assert submit(model, "ARC", arc_length_m=4.0, delta_heading_rad=0.0).accepted  # queued: checked at start


def test_guarded_checks_turns_and_arc_to_paths(plant):
    model = MobilityModel()
    plant.hazards = (Obstacle(0.0, 2.2, 0.2),)
    model.tick(plant.sensors())
    submit(model, "GUARDED", enable=True)
    assert "GUARDED" in submit(model, "TURN", delta_heading_rad=1.0).reason
    submit(model, "NAV_GOAL", x_m=-6.0, y_m=0.0)
    assert submit(model, "ARC_TO", arc_length_m=-8.0, waydisc_m=1.0).accepted  # straight back, clear


def test_umbilical_slack_limits_the_path(make_plant, run):
    model = MobilityModel()
    plant = make_plant(umbilical=UmbilicalStatus(paid_out_m=8.0, length_m=10.0, tension_n=5.0))
    model.tick(plant.sensors())
    ack = submit(model, "ARC", arc_length_m=3.0, delta_heading_rad=0.0)
    assert not ack.accepted
    assert ack.reason == "ARC: path reaches 3.00 m from the start but the umbilical has only 2.00 m of slack"
    assert submit(model, "ARC", arc_length_m=1.5, delta_heading_rad=0.0).accepted
    at_limit = MobilityModel()
    plant.umbilical = UmbilicalStatus(paid_out_m=10.0, length_m=10.0, tension_n=50.0)
    at_limit.tick(plant.sensors())
    assert "0.00 m of slack" in submit(at_limit, "ARC", arc_length_m=0.2, delta_heading_rad=0.0).reason
    assert submit(at_limit, "TURN", delta_heading_rad=0.5).accepted  # turning in place pays out nothing
    assert outcomes(run(at_limit, plant))[-1] == ("completed", "TURN", "heading_reached")


def test_a_queued_command_failing_at_start_drops_the_rest(plant, run):
    model = MobilityModel()
    plant.umbilical = UmbilicalStatus(paid_out_m=5.0, length_m=10.0, tension_n=5.0)
    model.tick(plant.sensors())
    submit(model, "ARC", arc_length_m=2.0, delta_heading_rad=0.0)
    submit(model, "ARC", arc_length_m=4.0, delta_heading_rad=0.0)  # checked when it starts
    submit(model, "TURN", delta_heading_rad=0.5)
    plant.umbilical = UmbilicalStatus(paid_out_m=7.0, length_m=10.0, tension_n=5.0)
    events = run(model, plant)
    assert outcomes(events)[0] == ("completed", "ARC", "distance")
    kind, name, reason = outcomes(events)[1]
    assert (kind, name) == ("rejected", "ARC") and "umbilical has only 3.00 m of slack" in reason
    assert len(outcomes(events)) == 2
    assert [e.detail["dropped"] for e in events if e.kind == "rejected"] == [[3]]


def test_modes_and_vo_fixes(plant, run):
    model = MobilityModel()
    plant.vo_fixes = (VoFix(0.0, 5.0, 5.0, 1.0),)
    model.tick(plant.sensors())
    assert model.telemetry()["pose"]["x"] == 0.0  # VO off: ignored
    submit(model, "VO", enable=True)
    submit(model, "GUARDED", enable=True)
    events = run(model, plant)
    assert [e.detail for e in events if e.kind == "mode"][-1] == {"guarded": True, "vo": True}
    assert model.telemetry()["mode"] == {"guarded": True, "vo": True}
    plant.vo_fixes = (VoFix(plant.time_s, 5.0, -2.0, 1.0),)
    _, events = model.tick(plant.sensors())
    assert [e.kind for e in events] == ["vo_fix"]
    pose = model.telemetry()["pose"]
    assert (pose["x"], pose["y"], pose["heading"]) == pytest.approx((5.0, -2.0, 1.0))


def test_nav_goal_sets_the_goal_in_telemetry(plant, run):
    model = MobilityModel(ModelConfig(start_pose=(1.0, 2.0, 0.5)))
    submit(model, "NAV_GOAL", x_m=7.5, y_m=-3.0)
    run(model, plant)
    t = model.telemetry()
    assert t["goal"] == [7.5, -3.0]
    assert t["pose"] == {"x": 1.0, "y": 2.0, "heading": 0.5}
    assert set(t) >= {"pose", "goal", "wear", "mode", "faults", "estop", "active", "queue"}


def test_wear_of_one_turn_in_place_matches_table_1(plant, run):
    """Steering into the turn-in-place configuration and back: 2 x (2 x 48.1 + 2 x 45.3) = 373.6 deg
    (the paper's Table 1 prints 373.8 deg: its angles are rounded)."""
    model = MobilityModel()
    submit(model, "TURN", delta_heading_rad=0.3)
    submit(model, "ARC", arc_length_m=0.5, delta_heading_rad=0.0)
    run(model, plant)
    wear = model.telemetry()["wear"]
    assert wear["steer_deg"] == pytest.approx(373.6, abs=0.05)
    assert wear["steer_deg"] == pytest.approx(373.8, abs=0.3)
    assert wear["wheel_deg"] > math.degrees(6 * 0.5 / geometry.WHEEL_RADIUS_M) * 0.99


def test_active_command_progress_in_telemetry(plant):
    model = MobilityModel()
    submit(model, "ARC", arc_length_m=1.0, delta_heading_rad=0.0)
    seen = []
    for _ in range(300):
        sp, _ = model.tick(plant.sensors())
        plant.step(sp)
        active = model.telemetry()["active"]
        if active is None:
            break
        seen.append(active["progress"])
        assert active["command"] == "ARC"
        assert active["args"] == {"arc_length_m": 1.0, "delta_heading_rad": 0.0}
    assert seen == sorted(seen) and 0.9 < seen[-1] <= 1.0


def test_submit_refuses_what_is_not_a_command():
    ack = MobilityModel().submit({"command": "ARC"})
    assert not ack.accepted and "not a command" in ack.reason


def test_turn_of_more_than_a_revolution(plant, run):
    model = MobilityModel()
    submit(model, "TURN", delta_heading_rad=-7.0)
    run(model, plant)
    assert plant.heading == pytest.approx(-7.0, abs=math.radians(0.2))


def test_arc_to_stops_where_the_estimate_points_after_a_vo_fix(plant):
    """A VO fix mid-arc that puts the goal across the heading line ends ARC_TO early with 'pointing'."""
    model = MobilityModel()
    submit(model, "VO", enable=True)
    submit(model, "NAV_GOAL", x_m=4.0, y_m=2.0)
    submit(model, "ARC_TO", arc_length_m=3.0)
    events = []
    for _ in range(200):  # steering, then about 0.5 m of the 3 m arc
        sp, ev = model.tick(plant.sensors())
        events += ev
        plant.step(sp)
    pose = model.telemetry()["pose"]
    gx, gy = 4.0 - pose["x"], 2.0 - pose["y"]
    lateral = -math.sin(pose["heading"]) * gx + math.cos(pose["heading"]) * gy
    assert lateral > 0.1  # the goal is still to the right
    shift = lateral + 0.05  # move the estimate right so the goal is now 5 cm left of the heading line
    plant.vo_fixes = (VoFix(plant.time_s, pose["x"] - math.sin(pose["heading"]) * shift,
                            pose["y"] + math.cos(pose["heading"]) * shift, pose["heading"]),)
    for _ in range(5):
        sp, ev = model.tick(plant.sensors())
        events += ev
        plant.step(sp)
    assert outcomes(events)[-1] == ("completed", "ARC_TO", "pointing")
    assert model.telemetry()["odometer_m"] < 1.0
