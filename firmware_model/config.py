"""The executive's thresholds (`ModelConfig`): termination tolerances, speed profiles, fault protection."""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_model import geometry
from firmware_model.errors import FirmwareError


class ConfigError(FirmwareError, ValueError):
    """A ModelConfig value the executive cannot use; the message names the field and the value."""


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
    drive_stall_min_command_ratio: float = 0.25
    """The stall watch covers only wheels commanded at least this fraction of geometry.TOP_WHEEL_RATE_RAD_S;
    a slower command (the ramp into a stop, a wheel near the turn centre) is never judged a stall."""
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
    solution is ill-conditioned (its heading change swings with centimetres of position), and a steer that
    jumps while driving binds the wheels, which the drives report as a stall."""
    arc_to_resteer_m: float = 0.02
    """ARC_TO holding its corners (docs/firmware_model.md, "Steer economy"): a plan that ends on the goal or
    on a waydisc no larger than this (m) re-steers only when the held arc would end farther than this
    from the plan's end: a fifth of the 10 cm position tolerance its ends are held to..."""
    arc_to_resteer_rad: float = math.radians(0.5)
    """...and any other plan (it ends pointing at the goal) only when the held arc would end pointing more
    than this (rad) off the goal: a sixth of the 3 deg pointing tolerance."""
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
    steer_wear_backlash_rad: float = 0.0
    """The steer wear counter ignores a corner reading that moves back by no more than this (rad) from
    where it last counted: quantisation dither of the steer encoder, not rotation. 0 counts every change;
    the gateway sets it from the wire's steer encoder resolution (see docs/firmware_model.md)."""
    start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Initial site pose (x m, y m, heading rad)."""

    def __post_init__(self) -> None:
        for name in ("tick_s", "steer_tolerance_rad", "steer_timeout_s", "drive_stall_s", "drive_stall_ratio",
                     "drive_stall_min_command_ratio", "drive_current_limit_a", "steer_current_limit_a",
                     "imu_stale_s", "tilt_limit_rad", "can_silence_s", "arrive_tolerance_m",
                     "heading_tolerance_rad", "decel_m_s2", "turn_decel_rad_s2", "min_speed_m_s",
                     "min_turn_rate_rad_s", "go_to_step_m"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ConfigError(f"ModelConfig.{name} must be a positive finite number, got {value!r}")
        for name in ("umbilical_margin_m", "arc_to_resteer_m", "arc_to_resteer_rad",
                     "steer_wear_backlash_rad"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ConfigError(f"ModelConfig.{name} must be >= 0, got {value!r}")
        if self.go_to_max_steps < 1:
            raise ConfigError(f"ModelConfig.go_to_max_steps must be >= 1, got {self.go_to_max_steps!r}")
        if len(self.start_pose) != 3 or not all(math.isfinite(v) for v in self.start_pose):
            raise ConfigError(f"ModelConfig.start_pose must be (x, y, heading), got {self.start_pose!r}")
