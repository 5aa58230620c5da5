"""The control tick against a scripted testbed on a virtual bus: order, sensors, panic, silence."""

from __future__ import annotations

import math

import can
import pytest

from gateway.stack import wait_for
from logs.review import read_log
from wire.codec import DRIVE_ANGLE_SPAN_RAD, DRIVE_CMD, ESTOP_SOURCE, STEER_CMD, Codec, frame_id

codec = Codec()
ESTOP, ESTOP_RESET, HEARTBEAT = (frame_id(n) for n in ("ESTOP", "ESTOP_RESET", "GATEWAY_HEARTBEAT"))
DRIVE_CMD_IDS = {frame_id(n) for n in DRIVE_CMD.values()}
COMMAND_IDS = DRIVE_CMD_IDS | {frame_id(n) for n in STEER_CMD.values()}
TICK_ORDER = [frame_id(n) for n in (*DRIVE_CMD.values(), *STEER_CMD.values(), "GATEWAY_HEARTBEAT")]


def _names(frames):
    return [codec.name_of(f.arbitration_id) for f in frames]


def _ticks(frames):
    return {int(codec.decode(f).signals["TICK"]) for f in frames if f.arbitration_id != ESTOP}


def test_each_sync_is_answered_with_drive_steer_then_heartbeat_for_that_tick(make_rig):
    rig = make_rig()
    for k in range(5):
        frames = rig.testbed.step()
        assert [f.arbitration_id for f in frames] == TICK_ORDER
        assert _ticks(frames) == {k}
    assert rig.testbed.missed_heartbeats == 0
    assert rig.gateway.stats.ticks == 5 and rig.gateway.stats.imu_late == 0


def test_sensors_carry_this_ticks_frames_and_silent_nodes_as_none(make_rig):
    rig = make_rig(silent=("DRIVE_LM", "STEER_RR"))
    for _ in range(13):
        rig.testbed.step()
    first, last = rig.model.seen[0], rig.model.seen[-1]
    assert first.tick == 0 and last.tick == 12 and last.time_s == pytest.approx(1.5)
    assert first.drive[1] is None and first.steer[3] is None  # LM drive and RR steer are silent
    assert all(first.drive[i] is not None for i in (0, 2, 3, 4, 5))
    assert all(first.steer[i] is not None for i in (0, 1, 2))
    assert first.drive[0].current_a == pytest.approx(1.0) and first.steer[0].current_a == pytest.approx(0.5)
    assert len(last.imu) == 1 and last.imu[0].time_s == pytest.approx(1.5)
    assert last.umbilical is not None and last.umbilical.paid_out_m == pytest.approx(2.0)
    assert last.umbilical.length_m == pytest.approx(30.0) and last.hazards == ()


def test_drive_angles_are_unwrapped_across_the_32_bit_wire_range(make_rig):
    start = DRIVE_ANGLE_SPAN_RAD / 2 - 0.01  # the first forward move wraps the wire value
    rig = make_rig(start_angle_rad=start)
    rig.testbed.step()
    accepted = rig.gateway.submit("tc", "ARC", {"arc_length_m": 0.5, "delta_heading_rad": 0.0})
    assert accepted["status"] == "accepted"
    for _ in range(40):
        rig.testbed.step()
    assert rig.model.seen[0].drive[0].angle_rad == pytest.approx(start, abs=1e-5)
    lf = [s.drive[0].angle_rad for s in rig.model.seen]
    # continuous and increasing, not a jump of -42950 rad at the wrap
    assert all(b >= a - 1e-9 for a, b in zip(lf, lf[1:], strict=False))
    assert lf[-1] > DRIVE_ANGLE_SPAN_RAD / 2


def test_invalid_command_is_rejected_with_the_reason_and_nothing_moves(make_rig):
    rig = make_rig()
    reply = rig.gateway.submit("tc", "ARC", {"arc_length_m": 1.0e6, "delta_heading_rad": 0.0})
    assert reply["status"] == "rejected" and "arc_length_m" in reply["reason"]
    reply = rig.gateway.submit("tc", "FLY", {})
    assert set(reply) == {"status", "reason"} and "unknown command 'FLY'" in reply["reason"]
    for _ in range(4):
        frames = rig.testbed.step()
        for f in frames:
            if f.arbitration_id in DRIVE_CMD_IDS:
                assert codec.decode(f).signals["ENABLE"] == 0
    assert rig.testbed.wheel_rate_rad_s == [0.0] * 6


