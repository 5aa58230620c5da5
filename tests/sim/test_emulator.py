"""The emulator on the bus, with the kinematic plant: tick order, controllers, umbilical, faults."""

from __future__ import annotations

import math

import can
import pytest

from firmware_model import geometry
from vstb_sim.emulator import CRASH_EXIT_CODE, EmulatorConfig
from vstb_sim.faults import FaultSchedule, parse_fault
from vstb_sim.kinematic import KinematicPlant
from vstb_sim.nodes import FAULT_DEADMAN, FAULT_ESTOP, FAULT_STALL, hazards_in_range
from vstb_sim.sensors import VoConfig
from vstb_sim.umbilical import Umbilical
from wire.codec import frame_id


def _burst(names: list[str]) -> list[list[str]]:
    """Split the frame names heard into per-tick bursts, each ending with SYNC."""
    bursts, current = [], []
    for name in names:
        current.append(name)
        if name == "SYNC":
            bursts.append(current)
            current = []
    return bursts


def test_tick_burst_order_and_heartbeats(make_rig):
    rig = make_rig()
    rig.run(9)
    bursts = _burst(rig.cmd.received.names)
    assert len(bursts) == 9
    first = bursts[0]
    assert first[:6] == [f"DRIVE_STATUS_{w}" for w in geometry.WHEELS]
    assert first[6:10] == [f"STEER_STATUS_{c}" for c in geometry.STEERED]
    assert first[10:12] == ["UMBILICAL_STATUS", "HAZARD"]
    assert sum(n.startswith("HEARTBEAT_") for n in first) == 12  # tick 0 is on the 1 s boundary
    assert not any(n.startswith("HEARTBEAT_") for n in bursts[1])
    assert sum(n.startswith("HEARTBEAT_") for n in bursts[8]) == 12  # t = 1.0 s
    assert rig.cmd.received.sync_ticks == list(range(9))
    assert rig.cmd.status("HAZARD")["COUNT"] == 0
    assert rig.emu.stats.missed_ticks == 0
    assert rig.emu.stats.commands_rx == 9 * 10


def test_mavlink_heartbeat_once_a_second_of_sim_time_even_in_an_imu_dropout(make_rig):
    rig = make_rig(faults=FaultSchedule([parse_fault("imu_dropout@0+3")]))
    rig.run(17)  # ticks 0..16: t = 0, 1.0 and 2.0 s are on the 1 s boundary
    assert rig.imu.heartbeats == 3 == rig.emu.stats.mavlink_heartbeats_sent
    assert rig.imu.imu == []  # the IMU is out, the link still says the vehicle is there


def test_sync_carries_imu_count_and_sim_time(make_rig):
    rig = make_rig()
    rig.run(5)
    sync = rig.cmd.status("SYNC")
    assert sync["TICK"] == 4
    assert sync["SIM_TIME_MS"] == 500
    assert sync["IMU_COUNT"] == 5  # one IMU packet a tick, sent before its SYNC
    assert [s.time_s for s in rig.imu.imu] == pytest.approx([0.0, 0.125, 0.25, 0.375, 0.5])


def test_drive_straight_encoders_and_truth(make_rig):
    rig = make_rig()
    truth = []
    rig.emu.truth_sink = truth.append
    rig.cmd.drive_arc(geometry.TOP_SPEED_M_S, 0.0)
    rig.run(81)  # 10 s of driving
    lf = rig.cmd.status("DRIVE_STATUS_LF")
    assert lf["RATE"] == pytest.approx(geometry.TOP_WHEEL_RATE_RAD_S, abs=1e-4)
    assert lf["FAULT"] == 0
    assert 0.3 < lf["CURRENT"] < 1.5
    travelled = lf["ANGLE"] * geometry.WHEEL_RADIUS_M
    assert truth[-1]["x"] == pytest.approx(travelled, abs=1e-3)
    assert truth[-1]["y"] == pytest.approx(0.0, abs=1e-9)
    assert set(truth[-1]) == {"time_s", "tick", "x", "y", "z", "heading", "roll", "pitch", "wheel_slip",
                              "anchor"}
    # the IMU sees gravity (specific force up = -z in RNAV) and no yaw rate
    assert rig.imu.imu[-1].accel_m_s2[2] == pytest.approx(-9.80665, abs=0.05)
    assert rig.imu.imu[-1].gyro_rad_s[2] == pytest.approx(0.0, abs=1e-3)


