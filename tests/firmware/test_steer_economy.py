"""Steer economy: ARC_TO re-steers only when holding the corners would miss, the model counts its steer
commands beside the encoders (through a backlash that ignores dither), and the geometric minimum of a
command or a sequence comes from the corner angles of the ideal arcs."""

from __future__ import annotations

import math
import random

import pytest

from firmware_model import arcs, geometry, kinematics
from firmware_model.commands import parse_command
from firmware_model.config import ModelConfig
from firmware_model.estimation import PoseEstimator
from firmware_model.executive import MobilityModel
from firmware_model.interface import DriveStatus, Sensors, SteerStatus
from firmware_model.motion import Rover
from firmware_model.runners import ArcToRunner, NoIdealMotion, held_end_error
from firmware_model.wear import (
    STRAIGHT,
    command_steer_minimum_deg,
    ideal_motion,
    sequence_steer_minimum_deg,
    steer_travel_deg,
)

from .conftest import KinematicPlant


def _submit(model: MobilityModel, name: str, args: dict) -> None:
    ack = model.submit(parse_command(name, args))
    assert ack.accepted, ack.reason


def _completed(events: list, name: str):
    done = [e for e in events if e.kind in ("completed", "faulted", "rejected") and e.command == name]
    assert len(done) == 1, [(e.kind, e.command, e.reason) for e in events]
    return done[0]


def _corner_angles_deg(radius_m: float) -> list[float]:
    """The issue's corner formula for a right turn of radius R: atan(x / (R - y)) at each corner (deg)."""
    return [math.degrees(math.atan(x / (radius_m - y)))
            for x, y in (geometry.WHEEL_POSITION_M[c] for c in geometry.STEERED)]


class NoisyGyroPlant(KinematicPlant):
    """The kinematic plant with white gyro noise (rad/s, 1 sigma per packet) and optional slip."""

    def __init__(self, noise_rad_s: float, slip: float = 0.0) -> None:
        super().__init__(slip=slip)
        self.rng = random.Random(7)
        self.noise_rad_s = noise_rad_s

    def sensors(self) -> Sensors:
        s = super().sensors()
        imu = tuple(type(i)(i.time_s, (0.0, 0.0, i.gyro_rad_s[2] + self.rng.gauss(0.0, self.noise_rad_s)),
                            i.accel_m_s2) for i in s.imu)
        return type(s)(s.time_s, s.tick, s.drive, s.steer, imu, s.umbilical, s.hazards, s.vo_fixes)


# ---- the re-steer rule ------------------------------------------------------------------------------


def test_held_end_error_is_zero_on_the_plan_and_measures_the_miss_off_it():
    goal = (4.0, 2.0)
    way = arcs.arc_to(goal, 8.0, 0.5)
    point = arcs.arc_to(goal, 3.0, 0.0)
    assert (way.reason, point.reason) == ("waydisc", "pointing")
    for plan in (way, point):
        miss, pointing = held_end_error(goal, plan.delta_heading / plan.arc_length, plan.arc_length, plan)
        assert miss < 1e-9 and pointing < 1e-9
    # Held 0.01 1/m tighter than the pointing plan: where it ends and where the goal then lies, by plain trig.
    kappa = point.delta_heading / point.arc_length + 0.01
    r, phi = 1.0 / kappa, kappa * point.arc_length
    x, y = r * math.sin(phi), r * (1.0 - math.cos(phi))
    x0, y0, _ = arcs.arc_pose(point.arc_length, point.delta_heading)
    off_axis = math.cos(phi) * (goal[1] - y) - math.sin(phi) * (goal[0] - x)
    ahead = math.cos(phi) * (goal[0] - x) + math.sin(phi) * (goal[1] - y)
    miss, pointing = held_end_error(goal, kappa, point.arc_length, point)
    assert miss == pytest.approx(math.hypot(x - x0, y - y0), rel=1e-9)
    assert pointing == pytest.approx(math.atan2(abs(off_axis), ahead), rel=1e-9)
    assert pointing > math.radians(0.5)  # off by more than the rule holds
    # Backward: the rear must point at the goal behind.
    back = arcs.arc_to((-4.0, 2.0), -3.0, 0.0)
    kappa = back.delta_heading / back.arc_length
    assert held_end_error((-4.0, 2.0), kappa, back.arc_length, back)[1] < 1e-9


def test_without_slip_arc_to_never_re_steers_and_steers_its_minimum(plant, run):
    goal = (5.0, 5.0)  # from the origin: a quarter circle of radius 5 m onto the goal (waydisc 0)
    model = MobilityModel()
    _submit(model, "NAV_GOAL", {"x_m": goal[0], "y_m": goal[1]})
    _submit(model, "ARC_TO", {"arc_length_m": 9.0, "waydisc_m": 0.0})
    done = _completed(run(model, plant), "ARC_TO")
    assert (done.kind, done.reason, done.detail["resteers"]) == ("completed", "waydisc", 0)
    out = sum(abs(a) for a in _corner_angles_deg(5.0))
    wear = model.telemetry()["wear"]
    assert wear["steer_cmd_deg"] == pytest.approx(out, abs=1e-6)
    assert wear["steer_deg"] == pytest.approx(out, abs=1e-6)  # the plant's corners went exactly there


