"""Every error the firmware model raises on purpose is a FirmwareError (and still the ValueError it was),
with a message that names what was wrong."""

from __future__ import annotations

import math

import pytest

from firmware_model import arcs
from firmware_model.commands import CommandRejected, parse_command
from firmware_model.errors import FirmwareError, VstbError
from firmware_model.executive import MobilityModel, ModelConfig
from firmware_model.interface import DriveStatus, Sensors, SteerStatus


def _raised(call):
    with pytest.raises(FirmwareError) as info:
        call()
    assert isinstance(info.value, ValueError) and isinstance(info.value, VstbError)
    return info.value


def test_a_rejected_command_is_a_firmware_error_with_its_reason():
    error = _raised(lambda: parse_command("TURN", {"delta_heading_rad": 99.0}))
    assert type(error) is CommandRejected
    assert error.reason == str(error) == "TURN delta_heading_rad=99 rad: beyond the limit 12.5664"


def test_bad_arc_math_input_is_a_firmware_error():
    error = _raised(lambda: arcs.arc_to((1.0, 1.0), 1.0, -0.5))
    assert type(error) is arcs.ArcArgumentError
    assert str(error) == "waydisc=-0.5 m must not be negative"


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("drive_stall_min_command_ratio", 0.0,
         "ModelConfig.drive_stall_min_command_ratio must be a positive finite number, got 0.0"),
        ("tick_s", math.inf, "ModelConfig.tick_s must be a positive finite number, got inf"),
        ("umbilical_margin_m", -1.0, "ModelConfig.umbilical_margin_m must be >= 0, got -1.0"),
        ("go_to_max_steps", 0, "ModelConfig.go_to_max_steps must be >= 1, got 0"),
        ("start_pose", (0.0, 0.0), "ModelConfig.start_pose must be (x, y, heading), got (0.0, 0.0)"),
    ],
)
def test_a_bad_config_is_a_firmware_error_naming_the_field(field, value, message):
    assert str(_raised(lambda: ModelConfig(**{field: value}))) == message


def test_a_malformed_sensor_snapshot_is_a_firmware_error():
    drive = (DriveStatus(0.0, 0.0, 0.0),) * 5
    steer = (SteerStatus(0.0, 0.0),) * 4
    error = _raised(lambda: MobilityModel().tick(Sensors(0.0, 0, drive, steer)))
    assert str(error) == "Sensors needs 6 drive and 4 steer entries, got 5 and 4"
    error = _raised(lambda: MobilityModel().tick(Sensors(math.nan, 0, drive + drive[:1], steer)))
    assert str(error) == "Sensors.time_s must be finite, got nan"
