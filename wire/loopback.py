"""The loopback exchange: a gateway-side client here, the stand-in VSTB node in another process.

The client offers `rate_fps` CAN frames per second in total on the bus (both directions): per tick
it sends DRIVE_CMD x6 + STEER_CMD x4 + GATEWAY_HEARTBEAT (11 frames) and the stand-in answers with
DRIVE_STATUS x6 + STEER_STATUS x4 + SYNC (11 frames) and one MAVLink IMU packet, so the tick rate
is rate_fps / 22. The client sends on a fixed schedule whatever comes back (open loop), so a
lost or late frame shows up as loss, not as a slower run.

Checked per tick, on decoded values: every status RATE equals the commanded RATE_CMD, every
wheel ANGLE (unwrapped with AngleUnwrapper; the stand-in starts near the 32-bit wrap so the run
crosses it) equals the start angle plus the integral of the commanded rates, every steer ANGLE
equals ANGLE_CMD, SYNC TICKs are continuous, SYNC.IMU_COUNT equals the IMU packets received
(modulo IMU_COUNT_MODULO), and the IMU sample time is the tick's sim time. Latency is the time from sending
GATEWAY_HEARTBEAT(k) to receiving SYNC(k): one round trip through the stand-in.
"""

from __future__ import annotations

import json
import math
import os
import select
import subprocess
import sys
import time
from dataclasses import dataclass, field

from firmware_model.geometry import CONTROL_TICK_S, STEERED, WHEELS
from firmware_model.interface import ImuSample
from wire.codec import (
    COUNTER_MODULO,
    DRIVE_ANGLE_SCALE_RAD,
    DRIVE_CMD,
    DRIVE_STATUS,
    GATEWAY_STATE,
    IMU_COUNT_MODULO,
    STEER_CMD,
    STEER_STATUS,
    AngleUnwrapper,
    Codec,
    limits,
)
from wire.errors import WireError
from wire.imu_link import ImuReceiver
from wire.ports import free_port
from wire.standin import COMMANDS_PER_TICK, READY_LINE
from wire.transport import SATURATED_BUS_FPS, BusSpecError, open_bus, parse_spec, resolve_spec

FRAMES_PER_TICK = 2 * (COMMANDS_PER_TICK + 1)
"""11 frames each way per tick."""
MAX_SECONDS = 3600.0
"""The longest exchange `run_loopback` offers (s): an hour is a soak; a longer one is a typo."""
START_ANGLE_RAD = limits(DRIVE_STATUS["LF"], "ANGLE")[1] - 5.0
"""The stand-in's wheels start 5 rad below the DRIVE_STATUS.ANGLE wrap, so a run crosses it."""
RATE_TOLERANCE = 1.5e-4
"""One RATE count (1e-4 rad/s) plus float slack."""
STEER_TOLERANCE = 1.5e-4
READY_TIMEOUT_S = 20.0
IMU_WAIT_S = 0.2
"""Bound on waiting for a tick's IMU packet after its SYNC (the gateway's bounded wait)."""
DRAIN_TIMEOUT_S = 5.0
STANDIN_EXIT_TIMEOUT_S = 10.0


class LoopbackError(WireError, RuntimeError):
    """The exchange could not be set up (transport, stand-in start); the message says what to do."""


def commanded_rate(tick: int, wheel_index: int) -> float:
    """Wheel rate setpoint (rad/s) for `tick`, quantized to the DBC's 1e-4 rad/s."""
    value = 0.3 + 0.2 * math.sin(2 * math.pi * tick / 97.0 + wheel_index)
    return round(value, 4)


def commanded_steer(tick: int, corner_index: int) -> float:
    """Steer angle setpoint (rad) for `tick`, quantized to the DBC's 1e-4 rad."""
    return round(0.4 * math.sin(2 * math.pi * tick / 151.0 + corner_index), 4)


