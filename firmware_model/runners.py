"""One runner per mobility command: what it needs, the path it will take, how it starts, runs and finishes.

The executive (`MobilityModel`) owns the queue, the state checks and fault protection. For each command it
asks the runner whether it needs a navigation goal and what path it previews (at submit, and again when it
starts), then calls `start` once, `tick` each control tick until `tick` returns None, and `finish` for the
completion reason. `RUNNERS` maps each command name to its runner class.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

from firmware_model import arcs, geometry, kinematics
from firmware_model.commands import (
    Arc,
    ArcTo,
    ArcUntil,
    ArcUntilTo,
    Command,
    GoTo,
    Guarded,
    NavGoal,
    Turn,
    TurnTo,
    Vo,
)
from firmware_model.errors import FirmwareError
from firmware_model.interface import Event
from firmware_model.motion import (
    MotionFault,
    Pose,
    Rover,
    Segment,
    StartRefused,
    arc_path,
    turn_in_place_path,
)

NO_DIRECTION_M = 1e-6
"""A TURN_TO point closer than this to the rover (m) has no direction: refused."""
GO_TO_WAYDISC_FRACTION = 0.5
"""A GO_TO step is an ARC_TO with a waydisc of this fraction of the tolerance, and ends once that close."""
GO_TO_MAX_STEP_TURN_RAD = math.pi / 2
"""A GO_TO step that would turn more than this (rad) is a turn in place to face the goal instead."""

Goal = tuple[float, float] | None
"""A navigation goal in the site frame (m), or none yet."""

_NO_MOTION_REASON = {
    "already_pointing": "pointing",
    "moving_away": "closest_approach",
    "inside_waydisc": "waydisc",
    "goal_line_crossed": "goal_line",
    "zero_distance": "complete",
}
"""How a re-plan's no-motion reason reads once the rover is already moving."""


@dataclass(frozen=True)
class IdealMotion:
    """A command's ideal execution from a pose: no slip, no re-steer, stopped exactly where it plans."""

    steer_rad: tuple[tuple[float, ...], ...] = ()
    """The corner angle sets (rad, geometry.STEERED order) it drives on, in order; none: it does not move
    (the corners stay where they are)."""
    end_pose: Pose = (0.0, 0.0, 0.0)
    """Where it ends, in the rover frame at its start (m, m, rad)."""


class NoIdealMotion(FirmwareError, ValueError):
    """A command whose ideal execution cannot be told in advance (GO_TO: its steps follow the estimate)."""


def _ideal_arc(length_m: float, delta_heading_rad: float, fraction: float = 1.0) -> IdealMotion:
    """The ideal arc (signed length m, heading change rad) driven for `fraction` of its length."""
    if length_m == 0.0 or fraction == 0.0:
        return IdealMotion()
    return IdealMotion((kinematics.arc_steer_angles(delta_heading_rad / length_m),),
                       arcs.arc_pose(length_m, delta_heading_rad, fraction))


def _ideal_turn(delta_rad: float) -> IdealMotion:
    """The ideal turn in place by delta_rad (rad)."""
    if delta_rad == 0.0:
        return IdealMotion()
    return IdealMotion((kinematics.turn_in_place_steer_angles(),), (0.0, 0.0, delta_rad))


