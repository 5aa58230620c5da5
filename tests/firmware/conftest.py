"""A simple in-process kinematic plant for closed-loop tests of the firmware model (not flight software).

The plant integrates the rigid-body motion implied by the actual wheel rates and corner angles, slews the
corners at a bounded rate and the wheels at a bounded acceleration, and reports encoders, steer angles and
one IMU packet per tick, exactly as the emulator would. `slip` scales the true body motion against the wheel
rotation (0.1 = the ground moves 10 % less than the wheels roll), which the onboard odometry cannot know.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import pytest

from firmware_model import geometry, kinematics
from firmware_model.executive import MobilityModel
from firmware_model.interface import (
    DriveStatus,
    ImuSample,
    Obstacle,
    Sensors,
    Setpoints,
    SteerStatus,
    UmbilicalStatus,
    VoFix,
)


@dataclass
class KinematicPlant:
    """Truth pose (site frame, m, rad), actuators and the sensors they produce."""

    x: float = 0.0
    y: float = 0.0
    heading: float = 0.0
    slip: float = 0.0
    steer_rate_rad_s: float = math.radians(10.0)
    wheel_accel_rad_s2: float = 0.5
    tick: int = 0
    wheel_angle: list[float] = field(default_factory=lambda: [0.0] * 6)
    wheel_rate: list[float] = field(default_factory=lambda: [0.0] * 6)
    steer_angle: list[float] = field(default_factory=lambda: [0.0] * 4)
    stalled_wheel: int | None = None
    silent_drive: int | None = None
    imu_silent: bool = False
    tilt_rad: float = 0.0
    hazards: tuple[Obstacle, ...] = ()
    umbilical: UmbilicalStatus | None = None
    vo_fixes: tuple[VoFix, ...] = ()
    steer_stuck: int | None = None
    last_yaw_rate: float = 0.0
    drive_current_a: float = 1.0
    drive_faults: frozenset[str] = frozenset()
    steer_faults: frozenset[str] = frozenset()

    @property
    def time_s(self) -> float:
        return self.tick * geometry.CONTROL_TICK_S

    def sensors(self) -> Sensors:
        drive = tuple(
            None if i == self.silent_drive
            else DriveStatus(self.wheel_angle[i], self.wheel_rate[i], self.drive_current_a,
                             self.drive_faults)
            for i in range(6))
        steer = tuple(SteerStatus(a, 0.5, self.steer_faults) for a in self.steer_angle)
        imu = () if self.imu_silent else (
            ImuSample(self.time_s, (0.0, 0.0, self.last_yaw_rate), (0.0, 0.0, 9.81), self.tilt_rad, 0.0),)
        fixes, self.vo_fixes = self.vo_fixes, ()
        return Sensors(self.time_s, self.tick, drive, steer, imu, self.umbilical, self.hazards, fixes)

    def step(self, sp: Setpoints) -> None:
        dt = geometry.CONTROL_TICK_S
        if not sp.estop:
            for i in range(4):
                if not sp.steer_enable[i] or i == self.steer_stuck:
                    continue
                err = sp.steer_angle_rad[i] - self.steer_angle[i]
                limit = self.steer_rate_rad_s * dt
                self.steer_angle[i] += max(-limit, min(limit, err))
        old_rates = list(self.wheel_rate)
        for i in range(6):
            target = sp.drive_rate_rad_s[i] if sp.drive_enable[i] and not sp.estop else 0.0
            if i == self.stalled_wheel:
                target = 0.0
            limit = self.wheel_accel_rad_s2 * dt
            self.wheel_rate[i] += max(-limit, min(limit, target - self.wheel_rate[i]))
        travel = tuple(0.5 * (a + b) * dt * geometry.WHEEL_RADIUS_M
                       for a, b in zip(old_rates, self.wheel_rate, strict=True))
        for i in range(6):
            self.wheel_angle[i] += 0.5 * (old_rates[i] + self.wheel_rate[i]) * dt
        forward, dh = kinematics.body_motion_from_wheels(travel, tuple(self.steer_angle))
        forward *= 1.0 - self.slip
        dh *= 1.0 - self.slip
        mid = self.heading + 0.5 * dh
        self.x += forward * math.cos(mid)
        self.y += forward * math.sin(mid)
        self.heading += dh
        self.last_yaw_rate = dh / dt
        self.tick += 1


def run_until_idle(model: MobilityModel, plant: KinematicPlant, max_ticks: int = 20000) -> list:
    """Tick model and plant together until the model has nothing active or queued; returns all events."""
    events = []
    for _ in range(max_ticks):
        sp, ev = model.tick(plant.sensors())
        events.extend(ev)
        plant.step(sp)
        t = model.telemetry()
        if t["active"] is None and not t["queue"]:
            sp, ev = model.tick(plant.sensors())
            events.extend(ev)
            plant.step(sp)
            return events
    raise AssertionError(f"model still busy after {max_ticks} ticks: {model.telemetry()['active']}")


@pytest.fixture
def plant() -> KinematicPlant:
    return KinematicPlant()


@pytest.fixture
def make_plant():
    return KinematicPlant


@pytest.fixture
def run():
    return run_until_idle