@dataclass
class LoopbackSummary:
    """What one exchange did and what went wrong (`problems` empty means every check passed)."""

    transport: str
    rate_fps_offered: float
    seconds: float
    ticks: int
    frames_to_node: int = 0
    frames_from_node: int = 0
    frames_received_by_node: int = 0
    frames_expected_from_node: int = 0
    imu_packets_received: int = 0
    ticks_answered: int = 0
    elapsed_s: float = 0.0
    latency_p50_ms: float = math.nan
    latency_p99_ms: float = math.nan
    latency_max_ms: float = math.nan
    loss_to_node: int = 0
    loss_from_node: int = 0
    sync_tick_gaps: int = 0
    rate_mismatches: int = 0
    angle_mismatches: int = 0
    steer_mismatches: int = 0
    imu_count_mismatches: int = 0
    imu_time_mismatches: int = 0
    status_count_mismatches: int = 0
    codec_drops: dict[str, int] = field(default_factory=dict)
    node: dict = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)

    @property
    def achieved_fps(self) -> float:
        """Frames per second actually carried (both directions) over the run."""
        total = self.frames_to_node + self.frames_from_node
        return total / self.elapsed_s if self.elapsed_s > 0 else 0.0

    def text(self) -> str:
        """A short human summary, one fact per line."""
        lines = [
            f"transport        {self.transport}",
            f"offered          {self.rate_fps_offered:.0f} frames/s for {self.seconds:g} s "
            f"({self.ticks} ticks)",
            f"achieved         {self.achieved_fps:.0f} frames/s over {self.elapsed_s:.2f} s",
            f"gateway -> node  {self.frames_to_node} sent, {self.frames_received_by_node} received, "
            f"loss {self.loss_to_node}",
            f"node -> gateway  {self.frames_expected_from_node} sent, {self.frames_from_node} received, "
            f"loss {self.loss_from_node}; IMU packets {self.imu_packets_received}",
            f"latency          p50 {self.latency_p50_ms:.2f} ms, p99 {self.latency_p99_ms:.2f} ms, "
            f"max {self.latency_max_ms:.2f} ms (HEARTBEAT(k) sent -> SYNC(k) received)",
            f"checks           {'all passed' if not self.problems else '; '.join(self.problems)}",
        ]
        return "\n".join(lines)


def _percentile(values: list[float], q: float) -> float:
    if not values:
        return math.nan
    ordered = sorted(values)
    index = min(len(ordered) - 1, max(0, math.ceil(q * len(ordered)) - 1))
    return ordered[index]


@dataclass
class _TickGroup:
    drive: dict[str, dict] = field(default_factory=dict)
    steer: dict[str, dict] = field(default_factory=dict)


