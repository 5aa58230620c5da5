"""The runner registry: every command has exactly one runner, and the runner is for that command."""

from __future__ import annotations

import pytest

from firmware_model.commands import COMMAND_SPECS, COMMAND_TYPES, parse_command
from firmware_model.geometry import STEERED
from firmware_model.runners import RUNNERS, IdealMotion, NoIdealMotion, runner_for
from firmware_model.wear import ideal_motion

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


@pytest.mark.parametrize("name", list(COMMAND_SPECS))
def test_every_runner_tells_its_ideal_motion_or_says_it_has_none(name):
    command = parse_command(name, EXAMPLE_ARGS[name])
    if name == "GO_TO":
        with pytest.raises(NoIdealMotion):
            ideal_motion(command, goal=(3.0, 1.0))
        return
    motion = ideal_motion(command, goal=(3.0, 1.0))
    assert isinstance(motion, IdealMotion)
    assert bool(motion.steer_rad) == COMMAND_SPECS[name].moves, motion
    for angles in motion.steer_rad:
        assert len(angles) == len(STEERED)
