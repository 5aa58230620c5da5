"""What every command runner drives with: the motion segment, the rover as the executive knows it, the speed
profiles into a stop, and the swept-path checks (GUARDED hazards, umbilical slack).

Poses and paths here are in the rover frame at the current estimate (RNAV: x forward, y right, m, rad);
goals are site points, taken into the rover frame with `Rover.rover_frame`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_model import arcs, kinematics
from firmware_model.config import ModelConfig
from firmware_model.errors import FirmwareError
from firmware_model.estimation import PoseEstimator
from firmware_model.geometry import ROVER_FOOTPRINT_M
from firmware_model.interface import Obstacle, UmbilicalStatus

Pose = tuple[float, float, float]
"""x m, y m, heading rad."""

PATH_STEP_M = 0.05
"""A previewed path has a pose at least this often along the arc (m)..."""
PATH_STEP_RAD = math.radians(2.0)
"""...and at least this often in heading (rad)."""
SLACK_EPS_M = 1e-9
"""A path may reach this much (m) beyond the umbilical slack: rounding, not cable."""


class StartRefused(FirmwareError):
    """A command that fails its checks when it comes to start; the message is the rejection reason."""


class MotionFault(FirmwareError):
    """A fault found while a command runs: `reason` is the fault name, `detail` what was measured."""

    def __init__(self, reason: str, detail: dict | None = None) -> None:
        super().__init__(reason)
        self.reason = reason
        self.detail = detail or {}


@dataclass
class Segment:
    """One motion primitive: an arc of fixed curvature, or a turn in place to a heading."""

    turn: bool
    curvature_per_m: float = 0.0
    length_m: float = 0.0
    """Signed arc length (m); for a turn, 0."""
    target_heading_rad: float = 0.0
    """Unwrapped estimate heading to reach (turn only)."""
    total_turn_rad: float = 0.0
    start_odometer_m: float = 0.0
    started_s: float = 0.0
    steered: bool = False
    """True once every corner has reached its steer angle; until then the wheels wait at zero."""


@dataclass
class Rover:
    """The rover as the executive knows it: estimate, modes, goal, and this tick's hazards and umbilical.

    Runners read it and start segments from it; NAV_GOAL, GUARDED and VO set its goal and modes.
    """

    config: ModelConfig
    est: PoseEstimator
    time_s: float = 0.0
    goal: tuple[float, float] | None = None
    """The navigation goal (site frame, m)."""
    guarded: bool = False
    vo: bool = False
    hazards: tuple[Obstacle, ...] = ()
    umbilical: UmbilicalStatus | None = None

    def rover_frame(self, site_point: tuple[float, float]) -> tuple[float, float]:
        """A site point (m) in the current rover frame (m)."""
        return self.est.to_rover(site_point[0], site_point[1])

    def distance_to(self, site_point: tuple[float, float]) -> float:
        """Distance (m) from the estimate to a site point."""
        return math.hypot(site_point[0] - self.est.x_m, site_point[1] - self.est.y_m)

    def new_arc(self, length_m: float, delta_heading_rad: float) -> Segment:
        return Segment(turn=False, curvature_per_m=delta_heading_rad / length_m, length_m=length_m,
                       start_odometer_m=self.est.odometer_m, started_s=self.time_s)

    def new_turn(self, delta_rad: float) -> Segment:
        return Segment(turn=True, target_heading_rad=self.est.heading_rad + delta_rad,
                       total_turn_rad=delta_rad, started_s=self.time_s)

    def travelled_m(self, seg: Segment) -> float:
        """Distance (m) driven along an arc segment since it started, positive in its direction."""
        return math.copysign(1.0, seg.length_m) * (self.est.odometer_m - seg.start_odometer_m)

    def arc_wheels(self, seg: Segment, to_go_m: float) -> kinematics.WheelCommand:
        """The arc at the speed that stops in to_go_m (m) at decel_m_s2, within the top wheel rate."""
        cfg = self.config
        v_max = kinematics.max_arc_speed(seg.curvature_per_m)
        speed = max(min(v_max, math.sqrt(2.0 * cfg.decel_m_s2 * to_go_m)), cfg.min_speed_m_s)
        speed = min(speed, to_go_m / cfg.tick_s)
        return kinematics.arc_wheel_command(seg.curvature_per_m, math.copysign(speed, seg.length_m))

    def turn_wheels(self, seg: Segment) -> tuple[kinematics.WheelCommand | None, bool]:
        """Closed-loop turn in place on the IMU heading; (wheels, reached)."""
        cfg = self.config
        left = seg.target_heading_rad - self.est.heading_rad
        if abs(left) <= cfg.heading_tolerance_rad or left * seg.total_turn_rad < 0.0:
            return None, True
        rate = max(min(kinematics.max_turn_rate(), math.sqrt(2.0 * cfg.turn_decel_rad_s2 * abs(left))),
                   cfg.min_turn_rate_rad_s)
        rate = min(rate, abs(left) / cfg.tick_s)
        return kinematics.turn_in_place_wheel_command(math.copysign(rate, left)), False

    def guard(self, seg: Segment, stop_odometer_m: float | None = None) -> None:
        """GUARDED mode: stop ("hazard") when a reported obstacle lies in the rest of the swept path
        (up to a planned stop short of the segment's end, when given as an odometer reading in m)."""
        if seg.turn:
            path, turning = turn_in_place_path(), True
        else:
            sign = math.copysign(1.0, seg.length_m)
            left = abs(seg.length_m) - sign * (self.est.odometer_m - seg.start_odometer_m)
            if stop_odometer_m is not None:
                left = min(left, sign * (stop_odometer_m - self.est.odometer_m))
            length = math.copysign(max(left, 0.0), seg.length_m)
            path, turning = arc_path(length, seg.curvature_per_m * length), False
        hit = first_hazard(path, turning, self.hazards)
        if hit is not None:
            raise MotionFault("hazard", {"obstacle": {"x": hit.x_m, "y": hit.y_m, "radius": hit.radius_m}})

    def path_refusal(self, name: str, path: list[Pose], turning: bool, guarded: bool) -> str:
        """Why command `name` may not take this path from here ('' when it may): a hazard in the swept
        path (when guarded), or a path that reaches farther than the umbilical's slack."""
        hazard = self.hazard_refusal(name, path, turning) if guarded else ""
        return hazard or self.umbilical_refusal(name, path)

    def hazard_refusal(self, name: str, path: list[Pose], turning: bool) -> str:
        """Why GUARDED refuses this path ('' when no reported obstacle lies in it)."""
        hit = first_hazard(path, turning, self.hazards)
        if hit is None:
            return ""
        return (f"{name}: GUARDED: obstacle at ({hit.x_m:.2f}, {hit.y_m:.2f}) m radius "
                f"{hit.radius_m:.2f} m in the swept path")

    def umbilical_refusal(self, name: str, path: list[Pose]) -> str:
        """Why the umbilical refuses this path ('' when its slack covers the path's farthest reach).

        Conservative and anchor-free: the worst case is moving straight away from the anchor. A turn in
        place (reach 0) never pays out more cable, so it is never refused.
        """
        if self.umbilical is None or not path:
            return ""
        slack = self.umbilical.length_m - self.umbilical.paid_out_m - self.config.umbilical_margin_m
        reach = max(math.hypot(x, y) for x, y, _ in path)
        if reach > 0.0 and reach > slack + SLACK_EPS_M:
            return (f"{name}: path reaches {reach:.2f} m from the start but the umbilical has only "
                    f"{max(slack, 0.0):.2f} m of slack")
        return ""


def turn_in_place_path() -> list[Pose]:
    """The path of a turn in place: the rover stays where it is (its footprint sweeps a disc)."""
    return [(0.0, 0.0, 0.0)]


def arc_path(length_m: float, delta_heading_rad: float, heading0: float = 0.0) -> list[Pose]:
    """Poses (rover frame) every <= PATH_STEP_M and <= PATH_STEP_RAD along an arc starting at heading0."""
    n = max(1, int(math.ceil(max(abs(length_m) / PATH_STEP_M, abs(delta_heading_rad) / PATH_STEP_RAD))))
    c0, s0 = math.cos(heading0), math.sin(heading0)
    out = []
    for i in range(n + 1):
        x, y, h = arcs.arc_pose(length_m, delta_heading_rad, i / n)
        out.append((c0 * x - s0 * y, s0 * x + c0 * y, heading0 + h))
    return out


def first_hazard(path: list[Pose], turning: bool, hazards: tuple[Obstacle, ...]) -> Obstacle | None:
    """The first obstacle that touches the rover footprint anywhere along the path (or its turn disc)."""
    x0, x1, y0, y1 = ROVER_FOOTPRINT_M
    sweep_radius = max(math.hypot(x, y) for x in (x0, x1) for y in (y0, y1))
    for ob in hazards:
        for px, py, h in path:
            dx, dy = ob.x_m - px, ob.y_m - py
            if turning and math.hypot(dx, dy) < sweep_radius + ob.radius_m:
                return ob
            c, s = math.cos(h), math.sin(h)
            lx, ly = c * dx + s * dy, -s * dx + c * dy
            if x0 - ob.radius_m < lx < x1 + ob.radius_m and y0 - ob.radius_m < ly < y1 + ob.radius_m:
                return ob
    return None
