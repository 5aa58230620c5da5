"""What each console panel says, as pure functions of one telemetry object (DESIGN.md `vstb/telemetry`).

Each function returns Rich markup, so the panels can be checked in tests without a terminal.
Units are in every label. A missing or malformed field shows as `-`, never as a crash:
the console must keep working whatever one tick carries.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from rich.markup import escape

from firmware_model.geometry import STEERED, WHEELS, wrap_angle

UMBILICAL_WARN_FRACTION = 0.85
"""Warn when the cable paid out reaches this fraction of its usable length."""

UMBILICAL_CRITICAL_FRACTION = 0.95
"""Alarm (red) from this fraction on, or when the testbed says the cable is taut."""

DASH = "-"


def as_float(value: Any) -> float | None:
    """A finite float, or None for anything else (missing, null, text, NaN)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    number = float(value)
    return number if math.isfinite(number) else None


def pick(mapping: Any, *keys: str) -> Any:
    """The first of `keys` present in `mapping` (a dict), else None."""
    if not isinstance(mapping, Mapping):
        return None
    for key in keys:
        if key in mapping and mapping[key] is not None:
            return mapping[key]
    return None


def fmt(value: Any, spec: str = ".2f") -> str:
    number = as_float(value)
    return DASH if number is None else format(number, spec)


def fmt_deg(value_rad: Any, spec: str = ".1f") -> str:
    number = as_float(value_rad)
    return DASH if number is None else format(math.degrees(number), spec)


def point_of(value: Any) -> tuple[float, float] | None:
    """(x, y) from `{"x","y"}`, `{"x_m","y_m"}` or `[x, y]`; None if it is neither."""
    if isinstance(value, Mapping):
        x = as_float(pick(value, "x", "x_m"))
        y = as_float(pick(value, "y", "y_m"))
    elif isinstance(value, Sequence) and not isinstance(value, str) and len(value) >= 2:
        x, y = as_float(value[0]), as_float(value[1])
    else:
        return None
    return (x, y) if x is not None and y is not None else None


def pose_of(telemetry: Mapping[str, Any]) -> tuple[float, float, float] | None:
    """(x m, y m, heading rad) of the onboard estimate, or None."""
    pose = telemetry.get("pose")
    x, y = as_float(pick(pose, "x")), as_float(pick(pose, "y"))
    heading = as_float(pick(pose, "heading", "heading_rad"))
    if x is None or y is None:
        return None
    return x, y, heading if heading is not None else 0.0


def goal_of(telemetry: Mapping[str, Any]) -> tuple[float, float] | None:
    """The navigation goal (site frame, m), or None when there is none."""
    return point_of(telemetry.get("goal"))


def active_of(telemetry: Mapping[str, Any]) -> Mapping[str, Any] | None:
    active = telemetry.get("active")
    return active if isinstance(active, Mapping) else None


def waydisc_of(telemetry: Mapping[str, Any]) -> float | None:
    """The waydisc radius (m) of the active command, or of the goal, if either carries one."""
    active = active_of(telemetry)
    radius = as_float(pick(pick(active, "args"), "waydisc_m"))
    if radius is None:
        radius = as_float(pick(active, "waydisc_m"))
    if radius is None:
        radius = as_float(pick(telemetry.get("goal"), "waydisc_m"))
    return radius


def per_actuator(values: Any, names: Sequence[str], *keys: str) -> list[float | None]:
    """One number per actuator in `names` order, from a list of numbers, of dicts, or a dict by name."""
    if isinstance(values, Mapping):
        items = [values.get(name) for name in names]
    elif isinstance(values, Sequence) and not isinstance(values, str):
        items = list(values)[: len(names)] + [None] * max(0, len(names) - len(values))
    else:
        items = [None] * len(names)
    out: list[float | None] = []
    for item in items:
        out.append(as_float(pick(item, *keys)) if isinstance(item, Mapping) else as_float(item))
    return out


