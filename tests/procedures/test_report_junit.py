"""junit.xml as Jenkins and GitLab read it: no '.' in a classname (Jenkins splits there)."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from typing import Any

from procedures.report import junit_classname, report_junit


def _test(scenario_id: str, title: str, name: str, passed: bool) -> dict[str, Any]:
    return {
        "id": f"{scenario_id}/{name}", "table": int(scenario_id[1]), "scenario": scenario_id.split(".")[1],
        "scenario_id": scenario_id, "scenario_title": title, "name": name, "passed": passed,
        "reason": "" if passed else "heading error 0.2 rad > 0.05 rad", "checks": [], "log": "run.mcap",
        "truth_pose": {"x": 1.0, "y": 0.5, "heading": 0.1}, "sim_s": 12.0, "wall_s": 0.5,
    }


def _report() -> dict[str, Any]:
    tests = [
        _test("T3.4", "Forward, achieve heading", "front", True),
        _test("T4.12", "Goal 2.5 m ahead", "rear", False),
    ]
    return {"matrix": {"name": "default"}, "wall_s": 1.0, "tests": tests,
            "summary": {"total": 2, "passed": 1, "failed": 1}}


def test_classnames_have_no_dots_and_keep_the_scenario_readable() -> None:
    assert junit_classname("T3.4", "Forward, achieve heading") == "T3_4 Forward, achieve heading"
    root = ET.fromstring(report_junit(_report()))
    classnames = [case.get("classname") for case in root.iter("testcase")]
    assert classnames == ["T3_4 Forward, achieve heading", "T4_12 Goal 2_5 m ahead"]
    assert all("." not in name for name in classnames)


def test_the_failure_carries_its_reason_and_the_counts_add_up() -> None:
    root = ET.fromstring(report_junit(_report()))
    assert (root.get("tests"), root.get("failures")) == ("2", "1")
    failed = [case for case in root.iter("testcase") if case.find("failure") is not None]
    assert [case.get("name") for case in failed] == ["rear"]
    assert failed[0].find("failure").get("message") == "heading error 0.2 rad > 0.05 rad"