class Runner:
    """One command from start to finish. The base needs no goal, has no path and ends at start."""

    command_type: ClassVar[type]

    def __init__(self, command_id: int, command: Command) -> None:
        self.command_id = command_id
        self.command = command
        self.segment: Segment | None = None
        """The motion running now; None before the first and between GO_TO steps."""
        self.progress = 0.0
        """Fraction of the command done, for telemetry."""
        self.done_reason = ""
        """Set when the command ends: at start, or by the tick that returns None."""

    @property
    def needs_goal(self) -> bool:
        """True when the command runs toward the navigation goal, so it is refused until one is set."""
        return False

    def projected(self, goal: Goal, guarded: bool) -> tuple[Goal, bool]:
        """The navigation goal and GUARDED mode once this command has run."""
        return goal, guarded

    def preview(self, rover: Rover, goal: Goal) -> tuple[list[Pose], bool]:
        """The planned path from the current estimate, rover frame: (poses, is a turn in place).

        `goal` is the navigation goal as it will be when this command starts (queued NAV_GOALs count).
        """
        return [], False

    def ideal(self, rover: Rover, goal: Goal) -> IdealMotion:
        """Its ideal execution from the current estimate toward `goal` (site frame): what steering it
        needs at the least (firmware_model.wear sums it). The base does not move."""
        return IdealMotion()

    def start(self, rover: Rover, events: list[Event]) -> None:
        """Set up the first segment, or end at once (done_reason); raise StartRefused to refuse."""

    def tick(self, rover: Rover) -> kinematics.WheelCommand | None:
        """One control tick: the wheel command to apply, or None once the command has ended."""
        return None

    def finish(self) -> str:
        """The completion reason."""
        return self.done_reason

    def finish_detail(self) -> dict:
        """What the completed event reports beside the pose (JSON-ready); the base nothing."""
        return {}

    def _turn_tick(self, rover: Rover, reached_reason: str) -> kinematics.WheelCommand | None:
        """Run the turn-in-place segment; end with reached_reason at the heading."""
        seg = self.segment
        assert seg is not None and seg.turn
        if rover.guarded:
            rover.guard(seg)
        wheels, reached = rover.turn_wheels(seg)
        self.progress = 1.0 - abs(seg.target_heading_rad - rover.est.heading_rad) / max(
            abs(seg.total_turn_rad), 1e-12)
        if reached:
            self.done_reason = reached_reason
            return None
        return wheels


# ---------------------------------------------------------------------- modes


class NavGoalRunner(Runner):
    """NAV_GOAL: set the navigation goal ("goal_set")."""

    command_type = NavGoal
    command: NavGoal

    def projected(self, goal: Goal, guarded: bool) -> tuple[Goal, bool]:
        return (self.command.x_m, self.command.y_m), guarded

    def start(self, rover: Rover, events: list[Event]) -> None:
        rover.goal = (self.command.x_m, self.command.y_m)
        self.done_reason = "goal_set"


class _ModeRunner(Runner):
    """A mode switch: set the mode, report both modes in a `mode` event ("mode_set")."""

    command: Guarded | Vo

    def _set(self, rover: Rover) -> None:
        raise NotImplementedError

    def start(self, rover: Rover, events: list[Event]) -> None:
        self._set(rover)
        name = self.command.name
        events.append(Event("mode", rover.time_s, self.command_id, name, reason=name.lower(),
                            detail={"guarded": rover.guarded, "vo": rover.vo}))
        self.done_reason = "mode_set"


class GuardedRunner(_ModeRunner):
    """GUARDED: refuse or stop motion with a hazard in the swept path."""

    command_type = Guarded
    command: Guarded

    def projected(self, goal: Goal, guarded: bool) -> tuple[Goal, bool]:
        return goal, self.command.enable

    def _set(self, rover: Rover) -> None:
        rover.guarded = self.command.enable


class VoRunner(_ModeRunner):
    """VO: apply visual-odometry pose fixes."""

    command_type = Vo
    command: Vo

    def _set(self, rover: Rover) -> None:
        rover.vo = self.command.enable


# ---------------------------------------------------------------------- open loop and turns


class ArcRunner(Runner):
    """ARC: the commanded arc, open loop by wheel rotation (the odometer), to "distance"."""

    command_type = Arc
    command: Arc

    def preview(self, rover: Rover, goal: Goal) -> tuple[list[Pose], bool]:
        return arc_path(self.command.arc_length_m, self.command.delta_heading_rad), False

    def ideal(self, rover: Rover, goal: Goal) -> IdealMotion:
        return _ideal_arc(self.command.arc_length_m, self.command.delta_heading_rad)

    def start(self, rover: Rover, events: list[Event]) -> None:
        c = self.command
        if c.arc_length_m == 0.0:
            self.done_reason = "distance"
        else:
            self.segment = rover.new_arc(c.arc_length_m, c.delta_heading_rad)

    def tick(self, rover: Rover) -> kinematics.WheelCommand | None:
        seg = self.segment
        assert seg is not None
        if rover.guarded:
            rover.guard(seg)
        travelled = rover.travelled_m(seg)
        remaining = abs(seg.length_m) - travelled
        self.progress = travelled / abs(seg.length_m)
        if remaining <= rover.config.arrive_tolerance_m:
            self.done_reason = "distance"
            return None
        return rover.arc_wheels(seg, remaining)


