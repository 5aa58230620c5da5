"""Gateway measurements (not tests): a scripted testbed, bus saturation, tick and panic latency.

`ScriptedTestbed` stands in for the emulator on a CAN bus: ideal controllers (corners at their
commanded angle, wheels at their commanded rate, ESTOP latching), no slip, gyro from the wheel
odometry. Tests use it to drive the tick in-process; the benchmarks use it as the load generator.

    from gateway.bench import bench_saturated_bus, bench_panic_latency
    bench_saturated_bus(duration_s=10, frames_per_s=8000)   # frames lost to MCAP, tick latency
    bench_panic_latency(samples=100)                        # zenoh panic request -> ESTOP on the bus

Both start the real `vstb gateway` process with `Stack(start_sim=False)` over udp_multicast in a
private namespace (or vcan0), so they need root; they return plain dicts of numbers.
"""

from __future__ import annotations

import json
import math
import statistics
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import can

from firmware_model import kinematics
from firmware_model.geometry import CONTROL_TICK_S, STEERED, WHEEL_RADIUS_M, WHEELS
from firmware_model.interface import ImuSample
from wire.codec import DRIVE_STATUS, STEER_STATUS, Codec, wrap_drive_angle

_CMD_IDS = {0x20 + i: ("drive", i) for i in range(len(WHEELS))} | {
    0x30 + i: ("steer", i) for i in range(len(STEERED))}


def percentile(values: list[float], q: float) -> float:
    """The q-th percentile (0..100) by nearest rank; NaN for no values."""
    if not values:
        return math.nan
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, math.ceil(q / 100.0 * len(ordered)) - 1))]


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
        from wire.imu_link import ImuSender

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
                                            accel_m_s2=(0.0, 0.0, -9.81)))
            self.imu_count += 1
        fault = 0x04 if self.estop else 0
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
        self._send("SYNC", {"TICK": self.tick % (1 << 24), "IMU_COUNT": self.imu_count % 256,
                            "SIM_TIME_MS": round(self.time_s * 1000)})

    def _yaw_rate(self) -> float:
        travel = tuple(r * WHEEL_RADIUS_M for r in self.wheel_rate_rad_s)
        _forward, dheading = kinematics.body_motion_from_wheels(travel, tuple(self.steer_rad))
        return dheading

    def apply(self, msg: can.Message) -> None:
        """Apply one gateway frame to the ideal actuators."""
        if msg.arbitration_id == 0x000:
            self.estop = True
            self.wheel_rate_rad_s = [0.0] * len(WHEELS)
        elif msg.arbitration_id == 0x001:
            self.estop = False
        elif msg.arbitration_id in _CMD_IDS:
            kind, i = _CMD_IDS[msg.arbitration_id]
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
            if msg.arbitration_id != 0x040:
                return False
            d = self.codec.decode(msg)  # STATE 4 is a hold ("alive, keep waiting"), not the answer
            return d is not None and int(d.signals["TICK"]) == k % (1 << 24) and int(d.signals["STATE"]) != 4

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


def _filler_names(codec: Codec) -> list[str]:
    """Node heartbeats: valid frames that load the bus without changing what the model sees."""
    return [name for name in codec.message_names if name.startswith("HEARTBEAT_")]


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds used so far by process `pid` (from /proc; NaN where unreadable)."""
    import os

    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return math.nan


def _gateway_counters(zenoh_port: int) -> dict[str, Any]:
    """The gateway's own counters from vstb/status (its tick latency is SYNC read -> heartbeat sent)."""
    from wire.zenoh_config import open_session

    session = open_session(connect_port=zenoh_port)
    try:
        for reply in session.get("vstb/status", payload="{}", timeout=5.0):
            if reply.ok is not None:
                return dict(json.loads(reply.ok.payload.to_string()).get("gateway", {}))
        return {}
    finally:
        session.close()


