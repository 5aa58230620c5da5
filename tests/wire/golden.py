"""Golden CAN frames for every message of wire/vstb.dbc, worked out by hand, and a bit packer that does not
use cantools, so a DBC scale or layout error cannot cancel between the gateway and the emulator.

Every signal in the DBC is little-endian (Intel, `@1`): a signal of length L starting at bit S holds the
raw integer in bits S .. S+L-1 of the frame read as one little-endian integer (bit 0 is the LSB of byte 0).
raw = (physical - offset) / scale; offset is 0 everywhere; a signed (`-`) raw is two's complement in L bits.
"""

from __future__ import annotations

from dataclasses import dataclass


def pack(length_bytes: int, fields: list[tuple[int, int, int]]) -> bytes:
    """Frame bytes from (start bit, length, raw integer) per signal; a negative raw is two's complement."""
    word = 0
    for start, length, raw in fields:
        mask = (1 << length) - 1
        assert -(1 << length) < raw <= mask, (start, length, raw)
        word |= (raw & mask) << start
    return word.to_bytes(length_bytes, "little")


def unpack(data: bytes, start: int, length: int, signed: bool) -> int:
    """The raw integer of one little-endian signal."""
    raw = (int.from_bytes(data, "little") >> start) & ((1 << length) - 1)
    if signed and raw & (1 << (length - 1)):
        raw -= 1 << length
    return raw


# Layouts read from wire/vstb.dbc by hand: signal -> (start bit, length, signed, scale).
LAYOUT: dict[str, dict[str, tuple[int, int, bool, float]]] = {
    "ESTOP": {"SOURCE": (0, 8, False, 1), "COUNTER": (8, 8, False, 1)},
    "SYNC": {"TICK": (0, 24, False, 1), "IMU_COUNT": (24, 8, False, 1), "SIM_TIME_MS": (32, 32, False, 1)},
    "DRIVE_CMD": {"RATE_CMD": (0, 16, True, 1e-4), "ENABLE": (16, 1, False, 1), "TICK": (24, 24, False, 1)},
    "STEER_CMD": {"ANGLE_CMD": (0, 16, True, 1e-4), "ENABLE": (16, 1, False, 1), "TICK": (24, 24, False, 1)},
    "GATEWAY_HEARTBEAT": {"TICK": (0, 24, False, 1), "STATE": (24, 8, False, 1),
                          "COUNTER": (32, 8, False, 1)},
    "DRIVE_STATUS": {"ANGLE": (0, 32, True, 1e-5), "RATE": (32, 16, True, 1e-4),
                     "CURRENT": (48, 8, False, 0.05), "FAULT": (56, 8, False, 1)},
    "STEER_STATUS": {"ANGLE": (0, 16, True, 1e-4), "RATE": (16, 16, True, 1e-4),
                     "CURRENT": (32, 8, False, 0.05), "FAULT": (40, 8, False, 1)},
    "UMBILICAL_STATUS": {"PAID_OUT": (0, 16, False, 1e-3), "LENGTH": (16, 16, False, 1e-3),
                         "TENSION": (32, 16, False, 0.1), "TAUT": (48, 1, False, 1)},
    "HAZARD": {"INDEX": (0, 4, False, 1), "COUNT": (4, 4, False, 1), "X": (8, 16, True, 1e-3),
               "Y": (24, 16, True, 1e-3), "RADIUS": (40, 16, False, 1e-3)},
    "HEARTBEAT": {"STATE": (0, 8, False, 1), "COUNTER": (8, 8, False, 1)},
}
LAYOUT["ESTOP_RESET"] = LAYOUT["ESTOP"]


def family(message: str) -> str:
    """The layout family of a DBC message name (DRIVE_CMD_LF -> DRIVE_CMD, HEARTBEAT_HAZCAM -> HEARTBEAT)."""
    for name in sorted(LAYOUT, key=len, reverse=True):
        if message == name or message.startswith(name + "_"):
            return name
    raise KeyError(message)


def raw_of(message: str, signal: str, data: bytes) -> int:
    start, length, signed, _scale = LAYOUT[family(message)][signal]
    return unpack(data, start, length, signed)


@dataclass(frozen=True)
class Golden:
    family: str
    signals: dict[str, float]
    data: bytes


def _h(text: str) -> bytes:
    return bytes.fromhex(text)