class TurnRunner(Runner):
    """TURN: closed-loop turn in place by a heading change on the IMU, to "heading_reached"."""

    command_type = Turn
    command: Turn

    def preview(self, rover: Rover, goal: Goal) -> tuple[list[Pose], bool]:
        return turn_in_place_path(), True

    def ideal(self, rover: Rover, goal: Goal) -> IdealMotion:
        return _ideal_turn(self.command.delta_heading_rad)

    def start(self, rover: Rover, events: list[Event]) -> None:
        if self.command.delta_heading_rad == 0.0:
            self.done_reason = "heading_reached"
        else:
            self.segment = rover.new_turn(self.command.delta_heading_rad)

    def tick(self, rover: Rover) -> kinematics.WheelCommand | None:
        return self._turn_tick(rover, "heading_reached")


class TurnToRunner(TurnRunner):
    """TURN_TO: the TURN, the short way, to an absolute heading, to face a point, or the navigation goal."""

    command_type = TurnTo
    command: TurnTo

    @property
    def needs_goal(self) -> bool:
        return self.command.heading_rad is None and self.command.goal is None

    def ideal(self, rover: Rover, goal: Goal) -> IdealMotion:
        delta = self._delta(rover, goal)
        return IdealMotion() if abs(delta) <= self.command.deadband_rad else _ideal_turn(delta)

    def start(self, rover: Rover, events: list[Event]) -> None:
        delta = self._delta(rover, rover.goal)
        if abs(delta) <= self.command.deadband_rad:
            self.done_reason = "within_deadband"
        else:
            self.segment = rover.new_turn(delta)

    def _delta(self, rover: Rover, goal: Goal) -> float:
        """Heading change (rad) to the commanded heading or to face the point (or the navigation goal)."""
        c = self.command
        if c.heading_rad is not None:
            return geometry.wrap_angle(c.heading_rad - rover.est.heading_rad)
        target = c.goal if c.goal is not None else goal
        assert target is not None
        gx, gy = rover.rover_frame(target)
        if math.hypot(gx, gy) < NO_DIRECTION_M:
            raise StartRefused(f"TURN_TO: point ({target[0]:g}, {target[1]:g}) has no direction from here")
        return math.atan2(gy, gx)


# ---------------------------------------------------------------------- toward the goal


def _check_plan(plan: arcs.ArcToPlan) -> None:
    """Refuse an ARC_TO plan that has no solution or whose radius the corners cannot steer."""
    if plan.reason == "no_solution":
        raise StartRefused("ARC_TO: no arc within the heading limit points at the goal")
    if plan.arc_length != 0.0:
        curvature = plan.delta_heading / plan.arc_length
        if not kinematics.curvature_feasible(curvature):
            steer_deg = math.degrees(kinematics.max_steer_for_curvature(curvature))
            raise StartRefused(
                f"ARC_TO: the arc to the goal (radius {plan.arc_length / plan.delta_heading:.3f} m) needs "
                f"corner steer {steer_deg:.1f} deg, beyond the "
                f"{math.degrees(geometry.STEER_LIMIT_RAD):.1f} deg limit")


def held_end_error(goal: tuple[float, float], curvature_per_m: float, length_m: float,
                   plan: arcs.ArcToPlan) -> tuple[float, float]:
    """Where the arc the corners hold now would end, against what the re-planned arc promises.

    From the current pose (rover frame, goal in m) the held arc is `length_m` (signed) at
    `curvature_per_m`. Returns (miss m, pointing error rad): the distance between the held arc's end and
    the re-planned arc's end, and the angle between the rover's axis at the held arc's end (front, or rear
    backward) and the direction to the goal.
    """
    x, y, heading = arcs.arc_pose(length_m, curvature_per_m * length_m)
    px, py, _ = arcs.arc_pose(plan.arc_length, plan.delta_heading)
    lateral, along = arcs.pointing_terms(goal, length_m, heading, 1.0)
    return math.hypot(x - px, y - py), math.atan2(abs(lateral), math.copysign(1.0, length_m) * along)