def bench_saturated_bus(duration_s: float = 10.0, frames_per_s: float = 8000.0,
                        run_dir: str | None = None) -> dict[str, Any]:
    """Load the bus at `frames_per_s` (testbed ticks at 8 Hz wall + node heartbeats as filler)
    against a real gateway process; count frames missing from its MCAP and the tick latency."""
    from gateway.stack import Stack
    from logs.review import read_log
    from wire.transport import open_bus

    sent: Counter = Counter()
    codec = Codec()
    with Stack(start_sim=False, clock="lockstep", run_dir=run_dir,
               gateway_args=["--silence", "5"]) as stack:
        bus = open_bus(stack.can_spec)
        testbed = ScriptedTestbed(bus, stack.imu_port, heartbeat_timeout_s=0.1, codec=codec)
        stop = threading.Event()
        filler = [codec.encode(name, {"STATE": 5, "COUNTER": 0}) for name in _filler_names(codec)]
        tick_frames = len(WHEELS) + len(STEERED) + 3
        filler_per_s = max(0.0, frames_per_s - tick_frames / CONTROL_TICK_S)

        def fill() -> None:
            start = time.perf_counter()
            n = 0
            while not stop.is_set():
                due = int((time.perf_counter() - start) * filler_per_s)
                while n < due:
                    msg = filler[n % len(filler)]
                    bus.send(msg)
                    sent[msg.arbitration_id] += 1
                    n += 1
                time.sleep(0.002)

        original_send = testbed._send

        def counting_send(name: str, signals: dict[str, float | int]) -> None:
            original_send(name, signals)
            sent[codec.frame_id(name)] += 1

        testbed._send = counting_send  # type: ignore[method-assign]
        thread = threading.Thread(target=fill, name="bench-filler", daemon=True)
        gateway_pid = stack.pids["gateway"]
        cpu0 = _cpu_s(gateway_pid)
        t0 = time.perf_counter()
        thread.start()
        next_tick = t0
        while time.perf_counter() - t0 < duration_s:
            testbed.step()
            next_tick += CONTROL_TICK_S
            time.sleep(max(0.0, next_tick - time.perf_counter()))
        stop.set()
        thread.join()
        elapsed = time.perf_counter() - t0
        gateway_cpu = _cpu_s(gateway_pid) - cpu0
        time.sleep(0.5)  # let the gateway take the last frames off the socket
        internal = _gateway_counters(stack.zenoh_port)
        latencies = testbed.tick_latencies_s()
        missed = testbed.missed_heartbeats
        testbed.close()
        bus.shutdown()
        log_path = stack.log_path
    data = read_log(log_path)
    lost = {f"0x{i:03X}": n - data.frames_rx[i] for i, n in sent.items() if data.frames_rx[i] < n}
    return {
        "duration_s": round(elapsed, 3),
        "frames_sent": sum(sent.values()),
        "frames_per_s": round(sum(sent.values()) / elapsed, 1),
        "frames_recorded_rx": sum(data.frames_rx.values()),
        "frames_lost": sum(lost.values()),
        "frames_lost_by_id": lost,
        "ticks": len(latencies) + missed,
        "missed_heartbeats": missed,
        "tick_latency_p50_ms": round(percentile(latencies, 50) * 1e3, 3),
        "tick_latency_p99_ms": round(percentile(latencies, 99) * 1e3, 3),
        "tick_latency_mean_ms": round(statistics.fmean(latencies) * 1e3, 3) if latencies else math.nan,
        "gateway_cpu_fraction": round(gateway_cpu / elapsed, 3),
        "gateway_tick_p50_ms": internal.get("tick_latency_p50_ms"),
        "gateway_tick_p99_ms": internal.get("tick_latency_p99_ms"),
        "recorder_dropped": internal.get("recorder_dropped"),
        "log": str(log_path),
        "log_truncated": data.truncated,
    }


def bench_panic_latency(samples: int = 100, run_dir: str | None = None) -> dict[str, Any]:
    """Zenoh panic request -> ESTOP on the bus, measured by one clock in this process (wall ms)."""
    from gateway.stack import Stack
    from wire.transport import open_bus
    from wire.zenoh_config import open_session

    with Stack(start_sim=False, run_dir=run_dir) as stack:
        bus = open_bus(stack.can_spec)
        session = open_session(connect_port=stack.zenoh_port)
        seen = threading.Event()
        arrived: list[float] = []
        stop = threading.Event()

        def listen() -> None:
            while not stop.is_set():
                msg = bus.recv(timeout=0.05)
                if msg is not None and msg.arbitration_id == 0x000 and msg.data[0] == 1:  # SOURCE panic
                    arrived.append(time.perf_counter())
                    seen.set()

        thread = threading.Thread(target=listen, name="bench-estop-listener", daemon=True)
        thread.start()
        latencies: list[float] = []
        reply_latencies: list[float] = []
        try:
            list(session.get("vstb/panic", payload=json.dumps({"client": "bench", "source": "warmup"}),
                             timeout=5.0))
            for _ in range(3):
                list(session.get("vstb/status", payload="{}", timeout=5.0))
            seen.wait(2.0)
            for i in range(samples):
                seen.clear()
                arrived.clear()
                t0 = time.perf_counter()
                replies = list(session.get("vstb/panic", payload=json.dumps(
                    {"client": "bench", "source": f"sample {i}"}), timeout=5.0))
                t_reply = time.perf_counter()
                if seen.wait(2.0) and arrived and replies:
                    latencies.append(arrived[0] - t0)
                    reply_latencies.append(t_reply - t0)
                time.sleep(0.01)
        finally:
            stop.set()
            thread.join()
            session.close()
            bus.shutdown()
    return {
        "samples": samples,
        "estops_seen": len(latencies),
        "panic_to_estop_p50_ms": round(percentile(latencies, 50) * 1e3, 3),
        "panic_to_estop_p99_ms": round(percentile(latencies, 99) * 1e3, 3),
        "panic_reply_p50_ms": round(percentile(reply_latencies, 50) * 1e3, 3),
        "panic_reply_p99_ms": round(percentile(reply_latencies, 99) * 1e3, 3),
    }


def main() -> int:
    """`python -m gateway.bench [DURATION_S] [FRAMES_PER_S] [PANIC_SAMPLES]`: print both results as JSON."""
    import sys

    duration_s = float(sys.argv[1]) if len(sys.argv) > 1 else 10.0
    frames_per_s = float(sys.argv[2]) if len(sys.argv) > 2 else 8000.0
    samples = int(sys.argv[3]) if len(sys.argv) > 3 else 100
    print(json.dumps({"saturated_bus": bench_saturated_bus(duration_s, frames_per_s),
                      "panic": bench_panic_latency(samples)}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
