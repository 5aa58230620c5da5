"""The console's command line against the real COMMAND_SPECS: parsing, completion, help."""

from __future__ import annotations

import math

import pytest

from console.commands import (
    CommandLineError,
    complete,
    describe_line,
    load_command_specs,
    parse_command_line,
)
from firmware_model.commands import COMMAND_SPECS

COMMANDS = load_command_specs()


def test_every_mobility_command_is_known_with_its_arguments() -> None:
    assert list(COMMANDS) == list(COMMAND_SPECS)
    for name, spec in COMMAND_SPECS.items():
        assert [a.name for a in COMMANDS[name].args] == [a.name for a in spec.args]


def test_parse_a_typical_arc_to_line() -> None:
    assert parse_command_line("ARC_TO arc_length_m=3 waydisc_m=0.5", COMMANDS) == (
        "ARC_TO",
        {"arc_length_m": 3.0, "waydisc_m": 0.5},
    )


def test_parse_lowercase_name_degrees_bool_and_points() -> None:
    name, args = parse_command_line(
        "arc_until_to arc_length_m=-2 delta_heading_rad=30deg goal_line=off standoff_m=0.2", COMMANDS
    )
    assert name == "ARC_UNTIL_TO"
    assert args["arc_length_m"] == -2.0
    assert args["delta_heading_rad"] == pytest.approx(math.radians(30.0))
    assert args["goal_line"] is False
    assert parse_command_line("GO_TO goal=[1.5, -2] tolerance_m=0.3", COMMANDS)[1]["goal"] == [1.5, -2.0]
    assert parse_command_line("TURN_TO goal=3,4", COMMANDS)[1] == {"goal": [3.0, 4.0]}


@pytest.mark.parametrize(
    ("line", "fragment"),
    [
        ("DRIVE_FAST x=1", "unknown command 'DRIVE_FAST'"),
        ("ARC_TO speed=3", "ARC_TO has no argument 'speed'"),
        ("ARC_TO arc_length_m=three", "expected a number in m"),
        ("ARC_TO 3", "arguments are key=value"),
        ("GUARDED enable=maybe", "expected true or false"),
        ("GO_TO goal=1", "expected a point x,y"),
        ("ARC_TO arc_length_m=1 arc_length_m=2", "given twice"),
        ("ARC_TO arc_length_m=", "needs a value"),
    ],
)
def test_malformed_lines_say_what_is_wrong(line: str, fragment: str) -> None:
    with pytest.raises(CommandLineError, match=fragment):
        parse_command_line(line, COMMANDS)


def test_out_of_range_values_are_left_for_the_gateway_to_judge() -> None:
    assert parse_command_line("ARC_TO arc_length_m=1e6", COMMANDS) == ("ARC_TO", {"arc_length_m": 1e6})


def test_completion_of_names_and_arguments() -> None:
    assert complete("ARC_UNTIL_", COMMANDS) == "ARC_UNTIL_TO "
    assert complete("arc_t", COMMANDS) == "ARC_TO "
    assert complete("ARC", COMMANDS) == "ARC "
    assert complete("NAV", COMMANDS) == "NAV_GOAL "
    assert complete("ARC_TO ", COMMANDS) == "ARC_TO arc_length_m="
    assert complete("ARC_TO arc_length_m=3 ", COMMANDS) == "ARC_TO arc_length_m=3 waydisc_m="
    assert complete("ARC_TO arc_length_m=3 w", COMMANDS) == "ARC_TO arc_length_m=3 waydisc_m="
    assert complete("ARC_TO arc_length_m=3 waydisc_m=1 ", COMMANDS) is None
    assert complete("NOPE", COMMANDS) is None


def test_help_names_units_limits_and_the_argument_being_typed() -> None:
    text = describe_line("ARC_UNTIL_TO arc_length_m=2 delta", COMMANDS)
    assert "delta_heading_rad (rad, -12.57..12.57, -720..720 deg)" in text
    assert "heading change over the arc" in text
    assert "standoff_m (m, 0.." in text
    assert "ARC" in describe_line("AR", COMMANDS) and "ARC_UNTIL_TO" in describe_line("AR", COMMANDS)
    assert "no command starts with" in describe_line("ZZ", COMMANDS)