class _Client:
    """The gateway side: paced command bursts out, status bursts in, checks on decoded values."""

    def __init__(self, bus, imu: ImuReceiver, codec: Codec, ticks: int, tick_rate_hz: float) -> None:
        self.bus = bus
        self.imu = imu
        self.codec = codec
        self.ticks = ticks
        self.tick_rate_hz = tick_rate_hz
        self.unwrapper = AngleUnwrapper()
        self.expected_angle = dict.fromkeys(WHEELS, START_ANGLE_RAD)
        self.heartbeat_sent_at: dict[int, float] = {}
        self.latencies_s: list[float] = []
        self.group = _TickGroup()
        self.last_sync_tick: int | None = None
        self.syncs = 0
        self.frames_from_node = 0
        self.frames_to_node = 0
        self.imu_ticks: set[int] = set()
        self.imu_consumed = 0
        self.counters = dict.fromkeys(
            (
                "sync_tick_gaps",
                "rate_mismatches",
                "angle_mismatches",
                "steer_mismatches",
                "imu_count_mismatches",
                "imu_time_mismatches",
                "status_count_mismatches",
            ),
            0,
        )
        self._drive_names = {name: wheel for wheel, name in DRIVE_STATUS.items()}
        self._steer_names = {name: corner for corner, name in STEER_STATUS.items()}

    def send_tick(self, tick: int) -> None:
        for index, wheel in enumerate(WHEELS):
            self.bus.send(
                self.codec.encode(
                    DRIVE_CMD[wheel], {"RATE_CMD": commanded_rate(tick, index), "ENABLE": 1, "TICK": tick}
                )
            )
        for index, corner in enumerate(STEERED):
            self.bus.send(
                self.codec.encode(
                    STEER_CMD[corner], {"ANGLE_CMD": commanded_steer(tick, index), "ENABLE": 1, "TICK": tick}
                )
            )
        self.heartbeat_sent_at[tick] = time.perf_counter()
        self.bus.send(
            self.codec.encode("GATEWAY_HEARTBEAT", {"TICK": tick, "STATE": GATEWAY_STATE["driving"],
                                                "COUNTER": tick % COUNTER_MODULO})
        )
        self.frames_to_node += FRAMES_PER_TICK // 2

    def on_frame(self, msg) -> None:
        self.frames_from_node += 1
        decoded = self.codec.decode(msg)
        if decoded is None:
            return
        if decoded.name in self._drive_names:
            self.group.drive[self._drive_names[decoded.name]] = decoded.signals
        elif decoded.name in self._steer_names:
            self.group.steer[self._steer_names[decoded.name]] = decoded.signals
        elif decoded.name == "SYNC":
            self._close_tick(decoded.signals, time.perf_counter())

    def _close_tick(self, sync: dict, now: float) -> None:
        tick = int(sync["TICK"])
        self.syncs += 1
        sent_at = self.heartbeat_sent_at.pop(tick, None)
        if sent_at is not None:
            self.latencies_s.append(now - sent_at)
        if self.last_sync_tick is not None and tick != self.last_sync_tick + 1:
            self.counters["sync_tick_gaps"] += 1
        # The node stepped every tick up to this one, also those whose SYNC was lost.
        first = 0 if self.last_sync_tick is None else self.last_sync_tick + 1
        for index, wheel in enumerate(WHEELS):
            for skipped in range(first, tick):
                self.expected_angle[wheel] += commanded_rate(skipped, index) * CONTROL_TICK_S
        self.last_sync_tick = tick
        group, self.group = self.group, _TickGroup()
        if len(group.drive) != len(WHEELS) or len(group.steer) != len(STEERED):
            self.counters["status_count_mismatches"] += 1
        for index, wheel in enumerate(WHEELS):
            status = group.drive.get(wheel)
            rate = commanded_rate(tick, index)
            self.expected_angle[wheel] += rate * CONTROL_TICK_S
            if status is None:
                continue
            if abs(status["RATE"] - rate) > RATE_TOLERANCE:
                self.counters["rate_mismatches"] += 1
            angle = self.unwrapper.unwrap(wheel, status["ANGLE"])
            if abs(angle - self.expected_angle[wheel]) > 2 * DRIVE_ANGLE_SCALE_RAD + 1e-9 * abs(angle):
                self.counters["angle_mismatches"] += 1
        for index, corner in enumerate(STEERED):
            status = group.steer.get(corner)
            if status is not None and abs(status["ANGLE"] - commanded_steer(tick, index)) > STEER_TOLERANCE:
                self.counters["steer_mismatches"] += 1
        self._check_imu(tick, int(sync["IMU_COUNT"]))

    def _check_imu(self, tick: int, imu_count: int) -> None:
        """The IMU packet for `tick` was sent before SYNC(tick): wait for it, bounded, as the gateway
        will. Then the packets of ticks up to `tick` are consumed, and their running count must equal
        SYNC.IMU_COUNT (modulo IMU_COUNT_MODULO). The receiver may already hold later packets when this
        side lags."""
        deadline = time.perf_counter() + IMU_WAIT_S
        while tick not in self.imu_ticks:
            for sample in self.imu.poll():
                if isinstance(sample, ImuSample):
                    sample_tick = round(sample.time_s / CONTROL_TICK_S)
                    if abs(sample.time_s - sample_tick * CONTROL_TICK_S) > 1e-6:
                        self.counters["imu_time_mismatches"] += 1
                    self.imu_ticks.add(sample_tick)
            remaining = deadline - time.perf_counter()
            if tick in self.imu_ticks or remaining <= 0:
                break
            select.select([self.imu.fileno()], [], [], remaining)
        if tick not in self.imu_ticks:
            self.counters["imu_time_mismatches"] += 1
        consumed = [t for t in self.imu_ticks if t <= tick]
        self.imu_ticks.difference_update(consumed)
        self.imu_consumed += len(consumed)
        if self.imu_consumed % IMU_COUNT_MODULO != imu_count:
            self.counters["imu_count_mismatches"] += 1

    def run(self) -> float:
        """Send every tick on schedule while receiving; drain the replies; return elapsed s."""
        start = time.perf_counter()
        sent = 0
        drain_deadline = math.inf
        while True:
            now = time.perf_counter()
            if sent < self.ticks:
                due = start + sent / self.tick_rate_hz
                if now >= due:
                    self.send_tick(sent)
                    sent += 1
                    if sent == self.ticks:
                        drain_deadline = time.perf_counter() + DRAIN_TIMEOUT_S
                    continue
                timeout = due - now
            else:
                if self.last_sync_tick == self.ticks - 1 or now >= drain_deadline:
                    return time.perf_counter() - start
                timeout = min(0.05, drain_deadline - now)
            msg = self.bus.recv(timeout=timeout)
            if msg is not None:
                self.on_frame(msg)


def _start_standin(spec: str, imu_port: int, ticks: int) -> subprocess.Popen:
    cmd = [
        sys.executable,
        "-m",
        "wire.standin",
        "--can",
        spec,
        "--imu-port",
        str(imu_port),
        "--ticks",
        str(ticks),
        "--initial-angle",
        repr(START_ANGLE_RAD),
    ]
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p))
    process = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    assert process.stdout is not None
    ready, _, _ = select.select([process.stdout], [], [], READY_TIMEOUT_S)
    line = process.stdout.readline().strip() if ready else ""
    if line != READY_LINE:
        _stop(process)
        stderr = process.stderr.read() if process.stderr else ""
        raise LoopbackError(
            f"the stand-in node did not start (said {line!r}): {stderr.strip()[-800:] or 'no output'}"
        )
    return process


