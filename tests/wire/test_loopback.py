"""The loopback exchange (the heart of CI): two real processes on the `auto` transport.

Asserts on decoded values, counts, tick continuity and zero loss at NAMESPACE_RATE_FPS (the private
namespace) and at SOCKETCAN_RATE_FPS on a real vcan0 (`make test-vcan`). How fast the exchange can go is
a measurement, not a test: `vstb bench` (benchmarks/, h13) owns the frame rate; this test once asserted
zero loss at 8,000 frames/s, which a loaded shared host need not sustain.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable

import can
import pytest

from firmware_model.geometry import WHEELS
from wire.codec import Codec
from wire.imu_link import ImuReceiver, ImuSender
from wire.loopback import (
    FRAMES_PER_TICK,
    START_ANGLE_RAD,
    LoopbackError,
    _Client,
    commanded_rate,
    run_loopback,
)
from wire.netns import PrivateNamespace
from wire.standin import Standin, imu_sample_for_tick
from wire.transport import vcan0_present

NAMESPACE_RATE_FPS = 400.0
NAMESPACE_SECONDS = 5.0
"""A modest rate a loaded 2-core host keeps up with (the vcan0 guest carried 400 clean at load 5-10), so
the test checks the exchange's content and continuity, not the host's speed."""
SOCKETCAN_RATE_FPS = 100.0
SOCKETCAN_SECONDS = 10.0
"""The vcan0 exchange runs where `make test-vcan` puts it: the one CPU of a User-Mode Linux guest (nice
-10) on a shared 2-core host. Measured there with `vstb loopback --can socketcan:vcan0 --seconds 5`:
at a host load average of 5-10, 400 frames/s offered carried 378 with 0 loss each way (p99 294 ms); 800
carried 450-580 and lost 590-740 frames node -> gateway, 1,500 carried 600-835 and lost more both ways.
At a load of 22, 200 frames/s carried only 150 and lost 2 frames node -> gateway (p99 latency 5.2 s):
the Python side fell behind by more than its default-sized socket buffer holds (about 270 frames).
100 frames/s rides out a 2.7 s stall with that buffer: a quarter of the clean rate, for a shared host."""


def _assert_clean_exchange(summary, transport_prefix: str, min_ticks: int) -> None:
    print(summary.text())
    assert summary.transport.startswith(transport_prefix)
    assert summary.problems == []
    assert summary.ticks >= min_ticks
    assert summary.frames_to_node == summary.ticks * FRAMES_PER_TICK // 2
    assert summary.frames_received_by_node == summary.frames_to_node
    assert summary.frames_expected_from_node == summary.ticks * FRAMES_PER_TICK // 2
    assert summary.frames_from_node == summary.frames_expected_from_node
    assert summary.loss_to_node == 0 and summary.loss_from_node == 0
    assert summary.ticks_answered == summary.ticks
    assert summary.imu_packets_received == summary.ticks
    assert summary.sync_tick_gaps == 0
    assert summary.rate_mismatches == 0 and summary.angle_mismatches == 0 and summary.steer_mismatches == 0
    assert summary.node["drive_cmd_rx"] == 6 * summary.ticks
    assert summary.node["steer_cmd_rx"] == 4 * summary.ticks
    assert summary.node["tick_gaps"] == 0 and summary.node["incomplete_ticks"] == 0
    assert summary.latency_p50_ms <= summary.latency_p99_ms


def test_loopback_udp_multicast_in_private_namespace(private_netns: PrivateNamespace) -> None:
    if vcan0_present():
        pytest.skip("vcan0 exists, so `auto` means socketcan here; see the socketcan test")
    summary = run_loopback("auto", rate_fps=NAMESPACE_RATE_FPS, seconds=NAMESPACE_SECONDS,
                           netns=private_netns.name)
    # 5 s at 400 frames/s = 90 ticks of 22 frames; at least half of them even if the host falls behind
    _assert_clean_exchange(summary, f"udp_multicast:239.74.163.2@{private_netns.name}",
                           min_ticks=int(NAMESPACE_RATE_FPS * NAMESPACE_SECONDS / FRAMES_PER_TICK / 2))


@pytest.mark.socketcan
def test_loopback_socketcan_vcan0() -> None:
    if not vcan0_present():
        reason = (
            "no vcan0: this kernel has no SocketCAN (AF_CAN); the loopback runs over udp_multicast "
            "in a private namespace instead"
        )
        print(reason)
        pytest.skip(reason)
    summary = run_loopback("socketcan:vcan0", rate_fps=SOCKETCAN_RATE_FPS, seconds=SOCKETCAN_SECONDS)
    _assert_clean_exchange(summary, "socketcan:vcan0",
                           min_ticks=int(SOCKETCAN_RATE_FPS * SOCKETCAN_SECONDS / FRAMES_PER_TICK))


def test_loopback_refuses_a_one_process_transport() -> None:
    with pytest.raises(LoopbackError, match="two processes"):
        run_loopback("virtual:vstb", seconds=0.1)


def test_standin_process_reports_a_bad_spec(free_port: Callable[[], int]) -> None:
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "wire.standin",
            "--can",
            "bogus:x",
            "--imu-port",
            str(free_port()),
            "--ticks",
            "1",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    assert "unknown transport 'bogus'" in result.stderr


class _CaptureBus:
    """Stands in for a bus on the client's send side: keeps what it was given."""

    def __init__(self) -> None:
        self.sent: list[can.Message] = []

    def send(self, msg: can.Message) -> None:
        self.sent.append(msg)


