"""The campaign end to end: the whole default matrix on the kinematic plant, a physics subset, a custom
matrix that must fail, and the reports' schema."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from logs.review import read_log
from procedures.campaign import run_campaign
from procedures.matrix import load_matrix
from procedures.results import CampaignResult, ProgressUpdate

PHYSICS_SUBSET = [
    "T3.2/negative waydisc",
    "T3.3/front-right",
    "T3.7/front-left",
    "T3.8/near origin, front-right, pointing",
    "T3.11/goal behind, driving forward",
    "T4.4/front-right",
    "T4.12/front, stops short",
    "S6.1/panic mid-drive",
]
"""One of each kind on the physics plant: rejection, ARC_TO pointing, turn in place, ARC_UNTIL_TO pointing,
standoff, panic stop; and the two that motivated tuned branches: T3.8's short sharp arc (the full_distance
odometry allowance) and T3.11's goal behind (the re-plan clearance near the goal)."""


def _failures(result: CampaignResult) -> str:
    return "\n".join(f"  {r.test.test_id}: {r.reason}" for r in result.results if not r.passed)


def _check_reports(result: CampaignResult, expected_total: int) -> dict:
    report = json.loads(Path(result.reports["json"]).read_text())
    assert report["summary"]["total"] == expected_total
    assert report["summary"]["passed"] + report["summary"]["failed"] == expected_total
    for test in report["tests"]:
        for key in ("table", "scenario", "name", "command", "goal", "passed", "reason", "truth_pose", "log"):
            assert key in test, f"report.json test {test.get('id')} has no {key!r}"
        if test["observed"] is not None:
            assert set(test["truth_pose"]) == {"x", "y", "heading"}
        assert Path(test["log"]).is_file(), f"{test['id']}: log {test['log']} does not exist"
    junit = ET.parse(result.reports["junit"]).getroot()
    assert int(junit.get("tests")) == expected_total
    assert int(junit.get("failures")) == report["summary"]["failed"]
    assert sum(1 for _ in junit.iter("testcase")) == expected_total
    markdown = Path(result.reports["markdown"]).read_text()
    assert f"of {expected_total} tests passed" in markdown
    return report


@pytest.mark.timeout(900)
def test_whole_default_campaign_on_the_kinematic_plant(tmp_path: Path) -> None:
    updates: list[ProgressUpdate] = []
    result = run_campaign(out_dir=tmp_path, plant="kinematic", jobs=2, seed=0, progress=updates.append)
    total = len(load_matrix().tests)
    assert result.summary["failed"] == 0, (
        f"expected all {total} tests to pass on the kinematic plant; {result.summary['failed']} failed "
        f"(report {result.reports['markdown']}):\n{_failures(result)}"
    )
    report = _check_reports(result, total)
    assert {t["table"] for t in report["tests"]} == {3, 4, 6}
    assert [u.done for u in updates if u.result is not None] == list(range(1, total + 1))
    verdicts = sum(len(read_log(path).verdicts) for path in result.logs)
    assert verdicts == total, (
        f"expected {total} verdicts recorded in the MCAPs {result.logs}; seen {verdicts}"
    )


@pytest.mark.physics
@pytest.mark.timeout(900)
def test_representative_subset_on_the_physics_plant(tmp_path: Path) -> None:
    result = run_campaign(out_dir=tmp_path, plant="physics", jobs=2, seed=0, only=PHYSICS_SUBSET)
    assert result.summary == {"total": len(PHYSICS_SUBSET), "passed": len(PHYSICS_SUBSET), "failed": 0}, (
        f"expected the physics subset to pass (report {result.reports['markdown']}):\n{_failures(result)}"
    )
    _check_reports(result, len(PHYSICS_SUBSET))


CUSTOM_MATRIX = """
[matrix]
name = "custom"
terrain = "flat"

[goals]
ahead = [2.0, 0.6]

[[scenario]]
id = "C1"
table = 3
number = 3
title = "Custom: pointing, and a wrong expectation"
command = "ARC_TO"

  [[scenario.test]]
  name = "points at the goal"
  goal = "ahead"
  args = { arc_length_m = 0.8, waydisc_m = 0.0 }
  expect = { outcome = "completed", moved = true, points = "front", full_distance = true }

  [[scenario.test]]
  name = "wrongly expects no motion"
  goal = [2.0, -0.6]
  args = { arc_length_m = 0.8, waydisc_m = 0.0 }
  expect = { outcome = "completed", moved = false, points = "rear" }
"""


def test_a_custom_matrix_runs_and_a_wrong_expectation_fails(tmp_path: Path) -> None:
    matrix = tmp_path / "custom.toml"
    matrix.write_text(CUSTOM_MATRIX)
    result = run_campaign(matrix, tmp_path / "out", plant="kinematic", jobs=1)
    by_name = {r.test.name: r for r in result.results}
    good, wrong = by_name["points at the goal"], by_name["wrongly expects no motion"]
    assert good.passed, good.reason
    assert not wrong.passed and not result.passed
    assert "moved: expected no motion; seen moved up to" in wrong.reason, wrong.reason
    assert "points_rear: expected the rear pointing at the goal" in wrong.reason, wrong.reason
    assert f"log: {wrong.log}" in wrong.reason
    report = _check_reports(result, 2)
    assert report["summary"] == {
        "total": 2,
        "passed": 1,
        "failed": 1,
        "by_table": {"3": {"total": 2, "passed": 1, "failed": 1}},
    }