def test_deadman_stops_the_wheels_when_commands_stop(make_rig):
    rig = make_rig()
    rig.cmd.drive_arc(geometry.TOP_SPEED_M_S, 0.0)
    rig.run(16)
    assert rig.cmd.status("DRIVE_STATUS_RM")["RATE"] > 0.16
    rig.cmd.silent = True  # the gateway goes quiet after tick 15
    seen = []
    for _ in range(10):
        rig.run(1)
        seen.append((rig.cmd.status("DRIVE_STATUS_RM")["RATE"], rig.cmd.status("DRIVE_STATUS_RM")["FAULT"]))
    # ticks 16..18 keep the last setpoint (0.375 s without commands), tick 19 hits the 0.5 s deadman
    assert all(rate > 0.16 and fault == 0 for rate, fault in seen[:3])
    assert all(fault & FAULT_DEADMAN for _, fault in seen[3:])
    assert seen[-1][0] == 0.0
    assert rig.emu.stats.missed_ticks == 10
    x_stopped = rig.emu.plant.state().x_m
    rig.run(8)
    assert rig.emu.plant.state().x_m == pytest.approx(x_stopped, abs=1e-12)
    # commands again: the deadman clears and the wheel turns
    rig.cmd.silent = False
    rig.run(4)
    assert rig.cmd.status("DRIVE_STATUS_RM")["FAULT"] == 0
    assert rig.cmd.status("DRIVE_STATUS_RM")["RATE"] > 0.1


def test_estop_latches_until_reset(make_rig):
    rig = make_rig()
    rig.cmd.drive_arc(geometry.TOP_SPEED_M_S, 0.0)
    rig.run(8)
    rig.cmd.estop()
    rig.run(8)
    for w in geometry.WHEELS:
        status = rig.cmd.status(f"DRIVE_STATUS_{w}")
        assert status["FAULT"] & FAULT_ESTOP
        assert status["RATE"] == 0.0
    for c in geometry.STEERED:
        assert rig.cmd.status(f"STEER_STATUS_{c}")["FAULT"] & FAULT_ESTOP
    x_latched = rig.emu.plant.state().x_m
    rig.run(16)  # commands keep coming: the latch holds
    assert rig.emu.plant.state().x_m == x_latched
    rig.cmd.estop_reset()
    rig.run(8)
    assert rig.cmd.status("DRIVE_STATUS_LF")["FAULT"] == 0
    assert rig.emu.plant.state().x_m > x_latched + 0.02


def test_umbilical_goes_taut_and_holds_the_rover(make_rig):
    plant = KinematicPlant(umbilical=Umbilical(length_m=1.0))
    rig = make_rig(plant=plant)
    rig.cmd.drive_arc(geometry.TOP_SPEED_M_S, 0.0)
    rig.run(8 * 20)  # 20 s at 4.2 cm/s: 0.84 m, still slack
    assert rig.cmd.status("UMBILICAL_STATUS")["TAUT"] == 0
    assert rig.cmd.status("UMBILICAL_STATUS")["TENSION"] == 0.0
    rig.run(8 * 10)
    umb = rig.cmd.status("UMBILICAL_STATUS")
    assert umb["TAUT"] == 1
    assert umb["PAID_OUT"] == pytest.approx(1.0, abs=1e-3)
    assert umb["LENGTH"] == pytest.approx(1.0, abs=1e-3)
    assert umb["TENSION"] > 1000.0  # the wheels push against a cable the rover cannot drag
    assert plant.state().x_m == pytest.approx(1.0, abs=1e-6)
    assert plant.state().wheel_slip[0] > 0.9  # wheels spin in place
    # the test buddies walk the anchor forward: the cable slackens and the rover drives on
    assert rig.emu.control({"action": "move_anchor", "x": 1.0, "y": 0.0})["status"] == "ok"
    rig.run(16)
    assert rig.cmd.status("UMBILICAL_STATUS")["TAUT"] == 0
    assert plant.state().x_m > 1.05


