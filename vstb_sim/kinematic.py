"""The kinematic plant: the rover moves exactly as its wheels roll (no pybullet).

Each wheel's contact point must move along its rolling direction at r*omega (times 1 - slip) and not
at all sideways. With six wheels that is twelve equations for the body twist (vx, vy, yaw rate); the
plant takes their least-squares solution, which is exact when the steering is consistent (Ackermann
about one centre, as the firmware commands) and a fair compromise when it is not (a stalled corner
scrubs). Elevation, roll and pitch follow the terrain under the wheels. The umbilical blocks outward
motion at the cable limit. Slip appears only if asked (`slip`, or `sand_slip` inside sand patches).
Two calibration errors the flight software never sees can be given: `wheel_radius_error` (every wheel
rolls on `(1 + error)` times the nominal radius) and `steer_offset_rad` (each corner's wheel points that
much off the angle its encoder reports, geometry.STEERED order).
"""

from __future__ import annotations

import math

from firmware_model import geometry
from firmware_model.geometry import wrap_angle
from vstb_sim.actuators import ActuatorBank, ActuatorLimits
from vstb_sim.errors import SimInputError
from vstb_sim.plant import (
    GRAVITY_M_S2,
    PlantBase,
    PlantState,
    euler_rates_to_body,
    longitudinal_slip,
    specific_force_body,
)
from vstb_sim.terrain import Terrain, fit_stance, make_terrain
from vstb_sim.umbilical import Umbilical

_WHEEL_XY: tuple[tuple[float, float], ...] = tuple(geometry.WHEEL_POSITION_M[w] for w in geometry.WHEELS)
ROLLING_RESISTANCE = 0.05
"""Rolling resistance on firm ground as a fraction of the wheel load (for the current model)."""
TRACTION_COEFFICIENT = 0.6
"""Traction the wheels can push with against a taut cable, fraction of the rover's weight."""
MAX_WHEEL_RADIUS_ERROR = 0.5
"""A wheel-radius error (fraction) beyond this is not a calibration error but a different rover."""
MAX_STEER_OFFSET_RAD = 0.5
"""A steer offset beyond this (rad, ~29 deg) is a broken actuator, not a calibration error."""


def check_calibration(plant: str, wheel_radius_error: float, steer_offset_rad: tuple[float, ...]) -> None:
    """SimInputError naming `plant` and the field unless the calibration errors are plausible ones
    (both plants take them)."""
    if not (math.isfinite(wheel_radius_error) and abs(wheel_radius_error) < MAX_WHEEL_RADIUS_ERROR):
        raise SimInputError(
            f"{plant} wheel_radius_error must be within +-{MAX_WHEEL_RADIUS_ERROR}, "
            f"got {wheel_radius_error!r}"
        )
    if len(steer_offset_rad) != len(geometry.STEERED) or not all(
        math.isfinite(v) and abs(v) <= MAX_STEER_OFFSET_RAD for v in steer_offset_rad
    ):
        raise SimInputError(
            f"{plant} steer_offset_rad must be {len(geometry.STEERED)} angles within "
            f"+-{MAX_STEER_OFFSET_RAD} rad, got {steer_offset_rad!r}"
        )