def pose_panel(telemetry: Mapping[str, Any], waydisc_m: float | None = None) -> str:
    """Onboard pose estimate and the navigation goal, with range and bearing to it (lines of <= 32 chars).

    `waydisc_m` is the waydisc to show (the console remembers the last one used with this goal);
    by default the active command's.
    """
    pose = pose_of(telemetry)
    goal = goal_of(telemetry)
    lines = [f"t {fmt(telemetry.get('time_s'), '.2f')} s   tick {telemetry.get('tick', DASH)}"]
    if pose is None:
        lines += ["x - m  y - m", "heading - deg"]
    else:
        lines += [f"x {pose[0]:.3f} m  y {pose[1]:.3f} m", f"heading {math.degrees(pose[2]):.1f} deg"]
    if goal is None:
        lines.append("goal none")
    else:
        lines.append(f"goal x {goal[0]:.3f} m  y {goal[1]:.3f} m")
        if pose is not None:
            dx, dy = goal[0] - pose[0], goal[1] - pose[1]
            bearing = wrap_angle(math.atan2(dy, dx) - pose[2])
            lines.append(f"range {math.hypot(dx, dy):.3f} m  bearing {math.degrees(bearing):+.1f} deg")
    waydisc = waydisc_m if waydisc_m is not None else waydisc_of(telemetry)
    if waydisc is not None and goal is not None:
        lines.append(f"waydisc {waydisc:.2f} m")
    return "\n".join(lines)


def actuator_panel(telemetry: Mapping[str, Any]) -> str:
    """Six wheel rates (rad/s) and four steer angles (deg)."""
    rates = per_actuator(telemetry.get("drive"), WHEELS, "rate_rad_s", "rate", "rate_cmd_rad_s")
    angles = per_actuator(telemetry.get("steer"), STEERED, "angle_rad", "angle", "angle_cmd_rad")
    lines = ["wheel rate (rad/s)"]
    for left, right in (("LF", "RF"), ("LM", "RM"), ("LR", "RR")):
        lines.append(
            f" {left} {fmt(rates[WHEELS.index(left)], '+.4f'):>8}   "
            f"{right} {fmt(rates[WHEELS.index(right)], '+.4f'):>8}"
        )
    lines.append("steer angle (deg)")
    for left, right in (("LF", "RF"), ("LR", "RR")):
        lines.append(
            f" {left} {fmt_deg(angles[STEERED.index(left)], '+.1f'):>8}   "
            f"{right} {fmt_deg(angles[STEERED.index(right)], '+.1f'):>8}"
        )
    return "\n".join(lines)


def command_label(item: Any) -> str:
    """`#id NAME k=v ...` for one command (active or queued), from a dict or a plain name."""
    if not isinstance(item, Mapping):
        return escape(str(item))
    name = str(pick(item, "command", "name") or "?")
    command_id = pick(item, "command_id", "id")
    args = pick(item, "args")
    text = f"#{command_id} {name}" if command_id is not None else name
    if isinstance(args, Mapping) and args:
        text += " " + " ".join(f"{key}={format_arg(value)}" for key, value in args.items())
    return escape(text)


def format_arg(value: Any) -> str:
    """A command argument or event detail value, short: `3`, `0.7129`, `1,2`, `true`, `{x=1 y=2}`."""
    if isinstance(value, bool):
        return str(value).lower()
    number = as_float(value)
    if number is not None:
        return f"{number:.4g}"
    if isinstance(value, Mapping):
        return "{" + " ".join(f"{key}={format_arg(item)}" for key, item in value.items()) + "}"
    if isinstance(value, Sequence) and not isinstance(value, str):
        return ",".join(format_arg(v) for v in value)
    return str(value)