def test_panic_puts_estop_on_the_bus_before_the_next_tick_and_latches(make_rig):
    rig = make_rig()
    rig.testbed.step()
    rig.gateway.submit("tc", "ARC", {"arc_length_m": 1.0, "delta_heading_rad": 0.0})
    for _ in range(30):
        rig.testbed.step()
    assert any(abs(r) > 0 for r in rig.testbed.wheel_rate_rad_s), "should be driving before the panic"
    reply = rig.gateway.panic("buddy", "panic button")
    assert reply["status"] == "latched"
    got = rig.testbed.collect(lambda m: m.arbitration_id == ESTOP, timeout_s=2.0)
    assert got and got[-1].arbitration_id == ESTOP  # no tick ran in between: the handler sent it
    assert codec.decode(got[-1]).signals["SOURCE"] == ESTOP_SOURCE["panic_request"]
    assert rig.testbed.wheel_rate_rad_s == [0.0] * 6
    tick = rig.testbed.tick
    frames = rig.testbed.step()
    assert _names(frames)[0] == "ESTOP" and [f.arbitration_id for f in frames[1:]] == TICK_ORDER
    assert all(codec.decode(f).signals["ENABLE"] == 0 for f in frames if f.arbitration_id in COMMAND_IDS)
    # a tick's events and telemetry are published after its command frames, on which step() returned
    assert wait_for(lambda: {"panic", "faulted"} <= {e["kind"] for e in rig.published.events}, 10.0)
    assert wait_for(lambda: any(t.get("tick") == tick for t in list(rig.published.telemetry)), 10.0)
    assert next(t for t in rig.published.telemetry if t.get("tick") == tick)["estop"] is True
    reset = rig.gateway.reset("tc")
    assert reset == {"status": "reset"}
    got = rig.testbed.collect(lambda m: m.arbitration_id == ESTOP_RESET, timeout_s=2.0)
    assert got and got[-1].arbitration_id == ESTOP_RESET and rig.testbed.estop is False


SILENCE_S = 3.0
"""Silence bound (wall s) for the silence tests: a loaded machine can stall a test thread for longer than
the 0.3 s these tests once used between two SYNCs, which then read as a silence before the test stopped
speaking. 3 s only makes them wait longer."""


def test_a_silent_testbed_stops_all_motion_and_faults_the_active_command(make_rig):
    rig = make_rig(silence_s=SILENCE_S)
    rig.testbed.step()
    reply = rig.gateway.submit("tc", "ARC", {"arc_length_m": 1.0, "delta_heading_rad": 0.0})
    for _ in range(30):
        rig.testbed.step()
    assert any(abs(r) > 0 for r in rig.testbed.wheel_rate_rad_s)
    # no more SYNC: after the silence bound the gateway stops everything on its own
    got = rig.testbed.collect(lambda m: m.arbitration_id == HEARTBEAT, timeout_s=10 * SILENCE_S)
    assert got and got[0].arbitration_id == ESTOP
    assert rig.testbed.wheel_rate_rad_s == [0.0] * 6
    assert wait_for(lambda: any(e["kind"] == "faulted" for e in rig.published.events), 30.0)
    faulted = [e for e in rig.published.events if e["kind"] == "faulted"]
    assert faulted[0]["command_id"] == reply["command_id"]
    assert faulted[0]["reason"] == "testbed silent"
    assert rig.gateway.model.telemetry()["estop"] is True  # latched until the conductor resets
    assert rig.gateway.stats.silences == 1


def test_the_mcap_holds_every_frame_both_ways(make_rig):
    rig = make_rig()
    for _ in range(10):
        rig.testbed.step()
    rig.gateway.stop(send_stop=False)
    rig.recorder.close()
    data = read_log(rig.recorder.path)
    for name in ("SYNC", "DRIVE_STATUS_LF", "STEER_STATUS_RR", "UMBILICAL_STATUS", "HAZARD"):
        assert data.frames_rx[frame_id(name)] == 10, name
    assert data.frames_tx[HEARTBEAT] == 10 and data.frames_tx[frame_id("DRIVE_CMD_LF")] == 10
    assert len(rig.testbed.received) == sum(data.frames_tx.values())
    assert data.messages_by_topic["/telemetry"] == 10 and data.messages_by_topic["/imu"] == 10
    assert math.isclose(data.estimate[-1].time_s, 9 * 0.125)


