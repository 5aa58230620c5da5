"""Points that carry their frame, and the pose that converts between the two frames.

Site frame (DESIGN.md): x north, y east, m, fixed for a run; poses, NAV_GOAL, the anchor and
obstacles are given in it. Rover frame: MSL RNAV at one pose, x forward, y right, m; the matrix and
the wear study place goals in it, relative to the pose at the start of a test. A `SitePoint` and a
`RoverPoint` are different types, so one cannot stand in for the other, and the only way across is
a conversion that names the pose it is taken at: `rover_to_site(point, pose)`,
`site_to_rover(point, pose)` (each checks the frame of what it is given at run time too).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_model.geometry import wrap_angle
from procedures.errors import ProcedureError


class FrameError(ProcedureError, TypeError):
    """A point in one frame was given where the other frame (or a point at all) was expected."""


@dataclass(frozen=True)
class SitePoint:
    """A point in the site frame: x north, y east (m)."""

    x: float
    y: float

    def as_list(self) -> list[float]:
        """[x, y] for JSON reports."""
        return [self.x, self.y]

    def __str__(self) -> str:
        return f"site ({self.x:.3f}, {self.y:.3f}) m"


@dataclass(frozen=True)
class RoverPoint:
    """A point in the rover frame of some pose: x forward, y right (m)."""

    x: float
    y: float

    def as_list(self) -> list[float]:
        """[x, y] for JSON reports."""
        return [self.x, self.y]

    def __str__(self) -> str:
        return f"rover ({self.x:.3f}, {self.y:.3f}) m"


@dataclass(frozen=True)
class Pose:
    """A planar pose in the site frame (m, rad); heading from +x toward +y."""

    x: float
    y: float
    heading: float

    @property
    def position(self) -> SitePoint:
        return SitePoint(self.x, self.y)

    def as_dict(self) -> dict[str, float]:
        return {"x": self.x, "y": self.y, "heading": self.heading}

    def __str__(self) -> str:
        return f"(x={self.x:.3f} m, y={self.y:.3f} m, heading={math.degrees(self.heading):.2f} deg)"


def _require(point: object, frame: type, where: str) -> None:
    if not isinstance(point, frame):
        raise FrameError(f"{where}: expected a {frame.__name__}, got {point!r}")


def rover_to_site(point: RoverPoint, pose: Pose) -> SitePoint:
    """A point given in the rover frame at `pose`, in the site frame."""
    _require(point, RoverPoint, "rover_to_site")
    c, s = math.cos(pose.heading), math.sin(pose.heading)
    return SitePoint(pose.x + c * point.x - s * point.y, pose.y + s * point.x + c * point.y)


def site_to_rover(point: SitePoint, pose: Pose) -> RoverPoint:
    """A site-frame point in the rover frame at `pose`."""
    _require(point, SitePoint, "site_to_rover")
    dx, dy = point.x - pose.x, point.y - pose.y
    c, s = math.cos(pose.heading), math.sin(pose.heading)
    return RoverPoint(c * dx + s * dy, -s * dx + c * dy)


def pointing_error_rad(pose: Pose, goal: SitePoint, end: str = "front") -> float:
    """Signed angle between the rover's front (or rear) axis and the ray to the site-frame goal (rad)."""
    _require(goal, SitePoint, "pointing_error_rad")
    bearing = math.atan2(goal.y - pose.y, goal.x - pose.x)
    axis = pose.heading if end == "front" else pose.heading + math.pi
    return wrap_angle(bearing - axis)
