"""The gateway's encode path against the hand layout of tests/wire/golden.py: the bytes it puts on the bus
for a tick are the model's setpoints packed by the test's own packer (raw = round(value / scale)), not by
cantools, so a DBC scale or layout error shows here even though the emulator would decode it back."""

from __future__ import annotations

from tests.wire.golden import GOLDEN, LAYOUT, pack
from wire.codec import DRIVE_CMD, GATEWAY_STATE, STEER_CMD, Codec

CODEC = Codec()


def _expected(family: str, values: dict[str, float]) -> bytes:
    layout = LAYOUT[family]
    length = {"DRIVE_CMD": 6, "STEER_CMD": 6, "GATEWAY_HEARTBEAT": 5}[family]
    return pack(length, [(start, bits, round(values[s] / scale)) for s, (start, bits, _signed, scale)
                         in layout.items()])


def test_an_idle_tick_is_the_golden_idle_frames(make_rig) -> None:
    """Idle: every setpoint 0 and disabled; tick 0 then 1; the heartbeat counter counts from 1."""
    rig = make_rig()
    for k in range(2):
        frames = {CODEC.name_of(f.arbitration_id): bytes(f.data) for f in rig.testbed.step()}
        for wheel in DRIVE_CMD.values():
            assert frames[wheel] == bytes([0, 0, 0, k, 0, 0]), (wheel, frames[wheel].hex(" "))
        for corner in STEER_CMD.values():
            assert frames[corner] == bytes([0, 0, 0, k, 0, 0]), (corner, frames[corner].hex(" "))
        assert frames["GATEWAY_HEARTBEAT"] == bytes([k, 0, 0, GATEWAY_STATE["idle"], k + 1])
    # The golden table holds the same idle frame shape (rate 0, disabled, tick 256) for STEER_CMD.
    assert any(g.family == "STEER_CMD" and g.data == bytes([0, 0, 0, 0, 1, 0]) for g in GOLDEN)


def test_a_driving_ticks_bytes_are_the_models_setpoints_packed_by_hand(make_rig) -> None:
    rig = make_rig()
    returned: list = []
    model_tick = rig.model.tick

    def recording_tick(sensors):
        setpoints, events = model_tick(sensors)
        returned.append(setpoints)
        return setpoints, events

    rig.model.tick = recording_tick  # the instance attribute shadows the method for the gateway's calls
    rig.testbed.step()
    reply = rig.gateway.submit("tc", "ARC", {"arc_length_m": 2.0, "delta_heading_rad": 0.4})
    assert reply["status"] == "accepted", reply
    checked_moving = 0
    for _ in range(30):
        frames = rig.testbed.step()
        sp = returned[-1]
        tick = rig.testbed.tick - 1
        by_name = {CODEC.name_of(f.arbitration_id): bytes(f.data) for f in frames}
        for i, wheel in enumerate(DRIVE_CMD.values()):
            assert by_name[wheel] == _expected("DRIVE_CMD", {
                "RATE_CMD": sp.drive_rate_rad_s[i], "ENABLE": int(sp.drive_enable[i]), "TICK": tick}), wheel
        for i, corner in enumerate(STEER_CMD.values()):
            assert by_name[corner] == _expected("STEER_CMD", {
                "ANGLE_CMD": sp.steer_angle_rad[i], "ENABLE": int(sp.steer_enable[i]), "TICK": tick}), corner
        if any(abs(r) > 1e-3 for r in sp.drive_rate_rad_s) and any(abs(a) > 1e-3 for a in sp.steer_angle_rad):
            checked_moving += 1
    assert checked_moving >= 10, "the arc never drove and steered: nothing non-zero was checked"
