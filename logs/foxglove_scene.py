"""The rover's scene as Foxglove SDK messages, built from what the ground already has (pure, no I/O).

Shared by the live relay (`vstb foxglove`, logs/foxglove_live.py) so that what a conductor sees live is
built by one piece of code. Inputs are the zenoh payloads as dicts (DESIGN.md): `vstb/telemetry` (the
estimate, goal, active command, wheels, steer), `vstb/sim/truth` (truth pose and umbilical anchor) and
`vstb/events`.

Frames (as in the MCAP, logs/schemas.py): `world` (z up, for Foxglove's 3D panel) -> `site` (x north,
y east, z down: a half turn about x) -> `rover_estimate` and `rover_truth` (RNAV: x forward, y right,
z down). Every timestamp is testbed (sim) time, ns from the testbed's time 0: the conductor's timeline.

The scene (`SceneUpdate`, frame `site` unless said):
- `rover`: the chassis box (geometry.ROVER_FOOTPRINT_M) and six wheels (geometry.WHEEL_POSITION_M,
  WHEEL_RADIUS_M) at their measured steer angles, in `rover_estimate`, frame-locked;
- `goal`: a marker at the model's goal; `waydisc`: a flat disc of the active command's `waydisc_m`
  around it; `goal_line`: through the goal, square to the line from where the active command started
  to the goal (the line an ARC_UNTIL(_TO) with `goal_line` stops on, firmware_model/arcs.py);
- `umbilical`: a line from the anchor to the rover (truth pose when the emulator publishes one).
Entities that do not apply now (no goal, no waydisc, no truth) are deleted in the same update.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

from foxglove.messages import (
    Color,
    CubePrimitive,
    CylinderPrimitive,
    FrameTransform,
    FrameTransforms,
    LinePrimitive,
    LinePrimitiveLineType,
    Log,
    LogLevel,
    Point3,
    Pose,
    PoseInFrame,
    Quaternion,
    SceneEntity,
    SceneEntityDeletion,
    SceneEntityDeletionType,
    SceneUpdate,
    Timestamp,
    Vector3,
)

from firmware_model import geometry
from logs import schemas

SITE_FRAME = schemas.SITE_FRAME
WORLD_FRAME = schemas.WORLD_FRAME
ESTIMATE_FRAME = schemas.ESTIMATE_FRAME
TRUTH_FRAME = schemas.TRUTH_FRAME

ENTITY_IDS = ("rover", "goal", "waydisc", "goal_line", "umbilical")

# Display-only sizes: how the markers look, not facts about the rover (those come from geometry).
WHEEL_WIDTH_DISPLAY_M = 0.4
CHASSIS_HEIGHT_DISPLAY_M = 0.3
CHASSIS_CLEARANCE_DISPLAY_M = 0.6
GOAL_MARKER_DISPLAY_M = 0.2
GOAL_LINE_HALF_LENGTH_DISPLAY_M = 3.0
LINE_THICKNESS_DISPLAY_M = 0.04
DISC_THICKNESS_DISPLAY_M = 0.01

_CHASSIS = Color(r=0.75, g=0.75, b=0.78, a=0.9)
_WHEEL = Color(r=0.15, g=0.15, b=0.15, a=1.0)
_GOAL = Color(r=0.1, g=0.8, b=0.2, a=1.0)
_WAYDISC = Color(r=0.1, g=0.8, b=0.2, a=0.25)
_GOAL_LINE = Color(r=1.0, g=0.6, b=0.0, a=1.0)
_UMBILICAL = Color(r=1.0, g=0.9, b=0.1, a=1.0)
_UMBILICAL_TAUT = Color(r=1.0, g=0.1, b=0.1, a=1.0)

LOG_LEVELS = {0: LogLevel.Unknown, 1: LogLevel.Debug, 2: LogLevel.Info, 3: LogLevel.Warning,
              4: LogLevel.Error, 5: LogLevel.Fatal}


def sim_ns(time_s: float) -> int:
    """Testbed time (s) as integer ns, the log time of every message built here."""
    return max(0, round(time_s * 1e9))


def timestamp(time_s: float) -> Timestamp:
    ns = sim_ns(time_s)
    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _quat(roll_rad: float = 0.0, pitch_rad: float = 0.0, yaw_rad: float = 0.0) -> Quaternion:
    return Quaternion(**schemas.quaternion(roll_rad, pitch_rad, yaw_rad))


def _pose(x_m: float, y_m: float, z_m: float = 0.0, *, roll_rad: float = 0.0, pitch_rad: float = 0.0,
          yaw_rad: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x_m, y=y_m, z=z_m), orientation=_quat(roll_rad, pitch_rad, yaw_rad))


@dataclass(frozen=True)
class RoverPose:
    """A pose in the site frame (m, rad) at testbed time `time_s`."""

    time_s: float
    x_m: float
    y_m: float
    heading_rad: float
    z_m: float = 0.0
    roll_rad: float = 0.0
    pitch_rad: float = 0.0


def estimate_pose(telemetry: dict) -> RoverPose | None:
    """The estimate of a `vstb/telemetry` payload, or None when it has none or it is not numbers."""
    pose = telemetry.get("pose")
    try:
        return RoverPose(float(telemetry["time_s"]), float(pose["x"]), float(pose["y"]),
                         float(pose["heading"]))
    except (KeyError, TypeError, ValueError):
        return None


def truth_pose(truth: dict) -> RoverPose | None:
    """The pose of a `vstb/sim/truth` payload, or None when it is not one."""
    try:
        return RoverPose(float(truth["time_s"]), float(truth["x"]), float(truth["y"]),
                         float(truth["heading"]), z_m=float(truth.get("z", 0.0)),
                         roll_rad=float(truth.get("roll", 0.0)), pitch_rad=float(truth.get("pitch", 0.0)))
    except (KeyError, TypeError, ValueError):
        return None


def pose_in_frame(pose: RoverPose) -> PoseInFrame:
    """foxglove.PoseInFrame of a rover pose in the site frame."""
    return PoseInFrame(timestamp=timestamp(pose.time_s), frame_id=SITE_FRAME,
                       pose=_pose(pose.x_m, pose.y_m, pose.z_m, roll_rad=pose.roll_rad,
                                  pitch_rad=pose.pitch_rad, yaw_rad=pose.heading_rad))


def world_to_site(time_s: float) -> FrameTransform:
    """The z-up world -> z-down site transform (a half turn about x)."""
    return FrameTransform(timestamp=timestamp(time_s), parent_frame_id=WORLD_FRAME, child_frame_id=SITE_FRAME,
                          translation=Vector3(x=0.0, y=0.0, z=0.0),
                          rotation=Quaternion(x=1.0, y=0.0, z=0.0, w=0.0))


def rover_transform(pose: RoverPose, child: str) -> FrameTransform:
    """site -> `child` (rover_estimate or rover_truth)."""
    return FrameTransform(timestamp=timestamp(pose.time_s), parent_frame_id=SITE_FRAME, child_frame_id=child,
                          translation=Vector3(x=pose.x_m, y=pose.y_m, z=pose.z_m),
                          rotation=_quat(pose.roll_rad, pose.pitch_rad, pose.heading_rad))


def transforms(pose: RoverPose, child: str) -> FrameTransforms:
    """/tf: world -> site and site -> the rover frame, at the pose's time (so a late joiner has both)."""
    return FrameTransforms(transforms=[world_to_site(pose.time_s), rover_transform(pose, child)])


