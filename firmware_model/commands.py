"""Mobility commands: one frozen dataclass per command, their machine-readable specs, and parsing.

`parse_command(name, args)` checks everything that does not depend on the rover's state (names, types,
finiteness, limits, steerability of a commanded arc) and raises `CommandRejected` naming the argument and
the limit. State-dependent checks (panic, faults, navigation goal, hazards, umbilical) are the executive's.
All lengths in metres, angles in radians; goals in the site frame (x north, y east).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

from firmware_model import geometry, kinematics
from firmware_model.errors import QUOTE_MAX_CHARS, FirmwareError, quote


class CommandRejected(FirmwareError, ValueError):
    """A command that fails validation; `reason` names the argument and the violated limit."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class ArgSpec:
    """One command argument: what the console completes and what parse_command enforces."""

    name: str
    type: str
    """"float", "bool" or "point" (a pair [x, y] of floats)."""
    unit: str
    required: bool
    default: Any
    minimum: float | None
    maximum: float | None
    help: str

    def as_dict(self) -> dict:
        """JSON-ready form of this spec."""
        return {
            "name": self.name,
            "type": self.type,
            "unit": self.unit,
            "required": self.required,
            "default": self.default,
            "min": self.minimum,
            "max": self.maximum,
            "help": self.help,
        }


@dataclass(frozen=True)
class CommandSpec:
    """A command name, its arguments and a one-line help."""

    name: str
    args: tuple[ArgSpec, ...]
    help: str
    moves: bool
    """True when the command may move the rover (hazard and umbilical checks apply)."""

    def as_dict(self) -> dict:
        """JSON-ready form of this spec."""
        return {"name": self.name, "help": self.help, "moves": self.moves,
                "args": [a.as_dict() for a in self.args]}


_L = geometry.MAX_ARC_LENGTH_M
_H = geometry.MAX_DELTA_HEADING_RAD
_W = geometry.MAX_DISC_M
_S = geometry.MAX_SITE_COORD_M

GO_TO_TOLERANCE_M = 0.5
"""GO_TO's default tolerance (m)."""


def _f(name: str, unit: str, lo: float, hi: float, help_: str, default: float | None = None) -> ArgSpec:
    return ArgSpec(name, "float", unit, default is None, default, lo, hi, help_)


_ARC_LEN = _f("arc_length_m", "m", -_L, _L, "signed arc length: > 0 forward, < 0 backward")
_DHEAD = _f("delta_heading_rad", "rad", -_H, _H, "heading change over the arc: > 0 turns toward +y (right)")
_WAYDISC = _f("waydisc_m", "m", 0.0, _W, "radius of the disc around the goal the rover must not enter", 0.0)
_GOAL_LINE = ArgSpec("goal_line", "bool", "", False, True, None, None,
                     "also stop on the line through the goal normal to the start-to-goal direction")
_DEADBAND = _f("deadband_rad", "rad", 0.0, geometry.MAX_DEADBAND_RAD,
               "no motion when already pointing at the goal within this angle", 0.0)
_GOAL = ArgSpec("goal", "point", "m", True, None, -_S, _S, "goal [x, y] in the site frame")

COMMAND_SPECS: dict[str, CommandSpec] = {
    s.name: s
    for s in (
        CommandSpec("ARC", (_ARC_LEN, _DHEAD), "open-loop arc by wheel rotation", True),
        CommandSpec("ARC_UNTIL", (_ARC_LEN, _DHEAD, _WAYDISC, _GOAL_LINE),
                    "arc that stops at the navigation goal's waydisc, goal line or closest approach", True),
        CommandSpec("TURN", (_f("delta_heading_rad", "rad", -_H, _H, "relative heading change (> 0 right)"),),
                    "closed-loop turn in place by a relative heading change", True),
        CommandSpec("TURN_TO", (
            ArgSpec("heading_rad", "float", "rad", False, None, -geometry.MAX_HEADING_RAD,
                    geometry.MAX_HEADING_RAD, "absolute site heading (from north toward east)"),
            ArgSpec("goal", "point", "m", False, None, -_S, _S,
                    "face this site point [x, y] instead of a heading"),
            _DEADBAND,
        ), "closed-loop turn in place to a heading, a point, or (neither given) the navigation goal", True),
        CommandSpec("GO_TO", (_GOAL, _f("tolerance_m", "m", geometry.MIN_GO_TO_TOLERANCE_M, _W,
                                        "stop when this close to the goal", GO_TO_TOLERANCE_M)),
                    "short arcs toward a site goal until within tolerance (no fine positioning)", True),
        CommandSpec("ARC_TO", (_ARC_LEN, _WAYDISC),
                    "arc of chosen curvature that points at the navigation goal or meets its waydisc", True),
        CommandSpec("ARC_UNTIL_TO", (_ARC_LEN, _DHEAD, _WAYDISC, _GOAL_LINE,
                                     _f("standoff_m", "m", 0.0, _W,
                                        "stop this far from the goal; no motion if already within it", 0.0),
                                     _DEADBAND),
                    "arc that stops once pointing at the navigation goal (or waydisc, goal line, "
                    "closest approach, standoff)", True),
        CommandSpec("NAV_GOAL", (_f("x_m", "m", -_S, _S, "goal x (north) in the site frame"),
                                 _f("y_m", "m", -_S, _S, "goal y (east) in the site frame")),
                    "set the current navigation goal", False),
        CommandSpec("GUARDED", (ArgSpec("enable", "bool", "", True, None, None, None,
                                        "refuse or stop motion when a hazard is in the swept path"),),
                    "GUARDED mode on or off", False),
        CommandSpec("VO", (ArgSpec("enable", "bool", "", True, None, None, None,
                                   "apply visual-odometry pose fixes"),),
                    "visual odometry on or off", False),
    )
}
"""Every command, in the order the console lists them."""


