"""Paced lockstep, gateway side: an idle model holds SYNC(k) until a ground request releases tick k."""

from __future__ import annotations

import threading
import time

from gateway.tick import HEARTBEAT_HOLD
from wire.codec import DRIVE_CMD, Codec, frame_id

codec = Codec()
HEARTBEAT_ID = frame_id("GATEWAY_HEARTBEAT")
ARC = {"arc_length_m": 1.0, "delta_heading_rad": 0.0}


def _heartbeat(frame, tick: int) -> int | None:
    """STATE of a GATEWAY_HEARTBEAT for `tick`, else None."""
    if frame.arbitration_id != HEARTBEAT_ID:
        return None
    d = codec.decode(frame)
    return int(d.signals["STATE"]) if int(d.signals["TICK"]) == tick else None


def _sync_and_see_held(testbed) -> list:
    """Send tick k's burst and SYNC; return the frames up to the gateway's first hold heartbeat for k."""
    k = testbed.tick
    testbed.send_burst()
    testbed.send_sync()
    frames = testbed.collect(lambda f: _heartbeat(f, k) == HEARTBEAT_HOLD, timeout_s=10.0)
    names = [codec.name_of(f.arbitration_id) for f in frames]
    assert frames and _heartbeat(frames[-1], k) == HEARTBEAT_HOLD, names
    return frames


def _holds(testbed, tick: int, count: int) -> list:
    """The frames up to `count` more hold heartbeats for `tick`; asserts they came and nothing else did."""
    frames: list = []
    for _ in range(count):
        got = testbed.collect(lambda f: _heartbeat(f, tick) == HEARTBEAT_HOLD, timeout_s=10.0)
        assert got and _heartbeat(got[-1], tick) == HEARTBEAT_HOLD, got
        frames += got
    assert all(_heartbeat(f, tick) == HEARTBEAT_HOLD for f in frames), frames
    return frames


def _finish(testbed) -> list:
    """Collect the frames of the released tick up to its final heartbeat, and go to the next tick."""
    k = testbed.tick
    frames = testbed.collect(lambda f: _heartbeat(f, k) not in (None, HEARTBEAT_HOLD), timeout_s=10.0)
    assert frames and _heartbeat(frames[-1], k) not in (None, HEARTBEAT_HOLD)
    testbed.tick += 1
    return frames


def test_an_idle_paced_gateway_holds_the_tick_and_runs_it_only_on_an_accepted_command(make_rig):
    rig = make_rig()
    rig.testbed.step()  # tick 0 without pace
    assert rig.gateway.set_pace(True) is True
    frames = _sync_and_see_held(rig.testbed)
    assert all(f.arbitration_id == HEARTBEAT_ID for f in frames)  # no setpoints: the tick did not run
    _holds(rig.testbed, 1, 2)  # holding goes on: hold heartbeats, and only those
    assert rig.gateway.stats.ticks == 1 and rig.gateway.status()["held"] is True
    reply = rig.gateway.submit("tc", "ARC", ARC)
    assert reply["status"] == "accepted"
    assert rig.gateway.stats.ticks == 2 and rig.model.seen[-1].tick == 1  # the reply came after tick 1 ran
    frames = _finish(rig.testbed)
    assert [f.arbitration_id for f in frames if f.arbitration_id != HEARTBEAT_ID][:6] == [
        frame_id(name) for name in DRIVE_CMD.values()]
    assert rig.published.telemetry[-1]["held"] is True and rig.published.telemetry[-1]["pace"] is True
    for _ in range(3):  # the command is active: ticks run without a hold
        assert rig.testbed.step() and rig.testbed.missed_heartbeats == 0
    assert rig.gateway.stats.held_ticks == 1


def test_a_rejected_command_releases_nothing(make_rig):
    rig = make_rig()
    rig.gateway.set_pace(True)
    _sync_and_see_held(rig.testbed)
    reply = rig.gateway.submit("tc", "ARC", {"arc_length_m": 1.0e6, "delta_heading_rad": 0.0})
    assert reply["status"] == "rejected"
    _holds(rig.testbed, 0, 2)  # still held: hold heartbeats, and only those
    assert rig.gateway.stats.ticks == 0 and rig.gateway.status()["held"] is True
    assert rig.gateway.set_pace(False) is False  # pace off: the held tick runs
    _finish(rig.testbed)
    assert rig.gateway.stats.ticks == 1 and rig.model.seen[-1].tick == 0