def _steer_angles(telemetry: dict) -> dict[str, float]:
    """Measured steer angle (rad) per steered corner from telemetry `steer`; missing ones are 0."""
    out: dict[str, float] = {}
    for item in telemetry.get("steer") or ():
        try:
            out[str(item["name"])] = float(item["angle_rad"])
        except (KeyError, TypeError, ValueError):
            continue
    return out


def rover_entity(time_s: float, steer_rad: dict[str, float]) -> SceneEntity:
    """The rover model in its estimate frame: chassis box and wheels (steered ones at `steer_rad`)."""
    x_min, x_max, y_min, y_max = geometry.ROVER_FOOTPRINT_M
    r = geometry.WHEEL_RADIUS_M
    chassis_z = -(CHASSIS_CLEARANCE_DISPLAY_M + CHASSIS_HEIGHT_DISPLAY_M / 2)  # z is down: above the ground
    chassis = CubePrimitive(
        pose=_pose((x_min + x_max) / 2, (y_min + y_max) / 2, chassis_z),
        size=Vector3(x=x_max - x_min - 2 * r, y=y_max - y_min - 2 * r - WHEEL_WIDTH_DISPLAY_M,
                     z=CHASSIS_HEIGHT_DISPLAY_M),
        color=_CHASSIS)
    wheels = [
        CylinderPrimitive(  # a cylinder's axis is its z: a quarter roll lays it along the axle (y)
            pose=_pose(x, y, -r, roll_rad=math.pi / 2, yaw_rad=steer_rad.get(name, 0.0)),
            size=Vector3(x=2 * r, y=2 * r, z=WHEEL_WIDTH_DISPLAY_M), bottom_scale=1.0, top_scale=1.0,
            color=_WHEEL)
        for name, (x, y) in geometry.WHEEL_POSITION_M.items()
    ]
    return SceneEntity(timestamp=timestamp(time_s), frame_id=ESTIMATE_FRAME, id="rover", frame_locked=True,
                       cubes=[chassis], cylinders=wheels)


