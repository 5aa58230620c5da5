"""The campaign report sets the steer of every ARC_TO / ARC_UNTIL_TO test beside the geometric minimum of
its arc (kinematic plant: no slip, so the two agree)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from procedures.campaign import run_campaign

STEER_MATRIX = """
[matrix]
name = "steer"
terrain = "flat"

[[scenario]]
id = "C1"
table = 3
number = 3
title = "ARC_TO onto a goal"
command = "ARC_TO"

  [[scenario.test]]
  name = "onto the goal"
  goal = [3.0, 1.5]
  args = { arc_length_m = 5.0, waydisc_m = 0.0 }
  expect = { outcome = "completed", at_goal = true }

  [[scenario.test]]
  name = "refused"
  goal = [3.0, 1.5]
  args = { arc_length_m = -99.0, waydisc_m = 0.0 }
  expect = { outcome = "rejected", reason_contains = "arc_length_m" }

[[scenario]]
id = "C2"
table = 4
number = 4
title = "ARC_UNTIL_TO until pointing"
command = "ARC_UNTIL_TO"

  [[scenario.test]]
  name = "until pointing"
  goal = [4.0, -1.0]
  args = { arc_length_m = 4.0, delta_heading_rad = -0.6 }
  expect = { outcome = "completed", end_reason = "pointing" }
"""


@pytest.mark.timeout(600)
def test_every_arc_to_and_arc_until_to_test_has_its_steer_beside_the_minimum(tmp_path: Path) -> None:
    matrix = tmp_path / "steer.toml"
    matrix.write_text(STEER_MATRIX)
    result = run_campaign(matrix, tmp_path / "out", plant="kinematic", jobs=1)
    assert result.passed, [r.reason for r in result.results if not r.passed]
    report = json.loads(Path(result.reports["json"]).read_text())
    steer = {t["name"]: t["steer"] for t in report["tests"]}
    seen = json.dumps(steer, indent=1)
    for name in ("onto the goal", "until pointing"):
        s = steer[name]
        assert s["minimum_deg"] > 5.0, seen
        assert s["over_minimum"] == pytest.approx(1.0, abs=0.01), seen
        assert s["commanded_deg"] == pytest.approx(s["measured_deg"], rel=0.02), seen
    # every test starts from the testbed's reset (straight corners), not where the previous test left them
    assert steer["refused"] == {"measured_deg": 0.0, "commanded_deg": 0.0, "minimum_deg": None,
                                "over_minimum": None}, seen
    markdown = Path(result.reports["markdown"]).read_text()
    assert "| steer / min [deg] |" in markdown
    assert "Steer of the 2 ARC_TO / ARC_UNTIL_TO tests that steered" in markdown, markdown
