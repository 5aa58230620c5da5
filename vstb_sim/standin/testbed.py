"""`ScriptedTestbed`: an ideal VSTB on a CAN bus, for gateway tests and the gateway benchmarks.

Not the emulator: ideal controllers (corners at their commanded angle, wheels at their commanded
rate, ESTOP latching), no slip, no terrain; the gyro reports the yaw rate the wheels imply (the
kinematic plant's rigid-body solution). Tests drive the gateway's tick with it in-process; the
benchmarks use it as the load generator against a real gateway process.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import can

from firmware_model.geometry import CONTROL_TICK_S, STEERED, WHEEL_RADIUS_M, WHEELS
from firmware_model.interface import ImuSample
from vstb_sim.kinematic import solve_twist
from vstb_sim.plant import GRAVITY_M_S2
from wire.codec import (
    DRIVE_CMD,
    DRIVE_STATUS,
    FAULT_BIT,
    GATEWAY_STATE,
    IMU_COUNT_MODULO,
    STEER_CMD,
    STEER_STATUS,
    TICK_MODULO,
    Codec,
    wrap_drive_angle,
)
from wire.imu_link import ImuSender


class ScriptedTestbed:
    """A minimal VSTB on `bus`: status frames, IMU packets and SYNC per tick, ideal actuators.

    `step()` runs one lockstep tick k: sends the IMU packet (if `imu_port`), the status frames of
    every node not in `silent`, UMBILICAL_STATUS, HAZARD(COUNT=0), then SYNC(k); waits (bounded by
    `heartbeat_timeout_s`, wall) for GATEWAY_HEARTBEAT(TICK=k), applies the commands and advances
    the ideal plant by tick_s. Every frame from the gateway is kept in `received`, in order.
    """

    def __init__(self, bus: can.BusABC, imu_port: int | None = None, *, tick_s: float = CONTROL_TICK_S,
                 silent: tuple[str, ...] = (), heartbeat_timeout_s: float = 2.0,
                 start_angle_rad: float = 0.0, codec: Codec | None = None,
                 lose_imu_at: tuple[int, ...] = ()) -> None:
        self.bus = bus
        self.codec = codec or Codec()
        self.imu = ImuSender(imu_port) if imu_port is not None else None
        self.tick_s = tick_s
        self.silent = set(silent)
        self.lose_imu_at = set(lose_imu_at)
        """Ticks whose IMU packet is counted in SYNC.IMU_COUNT but never sent (a datagram lost)."""
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.tick = 0
        self.imu_count = 0
        self.wheel_angle_rad = [start_angle_rad] * len(WHEELS)
        self.wheel_rate_rad_s = [0.0] * len(WHEELS)
        self.steer_rad = [0.0] * len(STEERED)
        self.estop = False
        self.heading_rad = 0.0
        self.received: list[can.Message] = []
        self.sync_sent_at: dict[int, float] = {}
        self.heartbeat_at: dict[int, float] = {}
        self.missed_heartbeats = 0
        self._estop_id = self.codec.frame_id("ESTOP")
        self._estop_reset_id = self.codec.frame_id("ESTOP_RESET")
        self._heartbeat_id = self.codec.frame_id("GATEWAY_HEARTBEAT")
        self._commands = {self.codec.frame_id(DRIVE_CMD[w]): ("drive", i) for i, w in enumerate(WHEELS)} | {
            self.codec.frame_id(STEER_CMD[c]): ("steer", i) for i, c in enumerate(STEERED)}

    @property
    def time_s(self) -> float:
        return self.tick * self.tick_s

    def _send(self, name: str, signals: dict[str, float | int]) -> None:
        self.bus.send(self.codec.encode(name, signals))

    def send_burst(self) -> None:
        """Everything of tick k before SYNC: IMU packet, status frames, umbilical, hazards."""
        yaw_rate = self._yaw_rate()
        if self.imu is not None:
            if self.tick not in self.lose_imu_at:
                self.imu.send_imu(ImuSample(time_s=self.time_s, gyro_rad_s=(0.0, 0.0, yaw_rate),
                                            accel_m_s2=(0.0, 0.0, -GRAVITY_M_S2)))
            self.imu_count += 1
        fault = FAULT_BIT["estop_latched"] if self.estop else 0
        for i, wheel in enumerate(WHEELS):
            if f"DRIVE_{wheel}" not in self.silent:
                self._send(DRIVE_STATUS[wheel], {"ANGLE": wrap_drive_angle(self.wheel_angle_rad[i]),
                                                 "RATE": self.wheel_rate_rad_s[i], "CURRENT": 1.0,
                                                 "FAULT": fault})
        for i, corner in enumerate(STEERED):
            if f"STEER_{corner}" not in self.silent:
                self._send(STEER_STATUS[corner], {"ANGLE": self.steer_rad[i], "RATE": 0.0, "CURRENT": 0.5,
                                                  "FAULT": fault})
        self._send("UMBILICAL_STATUS", {"PAID_OUT": 2.0, "LENGTH": 30.0, "TENSION": 4.0, "TAUT": 0})
        self._send("HAZARD", {"INDEX": 0, "COUNT": 0, "X": 0.0, "Y": 0.0, "RADIUS": 0.0})

    def send_sync(self) -> None:
        self.sync_sent_at[self.tick] = time.perf_counter()
        self._send("SYNC", {"TICK": self.tick % TICK_MODULO, "IMU_COUNT": self.imu_count % IMU_COUNT_MODULO,
                            "SIM_TIME_MS": round(self.time_s * 1000)})

    def _yaw_rate(self) -> float:
        """Yaw rate (rad/s) of the rigid body rolling on the wheels at their rates and steer angles."""
        steer = dict(zip(STEERED, self.steer_rad, strict=True))
        _vx, _vy, yaw_rate = solve_twist([steer.get(w, 0.0) for w in WHEELS],
                                         [rate * WHEEL_RADIUS_M for rate in self.wheel_rate_rad_s])
        return yaw_rate

    def apply(self, msg: can.Message) -> None:
        """Apply one gateway frame to the ideal actuators."""
        if msg.arbitration_id == self._estop_id:
            self.estop = True
            self.wheel_rate_rad_s = [0.0] * len(WHEELS)
        elif msg.arbitration_id == self._estop_reset_id:
            self.estop = False
        elif msg.arbitration_id in self._commands:
            kind, i = self._commands[msg.arbitration_id]
            d = self.codec.decode(msg)
            if d is None:
                return
            if kind == "drive":
                enabled = bool(d.signals["ENABLE"]) and not self.estop
                self.wheel_rate_rad_s[i] = float(d.signals["RATE_CMD"]) if enabled else 0.0
            elif bool(d.signals["ENABLE"]) and not self.estop:
                self.steer_rad[i] = float(d.signals["ANGLE_CMD"])

    def collect(self, until: Callable[[can.Message], bool] | None = None, timeout_s: float = 0.0
                ) -> list[can.Message]:
        """Receive gateway frames for up to timeout_s (wall), stopping after one matching `until`."""
        got: list[can.Message] = []
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            msg = self.bus.recv(timeout=max(0.0, remaining))
            if msg is None:
                return got
            self.received.append(msg)
            got.append(msg)
            self.apply(msg)
            if until is not None and until(msg):
                return got

    def step(self) -> list[can.Message]:
        """One lockstep tick; returns the gateway frames received for it (up to its heartbeat)."""
        k = self.tick
        self.send_burst()
        self.send_sync()

        def heartbeat(msg: can.Message) -> bool:
            if msg.arbitration_id != self._heartbeat_id:
                return False
            d = self.codec.decode(msg)  # a hold ("alive, keep waiting") is not the answer
            return (d is not None and int(d.signals["TICK"]) == k % TICK_MODULO
                    and int(d.signals["STATE"]) != GATEWAY_STATE["hold"])

        frames = self.collect(heartbeat, self.heartbeat_timeout_s)
        if frames and heartbeat(frames[-1]):
            self.heartbeat_at[k] = time.perf_counter()
        else:
            self.missed_heartbeats += 1
        for i in range(len(WHEELS)):
            self.wheel_angle_rad[i] += self.wheel_rate_rad_s[i] * self.tick_s
        self.heading_rad += self._yaw_rate() * self.tick_s
        self.tick += 1
        return frames

    def tick_latencies_s(self) -> list[float]:
        """SYNC sent -> GATEWAY_HEARTBEAT received, per answered tick (wall s)."""
        return [self.heartbeat_at[k] - self.sync_sent_at[k]
                for k in self.heartbeat_at if k in self.sync_sent_at]

    def close(self) -> None:
        if self.imu is not None:
            self.imu.close()
