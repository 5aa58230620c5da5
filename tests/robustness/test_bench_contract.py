"""`vstb bench`'s output contract (the keys docs/benchmarks.md lists, the table), on its fast sections only.

No figure is judged here: speed belongs in the benchmark, not in a test.
"""

from __future__ import annotations

import json
import math

import pytest

from benchmarks import cli
from benchmarks.run import (
    ARC_TO_BISECTION,
    ARC_UNTIL_TO_BISECTION,
    BenchError,
    bench_arcs,
    per_call_us,
    run_benchmarks,
    table_rows,
)

REQUIRED = {
    "campaign": {"physics_wall_s", "physics_sim_s", "kinematic_wall_s", "bare_physics_rtf", "stack_rtf"},
    "gateway": {"offered_fps", "lost_frames", "tick_p50_ms", "tick_p99_ms", "raw_transport_fps"},
    "panic": {"p50_ms", "p99_ms"},
    "arcs": {"arc_to_us", "arc_until_to_us"},
    "mcap": {"recorder_msgs_s", "bare_msgs_s"},
}


def test_arcs_and_mcap_sections_write_the_required_keys_and_a_table(tmp_path) -> None:
    out_json, out_md = tmp_path / "bench.json", tmp_path / "bench.md"
    results = run_benchmarks(out_json, out_md, quick=True, only=["arcs", "mcap"], work_dir=tmp_path / "w")
    written = json.loads(out_json.read_text())
    assert written["meta"]["errors"] == {} and written["meta"]["quick"] is True
    assert set(written) == {"meta", "arcs", "mcap"}
    for section in ("arcs", "mcap"):
        assert REQUIRED[section] <= set(written[section])
        assert all(isinstance(written[section][k], int | float) and written[section][k] > 0
                   for k in REQUIRED[section])
    assert written["mcap"]["recorder_dropped"] == 0
    assert written["mcap"]["recorder_written"] == written["mcap"]["messages"]
    table = out_md.read_text()
    lines = table.splitlines()
    assert sum(line.startswith("| ") for line in lines) == 1 + len(table_rows(results))  # header + rows
    assert lines.count("|---|---|---|---|") == 1
    assert "arc_to, bisection, per call" in table and "bare mcap writer" in table
    assert "--quick" in table


def test_each_arc_case_takes_the_path_it_is_named_for() -> None:
    result = bench_arcs()
    cases = result["cases"]
    assert cases["arc_to"]["reason"] == "waydisc"
    assert cases["arc_to_bisection"]["reason"] == "pointing"
    assert 0.0 < cases["arc_until_to"]["fraction"] < 1.0
    assert 0.0 < cases["arc_until_to_bisection"]["fraction"] < 1.0
    assert cases["arc_to_bisection"]["args"] == ARC_TO_BISECTION
    assert cases["arc_until_to_bisection"]["args"] == ARC_UNTIL_TO_BISECTION


def test_per_call_time_counts_calls() -> None:
    calls = []
    us = per_call_us(lambda: calls.append(1), batch_s=0.001, repeats=3)
    assert math.isfinite(us) and us > 0 and len(calls) >= 4


def test_a_failing_section_is_named_and_the_others_still_run(tmp_path, monkeypatch) -> None:
    import benchmarks.run as run

    def broken() -> dict:
        raise BenchError("no arcs today")

    monkeypatch.setattr(run, "bench_arcs", broken)
    results = run_benchmarks(tmp_path / "b.json", tmp_path / "b.md", quick=True, only=["arcs", "mcap"],
                             work_dir=tmp_path / "w")
    assert results["meta"]["errors"] == {"arcs": "BenchError: no arcs today"} and "mcap" in results
    assert "| arcs | not measured: BenchError: no arcs today |" in (tmp_path / "b.md").read_text()
    with pytest.raises(BenchError, match="every section failed"):
        run_benchmarks(tmp_path / "c.json", tmp_path / "c.md", only=["arcs"], work_dir=tmp_path / "w2")


def test_the_cli_refuses_an_unknown_section(tmp_path, capsys) -> None:
    import argparse

    parser = argparse.ArgumentParser()
    cli.register(parser.add_subparsers())
    args = parser.parse_args(["bench", "--json", str(tmp_path / "j"), "--markdown", str(tmp_path / "m"),
                              "--only", "warp"])
    assert args.func(args) == 2
    assert "unknown section" in capsys.readouterr().out and not (tmp_path / "j").exists()
