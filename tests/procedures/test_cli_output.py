"""What `vstb campaign` and `vstb demo` print: the progress (a terminal's bar, CI's lines) and the summary."""

from __future__ import annotations

import io
import re
from pathlib import Path

from procedures.cli import Progress, campaign_summary
from procedures.matrix import load_matrix
from procedures.results import CampaignResult, ProgressUpdate, TestResult

ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")


class FakeTerminal(io.StringIO):
    """A stream that says it is a terminal."""

    def isatty(self) -> bool:
        return True


def _results(out: Path, verdicts: list[bool]) -> list[TestResult]:
    tests = load_matrix().tests[: len(verdicts)]
    return [
        TestResult(test=t, scenario_title="title", passed=ok, reason="" if ok else f"{t.test_id} moved 0.3 m",
                   checks=[], observation=None, goal_site=None, log=str(out / "logs" / f"{n}.mcap"),
                   sim_s=2.5, wall_s=0.1)
        for n, (t, ok) in enumerate(zip(tests, verdicts, strict=True))
    ]


def _feed(progress: Progress, results: list[TestResult]) -> None:
    total = len(results)
    for done, r in enumerate(results, start=1):
        progress(ProgressUpdate(done - 1, total, r.test.test_id))
        progress(ProgressUpdate(done, total, r.test.test_id, r))


def test_not_on_a_terminal_one_line_per_finished_test(tmp_path: Path) -> None:
    stream = io.StringIO()
    results = _results(tmp_path, [True, False])
    _feed(Progress(stream), results)
    first, second = (r.test.test_id for r in results)
    assert stream.getvalue().splitlines() == [
        f"[1/2] PASS {first} (sim 2.5 s)",
        f"[2/2] FAIL {second} (sim 2.5 s): {second} moved 0.3 m",
    ]


def test_on_an_80_column_terminal_the_bar_fits_and_shows_counts_eta_and_failures(tmp_path: Path) -> None:
    stream = FakeTerminal()
    results = _results(tmp_path, [True, False, True])
    progress = Progress(stream, width=80)
    _feed(progress, results)
    progress.close()
    text = ANSI.sub("", stream.getvalue())
    lines = [line for line in re.split(r"[\r\n]", text) if line.strip()]
    assert lines, "nothing was drawn"
    assert max(len(line) for line in lines) <= 80, max(lines, key=len)
    failed = results[1].test.test_id
    assert f"  FAIL {failed}: {failed} moved 0.3 m" in lines
    last = [line for line in lines if "campaign" in line][-1]
    assert "3/3" in last and "failed 1" in last
    assert re.search(r"ETA (\d+:\d\d:\d\d|-:--:--)", last), last
    assert progress.failed == 1


def test_close_before_the_end_leaves_no_bar_running(tmp_path: Path) -> None:
    """A campaign that stops early (a bad matrix, an interrupt) ends the bar through close()."""
    stream = FakeTerminal()
    progress = Progress(stream, width=80)
    (result,) = _results(tmp_path, [True])
    progress(ProgressUpdate(0, 5, result.test.test_id))
    assert progress._bar is not None and progress._bar.live.is_started
    bar = progress._bar
    progress.close()
    assert progress._bar is None and not bar.live.is_started


def test_summary_gives_counts_failures_and_the_folders_not_every_file(tmp_path: Path) -> None:
    results = _results(tmp_path, [True, False, True])
    reports = {kind: str(tmp_path / name) for kind, name in
               (("json", "report.json"), ("markdown", "report.md"), ("junit", "junit.xml"))}
    campaign = CampaignResult(matrix=load_matrix(), plant="kinematic", seed=0, jobs=1, out_dir=tmp_path,
                              results=results, logs=[r.log for r in results], wall_s=3.0, sim_s=7.5,
                              reports=reports)
    lines = campaign_summary(campaign).splitlines()
    assert lines[0].endswith("2/3 passed, 1 failed (wall 3.0 s, sim 7.5 s)")
    failed = results[1].test.test_id
    assert f"  FAIL {failed}: {failed} moved 0.3 m" in lines
    assert f"  reports: {tmp_path}/ (report.json, report.md, junit.xml)" in lines
    assert f"  logs:    {tmp_path / 'logs'}/ (3 MCAP)" in lines
    assert not any(".mcap" in line for line in lines)
    assert len(lines) == 5


def test_summary_cuts_a_long_failure_reason_to_one_line(tmp_path: Path) -> None:
    (result,) = _results(tmp_path, [False])
    result.reason = "could not run the test: " + "x" * 300 + "\n--- stderr tail ---\nTraceback ..."
    campaign = CampaignResult(matrix=load_matrix(), plant="kinematic", seed=0, jobs=1, out_dir=tmp_path,
                              results=[result])
    (fail,) = [line for line in campaign_summary(campaign).splitlines() if "FAIL" in line]
    assert fail.startswith(f"  FAIL {result.test.test_id}: could not run the test: xxx")
    assert fail.endswith(" ... (report.md)") and "stderr" not in fail
    assert len(fail) == len(f"  FAIL {result.test.test_id}: ") + 160 + len(" ... (report.md)")


def test_the_wear_summary_is_the_table_and_its_folders_not_every_file(tmp_path: Path) -> None:
    from procedures.cli import wear_summary
    from procedures.wear import METHODS, MethodResult, WearStudyResult

    results = [MethodResult(method=m, terrain="flat", wheel_deg=100.0 + n, steer_deg=10.0, steer_raw_deg=11.0,
                            steer_cmd_deg=9.0, steer_min_deg=8.0, distance_m=2.0, sim_s=30.0, wall_s=2.0,
                            log=str(tmp_path / "logs" / f"{n}.mcap"), endings=[])
               for n, m in enumerate(METHODS)]
    names = ("wear.json", "wear.md", "tracks_precision_approach_flat.png")
    study = WearStudyResult(plant="kinematic", results=results, terrains=("flat",),
                            files={name: str(tmp_path / name) for name in names})
    lines = wear_summary(study).splitlines()
    assert lines[0] == "### Terrain flat (kinematic plant): Tables 1 and 2"
    assert sum(line.startswith("| ") and "100.0" in line for line in lines) == 1
    assert lines[-2:] == [f"  reports: {tmp_path}/ ({', '.join(names)})", f"  logs:    {tmp_path}/logs/"]
