"""The mobility executive: command queue, motion segments, termination checks, fault protection.

One `tick(sensors)` per control tick (geometry.CONTROL_TICK_S). State machine per command:
queued -> started -> (steering: corners slew, wheels wait) -> (driving) -> completed | faulted | rejected.
A fault or a panic stops all motion, latches until `reset()`, and drops the rest of the queue: a sequence
stops on the first fault. Events from `submit` (accepted/rejected) come out of the next `tick`.
The model has no I/O and no clock: time is `Sensors.time_s`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from firmware_model import arcs, geometry, kinematics
from firmware_model.commands import (
    COMMAND_SPECS,
    COMMAND_TYPES,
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
    command_args,
)
from firmware_model.estimation import PoseEstimator
from firmware_model.interface import (
    DriveStatus,
    Event,
    Obstacle,
    Sensors,
    Setpoints,
    SteerStatus,
    UmbilicalStatus,
)


@dataclass(frozen=True)
class ModelConfig:
    """Thresholds of the executive and its fault protection (SI units)."""

    tick_s: float = geometry.CONTROL_TICK_S
    steer_tolerance_rad: float = math.radians(1.0)
    """Corners count as steered when all are within this of their targets; then the wheels drive."""
    steer_timeout_s: float = 20.0
    """steer_timeout when the corners have not reached their angles in this long (10 deg/s actuators)."""
    drive_stall_s: float = 1.0
    """drive_stall when a commanded wheel turns slower than drive_stall_ratio of its command this long."""
    drive_stall_ratio: float = 0.2
    drive_current_limit_a: float = 12.0
    steer_current_limit_a: float = 6.0
    imu_stale_s: float = 0.5
    tilt_limit_rad: float = math.radians(30.0)
    can_silence_s: float = 0.5
    umbilical_margin_m: float = 0.0
    """umbilical_limit when paid_out >= length - margin (or the cable reports taut) while moving."""
    arrive_tolerance_m: float = 0.002
    heading_tolerance_rad: float = math.radians(0.05)
    arc_to_replan_min_m: float = 0.1
    """ARC_TO re-plans its arc from the estimate each tick while more than this remains (m)..."""
    arc_to_replan_clearance_m: float = 1.0
    """...and while the goal is farther than this beyond the waydisc (m): close to the goal the ARC_TO
    solution is ill-conditioned (its heading change swings with centimetres of position), and a
    steer that jumps while driving binds the wheels (seen as drive_stall on the physics plant)."""
    pointing_swing_min_rad: float = math.radians(0.5)
    """ARC_TO's early stop on the goal bearing crossing the axis applies only to plans that turn at least
    this much: a nearly straight plan already points, and estimator noise would 'cross' at once."""
    decel_m_s2: float = 0.05
    """Planned deceleration into a stop (m/s^2), below the drives' capability so stops land on target."""
    turn_decel_rad_s2: float = 0.03
    min_speed_m_s: float = 0.002
    min_turn_rate_rad_s: float = 0.002
    go_to_step_m: float = 1.0
    go_to_max_steps: int = 40
    start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Initial site pose (x m, y m, heading rad)."""

    def __post_init__(self) -> None:
        for name in ("tick_s", "steer_tolerance_rad", "steer_timeout_s", "drive_stall_s", "drive_stall_ratio",
                     "drive_current_limit_a", "steer_current_limit_a", "imu_stale_s", "tilt_limit_rad",
                     "can_silence_s", "arrive_tolerance_m", "heading_tolerance_rad", "decel_m_s2",
                     "turn_decel_rad_s2", "min_speed_m_s", "min_turn_rate_rad_s", "go_to_step_m"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"ModelConfig.{name} must be a positive finite number, got {value!r}")
        if self.umbilical_margin_m < 0 or not math.isfinite(self.umbilical_margin_m):
            raise ValueError(f"ModelConfig.umbilical_margin_m must be >= 0, got {self.umbilical_margin_m!r}")
        if self.go_to_max_steps < 1:
            raise ValueError(f"ModelConfig.go_to_max_steps must be >= 1, got {self.go_to_max_steps!r}")
        if len(self.start_pose) != 3 or not all(math.isfinite(v) for v in self.start_pose):
            raise ValueError(f"ModelConfig.start_pose must be (x, y, heading), got {self.start_pose!r}")


@dataclass(frozen=True)
class Ack:
    """The answer to `submit`: accepted with an id, or rejected with the reason."""

    accepted: bool
    command_id: int | None
    reason: str = ""


class _StartRefused(Exception):
    """A queued command that fails its state checks when it comes to start."""


class _Fault(Exception):
    def __init__(self, reason: str, detail: dict | None = None) -> None:
        super().__init__(reason)
        self.reason = reason
        self.detail = detail or {}


@dataclass
class _Segment:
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

    def steer_targets(self) -> tuple[float, ...]:
        if self.turn:
            return kinematics.turn_in_place_steer_angles()
        return kinematics.arc_steer_angles(self.curvature_per_m)


@dataclass
class _Active:
    command_id: int
    command: Command
    segment: _Segment | None = None
    goal_site: tuple[float, float] | None = None
    line_origin_site: tuple[float, float] = (0.0, 0.0)
    disc_m: float = 0.0
    """Waydisc (or standoff, when larger) for ARC_UNTIL(_TO) and ARC_TO (m)."""
    standoff_wins: bool = False
    done_reason: str = ""
    planned_stop_m: float | None = None
    """Odometer reading (m) at which the last plan stops (ARC_UNTIL(_TO))."""
    planned_reason: str = ""
    steps: int = 0
    initial_distance_m: float = 0.0
    progress: float = 0.0
    last_goal_y_m: float | None = None
    """ARC_TO: the goal's lateral offset (rover frame, m) at the previous tick, to detect pointing."""