def test_drive_stall_fault_sets_stall_bit_and_current(make_rig):
    rig = make_rig(faults=FaultSchedule([parse_fault("drive_stall:LM@1")]))
    rig.cmd.drive_arc(geometry.TOP_SPEED_M_S, 0.0)
    rig.run(8 + 2)
    lm = rig.cmd.status("DRIVE_STATUS_LM")
    assert lm["RATE"] == 0.0
    assert lm["CURRENT"] > 5.0  # pushing at the torque limit
    assert not lm["FAULT"] & FAULT_STALL  # not yet: stall_time_s is 0.5 s
    rig.run(5)
    assert rig.cmd.status("DRIVE_STATUS_LM")["FAULT"] & FAULT_STALL
    assert rig.cmd.status("DRIVE_STATUS_LF")["FAULT"] == 0
    rig.cmd.stop()  # a zero command clears the latched stall
    rig.run(2)
    assert not rig.cmd.status("DRIVE_STATUS_LM")["FAULT"] & FAULT_STALL


def test_steer_stall_fault(make_rig):
    rig = make_rig(faults=FaultSchedule([parse_fault("steer_stall:RR@0")]))
    rig.cmd.steer_only((0.3, 0.3, 0.3, 0.3))
    rig.run(3)
    rr = rig.cmd.status("STEER_STATUS_RR")
    assert rr["CURRENT"] >= 3.0  # pushing against the jam
    assert not rr["FAULT"] & FAULT_STALL
    rig.run(9)
    rr = rig.cmd.status("STEER_STATUS_RR")
    assert rr["ANGLE"] == 0.0
    assert rr["FAULT"] & FAULT_STALL  # latched; the controller stops pushing
    assert rr["CURRENT"] < 1.0
    assert rig.cmd.status("STEER_STATUS_LF")["ANGLE"] > 0.2
    assert rig.cmd.status("STEER_STATUS_LF")["FAULT"] == 0


def test_imu_dropout_stops_packets_and_imu_count(make_rig):
    rig = make_rig(faults=FaultSchedule([parse_fault("imu_dropout@0.5+0.5")]))
    rig.run(4)
    assert rig.cmd.status("SYNC")["IMU_COUNT"] == 4
    rig.run(4)  # ticks 4..7 are inside the dropout
    assert rig.cmd.status("SYNC")["IMU_COUNT"] == 4
    rig.run(2)  # back at t = 1.0 s
    assert rig.cmd.status("SYNC")["IMU_COUNT"] == 6
    assert len(rig.imu.imu) == 6


def test_can_silence_and_heartbeat_loss(make_rig):
    faults = FaultSchedule([parse_fault("can_silence:STEER_LF@0"), parse_fault("heartbeat_loss:DRIVE_RR@0")])
    rig = make_rig(faults=faults)
    rig.run(9)
    names = rig.cmd.received.names
    assert "STEER_STATUS_LF" not in names
    assert "HEARTBEAT_STEER_LF" not in names
    assert "HEARTBEAT_DRIVE_RR" not in names
    assert names.count("DRIVE_STATUS_RR") == 9
    assert names.count("HEARTBEAT_DRIVE_LF") == 2
    # a silent node still hears its commands
    rig.cmd.steer_only((0.2, 0.2, 0.2, 0.2))
    rig.run(16)
    assert rig.emu.plant.state().steer_angle_rad[0] == pytest.approx(0.2, abs=1e-6)


