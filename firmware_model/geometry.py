"""Curiosity mobility geometry and VSTB limits: the one place these numbers live.

Rover frame is MSL RNAV: +x forward, +y right (starboard), +z down, origin on the
ground under the turn-in-place axis (on the middle-wheel axle line). Heading is
measured from +x toward +y. Wheel positions come from Project Chrono's Curiosity
model and agree with the paper's Table 1 (373.8 deg of steer per turn in place is
2 x (2 x 48.1 + 2 x 45.3)). The emulator builds its rover from these same numbers.
"""

from __future__ import annotations

import math

TWO_PI = 2.0 * math.pi

WHEELS: tuple[str, ...] = ("LF", "LM", "LR", "RF", "RM", "RR")
"""Drive wheels in CAN order: left front, middle, rear; right front, middle, rear."""

STEERED: tuple[str, ...] = ("LF", "LR", "RF", "RR")
"""Steered corners in CAN order; the middle wheels do not steer."""

WHEEL_RADIUS_M = 0.25

WHEEL_POSITION_M: dict[str, tuple[float, float]] = {
    "LF": (1.184, -1.063),
    "LM": (0.0, -1.194),
    "LR": (-1.074, -1.063),
    "RF": (1.184, 1.063),
    "RM": (0.0, 1.194),
    "RR": (-1.074, 1.063),
}
"""Wheel centres in RNAV (x forward, y right), metres, projected on the ground."""

TURN_IN_PLACE_STEER_RAD: dict[str, float] = {
    "LF": math.radians(48.1),
    "LR": math.radians(-45.3),
    "RF": math.radians(-48.1),
    "RR": math.radians(45.3),
}
"""Corner steer angles (rad, positive turns the wheel toward +y) of the turn-in-place
configuration: each wheel perpendicular to its radius from the RNAV origin."""

STEER_LIMIT_RAD = math.radians(85.0)
TOP_SPEED_M_S = 0.042
"""VSTB top speed at the rover (4.2 cm/s, paper section 6)."""

TOP_WHEEL_RATE_RAD_S = TOP_SPEED_M_S / WHEEL_RADIUS_M
IMU_RATE_HZ = 8.0
"""MSL integrates delta gyro at 8 Hz (paper section 1)."""
IMU_GYRO_RANGE_RAD_S = math.radians(1000.0)
"""Full-scale angular rate (rad/s) of the rover's IMU (an LN-200S-class gyro, +-1000 deg/s): a reading
beyond it is not a measurement, and the gateway and the estimate drop it."""

CONTROL_TICK_S = 0.125
"""One control tick of the mobility model and the emulator in lockstep (8 Hz, one IMU packet a tick)."""

ROVER_MASS_KG = 900.0

# --- Command argument limits (the flight software rejects anything outside these) ---

MAX_ARC_LENGTH_M = 50.0
"""Largest |arc length| (m) one ARC / ARC_UNTIL / ARC_TO / ARC_UNTIL_TO may command."""

MAX_DELTA_HEADING_RAD = 4.0 * math.pi
"""Largest |heading change| (rad) of one arc or relative turn: two revolutions."""

MAX_DISC_M = 50.0
"""Largest waydisc, standoff or GO_TO tolerance radius (m)."""

MIN_GO_TO_TOLERANCE_M = 0.1
"""Smallest GO_TO tolerance (m): GO_TO does no fine positioning."""

MAX_SITE_COORD_M = 1000.0
"""Largest |x| or |y| (m) of a goal in the site frame."""

MAX_HEADING_RAD = TWO_PI
"""Largest |absolute heading| (rad) TURN_TO accepts."""

MAX_DEADBAND_RAD = math.pi
"""Largest TURN_TO / ARC_UNTIL_TO deadband (rad)."""

ROVER_FOOTPRINT_M: tuple[float, float, float, float] = (
    min(x for x, _ in WHEEL_POSITION_M.values()) - WHEEL_RADIUS_M,
    max(x for x, _ in WHEEL_POSITION_M.values()) + WHEEL_RADIUS_M,
    min(y for _, y in WHEEL_POSITION_M.values()) - WHEEL_RADIUS_M,
    max(y for _, y in WHEEL_POSITION_M.values()) + WHEEL_RADIUS_M,
)
"""Rover footprint in RNAV (x_min, x_max, y_min, y_max), m: the wheel centres grown by a wheel radius."""


def wrap_angle(angle_rad: float) -> float:
    """Angle (rad) wrapped into (-pi, pi]: the heading convention of every frame here."""
    wrapped = math.remainder(angle_rad, TWO_PI)
    return math.pi if wrapped == -math.pi else wrapped