def test_noise_does_not_make_arc_to_re_steer_and_slip_makes_it_re_steer_in_steps(run):
    """Re-planned from a noisy estimate every tick, the curvature wanders: re-steering on every change
    moves the corners nearly every tick; the rule holds them until the held arc would end pointing more
    than 0.5 deg off, so noise alone never moves them and 20 % slip moves them in steps the same way."""
    goal, args = (4.0, 2.0), {"arc_length_m": 3.0, "waydisc_m": 0.0}
    counts, steer = {}, {}
    every_change = ModelConfig(arc_to_resteer_m=0.0, arc_to_resteer_rad=0.0)
    for name, config in (("every change", every_change), ("rule", ModelConfig())):
        for slip in (0.0, 0.2):
            plant = NoisyGyroPlant(noise_rad_s=2e-4, slip=slip)
            model = MobilityModel(config)
            _submit(model, "NAV_GOAL", {"x_m": goal[0], "y_m": goal[1]})
            _submit(model, "ARC_TO", args)
            done = _completed(run(model, plant), "ARC_TO")
            assert done.kind == "completed"
            counts[name, slip] = done.detail["resteers"]
            steer[name, slip] = model.telemetry()["wear"]["steer_cmd_deg"]
            pose = model.telemetry()["pose"]
            bearing = math.atan2(goal[1] - pose["y"], goal[0] - pose["x"])
            error = geometry.wrap_angle(bearing - pose["heading"])
            assert abs(error) < math.radians(2.0), (name, slip, math.degrees(error))
    assert counts["every change", 0.0] > 50 and counts["every change", 0.2] > 50, counts
    assert counts["rule", 0.0] == 0, counts
    assert 1 <= counts["rule", 0.2] <= counts["every change", 0.2] / 10, counts
    minimum = command_steer_minimum_deg(parse_command("ARC_TO", args), goal=goal)
    assert steer["rule", 0.0] == pytest.approx(minimum, rel=1e-3), steer
    assert steer["rule", 0.2] < steer["every change", 0.2], steer
    assert steer["rule", 0.0] < steer["every change", 0.0], steer


# ---- the counters -----------------------------------------------------------------------------------


def test_the_model_counts_its_steer_commands_beside_the_encoders(plant, run):
    model = MobilityModel()
    _submit(model, "TURN", {"delta_heading_rad": math.pi / 2})
    _submit(model, "ARC", {"arc_length_m": 0.5, "delta_heading_rad": 0.0})
    run(model, plant)
    wear = model.telemetry()["wear"]
    assert wear["steer_cmd_deg"] == pytest.approx(373.6, abs=1e-9)  # out to the turn-in-place angles and back
    assert wear["steer_deg"] == pytest.approx(wear["steer_cmd_deg"], rel=1e-6)


def _steer_only(time_s: float, angles: tuple[float, ...]) -> Sensors:
    drive = tuple(DriveStatus(0.0, 0.0, 0.0) for _ in geometry.WHEELS)
    return Sensors(time_s, 0, drive, tuple(SteerStatus(a, 0.0) for a in angles))


@pytest.mark.parametrize("backlash", [0.0, 1.5e-4])
def test_the_encoder_count_ignores_dither_within_the_backlash(backlash):
    est = PoseEstimator(steer_backlash_rad=backlash)
    count = 1e-4  # one count of the steer encoder
    for k in range(100):  # every corner held at 0.3 rad, the encoder toggling between two counts
        est.update(_steer_only(k * 0.125, (0.3 + count * (k % 2),) * 4), apply_vo=False)
    dither = est.wear.steer_deg
    for k in range(1, 51):  # then every corner steers on by 0.2 rad
        est.update(_steer_only(12.5 + k * 0.125, (0.3 + 0.004 * k,) * 4), apply_vo=False)
    moved = est.wear.steer_deg - dither
    if backlash == 0.0:
        assert dither == pytest.approx(4 * math.degrees(99 * count))  # every toggle counted
        assert moved == pytest.approx(4 * math.degrees(0.2 - count))
    else:
        assert dither == 0.0
        assert moved == pytest.approx(4 * math.degrees(0.2 - backlash))


# ---- the geometric minimum --------------------------------------------------------------------------


def test_the_dogleg_arc_minimum_is_its_corners_out_and_back():
    dogleg = [parse_command("ARC", {"arc_length_m": 3.0, "delta_heading_rad": 0.0}),
              parse_command("ARC_TO", {"arc_length_m": 9.0, "waydisc_m": 0.0}),
              parse_command("ARC", {"arc_length_m": 3.0, "delta_heading_rad": 0.0})]
    out = sum(abs(a) for a in _corner_angles_deg(5.0))
    assert out == pytest.approx(53.09, abs=0.01)
    assert sequence_steer_minimum_deg(dogleg, goal=(8.0, 5.0)) == pytest.approx(2 * out, abs=1e-9)
    arc_to = dogleg[1]
    assert command_steer_minimum_deg(arc_to, pose=(3.0, 0.0, 0.0), goal=(8.0, 5.0)) == pytest.approx(out)
    assert command_steer_minimum_deg(arc_to, pose=(3.0, 0.0, 0.0), goal=(8.0, 5.0),
                                     next_steer_rad=STRAIGHT) == pytest.approx(2 * out)


