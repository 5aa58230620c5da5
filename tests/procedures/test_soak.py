"""The soak's report: a verdict that differs between runs is flaky, one that fails every time is not,
and an end truth pose or end tick that differs is a run that did not repeat (no stacks: results are
made here)."""

from __future__ import annotations

import signal
from types import SimpleNamespace

import pytest

from gateway.stack import allow_new_stacks
from procedures import soak as soak_module
from procedures.interrupt import Interrupted
from procedures.soak import PlantSoak, main, markdown


def _run(verdicts: dict[str, tuple[bool, str, float]], end_sim_s: dict[str, float] | None = None
         ) -> SimpleNamespace:
    """A campaign result with just what the soak reads: per test, (passed, reason, end x), and the sim
    time its verdict was taken at (default 10 s)."""
    ends = end_sim_s or {}
    results = [SimpleNamespace(test=SimpleNamespace(test_id=test_id), passed=passed, reason=reason,
                               truth_pose={"x": x, "y": 0.0, "heading": 0.0}, sim_s=ends.get(test_id, 10.0))
               for test_id, (passed, reason, x) in verdicts.items()]
    return SimpleNamespace(results=results, wall_s=12.34,
                           summary={"passed": sum(r.passed for r in results), "total": len(results)})


def test_the_soak_report_names_each_flaky_test_with_its_failures_and_counts_the_rest() -> None:
    soak = PlantSoak("kinematic")
    soak.add(_run({"T1/a": (True, "", 1.0), "T1/b": (False, "timeout; log: x.mcap", 2.0),
                   "T2/c": (True, "", 3.0)}))
    soak.add(_run({"T1/a": (False, "late; log: y.mcap", 1.0), "T1/b": (False, "timeout; log: z", 2.0),
                   "T2/c": (True, "", 3.5)}))
    soak.add(_run({"T1/a": (True, "", 1.0), "T1/b": (False, "timeout", 2.0), "T2/c": (True, "", 3.0)},
                  end_sim_s={"T1/a": 53.875}))
    s = soak.summary()
    assert (s["runs"], s["tests"], s["verdicts"], s["passed"]) == (3, 3, 9, 5)
    assert s["flaky"] == [{"test": "T1/a", "passed": 2, "of": 3, "failures": ["late"]}]
    assert s["always_failed"] == [{"test": "T1/b", "reason": "timeout"}]
    assert s["truth_pose_varies"] == ["T2/c"]
    assert s["end_tick_varies"] == [{"test": "T1/a", "end_sim_s": [10.0, 53.875]}]
    text = markdown([s], "make soak")
    assert "flaky verdicts (differ between runs): 1" in text and "flaky T1/a: passed 2 of 3" in text
    assert "verdict taken on another tick between runs: 1" in text
    assert "end tick varies: T1/a: verdict at sim 10.0, 53.875 s" in text


@pytest.mark.parametrize("argv", [["--kinematic", "0", "--physics", "0"], ["--kinematic", "-1"],
                                  ["--jobs", "0"]])
def test_a_soak_with_nothing_to_run_or_a_bad_count_exits_2(argv, capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert "must be" in capsys.readouterr().err


def test_an_interrupted_soak_exits_143_and_keeps_the_figures_of_the_campaigns_it_finished(
        tmp_path, capsys, monkeypatch) -> None:
    calls: list[str] = []

    def campaign(_matrix, out_dir, **_kw):
        calls.append(str(out_dir))
        if len(calls) == 2:  # SIGTERM during the second campaign: its stacks stopped, its report partial
            stopped = Interrupted(signal.SIGTERM)
            stopped.report = f"{out_dir}/report.json"
            raise stopped
        return _run({"T1/a": (True, "", 1.0)})

    monkeypatch.setattr(soak_module, "run_campaign", campaign)
    exits: list[int] = []
    try:
        code = main(["--kinematic", "3", "--physics", "0", "--out", str(tmp_path)], exit_now=exits.append)
    finally:
        allow_new_stacks()  # run_interruptible refused new stacks in this (the test's) process
    assert code == 143 and exits == [143] and len(calls) == 2
    assert "vstb soak: " in capsys.readouterr().err
    text = (tmp_path / "soak.md").read_text()
    assert "kinematic: 1 runs of 1 tests" in text and "verdicts: 1 passed of 1" in text