_NO_MOTION_REASON = {
    "already_pointing": "pointing",
    "moving_away": "closest_approach",
    "inside_waydisc": "waydisc",
    "goal_line_crossed": "goal_line",
    "zero_distance": "complete",
}
"""How a re-plan's no-motion reason reads once the rover is already moving."""


class MobilityModel:
    """The mobility flight software: submit commands, tick with sensors, get setpoints and events."""

    def __init__(self, config: ModelConfig | None = None) -> None:
        self.config = config or ModelConfig()
        x, y, h = self.config.start_pose
        self._est = PoseEstimator(x_m=x, y_m=y, heading_rad=h)
        self._time_s = 0.0
        self._first_tick_s: float | None = None
        self._next_id = 1
        self._queue: list[tuple[int, Command]] = []
        self._active: _Active | None = None
        self._pending: list[Event] = []
        self._goal: tuple[float, float] | None = None
        self._guarded = False
        self._vo = False
        self._estop = False
        self._faults: list[str] = []
        self._hazards: tuple[Obstacle, ...] = ()
        self._umbilical: UmbilicalStatus | None = None
        self._heard_drive: list[float | None] = [None] * len(geometry.WHEELS)
        self._heard_steer: list[float | None] = [None] * len(geometry.STEERED)
        self._stall_s = [0.0] * len(geometry.WHEELS)
        self._last_rates: tuple[float, ...] = (0.0,) * len(geometry.WHEELS)
        self._last_steer_target: tuple[float, ...] = (0.0,) * len(geometry.STEERED)

    # ------------------------------------------------------------------ public API

    def submit(self, command: Command) -> Ack:
        """Validate a parsed command against the rover's state and queue it; nothing moves until `tick`."""
        if not isinstance(command, tuple(COMMAND_TYPES.values())):
            return self._reject(None, f"not a command: {command!r} (use parse_command)")
        reason = self._state_refusal(command, projected=True)
        if reason:
            return self._reject(command, reason)
        command_id = self._next_id
        self._next_id += 1
        self._queue.append((command_id, command))
        self._pending.append(Event("accepted", self._time_s, command_id, command.name,
                                   detail={"args": command_args(command)}))
        return Ack(True, command_id, "")

    def tick(self, sensors: Sensors) -> tuple[Setpoints, list[Event]]:
        """Advance one control tick: estimate, check faults, run the active command, return setpoints."""
        sensors = _sanitized(sensors)
        self._time_s = sensors.time_s
        if self._first_tick_s is None:
            self._first_tick_s = sensors.time_s
        events, self._pending = self._pending, []
        for fix in self._est.update(sensors, apply_vo=self._vo):
            events.append(Event("vo_fix", self._time_s, detail={
                "x": fix.x_m, "y": fix.y_m, "heading": fix.heading_rad, "fix_time_s": fix.time_s}))
        self._note_heard(sensors)
        self._hazards = sensors.hazards
        self._umbilical = sensors.umbilical
        if self._estop or self._faults:
            return self._stopped(), events
        try:
            if self._active is not None and self._active.segment is not None:
                self._check_faults(sensors)
            wheels = self._run(events)
            return self._setpoints(wheels), events
        except _Fault as fault:
            events.extend(self._latch_fault(fault.reason, fault.detail))
            return self._stopped(), events

    def panic(self, source: str) -> list[Event]:
        """Panic stop from anyone: latch ESTOP, fault the active command ("panic stop"), drop the queue."""
        events = [Event("panic", self._time_s, reason="panic stop", detail={"source": str(source)})]
        if not self._estop:
            self._estop = True
            events.extend(self._stop_sequence("panic stop", {"source": str(source)}))
        self._last_rates = (0.0,) * len(geometry.WHEELS)
        return events

    def abort(self, reason: str, detail: dict | None = None, estop: bool = False) -> list[Event]:
        """A fault found outside the model (e.g. the gateway hears no testbed): latch `reason` as a fault,
        fault the active command with it and drop the queue; with `estop`, also latch the panic stop."""
        if estop:
            self._estop = True
        return self._latch_fault(str(reason), dict(detail or {}))

    def reset(self) -> list[Event]:
        """Clear the panic latch and every latched fault; the queue stays empty until new commands."""
        cleared = {"estop": self._estop, "faults": list(self._faults)}
        self._estop = False
        self._faults = []
        self._stall_s = [0.0] * len(geometry.WHEELS)
        return [Event("reset", self._time_s, reason="reset", detail=cleared)]

    def telemetry(self) -> dict:
        """The model's state as a JSON-ready dict (site frame, m, rad, deg for wear)."""
        active = None
        if self._active is not None:
            a = self._active
            active = {"id": a.command_id, "command": a.command.name, "args": command_args(a.command),
                      "progress": round(min(1.0, max(0.0, a.progress)), 6)}
        return {
            "time_s": self._time_s,
            "pose": self._pose_dict(),
            "goal": None if self._goal is None else [self._goal[0], self._goal[1]],
            "wear": {"wheel_deg": self._est.wear.wheel_deg, "steer_deg": self._est.wear.steer_deg},
            "mode": {"guarded": self._guarded, "vo": self._vo},
            "faults": list(self._faults),
            "estop": self._estop,
            "active": active,
            "queue": [{"id": i, "command": c.name, "args": command_args(c)} for i, c in self._queue],
            "odometer_m": self._est.odometer_m,
            "tilt": {"roll": self._est.roll_rad, "pitch": self._est.pitch_rad},
        }

    # ------------------------------------------------------------------ validation

    def _reject(self, command: Command | None, reason: str) -> Ack:
        name = None if command is None else command.name
        self._pending.append(Event("rejected", self._time_s, None, name, reason=reason))
        return Ack(False, None, reason)

    def _projected(self) -> tuple[tuple[float, float] | None, bool, bool]:
        """Goal and GUARDED state once everything already queued has run."""
        goal, guarded = self._goal, self._guarded
        pending = ([self._active.command] if self._active else []) + [c for _, c in self._queue]
        moves_first = any(COMMAND_SPECS[c.name].moves for c in pending)
        for c in pending:
            if isinstance(c, NavGoal):
                goal = (c.x_m, c.y_m)
            elif isinstance(c, Guarded):
                guarded = c.enable
        return goal, guarded, moves_first

    def _state_refusal(self, command: Command, projected: bool) -> str:
        """Why the rover's state refuses this command now ('' when it does not)."""
        if self._estop:
            return "panic stop latched: reset first"
        if self._faults:
            return f"faulted ({', '.join(self._faults)}): reset first"
        if projected:
            goal, guarded, moved = self._projected()
        else:
            goal, guarded, moved = self._goal, self._guarded, False
        needs_goal = isinstance(command, ArcUntil | ArcTo | ArcUntilTo) or (
            isinstance(command, TurnTo) and command.heading_rad is None and command.goal is None)
        if needs_goal and goal is None:
            return f"{command.name}: no navigation goal (send NAV_GOAL first)"
        if moved or not COMMAND_SPECS[command.name].moves:
            return ""  # the path depends on where earlier commands leave the rover: checked at start
        try:
            path, turning = self._preview(command, goal)
        except _StartRefused as refusal:
            return str(refusal)
        return self._path_refusal(command.name, path, turning, guarded)

    def _path_refusal(self, name: str, path: list[tuple[float, float, float]], turning: bool,
                      guarded: bool) -> str:
        if guarded:
            hit = _first_hazard(path, turning, self._hazards)
            if hit is not None:
                return (f"{name}: GUARDED: obstacle at ({hit.x_m:.2f}, {hit.y_m:.2f}) m radius "
                        f"{hit.radius_m:.2f} m in the swept path")
        if self._umbilical is not None and path:
            slack = self._umbilical.length_m - self._umbilical.paid_out_m - self.config.umbilical_margin_m
            reach = max(math.hypot(x, y) for x, y, _ in path)
            if reach > 0.0 and reach > slack + 1e-9:  # a turn in place never pays out more cable
                return (f"{name}: path reaches {reach:.2f} m from the start but the umbilical has only "
                        f"{max(slack, 0.0):.2f} m of slack")
        return ""

    def _goal_rover(self, goal: tuple[float, float]) -> tuple[float, float]:
        return self._est.to_rover(goal[0], goal[1])

    def _preview(self, command: Command, goal: tuple[float, float] | None
                 ) -> tuple[list[tuple[float, float, float]], bool]:
        """The command's planned path from the current estimate, rover frame: (poses, is a turn in place)."""
        if isinstance(command, Arc):
            return _arc_path(command.arc_length_m, command.delta_heading_rad), False
        if isinstance(command, Turn | TurnTo):
            return [(0.0, 0.0, 0.0)], True
        if isinstance(command, GoTo):
            gx, gy = self._goal_rover(command.goal)
            return _arc_path(math.hypot(gx, gy), 0.0, math.atan2(gy, gx)), True
        assert goal is not None
        g = self._goal_rover(goal)
        if isinstance(command, ArcTo):
            plan = arcs.arc_to(g, command.arc_length_m, command.waydisc_m)
            _refuse_plan(plan)
            if plan.arc_length == 0.0:
                return [(0.0, 0.0, 0.0)], plan.delta_heading != 0.0
            return _arc_path(plan.arc_length, plan.delta_heading), False
        if isinstance(command, ArcUntil | ArcUntilTo):
            disc, _ = _until_disc(command)
            stop = arcs.arc_until_to(g, command.arc_length_m, command.delta_heading_rad, disc,
                                     command.goal_line, getattr(command, "deadband_rad", 0.0),
                                     pointing=isinstance(command, ArcUntilTo))
            return _arc_path(stop.fraction * command.arc_length_m,
                             stop.fraction * command.delta_heading_rad), False
        return [], False

    # ------------------------------------------------------------------ the command runner

    def _run(self, events: list[Event]) -> kinematics.WheelCommand | None:
        """Run commands until one needs the actuators this tick (or the queue is empty)."""
        while True:
            if self._active is None:
                if not self._queue:
                    return None
                command_id, command = self._queue.pop(0)
                self._active = _Active(command_id, command)
                events.append(Event("started", self._time_s, command_id, command.name,
                                    detail={"args": command_args(command)}))
                refusal = self._state_refusal(command, projected=False)
                if not refusal:
                    try:
                        self._start(self._active, events)
                    except _StartRefused as exc:
                        refusal = str(exc)
                if refusal:
                    events.extend(self._refuse_start(refusal))
                    return None
            active = self._active
            if active.done_reason:
                events.append(self._completed(active))
                continue
            wheels = self._step(active)
            if wheels is not None:
                return wheels
            events.append(self._completed(active))

    def _completed(self, active: _Active) -> Event:
        self._active = None
        active.progress = 1.0
        return Event("completed", self._time_s, active.command_id, active.command.name,
                     reason=active.done_reason, detail={"pose": self._pose_dict()})

    def _refuse_start(self, reason: str) -> list[Event]:
        a = self._active
        assert a is not None
        self._active = None
        dropped = [i for i, _ in self._queue]
        self._queue.clear()
        return [Event("rejected", self._time_s, a.command_id, a.command.name, reason=reason,
                      detail={"dropped": dropped})]

    def _new_arc(self, length_m: float, delta_heading_rad: float) -> _Segment:
        return _Segment(turn=False, curvature_per_m=delta_heading_rad / length_m, length_m=length_m,
                        start_odometer_m=self._est.odometer_m, started_s=self._time_s)

    def _new_turn(self, delta_rad: float) -> _Segment:
        return _Segment(turn=True, target_heading_rad=self._est.heading_rad + delta_rad,
                        total_turn_rad=delta_rad, started_s=self._time_s)

    def _start(self, a: _Active, events: list[Event]) -> None:
        """Set up the active command's first segment, or finish it at once (done_reason)."""
        c = a.command
        self._stall_s = [0.0] * len(geometry.WHEELS)
        if isinstance(c, NavGoal):
            self._goal = (c.x_m, c.y_m)
            a.done_reason = "goal_set"
        elif isinstance(c, Guarded | Vo):
            if isinstance(c, Guarded):
                self._guarded = c.enable
            else:
                self._vo = c.enable
            events.append(Event("mode", self._time_s, a.command_id, c.name, reason=c.name.lower(),
                                detail={"guarded": self._guarded, "vo": self._vo}))
            a.done_reason = "mode_set"
        elif isinstance(c, Arc):
            if c.arc_length_m == 0.0:
                a.done_reason = "distance"
            else:
                a.segment = self._new_arc(c.arc_length_m, c.delta_heading_rad)
        elif isinstance(c, Turn):
            if c.delta_heading_rad == 0.0:
                a.done_reason = "heading_reached"
            else:
                a.segment = self._new_turn(c.delta_heading_rad)
        elif isinstance(c, TurnTo):
            delta = self._turn_to_delta(c)
            if abs(delta) <= c.deadband_rad:
                a.done_reason = "within_deadband"
            else:
                a.segment = self._new_turn(delta)
        elif isinstance(c, ArcTo):
            assert self._goal is not None
            a.goal_site = self._goal
            a.disc_m = c.waydisc_m
            plan = arcs.arc_to(self._goal_rover(self._goal), c.arc_length_m, c.waydisc_m)
            _refuse_plan(plan)
            if plan.reason == "inside_waydisc":
                a.done_reason = "inside_waydisc"
            elif plan.arc_length == 0.0:
                a.segment = self._new_turn(plan.delta_heading)
                a.planned_reason = "pointing"
                if plan.delta_heading == 0.0:
                    a.done_reason = "pointing"
            else:
                a.segment = self._new_arc(plan.arc_length, plan.delta_heading)
                a.planned_reason = plan.reason
        elif isinstance(c, ArcUntil | ArcUntilTo):
            assert self._goal is not None
            a.goal_site = self._goal
            a.line_origin_site = (self._est.x_m, self._est.y_m)
            a.disc_m, a.standoff_wins = _until_disc(c)
            stop = arcs.arc_until_to(self._goal_rover(self._goal), c.arc_length_m, c.delta_heading_rad,
                                     a.disc_m, c.goal_line, getattr(c, "deadband_rad", 0.0),
                                     pointing=isinstance(c, ArcUntilTo))
            if stop.fraction == 0.0:
                a.done_reason = self._disc_reason(a, stop.reason)
            else:
                a.segment = self._new_arc(c.arc_length_m, c.delta_heading_rad)
                a.planned_stop_m = self._est.odometer_m + stop.fraction * c.arc_length_m
                a.planned_reason = stop.reason
        elif isinstance(c, GoTo):
            a.goal_site = c.goal
            a.initial_distance_m = max(self._distance_to(c.goal), 1e-9)
            if self._distance_to(c.goal) <= c.tolerance_m:
                a.done_reason = "within_tolerance"

    def _disc_reason(self, a: _Active, reason: str) -> str:
        if a.standoff_wins and reason in ("inside_waydisc", "waydisc"):
            return "inside_standoff" if reason == "inside_waydisc" else "standoff"
        return reason

    def _turn_to_delta(self, c: TurnTo) -> float:
        if c.heading_rad is not None:
            return geometry.wrap_angle(c.heading_rad - self._est.heading_rad)
        target = c.goal if c.goal is not None else self._goal
        assert target is not None
        gx, gy = self._goal_rover(target)
        if math.hypot(gx, gy) < 1e-6:
            raise _StartRefused(f"TURN_TO: point ({target[0]:g}, {target[1]:g}) has no direction from here")
        return math.atan2(gy, gx)

    def _distance_to(self, goal: tuple[float, float]) -> float:
        return math.hypot(goal[0] - self._est.x_m, goal[1] - self._est.y_m)

    def _step(self, a: _Active) -> kinematics.WheelCommand | None:
        """One tick of the active command: the wheel command to apply, or None once it has finished."""
        c = a.command
        if isinstance(c, GoTo):
            return self._step_go_to(a, c)
        seg = a.segment
        assert seg is not None
        if self._guarded:
            self._guard(seg, a.planned_stop_m)
        if seg.turn:
            wheels, reached = self._turn_wheels(seg)
            a.progress = 1.0 - abs(seg.target_heading_rad - self._est.heading_rad) / max(
                abs(seg.total_turn_rad), 1e-12)
            if reached:
                a.done_reason = a.planned_reason or "heading_reached"
                return None
            return wheels
        travelled = math.copysign(1.0, seg.length_m) * (self._est.odometer_m - seg.start_odometer_m)
        remaining = abs(seg.length_m) - travelled
        a.progress = travelled / abs(seg.length_m)
        if isinstance(c, ArcUntil | ArcUntilTo):
            return self._step_until(a, c, seg, travelled, remaining)
        if isinstance(c, ArcTo) and a.goal_site is not None:
            if self._arc_to_arrived(a, seg):
                return None
            self._replan_arc_to(a, seg, travelled, abs(c.arc_length_m) - travelled)
            remaining = abs(seg.length_m) - travelled
        if remaining <= self.config.arrive_tolerance_m:
            a.done_reason = a.planned_reason or "distance"
            return None
        return self._arc_wheels(seg, remaining)

    def _replan_arc_to(self, a: _Active, seg: _Segment, travelled_m: float, budget_m: float) -> None:
        """Re-plan ARC_TO's arc from the onboard estimate (the issue allows it; documented policy).

        An open-loop arc cannot see slip: on the physics plant it ended 15 deg off pointing by the rover's
        own estimate. Each tick, once steered and while more than `arc_to_replan_min_m` remains, solve
        ARC_TO again from where the estimate says the rover is, over what is left of the commanded
        distance (`budget_m`), and keep the new curvature if it can be steered. Without slip the new plan
        is the old one.
        """
        assert a.goal_site is not None
        if not seg.steered or abs(seg.length_m) - travelled_m < self.config.arc_to_replan_min_m:
            return
        goal = self._goal_rover(a.goal_site)
        if math.hypot(*goal) - a.disc_m < self.config.arc_to_replan_clearance_m:
            return
        sign = math.copysign(1.0, seg.length_m)
        plan = arcs.arc_to(goal, sign * budget_m, a.disc_m)
        if plan.arc_length == 0.0 or plan.reason not in ("pointing", "waydisc"):
            return
        curvature = plan.delta_heading / plan.arc_length
        if not kinematics.curvature_feasible(curvature):
            return
        seg.curvature_per_m = curvature
        seg.length_m = sign * (travelled_m + abs(plan.arc_length))
        a.planned_reason = plan.reason

    def _arc_to_arrived(self, a: _Active, seg: _Segment) -> bool:
        """ARC_TO checks each tick on the estimate: inside the waydisc, or front (rear) swept past the goal.

        The pointing check applies to plans that end pointing (not to waydisc plans, which may end on the
        goal). With no slip both happen at the planned end; with slip or a VO correction they end the arc
        where the rover really points at the goal or meets the waydisc, rather than where the plan said.
        """
        assert a.goal_site is not None
        gx, gy = self._goal_rover(a.goal_site)
        if a.disc_m > 0.0 and math.hypot(gx, gy) < a.disc_m - self.config.arrive_tolerance_m:
            a.done_reason = "waydisc"
            return True
        previous, a.last_goal_y_m = a.last_goal_y_m, gy
        ahead = math.copysign(1.0, seg.length_m) * gx > 0.0
        crossed = previous is not None and previous != 0.0 and (previous > 0.0) != (gy > 0.0)
        swings = abs(seg.curvature_per_m * seg.length_m) >= self.config.pointing_swing_min_rad
        if a.planned_reason == "pointing" and swings and ahead and crossed:
            a.done_reason = "pointing"
            return True
        return False

    def _step_until(self, a: _Active, c: ArcUntil | ArcUntilTo, seg: _Segment, travelled: float,
                    remaining: float) -> kinematics.WheelCommand | None:
        """Re-plan ARC_UNTIL(_TO) from the current estimate each tick and stop where the plan stops."""
        tol = self.config.arrive_tolerance_m
        sign = math.copysign(1.0, seg.length_m)
        assert a.goal_site is not None and a.planned_stop_m is not None
        planned_left = sign * (a.planned_stop_m - self._est.odometer_m)
        if planned_left <= tol:
            a.done_reason = self._disc_reason(a, a.planned_reason)
            a.progress = 1.0
            return None
        if remaining <= tol:
            a.done_reason = "complete"
            return None
        d_rem = sign * remaining
        stop = arcs.arc_until_to(self._goal_rover(a.goal_site), d_rem, seg.curvature_per_m * d_rem, a.disc_m,
                                 c.goal_line, 0.0, goal_line_origin=self._goal_rover(a.line_origin_site),
                                 pointing=isinstance(c, ArcUntilTo))
        reason = _NO_MOTION_REASON.get(stop.reason, stop.reason)
        to_go = stop.fraction * remaining
        if to_go <= tol:
            a.done_reason = self._disc_reason(a, reason)
            return None
        a.planned_stop_m = self._est.odometer_m + sign * to_go
        a.planned_reason = reason
        a.progress = travelled / (travelled + to_go)
        return self._arc_wheels(seg, to_go)

    def _step_go_to(self, a: _Active, c: GoTo) -> kinematics.WheelCommand | None:
        """GO_TO: run the current step; between steps plan the next ARC_TO-style arc (or a turn to face)."""
        a.progress = 1.0 - self._distance_to(c.goal) / a.initial_distance_m
        seg = a.segment
        if seg is not None:
            if self._guarded:
                self._guard(seg)
            if seg.turn:
                wheels, reached = self._turn_wheels(seg)
            else:
                travelled = math.copysign(1.0, seg.length_m) * (self._est.odometer_m - seg.start_odometer_m)
                remaining = abs(seg.length_m) - travelled
                reached = remaining <= self.config.arrive_tolerance_m or self._distance_to(c.goal) <= (
                    0.5 * c.tolerance_m)
                wheels = None if reached else self._arc_wheels(seg, remaining)
            if not reached:
                return wheels
            a.segment = None
        distance = self._distance_to(c.goal)
        if distance <= c.tolerance_m:
            a.done_reason = "within_tolerance"
            return None
        if a.steps >= self.config.go_to_max_steps:
            a.done_reason = "step_limit"
            return None
        a.steps += 1
        g = self._goal_rover(c.goal)
        plan = arcs.arc_to(g, min(self.config.go_to_step_m, distance), 0.5 * c.tolerance_m)
        curvature = 0.0 if plan.arc_length == 0.0 else plan.delta_heading / plan.arc_length
        if (plan.arc_length == 0.0 or abs(plan.delta_heading) > math.pi / 2
                or not kinematics.curvature_feasible(curvature)):
            a.segment = self._new_turn(math.atan2(g[1], g[0]))
        else:
            a.segment = self._new_arc(plan.arc_length, plan.delta_heading)
        path, turning = (([(0.0, 0.0, 0.0)], True) if a.segment.turn
                         else (_arc_path(plan.arc_length, plan.delta_heading), False))
        refusal = self._path_refusal(c.name, path, turning, self._guarded)
        if refusal:
            raise _Fault("hazard" if "GUARDED" in refusal else "umbilical_limit", {"why": refusal})
        return self._step_go_to(a, c)

    def _guard(self, seg: _Segment, stop_odometer_m: float | None = None) -> None:
        """GUARDED mode: stop ("hazard") when a reported obstacle lies in the rest of the swept path
        (up to the planned stop of an ARC_UNTIL(_TO), when given as an odometer reading in m)."""
        if seg.turn:
            path, turning = [(0.0, 0.0, 0.0)], True
        else:
            sign = math.copysign(1.0, seg.length_m)
            left = abs(seg.length_m) - sign * (self._est.odometer_m - seg.start_odometer_m)
            if stop_odometer_m is not None:
                left = min(left, sign * (stop_odometer_m - self._est.odometer_m))
            length = math.copysign(max(left, 0.0), seg.length_m)
            path, turning = _arc_path(length, seg.curvature_per_m * length), False
        hit = _first_hazard(path, turning, self._hazards)
        if hit is not None:
            raise _Fault("hazard", {"obstacle": {"x": hit.x_m, "y": hit.y_m, "radius": hit.radius_m}})

    # ------------------------------------------------------------------ speed profiles

    def _arc_wheels(self, seg: _Segment, to_go_m: float) -> kinematics.WheelCommand:
        cfg = self.config
        v_max = kinematics.max_arc_speed(seg.curvature_per_m)
        speed = max(min(v_max, math.sqrt(2.0 * cfg.decel_m_s2 * to_go_m)), cfg.min_speed_m_s)
        speed = min(speed, to_go_m / cfg.tick_s)
        return kinematics.arc_wheel_command(seg.curvature_per_m, math.copysign(speed, seg.length_m))

    def _turn_wheels(self, seg: _Segment) -> tuple[kinematics.WheelCommand | None, bool]:
        """Closed-loop turn in place on the IMU heading; (wheels, reached)."""
        cfg = self.config
        left = seg.target_heading_rad - self._est.heading_rad
        if abs(left) <= cfg.heading_tolerance_rad or left * seg.total_turn_rad < 0.0:
            return None, True
        rate = max(min(kinematics.max_turn_rate(), math.sqrt(2.0 * cfg.turn_decel_rad_s2 * abs(left))),
                   cfg.min_turn_rate_rad_s)
        rate = min(rate, abs(left) / cfg.tick_s)
        return kinematics.turn_in_place_wheel_command(math.copysign(rate, left)), False

    # ------------------------------------------------------------------ setpoints

    def _setpoints(self, wheels: kinematics.WheelCommand | None) -> Setpoints:
        """Steer before drive: wheels wait at zero until every corner is within tolerance of its target."""
        if wheels is None or self._active is None or self._active.segment is None:
            self._last_rates = (0.0,) * len(geometry.WHEELS)
            return Setpoints(steer_angle_rad=self._last_steer_target)
        seg = self._active.segment
        self._last_steer_target = wheels.steer_rad
        if not seg.steered:
            measured = self._est.steer_angles
            reached = all(m is not None and abs(m - t) <= self.config.steer_tolerance_rad
                          for m, t in zip(measured, wheels.steer_rad, strict=True))
            if reached:
                seg.steered = True
                self._stall_s = [0.0] * len(geometry.WHEELS)
            elif self._time_s - seg.started_s > self.config.steer_timeout_s:
                late = [n for n, m, t in zip(geometry.STEERED, measured, wheels.steer_rad, strict=True)
                        if m is None or abs(m - t) > self.config.steer_tolerance_rad]
                raise _Fault("steer_timeout", {"corners": late, "limit_s": self.config.steer_timeout_s})
            else:
                self._last_rates = (0.0,) * len(geometry.WHEELS)
                return Setpoints(drive_rate_rad_s=self._last_rates, drive_enable=(True,) * 6,
                                 steer_angle_rad=wheels.steer_rad, steer_enable=(True,) * 4)
        self._last_rates = wheels.drive_rate_rad_s
        return Setpoints(drive_rate_rad_s=wheels.drive_rate_rad_s, drive_enable=(True,) * 6,
                         steer_angle_rad=wheels.steer_rad, steer_enable=(True,) * 4)

    def _stopped(self) -> Setpoints:
        self._last_rates = (0.0,) * len(geometry.WHEELS)
        return Setpoints(steer_angle_rad=self._last_steer_target, estop=self._estop)

    # ------------------------------------------------------------------ fault protection

    def _note_heard(self, sensors: Sensors) -> None:
        for i, status in enumerate(sensors.drive):
            if status is not None:
                self._heard_drive[i] = sensors.time_s
        for i, status in enumerate(sensors.steer):
            if status is not None:
                self._heard_steer[i] = sensors.time_s

    def _check_faults(self, sensors: Sensors) -> None:
        """Raise _Fault for the first fault condition found while a motion is active."""
        cfg = self.config
        t = sensors.time_s
        since_start = self._first_tick_s if self._first_tick_s is not None else t
        nodes = [(f"DRIVE_{n}", h) for n, h in zip(geometry.WHEELS, self._heard_drive, strict=True)]
        nodes += [(f"STEER_{n}", h) for n, h in zip(geometry.STEERED, self._heard_steer, strict=True)]
        for name, heard in nodes:
            last = heard if heard is not None else since_start
            if t - last > cfg.can_silence_s:
                raise _Fault("can_silence", {"node": name, "silent_s": t - last})
        for name, status in zip(geometry.WHEELS, sensors.drive, strict=True):
            if status is None:
                continue
            if "stall" in status.faults:
                raise _Fault("drive_stall", {"wheel": name, "faults": sorted(status.faults)})
            if "overcurrent" in status.faults or abs(status.current_a) > cfg.drive_current_limit_a:
                raise _Fault("drive_overcurrent", {"wheel": name, "current_a": status.current_a,
                                                   "limit_a": cfg.drive_current_limit_a})
        for name, status in zip(geometry.STEERED, sensors.steer, strict=True):
            if status is None:
                continue
            if "stall" in status.faults:
                raise _Fault("steer_stall", {"corner": name, "faults": sorted(status.faults)})
            if "overcurrent" in status.faults or abs(status.current_a) > cfg.steer_current_limit_a:
                raise _Fault("steer_overcurrent", {"corner": name, "current_a": status.current_a,
                                                   "limit_a": cfg.steer_current_limit_a})
        for i, name in enumerate(geometry.WHEELS):
            commanded = self._last_rates[i]
            measured = self._est.wheel_rate_rad_s[i]
            if abs(commanded) >= 0.25 * geometry.TOP_WHEEL_RATE_RAD_S and measured is not None and (
                    abs(measured) < cfg.drive_stall_ratio * abs(commanded)):
                self._stall_s[i] += cfg.tick_s
                if self._stall_s[i] >= cfg.drive_stall_s:
                    raise _Fault("drive_stall", {"wheel": name, "commanded_rad_s": commanded,
                                                 "measured_rad_s": measured})
            else:
                self._stall_s[i] = 0.0
        last_imu = self._est.last_imu_rx_s if self._est.last_imu_rx_s is not None else since_start
        if t - last_imu > cfg.imu_stale_s:
            raise _Fault("imu_stale", {"silent_s": t - last_imu, "limit_s": cfg.imu_stale_s})
        tilt = max(abs(self._est.roll_rad), abs(self._est.pitch_rad))
        if tilt > cfg.tilt_limit_rad:
            raise _Fault("tilt", {"roll_rad": self._est.roll_rad, "pitch_rad": self._est.pitch_rad,
                                  "limit_rad": cfg.tilt_limit_rad})
        u = self._umbilical
        turning = self._active is not None and self._active.segment is not None and self._active.segment.turn
        if u is not None and not turning and (u.taut or u.paid_out_m >= u.length_m - cfg.umbilical_margin_m):
            raise _Fault("umbilical_limit", {"paid_out_m": u.paid_out_m, "length_m": u.length_m,
                                             "taut": u.taut})

    def _latch_fault(self, reason: str, detail: dict) -> list[Event]:
        if reason not in self._faults:
            self._faults.append(reason)
        return self._stop_sequence(reason, detail)

    def _stop_sequence(self, reason: str, detail: dict) -> list[Event]:
        """Fault the active command (if any) and drop the queue."""
        a, self._active = self._active, None
        dropped = [i for i, _ in self._queue]
        self._queue.clear()
        self._last_rates = (0.0,) * len(geometry.WHEELS)
        detail = {**detail, "dropped": dropped, "pose": self._pose_dict()}
        if a is None:
            return [Event("faulted", self._time_s, None, None, reason=reason, detail=detail)]
        return [Event("faulted", self._time_s, a.command_id, a.command.name, reason=reason, detail=detail)]

    def _pose_dict(self) -> dict:
        return {"x": self._est.x_m, "y": self._est.y_m, "heading": geometry.wrap_angle(self._est.heading_rad)}