def test_realtime_clock_ticks_on_its_own_timer_without_sync(make_rig):
    rig = make_rig(clock="realtime", tick_s=0.05)
    ticks = set()
    for _ in range(6):  # the testbed sends its status frames but never a SYNC
        rig.testbed.send_burst()
        got = rig.testbed.collect(lambda m: m.arbitration_id == HEARTBEAT, timeout_s=2.0)
        assert got and got[-1].arbitration_id == HEARTBEAT
        ticks.add(int(codec.decode(got[-1]).signals["TICK"]))
    assert len(ticks) >= 5 and rig.gateway.stats.syncs == 0
    assert any(s.drive[0] is not None for s in rig.model.seen)
    times = [s.time_s for s in rig.model.seen]
    assert all(b > a for a, b in zip(times, times[1:], strict=False))


def test_a_lost_imu_packet_costs_one_bounded_wait_not_one_per_tick(make_rig):
    # 2 s, not 0.05 s: a packet that is only late on a loaded machine must not count as lost here; the lost
    # one then costs one 2 s wait (the bound itself is what `vstb bench` measures, not this test).
    rig = make_rig(lose_imu_at=(3,), imu_wait_s=2.0)
    rig.testbed.heartbeat_timeout_s = 30.0  # the tick that waits 2 s for its lost packet is still answered
    for _ in range(12):
        rig.testbed.step()
    assert rig.gateway.stats.imu_late == 1
    assert [len(s.imu) for s in rig.model.seen] == [1, 1, 1, 0] + [1] * 8
    assert rig.testbed.missed_heartbeats == 0


def test_malformed_and_unknown_frames_are_counted_recorded_and_dropped(make_rig):
    rig = make_rig()
    rig.testbed.step()
    drive_lf = frame_id("DRIVE_STATUS_LF")
    short = can.Message(arbitration_id=drive_lf, data=b"\x01\x02", is_extended_id=False)
    rig.testbed.bus.send(short)
    rig.testbed.bus.send(can.Message(arbitration_id=0x5AA, data=bytes(8), is_extended_id=False))  # not in DBC
    rig.testbed.bus.send(can.Message(arbitration_id=0x1ABCDEF, data=bytes(4), is_extended_id=True))
    for _ in range(3):
        frames = rig.testbed.step()
        assert [f.arbitration_id for f in frames] == TICK_ORDER
    assert rig.gateway.codec.stats.bad_length == 1 and rig.gateway.codec.stats.unknown_id == 2
    assert rig.model.seen[1].drive[0] is not None  # the good DRIVE_STATUS_LF of that tick still counts
    rig.gateway.stop(send_stop=False)
    rig.recorder.close()
    data = read_log(rig.recorder.path)
    assert data.frames_rx[0x5AA] == 1 and data.frames_rx[0x1ABCDEF] == 1 and data.frames_rx[drive_lf] == 5


def test_realtime_silence_fires_once_while_the_timer_keeps_ticking(make_rig):
    rig = make_rig(clock="realtime", tick_s=0.05, silence_s=SILENCE_S)
    for _ in range(3):
        rig.testbed.send_burst()
        rig.testbed.collect(lambda m: m.arbitration_id == HEARTBEAT, timeout_s=2.0)
    # the status frames stop; the gateway's own timer goes on ticking
    got = rig.testbed.collect(lambda m: m.arbitration_id == ESTOP, timeout_s=10 * SILENCE_S)
    assert got and got[-1].arbitration_id == ESTOP
    ticks_at_silence = rig.gateway.stats.ticks
    rig.testbed.collect(timeout_s=0.5)
    assert rig.gateway.stats.ticks > ticks_at_silence
    assert rig.gateway.stats.silences == 1
    assert sum(e["kind"] == "faulted" and e["reason"] == "testbed silent" for e in rig.published.events) == 1


def _restart(testbed) -> None:
    """The emulator process restarted: tick, clock, IMU count and encoders from zero, no latch."""
    testbed.tick, testbed.imu_count, testbed.estop = 0, 0, False
    testbed.wheel_angle_rad = [0.0] * 6
    testbed.wheel_rate_rad_s = [0.0] * 6


SILENCE_S = 1.5
"""Wall-clock silence bound of the silence tests: generous, so a loaded machine's pause between two
scripted ticks is not taken for a silence; each test waits for the silence it provokes."""


