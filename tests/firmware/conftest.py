"""A simple in-process kinematic plant for closed-loop tests of the firmware model (not flight software).

The plant integrates the rigid-body motion implied by the actual wheel rates and corner angles, slews the
corners at a bounded rate and the wheels at a bounded acceleration, and reports encoders, steer angles and
one IMU packet per tick, exactly as the emulator would. `slip` scales the true body motion against the wheel
rotation (0.1 = the ground moves 10 % less than the wheels roll), which the onboard odometry cannot know.

Its body motion is written here, apart from the firmware: `rigid_body_motion` fits forward, lateral and yaw
motion to every wheel contact point's rolling constraint (numpy least squares, three unknowns), where the
onboard odometry (`kinematics.body_motion_from_wheels`, used by the estimator) solves its own two-unknown
normal equations. An odometry error therefore shows up in these closed-loop tests instead of cancelling.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest

from firmware_model import geometry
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


def rigid_body_motion(travel_m: tuple[float, ...], steer_rad: tuple[float, ...]
                      ) -> tuple[float, float, float]:
    """(forward m, lateral m, heading change rad) of the rigid body whose wheels rolled `travel_m` (WHEELS
    order) with the corners at `steer_rad` (STEERED order; middle wheels fixed straight).

    A body motion (dx, dy, dh) moves the contact point at (px, py) by (dx - dh py, dy + dh px); the wheel
    rolls the component of that along its heading (cos s, sin s). Six such equations, least squares.
    """
    steer = dict(zip(geometry.STEERED, steer_rad, strict=True))
    rows, rhs = [], []
    for name, travel in zip(geometry.WHEELS, travel_m, strict=True):
        px, py = geometry.WHEEL_POSITION_M[name]
        c, s = math.cos(steer.get(name, 0.0)), math.sin(steer.get(name, 0.0))
        rows.append((c, s, px * s - py * c))
        rhs.append(travel)
    solution, *_ = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)
    return float(solution[0]), float(solution[1]), float(solution[2])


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
        motion = rigid_body_motion(travel, tuple(self.steer_angle))
        forward, lateral, dh = (v * (1.0 - self.slip) for v in motion)
        mid = self.heading + 0.5 * dh
        self.x += forward * math.cos(mid) - lateral * math.sin(mid)
        self.y += forward * math.sin(mid) + lateral * math.cos(mid)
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