def test_advance_runs_exactly_n_ticks_then_holds_again(make_rig):
    rig = make_rig()
    rig.gateway.set_pace(True)
    _sync_and_see_held(rig.testbed)
    replies: list[dict] = []
    advancing = threading.Thread(target=lambda: replies.append(rig.gateway.advance(3)))
    advancing.start()
    _finish(rig.testbed)  # tick 0, released
    assert rig.testbed.step() and rig.testbed.step()  # ticks 1 and 2 run at once
    assert rig.testbed.missed_heartbeats == 0
    _sync_and_see_held(rig.testbed)  # tick 3 is held again
    advancing.join(timeout=10.0)
    assert replies and replies[0]["status"] == "ok" and replies[0]["tick"] == 2, replies
    assert replies[0]["held"] is True  # it answered once the next tick was held
    assert replies[0]["time_s"] == 2 * rig.testbed.tick_s
    assert [s.tick for s in rig.model.seen] == [0, 1, 2]
    assert rig.gateway.stats.held_ticks == 2


def test_pace_needs_the_lockstep_clock(make_rig):
    rig = make_rig(clock="realtime")
    assert rig.gateway.set_pace(True) is False
    assert rig.gateway.advance(1)["status"] == "rejected"


def test_pace_ends_when_its_holder_loses_authority_and_the_held_tick_runs(make_rig):
    rig = make_rig()
    holds_authority = threading.Event()
    holds_authority.set()
    rig.gateway.set_pace(True, still_valid=holds_authority.is_set)
    _sync_and_see_held(rig.testbed)
    assert rig.gateway.stats.ticks == 0
    holds_authority.clear()  # authority expired or went to someone else
    _finish(rig.testbed)
    assert rig.gateway.pace is False and rig.model.seen[-1].tick == 0
    assert rig.testbed.step() and rig.gateway.stats.held_ticks == 1  # no more holds


def test_a_command_held_mid_motion_stops_when_its_holder_loses_authority(make_rig):
    """hold_busy paused the rover mid-command; the holder's authority then expires. Nobody is there to
    watch it drive on: the command is stopped (a latched fault), and the held tick runs with zeros."""
    rig = make_rig()
    holds_authority = threading.Event()
    holds_authority.set()
    assert rig.gateway.set_pace(True, still_valid=holds_authority.is_set, hold_busy=True) is True
    _sync_and_see_held(rig.testbed)
    reply = rig.gateway.submit("tc", "ARC", ARC)
    assert reply["status"] == "accepted"
    _finish(rig.testbed)
    _sync_and_see_held(rig.testbed)
    for _ in range(20):  # drive: each tick held, then released by the holder
        replies: list[dict] = []
        advancing = threading.Thread(target=lambda got=replies: got.append(rig.gateway.advance(1)))
        advancing.start()
        _finish(rig.testbed)
        for i, rate in enumerate(rig.testbed.wheel_rate_rad_s):  # the wheels turn as commanded
            rig.testbed.wheel_angle_rad[i] += rate * rig.testbed.tick_s
        _sync_and_see_held(rig.testbed)  # the advance is answered once the next tick is held
        advancing.join(timeout=10.0)
        assert replies and replies[0]["status"] == "ok", replies
    assert any(abs(r) > 0 for r in rig.testbed.wheel_rate_rad_s)
    assert rig.gateway.status()["held"] is True
    holds_authority.clear()  # the conductor went quiet: its authority expired
    _finish(rig.testbed)
    assert rig.gateway.pace is False
    assert rig.testbed.wheel_rate_rad_s == [0.0] * 6  # the released tick stopped the wheels
    for _ in range(10):
        rig.testbed.step()
        assert rig.testbed.wheel_rate_rad_s == [0.0] * 6
    faulted = [e for e in rig.published.events if e["kind"] == "faulted"]
    assert [(e["command_id"], e["reason"]) for e in faulted] == [
        (reply["command_id"], "pace holder lost authority")]
    assert rig.model.telemetry()["active"] is None