# ---------------------------------------------------------------------- helpers


def _refuse_plan(plan: arcs.ArcToPlan) -> None:
    if plan.reason == "no_solution":
        raise _StartRefused("ARC_TO: no arc within the heading limit points at the goal")
    if plan.arc_length != 0.0:
        curvature = plan.delta_heading / plan.arc_length
        if not kinematics.curvature_feasible(curvature):
            steer_deg = math.degrees(kinematics.max_steer_for_curvature(curvature))
            raise _StartRefused(
                f"ARC_TO: the arc to the goal (radius {plan.arc_length / plan.delta_heading:.3f} m) needs "
                f"corner steer {steer_deg:.1f} deg, beyond the "
                f"{math.degrees(geometry.STEER_LIMIT_RAD):.1f} deg limit")


def _until_disc(c: ArcUntil | ArcUntilTo) -> tuple[float, bool]:
    """The stopping disc radius (m) of ARC_UNTIL(_TO): the larger of waydisc and standoff."""
    standoff = getattr(c, "standoff_m", 0.0)
    return max(c.waydisc_m, standoff), standoff > c.waydisc_m


def _arc_path(length_m: float, delta_heading_rad: float, heading0: float = 0.0
              ) -> list[tuple[float, float, float]]:
    """Poses (rover frame) every <= 5 cm and <= 2 deg along an arc starting with heading heading0."""
    n = max(1, int(math.ceil(max(abs(length_m) / 0.05, abs(delta_heading_rad) / math.radians(2.0)))))
    c0, s0 = math.cos(heading0), math.sin(heading0)
    out = []
    for i in range(n + 1):
        x, y, h = arcs.arc_pose(length_m, delta_heading_rad, i / n)
        out.append((c0 * x - s0 * y, s0 * x + c0 * y, heading0 + h))
    return out