def progress_of(telemetry: Mapping[str, Any]) -> float | None:
    """Fraction (0..1) of the active command done, from `progress` or travelled/planned distances."""
    active = active_of(telemetry)
    if active is None:
        return None
    progress = as_float(pick(active, "progress", "fraction"))
    if progress is None:
        done = as_float(pick(active, "travelled_m", "distance_m", "done_m"))
        planned = as_float(pick(active, "planned_m", "arc_length_m", "target_m"))
        if done is not None and planned:
            progress = abs(done) / abs(planned)
    return None if progress is None else min(max(progress, 0.0), 1.0)


def active_panel(telemetry: Mapping[str, Any]) -> str:
    """The active command, its progress and the queue behind it."""
    active = active_of(telemetry)
    lines: list[str] = []
    if active is None:
        lines.append("active  idle")
    else:
        lines.append(f"active  [b]{command_label(active)}[/b]")
        progress = progress_of(telemetry)
        done = as_float(pick(active, "travelled_m", "distance_m", "done_m"))
        planned = as_float(pick(active, "planned_m", "arc_length_m", "target_m"))
        detail = []
        if progress is not None:
            detail.append(f"{100.0 * progress:.0f} %")
        if done is not None:
            detail.append(f"{done:.3f} m" + (f" of {planned:.3f} m" if planned is not None else ""))
        phase = pick(active, "phase", "state")
        if phase is not None:
            detail.append(escape(str(phase)))
        if detail:
            lines.append("        " + "  ".join(detail))
    queue = telemetry.get("queue")
    items = list(queue) if isinstance(queue, Sequence) and not isinstance(queue, str) else []
    lines.append(f"queue   {len(items)} waiting")
    for item in items[:6]:
        lines.append(f"  {command_label(item)}")
    if len(items) > 6:
        lines.append(f"  ... {len(items) - 6} more")
    return "\n".join(lines)


def fault_names(telemetry: Mapping[str, Any]) -> list[str]:
    """The active faults as short texts, whatever shape the telemetry gives them in."""
    faults = telemetry.get("faults")
    if isinstance(faults, Mapping):
        return [
            f"{key}: {value}" if not isinstance(value, bool) else str(key)
            for key, value in faults.items()
            if value
        ]
    if isinstance(faults, Sequence) and not isinstance(faults, str):
        return [
            str(pick(f, "kind", "name", "fault") or f) if isinstance(f, Mapping) else str(f) for f in faults
        ]
    if isinstance(faults, int) and not isinstance(faults, bool) and faults:
        return [f"fault bits 0x{faults:02x}"]
    if isinstance(faults, str) and faults:
        return [faults]
    return []


def estop_latched(telemetry: Mapping[str, Any]) -> bool:
    estop = telemetry.get("estop")
    if isinstance(estop, Mapping):
        return bool(pick(estop, "latched", "active"))
    return bool(estop)


def mode_panel(telemetry: Mapping[str, Any]) -> str:
    """GUARDED and VO modes, the panic latch and the active faults."""
    mode = telemetry.get("mode")
    guarded = pick(mode, "guarded")
    vo = pick(mode, "vo")

    def onoff(value: Any) -> str:
        if value is None:
            return DASH
        return "[b green]ON[/]" if value else "off"

    lines = [f"GUARDED {onoff(guarded)}   VO {onoff(vo)}"]
    if estop_latched(telemetry):
        lines.append("[b reverse red] PANIC STOP LATCHED [/]")
        lines.append("F5 resets (with authority)")
    else:
        lines.append("estop   clear")
    faults = fault_names(telemetry)
    if faults:
        lines.append("[b red]faults[/]  " + escape(", ".join(faults)))
    else:
        lines.append("faults  none")
    return "\n".join(lines)