GOLDEN: list[Golden] = [
    # ESTOP / ESTOP_RESET, 2 bytes: SOURCE 0|8 -> byte 0, COUNTER 8|8 -> byte 1.
    Golden("ESTOP", {"SOURCE": 1, "COUNTER": 0}, _h("01 00")),
    Golden("ESTOP", {"SOURCE": 3, "COUNTER": 255}, _h("03 ff")),
    Golden("ESTOP_RESET", {"SOURCE": 1, "COUNTER": 7}, _h("01 07")),
    Golden("ESTOP_RESET", {"SOURCE": 1, "COUNTER": 128}, _h("01 80")),
    # SYNC, 8 bytes: TICK 0|24 -> bytes 0-2 LE, IMU_COUNT 24|8 -> byte 3, SIM_TIME_MS 32|32 -> bytes 4-7 LE.
    # TICK 1, IMU 1, 125 ms = 0x7d.
    Golden("SYNC", {"TICK": 1, "IMU_COUNT": 1, "SIM_TIME_MS": 125}, _h("01 00 00 01 7d 00 00 00")),
    # TICK 0x123456 -> 56 34 12; IMU 0xab; 0x01020304 ms -> 04 03 02 01.
    Golden("SYNC", {"TICK": 0x123456, "IMU_COUNT": 0xAB, "SIM_TIME_MS": 0x01020304},
           _h("56 34 12 ab 04 03 02 01")),
    # DRIVE_CMD_*, 6 bytes: RATE_CMD 0|16 signed, 1e-4 rad/s -> bytes 0-1; ENABLE bit 16 -> byte 2 bit 0;
    # TICK 24|24 -> bytes 3-5. 1.0 rad/s = 10000 = 0x2710 -> 10 27; tick 5.
    Golden("DRIVE_CMD", {"RATE_CMD": 1.0, "ENABLE": 1, "TICK": 5}, _h("10 27 01 05 00 00")),
    # -0.5 rad/s = -5000 -> 65536 - 5000 = 60536 = 0xec78 -> 78 ec; disabled; tick 0x010203 -> 03 02 01.
    Golden("DRIVE_CMD", {"RATE_CMD": -0.5, "ENABLE": 0, "TICK": 0x010203}, _h("78 ec 00 03 02 01")),
    # The limits: 3.2767 = 0x7fff -> ff 7f; tick 2^24 - 1 -> ff ff ff.
    Golden("DRIVE_CMD", {"RATE_CMD": 3.2767, "ENABLE": 1, "TICK": 0xFFFFFF}, _h("ff 7f 01 ff ff ff")),
    # STEER_CMD_*, 6 bytes, same layout with ANGLE_CMD (rad). 0.25 rad = 2500 = 0x09c4 -> c4 09; tick 9.
    Golden("STEER_CMD", {"ANGLE_CMD": 0.25, "ENABLE": 1, "TICK": 9}, _h("c4 09 01 09 00 00")),
    # -1.5708 rad = -15708 -> 65536 - 15708 = 49828 = 0xc2a4 -> a4 c2; tick 0.
    Golden("STEER_CMD", {"ANGLE_CMD": -1.5708, "ENABLE": 1, "TICK": 0}, _h("a4 c2 01 00 00 00")),
    Golden("STEER_CMD", {"ANGLE_CMD": 0.0, "ENABLE": 0, "TICK": 256}, _h("00 00 00 00 01 00")),
    # GATEWAY_HEARTBEAT, 5 bytes: TICK 0|24 -> bytes 0-2, STATE 24|8 -> byte 3, COUNTER 32|8 -> byte 4.
    Golden("GATEWAY_HEARTBEAT", {"TICK": 2, "STATE": 1, "COUNTER": 3}, _h("02 00 00 01 03")),
    Golden("GATEWAY_HEARTBEAT", {"TICK": 0xABCDEF, "STATE": 4, "COUNTER": 255}, _h("ef cd ab 04 ff")),
    # DRIVE_STATUS_*, 8 bytes: ANGLE 0|32 signed 1e-5 rad -> bytes 0-3; RATE 32|16 signed 1e-4 -> bytes 4-5;
    # CURRENT 48|8 0.05 A -> byte 6; FAULT 56|8 -> byte 7.
    # 1.0 rad = 100000 = 0x000186a0 -> a0 86 01 00; -1.0 rad/s = -10000 -> 0xd8f0 -> f0 d8; 1 A = 20 = 0x14;
    # FAULT 8 (deadman).
    Golden("DRIVE_STATUS", {"ANGLE": 1.0, "RATE": -1.0, "CURRENT": 1.0, "FAULT": 8},
           _h("a0 86 01 00 f0 d8 14 08")),
    # -2.5 rad = -250000 = -0x3d090 -> 2^32 - 0x3d090 = 0xfffc2f70 -> 70 2f fc ff; 0.25 rad/s = 2500 = 0x09c4;
    # 12.75 A = 255 = 0xff; FAULT 0.
    Golden("DRIVE_STATUS", {"ANGLE": -2.5, "RATE": 0.25, "CURRENT": 12.75, "FAULT": 0},
           _h("70 2f fc ff c4 09 ff 00")),
    # 20000 rad = 2e9 = 0x77359400 -> 00 94 35 77 (near the +-21474 rad wrap); FAULT 0x11 = stall + encoder.
    Golden("DRIVE_STATUS", {"ANGLE": 20000.0, "RATE": 0.0, "CURRENT": 0.0, "FAULT": 0x11},
           _h("00 94 35 77 00 00 00 11")),
    # STEER_STATUS_*, 6 bytes: ANGLE 0|16 signed 1e-4 -> bytes 0-1; RATE 16|16 signed 1e-4 -> bytes 2-3;
    # CURRENT 32|8 0.05 A -> byte 4; FAULT 40|8 -> byte 5.
    # -0.3 rad = -3000 -> 62536 = 0xf448 -> 48 f4; 0.1 rad/s = 1000 = 0x03e8 -> e8 03; 0.5 A = 10; FAULT 1.
    Golden("STEER_STATUS", {"ANGLE": -0.3, "RATE": 0.1, "CURRENT": 0.5, "FAULT": 1}, _h("48 f4 e8 03 0a 01")),
    # 0.75 rad = 7500 = 0x1d4c -> 4c 1d; -0.02 rad/s = -200 -> 0xff38 -> 38 ff; FAULT 0x14 = estop + encoder.
    Golden("STEER_STATUS", {"ANGLE": 0.75, "RATE": -0.02, "CURRENT": 0.0, "FAULT": 0x14},
           _h("4c 1d 38 ff 00 14")),
    # UMBILICAL_STATUS, 7 bytes: PAID_OUT 0|16 unsigned 1e-3 m -> bytes 0-1; LENGTH 16|16 1e-3 m -> 2-3;
    # TENSION 32|16 0.1 N -> 4-5; TAUT bit 48 -> byte 6 bit 0.
    # 2 m = 2000 = 0x07d0 -> d0 07; 30 m = 30000 = 0x7530 -> 30 75; 12.5 N = 125 = 0x7d -> 7d 00; slack.
    Golden("UMBILICAL_STATUS", {"PAID_OUT": 2.0, "LENGTH": 30.0, "TENSION": 12.5, "TAUT": 0},
           _h("d0 07 30 75 7d 00 00")),
    # 29.999 m = 29999 = 0x752f -> 2f 75; 250 N = 2500 = 0x09c4 -> c4 09; taut.
    Golden("UMBILICAL_STATUS", {"PAID_OUT": 29.999, "LENGTH": 30.0, "TENSION": 250.0, "TAUT": 1},
           _h("2f 75 30 75 c4 09 01")),
    # HAZARD, 7 bytes: INDEX 0|4 -> byte 0 low nibble, COUNT 4|4 -> byte 0 high nibble; X 8|16 signed 1e-3 m
    # -> bytes 1-2; Y 24|16 signed -> bytes 3-4; RADIUS 40|16 unsigned 1e-3 m -> bytes 5-6.
    Golden("HAZARD", {"INDEX": 0, "COUNT": 0, "X": 0.0, "Y": 0.0, "RADIUS": 0.0}, _h("00 00 00 00 00 00 00")),
    # INDEX 1, COUNT 3 -> 0x31; 1.5 m = 1500 = 0x05dc -> dc 05; -0.75 m = -750 -> 0xfd12 -> 12 fd;
    # 0.3 m = 300 = 0x012c -> 2c 01.
    Golden("HAZARD", {"INDEX": 1, "COUNT": 3, "X": 1.5, "Y": -0.75, "RADIUS": 0.3},
           _h("31 dc 05 12 fd 2c 01")),
    # INDEX 15, COUNT 15 -> 0xff; -32.768 m = -32768 -> 0x8000 -> 00 80; 32.767 = 0x7fff -> ff 7f;
    # 65.535 m = 0xffff.
    Golden("HAZARD", {"INDEX": 15, "COUNT": 15, "X": -32.768, "Y": 32.767, "RADIUS": 65.535},
           _h("ff 00 80 ff 7f ff ff")),
    # HEARTBEAT_* (nodes), 2 bytes: STATE 0|8 -> byte 0, COUNTER 8|8 -> byte 1. operational = 5.
    Golden("HEARTBEAT", {"STATE": 5, "COUNTER": 0}, _h("05 00")),
    Golden("HEARTBEAT", {"STATE": 4, "COUNTER": 200}, _h("04 c8")),
]
