"""The emulator's encode and decode paths against the hand layout of tests/wire/golden.py (no cantools):
its status frames carry the plant's state packed as the DBC says, its SYNC is the tick and the sim time,
and a hand-packed golden command frame sets exactly the commanded rate and angle in its controllers."""

from __future__ import annotations

import time

import can
import pytest

from tests.wire.golden import GOLDEN, LAYOUT, pack, raw_of
from wire.codec import DRIVE_CMD, DRIVE_STATUS, STEER_CMD, STEER_STATUS, Codec

CODEC = Codec()


def _by_name(frames: list[can.Message]) -> dict[str, bytes]:
    return {CODEC.name_of(f.arbitration_id): bytes(f.data) for f in frames}


def test_status_frames_and_sync_are_the_plant_state_packed_by_hand(make_rig) -> None:
    rig = make_rig()
    rig.cmd.drive_arc(0.04, 0.3)  # forward and turning: wheel angles, rates and steer angles all non-zero
    moving = 0
    for _ in range(40):
        rig.emu.tx_log = []
        rig.emu.begin_tick()
        state = rig.emu.plant.state()
        frames = _by_name(rig.emu.tx_log)
        for i, name in enumerate(DRIVE_STATUS.values()):
            assert raw_of(name, "ANGLE", frames[name]) == round(state.wheel_angle_rad[i] / 1e-5), name
            assert raw_of(name, "RATE", frames[name]) == round(state.wheel_rate_rad_s[i] / 1e-4), name
        for i, name in enumerate(STEER_STATUS.values()):
            assert raw_of(name, "ANGLE", frames[name]) == round(state.steer_angle_rad[i] / 1e-4), name
            assert raw_of(name, "RATE", frames[name]) == round(state.steer_rate_rad_s[i] / 1e-4), name
        u, umbilical = state.umbilical, frames["UMBILICAL_STATUS"]
        assert raw_of("UMBILICAL_STATUS", "PAID_OUT", umbilical) == round(u.paid_out_m / 1e-3)
        assert raw_of("UMBILICAL_STATUS", "LENGTH", umbilical) == round(u.length_m / 1e-3)
        tick = rig.emu.tick
        assert frames["SYNC"] == pack(8, [(0, 24, tick), (24, 8, rig.emu.stats.imu_sent % 256),
                                          (32, 32, round(tick * rig.emu.config.tick_s * 1000))])
        if abs(state.wheel_rate_rad_s[0]) > 1e-3 and abs(state.steer_angle_rad[0]) > 1e-3:
            moving += 1
        rig.cmd.poll()
        rig.cmd.answer()
        rig.emu.finish_tick(wall_deadline=None)
    assert moving >= 10, "the plant never drove and steered: nothing non-zero was checked"


@pytest.mark.parametrize("golden", [g for g in GOLDEN if g.family in ("DRIVE_CMD", "STEER_CMD")
                                    and g.signals["ENABLE"] == 1], ids=lambda g: g.data.hex())
def test_a_hand_packed_command_frame_sets_exactly_its_value(make_rig, golden) -> None:
    """Golden bytes from a third node (no codec on the sending side) reach the controllers unscaled."""
    rig = make_rig()
    messages = DRIVE_CMD if golden.family == "DRIVE_CMD" else STEER_CMD
    name = next(iter(messages.values()))
    rig.emu.begin_tick()
    rig.cmd.bus.send(can.Message(arbitration_id=CODEC.frame_id(name), data=golden.data, is_extended_id=False))
    # Close the tick with a hand-packed GATEWAY_HEARTBEAT (TICK 0, STATE driving = 1, COUNTER 1).
    heartbeat = pack(5, [(0, 24, rig.emu.tick), (24, 8, 1), (32, 8, 1)])
    rig.cmd.bus.send(can.Message(arbitration_id=CODEC.frame_id("GATEWAY_HEARTBEAT"), data=heartbeat,
                                 is_extended_id=False))
    # Both frames are queued on the virtual bus already; the deadline only bounds a broken emulator.
    assert rig.emu.finish_tick(wall_deadline=time.monotonic() + 30.0), "the heartbeat did not end the tick"
    if golden.family == "DRIVE_CMD":
        node = rig.emu.drives[0]
        assert node.rate_cmd_rad_s == pytest.approx(golden.signals["RATE_CMD"], abs=1e-12)
    else:
        node = rig.emu.steers[0]
        assert node.angle_cmd_rad == pytest.approx(golden.signals["ANGLE_CMD"], abs=1e-12)
    assert node.enable is True and LAYOUT[golden.family]["ENABLE"][0] == 16
