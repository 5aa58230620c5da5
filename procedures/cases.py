"""One test of a matrix, as the loader (procedures.matrix) builds it and the runner and the predicates
read it: its command, its goal, the actions around the command and what it expects."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from procedures.frames import RoverPoint


@dataclass(frozen=True)
class Action:
    """One conductor or test-buddy step around a test's command."""

    action: str
    params: dict[str, Any]
    at_s: float | None = None


@dataclass(frozen=True)
class TestCase:
    """One test: a goal, a command with its arguments, steps around it, and the expected behaviour."""

    __test__ = False  # not a pytest class

    scenario_id: str
    table: int
    scenario: int
    name: str
    command: str
    args: dict[str, Any]
    goal_name: str | None
    goal_rover_m: RoverPoint | None
    """Goal in the rover frame at the start of the test (x forward, y right), m; None for no NAV_GOAL."""
    setup: tuple[Action, ...]
    during: tuple[Action, ...]
    teardown: tuple[Action, ...]
    expect: dict[str, Any]
    tolerances: dict[str, float]
    timeout_sim_s: float | None

    @property
    def test_id(self) -> str:
        return f"{self.scenario_id}/{self.name}"