def test_a_reset_is_refused_while_the_testbed_is_silent(make_rig):
    rig = make_rig(silence_s=SILENCE_S)
    rig.gateway.submit("tc", "ARC", {"arc_length_m": 1.0, "delta_heading_rad": 0.0})
    for _ in range(5):
        rig.testbed.step()
    rig.testbed.collect(lambda m: m.arbitration_id == ESTOP, timeout_s=5.0)  # the silence ESTOP
    assert wait_for(lambda: rig.gateway.testbed_state == "silent", 10.0)
    reply = rig.gateway.reset("tc")
    assert reply["status"] == "rejected" and reply["reason"].startswith("testbed silent"), reply
    assert rig.gateway.model.telemetry()["estop"] is True
    late = rig.gateway.submit("tc", "ARC", {"arc_length_m": 1.0, "delta_heading_rad": 0.0})
    assert late["status"] == "rejected" and "reset first" in late["reason"]
    assert rig.gateway.status()["testbed"] == "silent"


def test_a_command_accepted_before_a_silence_never_runs_on_a_restarted_testbed(make_rig):
    rig = make_rig(silence_s=SILENCE_S)
    before = rig.gateway.submit("tc", "ARC", {"arc_length_m": 2.0, "delta_heading_rad": 0.0})
    queued = rig.gateway.submit("tc", "ARC", {"arc_length_m": 2.0, "delta_heading_rad": 0.0})
    assert before["status"] == queued["status"] == "accepted"
    for _ in range(5):
        rig.testbed.step()
    rig.testbed.collect(lambda m: m.arbitration_id == ESTOP, timeout_s=5.0)
    assert wait_for(lambda: rig.gateway.testbed_state == "silent", 10.0)
    _restart(rig.testbed)
    for _ in range(20):
        rig.testbed.step()
        assert rig.testbed.wheel_rate_rad_s == [0.0] * 6  # nobody has commanded this testbed
    assert rig.gateway.stats.restarts == 1 and rig.gateway.testbed_state == "back"
    reasons = [e["reason"] for e in rig.published.events if e["kind"] == "faulted"]
    assert "testbed silent" in reasons and "testbed restarted" in reasons
    assert rig.gateway.reset("tc") == {"status": "reset"}  # every node has reported since it came back
    for _ in range(20):
        rig.testbed.step()
        assert rig.testbed.wheel_rate_rad_s == [0.0] * 6  # the reset moves nothing; the old queue is gone
    started = {e["command_id"] for e in rig.published.events if e["kind"] == "started"}
    assert queued["command_id"] not in started
    assert abs(rig.model.telemetry()["odometer_m"]) < 0.5  # no jump from the encoders starting at zero
    fresh = rig.gateway.submit("tc", "ARC", {"arc_length_m": 1.0, "delta_heading_rad": 0.0})
    assert fresh["status"] == "accepted"
    for _ in range(60):
        rig.testbed.step()
    assert any(abs(r) > 0 for r in rig.testbed.wheel_rate_rad_s) or rig.testbed.wheel_angle_rad[0] > 0


def test_a_testbed_restarted_within_the_silence_bound_latches_the_stop(make_rig):
    rig = make_rig(silence_s=30.0)  # no silence in this test: only the tick going back
    rig.gateway.submit("tc", "ARC", {"arc_length_m": 2.0, "delta_heading_rad": 0.0})
    for _ in range(30):
        rig.testbed.step()
    assert any(abs(r) > 0 for r in rig.testbed.wheel_rate_rad_s)
    _restart(rig.testbed)
    rig.testbed.step()
    assert rig.testbed.estop is True  # the gateway put ESTOP on the bus at once
    for _ in range(5):
        rig.testbed.step()
        assert rig.testbed.wheel_rate_rad_s == [0.0] * 6
    faulted = [e for e in rig.published.events if e["kind"] == "faulted"]
    assert faulted[-1]["reason"] == "testbed restarted" and faulted[-1]["detail"]["tick"] == 0
    assert rig.gateway.model.telemetry()["estop"] is True


def _realtime_step(testbed) -> None:
    """One tick of a realtime testbed: its burst and SYNC, the gateway's next answer (its own clock), the
    wheels moved by what it commanded."""
    testbed.send_burst()
    testbed.send_sync()
    testbed.collect(lambda m: m.arbitration_id == HEARTBEAT, timeout_s=2.0)
    for i, rate in enumerate(testbed.wheel_rate_rad_s):
        testbed.wheel_angle_rad[i] += rate * testbed.tick_s
    testbed.tick += 1