def _first_hazard(path: list[tuple[float, float, float]], turning: bool,
                  hazards: tuple[Obstacle, ...]) -> Obstacle | None:
    """The first obstacle that touches the rover footprint anywhere along the path (or its turn disc)."""
    x0, x1, y0, y1 = geometry.ROVER_FOOTPRINT_M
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


def _finite_or_none(status: DriveStatus | SteerStatus | None,
                    fields: tuple[str, ...]) -> DriveStatus | SteerStatus | None:
    if status is None:
        return None
    return status if all(math.isfinite(getattr(status, f)) for f in fields) else None


def _sanitized(sensors: Sensors) -> Sensors:
    """Non-finite readings count as silence (None), so they can never poison the estimate."""
    drive = tuple(_finite_or_none(s, ("angle_rad", "rate_rad_s", "current_a")) for s in sensors.drive)
    steer = tuple(_finite_or_none(s, ("angle_rad", "current_a")) for s in sensors.steer)
    imu = tuple(s for s in sensors.imu if math.isfinite(s.time_s) and all(map(math.isfinite, s.gyro_rad_s))
                and math.isfinite(s.roll_rad) and math.isfinite(s.pitch_rad))
    if len(drive) != len(geometry.WHEELS) or len(steer) != len(geometry.STEERED):
        raise ValueError(f"Sensors needs {len(geometry.WHEELS)} drive and {len(geometry.STEERED)} steer "
                         f"entries, got {len(drive)} and {len(steer)}")
    if not math.isfinite(sensors.time_s):
        raise ValueError(f"Sensors.time_s must be finite, got {sensors.time_s!r}")
    return dataclasses.replace(sensors, drive=drive, steer=steer, imu=imu)

