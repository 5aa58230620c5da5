"""Kinematics (steer angles, wheel rates, speed scaling, odometry inverse) and the onboard estimator."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_model import geometry, kinematics
from firmware_model.estimation import PoseEstimator
from firmware_model.interface import DriveStatus, ImuSample, Sensors, SteerStatus, VoFix


def test_turn_in_place_configuration_is_perpendicular_to_each_radius():
    cmd = kinematics.turn_in_place_wheel_command(0.01)
    assert cmd.steer_rad == tuple(geometry.TURN_IN_PLACE_STEER_RAD[n] for n in geometry.STEERED)
    for name, rate in zip(geometry.WHEELS, cmd.drive_rate_rad_s, strict=True):
        px, py = geometry.WHEEL_POSITION_M[name]
        assert abs(rate) == pytest.approx(0.01 * math.hypot(px, py) / geometry.WHEEL_RADIUS_M)
    # Positive yaw (toward +y): left wheels roll forward, right wheels backward.
    assert cmd.drive_rate_rad_s[0] > 0 and cmd.drive_rate_rad_s[3] < 0


def test_straight_drive_has_zero_steer_and_equal_rates():
    cmd = kinematics.arc_wheel_command(0.0, -0.03)
    assert cmd.steer_rad == (0.0,) * 4
    assert cmd.drive_rate_rad_s == pytest.approx((-0.03 / geometry.WHEEL_RADIUS_M,) * 6)


@settings(max_examples=250, deadline=None)
@given(curvature=st.floats(-3.0, 3.0), speed=st.floats(-1.0, 1.0).filter(lambda v: abs(v) > 1e-3))
def test_no_wheel_exceeds_the_top_rate_and_the_fastest_is_at_it(curvature, speed):
    cmd = kinematics.arc_wheel_command(curvature, speed)
    fastest = max(map(abs, cmd.drive_rate_rad_s))
    assert fastest <= geometry.TOP_WHEEL_RATE_RAD_S * (1 + 1e-12)
    if abs(speed) >= kinematics.max_arc_speed(curvature):
        assert fastest == pytest.approx(geometry.TOP_WHEEL_RATE_RAD_S, rel=1e-9)


@settings(max_examples=250, deadline=None)
@given(curvature=st.floats(-3.0, 3.0), travel=st.floats(-0.01, 0.01))
def test_odometry_inverts_the_wheel_command(curvature, travel):
    """Rolling every wheel as commanded for an arc gives back the arc's travel and heading change."""
    speed = min(0.01, kinematics.max_arc_speed(curvature))
    cmd = kinematics.arc_wheel_command(curvature, speed)
    wheel_travel = tuple(r * geometry.WHEEL_RADIUS_M * travel / speed for r in cmd.drive_rate_rad_s)
    forward, dh = kinematics.body_motion_from_wheels(wheel_travel, cmd.steer_rad)
    assert forward == pytest.approx(travel, abs=1e-12)
    assert dh == pytest.approx(travel * curvature, abs=1e-12)


def test_turn_in_place_odometry_has_no_forward_travel():
    cmd = kinematics.turn_in_place_wheel_command(0.02)
    forward, dh = kinematics.body_motion_from_wheels(
        tuple(r * geometry.WHEEL_RADIUS_M for r in cmd.drive_rate_rad_s), cmd.steer_rad)
    assert forward == pytest.approx(0.0, abs=1e-12) and dh == pytest.approx(0.02)


def test_steer_limit_band_around_the_corner_wheels():
    """Arcs centred near a corner's y need almost 90 deg of steer: radius 1.0 m is refused, 0.5 m is not."""
    assert not kinematics.curvature_feasible(1.0)
    assert kinematics.curvature_feasible(2.0) and kinematics.curvature_feasible(0.2)
    assert kinematics.max_steer_for_curvature(1.0) > geometry.STEER_LIMIT_RAD


def _sensors(t, angles, steer=(0.0,) * 4, gyro_z=0.0, vo=()):
    return Sensors(t, int(t / 0.125), tuple(DriveStatus(a, 0.0, 0.0) for a in angles),
                   tuple(SteerStatus(s, 0.0) for s in steer),
                   (ImuSample(t, (0.0, 0.0, gyro_z), (0.0, 0.0, 9.81)),), vo_fixes=vo)


def test_estimator_integrates_gyro_and_wheel_odometry_and_counts_wear():
    est = PoseEstimator()
    est.update(_sensors(0.0, (0.0,) * 6), apply_vo=False)
    # 1 rad of every wheel = 0.25 m straight ahead, no gyro.
    est.update(_sensors(0.125, (1.0,) * 6), apply_vo=False)
    assert (est.x_m, est.y_m, est.heading_rad) == pytest.approx((0.25, 0.0, 0.0))
    # Turn 0.1 rad/s for one tick: heading from the gyro (+z down: positive increases heading).
    est.update(_sensors(0.25, (1.0,) * 6, gyro_z=0.1), apply_vo=False)
    assert est.heading_rad == pytest.approx(0.0125)
    assert est.wear.wheel_deg == pytest.approx(6 * math.degrees(1.0))
    est.update(_sensors(0.375, (1.0,) * 6, steer=(0.1, -0.1, 0.2, 0.0)), apply_vo=False)
    assert est.wear.steer_deg == pytest.approx(math.degrees(0.4))


def test_estimator_applies_vo_only_when_asked():
    est = PoseEstimator()
    fix = (VoFix(0.0, 3.0, 4.0, -3.0),)
    est.update(_sensors(0.0, (0.0,) * 6, vo=fix), apply_vo=False)
    assert (est.x_m, est.y_m) == (0.0, 0.0)
    assert est.update(_sensors(0.125, (0.0,) * 6, vo=fix), apply_vo=True) == list(fix)
    assert (est.x_m, est.y_m) == (3.0, 4.0)
    assert math.remainder(est.heading_rad + 3.0, 2 * math.pi) == pytest.approx(0.0)


def test_silent_wheel_is_rebaselined_not_counted_twice():
    est = PoseEstimator()
    est.update(_sensors(0.0, (0.0,) * 6), apply_vo=False)
    s = _sensors(0.125, (1.0,) * 6)
    est.update(Sensors(s.time_s, s.tick, (None,) + s.drive[1:], s.steer, s.imu), apply_vo=False)
    est.update(_sensors(0.25, (2.0,) * 6), apply_vo=False)
    # LF's rotation while silent is neither guessed nor counted twice: 5 wheels x 1 rad, twice.
    assert est.wear.wheel_deg == pytest.approx(math.degrees(10.0))