@dataclass(frozen=True)
class Arc:
    """ARC: open-loop arc of arc_length_m (signed) turning delta_heading_rad, ended by wheel rotation.

    Edges: zero length with zero heading change completes at once ("distance"); zero length with a heading
    change is rejected (use TURN); an arc whose radius needs corner steer beyond the limit is rejected.
    """

    name: ClassVar[str] = "ARC"
    arc_length_m: float
    delta_heading_rad: float


@dataclass(frozen=True)
class ArcUntil:
    """ARC_UNTIL: the ARC, stopped early at the navigation goal's waydisc, goal line or closest approach.

    Edges: needs a navigation goal; does not move when the goal is already inside the waydisc, when the
    first step would increase the distance to the goal, or for zero length; otherwise runs at most the arc.
    """

    name: ClassVar[str] = "ARC_UNTIL"
    arc_length_m: float
    delta_heading_rad: float
    waydisc_m: float = 0.0
    goal_line: bool = True


@dataclass(frozen=True)
class Turn:
    """TURN: closed-loop turn in place by delta_heading_rad on the IMU heading.

    Edges: zero completes at once ("heading_reached"); several revolutions are allowed up to the limit.
    """

    name: ClassVar[str] = "TURN"
    delta_heading_rad: float


@dataclass(frozen=True)
class TurnTo:
    """TURN_TO: closed-loop turn in place to an absolute heading, to face a site point, or (neither) the goal.

    Edges: turns the short way (|change| <= pi); no motion when within deadband_rad ("within_deadband");
    a point at the rover's own position has no direction and is refused; both heading and goal is refused.
    """

    name: ClassVar[str] = "TURN_TO"
    heading_rad: float | None = None
    goal: tuple[float, float] | None = None
    deadband_rad: float = 0.0


@dataclass(frozen=True)
class GoTo:
    """GO_TO: repeated short ARC_TO steps toward a site goal until within tolerance_m ("within_tolerance").

    Edges: no motion when already within tolerance; no fine positioning (stops anywhere within tolerance);
    a step whose arc cannot be steered is replaced by a turn in place to face the goal; gives up after
    a bounded number of steps ("step_limit").
    """

    name: ClassVar[str] = "GO_TO"
    goal: tuple[float, float]
    tolerance_m: float = GO_TO_TOLERANCE_M


@dataclass(frozen=True)
class ArcTo:
    """ARC_TO: the rover chooses the heading change so it ends pointing at the navigation goal (front for
    arc_length_m > 0, rear for < 0), or meeting the waydisc while pointing, in at most |arc_length_m|.

    Edges: no motion from inside the waydisc ("inside_waydisc"); zero length turns in place to face the goal
    ("pointing"); a chosen arc that cannot be steered is refused when the command starts.
    """

    name: ClassVar[str] = "ARC_TO"
    arc_length_m: float
    waydisc_m: float = 0.0


@dataclass(frozen=True)
class ArcUntilTo:
    """ARC_UNTIL_TO: the given arc, stopped at the first of: pointing at the navigation goal, waydisc or
    standoff reached, goal line crossed, closest approach.

    Edges: no motion for zero length, when already pointing within deadband_rad, when inside the standoff or
    waydisc, or when the first step would take the rover away from the goal.
    """

    name: ClassVar[str] = "ARC_UNTIL_TO"
    arc_length_m: float
    delta_heading_rad: float
    waydisc_m: float = 0.0
    goal_line: bool = True
    standoff_m: float = 0.0
    deadband_rad: float = 0.0


@dataclass(frozen=True)
class NavGoal:
    """NAV_GOAL: set the navigation goal (site frame). Completes at once ("goal_set"); replaces any goal."""

    name: ClassVar[str] = "NAV_GOAL"
    x_m: float
    y_m: float


@dataclass(frozen=True)
class Guarded:
    """GUARDED: enable or disable GUARDED mode. Completes at once ("mode_set"); takes effect in order."""

    name: ClassVar[str] = "GUARDED"
    enable: bool


