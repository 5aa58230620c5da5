"""Rover kinematics: corner steer angles and six wheel rates for an arc or a turn in place, and back.

The turn centre always lies on the middle-axle line (RNAV y axis), at (0, 1/curvature). A wheel at
(px, py) moving with the body (forward speed v m/s, yaw rate w rad/s, +z down so w > 0 turns toward +y)
has ground velocity (v - w*py, w*px). Its steer angle is the direction of that velocity folded into
(-pi/2, pi/2]; when folding flips the wheel the drive rate changes sign. Middle wheels never steer: their
velocity is always along x because px = 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_model import geometry

STEER_LIMIT_SLACK_RAD = 1e-12
"""An arc whose largest corner steer exceeds the limit by no more than this (rad, rounding) is feasible."""
SINGULAR_DET = 1e-9
"""Odometry gives no motion when its normal equations are this close to singular (too few wheels known)."""


@dataclass(frozen=True)
class WheelCommand:
    """Actuator targets for one body motion, in geometry.WHEELS / geometry.STEERED order."""

    steer_rad: tuple[float, ...]
    """Four corner steer angles (rad)."""
    drive_rate_rad_s: tuple[float, ...]
    """Six wheel rates (rad/s), positive rolls the wheel forward along its steer direction."""


def _fold(angle_rad: float) -> tuple[float, float]:
    """Fold a wheel direction into (-pi/2, pi/2]; return (steer angle, drive sign)."""
    if angle_rad > math.pi / 2:
        return angle_rad - math.pi, -1.0
    if angle_rad <= -math.pi / 2:
        return angle_rad + math.pi, -1.0
    return angle_rad, 1.0


def _wheel(px: float, py: float, vx: float, yaw_rate: float) -> tuple[float, float]:
    """Steer angle (rad) and signed ground speed (m/s) of the wheel at (px, py) for body (vx, yaw_rate)."""
    gx = vx - yaw_rate * py
    gy = yaw_rate * px
    speed = math.hypot(gx, gy)
    if speed == 0.0:
        return 0.0, 0.0
    steer, sign = _fold(math.atan2(gy, gx))
    return steer, sign * speed


def arc_steer_angles(curvature_per_m: float) -> tuple[float, ...]:
    """Corner steer angles (rad, STEERED order) for an arc of curvature 1/r (1/m); 0 is straight.

    The angles do not depend on the direction of travel: a backward arc uses the same steering.
    """
    out = []
    for name in geometry.STEERED:
        px, py = geometry.WHEEL_POSITION_M[name]
        steer, _ = _wheel(px, py, 1.0, curvature_per_m)
        out.append(steer)
    return tuple(out)


def turn_in_place_steer_angles() -> tuple[float, ...]:
    """Corner steer angles (rad, STEERED order) of the turn-in-place configuration."""
    return tuple(geometry.TURN_IN_PLACE_STEER_RAD[name] for name in geometry.STEERED)


def max_steer_for_curvature(curvature_per_m: float) -> float:
    """Largest corner |steer| (rad) an arc of this curvature needs."""
    return max(abs(a) for a in arc_steer_angles(curvature_per_m))


def curvature_feasible(curvature_per_m: float) -> bool:
    """True when every corner can reach its angle for this arc (within geometry.STEER_LIMIT_RAD)."""
    return max_steer_for_curvature(curvature_per_m) <= geometry.STEER_LIMIT_RAD + STEER_LIMIT_SLACK_RAD


def steers_continuously(from_curvature_per_m: float, to_curvature_per_m: float) -> bool:
    """True when going from one arc's curvature to another's (1/m) moves every corner's steer continuously.

    A corner's angle folds through +-90 deg when the turn centre (0, 1/curvature) crosses the corner's
    line y = y_corner: both sides can be within the steer limit, but going from one to the other swings
    the corner by nearly 180 deg.
    """
    return all((1.0 - from_curvature_per_m * y) * (1.0 - to_curvature_per_m * y) > 0.0
               for _, y in (geometry.WHEEL_POSITION_M[name] for name in geometry.STEERED))


def _scaled(vx: float, yaw_rate: float, steer: tuple[float, ...]) -> WheelCommand:
    rates = []
    for name in geometry.WHEELS:
        px, py = geometry.WHEEL_POSITION_M[name]
        _, ground_speed = _wheel(px, py, vx, yaw_rate)
        rates.append(ground_speed / geometry.WHEEL_RADIUS_M)
    return WheelCommand(steer_rad=steer, drive_rate_rad_s=tuple(rates))


def arc_wheel_command(curvature_per_m: float, speed_m_s: float) -> WheelCommand:
    """Steer angles and wheel rates to move the RNAV origin at speed_m_s (signed, m/s) along an arc.

    The speed is scaled down so no wheel exceeds geometry.TOP_WHEEL_RATE_RAD_S.
    """
    speed = min(abs(speed_m_s), max_arc_speed(curvature_per_m)) * math.copysign(1.0, speed_m_s)
    return _scaled(speed, speed * curvature_per_m, arc_steer_angles(curvature_per_m))


def turn_in_place_wheel_command(yaw_rate_rad_s: float) -> WheelCommand:
    """Turn-in-place steering and wheel rates for a signed yaw rate (rad/s), scaled to the top wheel rate."""
    rate = min(abs(yaw_rate_rad_s), max_turn_rate()) * math.copysign(1.0, yaw_rate_rad_s)
    return _scaled(0.0, rate, turn_in_place_steer_angles())


def _max_wheel_rate(vx: float, yaw_rate: float) -> float:
    return max(
        abs(_wheel(*geometry.WHEEL_POSITION_M[name], vx, yaw_rate)[1]) / geometry.WHEEL_RADIUS_M
        for name in geometry.WHEELS
    )


def max_arc_speed(curvature_per_m: float) -> float:
    """Fastest body speed (m/s) along an arc with every wheel at or below the top wheel rate."""
    return geometry.TOP_WHEEL_RATE_RAD_S / _max_wheel_rate(1.0, curvature_per_m)


def max_turn_rate() -> float:
    """Fastest turn-in-place yaw rate (rad/s) with every wheel at or below the top wheel rate."""
    return geometry.TOP_WHEEL_RATE_RAD_S / _max_wheel_rate(0.0, 1.0)


def body_motion_from_wheels(
    wheel_travel_m: tuple[float | None, ...], steer_rad: tuple[float | None, ...]
) -> tuple[float, float]:
    """Odometry inverse: least-squares (forward travel m, heading change rad) from wheel travel.

    wheel_travel_m: six signed rolled distances (angle delta x radius) in WHEELS order, None if unknown;
    steer_rad: four measured corner angles in STEERED order, None if unknown (the wheel is then skipped).
    Each wheel gives s = cos(d)*dx + (px*sin(d) - py*cos(d))*dh; with no slip this is exact.
    """
    steer_by_name = dict(zip(geometry.STEERED, steer_rad, strict=True))
    a11 = a12 = a22 = b1 = b2 = 0.0
    for name, travel in zip(geometry.WHEELS, wheel_travel_m, strict=True):
        if travel is None:
            continue
        delta = steer_by_name.get(name, 0.0)
        if delta is None:
            continue
        px, py = geometry.WHEEL_POSITION_M[name]
        c1 = math.cos(delta)
        c2 = px * math.sin(delta) - py * math.cos(delta)
        a11 += c1 * c1
        a12 += c1 * c2
        a22 += c2 * c2
        b1 += c1 * travel
        b2 += c2 * travel
    det = a11 * a22 - a12 * a12
    if det < SINGULAR_DET:
        return 0.0, 0.0
    return (a22 * b1 - a12 * b2) / det, (a11 * b2 - a12 * b1) / det
