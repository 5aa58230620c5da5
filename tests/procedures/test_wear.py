"""The wear study: its orderings measured from the logs (kinematic plant, so it is quick and repeatable),
the steer beside its geometric minimum and the model's own count, and the tables per terrain."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import pytest

from firmware_model.config import ModelConfig
from procedures import cli
from procedures.wear import (
    APPROACH_GOAL_M,
    COMPARISONS,
    METHODS,
    PAPER,
    MethodResult,
    WearStudyResult,
    percent_table,
    run_wear_study,
    wear_table,
)

END_POSITION_M = 0.2
END_HEADING_RAD = math.radians(3.0)
END_POSE: dict[tuple[str, str], tuple[float, float, float | None]] = {
    # the approach target, 3 m ahead and 0.2 m right of the start (APPROACH_GOAL_M); the traditional
    # method faces it (TURN_TO) and drives straight to its goal line
    ("precision_approach", "traditional"): (APPROACH_GOAL_M.x, APPROACH_GOAL_M.y,
                                            math.atan2(APPROACH_GOAL_M.y, APPROACH_GOAL_M.x)),
    ("precision_approach", "arcs"): (APPROACH_GOAL_M.x, APPROACH_GOAL_M.y, None),
    # every dogleg: from the origin heading north to (8, 8) heading east
    ("dogleg", "single_turn"): (8.0, 8.0, math.pi / 2),
    ("dogleg", "double_turn"): (8.0, 8.0, math.pi / 2),
    ("dogleg", "arcs"): (8.0, 8.0, math.pi / 2),
}
"""Truth end pose (site frame; the rover starts at the origin heading 0, so rover frame = site frame)."""


@pytest.mark.timeout(900)
def test_arcs_use_less_steer_and_the_double_turn_the_most(tmp_path: Path) -> None:
    study = run_wear_study(tmp_path, plant="kinematic", seed=0, jobs=3)
    wear = json.loads((tmp_path / "wear.json").read_text())
    assert wear["terrains"] == ["flat"]
    rows = {(c["case"], c["method"]): c for c in wear["cases"]}
    assert set(rows) == set(PAPER) == {(m.case, m.method) for m in METHODS}
    seen = json.dumps(wear["cases"], indent=0)
    for row in rows.values():
        assert row["terrain"] == "flat"
        assert row["wheel_deg"] > 0 and row["steer_deg"] >= 0, row
        # no slip, no noise: every method steers its geometric minimum, and the model's count of its
        # steer commands agrees with the encoders within 2 %
        assert row["steer_over_min"] == pytest.approx(1.0, abs=0.01), seen
        assert row["steer_cmd_over_measured"] == pytest.approx(1.0, abs=0.02), seen

    # Each method ends where its case says (truth, from the log), so none "wins" by driving another path:
    # within END_POSITION_M and END_HEADING_RAD; the arcs approach ends on the goal at whatever heading its
    # ARC_TO arc gives, so only its position is checked.
    for (case, method), (x_m, y_m, heading_rad) in END_POSE.items():
        track = study.get(case, method).tracks
        assert track, (case, method)
        x, y, h = track[-1]
        assert math.hypot(x - x_m, y - y_m) < END_POSITION_M, (case, method, track[-1])
        if heading_rad is not None:
            assert abs(math.remainder(h - heading_rad, 2 * math.pi)) < END_HEADING_RAD, (case, method, h)
    # No method steers less than its commands' geometric minimum, within one steer tolerance: a corner may
    # stop short of a commanded angle by up to ModelConfig.steer_tolerance_rad before the next step begins
    # (measured: (b) two 45 deg turns 746.9 against 747.2 deg). A count that missed a move would be tens of
    # degrees under.
    short_deg = math.degrees(ModelConfig().steer_tolerance_rad)
    for row in rows.values():
        assert row["steer_deg"] >= row["steer_min_deg"] - short_deg, row

    def steer(case: str, method: str) -> float:
        return rows[(case, method)]["steer_deg"]

    def wheel(case: str, method: str) -> float:
        return rows[(case, method)]["wheel_deg"]

    assert steer("precision_approach", "arcs") < steer("precision_approach", "traditional"), seen
    assert steer("dogleg", "arcs") < steer("dogleg", "single_turn") < steer("dogleg", "double_turn"), seen
    assert wheel("precision_approach", "arcs") < wheel("precision_approach", "traditional"), seen
    assert wheel("dogleg", "arcs") < wheel("dogleg", "double_turn") < wheel("dogleg", "single_turn"), seen
    # A turn in place steers each corner into the configuration and back: 2 x (2 x 48.1 + 2 x 45.3) deg.
    assert rows[("dogleg", "single_turn")]["steer_min_deg"] == pytest.approx(373.6, abs=0.05)
    assert rows[("dogleg", "double_turn")]["steer_min_deg"] == pytest.approx(747.2, abs=0.05)
    assert rows[("dogleg", "arcs")]["steer_min_deg"] == pytest.approx(106.2, abs=0.05)
    for comparison in wear["comparisons"]:
        assert comparison["steer_pct"] < -50.0, comparison
    for key in ("tracks_precision_approach_flat", "tracks_dogleg_flat"):
        path = Path(study.files[key])
        assert path.is_file() and path.stat().st_size > 10_000, f"{key}: {path}"
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = Path(study.files["markdown"]).read_text()
    assert "Terrain flat (kinematic plant)" in table and "Table 1: precision approach" in table, table
    assert "steer min [deg]" in table and "Percent differences per terrain" in table, table


def _synthetic(terrain: str, steer_scale: float) -> list[MethodResult]:
    """Results for every method on one terrain, steer = its minimum x steer_scale (no stacks run)."""
    out = []
    for method in METHODS:
        minimum = method.steer_minimum_deg()
        out.append(MethodResult(
            method=method, terrain=terrain, wheel_deg=1000.0, steer_deg=minimum * steer_scale,
            steer_raw_deg=minimum * 1.5, steer_cmd_deg=minimum, steer_min_deg=minimum,
            distance_m=1.0, sim_s=1.0, wall_s=1.0, log="-", endings=[]))
    return out


def test_one_table_per_terrain_and_the_percentages_side_by_side() -> None:
    study = WearStudyResult(plant="physics", results=_synthetic("flat", 1.0) + _synthetic("sand", 1.5),
                            terrains=("flat", "sand"))
    table = wear_table(study)
    assert table.count("### Terrain ") == 2
    flat, sand = table.split("### Terrain sand")
    assert "| 1.000 |" in flat and "| 1.500 |" in sand  # steer over its minimum
    assert "| 106.2 | 106.2 | 1.000 | 106.2 |" in flat  # dogleg arcs: measured, minimum, ratio, commanded
    percents = percent_table(study)
    assert "| flat: wheel / steer | sand: wheel / steer | paper: wheel / steer |" in percents
    assert len([line for line in percents.splitlines() if line.startswith("| dogleg")]) == 2
    # with the arcs 1.5 x their minimum and the turns too, the % differences are the same on both
    rows = {(c["terrain"], c["case"], c["from"]): c["steer_pct"] for c in study.comparisons()}
    assert len(rows) == 2 * len(COMPARISONS)
    assert rows["flat", "dogleg", "single_turn"] == pytest.approx(100 * (106.18 / 373.6 - 1), abs=0.1)
    assert rows["sand", "dogleg", "single_turn"] == rows["flat", "dogleg", "single_turn"]


def test_wear_study_takes_several_terrains() -> None:
    parser = argparse.ArgumentParser()
    cli.register(parser.add_subparsers())
    args = parser.parse_args(["wear-study", "--terrain", "flat", "sand", "slope:10", "marsyard"])
    assert args.terrain == ["flat", "sand", "slope:10", "marsyard"]
    assert parser.parse_args(["wear-study"]).terrain == ["flat"]