def test_crash_fault_calls_the_crash_handler(make_rig):
    class Crashed(Exception):
        pass

    codes = []

    def crash(code: int) -> None:
        codes.append(code)
        raise Crashed

    rig = make_rig(faults=FaultSchedule([parse_fault("crash@0.25")]), crash=crash)
    rig.run(2)
    with pytest.raises(Crashed):
        rig.run(1)
    assert codes == [CRASH_EXIT_CODE]


def test_hazards_in_rover_frame(make_rig):
    rig = make_rig(obstacles=[(2.0, 1.0, 0.3), (20.0, 0.0, 0.5)])
    rig.run(1)
    hazard = rig.cmd.received.hazards
    assert len(hazard) == 1
    assert hazard[0]["COUNT"] == 1
    assert (hazard[0]["X"], hazard[0]["Y"], hazard[0]["RADIUS"]) == pytest.approx((2.0, 1.0, 0.3), abs=1e-3)
    # one added through the control queryable; rover turned by 90 deg would see it to its left
    assert rig.emu.control({"action": "add_obstacle", "x": 0.0, "y": -3.0, "radius": 0.2})["status"] == "ok"
    rig.run(1)
    assert rig.cmd.received.hazards[0]["COUNT"] == 2
    ys = sorted(h["Y"] for h in rig.cmd.received.hazards)
    assert ys[0] == pytest.approx(-3.0, abs=1e-3)


def test_hazards_are_reported_in_the_frame_of_a_rover_that_moved_and_turned() -> None:
    """Rover at site (1, 2) heading +90 deg (facing +y, east): an obstacle 3 m east is straight ahead,
    one 1 m north is on its left (rover y < 0, y to the right), one 1 m south on its right."""
    seen = hazards_in_range([(1.0, 5.0, 0.3), (2.0, 2.0, 0.2), (0.0, 2.0, 0.4), (40.0, 2.0, 0.5)],
                            1.0, 2.0, math.pi / 2, range_m=5.0)
    assert [(round(o.x_m, 9), round(o.y_m, 9), o.radius_m) for o in seen] == [
        (0.0, -1.0, 0.2), (0.0, 1.0, 0.4), (3.0, 0.0, 0.3)]  # nearest first; the far one unseen


def test_vo_fixes_at_the_interval(make_rig):
    vo = VoConfig(interval_s=1.0, position_noise_m=0.0, heading_noise_rad=0.0)
    rig = make_rig(config=EmulatorConfig(vo=vo))
    rig.cmd.drive_arc(geometry.TOP_SPEED_M_S, 0.0)
    rig.run(8 * 3 + 1)
    assert [round(f.time_s, 3) for f in rig.imu.vo] == [1.0, 2.0, 3.0]
    assert rig.imu.vo[-1].x_m == pytest.approx(rig.emu.plant.state().x_m, abs=0.006)  # one tick behind


def test_control_rejects_bad_requests(make_rig):
    rig = make_rig()
    assert rig.emu.control({"action": "fly"})["status"] == "rejected"
    bad = rig.emu.control({"action": "move_anchor", "x": "north", "y": 0})
    assert bad["status"] == "rejected" and "'x'" in bad["reason"]
    bad = rig.emu.control({"action": "inject_fault", "kind": "drive_stall", "node": "XX"})
    assert bad["status"] == "rejected" and "XX" in bad["reason"]
    ok = rig.emu.control({"action": "inject_fault", "kind": "heartbeat_loss", "node": "HAZCAM", "at_s": 0.0})
    assert ok["status"] == "ok"
    rig.run(1)
    state = rig.emu.control({"action": "state"})
    assert state["status"] == "ok"
    assert state["faults"][0]["node"] == "HAZCAM"
    assert state["stats"]["control_rejected"] == 3


