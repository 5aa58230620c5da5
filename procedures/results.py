"""What a campaign produces: one TestResult per test, the CampaignResult, and the progress updates.

Plain data, apart from the runner (procedures.campaign) and the reports (procedures.report), which
both import it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from firmware_model.commands import CommandRejected, parse_command
from firmware_model.wear import command_steer_minimum_deg
from procedures.cases import TestCase
from procedures.expectations import Check, Observation
from procedures.frames import SitePoint
from procedures.matrix import Matrix

STEER_COMMANDS: tuple[str, ...] = ("ARC_TO", "ARC_UNTIL_TO")
"""The commands whose steer the report sets beside its geometric minimum."""
RATIO_MIN_STEER_DEG = 1.0
"""Below this geometric minimum (deg) no ratio is given: the corners were already (within a few encoder
counts) where the command needs them, and a ratio of two near-zero figures says nothing."""


@dataclass
class TestResult:
    """One test's verdict with everything the report shows."""

    __test__ = False  # not a pytest class

    test: TestCase
    scenario_title: str
    passed: bool
    reason: str
    checks: list[Check]
    observation: Observation | None
    goal_site: SitePoint | None
    log: str
    sim_s: float
    wall_s: float

    @property
    def truth_pose(self) -> dict[str, float] | None:
        return self.observation.end_truth.as_dict() if self.observation else None

    @property
    def steer(self) -> dict[str, float | None] | None:
        """For an ARC_TO / ARC_UNTIL_TO test: the steer it measured and commanded (deg), the geometric
        minimum of its command from the corners' start angles toward its goal (ideal execution; the
        corners stay at the command's angles afterwards), and measured over minimum. None otherwise.

        The minimum is given only for a command that completed (a refused one has none to compare).
        """
        t, obs = self.test, self.observation
        if t.command not in STEER_COMMANDS or obs is None or obs.steer is None:
            return None
        use = obs.steer
        minimum = None
        completed = obs.reply_status == "accepted" and (obs.ending or {}).get("kind") == "completed"
        if completed and use.start_steer_rad is not None and t.goal_rover_m is not None:
            try:
                command = parse_command(t.command, t.args)
            except CommandRejected:
                command = None
            if command is not None:
                goal = (t.goal_rover_m.x, t.goal_rover_m.y)
                minimum = command_steer_minimum_deg(command, goal=goal, start_steer_rad=use.start_steer_rad)
        measured = use.measured_deg
        ratio = (measured / minimum if measured is not None and minimum is not None
                 and minimum >= RATIO_MIN_STEER_DEG else None)
        return {
            "measured_deg": None if measured is None else round(measured, 2),
            "commanded_deg": None if use.commanded_deg is None else round(use.commanded_deg, 2),
            "minimum_deg": None if minimum is None else round(minimum, 2),
            "over_minimum": None if ratio is None else round(ratio, 3),
        }

    def as_dict(self) -> dict[str, Any]:
        t = self.test
        return {
            "id": t.test_id,
            "table": t.table,
            "scenario": t.scenario,
            "scenario_id": t.scenario_id,
            "scenario_title": self.scenario_title,
            "name": t.name,
            "command": t.command,
            "args": t.args,
            "goal": {
                "name": t.goal_name,
                "rover": t.goal_rover_m.as_list() if t.goal_rover_m else None,
                "site": self.goal_site.as_list() if self.goal_site else None,
            },
            "expected": t.expect,
            "tolerances": t.tolerances,
            "observed": self.observation.as_dict() if self.observation else None,
            "checks": [c.as_dict() for c in self.checks],
            "passed": self.passed,
            "reason": self.reason,
            "truth_pose": self.truth_pose,
            "steer": self.steer,
            "log": self.log,
            "sim_s": self.sim_s,
            "wall_s": self.wall_s,
        }


@dataclass
class CampaignResult:
    """Every test's result plus what it took (wall and sim time) and where the logs are."""

    matrix: Matrix
    plant: str
    seed: int
    jobs: int
    out_dir: Path
    results: list[TestResult] = field(default_factory=list)
    logs: list[str] = field(default_factory=list)
    wall_s: float = 0.0
    sim_s: float = 0.0
    reports: dict[str, str] = field(default_factory=dict)
    interrupted: str | None = None
    """The signal that stopped the campaign early ("SIGTERM"), None when it ran to its end."""

    @property
    def not_run(self) -> list[str]:
        """Ids of the matrix's tests that have no result (an interrupted campaign)."""
        done = {r.test.test_id for r in self.results}
        return [t.test_id for t in self.matrix.tests if t.test_id not in done]

    @property
    def summary(self) -> dict[str, int]:
        passed = sum(r.passed for r in self.results)
        return {"total": len(self.results), "passed": passed, "failed": len(self.results) - passed}

    @property
    def passed(self) -> bool:
        return self.interrupted is None and bool(self.results) and all(r.passed for r in self.results)


@dataclass(frozen=True)
class ProgressUpdate:
    """Sent to the progress callback when a test starts (`result` None) and when it ends."""

    done: int
    total: int
    test_id: str
    result: TestResult | None = None


ProgressCallback = Callable[[ProgressUpdate], None]
