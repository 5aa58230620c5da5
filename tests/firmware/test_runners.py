"""The runner registry: every command has exactly one runner, and the runner is for that command."""

from __future__ import annotations

import pytest

from firmware_model.commands import COMMAND_SPECS, COMMAND_TYPES, parse_command
from firmware_model.runners import RUNNERS, runner_for

EXAMPLE_ARGS = {
    "ARC": {"arc_length_m": 1.0, "delta_heading_rad": 0.0},
    "ARC_UNTIL": {"arc_length_m": 1.0, "delta_heading_rad": 0.0},
    "TURN": {"delta_heading_rad": 0.5},
    "TURN_TO": {"heading_rad": 0.5},
    "GO_TO": {"goal": [1.0, 1.0]},
    "ARC_TO": {"arc_length_m": 1.0},
    "ARC_UNTIL_TO": {"arc_length_m": 1.0, "delta_heading_rad": 0.0},
    "NAV_GOAL": {"x_m": 1.0, "y_m": 1.0},
    "GUARDED": {"enable": True},
    "VO": {"enable": True},
}


def test_every_command_has_its_own_runner():
    assert list(RUNNERS) == list(COMMAND_SPECS)
    assert {name: r.command_type for name, r in RUNNERS.items()} == COMMAND_TYPES
    assert len(set(RUNNERS.values())) == len(RUNNERS)


@pytest.mark.parametrize("name", list(COMMAND_SPECS))
def test_runner_for_builds_the_commands_runner_unstarted(name):
    command = parse_command(name, EXAMPLE_ARGS[name])
    runner = runner_for(7, command)
    assert type(runner) is RUNNERS[name]
    assert (runner.command_id, runner.command, runner.segment, runner.done_reason) == (7, command, None, "")
