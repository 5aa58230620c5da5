"""Actuator dynamics shared by both plants: the drive rate loop and the steer position loop.

The controller nodes decide *what* each actuator is asked to do (setpoint, deadman, ESTOP); these
classes decide *how fast* the hardware can follow: a drive motor slews its wheel rate at a bounded
acceleration up to the VSTB top rate, a steer actuator slews its angle at a bounded rate inside the
mechanical limits. A stalled actuator (fault injection) does not move at all.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_model import geometry
from vstb_sim.errors import SimInputError


@dataclass(frozen=True)
class ActuatorLimits:
    """Limits of the VSTB actuators (SI units)."""

    top_wheel_rate_rad_s: float = geometry.TOP_WHEEL_RATE_RAD_S
    wheel_accel_rad_s2: float = 0.5
    """Drive rate-loop acceleration limit: 0.168 rad/s (top rate) is reached in about 0.34 s."""
    steer_rate_rad_s: float = math.radians(10.0)
    steer_limit_rad: float = geometry.STEER_LIMIT_RAD

    def __post_init__(self) -> None:
        for name in ("top_wheel_rate_rad_s", "wheel_accel_rad_s2", "steer_rate_rad_s", "steer_limit_rad"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise SimInputError(f"ActuatorLimits.{name} must be a positive finite number, got {value!r}")


def _slew(current: float, target: float, max_step: float) -> float:
    """Move `current` toward `target` by at most `max_step`."""
    delta = target - current
    if delta > max_step:
        return current + max_step
    if delta < -max_step:
        return current - max_step
    return target


@dataclass
class DriveActuator:
    """One drive motor's rate loop: the commanded rate is clamped to the top rate and slewed."""

    limits: ActuatorLimits
    rate_rad_s: float = 0.0
    """Rate the motor drives the wheel at (rad/s), after the acceleration limit."""
    stalled: bool = False
    """Mechanically locked (fault injection): the wheel cannot turn."""

    def update(self, dt_s: float, rate_cmd_rad_s: float) -> float:
        """Advance the rate loop by `dt_s` toward `rate_cmd_rad_s`; returns the new wheel rate (rad/s)."""
        if self.stalled:
            self.rate_rad_s = 0.0
            return 0.0
        top = self.limits.top_wheel_rate_rad_s
        target = min(top, max(-top, rate_cmd_rad_s))
        self.rate_rad_s = _slew(self.rate_rad_s, target, self.limits.wheel_accel_rad_s2 * dt_s)
        return self.rate_rad_s


@dataclass
class SteerActuator:
    """One steer actuator: rate-limited slew toward the commanded angle, within the steer limit."""

    limits: ActuatorLimits
    angle_rad: float = 0.0
    rate_rad_s: float = 0.0
    stalled: bool = False
    """Mechanically locked (fault injection): the steer angle holds."""

    def update(self, dt_s: float, angle_cmd_rad: float) -> float:
        """Advance by `dt_s` toward `angle_cmd_rad` (clamped to the limit); returns the new angle (rad)."""
        if self.stalled or dt_s <= 0.0:
            self.rate_rad_s = 0.0
            return self.angle_rad
        lim = self.limits.steer_limit_rad
        target = min(lim, max(-lim, angle_cmd_rad))
        new_angle = _slew(self.angle_rad, target, self.limits.steer_rate_rad_s * dt_s)
        self.rate_rad_s = (new_angle - self.angle_rad) / dt_s
        self.angle_rad = new_angle
        return new_angle


@dataclass
class ActuatorBank:
    """The rover's six drive and four steer actuators, in `geometry.WHEELS` / `geometry.STEERED` order."""

    limits: ActuatorLimits

    def __post_init__(self) -> None:
        self.drives = [DriveActuator(self.limits) for _ in geometry.WHEELS]
        self.steers = [SteerActuator(self.limits) for _ in geometry.STEERED]

    def update(
        self, dt_s: float, wheel_rate_cmd_rad_s: tuple[float, ...], steer_angle_cmd_rad: tuple[float, ...]
    ) -> tuple[list[float], list[float]]:
        """Advance every actuator; returns (wheel rates rad/s, steer angles rad)."""
        if len(wheel_rate_cmd_rad_s) != len(geometry.WHEELS):
            raise SimInputError(
                f"expected {len(geometry.WHEELS)} wheel rate commands, got {len(wheel_rate_cmd_rad_s)}"
            )
        if len(steer_angle_cmd_rad) != len(geometry.STEERED):
            raise SimInputError(
                f"expected {len(geometry.STEERED)} steer angle commands, got {len(steer_angle_cmd_rad)}"
            )
        rates = [d.update(dt_s, c) for d, c in zip(self.drives, wheel_rate_cmd_rad_s, strict=True)]
        angles = [s.update(dt_s, c) for s, c in zip(self.steers, steer_angle_cmd_rad, strict=True)]
        return rates, angles

    def wheel_steer_angles(self) -> list[float]:
        """Steer angle of each of the six wheels (rad); the middle wheels are fixed at 0."""
        by_corner = dict(zip(geometry.STEERED, (s.angle_rad for s in self.steers), strict=True))
        return [by_corner.get(w, 0.0) for w in geometry.WHEELS]

    def set_drive_stalled(self, wheel: str, stalled: bool) -> None:
        self.drives[geometry.WHEELS.index(wheel)].stalled = stalled

    def set_steer_stalled(self, corner: str, stalled: bool) -> None:
        self.steers[geometry.STEERED.index(corner)].stalled = stalled