def test_client_checks_catch_wrong_values(free_port: Callable[[], int]) -> None:
    """Feed the client a stand-in's answers with one RATE and one ANGLE corrupted: both are counted."""
    codec = Codec()
    port = free_port()
    with ImuReceiver(port) as imu, ImuSender(port) as imu_tx:
        capture = _CaptureBus()
        client = _Client(capture, imu, codec, ticks=3, tick_rate_hz=100.0)
        node = Standin(codec, initial_angle_rad=START_ANGLE_RAD)
        for tick in range(3):
            capture.sent.clear()
            client.send_tick(tick)
            assert len(capture.sent) == FRAMES_PER_TICK // 2
            for msg in capture.sent:
                decoded = codec.decode(msg)
                assert decoded is not None
                node.on_frame(decoded.name, decoded.signals)
            frames = node.answer(tick)
            if tick == 1:
                frames[0] = codec.encode(
                    "DRIVE_STATUS_LF",
                    {
                        "ANGLE": START_ANGLE_RAD,
                        "RATE": commanded_rate(1, 0) + 0.01,
                        "CURRENT": 0.5,
                        "FAULT": 0,
                    },
                )
            imu_tx.send_imu(imu_sample_for_tick(tick))
            for frame in [*frames, node.sync_frame(tick, tick + 1)]:
                client.on_frame(frame)
        assert client.counters["rate_mismatches"] == 1
        assert client.counters["angle_mismatches"] >= 1  # LF stood still at tick 1
        assert client.counters["sync_tick_gaps"] == 0
        assert client.counters["imu_count_mismatches"] == 0
        assert client.counters["status_count_mismatches"] == 0
        assert len(client.latencies_s) == 3
        assert node.stats.drive_cmd_rx == 3 * len(WHEELS) and node.stats.incomplete_ticks == 0


def test_client_counts_a_lost_tick_once(free_port: Callable[[], int]) -> None:
    """Tick 1's answers never arrive: one SYNC gap, and the angles of tick 2 still check out."""
    codec = Codec()
    port = free_port()
    with ImuReceiver(port) as imu, ImuSender(port) as imu_tx:
        capture = _CaptureBus()
        client = _Client(capture, imu, codec, ticks=3, tick_rate_hz=100.0)
        node = Standin(codec, initial_angle_rad=START_ANGLE_RAD)
        for tick in range(3):
            capture.sent.clear()
            client.send_tick(tick)
            for msg in capture.sent:
                decoded = codec.decode(msg)
                assert decoded is not None
                node.on_frame(decoded.name, decoded.signals)
            frames = [*node.answer(tick), node.sync_frame(tick, tick + 1)]
            imu_tx.send_imu(imu_sample_for_tick(tick))
            if tick == 1:
                continue
            for frame in frames:
                client.on_frame(frame)
        assert client.counters["sync_tick_gaps"] == 1
        assert client.counters["angle_mismatches"] == 0
        assert client.counters["rate_mismatches"] == 0
        assert client.counters["imu_count_mismatches"] == 0
        assert client.syncs == 2


def test_standin_process_ends_on_sigterm_with_its_counters(
    private_netns: PrivateNamespace, free_port: Callable[[], int]
) -> None:
    spec = f"udp_multicast:239.74.163.2@{private_netns.name}"
    cmd = [sys.executable, "-m", "wire.standin", "--can", spec, "--imu-port", str(free_port())]
    process = subprocess.Popen(
        [*cmd, "--ticks", "10", "--idle-timeout", "60"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert process.stdout is not None
        assert process.stdout.readline().strip() == "READY"
        process.terminate()
        out, err = process.communicate(timeout=20)
        assert process.returncode == 0, err
        counters = json.loads(out.strip().splitlines()[-1])
        assert counters["end_reason"] == "SIGTERM"
        assert counters["frames_rx"] == 0 and counters["ticks_answered"] == 0
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
