"""The wear study's orderings, measured from the logs (kinematic plant, so it is quick and repeatable)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from procedures.wear import METHODS, PAPER, run_wear_study


@pytest.mark.timeout(900)
def test_arcs_use_less_steer_and_the_double_turn_the_most(tmp_path: Path) -> None:
    study = run_wear_study(tmp_path, plant="kinematic", seed=0, jobs=3)
    wear = json.loads((tmp_path / "wear.json").read_text())
    rows = {(c["case"], c["method"]): c for c in wear["cases"]}
    assert set(rows) == set(PAPER) == {(m.case, m.method) for m in METHODS}
    for row in rows.values():
        assert row["wheel_deg"] > 0 and row["steer_deg"] >= 0, row

    def steer(case: str, method: str) -> float:
        return rows[(case, method)]["steer_deg"]

    def wheel(case: str, method: str) -> float:
        return rows[(case, method)]["wheel_deg"]

    seen = json.dumps(wear["cases"], indent=0)
    assert steer("precision_approach", "arcs") < steer("precision_approach", "traditional"), seen
    assert steer("dogleg", "arcs") < steer("dogleg", "single_turn") < steer("dogleg", "double_turn"), seen
    assert wheel("precision_approach", "arcs") < wheel("precision_approach", "traditional"), seen
    assert wheel("dogleg", "arcs") < wheel("dogleg", "double_turn") < wheel("dogleg", "single_turn"), seen
    # A turn in place steers each corner into the configuration and back: 2 x (2 x 48.1 + 2 x 45.3) deg.
    assert steer("dogleg", "single_turn") == pytest.approx(373.8, abs=5.0), seen
    assert steer("dogleg", "double_turn") == pytest.approx(2 * 373.8, abs=10.0), seen
    for comparison in wear["comparisons"]:
        assert comparison["steer_pct"] < -50.0, comparison
    for key in ("tracks_precision_approach", "tracks_dogleg"):
        path = Path(study.files[key])
        assert path.is_file() and path.stat().st_size > 10_000, f"{key}: {path}"
    table = Path(study.files["markdown"]).read_text()
    assert "Table 1: precision approach" in table and "Table 2: dogleg" in table, table
    assert (tmp_path / "tracks_dogleg.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