class ArcToRunner(Runner):
    """ARC_TO: the arc that ends pointing at the navigation goal or meeting its waydisc (paper section 4).

    Planned at start; while driving, re-planned from the estimate and ended early where the estimate
    enters the waydisc or sweeps across the goal (`tick`). Zero length turns in place to face the goal.
    """

    command_type = ArcTo
    command: ArcTo

    def __init__(self, command_id: int, command: ArcTo) -> None:
        super().__init__(command_id, command)
        self.goal_site: tuple[float, float] = (0.0, 0.0)
        self.disc_m = 0.0
        self.planned_reason = ""
        """The last plan's reason: "pointing" or "waydisc"."""
        self.last_goal_y_m: float | None = None
        """The goal's lateral offset (rover frame, m) at the previous tick, to detect pointing."""
        self.resteers = 0
        """How often the corners were moved to a re-planned arc after the first steer."""

    @property
    def needs_goal(self) -> bool:
        return True

    def preview(self, rover: Rover, goal: Goal) -> tuple[list[Pose], bool]:
        assert goal is not None
        plan = arcs.arc_to(rover.rover_frame(goal), self.command.arc_length_m, self.command.waydisc_m)
        _check_plan(plan)
        if plan.arc_length == 0.0:
            return turn_in_place_path(), plan.delta_heading != 0.0
        return arc_path(plan.arc_length, plan.delta_heading), False

    def ideal(self, rover: Rover, goal: Goal) -> IdealMotion:
        """The arc planned from here (a turn in place to face the goal for zero length)."""
        assert goal is not None
        plan = arcs.arc_to(rover.rover_frame(goal), self.command.arc_length_m, self.command.waydisc_m)
        if plan.reason in ("inside_waydisc", "no_solution"):
            return IdealMotion()
        if plan.arc_length == 0.0:
            return _ideal_turn(plan.delta_heading)
        return _ideal_arc(plan.arc_length, plan.delta_heading)

    def start(self, rover: Rover, events: list[Event]) -> None:
        c = self.command
        assert rover.goal is not None
        self.goal_site = rover.goal
        self.disc_m = c.waydisc_m
        plan = arcs.arc_to(rover.rover_frame(rover.goal), c.arc_length_m, c.waydisc_m)
        _check_plan(plan)
        if plan.reason == "inside_waydisc":
            self.done_reason = "inside_waydisc"
        elif plan.arc_length == 0.0:
            self.segment = rover.new_turn(plan.delta_heading)
            if plan.delta_heading == 0.0:
                self.done_reason = "pointing"
        else:
            self.segment = rover.new_arc(plan.arc_length, plan.delta_heading)
            self.planned_reason = plan.reason

    def tick(self, rover: Rover) -> kinematics.WheelCommand | None:
        seg = self.segment
        assert seg is not None
        if seg.turn:
            return self._turn_tick(rover, "pointing")
        if rover.guarded:
            rover.guard(seg)
        travelled = rover.travelled_m(seg)
        self.progress = travelled / abs(seg.length_m)
        if self._arrived(rover, seg):
            return None
        self._replan(rover, seg, travelled, abs(self.command.arc_length_m) - travelled)
        remaining = abs(seg.length_m) - travelled
        if remaining <= rover.config.arrive_tolerance_m:
            self.done_reason = self.planned_reason
            return None
        return rover.arc_wheels(seg, remaining)

    def _replan(self, rover: Rover, seg: Segment, travelled_m: float, budget_m: float) -> None:
        """Re-plan the arc from the onboard estimate, which the open-loop arc cannot correct for slip, and
        re-steer only when holding the corners would miss.

        Once steered, while more than `arc_to_replan_min_m` remains and the goal is more than
        `arc_to_replan_clearance_m` beyond the waydisc: solve ARC_TO again from where the estimate says the
        rover is, over what is left of the commanded distance (`budget_m`). The corners keep their angles
        while the arc they steer now would keep the plan's promise closely enough (`held_end_error`): a
        plan that ends on the goal, or on a waydisc no larger than `arc_to_resteer_m`, promises a position,
        held while the end misses it by at most `arc_to_resteer_m`; any other plan promises pointing at
        the goal, held while the end points within `arc_to_resteer_rad`. Past that, the re-planned
        curvature and length are taken, if they can be
        steered and without moving the turn centre across a wheel (`kinematics.steers_continuously`: a
        corner would swing through its fold, nearly 180 deg, while driving). Without slip the new plan is
        the old one and the corners never move.
        """
        cfg = rover.config
        if not seg.steered or abs(seg.length_m) - travelled_m < cfg.arc_to_replan_min_m:
            return
        goal = rover.rover_frame(self.goal_site)
        if math.hypot(*goal) - self.disc_m < cfg.arc_to_replan_clearance_m:
            return
        sign = math.copysign(1.0, seg.length_m)
        plan = arcs.arc_to(goal, sign * budget_m, self.disc_m)
        if plan.arc_length == 0.0 or plan.reason not in ("pointing", "waydisc"):
            return
        held_m = seg.length_m - sign * travelled_m
        miss_m, pointing_rad = held_end_error(goal, seg.curvature_per_m, held_m, plan)
        if plan.reason == "waydisc" and self.disc_m <= cfg.arc_to_resteer_m:
            if miss_m <= cfg.arc_to_resteer_m:
                return  # it promises a position (on the goal, or a disc within the band): held close enough
        elif pointing_rad <= cfg.arc_to_resteer_rad:
            return  # it promises pointing at the goal: held close enough
        curvature = plan.delta_heading / plan.arc_length
        if not kinematics.curvature_feasible(curvature):
            return
        if not kinematics.steers_continuously(seg.curvature_per_m, curvature):
            return  # the turn centre would jump across a wheel: a corner would swing through its fold
        seg.curvature_per_m = curvature
        seg.length_m = sign * (travelled_m + abs(plan.arc_length))
        self.planned_reason = plan.reason
        self.resteers += 1

    def finish_detail(self) -> dict:
        """How often it re-steered to a re-planned arc (0: the corners stayed at the first plan's angles)."""
        return {"resteers": self.resteers}

    def _arrived(self, rover: Rover, seg: Segment) -> bool:
        """Checked each tick on the estimate: inside the waydisc, or the front (rear) swept past the goal.

        The pointing check applies to plans that end pointing (not to waydisc plans, which may end on the
        goal). With no slip both happen at the planned end; with slip or a VO correction they end the arc
        where the rover really points at the goal or meets the waydisc, rather than where the plan said.
        """
        gx, gy = rover.rover_frame(self.goal_site)
        if self.disc_m > 0.0 and math.hypot(gx, gy) < self.disc_m - rover.config.arrive_tolerance_m:
            self.done_reason = "waydisc"
            return True
        previous, self.last_goal_y_m = self.last_goal_y_m, gy
        ahead = math.copysign(1.0, seg.length_m) * gx > 0.0
        crossed = previous is not None and previous != 0.0 and (previous > 0.0) != (gy > 0.0)
        swings = abs(seg.curvature_per_m * seg.length_m) >= rover.config.pointing_swing_min_rad
        if self.planned_reason == "pointing" and swings and ahead and crossed:
            self.done_reason = "pointing"
            return True
        return False