def wheel_commands_for_arc(
    speed_m_s: float, curvature_1_m: float
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Wheel rates (rad/s, six) and corner steer angles (rad, four) that drive an arc about one centre.

    `speed_m_s` is the speed of the RNAV origin (negative backward); positive curvature turns right
    (heading increases). If a wheel would exceed the top rate, all are slowed alike. A helper for
    tests and benchmarks: the firmware computes its own.
    """
    yaw_rate = speed_m_s * curvature_1_m
    return _commands_for_twist(speed_m_s, yaw_rate)


def wheel_commands_for_turn(yaw_rate_rad_s: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Wheel rates and steer angles for a turn in place about the RNAV origin (positive turns right)."""
    return _commands_for_twist(0.0, yaw_rate_rad_s)


def _commands_for_twist(vx_m_s: float, yaw_rate_rad_s: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
    rates: list[float] = []
    steer: dict[str, float] = {}
    for wheel in geometry.WHEELS:
        x, y = geometry.WHEEL_POSITION_M[wheel]
        vx, vy = vx_m_s - yaw_rate_rad_s * y, yaw_rate_rad_s * x
        speed = math.hypot(vx, vy)
        delta = math.atan2(vy, vx) if speed > 1e-12 else 0.0
        if delta > math.pi / 2:
            delta, speed = delta - math.pi, -speed
        elif delta < -math.pi / 2:
            delta, speed = delta + math.pi, -speed
        if wheel in geometry.STEERED:
            steer[wheel] = delta
        rates.append(speed / geometry.WHEEL_RADIUS_M)
    fastest = max(abs(rate) for rate in rates)
    if fastest > geometry.TOP_WHEEL_RATE_RAD_S:  # slow every wheel alike so the arc keeps its shape
        rates = [rate * geometry.TOP_WHEEL_RATE_RAD_S / fastest for rate in rates]
    return tuple(rates), tuple(steer[c] for c in geometry.STEERED)


def solve_twist(wheel_steer_rad: list[float], rolling_speed_m_s: list[float]) -> tuple[float, float, float]:
    """Least-squares body twist (vx, vy in m/s RNAV, yaw rate rad/s) from the six wheel constraints.

    Each wheel's contact point moves at (vx - w*y, vy + w*x): its along-track component is the wheel's
    rolling speed, its lateral one is 0 (12 equations, 3 unknowns). Solved by the 3 x 3 normal equations
    in closed form (every tick: numpy's SVD lstsq cost ~5 % of the emulator's CPU for this); the six
    wheel positions keep them well conditioned.
    """
    sxx = sxy = sxw = syy = syw = sww = bx = by = bw = 0.0
    for i, (delta, speed) in enumerate(zip(wheel_steer_rad, rolling_speed_m_s, strict=True)):
        x, y = _WHEEL_XY[i]
        c, s = math.cos(delta), math.sin(delta)
        # the wheel's two rows: (c, s, along_w) . twist = speed, (-s, c, lateral_w) . twist = 0
        along_w, lateral_w = -c * y + s * x, s * y + c * x
        sxx += c * c + s * s
        sxy += c * s - s * c
        sxw += c * along_w - s * lateral_w
        syy += s * s + c * c
        syw += s * along_w + c * lateral_w
        sww += along_w * along_w + lateral_w * lateral_w
        bx, by, bw = bx + c * speed, by + s * speed, bw + along_w * speed
    ata = ((sxx, sxy, sxw), (sxy, syy, syw), (sxw, syw, sww))
    d = _det3(ata)
    rhs = (bx, by, bw)
    twist = [_det3(tuple(tuple(rhs[r] if col == k else ata[r][col] for col in range(3)) for r in range(3)))
             / d for k in range(3)]
    return twist[0], twist[1], twist[2]


def _det3(m: tuple[tuple[float, ...], ...]) -> float:
    return (m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]))


