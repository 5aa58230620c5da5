"""`vstb bench`'s output contract (the keys docs/benchmarks.md lists, the table), on its fast sections only.

No figure is judged here: speed belongs in the benchmark, not in a test.
"""

from __future__ import annotations

import json
import math
import sys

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
    assert "arc_to, bisection, per call" in table and "its MCAP writer alone" in table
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
    err = capsys.readouterr().err
    assert "--only warp: unknown section" in err and "montecarlo" in err and not (tmp_path / "j").exists()


def test_the_tick_path_splits_a_tick_on_the_wire_into_its_four_segments() -> None:
    """benchmarks.tickpath.split_ticks on a made-up wire: times in, segments out (no timing measured)."""
    import can

    from benchmarks.tickpath import SEGMENTS, split_ticks
    from wire.codec import GATEWAY_STATE, Codec

    codec = Codec()

    def status(t: float) -> tuple[float, can.Message]:
        return t, codec.encode("DRIVE_STATUS_LF", {"ANGLE": 0.0, "RATE": 0.0, "CURRENT": 0.0, "FAULT": 0})

    def sync(t: float, k: int) -> tuple[float, can.Message]:
        return t, codec.encode("SYNC", {"TICK": k, "IMU_COUNT": k, "SIM_TIME_MS": 125 * k})

    def command(t: float, k: int) -> tuple[float, can.Message]:
        return t, codec.encode("DRIVE_CMD_LF", {"RATE_CMD": 0.1, "ENABLE": 1, "TICK": k})

    def heartbeat(t: float, k: int, state: str) -> tuple[float, can.Message]:
        return t, codec.encode("GATEWAY_HEARTBEAT", {"TICK": k, "STATE": GATEWAY_STATE[state], "COUNTER": 0})

    wire = [status(0.000), sync(0.001, 0), command(0.003, 0), command(0.0035, 0),
            heartbeat(0.004, 0, "driving"),
            status(0.010), status(0.011), sync(0.012, 1),
            heartbeat(0.020, 1, "hold"), command(0.030, 1), heartbeat(0.031, 1, "driving"),
            status(0.040), sync(0.042, 2), command(0.050, 1)]  # a stale command of tick 1 is not tick 2's
    segments = split_ticks(wire, codec)
    assert set(segments) == set(SEGMENTS)
    expected = {"gateway_reaction": [0.002, 0.018], "command_burst": [0.001, 0.001],
                "emulator_step": [0.006, 0.009], "status_burst": [0.002, 0.002]}
    for name, values in expected.items():
        assert segments[name] == pytest.approx(values, abs=1e-9), name


def test_the_table_has_the_starved_load_and_the_tick_path_rows() -> None:
    gateway = {"offered_fps": 8000, "raw_transport_fps": 30000, "lost_frames": 0, "frames_sent": 80000,
               "tick_p50_ms": 1.0, "tick_p99_ms": 4.0, "tick_budget_ms": 125.0,
               "starved": {"busy_processes": 2, "frames_lost": 3, "frames_sent": 80000,
                           "tick_latency_p50_ms": 2.0, "tick_latency_p99_ms": 9.0,
                           "gateway_cpu_fraction": 0.3}}
    tick = {f"{name}_{q}_ms": 1.0 for name in ("gateway_reaction", "command_burst", "emulator_step",
                                                "status_burst", "sync_to_heartbeat", "tick_total")
            for q in ("p50", "p99")}
    tick.update(tick_total_p50_ms=4.0, tick_budget_ms=125.0)
    rows = table_rows({"gateway": gateway, "tick": tick})
    starved = next(r for r in rows if "busy-loop" in r[0])
    assert starved[1].startswith("3 of 80000") and starved[3] == "goal 0"
    path = next(r for r in rows if r[0].startswith("one lockstep tick"))
    assert path[1].startswith("4.00 ms") and path[3].startswith("0.032")


def test_the_loaded_runner_passes_the_exit_status_and_ends_its_busy_loops(capsys) -> None:
    """`make test-loaded`: the command's exit status comes back, and every busy loop it started is gone."""
    import os
    import re

    from benchmarks import loaded

    code = loaded.main(["-n", "2", "--", sys.executable, "-c", "import sys; sys.exit(3)"])
    out = capsys.readouterr().out
    assert code == 3
    pids = [int(p) for p in re.search(r"PIDs ([\d, ]+);", out).group(1).split(", ")]
    assert len(pids) == 2
    for pid in pids:
        assert not os.path.exists(f"/proc/{pid}"), f"busy loop {pid} still there (reaped by busy_load)"
    with pytest.raises(SystemExit) as exc:
        loaded.main(["-n", "2"])
    assert exc.value.code == 2 and "no command given" in capsys.readouterr().err


def test_the_efficiency_interval_is_students_t_and_the_goal_needs_its_lower_end() -> None:
    from benchmarks.montecarlo import mean_ci95
    from benchmarks.montecarlo import table_rows as mc_rows

    mean, lo, hi = mean_ci95([1.0, 2.0, 3.0, 4.0, 5.0])  # sd 1.5811, t(4) 2.776: half-width 1.963
    assert (mean, round(lo, 3), round(hi, 3)) == (3.0, 1.037, 4.963)
    assert mean_ci95([0.9]) is None
    base = {"load_average": [1.0, 1.0], "cpus": 2, "stacks_started": [1, 2], "runs": 24, "rounds": 5,
            "runs_per_hour_1": 4000.0, "runs_per_hour_2": 6600.0, "scaling_efficiency": 0.825,
            "scaling_efficiency_by_round": [0.85, 0.80, 0.82, 0.83, 0.82], "steady_scaling_efficiency": 0.9,
            "steady_run_wall_s": [0.9, 1.0], "dask_overhead_fraction": 0.01, "mean_run_wall_s": 0.9}
    wide = {**base, "scaling_efficiency_ci95": [0.80, 0.70, 0.90], "scaling_efficiency_met": False}
    tight = {**base, "scaling_efficiency_ci95": [0.824, 0.801, 0.847], "scaling_efficiency_met": True}
    assert "95 % interval 0.70-0.90: goal not shown" in mc_rows({"montecarlo": wide})[0][3]
    assert "95 % interval 0.80-0.85: goal met" in mc_rows({"montecarlo": tight})[0][3]
    assert "one round: no interval, no verdict" in mc_rows({"montecarlo": {**base, "rounds": 1}})[0][3]


def test_the_ceiling_row_says_what_two_workers_can_reach_with_the_cpus_one_keeps_busy() -> None:
    from benchmarks.montecarlo import table_rows as mc_rows

    m = {"load_average": [1.0, 1.0], "cpus": 2, "stacks_started": [1, 2], "runs": 24, "rounds": 5,
         "runs_per_hour_1": 4000.0, "runs_per_hour_2": 6080.0, "scaling_efficiency": 0.76,
         "scaling_efficiency_by_round": [0.7, 0.8], "scaling_efficiency_ci95": [0.75, 0.1, 1.4],
         "scaling_efficiency_met": False, "cpus_busy": [1.25, 1.9], "efficiency_ceiling": 0.8,
         "steady_scaling_efficiency": 0.8, "steady_run_wall_s": [0.9, 1.1], "dask_overhead_fraction": 0.01,
         "mean_run_wall_s": 0.9}
    row = next(r for r in mc_rows({"montecarlo": m}) if "ceiling" in r[0])
    assert row[1] == "1.25 of 2 CPUs busy with 1 worker, 1.90 with 2"
    assert row[3].startswith("0.8 (the most 2 workers reach here") and "measured 0.76 = 95% of it" in row[3]