def test_turns_in_place_cost_the_same_whatever_the_angle():
    turn = [parse_command("TURN", {"delta_heading_rad": math.pi / 4})]
    straight = [parse_command("ARC", {"arc_length_m": 2.0, "delta_heading_rad": 0.0})]
    assert sequence_steer_minimum_deg(turn + straight) == pytest.approx(373.6, abs=1e-9)
    assert sequence_steer_minimum_deg(turn + straight + turn + straight) == pytest.approx(747.2, abs=1e-9)
    assert sequence_steer_minimum_deg(turn + turn + straight) == pytest.approx(373.6, abs=1e-9)
    within = parse_command("TURN_TO", {"heading_rad": 0.01, "deadband_rad": 0.02})
    assert sequence_steer_minimum_deg([within]) == 0.0


def test_the_ideal_arc_until_to_stops_where_the_closed_loop_does(plant, run):
    goal = (3.0, 0.2)
    args = {"arc_length_m": 2.0, "delta_heading_rad": 0.15, "deadband_rad": math.radians(0.5)}
    ideal = ideal_motion(parse_command("ARC_UNTIL_TO", args), goal=goal)
    model = MobilityModel()
    _submit(model, "NAV_GOAL", {"x_m": goal[0], "y_m": goal[1]})
    _submit(model, "ARC_UNTIL_TO", args)
    done = _completed(run(model, plant), "ARC_UNTIL_TO")
    assert done.reason == "pointing"
    assert math.hypot(plant.x - ideal.end_pose[0], plant.y - ideal.end_pose[1]) < 0.01
    assert plant.heading == pytest.approx(ideal.end_pose[2], abs=math.radians(0.5))
    assert model.telemetry()["wear"]["steer_cmd_deg"] == pytest.approx(
        steer_travel_deg(STRAIGHT, ideal.steer_rad[0]), abs=1e-9)


def test_a_command_that_does_not_move_needs_no_steer_and_go_to_has_no_ideal():
    inside = parse_command("ARC_TO", {"arc_length_m": 3.0, "waydisc_m": 2.0})
    assert command_steer_minimum_deg(inside, goal=(1.0, 1.0)) == 0.0
    pointing = parse_command("ARC_UNTIL_TO", {"arc_length_m": 2.0, "delta_heading_rad": 0.3,
                                              "deadband_rad": 0.1})
    assert command_steer_minimum_deg(pointing, goal=(3.0, 0.1)) == 0.0  # already pointing
    with pytest.raises(NoIdealMotion, match="GO_TO"):
        ideal_motion(parse_command("GO_TO", {"goal": [2.0, 1.0]}))


def test_a_re_plan_that_moves_the_turn_centre_across_a_wheel_is_not_steered():
    """Both sides of a corner's fold can be steered (the turn centre just inside or just outside the wheel's
    line), but going from one to the other swings that corner through about 170 deg while driving: the
    re-plan holds the arc instead. On the same side it re-steers."""
    outside, inside = -1.0 / 1.25, -1.0 / 0.9  # left turns, centre beyond / within the left wheels' line
    assert kinematics.curvature_feasible(outside) and kinematics.curvature_feasible(inside)
    lf = geometry.STEERED.index("LF")
    swing = abs(kinematics.arc_steer_angles(outside)[lf] - kinematics.arc_steer_angles(inside)[lf])
    assert math.degrees(swing) > 160.0
    assert not kinematics.steers_continuously(outside, inside)
    assert kinematics.steers_continuously(outside, -1.0 / 1.4) and kinematics.steers_continuously(0.2, -0.2)

    def replanned(held: float, wanted: float) -> tuple[float, int]:
        """Hold `held`, with the goal where the ARC_TO of 1.5 m at `wanted` would end pointing at it."""
        length = 1.5
        x, y, heading = arcs.arc_pose(length, wanted * length)
        goal = (x + 1.5 * math.cos(heading), y + 1.5 * math.sin(heading))
        plan = arcs.arc_to(goal, length, 0.0)
        assert plan.reason == "pointing"
        assert plan.delta_heading / plan.arc_length == pytest.approx(wanted, rel=1e-6)
        rover = Rover(ModelConfig(), PoseEstimator())
        runner = ArcToRunner(1, parse_command("ARC_TO", {"arc_length_m": length, "waydisc_m": 0.0}))
        runner.goal_site = goal
        seg = rover.new_arc(length, held * length)
        seg.steered = True
        runner._replan(rover, seg, 0.0, length)
        return seg.curvature_per_m, runner.resteers

    assert replanned(outside, inside) == (pytest.approx(outside), 0)
    assert replanned(outside, -1.0 / 1.4) == (pytest.approx(-1.0 / 1.4), 1)
