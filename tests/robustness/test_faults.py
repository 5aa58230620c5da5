"""Faults end to end: each one, injected into a live Stack mid-motion, stops the rover within its bound
and is reported with its cause.

Bounds are in sim time (lockstep), so they hold on any machine: detection within the fault
protection's own threshold (ModelConfig / NodeConfig) plus two ticks, then the rover still within
the actuators' stopping time plus two ticks. Faults the emulator injects share one Stack (reset
between them); the emulator killed and the tilt each need their own.
"""

from __future__ import annotations

import dataclasses
import math
import signal
import threading

import pytest

from firmware_model.executive import ModelConfig
from firmware_model.geometry import CONTROL_TICK_S
from gateway.stack import Stack, wait_for
from procedures.client import GroundClient
from vstb_sim.actuators import ActuatorLimits
from vstb_sim.nodes import NodeConfig
from vstb_sim.standin.testbed import ScriptedTestbed
from wire.codec import DRIVE_CMD, ESTOP_SOURCE, STEER_STATUS, Codec, frame_id
from wire.transport import open_bus

LIVE_STACK = {"seed": 4, "sim_args": ["--vo-interval", "0"], "gateway_args": ["--silence", "10"]}
"""--silence 10: on a loaded shared machine the emulator can stall for seconds of wall time; the
1 s default would then latch a 'testbed silent' stop in the middle of another fault's test."""
CODEC = Codec()
ESTOP_ID = frame_id("ESTOP")
DRIVE_CMD_IDS = {frame_id(name) for name in DRIVE_CMD.values()}
STEER_STATUS_IDS = {frame_id(name) for name in STEER_STATUS.values()}
MODEL = ModelConfig()
NODES = NodeConfig()
LIMITS = ActuatorLimits()
STOP_BOUND_S = LIMITS.top_wheel_rate_rad_s / LIMITS.wheel_accel_rad_s2 + 2 * CONTROL_TICK_S
"""Sim seconds from the fault to a still rover: deceleration from top rate, plus two ticks."""

# (sim fault kind, node, the model's fault reason, the detail key naming the node, detection bound s)
EMULATED = [
    ("imu_dropout", None, "imu_stale", None, MODEL.imu_stale_s),
    ("can_silence", "DRIVE_RM", "can_silence", "node", MODEL.can_silence_s),
    ("drive_stall", "LF", "drive_stall", "wheel", NODES.stall_time_s),
]


def _inject(live, kind: str, node: str | None) -> float:
    """Inject the fault now (for 3 s of sim time); the sim time it applies from."""
    request = {"kind": kind, "duration_s": 3.0}
    if node is not None:
        request["node"] = node
    reply = live.client.sim_control("inject_fault", **request)
    assert reply["status"] == "ok", reply
    return float(reply["fault"]["at_s"])


@pytest.fixture(autouse=True)
def _rover_left_reset(request: pytest.FixtureRequest):
    """After a test on the module's shared stack, even a failed one: no fault latched for the next."""
    yield
    if "live" not in request.fixturenames:
        return
    live = request.getfixturevalue("live")
    status = live.client.status()
    if status.get("faults") or status.get("estop"):
        live.wait_sim(3.0)  # an injected fault is over
        live.reset()


def _check_stop(live, since: int, command_id: int, injected_s: float, reason: str, detail_key: str | None,
                node: str | None, detect_s: float) -> None:
    faulted = live.wait_event(since, ("faulted",))
    assert faulted["reason"] == reason, faulted
    assert faulted["command_id"] == command_id
    if detail_key is not None:
        assert node is not None and faulted["detail"][detail_key].endswith(node), faulted["detail"]
    assert faulted["time_s"] - injected_s <= detect_s + 2 * CONTROL_TICK_S, (faulted, injected_s)
    stop = live.wait(lambda: live.stopped_at(faulted["time_s"]))
    assert stop is not None, "the rover never came to rest after the fault"
    assert stop - faulted["time_s"] <= STOP_BOUND_S, f"rest at {stop:.3f} s; {faulted}"
    status = live.client.status()
    assert reason in status["faults"], status["faults"]