def _flat_disc(entity_id: str, time_s: float, x_m: float, y_m: float, diameter_m: float,
               color: Color) -> SceneEntity:
    disc = CylinderPrimitive(pose=_pose(x_m, y_m), size=Vector3(x=diameter_m, y=diameter_m,
                                                                 z=DISC_THICKNESS_DISPLAY_M),
                             bottom_scale=1.0, top_scale=1.0, color=color)
    return SceneEntity(timestamp=timestamp(time_s), frame_id=SITE_FRAME, id=entity_id, cylinders=[disc])


def _line(entity_id: str, time_s: float, a: tuple[float, float], b: tuple[float, float],
          color: Color) -> SceneEntity:
    line = LinePrimitive(type=LinePrimitiveLineType.LineStrip, pose=_pose(0.0, 0.0),
                         thickness=LINE_THICKNESS_DISPLAY_M, scale_invariant=False,
                         points=[Point3(x=a[0], y=a[1], z=0.0), Point3(x=b[0], y=b[1], z=0.0)], color=color)
    return SceneEntity(timestamp=timestamp(time_s), frame_id=SITE_FRAME, id=entity_id, lines=[line])


Point2D = tuple[float, float]


def goal_line_points(origin: Point2D, goal: Point2D, half_length_m: float = GOAL_LINE_HALF_LENGTH_DISPLAY_M,
                     ) -> tuple[Point2D, Point2D] | None:
    """The ends of the goal line: through `goal`, square to origin -> goal (None when both are one)."""
    dx, dy = goal[0] - origin[0], goal[1] - origin[1]
    length = math.hypot(dx, dy)
    if length == 0.0:
        return None
    px, py = -dy / length * half_length_m, dx / length * half_length_m
    return (goal[0] - px, goal[1] - py), (goal[0] + px, goal[1] + py)


