"""parse_command and COMMAND_SPECS: every command parses, every bad argument is rejected with its name."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest

from firmware_model import commands
from firmware_model.commands import COMMAND_SPECS, CommandRejected, parse_command

GOOD = {
    "ARC": {"arc_length_m": 2.0, "delta_heading_rad": 0.3},
    "ARC_UNTIL": {"arc_length_m": -2.0, "delta_heading_rad": 0.3, "waydisc_m": 0.5, "goal_line": False},
    "TURN": {"delta_heading_rad": -1.0},
    "TURN_TO": {"heading_rad": 1.0, "deadband_rad": 0.05},
    "GO_TO": {"goal": [3.0, 4.0], "tolerance_m": 0.4},
    "ARC_TO": {"arc_length_m": 5.0, "waydisc_m": 1.0},
    "ARC_UNTIL_TO": {"arc_length_m": 5.0, "delta_heading_rad": 0.5, "waydisc_m": 0.2, "goal_line": True,
                     "standoff_m": 1.0, "deadband_rad": 0.02},
    "NAV_GOAL": {"x_m": 10.0, "y_m": -2.0},
    "GUARDED": {"enable": True},
    "VO": {"enable": False},
}


def _arc(length_m, delta_heading_rad):
    return {"arc_length_m": length_m, "delta_heading_rad": delta_heading_rad}


def test_specs_match_the_dataclasses_and_serialise():
    assert set(COMMAND_SPECS) == set(GOOD) == set(commands.COMMAND_TYPES)
    for name, spec in COMMAND_SPECS.items():
        fields = [f.name for f in dataclasses.fields(commands.COMMAND_TYPES[name])]
        assert fields == [a.name for a in spec.args], name
        assert spec.help and all(a.help for a in spec.args)
        assert json.loads(json.dumps(spec.as_dict()))["name"] == name


@pytest.mark.parametrize("name", list(GOOD))
def test_each_command_parses_to_its_dataclass(name):
    cmd = parse_command(name, GOOD[name])
    assert cmd.name == name
    for key, value in GOOD[name].items():
        got = getattr(cmd, key)
        assert (list(got) if isinstance(got, tuple) else got) == value
    defaults = {a.name: a.default for a in COMMAND_SPECS[name].args}
    assert commands.command_args(cmd) == {**defaults, **GOOD[name]}


def test_defaults_fill_optional_arguments():
    cmd = parse_command("ARC_UNTIL_TO", {"arc_length_m": 3, "delta_heading_rad": 0})
    assert (cmd.waydisc_m, cmd.goal_line, cmd.standoff_m, cmd.deadband_rad) == (0.0, True, 0.0, 0.0)
    assert parse_command("GO_TO", {"goal": (1, 2)}).tolerance_m == 0.5


@pytest.mark.parametrize(
    ("name", "args", "message"),
    [
        ("DRIVE", {}, "unknown command 'DRIVE'"),
        ("ARC", {"arc_length_m": 1.0}, "ARC: missing argument delta_heading_rad"),
        ("ARC", {"arc_length_m": 1.0, "delta_heading_rad": 0.0, "speed": 1}, "ARC: unknown argument speed"),
        ("ARC", _arc("far", 0.0), "ARC arc_length_m: expected a number in m"),
        ("ARC", _arc(True, 0.0), "ARC arc_length_m: expected a number"),
        ("ARC", _arc(math.nan, 0.0), "ARC arc_length_m: must be finite"),
        ("ARC", _arc(1.0, math.inf), "ARC delta_heading_rad: must be finite"),
        ("ARC", _arc(51.0, 0.0), "ARC arc_length_m=51 m: beyond the limit 50"),
        ("ARC", _arc(-51.0, 0.0), "ARC arc_length_m=-51 m: below the limit -50"),
        ("ARC", _arc(1.0, 13.0), "ARC delta_heading_rad=13 rad: beyond the limit"),
        ("ARC", _arc(0.0, 1.0), "use TURN for a turn in place"),
        ("ARC", _arc(1.0, 1.0), "radius 1.000 m needs corner steer"),
        ("ARC_TO", {"arc_length_m": 1.0, "waydisc_m": -0.1}, "ARC_TO waydisc_m=-0.1 m: below the limit 0"),
        ("ARC_TO", {"arc_length_m": 60.0}, "ARC_TO arc_length_m=60 m: beyond the limit 50"),
        ("ARC_UNTIL_TO", {"arc_length_m": 1.0, "delta_heading_rad": 0.0, "standoff_m": -1.0},
         "ARC_UNTIL_TO standoff_m=-1 m: below the limit 0"),
        ("ARC_UNTIL_TO", {"arc_length_m": 1.0, "delta_heading_rad": 0.0, "deadband_rad": 4.0},
         "ARC_UNTIL_TO deadband_rad=4 rad: beyond the limit"),
        ("ARC_UNTIL", {"arc_length_m": 1.0, "delta_heading_rad": 0.0, "goal_line": 1},
         "ARC_UNTIL goal_line: expected true or false"),
        ("GO_TO", {"goal": [1.0]}, "GO_TO goal: expected [x, y] in m"),
        ("GO_TO", {"goal": "1,2"}, "GO_TO goal: expected [x, y] in m"),
        ("GO_TO", {"goal": [1.0, 2.0], "tolerance_m": 0.0}, "GO_TO tolerance_m=0 m: below the limit 0.1"),
        ("GO_TO", {"goal": [1.0, 5000.0]}, "GO_TO goal=5000 m: beyond the limit 1000"),
        ("TURN_TO", {"heading_rad": 1.0, "goal": [1.0, 1.0]}, "TURN_TO: give heading_rad or goal, not both"),
        ("NAV_GOAL", {"x_m": 1.0, "y_m": math.nan}, "NAV_GOAL y_m: must be finite"),
        ("GUARDED", {"enable": "yes"}, "GUARDED enable: expected true or false"),
        ("VO", {}, "VO: missing argument enable"),
    ],
)
def test_bad_arguments_are_rejected_with_the_argument_and_limit(name, args, message):
    with pytest.raises(CommandRejected) as info:
        parse_command(name, args)
    assert message in info.value.reason


def test_args_must_be_a_mapping():
    with pytest.raises(CommandRejected, match="args must be a mapping"):
        parse_command("TURN", [("delta_heading_rad", 1.0)])