class ArcUntilRunner(Runner):
    """ARC_UNTIL: the commanded arc, stopped at the navigation goal's waydisc, goal line or closest approach.

    Re-planned every tick from the estimate: the goal and the goal-line origin (the start) are taken into
    the current rover frame, the rest of the commanded arc is solved, and the drive slows to land on the
    nearest stop.
    """

    command_type = ArcUntil
    command: ArcUntil | ArcUntilTo
    pointing: ClassVar[bool] = False
    """Whether pointing at the goal is a stopping condition (ARC_UNTIL_TO)."""

    def __init__(self, command_id: int, command: ArcUntil | ArcUntilTo) -> None:
        super().__init__(command_id, command)
        self.goal_site: tuple[float, float] = (0.0, 0.0)
        self.line_origin_site: tuple[float, float] = (0.0, 0.0)
        self.disc_m = 0.0
        """The stopping disc (m): the larger of waydisc and standoff."""
        self.standoff_wins = False
        self.planned_stop_m: float | None = None
        """Odometer reading (m) at which the last plan stops."""
        self.planned_reason = ""

    @property
    def needs_goal(self) -> bool:
        return True

    @property
    def standoff_m(self) -> float:
        return 0.0

    @property
    def deadband_rad(self) -> float:
        return 0.0

    def _disc(self) -> tuple[float, bool]:
        """The stopping disc radius (m), and whether the standoff (not the waydisc) sets it."""
        standoff = self.standoff_m
        return max(self.command.waydisc_m, standoff), standoff > self.command.waydisc_m

    def preview(self, rover: Rover, goal: Goal) -> tuple[list[Pose], bool]:
        assert goal is not None
        c = self.command
        disc, _ = self._disc()
        stop = arcs.arc_until_to(rover.rover_frame(goal), c.arc_length_m, c.delta_heading_rad, disc,
                                 c.goal_line, self.deadband_rad, pointing=self.pointing)
        return arc_path(stop.fraction * c.arc_length_m, stop.fraction * c.delta_heading_rad), False

    def ideal(self, rover: Rover, goal: Goal) -> IdealMotion:
        """The commanded arc to its first stop from here."""
        assert goal is not None
        c = self.command
        disc, _ = self._disc()
        stop = arcs.arc_until_to(rover.rover_frame(goal), c.arc_length_m, c.delta_heading_rad, disc,
                                 c.goal_line, self.deadband_rad, pointing=self.pointing)
        return _ideal_arc(c.arc_length_m, c.delta_heading_rad, stop.fraction)

    def start(self, rover: Rover, events: list[Event]) -> None:
        c = self.command
        assert rover.goal is not None
        self.goal_site = rover.goal
        self.line_origin_site = (rover.est.x_m, rover.est.y_m)
        self.disc_m, self.standoff_wins = self._disc()
        stop = arcs.arc_until_to(rover.rover_frame(rover.goal), c.arc_length_m, c.delta_heading_rad,
                                 self.disc_m, c.goal_line, self.deadband_rad, pointing=self.pointing)
        if stop.fraction == 0.0:
            self.done_reason = stop.reason
        else:
            self.segment = rover.new_arc(c.arc_length_m, c.delta_heading_rad)
            self.planned_stop_m = rover.est.odometer_m + stop.fraction * c.arc_length_m
            self.planned_reason = stop.reason

    def tick(self, rover: Rover) -> kinematics.WheelCommand | None:
        seg = self.segment
        assert seg is not None and self.planned_stop_m is not None
        if rover.guarded:
            rover.guard(seg, self.planned_stop_m)
        travelled = rover.travelled_m(seg)
        remaining = abs(seg.length_m) - travelled
        self.progress = travelled / abs(seg.length_m)
        tol = rover.config.arrive_tolerance_m
        sign = math.copysign(1.0, seg.length_m)
        planned_left = sign * (self.planned_stop_m - rover.est.odometer_m)
        if planned_left <= tol:
            self.done_reason = self.planned_reason
            self.progress = 1.0
            return None
        if remaining <= tol:
            self.done_reason = "complete"
            return None
        d_rem = sign * remaining
        stop = arcs.arc_until_to(rover.rover_frame(self.goal_site), d_rem, seg.curvature_per_m * d_rem,
                                 self.disc_m, self.command.goal_line, 0.0,
                                 goal_line_origin=rover.rover_frame(self.line_origin_site),
                                 pointing=self.pointing)
        reason = _NO_MOTION_REASON.get(stop.reason, stop.reason)
        to_go = stop.fraction * remaining
        if to_go <= tol:
            self.done_reason = reason
            return None
        self.planned_stop_m = rover.est.odometer_m + sign * to_go
        self.planned_reason = reason
        self.progress = travelled / (travelled + to_go)
        return rover.arc_wheels(seg, to_go)

    def finish(self) -> str:
        """The stop reason; a disc the standoff sets reads "standoff" / "inside_standoff"."""
        reason = self.done_reason
        if self.standoff_wins and reason in ("inside_waydisc", "waydisc"):
            return "inside_standoff" if reason == "inside_waydisc" else "standoff"
        return reason


