"""The Monte Carlo report judged on the Wilson LOWER bound, its tables, junit and plots; the CLI's exit 2
for bad input before any run starts; the default test selection and the matrix's required rates."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from pathlib import Path
from types import SimpleNamespace

import pytest

from procedures.matrix import DEFAULT_MATRIX, MatrixError, load_matrix
from procedures.montecarlo.cli import load_matrix_with_rates
from procedures.montecarlo.report import build_report, short, to_markdown, write_reports
from procedures.montecarlo.runs import select_tests
from vstb.cli import main as vstb_main


def _record(run_id: int, scenario: str, terrain: str, passed: bool) -> dict:
    return {
        "run_id": run_id, "seed": 0, "test_id": f"{scenario}/x", "scenario_id": scenario, "terrain": terrain,
        "region": "front", "draw": {"terrain": terrain}, "goal_rover": [2.5, 0.1], "passed": passed,
        "reason": "" if passed else "points: expected within 3 deg; seen 4 deg",
        "truth_pose": {"x": 1.0, "y": 0.0, "heading": 0.0}, "pointing_error_rad": 0.01 if passed else 0.07,
        "position_error_m": 1.5, "steer_deg": 40.0, "steer_min_deg": 39.0, "wheel_deg": 100.0,
        "sim_s": 60.0, "wall_s": 10.0, "replay": f"vstb montecarlo --replay {run_id}", "log": None,
    }


def _report(required: dict[str, float | None]) -> dict:
    # T3.3: 49 of 50 (98 %, 95 % interval 89.5-99.6 %); T4.4: 20 of 20 (83.9-100 %)
    records = [_record(i, "T3.3", "sand" if i % 2 else "flat", i != 7) for i in range(50)]
    records += [_record(50 + i, "T4.4", "slope", True) for i in range(20)]
    return build_report(records, retried=1, wall_s=12.0, required=required,
                        meta={"plant": "kinematic", "seed": 0, "cluster": "local", "workers": 2})


def test_a_scenario_meets_its_rate_only_if_the_lower_bound_does() -> None:
    report = _report({"T3.3": 0.9, "T4.4": 0.9})
    rows = {row["id"]: row for row in report["by_scenario"]}
    assert rows["T3.3"]["rate"] == pytest.approx(0.98)
    assert rows["T3.3"]["ci95"][0] == pytest.approx(0.8950, abs=1e-3)
    assert rows["T3.3"]["meets"] is False  # 98 % observed, but the lower bound 89.5 % < 90 %
    assert rows["T4.4"]["ci95"][0] == pytest.approx(0.8389, abs=1e-3) and rows["T4.4"]["meets"] is False
    assert short(report)
    relaxed = _report({"T3.3": 0.85, "T4.4": 0.8})
    assert not short(relaxed)
    assert not short(_report({}))  # no required rate: nothing to fall short of
    assert report["summary"] == {"runs": 70, "passed": 69, "failed": 1, "inconclusive": 0, "retried": 1,
                                 "testbed_reruns": 0, "stacks_started": 0, "wall_s": 12.0, "sim_s": 4200.0}
    terrains = {row["id"]: (row["runs"], row["passed"]) for row in report["by_terrain"]}
    assert terrains == {"flat": (25, 25), "sand": (25, 24), "slope": (20, 20)}


def test_markdown_junit_and_plots_show_the_failures_with_their_replay(tmp_path: Path) -> None:
    report = _report({"T3.3": 0.9})
    md = to_markdown(report)
    assert "| T3.3 | 50 | 49 | 98.0 % | 89.5 % - 99.6 % | 90.0 % | **NO** |" in md
    assert "run 7 `T3.3/x` on sand" in md and "vstb montecarlo --replay 7" in md
    paths = write_reports(report, tmp_path)
    suite = ET.parse(paths["junit"]).getroot()
    assert suite.get("tests") == "70" and suite.get("failures") == "1"
    assert len(suite.findall(".//failure")) == 1
    assert json.loads(Path(paths["json"]).read_text())["summary"]["failed"] == 1
    for name in ("regions", "errors", "steer"):
        assert Path(paths[name]).stat().st_size > 10_000  # a drawn figure, not an empty canvas


def test_the_default_tests_are_the_geometric_arc_to_and_arc_until_to_ones() -> None:
    tests = select_tests(load_matrix(DEFAULT_MATRIX))
    ids = [t.test_id for t, _ in tests]
    assert all(t.command in ("ARC_TO", "ARC_UNTIL_TO") for t, _ in tests)
    assert not any(i.startswith(("T3.1/", "T3.2/", "T3.12/", "S6.")) for i in ids)  # faults, invalid, VO
    assert "T3.3/front-right" in ids and "T4.4/front-right" in ids


def test_required_rates_come_from_the_matrix(tmp_path: Path) -> None:
    text = DEFAULT_MATRIX.read_text().replace('terrain = "flat"', 'terrain = "flat"\nrequired_rate = 0.9', 1)
    text = text.replace('id = "T3.3"', 'id = "T3.3"\nrequired_rate = 0.97', 1)
    path = tmp_path / "m.toml"
    path.write_text(text)
    matrix, default, per_scenario = load_matrix_with_rates(path)
    assert default == 0.9 and per_scenario == {"T3.3": 0.97} and matrix.scenarios
    path.write_text(text.replace("required_rate = 0.9\n", "required_rate = 1.5\n", 1))
    with pytest.raises(MatrixError, match=r"m\.toml: \[matrix\] field required_rate"):
        load_matrix_with_rates(path)


@pytest.mark.parametrize(
    ("extra", "says"),
    [
        (["--dispersions", "BAD"], "field plant.slip"),
        (["--cluster", "udp://1.2.3.4:5"], "--cluster"),
        (["--replay", "12", "--runs", "10"], "--replay 12"),
        (["--required-rate", "1.2"], "--required-rate"),
        (["--runs", "0"], "--runs"),
    ],
)
def test_bad_input_exits_2_before_any_run(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                          extra: list[str], says: str) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[plant]\nslip = { uniform = [0.5, 0.1] }\n")
    extra = [str(bad) if e == "BAD" else e for e in extra]
    status = vstb_main(["montecarlo", "--out", str(tmp_path / "out"), "--no-plots", *extra])
    assert status == 2
    assert says in capsys.readouterr().err
    assert not (tmp_path / "out" / "montecarlo.json").exists()


@pytest.mark.parametrize(
    ("extra", "says"),
    [
        (["--workers", "-1"], "--workers -1: expected a number of worker processes >= 1"),
        (["--workers", "0"], "--workers 0: expected a number of worker processes >= 1"),
        (["--wait-workers", "-1"], "--wait-workers -1: expected a number of workers >= 0"),
        (["--matrix", "MATRIX"], "MATRIX: no [[scenario]] entries"),
        (["--out", "FILE"], "--out FILE: is a file, not a folder"),
        (["--out", "FILE/mc"], "--out FILE/mc: FILE is a file, not a folder"),
        (["--dispersions", "WEIGHTS"], "WEIGHTS: field terrain.kind: weights must be >= 0 with a positive, "),
        (["--dispersions", "SEED"], "SEED: field terrain.seed: an integer field's constant must be a whole "),
    ],
)
def test_bad_workers_matrix_out_or_dispersions_exit_2_naming_them_before_any_cluster(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
        extra: list[str], says: str) -> None:
    def no_cluster(*_args, **_kwargs):
        raise AssertionError("a cluster or a run was started for bad input")

    monkeypatch.setattr("procedures.montecarlo.cli.run_job", no_cluster)
    monkeypatch.setattr("procedures.montecarlo.cli.run_task", no_cluster)
    files = {"MATRIX": "scenario = 5\n", "FILE": "a file, not a folder\n",
             "WEIGHTS": '[terrain]\nkind = { choice = ["flat", "sand"], weights = [1e308, 1e308] }\n',
             "SEED": "[terrain]\nseed = 3.5\n"}
    for name, text in files.items():
        (tmp_path / name).write_text(text)

    def fill(text: str) -> str:  # each placeholder name -> its file under tmp_path
        for name in files:
            text = text.replace(name, str(tmp_path / name))
        return text

    out = tmp_path / "out"  # a later --out wins
    status = vstb_main(["montecarlo", "--runs", "1", "--no-plots", "--out", str(out), *map(fill, extra)])
    err = capsys.readouterr().err
    assert status == 2
    assert err.startswith(f"vstb montecarlo: error: {fill(says)}"), err
    assert err.count("\n") == 1 and not out.exists()


def test_montecarlo_reads_a_matrix_through_the_campaigns_own_check(tmp_path: Path) -> None:
    path = tmp_path / "m.toml"
    for text in ("scenario = 5\n", "matrix = 1\nscenario = []\n", "[[scenario]]\nrequired_rate = 0.9\n"):
        path.write_text(text)
        with pytest.raises(MatrixError) as campaign:
            load_matrix(path)
        with pytest.raises(MatrixError) as montecarlo:
            load_matrix_with_rates(path)
        assert str(montecarlo.value) == str(campaign.value)


def test_a_run_stopped_by_a_silent_emulator_is_run_once_more_on_a_new_stack_and_says_so(monkeypatch) -> None:
    from procedures.montecarlo import runs

    attempts: list[bool] = []
    dropped: list[str] = []

    def once(spec, reuse: bool, ticket) -> dict:
        attempts.append(reuse)
        silent = len(attempts) == 1 or spec.name == "always silent"
        reason = "outcome: expected completed; seen faulted (testbed silent)" if silent else ""
        return {"passed": not silent, "reason": reason, "wall_s": 1.0, "stack_died": False,
                "stacks_started": 1}

    monkeypatch.setattr(runs, "_execute_once", once)
    monkeypatch.setattr(runs, "_drop_kept", dropped.append)
    record = runs.execute_run(SimpleNamespace(name="spec", plant="kinematic"))  # type: ignore[arg-type]
    assert record["passed"] and record["testbed_reruns"] == 1
    assert "testbed silent" in record["rerun_because"]
    assert attempts == [True, True] and record["stacks_started"] == 2
    assert dropped == ["kinematic"]  # the stack that failed is not the one the rerun gets
    attempts.clear()
    record = runs.execute_run(SimpleNamespace(name="always silent", plant="kinematic"),  # type: ignore[arg-type]
                              reuse=False)
    assert not record["passed"] and attempts == [False, False]  # a second silence is the verdict
    assert record["inconclusive"]  # and it says nothing about the rover


def test_a_run_whose_stack_died_is_rerun_on_a_new_stack_and_counted(monkeypatch) -> None:
    from procedures.montecarlo import runs

    attempts: list[int] = []

    def once(spec, reuse: bool, ticket) -> dict:
        attempts.append(1)
        died = len(attempts) == 1  # the first attempt's stack died under it (a rover-looking reason)
        return {"passed": not died, "reason": "on_waydisc (truth): 0.8 m" if died else "", "wall_s": 1.0,
                "stack_died": died, "stacks_started": 1}

    monkeypatch.setattr(runs, "_execute_once", once)
    monkeypatch.setattr(runs, "_drop_kept", lambda plant: False)
    record = runs.execute_run(SimpleNamespace(name="spec", plant="kinematic"))  # type: ignore[arg-type]
    assert len(attempts) == 2 and record["passed"] and not record["inconclusive"]
    assert record["testbed_reruns"] == 1 and record["rerun_because"].startswith("the stack died: on_waydisc")
    assert record["stacks_started"] == 2


def test_inconclusive_runs_are_listed_but_left_out_of_the_rates() -> None:
    records = [_record(i, "T3.3", "flat", True) for i in range(9)]
    broken = _record(9, "T3.3", "flat", False)
    broken.update(reason="the stack did not come up (attempt 2): ...", inconclusive=True)
    report = build_report(records + [broken], retried=0, wall_s=1.0, required={"T3.3": 0.6}, meta={})
    row = report["by_scenario"][0]
    assert (row["runs"], row["passed"], row["inconclusive"], row["rate"]) == (9, 9, 1, 1.0)
    assert report["summary"]["failed"] == 0 and report["summary"]["inconclusive"] == 1
    assert "## Inconclusive runs (the testbed failed)" in to_markdown(report)


def test_a_failed_runs_reason_points_at_its_log_brought_back_not_at_the_workers_stack_log(
        tmp_path: Path) -> None:
    """The campaign's reason ends with `log: <the stack's MCAP>`: on a worker, a temporary folder that goes
    with the stack (and may be on another host). The report's line must name the file the client kept."""
    from procedures.montecarlo.cli import LOG_NOT_BROUGHT_BACK, _keep_log

    stack_log = "/tmp/vstb-mc-stack-kinematic-abc/gateway-1.mcap"
    kept = {"run_id": 7, "passed": False, "log": stack_log, "mcap": b"MCAP bytes",
            "reason": f"at_goal (truth): expected on the goal within 0.2 m; seen 0.3 m; log: {stack_log}"}
    _keep_log(kept, tmp_path)
    path = tmp_path / "logs" / "run-00007.mcap"
    assert kept["log"] == str(path) and path.read_bytes() == b"MCAP bytes" and "mcap" not in kept
    assert kept["reason"] == f"at_goal (truth): expected on the goal within 0.2 m; seen 0.3 m; log: {path}"

    lost = {"run_id": 8, "passed": False, "log": stack_log, "mcap": None, "reason": f"x; log: {stack_log}"}
    _keep_log(lost, tmp_path)
    assert lost["log"] is None and lost["reason"] == f"x; log: {LOG_NOT_BROUGHT_BACK}"

    passed = {"run_id": 9, "passed": True, "log": stack_log, "reason": ""}
    _keep_log(passed, tmp_path)
    assert passed["log"] is None and passed["reason"] == ""
