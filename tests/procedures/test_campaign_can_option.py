"""`vstb campaign --can SPEC`: the spec reaches every stack the campaign starts."""

from __future__ import annotations

import json
from pathlib import Path

from vstb.cli import main as vstb_main


def test_campaign_passes_its_can_spec_to_the_stack(tmp_path: Path, capsys) -> None:
    out = tmp_path / "campaign"
    code = vstb_main(["campaign", "--plant", "kinematic", "--can", "virtual:vstb",
                      "--only", "T3.3/front-right", "--out", str(out)])
    assert code == 1
    report = json.loads((out / "report.json").read_text())
    assert (report["summary"]["total"], report["summary"]["failed"]) == (1, 1)
    (test,) = report["tests"]
    assert test["name"] == "front-right" and not test["passed"]
    assert "--can virtual:vstb: a virtual bus does not cross processes" in test["reason"]
    assert "FAIL T3.3/front-right" in capsys.readouterr().out
