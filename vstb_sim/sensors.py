"""Sensor models fed by the plant's truth: the IMU and visual odometry (seeded noise).

The IMU is a delta-gyro IMU as on MSL: each sample reports the mean body rate over its interval
(what integrating delta angles gives), the mean specific force, and roll/pitch, plus configurable
bias and white noise, timestamped with sim time. VO fixes are the true site pose plus noise.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

from firmware_model import geometry
from firmware_model.errors import quote
from firmware_model.interface import ImuSample, VoFix
from vstb_sim.errors import SimInputError
from vstb_sim.plant import GRAVITY_M_S2, PlantState, Vec3

ACCEL_FULL_SCALE_M_S2 = 40.0 * GRAVITY_M_S2
"""Full-scale specific force (m/s^2) of the IMU's accelerometers (an LN-200S-class IMU, +-40 g), the
accelerometers' counterpart of the gyro's `geometry.IMU_GYRO_RANGE_RAD_S`."""
IMU_ERROR_LIMITS: dict[str, tuple[float, str]] = {
    "gyro_noise_rad_s": (geometry.IMU_GYRO_RANGE_RAD_S, "rad/s"),
    "gyro_bias_rad_s": (geometry.IMU_GYRO_RANGE_RAD_S, "rad/s"),
    "accel_noise_m_s2": (ACCEL_FULL_SCALE_M_S2, "m/s^2"),
    "accel_bias_m_s2": (ACCEL_FULL_SCALE_M_S2, "m/s^2"),
    "attitude_noise_rad": (math.pi, "rad"),
}
"""The largest |value| of each ImuConfig error field, and its unit: the full scale of its sensor (pi for
the attitude). A larger error is no sensor's, and its readings would not fit the MAVLink link's float32
fields (a 1e300 rad/s gyro noise once stopped the emulator at its first sample)."""


def check_imu_error(field: str, value: float | Vec3, what: str | None = None) -> None:
    """SimInputError unless `value` is an error the IMU could have for ImuConfig `field`: finite, within
    the full scale of IMU_ERROR_LIMITS, a noise (1-sigma) >= 0; a bias is a vector of such numbers (either
    sign). The reason names `what` (default the field: the CLI passes its option)."""
    full_scale, unit = IMU_ERROR_LIMITS[field]
    low = -full_scale if "_bias_" in field else 0.0
    values = value if isinstance(value, tuple | list) else (value,)
    if not all(isinstance(v, int | float) and math.isfinite(v) and low <= v <= full_scale for v in values):
        raise SimInputError(
            f"{what or field} must be {'numbers' if len(values) > 1 else 'a number'} in "
            f"[{low:g}, {full_scale:g}] {unit} (what the IMU measures), got {quote(value)}")


@dataclass(frozen=True)
class ImuConfig:
    """IMU rate, noise (1-sigma per sample) and bias, SI units in RNAV."""

    rate_hz: float = geometry.IMU_RATE_HZ
    gyro_noise_rad_s: float = 2e-4
    gyro_bias_rad_s: Vec3 = (0.0, 0.0, 0.0)
    accel_noise_m_s2: float = 0.01
    accel_bias_m_s2: Vec3 = (0.0, 0.0, 0.0)
    attitude_noise_rad: float = 2e-4

    def __post_init__(self) -> None:
        for name in IMU_ERROR_LIMITS:
            check_imu_error(name, getattr(self, name))

    def ticks_per_sample(self, tick_s: float = geometry.CONTROL_TICK_S) -> int:
        """Whole ticks between samples; ValueError when the rate does not divide the tick rate."""
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0.0):
            raise SimInputError(f"IMU rate must be a positive number of Hz, got {self.rate_hz!r}")
        tick_rate = 1.0 / tick_s
        n = round(tick_rate / self.rate_hz)
        if n < 1 or abs(tick_rate / n - self.rate_hz) > 1e-6:
            raise SimInputError(
                f"IMU rate {self.rate_hz:g} Hz must be the tick rate {tick_rate:g} Hz divided by a "
                f"whole number (e.g. {tick_rate:g}, {tick_rate / 2:g}, {tick_rate / 4:g})"
            )
        return n


class ImuModel:
    """Accumulates the plant's per-tick means and emits one ImuSample every ticks_per_sample ticks."""

    def __init__(self, config: ImuConfig, seed: int, tick_s: float = geometry.CONTROL_TICK_S) -> None:
        self.config = config
        self.every = config.ticks_per_sample(tick_s)
        self._rng = random.Random(f"vstb-imu-{seed}")
        self._rate_sum = [0.0, 0.0, 0.0]
        self._force_sum = [0.0, 0.0, 0.0]
        self._count = 0

    def accumulate(self, state: PlantState) -> None:
        """Add one tick of truth (the plant step that ended at state.time_s)."""
        for i in range(3):
            self._rate_sum[i] += state.mean_body_rate_rad_s[i]
            self._force_sum[i] += state.specific_force_m_s2[i]
        self._count += 1

    def due(self, tick: int) -> bool:
        return tick % self.every == 0

    def sample(self, state: PlantState) -> ImuSample:
        """The sample at state.time_s from what was accumulated since the last one (then reset)."""
        c, g = self.config, self._rng.gauss
        n = max(1, self._count)
        rates = [s / n for s in self._rate_sum] if self._count else list(state.mean_body_rate_rad_s)
        force = [s / n for s in self._force_sum] if self._count else list(state.specific_force_m_s2)
        gyro = tuple(rates[i] + c.gyro_bias_rad_s[i] + g(0.0, c.gyro_noise_rad_s) for i in range(3))
        accel = tuple(force[i] + c.accel_bias_m_s2[i] + g(0.0, c.accel_noise_m_s2) for i in range(3))
        self._rate_sum = [0.0, 0.0, 0.0]
        self._force_sum = [0.0, 0.0, 0.0]
        self._count = 0
        return ImuSample(
            time_s=state.time_s,
            gyro_rad_s=gyro,  # type: ignore[arg-type]
            accel_m_s2=accel,  # type: ignore[arg-type]
            roll_rad=state.roll_rad + g(0.0, c.attitude_noise_rad),
            pitch_rad=state.pitch_rad + g(0.0, c.attitude_noise_rad),
        )

    def drop(self) -> None:
        """A dropped-out sample: the accumulated interval is lost with it."""
        self._rate_sum = [0.0, 0.0, 0.0]
        self._force_sum = [0.0, 0.0, 0.0]
        self._count = 0


@dataclass(frozen=True)
class VoConfig:
    """VO fix interval (s, 0 = off) and noise (1-sigma)."""

    interval_s: float = 5.0
    position_noise_m: float = 0.01
    heading_noise_rad: float = math.radians(0.2)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.interval_s) and self.interval_s >= 0.0):
            raise SimInputError(f"VO interval must be >= 0 s (0 turns VO off), got {self.interval_s!r}")


class VoModel:
    """Emits a noisy truth pose every interval_s of sim time."""

    def __init__(self, config: VoConfig, seed: int) -> None:
        self.config = config
        self._rng = random.Random(f"vstb-vo-{seed}")
        self._next_s = config.interval_s

    def fix_if_due(self, state: PlantState) -> VoFix | None:
        if self.config.interval_s <= 0.0 or state.time_s + 1e-9 < self._next_s:
            return None
        self._next_s += self.config.interval_s
        g = self._rng.gauss
        heading = state.heading_rad + g(0.0, self.config.heading_noise_rad)
        return VoFix(
            time_s=state.time_s,
            x_m=state.x_m + g(0.0, self.config.position_noise_m),
            y_m=state.y_m + g(0.0, self.config.position_noise_m),
            heading_rad=geometry.wrap_angle(heading),
        )