def test_hold_busy_holds_a_running_command_until_the_holder_advances(make_rig):
    """A conductor acting mid-command (a 'during' step) needs the clock held while the rover drives."""
    rig = make_rig()
    assert rig.gateway.set_pace(True, hold_busy=True) is True
    _sync_and_see_held(rig.testbed)
    assert rig.gateway.submit("tc", "ARC", ARC)["status"] == "accepted"  # releases tick 0 only
    _finish(rig.testbed)
    frames = _sync_and_see_held(rig.testbed)  # tick 1: the command is active, and the tick is held
    assert all(f.arbitration_id == HEARTBEAT_ID for f in frames)
    assert rig.gateway.status()["held"] is True and rig.model.telemetry()["active"] is not None
    replies: list[dict] = []
    advancing = threading.Thread(target=lambda: replies.append(rig.gateway.advance(2)))
    advancing.start()
    _finish(rig.testbed)
    assert rig.testbed.step()
    _sync_and_see_held(rig.testbed)  # tick 3 held again, still driving
    advancing.join(timeout=10.0)
    assert replies and replies[0]["status"] == "ok" and replies[0]["tick"] == 2, replies
    assert rig.gateway.set_pace(True) is True  # hold_busy off: the running command's ticks run free
    _finish(rig.testbed)
    for _ in range(3):
        assert rig.testbed.step() and rig.testbed.missed_heartbeats == 0
    assert [s.tick for s in rig.model.seen] == list(range(7))


def test_an_advance_whose_tick_ran_before_a_testbed_restart_is_answered_ok(make_rig):
    """The reset's own advance: the released tick runs, then the emulator restarts at once and the
    gateway's tick numbers start again. A waiter that looks only after the restart (a loaded machine)
    must still see its tick as run; comparing tick numbers it waited 3 s and answered 'rejected'."""
    rig = make_rig()
    rig.gateway.set_pace(True)
    _sync_and_see_held(rig.testbed)
    looked = threading.Event()
    restart_seen = threading.Event()
    await_tick = rig.gateway._await_tick

    def late_waiter(ticks_done: int) -> bool:
        restart_seen.wait(timeout=10.0)
        looked.set()
        return await_tick(ticks_done)

    rig.gateway._await_tick = late_waiter
    replies: list[dict] = []
    advancing = threading.Thread(target=lambda: replies.append(rig.gateway.advance(1)))
    advancing.start()
    _finish(rig.testbed)  # tick 0, released, runs
    rig.testbed.tick = 0  # the testbed restarts: its next SYNC is tick 0 at sim time 0 again
    _sync_and_see_held(rig.testbed)
    assert rig.gateway.stats.restarts == 1
    restart_seen.set()
    advancing.join(timeout=10.0)
    assert looked.is_set() and replies, replies
    assert replies[0]["status"] == "ok", replies[0]


def _release_held_tick_by(rig, request, kind: str) -> tuple[dict, list[int], list]:
    """Under pace, with the tick held and event publishing slowed (a zenoh put that blocks a while:
    congestion, a loaded host), call `request()` (it releases the held tick) from its own thread: its
    reply, how many `kind` events were published when the released tick ran, and that tick's frames."""
    rig.gateway.set_pace(True)
    _sync_and_see_held(rig.testbed)
    seen_by_tick: list[int] = []
    tick = rig.model.tick

    def counting_tick(sensors):
        seen_by_tick.append(sum(e["kind"] == kind for e in rig.published.events))
        return tick(sensors)

    rig.model.tick = counting_tick
    publish = rig.published.publish_event

    def slow_publish(event: dict) -> None:
        time.sleep(0.2)
        publish(event)

    rig.published.publish_event = slow_publish
    replies: list[dict] = []
    requesting = threading.Thread(target=lambda: replies.append(request()))
    requesting.start()
    frames = _finish(rig.testbed)  # the tick the request released
    requesting.join(timeout=10.0)
    assert replies, "no reply"
    return replies[0], seen_by_tick, frames


def test_a_reset_publishes_its_event_before_the_tick_it_releases_runs(make_rig):
    """Under pace a reset releases one held tick. Its `reset` event comes first: released before it, that
    tick (its telemetry, the emulator's truth after it) could be heard and logged before the reset that
    began the run, and a log split at reset events lost a run's first truth (seen under load)."""
    rig = make_rig()
    reply, resets_seen_by_tick, _ = _release_held_tick_by(rig, lambda: rig.gateway.reset("tc"), "reset")
    assert reply["status"] == "reset", reply
    assert resets_seen_by_tick == [1], "the released tick ran before the reset's event was published"


def test_a_panic_publishes_its_event_before_the_tick_it_releases_runs(make_rig):
    """Under pace a panic releases one held tick, as a reset does, and its `panic` event comes first: the
    ground hears that the rover was stopped before the telemetry of the tick that shows it stopped."""
    rig = make_rig()
    reply, panics_seen_by_tick, frames = _release_held_tick_by(
        rig, lambda: rig.gateway.panic("tc", "test buddy"), "panic")
    assert reply["status"] == "latched", reply
    assert panics_seen_by_tick == [1], "the released tick ran before the panic's event was published"
    assert any(codec.name_of(f.arbitration_id) == "ESTOP" for f in frames), "no ESTOP on the bus"
