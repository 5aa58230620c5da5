"""What a campaign produces: one TestResult per test, the CampaignResult, and the progress updates.

Plain data, apart from the runner (procedures.campaign) and the reports (procedures.report), which
both import it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from procedures.cases import TestCase
from procedures.expectations import Check, Observation
from procedures.frames import SitePoint
from procedures.matrix import Matrix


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

    @property
    def summary(self) -> dict[str, int]:
        passed = sum(r.passed for r in self.results)
        return {"total": len(self.results), "passed": passed, "failed": len(self.results) - passed}

    @property
    def passed(self) -> bool:
        return bool(self.results) and all(r.passed for r in self.results)


@dataclass(frozen=True)
class ProgressUpdate:
    """Sent to the progress callback when a test starts (`result` None) and when it ends."""

    done: int
    total: int
    test_id: str
    result: TestResult | None = None


ProgressCallback = Callable[[ProgressUpdate], None]
