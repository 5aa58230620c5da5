"""Fault protection: each fault stops all motion, names itself, drops the queue and latches until reset."""

from __future__ import annotations

import math

import pytest

from firmware_model import geometry
from firmware_model.commands import parse_command
from firmware_model.executive import MobilityModel, ModelConfig
from firmware_model.interface import ImuSample, Obstacle, Sensors, UmbilicalStatus, VoFix

from .conftest import run_until_idle


def submit(model, name, **args):
    return model.submit(parse_command(name, args))


def drive_then(model, plant, inject, ticks_before=60, max_ticks=400):
    """Start a 5 m ARC (plus a queued TURN), drive a while, inject a condition; return (events, setpoints)."""
    assert submit(model, "ARC", arc_length_m=5.0, delta_heading_rad=0.0).accepted
    assert submit(model, "TURN", delta_heading_rad=1.0).accepted
    for _ in range(ticks_before):
        sp, _ = model.tick(plant.sensors())
        plant.step(sp)
    assert model.telemetry()["active"]["command"] == "ARC"
    inject(plant)
    events = []
    for _ in range(max_ticks):
        sp, ev = model.tick(plant.sensors())
        events.extend(ev)
        plant.step(sp)
        if any(e.kind == "faulted" for e in ev):
            return events, sp
    raise AssertionError("no fault reported")


def assert_stopped_and_latched(model, events, sp, reason):
    faulted = [e for e in events if e.kind == "faulted"]
    assert len(faulted) == 1
    assert (faulted[0].command, faulted[0].reason) == ("ARC", reason)
    assert faulted[0].detail["dropped"] == [2]  # the queued TURN: a sequence stops on the first fault
    assert sp.drive_rate_rad_s == (0.0,) * 6 and not any(sp.drive_enable)
    t = model.telemetry()
    assert t["faults"] == [reason] and t["active"] is None and t["queue"] == []
    ack = submit(model, "TURN", delta_heading_rad=0.5)
    assert not ack.accepted and ack.reason == f"faulted ({reason}): reset first"
    return faulted[0]


def _set(attr, value):
    def inject(plant):
        setattr(plant, attr, value)
    return inject


@pytest.mark.parametrize(
    ("inject", "reason", "detail"),
    [
        (_set("stalled_wheel", 0), "drive_stall", {"wheel": "LF"}),
        (_set("drive_faults", frozenset({"stall"})), "drive_stall", {"wheel": "LF"}),
        (_set("drive_current_a", 20.0), "drive_overcurrent", {"wheel": "LF", "current_a": 20.0}),
        (_set("drive_faults", frozenset({"overcurrent"})), "drive_overcurrent", {"wheel": "LF"}),
        (_set("steer_faults", frozenset({"stall"})), "steer_stall", {"corner": "LF"}),
        (_set("steer_faults", frozenset({"overcurrent"})), "steer_overcurrent", {"corner": "LF"}),
        (_set("imu_silent", True), "imu_stale", {"limit_s": 0.5}),
        (_set("tilt_rad", math.radians(35.0)), "tilt", {"roll_rad": math.radians(35.0)}),
        (_set("silent_drive", 2), "can_silence", {"node": "DRIVE_LR"}),
        (_set("umbilical", UmbilicalStatus(paid_out_m=10.0, length_m=10.0, tension_n=200.0, taut=True)),
         "umbilical_limit", {"taut": True}),
    ],
)
def test_each_fault_stops_motion_and_latches(inject, reason, detail, plant):
    model = MobilityModel()
    events, sp = drive_then(model, plant, inject)
    event = assert_stopped_and_latched(model, events, sp, reason)
    for key, value in detail.items():
        assert event.detail[key] == value
    assert [e.kind for e in model.reset()] == ["reset"]
    assert model.telemetry()["faults"] == []


@pytest.mark.parametrize(
    ("inject", "reason"),
    [
        (_set("drive_faults", frozenset({"stall"})), "drive_stall"),
        (_set("drive_current_a", 20.0), "drive_overcurrent"),
        (_set("steer_faults", frozenset({"overcurrent"})), "steer_overcurrent"),
        (_set("imu_silent", True), "imu_stale"),
        (_set("tilt_rad", math.radians(35.0)), "tilt"),
        (_set("silent_drive", 2), "can_silence"),
    ],  # a taut umbilical refuses the command when it is sent (test_executive_commands)
)
def test_a_command_that_starts_on_a_fault_already_there_never_turns_a_wheel(inject, reason, plant):
    model = MobilityModel()
    inject(plant)
    for _ in range(40):  # an idle rover does not fault: the condition waits for a command
        sp, _ = model.tick(plant.sensors())
        plant.step(sp)
    assert submit(model, "ARC", arc_length_m=1.0, delta_heading_rad=0.0).accepted  # straight: no steer first
    sp, events = model.tick(plant.sensors())
    assert [(e.kind, e.reason) for e in events if e.kind in ("started", "faulted")] == [
        ("started", ""), ("faulted", reason)]
    assert sp.drive_rate_rad_s == (0.0,) * 6 and not any(sp.drive_enable)
    assert model.telemetry()["faults"] == [reason]


