"""A stand-in VSTB node for the loopback test: a real OS process on the CAN bus and the IMU link.

It answers each tick's commands like the emulator will: it collects DRIVE_CMD x6 and STEER_CMD x4
for tick k, and on GATEWAY_HEARTBEAT(TICK=k) (which closes the gateway's burst) it steps an ideal
actuator model by `tick_s` of sim time and sends DRIVE_STATUS x6 (RATE = commanded RATE_CMD when
enabled, ANGLE integrated and wrapped as on the wire), STEER_STATUS x4 (ANGLE = ANGLE_CMD), one IMU
packet (MAVLink, host loopback), then SYNC(TICK=k, IMU_COUNT, SIM_TIME_MS), which closes its burst.

Run: python -m wire.standin --can SPEC --imu-port PORT --ticks N. It prints READY when its bus is
open, and one JSON line with its counters when it ends (after tick N-1, or after --idle-timeout s
without a frame, or on SIGTERM).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from dataclasses import asdict, dataclass, field

from firmware_model.errors import finite_number
from firmware_model.geometry import CONTROL_TICK_S, STEERED, WHEELS
from firmware_model.interface import ImuSample
from wire.codec import (
    DRIVE_CMD,
    DRIVE_STATUS,
    IMU_COUNT_MODULO,
    SIM_TIME_MS_MODULO,
    STEER_CMD,
    STEER_STATUS,
    TICK_MODULO,
    Codec,
    DbcError,
    limits,
    wrap_drive_angle,
)
from wire.imu_link import ImuLinkError, ImuSender
from wire.transport import BusSpecError, open_bus

READY_LINE = "READY"
COMMANDS_PER_TICK = len(WHEELS) + len(STEERED)
MARS_GRAVITY_M_S2 = 3.71
_CURRENT_MAX_A = limits(DRIVE_STATUS["LF"], "CURRENT")[1]


class _Terminated(Exception):
    """Raised by the SIGTERM handler to leave a blocking receive at once."""


@dataclass
class StandinStats:
    """What the stand-in saw and sent; printed as JSON when it ends."""

    frames_rx: int = 0
    frames_tx: int = 0
    imu_tx: int = 0
    drive_cmd_rx: int = 0
    steer_cmd_rx: int = 0
    heartbeat_rx: int = 0
    ticks_answered: int = 0
    tick_gaps: int = 0
    """GATEWAY_HEARTBEAT ticks that did not follow the previous one by exactly 1."""
    incomplete_ticks: int = 0
    """Heartbeats that closed a tick with fewer than 10 commands for it."""
    stale_commands: int = 0
    """Commands whose TICK was not the tick being collected."""
    other_rx: int = 0
    decode_drops: dict[str, int] = field(default_factory=dict)
    malformed: int = 0
    end_reason: str = ""


class Standin:
    """The node's state: last setpoints, integrated wheel angles, tick bookkeeping."""

    def __init__(self, codec: Codec, tick_s: float = CONTROL_TICK_S, initial_angle_rad: float = 0.0) -> None:
        self.codec = codec
        self.tick_s = tick_s
        self.rate_cmd = dict.fromkeys(WHEELS, 0.0)
        self.drive_enable = dict.fromkeys(WHEELS, 0)
        self.steer_cmd = dict.fromkeys(STEERED, 0.0)
        self.angle_rad = dict.fromkeys(WHEELS, initial_angle_rad)
        self.collecting_tick: int | None = None
        self.commands_this_tick = 0
        self.last_tick: int | None = None
        self.stats = StandinStats()
        self._drive_by_name = {name: wheel for wheel, name in DRIVE_CMD.items()}
        self._steer_by_name = {name: corner for corner, name in STEER_CMD.items()}

    def _note_command_tick(self, tick: int) -> None:
        if self.collecting_tick is None:
            self.collecting_tick = tick
        if tick != self.collecting_tick:
            self.stats.stale_commands += 1
            self.collecting_tick = tick
            self.commands_this_tick = 0
        self.commands_this_tick += 1

    def on_frame(self, name: str, signals: dict) -> int | None:
        """Take one decoded frame; returns the tick to answer when a heartbeat closes one."""
        if name in self._drive_by_name:
            wheel = self._drive_by_name[name]
            self.rate_cmd[wheel] = float(signals["RATE_CMD"])
            self.drive_enable[wheel] = int(signals["ENABLE"])
            self.stats.drive_cmd_rx += 1
            self._note_command_tick(int(signals["TICK"]))
            return None
        if name in self._steer_by_name:
            corner = self._steer_by_name[name]
            self.steer_cmd[corner] = float(signals["ANGLE_CMD"])
            self.stats.steer_cmd_rx += 1
            self._note_command_tick(int(signals["TICK"]))
            return None
        if name == "GATEWAY_HEARTBEAT":
            tick = int(signals["TICK"])
            self.stats.heartbeat_rx += 1
            if self.last_tick is not None and tick != self.last_tick + 1:
                self.stats.tick_gaps += 1
            if self.collecting_tick != tick or self.commands_this_tick < COMMANDS_PER_TICK:
                self.stats.incomplete_ticks += 1
            self.last_tick = tick
            self.collecting_tick = None
            self.commands_this_tick = 0
            return tick
        self.stats.other_rx += 1
        return None

    def answer(self, tick: int) -> list:
        """Step the ideal actuators one tick and return the status frames and SYNC to send."""
        frames = []
        for wheel in WHEELS:
            rate = self.rate_cmd[wheel] if self.drive_enable[wheel] else 0.0
            self.angle_rad[wheel] += rate * self.tick_s
            frames.append(
                self.codec.encode(
                    DRIVE_STATUS[wheel],
                    {
                        "ANGLE": wrap_drive_angle(self.angle_rad[wheel]),
                        "RATE": rate,
                        "CURRENT": min(_CURRENT_MAX_A, 0.5 + abs(rate)),
                        "FAULT": 0,
                    },
                )
            )
        for corner in STEERED:
            frames.append(
                self.codec.encode(
                    STEER_STATUS[corner],
                    {"ANGLE": self.steer_cmd[corner], "RATE": 0.0, "CURRENT": 0.2, "FAULT": 0},
                )
            )
        return frames

    def sync_frame(self, tick: int, imu_count: int):
        return self.codec.encode(
            "SYNC",
            {
                "TICK": tick % TICK_MODULO,
                "IMU_COUNT": imu_count % IMU_COUNT_MODULO,
                "SIM_TIME_MS": round(tick * self.tick_s * 1000) % SIM_TIME_MS_MODULO,
            },
        )