def _stop(process: subprocess.Popen) -> None:
    """End the stand-in we started (by its PID), escalating to SIGKILL."""
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=5.0)


def check_offer(rate_fps: float, seconds: float) -> None:
    """LoopbackError unless the offered rate (frames/s) fits a CAN bus and the duration (s) is sane."""
    if not 0 < rate_fps <= SATURATED_BUS_FPS:
        raise LoopbackError(f"rate {rate_fps:g} frames/s: must be above 0 and at most {SATURATED_BUS_FPS}, "
                            "what a 1 Mbit/s CAN bus carries")
    if not 0 < seconds <= MAX_SECONDS:
        raise LoopbackError(f"seconds {seconds:g}: must be above 0 and at most {MAX_SECONDS:.0f}")


def run_loopback(
    spec: str, rate_fps: float = 8000.0, seconds: float = 2.0, netns: str | None = None
) -> LoopbackSummary:
    """Run the two-process exchange on bus `spec` (`auto` resolved with `netns`); return the summary.

    The transport must reach another process: socketcan or udp_multicast, not virtual.
    """
    check_offer(rate_fps, seconds)
    concrete = resolve_spec(spec, netns=netns)
    parsed = parse_spec(concrete)
    if parsed.interface == "virtual":
        raise LoopbackError(
            f"{spec!r} means {concrete!r}, which only reaches buses in this process; the loopback needs two "
            "processes: run as root so a private namespace can be made, or create vcan0 (`make vcan`)"
        )
    tick_rate_hz = rate_fps / FRAMES_PER_TICK
    ticks = max(1, round(seconds * tick_rate_hz))
    codec = Codec()
    summary = LoopbackSummary(transport=concrete, rate_fps_offered=rate_fps, seconds=seconds, ticks=ticks)
    imu_port = free_port()
    imu = ImuReceiver(imu_port)
    try:
        bus = open_bus(concrete)
    except BusSpecError:
        imu.close()
        raise
    process: subprocess.Popen | None = None
    try:
        process = _start_standin(concrete, imu_port, ticks)
        client = _Client(bus, imu, codec, ticks, tick_rate_hz)
        summary.elapsed_s = client.run()
        try:
            out, err = process.communicate(timeout=STANDIN_EXIT_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            _stop(process)
            out, err = process.communicate()
        node_lines = [line for line in out.splitlines() if line.startswith("{")]
        summary.node = json.loads(node_lines[-1]) if node_lines else {}
        if not summary.node:
            summary.problems.append(
                f"stand-in gave no counters (exit {process.returncode}): {err.strip()[-400:]}"
            )
        _fill(summary, client, codec, imu)
    finally:
        if process is not None:
            _stop(process)
        bus.shutdown()
        imu.close()
    return summary


def _fill(summary: LoopbackSummary, client: _Client, codec: Codec, imu: ImuReceiver) -> None:
    node = summary.node
    summary.frames_to_node = client.frames_to_node
    summary.frames_from_node = client.frames_from_node
    summary.frames_received_by_node = int(node.get("frames_rx", 0))
    summary.frames_expected_from_node = int(node.get("frames_tx", 0))
    summary.ticks_answered = int(node.get("ticks_answered", 0))
    summary.imu_packets_received = imu.count
    summary.loss_to_node = summary.frames_to_node - summary.frames_received_by_node
    summary.loss_from_node = summary.frames_expected_from_node - summary.frames_from_node
    summary.latency_p50_ms = 1e3 * _percentile(client.latencies_s, 0.50)
    summary.latency_p99_ms = 1e3 * _percentile(client.latencies_s, 0.99)
    summary.latency_max_ms = 1e3 * max(client.latencies_s, default=math.nan)
    for name, value in client.counters.items():
        setattr(summary, name, value)
    summary.codec_drops = {k: v for k, v in codec.stats.as_dict().items() if k != "decoded"}
    checks = {
        "frames lost gateway->node": summary.loss_to_node,
        "frames lost node->gateway": summary.loss_from_node,
        "ticks not answered": summary.ticks - summary.ticks_answered,
        "SYNCs missing": summary.ticks - client.syncs,
        "IMU packets missing": summary.ticks - imu.count,
        "node tick gaps": int(node.get("tick_gaps", 0)),
        "node incomplete ticks": int(node.get("incomplete_ticks", 0)),
        "node stale commands": int(node.get("stale_commands", 0)),
        "gateway codec drops": sum(summary.codec_drops.values()),
        "node codec drops": sum(node.get("decode_drops", {}).values()),
    }
    checks.update({name.replace("_", " "): value for name, value in client.counters.items()})
    summary.problems.extend(f"{name}: {value}" for name, value in checks.items() if value)
