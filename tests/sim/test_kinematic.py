"""The kinematic plant's body twist from its six wheels: the closed-form least squares against numpy's
SVD solution of the same 12 equations, and two motions whose twist is known exactly."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_model import geometry
from vstb_sim.kinematic import solve_twist

WHEEL_XY = [geometry.WHEEL_POSITION_M[w] for w in geometry.WHEELS]
ANGLE = st.floats(-math.pi / 2, math.pi / 2, allow_nan=False)
SPEED = st.floats(-0.2, 0.2, allow_nan=False)


def _lstsq(steer: list[float], speed: list[float]) -> tuple[float, float, float]:
    rows, values = [], []
    for (x, y), delta, v in zip(WHEEL_XY, steer, speed, strict=True):
        c, s = math.cos(delta), math.sin(delta)
        rows += [(c, s, -c * y + s * x), (-s, c, s * y + c * x)]
        values += [v, 0.0]
    sol, *_ = np.linalg.lstsq(np.array(rows), np.array(values), rcond=None)
    return float(sol[0]), float(sol[1]), float(sol[2])


@settings(max_examples=300, deadline=None)
@given(st.lists(ANGLE, min_size=6, max_size=6), st.lists(SPEED, min_size=6, max_size=6))
def test_the_closed_form_twist_equals_the_svd_least_squares(steer: list[float], speed: list[float]) -> None:
    got, want = solve_twist(steer, speed), _lstsq(steer, speed)
    assert all(math.isclose(g, w, rel_tol=1e-9, abs_tol=1e-12) for g, w in zip(got, want, strict=True))


def test_straight_wheels_drive_straight_and_a_turn_in_place_only_turns() -> None:
    vx, vy, w = solve_twist([0.0] * 6, [0.05] * 6)
    assert math.isclose(vx, 0.05, rel_tol=1e-12) and abs(vy) < 1e-15 and abs(w) < 1e-15
    yaw_rate = 0.1  # rad/s about the RNAV origin: each wheel rolls along its circle, speed = rate x radius
    steer, speed = [], []
    for x, y in WHEEL_XY:
        delta = math.atan2(x, -y)  # the heading of the contact point's velocity (-w*y, w*x)
        v = yaw_rate * math.hypot(x, y)
        if delta > math.pi / 2:
            delta, v = delta - math.pi, -v
        elif delta < -math.pi / 2:
            delta, v = delta + math.pi, -v
        steer.append(delta)
        speed.append(v)
    vx, vy, w = solve_twist(steer, speed)
    assert abs(vx) < 1e-12 and abs(vy) < 1e-12 and math.isclose(w, yaw_rate, rel_tol=1e-9)