def imu_sample_for_tick(tick: int, tick_s: float = CONTROL_TICK_S) -> ImuSample:
    """The IMU sample the stand-in sends for `tick`: level, a small yaw rate that follows the tick."""
    return ImuSample(
        time_s=tick * tick_s,
        gyro_rad_s=(0.0, 0.0, 0.001 * (tick % 100)),
        accel_m_s2=(0.0, 0.0, -MARS_GRAVITY_M_S2),
    )


def run(
    spec: str, imu_port: int, ticks: int, idle_timeout_s: float, initial_angle_rad: float
) -> StandinStats:
    """Serve until tick `ticks - 1` is answered, the bus is idle for `idle_timeout_s`, or SIGTERM."""
    codec = Codec()
    node = Standin(codec, initial_angle_rad=initial_angle_rad)

    def on_term(_signum: int, _frame: object) -> None:
        raise _Terminated

    signal.signal(signal.SIGTERM, on_term)
    bus = open_bus(spec)
    imu = ImuSender(imu_port)
    try:
        print(READY_LINE, flush=True)
        while True:
            msg = bus.recv(timeout=idle_timeout_s)
            if msg is None:
                node.stats.end_reason = f"idle for {idle_timeout_s} s"
                break
            node.stats.frames_rx += 1
            decoded = codec.decode(msg)
            if decoded is None:
                continue
            tick = node.on_frame(decoded.name, decoded.signals)
            if tick is None:
                continue
            for frame in node.answer(tick):
                bus.send(frame)
                node.stats.frames_tx += 1
            imu.send_imu(imu_sample_for_tick(tick))
            node.stats.imu_tx += 1
            bus.send(node.sync_frame(tick, node.stats.imu_tx))
            node.stats.frames_tx += 1
            node.stats.ticks_answered += 1
            if tick >= ticks - 1:
                node.stats.end_reason = "last tick answered"
                break
    except _Terminated:
        node.stats.end_reason = "SIGTERM"
    finally:
        node.stats.decode_drops = {k: v for k, v in codec.stats.as_dict().items() if k != "decoded"}
        node.stats.malformed = int(getattr(bus, "malformed", 0))
        bus.shutdown()
        imu.close()
    return node.stats


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m wire.standin", description=__doc__.splitlines()[0])
    parser.add_argument("--can", required=True, help="bus spec, e.g. udp_multicast:239.74.163.2@NETNS")
    parser.add_argument("--imu-port", type=int, required=True, help="UDP port of the gateway's IMU receiver")
    parser.add_argument("--ticks", type=int, required=True, help="answer this many ticks, then exit")
    parser.add_argument(
        "--idle-timeout", type=finite_number, default=5.0, help="exit after this long without a frame (s)"
    )
    parser.add_argument("--initial-angle", type=finite_number, default=0.0, help="wheel angle at start (rad)")
    args = parser.parse_args(argv)
    try:
        stats = run(args.can, args.imu_port, args.ticks, args.idle_timeout, args.initial_angle)
    except (BusSpecError, ImuLinkError, DbcError) as exc:
        print(f"wire.standin: {exc}", file=sys.stderr, flush=True)
        return 2
    print(json.dumps(asdict(stats)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
