"""The geometric minimum of steer wear: what a command, or a sequence of them, costs the four steer
actuators when executed ideally, to set beside what a run measured.

Ideal execution (`Runner.ideal`): no slip and no re-steer; each motion drives on its planned corner
angles (an arc of radius R steers the corner at (x, y) to atan(x / (R - y)), the angles of
`kinematics.arc_steer_angles`; a turn in place the turn-in-place configuration), and the corners go
straight from one command's angles to the next one's. The corners hold their angles when a command
ends, so a command's minimum is "out" to its angles from where the corners are, plus "back" to the next
command's angles when there is one (straight ahead for a straight ARC). Degrees, summed over the four
corners, as the wear counters and Tables 1-2 count them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from firmware_model import geometry
from firmware_model.commands import Command
from firmware_model.config import ModelConfig
from firmware_model.estimation import PoseEstimator
from firmware_model.motion import Rover
from firmware_model.runners import IdealMotion, runner_for

STRAIGHT: tuple[float, ...] = (0.0,) * len(geometry.STEERED)
"""Every corner straight ahead (rad)."""

Pose = tuple[float, float, float]
"""Site frame x m, y m, heading rad."""


def steer_travel_deg(start_rad: Sequence[float], end_rad: Sequence[float]) -> float:
    """Steer rotation (deg, summed over the corners) of going straight from one angle set to another."""
    return math.degrees(sum(abs(b - a) for a, b in zip(start_rad, end_rad, strict=True)))


def _rover_at(pose: Pose, goal: tuple[float, float] | None) -> Rover:
    """A rover whose estimate is exactly `pose`, for the runners' ideal plans."""
    rover = Rover(ModelConfig(), PoseEstimator(x_m=pose[0], y_m=pose[1], heading_rad=pose[2]))
    rover.goal = goal
    return rover


def ideal_motion(command: Command, pose: Pose = (0.0, 0.0, 0.0),
                 goal: tuple[float, float] | None = None) -> IdealMotion:
    """The ideal execution of one command from `pose` toward the navigation `goal` (both site frame).

    Raises runners.NoIdealMotion for GO_TO.
    """
    return runner_for(0, command).ideal(_rover_at(pose, goal), goal)


def command_steer_minimum_deg(command: Command, pose: Pose = (0.0, 0.0, 0.0),
                              goal: tuple[float, float] | None = None,
                              start_steer_rad: Sequence[float] = STRAIGHT,
                              next_steer_rad: Sequence[float] | None = None) -> float:
    """The least steer (deg) one command needs: from `start_steer_rad` out to its angles, and on to
    `next_steer_rad` (the next command's angles) when given. 0 for a command that does not move."""
    return sequence_steer_minimum_deg([command], pose, goal, start_steer_rad, next_steer_rad)


def sequence_steer_minimum_deg(commands: Sequence[Command], pose: Pose = (0.0, 0.0, 0.0),
                               goal: tuple[float, float] | None = None,
                               start_steer_rad: Sequence[float] = STRAIGHT,
                               final_steer_rad: Sequence[float] | None = None) -> float:
    """The least steer (deg) a command sequence needs, each command ideally executed from where the one
    before ended (NAV_GOAL sets the goal on the way), from `start_steer_rad`, and on to `final_steer_rad`
    at the end when given (the corners otherwise stay at the last command's angles)."""
    steer = tuple(start_steer_rad)
    total = 0.0
    guarded = False
    for command in commands:
        runner = runner_for(0, command)
        motion = runner.ideal(_rover_at(pose, goal), goal)
        goal, guarded = runner.projected(goal, guarded)
        for angles in motion.steer_rad:
            total += steer_travel_deg(steer, angles)
            steer = angles
        pose = _compose(pose, motion.end_pose)
    if final_steer_rad is not None:
        total += steer_travel_deg(steer, final_steer_rad)
    return total


def _compose(pose: Pose, relative: Pose) -> Pose:
    """A rover-frame pose relative to `pose` (site frame), in the site frame."""
    x, y, heading = pose
    c, s = math.cos(heading), math.sin(heading)
    return x + c * relative[0] - s * relative[1], y + s * relative[0] + c * relative[1], heading + relative[2]