@pytest.mark.parametrize("kind, node, reason, detail_key, detect_s", EMULATED)
def test_an_emulated_fault_mid_drive_stops_the_rover_and_names_its_cause(live, kind, node, reason, detail_key,
                                                                        detect_s) -> None:
    since, command_id = live.drive(arc_length_m=4.0)
    injected_s = _inject(live, kind, node)
    _check_stop(live, since, command_id, injected_s, reason, detail_key, node, detect_s)
    live.wait_sim(3.0)  # the fault is over
    live.reset()


def test_a_stalled_steer_actuator_stops_the_steering_and_names_the_corner(live) -> None:
    injected_s = _inject(live, "steer_stall", "RF")
    since = live.event_count()
    start = live.latest_truth()
    reply = live.client.command("ARC", {"arc_length_m": 2.0, "delta_heading_rad": 0.8})
    assert reply.accepted, reply
    started = live.wait_event(since, ("started",))
    faulted = live.wait_event(since, ("faulted",))
    assert faulted["reason"] == "steer_stall" and faulted["detail"]["corner"].endswith("RF"), faulted
    # from when the corner was first told to steer: unpaced, the command reaches the gateway ticks
    # after the injection, as many as the wall time between the two requests lets the clock run
    steering_from_s = max(injected_s, started["time_s"])
    assert faulted["time_s"] - steering_from_s <= NODES.stall_time_s + 4 * CONTROL_TICK_S, (
        faulted, started, injected_s)
    tick = live.client.status()["tick"]
    live.wait_sim(1.0)
    steer = [f for t, f in live.tap.snapshot() if f.arbitration_id in STEER_STATUS_IDS]
    rates = {f.arbitration_id: CODEC.decode(f).signals["RATE"] for f in steer[-4:]}
    assert len(rates) == 4 and all(r == 0.0 for r in rates.values()), rates
    assert live.client.status()["tick"] > tick
    now = live.latest_truth()
    assert math.hypot(now["x"] - start["x"], now["y"] - start["y"]) < 1e-3  # the wheels never drove
    live.wait_sim(3.0)
    live.reset()


def test_the_umbilical_at_its_limit_stops_the_rover(live) -> None:
    """The buddies stop walking mid-drive with 20 cm of cable to spare: the rover stops at the limit."""
    length = float(live.client.sim_control("state")["cable_length_m"])
    since, command_id = live.drive(arc_length_m=2.0)
    truth = live.latest_truth()
    anchor = (truth["x"] - (length - 0.2) * math.cos(truth["heading"]),
              truth["y"] - (length - 0.2) * math.sin(truth["heading"]))
    assert live.client.sim_control("move_anchor", x=anchor[0], y=anchor[1])["status"] == "ok"
    faulted = live.wait_event(since, ("faulted",))
    assert faulted["reason"] == "umbilical_limit" and faulted["command_id"] == command_id, faulted
    assert faulted["detail"]["paid_out_m"] >= length - 0.2
    stop = live.wait(lambda: live.stopped_at(faulted["time_s"]))
    assert stop is not None and stop - faulted["time_s"] <= STOP_BOUND_S
    end = live.latest_truth()
    assert math.hypot(end["x"] - anchor[0], end["y"] - anchor[1]) <= length + 1e-3
    live.reset()
    again = live.client.command("ARC", {"arc_length_m": 1.0, "delta_heading_rad": 0.0})
    assert again.status == "rejected" and "umbilical" in again.reason, again  # refused before moving
    assert live.client.sim_control("move_anchor", x=end["x"], y=end["y"])["status"] == "ok"
    live.wait_sim(0.5)


