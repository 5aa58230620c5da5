"""The plant interface both rover models implement, and the frame helpers they share.

Frames (DESIGN.md): site frame x north, y east, z down; rover body frame RNAV x forward, y right,
z down. Attitude is ZYX Euler (heading about z, then pitch about y, then roll about x), so pitch is
positive nose up and roll positive right side down, as on MSL.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

from firmware_model.interface import UmbilicalStatus
from vstb_sim.umbilical import Umbilical

if TYPE_CHECKING:
    from vstb_sim.actuators import ActuatorBank

GRAVITY_M_S2 = 9.80665
"""The VSTB drives on Earth."""

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class PlantState:
    """Ground truth after one plant step. Only the emulator sees it; the firmware never does."""

    time_s: float
    x_m: float
    y_m: float
    z_m: float
    """Height of the RNAV origin in the site frame (m, z down: negative above the site datum)."""
    heading_rad: float
    roll_rad: float
    pitch_rad: float
    velocity_site_m_s: Vec3
    body_rate_rad_s: Vec3
    """Instantaneous angular rate in RNAV (p, q, r), rad/s."""
    mean_body_rate_rad_s: Vec3
    """Mean angular rate over the last step (what a delta-gyro integrates), rad/s."""
    specific_force_m_s2: Vec3
    """Mean (acceleration - gravity) over the last step in RNAV: what an accelerometer reads (m/s^2)."""
    wheel_angle_rad: tuple[float, ...]
    """Cumulative wheel rotation per wheel (rad), in `geometry.WHEELS` order."""
    wheel_rate_rad_s: tuple[float, ...]
    wheel_torque_nm: tuple[float, ...]
    """Drive load torque per wheel (N m), for the current model."""
    steer_angle_rad: tuple[float, ...]
    """Per steered corner (rad), in `geometry.STEERED` order."""
    steer_rate_rad_s: tuple[float, ...]
    wheel_slip: tuple[float, ...]
    """Longitudinal slip per wheel: (r*omega - v) / max(|r*omega|, |v|), 0 when both are ~0."""
    wheel_contact: tuple[bool, ...]
    umbilical: UmbilicalStatus


class Plant(Protocol):
    """A rover model stepped by the emulator. Both plants share the actuator module."""

    umbilical: Umbilical

    def step(
        self, dt_s: float, wheel_rate_cmd_rad_s: tuple[float, ...], steer_angle_cmd_rad: tuple[float, ...]
    ) -> PlantState:
        """Advance by `dt_s` with the given per-wheel rate (rad/s) and per-corner angle (rad) commands."""
        ...

    def state(self) -> PlantState:
        """The state after the last step (or the initial state)."""
        ...

    def set_drive_stalled(self, wheel: str, stalled: bool) -> None: ...

    def set_steer_stalled(self, corner: str, stalled: bool) -> None: ...

    def move_anchor(self, x_m: float, y_m: float) -> None: ...

    def close(self) -> None: ...


class PlantBase:
    """The Plant methods that only pass through to the shared actuators and umbilical.

    A plant sets `self._state`, `self.actuators` and `self.umbilical`, and provides `step` and `close`.
    """

    _state: PlantState
    actuators: ActuatorBank
    umbilical: Umbilical

    def state(self) -> PlantState:
        return self._state

    def set_drive_stalled(self, wheel: str, stalled: bool) -> None:
        self.actuators.set_drive_stalled(wheel, stalled)

    def set_steer_stalled(self, corner: str, stalled: bool) -> None:
        self.actuators.set_steer_stalled(corner, stalled)

    def move_anchor(self, x_m: float, y_m: float) -> None:
        self.umbilical.move_anchor(x_m, y_m)


def rotation_body_to_site(heading_rad: float, pitch_rad: float, roll_rad: float) -> list[list[float]]:
    """R such that v_site = R @ v_body, for ZYX Euler angles."""
    cy, sy = math.cos(heading_rad), math.sin(heading_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    return [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]


def site_to_body(vec_site: Vec3, heading_rad: float, pitch_rad: float, roll_rad: float) -> Vec3:
    """Express a site-frame vector in RNAV (R transposed)."""
    r = rotation_body_to_site(heading_rad, pitch_rad, roll_rad)
    return (
        r[0][0] * vec_site[0] + r[1][0] * vec_site[1] + r[2][0] * vec_site[2],
        r[0][1] * vec_site[0] + r[1][1] * vec_site[1] + r[2][1] * vec_site[2],
        r[0][2] * vec_site[0] + r[1][2] * vec_site[1] + r[2][2] * vec_site[2],
    )


def euler_rates_to_body(
    roll_rad: float, pitch_rad: float, roll_dot: float, pitch_dot: float, heading_dot: float
) -> Vec3:
    """Body rates (p, q, r) in rad/s from ZYX Euler angle rates."""
    sr, cr = math.sin(roll_rad), math.cos(roll_rad)
    sp, cp = math.sin(pitch_rad), math.cos(pitch_rad)
    return (
        roll_dot - heading_dot * sp,
        pitch_dot * cr + heading_dot * sr * cp,
        -pitch_dot * sr + heading_dot * cr * cp,
    )


def specific_force_body(accel_site_m_s2: Vec3, heading_rad: float, pitch_rad: float, roll_rad: float) -> Vec3:
    """Accelerometer reading in RNAV: (a - g) with g = +GRAVITY along site +z (down)."""
    f_site = (accel_site_m_s2[0], accel_site_m_s2[1], accel_site_m_s2[2] - GRAVITY_M_S2)
    return site_to_body(f_site, heading_rad, pitch_rad, roll_rad)


def longitudinal_slip(rolling_speed_m_s: float, ground_speed_m_s: float, eps_m_s: float = 1e-4) -> float:
    """Slip ratio in [-1, 1]: positive when the wheel turns faster than the ground goes by."""
    scale = max(abs(rolling_speed_m_s), abs(ground_speed_m_s))
    if scale < eps_m_s:
        return 0.0
    return (rolling_speed_m_s - ground_speed_m_s) / scale
