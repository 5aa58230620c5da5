"""What crosses the boundary of the mobility model in one control tick.

Data flows one way: the gateway decodes the wire into a `Sensors` snapshot, the model
turns it into `Setpoints` and `Event`s, the gateway encodes those onto the wire. These
are plain values: no sockets, no clocks, no threads.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from firmware_model.geometry import STEERED, WHEELS


@dataclass(frozen=True)
class DriveStatus:
    """One drive controller's status frame, decoded."""

    angle_rad: float
    """Cumulative wheel angle from the encoder (rad, unwrapped)."""
    rate_rad_s: float
    current_a: float
    faults: frozenset[str] = frozenset()
    """Fault names the controller reports (the DBC's FAULT value table: "stall", "overcurrent", ...)."""


@dataclass(frozen=True)
class SteerStatus:
    """One steer actuator's status frame, decoded."""

    angle_rad: float
    """Steer angle (rad); positive turns the wheel toward +y (right)."""
    current_a: float
    faults: frozenset[str] = frozenset()
    """Fault names the actuator reports, as for DriveStatus."""
    rate_rad_s: float = 0.0


@dataclass(frozen=True)
class ImuSample:
    """One IMU packet in the body (RNAV) frame: +x forward, +y right, +z down."""

    time_s: float
    """Sample time on the testbed clock (s)."""
    gyro_rad_s: tuple[float, float, float]
    accel_m_s2: tuple[float, float, float]
    roll_rad: float = 0.0
    pitch_rad: float = 0.0


@dataclass(frozen=True)
class UmbilicalStatus:
    """The umbilical cable as the testbed reports it."""

    paid_out_m: float
    """Straight-line distance from the anchor to the rover (m)."""
    length_m: float
    """Usable cable length (m)."""
    tension_n: float
    taut: bool = False


@dataclass(frozen=True)
class Obstacle:
    """A hazard reported by the testbed, in the rover frame at this tick (m)."""

    x_m: float
    y_m: float
    radius_m: float


@dataclass(frozen=True)
class VoFix:
    """A visual-odometry pose fix in the site frame (m, rad)."""

    time_s: float
    x_m: float
    y_m: float
    heading_rad: float


@dataclass(frozen=True)
class Sensors:
    """Everything the model may know at one control tick. Ground truth never appears here.

    A `None` entry means no status frame from that node arrived this tick (silence).
    """

    time_s: float
    tick: int
    drive: tuple[DriveStatus | None, ...]
    """Six entries in `geometry.WHEELS` order."""
    steer: tuple[SteerStatus | None, ...]
    """Four entries in `geometry.STEERED` order."""
    imu: tuple[ImuSample, ...] = ()
    """IMU packets received since the previous tick, oldest first."""
    umbilical: UmbilicalStatus | None = None
    hazards: tuple[Obstacle, ...] = ()
    vo_fixes: tuple[VoFix, ...] = ()
    testbed_restarted: bool = False
    """The testbed restarted since the previous tick (its tick or clock went back): the encoder, steer
    and IMU series begin again, so the estimate re-baselines them and counts no motion across the gap."""


@dataclass(frozen=True)
class Setpoints:
    """What the model asks of the actuators for the next tick."""

    drive_rate_rad_s: tuple[float, ...] = (0.0,) * len(WHEELS)
    drive_enable: tuple[bool, ...] = (False,) * len(WHEELS)
    steer_angle_rad: tuple[float, ...] = (0.0,) * len(STEERED)
    steer_enable: tuple[bool, ...] = (False,) * len(STEERED)
    estop: bool = False
    """True while the panic-stop latch is set: the gateway sends ESTOP before anything else."""


@dataclass(frozen=True)
class Event:
    """Something a test conductor should hear about, as it happens."""

    kind: str
    """One of: accepted, rejected, started, completed, faulted, panic, reset, mode, vo_fix."""
    time_s: float
    command_id: int | None = None
    command: str | None = None
    reason: str = ""
    detail: dict = field(default_factory=dict)
