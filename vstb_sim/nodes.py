"""The controller nodes as the hardware has them: drive, steer, umbilical, hazcam.

Each node is a small state machine with no I/O: it takes commands (with the sim time they arrived),
decides what its actuator does this tick, and produces its status signals from the plant's truth.
The emulator encodes those with wire.codec and puts them on the bus.

FAULT bits are the DBC's (wire.codec.FAULT_BIT); "encoder" is never raised: the emulated encoders
do not fail.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_model import geometry
from firmware_model.interface import Obstacle
from vstb_sim.actuators import ActuatorLimits
from vstb_sim.errors import SimInputError
from wire.codec import DRIVE_STATUS, FAULT_BIT, STEER_STATUS, limits

FAULT_STALL = FAULT_BIT["stall"]
FAULT_OVERCURRENT = FAULT_BIT["overcurrent"]
FAULT_ESTOP = FAULT_BIT["estop_latched"]
FAULT_DEADMAN = FAULT_BIT["deadman"]
DRIVE_CURRENT_MAX_A = limits(DRIVE_STATUS["LF"], "CURRENT")[1]
STEER_CURRENT_MAX_A = limits(STEER_STATUS["LF"], "CURRENT")[1]
"""Top of the CURRENT signal ranges (DBC)."""
HAZARD_MAX_COUNT = int(limits("HAZARD", "COUNT")[1])
"""The most obstacles one tick's HAZARD frames can carry (COUNT's range)."""
_HAZARD_X_MAX_M = limits("HAZARD", "X")[1]
_HAZARD_Y_MAX_M = limits("HAZARD", "Y")[1]
_HAZARD_RADIUS_MAX_M = limits("HAZARD", "RADIUS")[1]


@dataclass(frozen=True)
class NodeConfig:
    """Controller behaviour shared by all nodes (SI units)."""

    deadman_s: float = 0.5
    """A controller stops when no command arrived for this long (sim time)."""
    stall_time_s: float = 0.5
    """Commanded but not moving for this long latches the stall bit."""
    stall_rate_fraction: float = 0.1
    """Moving slower than this fraction of the command counts as not moving."""
    drive_idle_current_a: float = 0.3
    drive_current_per_nm: float = 0.02
    """Motor current per newton-metre of wheel torque (A/N m), through the gearhead."""
    drive_torque_limit_nm: float = 300.0
    overcurrent_a: float = 8.0
    steer_idle_current_a: float = 0.15
    steer_current_per_rad_s: float = 6.0
    steer_stall_current_a: float = 3.0
    steer_tolerance_rad: float = math.radians(1.0)

    def __post_init__(self) -> None:
        for name in ("deadman_s", "stall_time_s", "drive_torque_limit_nm", "overcurrent_a"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise SimInputError(f"NodeConfig.{name} must be a positive number, got {value!r}")

    @property
    def drive_stall_current_a(self) -> float:
        return self.drive_idle_current_a + self.drive_current_per_nm * self.drive_torque_limit_nm


class _Controller:
    """What drive and steer controllers share: command bookkeeping, deadman, ESTOP latch."""

    def __init__(self, name: str, config: NodeConfig) -> None:
        self.name = name
        self.config = config
        self.enable = False
        self.last_cmd_time_s: float | None = None
        self.estop_latched = False
        self.stall_latched = False
        self._stall_timer_s = 0.0
        self.commands_received = 0

    def on_estop(self) -> None:
        self.estop_latched = True

    def on_estop_reset(self) -> None:
        self.estop_latched = False
        self.stall_latched = False
        self._stall_timer_s = 0.0

    def deadman_expired(self, time_s: float) -> bool:
        """True once commands had come and then stopped for deadman_s (not before the first one)."""
        if self.last_cmd_time_s is None:
            return False
        return time_s - self.last_cmd_time_s >= self.config.deadman_s - 1e-9

    def _track_stall(self, dt_s: float, stuck: bool, cmd_active: bool) -> None:
        if not cmd_active:
            self.stall_latched = False
            self._stall_timer_s = 0.0
            return
        self._stall_timer_s = self._stall_timer_s + dt_s if stuck else 0.0
        if self._stall_timer_s >= self.config.stall_time_s - 1e-9:
            self.stall_latched = True

    def _common_bits(self, time_s: float) -> int:
        bits = 0
        if self.estop_latched:
            bits |= FAULT_ESTOP
        if self.deadman_expired(time_s):
            bits |= FAULT_DEADMAN
        if self.stall_latched:
            bits |= FAULT_STALL
        return bits


class DriveNode(_Controller):
    """One drive motor controller: rate setpoint, deadman, ESTOP latch, current model, stall detection."""

    def __init__(self, wheel: str, config: NodeConfig) -> None:
        super().__init__(f"DRIVE_{wheel}", config)
        self.wheel = wheel
        self.rate_cmd_rad_s = 0.0
        self._last_output = 0.0

    def on_command(self, rate_cmd_rad_s: float, enable: bool, time_s: float) -> None:
        self.rate_cmd_rad_s = float(rate_cmd_rad_s)
        self.enable = bool(enable)
        self.last_cmd_time_s = time_s
        self.commands_received += 1

    def output(self, time_s: float) -> float:
        """Wheel rate (rad/s) this controller drives for the coming tick."""
        if self.estop_latched or not self.enable or self.deadman_expired(time_s) or self.stall_latched:
            self._last_output = 0.0
        else:
            self._last_output = self.rate_cmd_rad_s
        return self._last_output

    def status(
        self, time_s: float, dt_s: float, angle_rad: float, rate_rad_s: float, torque_nm: float
    ) -> dict:
        """DRIVE_STATUS signals (ANGLE is cumulative here; the emulator wraps it for the wire).

        A wheel asked to turn that does not (locked, or against a hard stop) draws the current of
        the torque limit; after stall_time_s the controller latches the stall bit and stops driving
        until the command goes to zero or is disabled (or ESTOP_RESET).
        """
        wanted = self._last_output
        stuck = abs(wanted) > 1e-4 and abs(rate_rad_s) < self.config.stall_rate_fraction * abs(wanted)
        active = self.enable and self.rate_cmd_rad_s != 0.0 and not self.estop_latched
        self._track_stall(dt_s, stuck, cmd_active=active)
        if stuck:
            current = self.config.drive_stall_current_a
        elif self.enable and not self.estop_latched:
            current = self.config.drive_idle_current_a + self.config.drive_current_per_nm * abs(torque_nm)
        else:
            current = 0.0
        current = min(DRIVE_CURRENT_MAX_A, max(0.0, current))
        bits = self._common_bits(time_s)
        if current > self.config.overcurrent_a:
            bits |= FAULT_OVERCURRENT
        return {"ANGLE": angle_rad, "RATE": rate_rad_s, "CURRENT": current, "FAULT": bits}


class SteerNode(_Controller):
    """One steer actuator controller: angle setpoint (held when disabled), limits, stall detection."""

    def __init__(self, corner: str, config: NodeConfig, limits: ActuatorLimits) -> None:
        super().__init__(f"STEER_{corner}", config)
        self.corner = corner
        self.limits = limits
        self.angle_cmd_rad = 0.0
        self._target_rad = 0.0

    def on_command(self, angle_cmd_rad: float, enable: bool, time_s: float) -> None:
        self.angle_cmd_rad = float(angle_cmd_rad)
        self.enable = bool(enable)
        self.last_cmd_time_s = time_s
        self.commands_received += 1

    def output(self, time_s: float, measured_angle_rad: float) -> float:
        """Angle (rad) the actuator slews toward; it holds where it is when it must not move."""
        if self.estop_latched or not self.enable or self.deadman_expired(time_s) or self.stall_latched:
            self._target_rad = measured_angle_rad
        else:
            lim = self.limits.steer_limit_rad
            self._target_rad = min(lim, max(-lim, self.angle_cmd_rad))
        return self._target_rad

    def status(self, time_s: float, dt_s: float, angle_rad: float, rate_rad_s: float) -> dict:
        error = abs(self._target_rad - angle_rad)
        stuck = error > self.config.steer_tolerance_rad and abs(rate_rad_s) < (
            self.config.stall_rate_fraction * self.limits.steer_rate_rad_s
        )
        self._track_stall(dt_s, stuck, cmd_active=self.enable and not self.estop_latched)
        if stuck:
            current = self.config.steer_stall_current_a
        elif self.enable and not self.estop_latched:
            current = self.config.steer_idle_current_a + self.config.steer_current_per_rad_s * abs(rate_rad_s)
        else:
            current = 0.0
        current = min(STEER_CURRENT_MAX_A, current)
        return {
            "ANGLE": angle_rad,
            "RATE": rate_rad_s,
            "CURRENT": current,
            "FAULT": self._common_bits(time_s),
        }


def hazards_in_range(
    obstacles: list[tuple[float, float, float]],
    x_m: float,
    y_m: float,
    heading_rad: float,
    range_m: float,
    max_count: int = HAZARD_MAX_COUNT,
) -> list[Obstacle]:
    """Obstacles (site x, y, radius) whose near edge is within `range_m` of the rover, in RNAV, nearest first.

    The hazcams see all round (front and rear pairs); the firmware decides which lie in its swept path.
    """
    ch, sh = math.cos(heading_rad), math.sin(heading_rad)
    seen: list[tuple[float, Obstacle]] = []
    for ox, oy, radius in obstacles:
        dx, dy = ox - x_m, oy - y_m
        dist = math.hypot(dx, dy)
        if dist - radius > range_m:
            continue
        seen.append((dist, Obstacle(x_m=dx * ch + dy * sh, y_m=-dx * sh + dy * ch, radius_m=radius)))
    seen.sort(key=lambda item: item[0])
    return [o for _, o in seen[:max_count]]


def hazard_frames(hazards: list[Obstacle]) -> list[dict]:
    """HAZARD signal sets: one per obstacle, or a single COUNT=0 frame when there are none."""
    if not hazards:
        return [{"INDEX": 0, "COUNT": 0, "X": 0.0, "Y": 0.0, "RADIUS": 0.0}]
    return [
        {
            "INDEX": i,
            "COUNT": len(hazards),
            "X": max(-_HAZARD_X_MAX_M, min(_HAZARD_X_MAX_M, h.x_m)),
            "Y": max(-_HAZARD_Y_MAX_M, min(_HAZARD_Y_MAX_M, h.y_m)),
            "RADIUS": min(_HAZARD_RADIUS_MAX_M, h.radius_m),
        }
        for i, h in enumerate(hazards)
    ]


def make_drive_nodes(config: NodeConfig) -> list[DriveNode]:
    return [DriveNode(w, config) for w in geometry.WHEELS]


def make_steer_nodes(config: NodeConfig, limits: ActuatorLimits) -> list[SteerNode]:
    return [SteerNode(c, config, limits) for c in geometry.STEERED]