class ArcUntilToRunner(ArcUntilRunner):
    """ARC_UNTIL_TO: the ARC_UNTIL that also stops once pointing at the goal, with standoff and deadband
    (paper section 5)."""

    command_type = ArcUntilTo
    command: ArcUntilTo
    pointing = True

    @property
    def standoff_m(self) -> float:
        return self.command.standoff_m

    @property
    def deadband_rad(self) -> float:
        return self.command.deadband_rad


class GoToRunner(Runner):
    """GO_TO: ARC_TO steps of at most `go_to_step_m` toward a site point until within its tolerance."""

    command_type = GoTo
    command: GoTo

    def __init__(self, command_id: int, command: GoTo) -> None:
        super().__init__(command_id, command)
        self.steps = 0
        self.initial_distance_m = 0.0

    def preview(self, rover: Rover, goal: Goal) -> tuple[list[Pose], bool]:
        """Conservatively, the straight line to the goal, swept as by a turn in place."""
        gx, gy = rover.rover_frame(self.command.goal)
        return arc_path(math.hypot(gx, gy), 0.0, math.atan2(gy, gx)), True

    def ideal(self, rover: Rover, goal: Goal) -> IdealMotion:
        raise NoIdealMotion("GO_TO has no ideal motion told in advance: each step is planned from the "
                            "estimate the previous one left")

    def start(self, rover: Rover, events: list[Event]) -> None:
        self.initial_distance_m = max(rover.distance_to(self.command.goal), 1e-9)
        if rover.distance_to(self.command.goal) <= self.command.tolerance_m:
            self.done_reason = "within_tolerance"

    def tick(self, rover: Rover) -> kinematics.WheelCommand | None:
        """Run the current step; between steps plan the next (ARC_TO-style arc, or a turn to face)."""
        c = self.command
        while True:
            self.progress = 1.0 - rover.distance_to(c.goal) / self.initial_distance_m
            seg = self.segment
            if seg is not None:
                if rover.guarded:
                    rover.guard(seg)
                if seg.turn:
                    wheels, reached = rover.turn_wheels(seg)
                else:
                    remaining = abs(seg.length_m) - rover.travelled_m(seg)
                    reached = remaining <= rover.config.arrive_tolerance_m or rover.distance_to(c.goal) <= (
                        GO_TO_WAYDISC_FRACTION * c.tolerance_m)
                    wheels = None if reached else rover.arc_wheels(seg, remaining)
                if not reached:
                    return wheels
                self.segment = None
            distance = rover.distance_to(c.goal)
            if distance <= c.tolerance_m:
                self.done_reason = "within_tolerance"
                return None
            if self.steps >= rover.config.go_to_max_steps:
                self.done_reason = "step_limit"
                return None
            self.steps += 1
            self._plan_step(rover, distance)

    def _plan_step(self, rover: Rover, distance_m: float) -> None:
        """The next step's segment; a fault when GUARDED or the umbilical refuses its path."""
        c = self.command
        g = rover.rover_frame(c.goal)
        step_m = min(rover.config.go_to_step_m, distance_m)
        plan = arcs.arc_to(g, step_m, GO_TO_WAYDISC_FRACTION * c.tolerance_m)
        curvature = 0.0 if plan.arc_length == 0.0 else plan.delta_heading / plan.arc_length
        if (plan.arc_length == 0.0 or abs(plan.delta_heading) > GO_TO_MAX_STEP_TURN_RAD
                or not kinematics.curvature_feasible(curvature)):
            self.segment = rover.new_turn(math.atan2(g[1], g[0]))
            path, turning = turn_in_place_path(), True
        else:
            self.segment = rover.new_arc(plan.arc_length, plan.delta_heading)
            path, turning = arc_path(plan.arc_length, plan.delta_heading), False
        hazard = rover.hazard_refusal(c.name, path, turning) if rover.guarded else ""
        if hazard:
            raise MotionFault("hazard", {"why": hazard})
        slack = rover.umbilical_refusal(c.name, path)
        if slack:
            raise MotionFault("umbilical_limit", {"why": slack})


RUNNERS: dict[str, type[Runner]] = {
    r.command_type.name: r
    for r in (ArcRunner, ArcUntilRunner, TurnRunner, TurnToRunner, GoToRunner, ArcToRunner, ArcUntilToRunner,
              NavGoalRunner, GuardedRunner, VoRunner)
}
"""The runner class of each command, by command name (the keys of commands.COMMAND_SPECS)."""


def runner_for(command_id: int, command: Command) -> Runner:
    """A fresh runner for one command."""
    return RUNNERS[command.name](command_id, command)