def test_malformed_frames_are_counted_and_dropped(make_rig):
    rig = make_rig()
    rig.cmd.drive_arc(geometry.TOP_SPEED_M_S, 0.0)
    rig.run(1)
    short_drive_cmd = can.Message(arbitration_id=frame_id("DRIVE_CMD_LF"), data=b"\x01\x02",
                                  is_extended_id=False)
    rig.cmd_bus.send(short_drive_cmd)
    rig.cmd_bus.send(can.Message(arbitration_id=0x5FF, data=b"\x00" * 8, is_extended_id=False))  # unknown id
    rig.run(8)
    assert rig.emu.codec.stats.bad_length == 1
    assert rig.emu.codec.stats.unknown_id == 1
    assert rig.cmd.status("DRIVE_STATUS_LF")["RATE"] > 0.1  # still running


def _tx_stream(seed: int) -> list[tuple[int, bytes]]:
    from vstb_sim.terrain import make_terrain

    channel = f"vstb-sim-det-{seed}-{id(object())}"
    emu_bus = can.Bus(interface="virtual", channel=channel)
    cmd_bus = can.Bus(interface="virtual", channel=channel)
    from vstb_sim.emulator import Emulator
    from vstb_sim.standin.commander import Commander

    plant = KinematicPlant(make_terrain("marsyard", seed), sand_slip=0.2)
    emu = Emulator(plant, emu_bus, config=EmulatorConfig(seed=seed, vo=VoConfig(interval_s=0.5)))
    emu.tx_log = []
    cmd = Commander(cmd_bus)
    cmd.drive_arc(geometry.TOP_SPEED_M_S, 0.3)
    try:
        for _ in range(80):
            emu.begin_tick()
            cmd.poll()
            cmd.answer()
            emu.finish_tick()
    finally:
        emu_bus.shutdown()
        cmd_bus.shutdown()
    return [(m.arbitration_id, bytes(m.data)) for m in emu.tx_log]


def test_same_seed_and_commands_give_the_same_status_stream():
    a, b = _tx_stream(7), _tx_stream(7)
    assert len(a) == len(b) > 80 * 13
    assert a == b
    assert _tx_stream(8) != a  # the seed matters (terrain, noise)


def test_turn_in_place_heading_from_imu(make_rig):
    rig = make_rig()
    rig.cmd.steer_only(tuple(geometry.TURN_IN_PLACE_STEER_RAD[c] for c in geometry.STEERED))
    rig.run(48)  # 6 s: the corners reach ~48 deg at 10 deg/s
    rig.cmd.turn_in_place(0.02)
    rig.imu.imu.clear()
    rig.run(80)
    heading_imu = sum(s.gyro_rad_s[2] for s in rig.imu.imu) * geometry.CONTROL_TICK_S
    state = rig.emu.plant.state()
    assert math.hypot(state.x_m, state.y_m) < 0.005
    assert heading_imu == pytest.approx(state.heading_rad, abs=0.01)
    assert state.heading_rad > 0.15


def test_a_value_the_dbc_cannot_carry_is_dropped_and_counted(make_rig, capsys, monkeypatch):
    import dataclasses

    rig = make_rig()
    rig.run(1)
    plant = rig.emu.plant
    real_state = plant.state

    def broken():  # a plant gone wrong: the LF encoder reads NaN
        state = real_state()
        return dataclasses.replace(state, wheel_angle_rad=(float("nan"), *state.wheel_angle_rad[1:]))

    monkeypatch.setattr(plant, "state", broken)
    rig.run(2)
    assert rig.emu.stats.encode_errors == 2
    assert "DRIVE_STATUS_LF" in capsys.readouterr().err
    assert rig.cmd.received.names.count("DRIVE_STATUS_LF") == 1  # only the good one of tick 0
    assert rig.cmd.received.names.count("SYNC") == 3  # the tick goes on