def test_stall_needs_the_stall_time_not_one_slow_tick(plant):
    model = MobilityModel()
    injected_at = []

    def inject(p):
        injected_at.append(p.time_s)
        p.stalled_wheel = 3

    events, _ = drive_then(model, plant, inject)
    faulted = next(e for e in events if e.kind == "faulted")
    assert faulted.detail["wheel"] == "RF"
    assert faulted.time_s - injected_at[0] >= ModelConfig().drive_stall_s


def test_silence_faults_only_after_the_silence_window(plant):
    model = MobilityModel()
    events, _ = drive_then(model, plant, _set("silent_drive", 4))
    faulted = next(e for e in events if e.kind == "faulted")
    assert faulted.detail["silent_s"] > ModelConfig().can_silence_s


def test_non_finite_readings_count_as_silence(plant):
    model = MobilityModel()
    original = plant.sensors

    def nan_sensors():
        s = original()
        drive = list(s.drive)
        drive[1] = type(drive[1])(math.nan, 0.0, 1.0)
        return type(s)(s.time_s, s.tick, tuple(drive), s.steer, s.imu, s.umbilical, s.hazards, s.vo_fixes)

    def inject(p):
        p.sensors = nan_sensors

    events, sp = drive_then(model, plant, inject)
    assert_stopped_and_latched(model, events, sp, "can_silence")
    assert math.isfinite(model.telemetry()["pose"]["x"])


def test_steer_timeout_when_a_corner_cannot_reach_its_angle(plant):
    model = MobilityModel(ModelConfig(steer_timeout_s=8.0))  # 48 deg at 10 deg/s takes 4.8 s
    plant.steer_stuck = 2  # RF
    submit(model, "TURN", delta_heading_rad=1.0)
    events = []
    for _ in range(100):  # 12.5 s
        sp, ev = model.tick(plant.sensors())
        events.extend(ev)
        plant.step(sp)
    faulted = [e for e in events if e.kind == "faulted"]
    assert [(e.command, e.reason) for e in faulted] == [("TURN", "steer_timeout")]
    assert faulted[0].detail["corners"] == ["RF"]
    assert faulted[0].time_s == pytest.approx(8.0 + 0.125, abs=0.13)
    assert plant.heading == 0.0  # wheels never drove


def test_guarded_hazard_appearing_in_the_path_stops_the_drive(plant):
    model = MobilityModel()
    submit(model, "GUARDED", enable=True)

    def inject(p):
        p.hazards = (Obstacle(3.0, 0.5, 0.3),)

    events, sp = drive_then(model, plant, inject)
    faulted = [e for e in events if e.kind == "faulted"]
    assert faulted[0].reason == "hazard"
    assert faulted[0].detail["obstacle"] == {"x": 3.0, "y": 0.5, "radius": 0.3}
    assert sp.drive_rate_rad_s == (0.0,) * 6


def test_hazard_outside_the_path_is_ignored(plant, run):
    model = MobilityModel()
    submit(model, "GUARDED", enable=True)
    plant.hazards = (Obstacle(3.0, 3.0, 0.3),)
    submit(model, "ARC", arc_length_m=2.0, delta_heading_rad=0.0)
    events = run(model, plant)
    assert [e.reason for e in events if e.kind == "completed"] == ["mode_set", "distance"]


def test_panic_latches_estop_until_reset(plant):
    model = MobilityModel()
    submit(model, "ARC", arc_length_m=5.0, delta_heading_rad=0.0)
    submit(model, "TURN", delta_heading_rad=1.0)
    for _ in range(40):
        sp, _ = model.tick(plant.sensors())
        plant.step(sp)
    events = model.panic("test buddy")
    assert [(e.kind, e.reason) for e in events] == [("panic", "panic stop"), ("faulted", "panic stop")]
    assert events[0].detail["source"] == "test buddy" and events[1].detail["dropped"] == [2]
    for _ in range(5):
        sp, _ = model.tick(plant.sensors())
        plant.step(sp)
        assert sp.estop and sp.drive_rate_rad_s == (0.0,) * 6
    assert model.telemetry()["estop"] is True
    ack = submit(model, "TURN", delta_heading_rad=0.2)
    assert not ack.accepted and ack.reason == "panic stop latched: reset first"
    assert [e.kind for e in model.panic("again")] == ["panic"]  # already latched: nothing more to fault
    reset = model.reset()
    assert reset[0].kind == "reset" and reset[0].detail == {"estop": True, "faults": []}
    sp, _ = model.tick(plant.sensors())
    assert not sp.estop and model.telemetry()["estop"] is False
    assert submit(model, "TURN", delta_heading_rad=0.2).accepted