@dataclass(frozen=True)
class Vo:
    """VO: enable or disable visual-odometry fixes. Completes at once ("mode_set"); takes effect in order."""

    name: ClassVar[str] = "VO"
    enable: bool


Command = Arc | ArcUntil | Turn | TurnTo | GoTo | ArcTo | ArcUntilTo | NavGoal | Guarded | Vo

COMMAND_TYPES: dict[str, type] = {
    c.name: c for c in (Arc, ArcUntil, Turn, TurnTo, GoTo, ArcTo, ArcUntilTo, NavGoal, Guarded, Vo)
}


def _number(cmd: str, spec: ArgSpec, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise CommandRejected(f"{cmd} {spec.name}: expected a number in {spec.unit}, got {quote(value)}")
    try:
        x = float(value)
    except OverflowError:
        raise CommandRejected(f"{cmd} {spec.name}: {quote(value)} is too large for a number in {spec.unit}"
                              ) from None
    if not math.isfinite(x):
        raise CommandRejected(f"{cmd} {spec.name}: must be finite, got {quote(value)}")
    if spec.minimum is not None and x < spec.minimum:
        raise CommandRejected(f"{cmd} {spec.name}={x:g} {spec.unit}: below the limit {spec.minimum:g}")
    if spec.maximum is not None and x > spec.maximum:
        raise CommandRejected(f"{cmd} {spec.name}={x:g} {spec.unit}: beyond the limit {spec.maximum:g}")
    return x


def _value(cmd: str, spec: ArgSpec, value: Any) -> Any:
    if spec.type == "bool":
        if not isinstance(value, bool):
            raise CommandRejected(f"{cmd} {spec.name}: expected true or false, got {quote(value)}")
        return value
    if spec.type == "point":
        # list or tuple only: a dict of two keys has a length of 2 too, but value[0] would be a KeyError
        if not isinstance(value, list | tuple) or len(value) != 2:
            raise CommandRejected(f"{cmd} {spec.name}: expected [x, y] in m, got {quote(value)}")
        return (_number(cmd, spec, value[0]), _number(cmd, spec, value[1]))
    return _number(cmd, spec, value)


def _check_arc_steerable(cmd: str, arc_length_m: float, delta_heading_rad: float) -> None:
    if arc_length_m == 0.0:
        return
    curvature = delta_heading_rad / arc_length_m
    if not kinematics.curvature_feasible(curvature):
        steer = math.degrees(kinematics.max_steer_for_curvature(curvature))
        raise CommandRejected(
            f"{cmd} delta_heading_rad={delta_heading_rad:g} over arc_length_m={arc_length_m:g}: radius "
            f"{arc_length_m / delta_heading_rad:.3f} m needs corner steer {steer:.1f} deg, beyond the "
            f"{math.degrees(geometry.STEER_LIMIT_RAD):.1f} deg limit"
        )


def parse_command(name: str, args: Mapping[str, Any]) -> Command:
    """Validate a command name and its arguments; return the command or raise CommandRejected."""
    if not isinstance(name, str) or name not in COMMAND_SPECS:
        raise CommandRejected(f"unknown command {quote(name)}; known: {', '.join(COMMAND_SPECS)}")
    if not isinstance(args, Mapping):
        raise CommandRejected(f"{name}: args must be a mapping of argument names, got {type(args).__name__}")
    spec = COMMAND_SPECS[name]
    known = {a.name: a for a in spec.args}
    unknown = sorted(str(k) for k in args if k not in known)
    if unknown:
        listed = ", ".join(unknown)
        shown = listed if len(listed) <= QUOTE_MAX_CHARS else quote(listed)
        raise CommandRejected(f"{name}: unknown argument {shown}; expected {', '.join(known)}")
    values: dict[str, Any] = {}
    for a in spec.args:
        if a.name not in args or args[a.name] is None:
            if a.required:
                raise CommandRejected(f"{name}: missing argument {a.name} ({a.unit or a.type})")
            values[a.name] = a.default
        else:
            values[a.name] = _value(name, a, args[a.name])
    if name in ("ARC", "ARC_UNTIL", "ARC_UNTIL_TO"):
        if name == "ARC" and values["arc_length_m"] == 0.0 and values["delta_heading_rad"] != 0.0:
            raise CommandRejected("ARC arc_length_m=0 with a heading change: use TURN for a turn in place")
        _check_arc_steerable(name, values["arc_length_m"], values["delta_heading_rad"])
    if name == "TURN_TO" and values["heading_rad"] is not None and values["goal"] is not None:
        raise CommandRejected("TURN_TO: give heading_rad or goal, not both")
    return COMMAND_TYPES[name](**values)


def command_args(command: Command) -> dict[str, Any]:
    """The command's arguments as a JSON-ready dict (points as lists)."""
    out: dict[str, Any] = {}
    for a in COMMAND_SPECS[command.name].args:
        v = getattr(command, a.name)
        out[a.name] = list(v) if isinstance(v, tuple) else v
    return out