def test_the_emulator_killed_mid_drive_makes_the_gateway_stop_and_say_why(fresh_live) -> None:
    live = fresh_live(seed=1)
    since, command_id = live.drive(arc_length_m=4.0)
    assert live.stack.kill_sim(signal.SIGKILL) == -signal.SIGKILL
    killed_frames = len(live.tap.snapshot())
    faulted = live.wait_event(since, ("faulted",))
    assert faulted["command_id"] == command_id, faulted
    assert faulted["reason"] == "testbed silent", faulted  # the gateway faults the model, naming the cause

    def from_estop() -> list:
        """The tap's frames from the first ESTOP after the kill (the gateway sends it, then zero drive
        commands; the tap may not have read those yet when it has the ESTOP)."""
        frames = [f for _, f in live.tap.snapshot()[killed_frames:]]
        first = next((i for i, f in enumerate(frames) if f.arbitration_id == ESTOP_ID), None)
        return [] if first is None else frames[first:]

    def stop_frames() -> list:
        frames = from_estop()
        return frames if any(f.arbitration_id in DRIVE_CMD_IDS for f in frames) else []

    frames = live.wait(stop_frames, 10.0)
    assert frames, f"no ESTOP followed by drive commands on the bus: {from_estop()}"
    assert CODEC.decode(frames[0]).signals["SOURCE"] == ESTOP_SOURCE["testbed_silent"], frames[0]
    drive_cmds = [CODEC.decode(f) for f in frames if f.arbitration_id in DRIVE_CMD_IDS]
    assert all(d.signals["RATE_CMD"] == 0.0 for d in drive_cmds), drive_cmds
    assert live.stack.alive() == {"gateway": True, "sim": False}
    status = live.client.status()
    assert status["gateway"]["silences"] >= 1
    # last: vstb/status must say the model is latched, even though no tick has run since
    assert status["estop"] is True, f"vstb/status after the silence latch: estop={status['estop']}, " \
        f"faults={status['faults']}, active={status['active']} (the last tick's telemetry)"


class _TiltingImu:
    """Wraps the testbed's IMU sender: from `tilt_at_tick` on, every sample reports `roll_rad`."""

    def __init__(self, testbed: ScriptedTestbed, roll_rad: float) -> None:
        self.inner = testbed.imu
        self.testbed = testbed
        self.roll_rad = roll_rad
        self.tilt_at_tick: int | None = None

    def send_imu(self, sample, yaw_rad: float = 0.0) -> None:
        if self.tilt_at_tick is not None and self.testbed.tick >= self.tilt_at_tick:
            sample = dataclasses.replace(sample, roll_rad=self.roll_rad)
        self.inner.send_imu(sample, yaw_rad)

    def close(self) -> None:
        self.inner.close()


def test_a_tilt_beyond_the_limit_stops_the_drive(netns_ok, tmp_path) -> None:
    """The emulator's terrain stops at 20 deg of slope, short of the 30 deg tilt limit, so a scripted
    testbed (ideal actuators) drives the real gateway process and its IMU reports the tilt."""
    roll_rad = MODEL.tilt_limit_rad + math.radians(5.0)
    with Stack(start_sim=False, run_dir=tmp_path) as stack:
        bus = open_bus(stack.can_spec)
        testbed = ScriptedTestbed(bus, stack.imu_port)
        tilting = _TiltingImu(testbed, roll_rad)
        testbed.imu = tilting  # type: ignore[assignment]
        client = GroundClient(stack.zenoh_port, "tilt-conductor")
        events: list[dict] = []
        lock = threading.Lock()

        def keep(event: dict) -> None:
            with lock:
                events.append(event)

        client.on_event(keep)
        try:
            for _ in range(3):
                testbed.step()
            assert client.take_authority().status == "granted"
            reply = client.command("ARC", {"arc_length_m": 2.0, "delta_heading_rad": 0.0})
            assert reply.accepted, reply
            for _ in range(80):  # bounded in ticks: steer (already straight), then drive
                testbed.step()
                if all(r > 0.0 for r in testbed.wheel_rate_rad_s):
                    break
            assert all(r > 0.0 for r in testbed.wheel_rate_rad_s), testbed.wheel_rate_rad_s
            tilting.tilt_at_tick = testbed.tick
            tilted_at_s = testbed.time_s
            for _ in range(4):
                testbed.step()

            def faulted() -> dict | None:
                with lock:
                    return next((e for e in events if e.get("kind") == "faulted"), None)

            assert wait_for(lambda: faulted() is not None, 30.0), events
            event = faulted()
            assert event["reason"] == "tilt" and event["command_id"] == reply.command_id, event
            assert event["detail"]["roll_rad"] == pytest.approx(roll_rad, abs=1e-6)
            assert event["time_s"] - tilted_at_s <= 2 * CONTROL_TICK_S, (event, tilted_at_s)
            assert testbed.wheel_rate_rad_s == [0.0] * 6  # the gateway commands zero: the ideal drives stop
            assert testbed.missed_heartbeats == 0
        finally:
            client.close()
            testbed.close()
            bus.shutdown()