def test_a_realtime_testbed_whose_clock_goes_back_latches_the_stop(make_rig):
    """An emulator reset (or a new emulator process) under the realtime clock: the encoders start again
    at zero, and the command that was driving must stop, as in lockstep, not drive on from there."""
    rig = make_rig(clock="realtime", tick_s=0.05, silence_s=30.0)
    reply = rig.gateway.submit("tc", "ARC", {"arc_length_m": 2.0, "delta_heading_rad": 0.0})
    for _ in range(30):
        _realtime_step(rig.testbed)
    assert any(abs(r) > 0 for r in rig.testbed.wheel_rate_rad_s)
    _restart(rig.testbed)
    _realtime_step(rig.testbed)
    assert rig.testbed.estop is True  # the gateway put ESTOP on the bus at once
    for _ in range(10):
        _realtime_step(rig.testbed)
        assert rig.testbed.wheel_rate_rad_s == [0.0] * 6
    faulted = [e for e in rig.published.events if e["kind"] == "faulted"]
    assert [(e["command_id"], e["reason"]) for e in faulted] == [(reply["command_id"], "testbed restarted")]
    assert faulted[0]["detail"]["tick"] == 0 and faulted[0]["detail"]["last_tick"] == 29
    assert rig.gateway.model.telemetry()["estop"] is True and rig.gateway.stats.restarts == 1


def test_a_tick_the_model_raised_in_stops_the_command_for_good(make_rig):
    """A model bug is a fault like any other: ESTOP, the command gone, the stop latched; the next tick
    that does not raise must not take the command up again."""
    rig = make_rig(silence_s=30.0)
    reply = rig.gateway.submit("tc", "ARC", {"arc_length_m": 2.0, "delta_heading_rad": 0.0})
    for _ in range(30):
        rig.testbed.step()
    assert any(abs(r) > 0 for r in rig.testbed.wheel_rate_rad_s)
    real_tick = rig.model.tick
    raised = []

    def tick_once_broken(sensors):
        if not raised:
            raised.append(sensors.tick)
            raise ZeroDivisionError("a model bug")
        return real_tick(sensors)

    rig.model.tick = tick_once_broken
    frames = rig.testbed.step()
    assert raised and ESTOP in [f.arbitration_id for f in frames] and rig.testbed.estop is True
    for _ in range(10):
        rig.testbed.step()
        assert rig.testbed.wheel_rate_rad_s == [0.0] * 6
    faulted = [e for e in rig.published.events if e["kind"] == "faulted"]
    assert [e["command_id"] for e in faulted] == [reply["command_id"]]
    assert faulted[0]["reason"] == "model tick failed: ZeroDivisionError('a model bug')"
    telemetry = rig.model.telemetry()
    assert telemetry["active"] is None and telemetry["estop"] is True and rig.gateway.stats.tick_errors == 1


def test_a_reset_after_a_return_waits_for_every_motion_node(make_rig):
    rig = make_rig(silence_s=SILENCE_S)
    for _ in range(3):
        rig.testbed.step()
    rig.testbed.collect(lambda m: m.arbitration_id == ESTOP, timeout_s=5.0)
    assert wait_for(lambda: rig.gateway.testbed_state == "silent", 10.0)
    rig.testbed.silent = {"DRIVE_LM", "STEER_RR"}
    for _ in range(3):
        rig.testbed.step()
    reply = rig.gateway.reset("tc")
    assert reply["status"] == "rejected" and "DRIVE_LM, STEER_RR" in reply["reason"], reply
    rig.testbed.silent = set()
    rig.testbed.step()
    assert rig.gateway.reset("tc") == {"status": "reset"}
    assert rig.gateway.testbed_state == "up"


def test_a_verdict_is_flushed_into_the_live_log_at_once_and_truth_waits_for_the_interval(make_rig) -> None:
    """A verdict ends a test, and a reader of the live log (a Monte Carlo worker) waits for it."""
    rig = make_rig()
    asked: list[str] = []
    rig.recorder.flush_soon = lambda: asked.append("flush")  # type: ignore[method-assign]
    rig.gateway.record_external("truth", {"time_s": 0.125, "tick": 1, "x": 0.0, "y": 0.0, "heading": 0.0})
    assert asked == []
    rig.gateway.record_external("/verdicts", {"test": "T3.4", "passed": False, "reason": "missed"})
    assert asked == ["flush"]
