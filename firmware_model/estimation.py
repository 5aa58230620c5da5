"""Onboard pose estimate and wear counters, from what the rover itself senses (never ground truth).

Heading: integrated body z gyro rate (+z down, so a positive rate increases heading) over the IMU sample
times, as MSL integrates delta gyro at 8 Hz. Position: wheel odometry (the least-squares body motion of
kinematics.body_motion_from_wheels) along the mid-tick heading, with no knowledge of slip. In VO mode a
visual-odometry fix replaces the pose. Wear: cumulative |wheel rotation| over six drives and |steer
rotation| over four corners, in degrees, from the encoder deltas (paper Tables 1-2); steer through a
backlash of `steer_backlash_rad`, so a reading dithering by a count while the corner holds is not counted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from firmware_model import geometry, kinematics
from firmware_model.geometry import wrap_angle
from firmware_model.interface import Sensors, VoFix

MAX_IMU_GAP_S = 1.0
"""A gap between IMU samples longer than this (s) is not integrated into the heading."""


@dataclass
class WearCounters:
    """Cumulative actuator rotation (deg) since the model started, from the encoders."""

    wheel_deg: float = 0.0
    steer_deg: float = 0.0


@dataclass
class PoseEstimator:
    """Site-frame pose estimate (m, rad) updated once per control tick."""

    x_m: float = 0.0
    y_m: float = 0.0
    heading_rad: float = 0.0
    """Unwrapped: keeps counting past +-pi so turns of several revolutions can be tracked."""
    odometer_m: float = 0.0
    """Cumulative signed forward travel of the RNAV origin (m), from wheel odometry."""
    wear: WearCounters = field(default_factory=WearCounters)
    last_imu_time_s: float | None = None
    last_imu_rx_s: float | None = None
    """Control-tick time (s) at which the latest IMU packet arrived."""
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    wheel_rate_rad_s: list[float | None] = field(default_factory=lambda: [None] * len(geometry.WHEELS))
    """Per-wheel rate (rad/s) from this tick's encoder delta, None when unknown."""
    last_tick_s: float | None = None
    steer_backlash_rad: float = 0.0
    """A steer reading that moves back by no more than this (rad) from where the wear counter last
    counted is encoder dither, not rotation (ModelConfig.steer_wear_backlash_rad)."""
    _drive_angle: list[float | None] = field(default_factory=lambda: [None] * len(geometry.WHEELS))
    _steer_angle: list[float | None] = field(default_factory=lambda: [None] * len(geometry.STEERED))
    _steer_counted: list[float | None] = field(default_factory=lambda: [None] * len(geometry.STEERED))
    """Per corner, where the steer wear counter stands (rad): the reading less the backlash it has yet to
    take up (a play operator, so dither within the backlash is not counted)."""

    @property
    def steer_angles(self) -> tuple[float | None, ...]:
        """Latest measured corner angles (rad), None until a corner has reported."""
        return tuple(self._steer_angle)

    def update(self, sensors: Sensors, apply_vo: bool) -> list[VoFix]:
        """Fold one tick of sensors into the estimate; returns the VO fixes that were applied."""
        if sensors.testbed_restarted:
            self.rebaseline()
        heading_before = self.heading_rad
        for sample in sensors.imu:
            if self.last_imu_time_s is not None:
                dt = sample.time_s - self.last_imu_time_s
                if 0.0 < dt <= MAX_IMU_GAP_S:
                    self.heading_rad += sample.gyro_rad_s[2] * dt
            self.last_imu_time_s = sample.time_s
            self.last_imu_rx_s = sensors.time_s
            self.roll_rad = sample.roll_rad
            self.pitch_rad = sample.pitch_rad

        steer_prev = list(self._steer_angle)
        for i, status in enumerate(sensors.steer):
            if status is None:
                continue
            self._count_steer(i, status.angle_rad)
            self._steer_angle[i] = status.angle_rad

        dt_tick = None if self.last_tick_s is None else sensors.time_s - self.last_tick_s
        self.last_tick_s = sensors.time_s
        travel: list[float | None] = []
        for i, status in enumerate(sensors.drive):
            self.wheel_rate_rad_s[i] = None
            if status is None:
                self._drive_angle[i] = None  # re-baseline when it speaks again
                travel.append(None)
                continue
            previous = self._drive_angle[i]
            self._drive_angle[i] = status.angle_rad
            if previous is None:
                travel.append(None)
                continue
            delta = status.angle_rad - previous
            if dt_tick is not None and dt_tick > 0.0:
                self.wheel_rate_rad_s[i] = delta / dt_tick
            self.wear.wheel_deg += math.degrees(abs(delta))
            travel.append(delta * geometry.WHEEL_RADIUS_M)

        # Mid-tick steer angles: the wheels rolled while the corners moved between the two readings.
        steer_mid = tuple(
            None if now is None else (now if before is None else 0.5 * (now + before))
            for now, before in zip(self._steer_angle, steer_prev, strict=True)
        )
        forward_m, _ = kinematics.body_motion_from_wheels(tuple(travel), steer_mid)
        mid_heading = 0.5 * (heading_before + self.heading_rad)
        self.x_m += forward_m * math.cos(mid_heading)
        self.y_m += forward_m * math.sin(mid_heading)
        self.odometer_m += forward_m

        applied: list[VoFix] = []
        if apply_vo:
            for fix in sensors.vo_fixes:
                self.x_m = fix.x_m
                self.y_m = fix.y_m
                self.heading_rad += wrap_angle(fix.heading_rad - self.heading_rad)
                applied.append(fix)
        return applied

    def _count_steer(self, corner: int, angle_rad: float) -> None:
        """Add a corner's steer rotation to the wear counter, past the backlash (a play operator)."""
        counted = self._steer_counted[corner]
        if counted is None:
            self._steer_counted[corner] = angle_rad
            return
        band = self.steer_backlash_rad
        if angle_rad > counted + band:
            moved, self._steer_counted[corner] = angle_rad - band - counted, angle_rad - band
        elif angle_rad < counted - band:
            moved, self._steer_counted[corner] = counted - band - angle_rad, angle_rad + band
        else:
            return
        self.wear.steer_deg += math.degrees(moved)

    def rebaseline(self) -> None:
        """Forget the previous encoder, steer and IMU readings: the next ones start new series."""
        self._drive_angle = [None] * len(geometry.WHEELS)
        self._steer_angle = [None] * len(geometry.STEERED)
        self._steer_counted = [None] * len(geometry.STEERED)
        self.wheel_rate_rad_s = [None] * len(geometry.WHEELS)
        self.last_imu_time_s = None
        self.last_tick_s = None

    def to_rover(self, site_x_m: float, site_y_m: float) -> tuple[float, float]:
        """A site point (m) in the current rover frame (m)."""
        dx, dy = site_x_m - self.x_m, site_y_m - self.y_m
        c, s = math.cos(self.heading_rad), math.sin(self.heading_rad)
        return c * dx + s * dy, -s * dx + c * dy