class KinematicPlant(PlantBase):
    """Rolling without slip (unless asked), on the terrain's surface, held by the umbilical."""

    def __init__(
        self,
        terrain: Terrain | None = None,
        *,
        start: tuple[float, float, float] = (0.0, 0.0, 0.0),
        umbilical: Umbilical | None = None,
        limits: ActuatorLimits | None = None,
        slip: float = 0.0,
        sand_slip: float = 0.0,
        mass_kg: float = geometry.ROVER_MASS_KG,
        wheel_radius_error: float = 0.0,
        steer_offset_rad: tuple[float, ...] = (0.0,) * len(geometry.STEERED),
    ) -> None:
        for name, value in (("slip", slip), ("sand_slip", sand_slip)):
            if not (0.0 <= value < 1.0):
                raise SimInputError(f"KinematicPlant {name} must be in [0, 1), got {value!r}")
        check_calibration("KinematicPlant", wheel_radius_error, steer_offset_rad)
        self.wheel_radius_m = geometry.WHEEL_RADIUS_M * (1.0 + wheel_radius_error)
        offsets = dict(zip(geometry.STEERED, steer_offset_rad, strict=True))
        self._steer_offset = tuple(offsets.get(w, 0.0) for w in geometry.WHEELS)
        self.terrain = terrain or make_terrain("flat")
        self.umbilical = umbilical or Umbilical()
        self.actuators = ActuatorBank(limits or ActuatorLimits())
        self.slip = slip
        self.sand_slip = sand_slip
        self.mass_kg = mass_kg
        self._t = 0.0
        self._x, self._y, self._heading = float(start[0]), float(start[1]), float(start[2])
        self._wheel_angle = [0.0] * 6
        self._velocity = (0.0, 0.0, 0.0)
        self._z, self._roll, self._pitch = self._attitude()
        self._state = self._make_state(
            dt_s=0.0,
            rates=[0.0] * 6,
            mean_rates=(0.0, 0.0, 0.0),
            accel=(0.0, 0.0, 0.0),
            slips=[0.0] * 6,
            torques=[0.0] * 6,
            tension=0.0,
        )

    # -- Plant protocol ------------------------------------------------------------------------------
    def close(self) -> None:
        """Nothing to release."""

    def step(
        self, dt_s: float, wheel_rate_cmd_rad_s: tuple[float, ...], steer_angle_cmd_rad: tuple[float, ...]
    ) -> PlantState:
        if not (dt_s > 0.0 and math.isfinite(dt_s)):
            raise SimInputError(f"plant step dt_s must be positive, got {dt_s!r}")
        old_accel_rates = [d.rate_rad_s for d in self.actuators.drives]
        rates, _ = self.actuators.update(dt_s, wheel_rate_cmd_rad_s, steer_angle_cmd_rad)
        # the wheels point where the corners really are, off their encoders by the calibration offset
        deltas = [d + o for d, o in zip(self.actuators.wheel_steer_angles(), self._steer_offset, strict=True)]
        r = self.wheel_radius_m
        rolling = []
        for i in range(len(geometry.WHEELS)):
            wx, wy = self._wheel_site_xy(i)
            s = self.slip + (self.sand_slip if self.terrain.in_sand(wx, wy) else 0.0)
            rolling.append(r * rates[i] * (1.0 - min(s, 0.99)))
        vx, vy, yaw_rate = solve_twist(deltas, rolling)

        heading_mid = self._heading + 0.5 * yaw_rate * dt_s
        ch, sh = math.cos(heading_mid), math.sin(heading_mid)
        new_x = self._x + (vx * ch - vy * sh) * dt_s
        new_y = self._y + (vx * sh + vy * ch) * dt_s
        new_x, new_y, blocked = self.umbilical.constrain(new_x, new_y)
        actual_vx_site, actual_vy_site = (new_x - self._x) / dt_s, (new_y - self._y) / dt_s

        old_heading, old_roll, old_pitch, old_z, old_vel = (
            self._heading,
            self._roll,
            self._pitch,
            self._z,
            self._velocity,
        )
        self._x, self._y = new_x, new_y
        self._heading = wrap_angle(self._heading + yaw_rate * dt_s)
        self._z, self._roll, self._pitch = self._attitude()
        self._velocity = (actual_vx_site, actual_vy_site, (self._z - old_z) / dt_s)
        self._t += dt_s
        for i in range(6):
            self._wheel_angle[i] += rates[i] * dt_s

        mean_rates = euler_rates_to_body(
            0.5 * (old_roll + self._roll),
            0.5 * (old_pitch + self._pitch),
            (self._roll - old_roll) / dt_s,
            (self._pitch - old_pitch) / dt_s,
            wrap_angle(self._heading - old_heading) / dt_s,
        )
        accel_site = tuple((n - o) / dt_s for n, o in zip(self._velocity, old_vel, strict=True))
        accel = specific_force_body(accel_site, self._heading, self._pitch, self._roll)  # type: ignore[arg-type]

        # body velocity actually achieved (after the cable) gives each wheel's ground speed
        ch, sh = math.cos(self._heading), math.sin(self._heading)
        bvx = actual_vx_site * ch + actual_vy_site * sh
        bvy = -actual_vx_site * sh + actual_vy_site * ch
        slips, torques = [], []
        load_n = self.mass_kg * GRAVITY_M_S2 / 6.0
        for i in range(6):
            x, y = _WHEEL_XY[i]
            delta = deltas[i]
            ground = (bvx - yaw_rate * y) * math.cos(delta) + (bvy + yaw_rate * x) * math.sin(delta)
            slips.append(longitudinal_slip(r * rates[i], ground))
            direction = math.copysign(1.0, rates[i]) if abs(rates[i]) > 1e-9 else 0.0
            wx, wy = self._wheel_site_xy(i)
            crr = ROLLING_RESISTANCE + (
                self.terrain.sand_rolling_resistance if self.terrain.in_sand(wx, wy) else 0.0
            )
            grade = math.sin(self._pitch) * direction  # climbing costs torque
            torque = direction * (crr + grade) * load_n * r
            if blocked:
                torque = direction * TRACTION_COEFFICIENT * load_n * r
            torque += 20.0 * (rates[i] - old_accel_rates[i]) / dt_s  # wheel + gear inertia, kg m^2
            torques.append(torque)
        tension = TRACTION_COEFFICIENT * self.mass_kg * GRAVITY_M_S2 if blocked else 0.0
        self._state = self._make_state(dt_s, rates, mean_rates, accel, slips, torques, tension)
        return self._state

    # -- internals -----------------------------------------------------------------------------------
    def _wheel_site_xy(self, i: int) -> tuple[float, float]:
        x, y = _WHEEL_XY[i]
        ch, sh = math.cos(self._heading), math.sin(self._heading)
        return self._x + x * ch - y * sh, self._y + x * sh + y * ch

    def _attitude(self) -> tuple[float, float, float]:
        """(z, roll, pitch) from a plane fitted to the ground under the six wheels."""
        h0, roll, pitch = fit_stance(self.terrain, self._x, self._y, self._heading, _WHEEL_XY)
        return -h0, roll, pitch

    def _make_state(
        self,
        dt_s: float,
        rates: list[float],
        mean_rates: tuple[float, float, float],
        accel: tuple[float, float, float],
        slips: list[float],
        torques: list[float],
        tension: float,
    ) -> PlantState:
        if dt_s == 0.0:
            accel = specific_force_body((0.0, 0.0, 0.0), self._heading, self._pitch, self._roll)
        return PlantState(
            time_s=self._t,
            x_m=self._x,
            y_m=self._y,
            z_m=self._z,
            heading_rad=self._heading,
            roll_rad=self._roll,
            pitch_rad=self._pitch,
            velocity_site_m_s=self._velocity,
            body_rate_rad_s=mean_rates,
            mean_body_rate_rad_s=mean_rates,
            specific_force_m_s2=accel,
            wheel_angle_rad=tuple(self._wheel_angle),
            wheel_rate_rad_s=tuple(rates),
            wheel_torque_nm=tuple(torques),
            steer_angle_rad=tuple(s.angle_rad for s in self.actuators.steers),
            steer_rate_rad_s=tuple(s.rate_rad_s for s in self.actuators.steers),
            wheel_slip=tuple(slips),
            wheel_contact=(True,) * 6,
            umbilical=self.umbilical.status(self._x, self._y, tension),
        )