def umbilical_state(telemetry: Mapping[str, Any]) -> tuple[str, float | None]:
    """("ok" | "warn" | "critical" | "unknown", fraction of the cable paid out)."""
    cable = telemetry.get("umbilical")
    out = as_float(pick(cable, "paid_out_m", "out_m", "cable_out_m"))
    length = as_float(pick(cable, "length_m", "cable_length_m"))
    taut = bool(pick(cable, "taut"))
    if out is None or not length:
        return ("critical" if taut else "unknown"), None
    fraction = out / length
    if taut or fraction >= UMBILICAL_CRITICAL_FRACTION:
        return "critical", fraction
    if fraction >= UMBILICAL_WARN_FRACTION:
        return "warn", fraction
    return "ok", fraction


def umbilical_panel(telemetry: Mapping[str, Any]) -> str:
    """Cable out, slack and tension, with a warning as the rover nears the end of the cable."""
    cable = telemetry.get("umbilical")
    out = as_float(pick(cable, "paid_out_m", "out_m", "cable_out_m"))
    length = as_float(pick(cable, "length_m", "cable_length_m"))
    tension = as_float(pick(cable, "tension_n"))
    slack = as_float(pick(cable, "slack_m"))
    if slack is None and out is not None and length is not None:
        slack = length - out
    state, fraction = umbilical_state(telemetry)
    lines = [
        f"out {fmt(out)} m of {fmt(length)} m"
        + (f" ({100.0 * fraction:.0f} %)" if fraction is not None else ""),
        f"slack {fmt(slack)} m   tension {fmt(tension, '.1f')} N",
    ]
    if state == "critical":
        lines.append(
            "[b reverse red] UMBILICAL AT LIMIT [/]" + ("  cable taut" if pick(cable, "taut") else "")
        )
    elif state == "warn":
        lines.append("[b reverse yellow] UMBILICAL NEAR LIMIT [/]  walk the anchor")
    elif state == "unknown":
        lines.append("no umbilical report")
    else:
        lines.append("cable ok")
    return "\n".join(lines)


def wear_total(value: Any) -> float | None:
    """A wear counter as one number: the value, or the sum over per-actuator entries."""
    number = as_float(value)
    if number is not None:
        return number
    if isinstance(value, Mapping):
        values = [as_float(v) for v in value.values()]
    elif isinstance(value, Sequence) and not isinstance(value, str):
        values = [as_float(v) for v in value]
    else:
        return None
    finite = [v for v in values if v is not None]
    return sum(finite) if finite else None


def wear_panel(telemetry: Mapping[str, Any]) -> str:
    """Wheel and steer rotation since the gateway started (deg, summed over actuators)."""
    wear = telemetry.get("wear")
    wheel = wear_total(pick(wear, "wheel_deg"))
    steer = wear_total(pick(wear, "steer_deg"))
    lines = [
        f"wheel {fmt(wheel, '.1f')} deg  ({fmt(None if wheel is None else wheel / 360.0, '.2f')} rev)",
        f"steer {fmt(steer, '.1f')} deg  ({fmt(None if steer is None else steer / 360.0, '.2f')} rev)",
    ]
    return "\n".join(lines)


def event_line(event: Mapping[str, Any]) -> str:
    """One event log line: sim time, kind, command and reason, coloured by how bad it is."""
    kind = str(event.get("kind", "?"))
    colour = {
        "rejected": "red",
        "faulted": "red",
        "panic": "b reverse red",
        "completed": "green",
        "accepted": "cyan",
        "started": "cyan",
        "reset": "yellow",
        "mode": "magenta",
    }.get(kind, "white")
    parts = [f"{fmt(event.get('time_s'), '9.2f')} s", f"[{colour}]{escape(kind):<9}[/]"]
    command = event.get("command")
    command_id = event.get("command_id")
    if command is not None or command_id is not None:
        parts.append(escape(f"#{command_id if command_id is not None else '?'} {command or ''}".rstrip()))
    reason = event.get("reason")
    if reason:
        parts.append(escape(str(reason)))
    detail = event.get("detail")
    if isinstance(detail, Mapping) and detail:
        parts.append("[dim]" + escape(" ".join(f"{k}={format_arg(v)}" for k, v in detail.items())) + "[/]")
    return "  ".join(parts)