def test_an_idle_rover_does_not_fault_on_silence(plant):
    model = MobilityModel()
    plant.silent_drive = 0
    plant.imu_silent = True
    for _ in range(40):
        sp, ev = model.tick(plant.sensors())
        plant.step(sp)
        assert not [e for e in ev if e.kind == "faulted"]
    assert model.telemetry()["faults"] == []
    submit(model, "ARC", arc_length_m=1.0, delta_heading_rad=0.0)
    reasons = []
    for _ in range(3):
        sp, ev = model.tick(plant.sensors())
        plant.step(sp)
        reasons += [e.reason for e in ev if e.kind == "faulted"]
    assert reasons == ["can_silence"]


def test_guarded_ignores_obstacles_beyond_an_until_stop(plant, run):
    """ARC_UNTIL_TO stops at the waydisc 1 m short of the goal; an obstacle past it is not in its path."""
    model = MobilityModel()
    plant.hazards = (Obstacle(7.5, 0.0, 0.3),)
    submit(model, "GUARDED", enable=True)
    submit(model, "NAV_GOAL", x_m=4.0, y_m=0.2)
    assert submit(model, "ARC_UNTIL_TO", arc_length_m=10.0, delta_heading_rad=0.0, waydisc_m=1.0).accepted
    events = run(model, plant)
    assert [e.reason for e in events if e.kind in ("completed", "faulted")][-1] == "waydisc"
    assert math.hypot(4.0 - plant.x, 0.2 - plant.y) == pytest.approx(1.0, abs=0.01)


def test_abort_from_outside_faults_the_active_command_with_its_reason_and_can_latch_estop():
    from firmware_model.commands import parse_command
    from firmware_model.executive import MobilityModel

    model = MobilityModel()
    first = model.submit(parse_command("ARC", {"arc_length_m": 1.0, "delta_heading_rad": 0.0}))
    queued = model.submit(parse_command("ARC", {"arc_length_m": 1.0, "delta_heading_rad": 0.0}))
    assert first.accepted and queued.accepted
    events = model.abort("testbed silent", {"silent_for_s": 1.2}, estop=True)
    assert [e.kind for e in events] == ["faulted"]
    assert events[0].reason == "testbed silent" and events[0].detail["silent_for_s"] == 1.2
    assert events[0].detail["dropped"] == [first.command_id, queued.command_id]
    telemetry = model.telemetry()
    assert telemetry["estop"] is True and "testbed silent" in telemetry["faults"]
    model.reset()
    assert model.telemetry()["estop"] is False and model.telemetry()["faults"] == []


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_vo_fix_is_dropped_and_the_estimate_stays_finite(plant, bad):
    """Found by the stack fuzz once it enabled VO: a wild VISION_POSITION_ESTIMATE (NaN or inf position or
    heading) was applied as is and the pose became NaN for good. It now counts as no fix at all."""
    model = MobilityModel()
    assert model.submit(parse_command("VO", {"enable": True})).accepted
    for _ in range(3):
        model.tick(plant.sensors())
    for fix in (VoFix(plant.time_s, bad, 0.0, 0.0), VoFix(plant.time_s, 0.0, 0.0, bad),
                VoFix(bad, 1.0, 1.0, 0.0)):
        plant.vo_fixes = (fix,)
        model.tick(plant.sensors())
        pose = model.telemetry()["pose"]
        assert all(math.isfinite(pose[k]) for k in ("x", "y", "heading")), (fix, pose)
    plant.vo_fixes = (VoFix(plant.time_s, 1.0, 2.0, 0.5),)  # a finite fix still applies
    model.tick(plant.sensors())
    pose = model.telemetry()["pose"]
    assert (pose["x"], pose["y"]) == pytest.approx((1.0, 2.0), abs=1e-6)


def test_a_gyro_rate_beyond_full_scale_is_not_a_reading_and_a_turn_still_turns(plant):
    """Found by the stack fuzz: a wild HIGHRES_IMU (finite, ~1e20 rad/s) 1 ms after the last sample took
    the heading estimate to ~1e17 rad, where heading + 1.0 == heading, so a TURN of 1 rad "reached" its
    heading on its first tick without turning. A rate beyond the IMU's full scale now counts as silence."""
    model = MobilityModel()
    for _ in range(3):
        model.tick(plant.sensors())
    heading0 = model.telemetry()["pose"]["heading"]
    for rate in (1e20, -geometry.IMU_GYRO_RANGE_RAD_S * 1.001, math.inf):
        good = plant.sensors()
        wild = ImuSample(good.time_s + 1e-3, (0.0, 0.0, rate), (0.0, 0.0, 9.81), 0.0, 0.0)
        model.tick(Sensors(good.time_s, good.tick, good.drive, good.steer, good.imu + (wild,),
                           good.umbilical, good.hazards, good.vo_fixes))
        plant.tick += 1
        assert model.telemetry()["pose"]["heading"] == pytest.approx(heading0, abs=1e-9), rate
    assert model.submit(parse_command("TURN", {"delta_heading_rad": 1.0})).accepted
    events = run_until_idle(model, plant)
    done = [e for e in events if e.kind == "completed"]
    assert done and done[-1].reason == "heading_reached"
    assert plant.heading == pytest.approx(1.0, abs=math.radians(0.5))