class SceneState:
    """What the scene remembers between payloads: the latest truth (anchor, pose) and where the
    active command started (the goal line's origin). Not thread-safe: the caller serialises."""

    def __init__(self) -> None:
        self.truth: RoverPose | None = None
        self.anchor: tuple[float, float] | None = None
        self.taut = False
        self._command_id: int | None = None
        self._command_origin: tuple[float, float] | None = None
        self.shown: tuple[str, ...] = ()
        """The entity ids of the last update (the rest were deleted in it)."""

    def on_truth(self, truth: dict) -> RoverPose | None:
        pose = truth_pose(truth)
        if pose is not None:
            self.truth = pose
        anchor = truth.get("anchor")
        if isinstance(anchor, list | tuple) and len(anchor) == 2:
            with contextlib.suppress(TypeError, ValueError):
                self.anchor = (float(anchor[0]), float(anchor[1]))
        return pose

    def update(self, telemetry: dict) -> SceneUpdate | None:
        """The SceneUpdate for one `vstb/telemetry` payload (None when it carries no pose)."""
        pose = estimate_pose(telemetry)
        if pose is None:
            return None
        t = pose.time_s
        umbilical = telemetry.get("umbilical")
        self.taut = bool(umbilical.get("taut")) if isinstance(umbilical, dict) else False
        active = telemetry.get("active") if isinstance(telemetry.get("active"), dict) else None
        args = active.get("args") if active is not None and isinstance(active.get("args"), dict) else {}
        command_id = active.get("id") if active is not None else None
        if command_id != self._command_id:  # a new command: it started here
            self._command_id = command_id
            self._command_origin = (pose.x_m, pose.y_m) if command_id is not None else None
        entities = {"rover": rover_entity(t, _steer_angles(telemetry))}
        goal = _goal(telemetry.get("goal"))
        if goal is not None:
            entities["goal"] = _flat_disc("goal", t, goal[0], goal[1], GOAL_MARKER_DISPLAY_M, _GOAL)
            waydisc = _positive(args.get("waydisc_m"))
            if waydisc is not None:
                entities["waydisc"] = _flat_disc("waydisc", t, goal[0], goal[1], 2 * waydisc, _WAYDISC)
            if args.get("goal_line") and self._command_origin is not None:
                ends = goal_line_points(self._command_origin, goal)
                if ends is not None:
                    entities["goal_line"] = _line("goal_line", t, ends[0], ends[1], _GOAL_LINE)
        if self.anchor is not None:
            rover = self.truth if self.truth is not None else pose
            entities["umbilical"] = _line("umbilical", t, self.anchor, (rover.x_m, rover.y_m),
                                          _UMBILICAL_TAUT if self.taut else _UMBILICAL)
        self.shown = tuple(entities)
        deletions = [SceneEntityDeletion(timestamp=timestamp(t), type=SceneEntityDeletionType.MatchingId,
                                         id=entity_id)
                     for entity_id in ENTITY_IDS if entity_id not in entities]
        return SceneUpdate(deletions=deletions, entities=list(entities.values()))


def _goal(value: object) -> tuple[float, float] | None:
    if isinstance(value, list | tuple) and len(value) == 2:
        try:
            x, y = float(value[0]), float(value[1])
        except (TypeError, ValueError):
            return None
        if math.isfinite(x) and math.isfinite(y):
            return x, y
    return None


def _positive(value: object) -> float | None:
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) and v > 0.0 else None


def event_log(event: dict) -> Log:
    """foxglove.Log of one `vstb/events` payload (level per kind as in the MCAP's /events)."""
    try:
        time_s = float(event.get("time_s") or 0.0)
    except (TypeError, ValueError):
        time_s = 0.0
    as_json = schemas.event_log(sim_ns(time_s), event)  # one home for the message text and the level
    return Log(timestamp=timestamp(time_s), level=LOG_LEVELS[as_json["level"]], message=as_json["message"],
               name=as_json["name"])


ACTUATOR_FIELDS = {
    "drive": ("angle_rad", "rate_rad_s", "rate_cmd_rad_s", "current_a"),
    "steer": ("angle_rad", "angle_cmd_rad", "rate_rad_s", "current_a"),
}
"""Per-actuator telemetry fields the wheel and steer plots carry (see DESIGN.md vstb/telemetry)."""
ACTUATOR_NAMES = {"drive": geometry.WHEELS, "steer": geometry.STEERED}


def actuator_schema(kind: str) -> dict:
    """JSON schema of the /rover/drive or /rover/steer plot message: `time_s`, then per field an object
    keyed by wheel (or corner) name. Built from geometry's names, so a Plot path is e.g.
    `/rover/drive.rate_rad_s.LF`."""
    names = ACTUATOR_NAMES[kind]
    per_name = {"type": "object", "properties": {n: {"type": ["number", "null"]} for n in names}}
    return {"title": f"vstb.{kind.capitalize()}Plot", "type": "object",
            "properties": {"time_s": {"type": "number"}, **{f: per_name for f in ACTUATOR_FIELDS[kind]}}}


def actuator_plot(kind: str, telemetry: dict) -> dict | None:
    """The /rover/drive or /rover/steer message of one telemetry payload (None when it has no such list)."""
    items = telemetry.get(kind)
    if not isinstance(items, list):
        return None
    by_name = {str(i.get("name")): i for i in items if isinstance(i, dict)}
    out: dict = {"time_s": telemetry.get("time_s")}
    for field in ACTUATOR_FIELDS[kind]:
        out[field] = {n: _number_or_none(by_name.get(n, {}).get(field)) for n in ACTUATOR_NAMES[kind]}
    return out


def _number_or_none(value: object) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return None
    return float(value)
