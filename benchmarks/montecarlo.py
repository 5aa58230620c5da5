"""`vstb bench` section `montecarlo`: runs per hour with 1 and 2 local Dask workers, the scaling
efficiency (rate with 2) / (2 x rate with 1), goal >= 0.8, pooled over ROUNDS pairs of jobs (each
round's own figure beside it, and the 95 % interval of their mean: the goal counts as met only when the
interval's lower end reaches it, as a scenario's rate in `vstb montecarlo`), and Dask's overhead per
run (scheduling plus result transfer: the 1-worker job's wall time not spent inside its runs) as a
fraction of the run time, goal <= 2 %. The same runs (the short T3.8 arcs, default dispersions,
kinematic plant) in both jobs.
The ceiling: a run needs its CPU whoever schedules it, so with the CPUs the 1-worker job keeps busy
(`/proc/stat` around each job) two workers reach at most cpus / (2 x that), whatever Dask does.
Each worker keeps one stack and resets it to each run's draw, so a job starts one stack per worker (the
first run on a worker carries that start). The steady efficiency leaves those first runs out: a run's
wall alone over its wall with two workers at once, what a long job converges to.

Then the CPU per control tick of one kept stack over the first runs of `make montecarlo`'s own plan
(`benchmarks.mctick`), against the budget that job's 5 minutes leave: every CPU busy for 300 s, shared
by its ticks (200 runs x the measured mean sim per run / the control tick). The job is CPU-bound here,
so this ratio is what stands between it and its 5 minutes.
"""

from __future__ import annotations

import math
import os
import statistics
import time
from pathlib import Path
from typing import Any

import psutil

from benchmarks.mctick import measure as measure_tick_cpu
from firmware_model.geometry import CONTROL_TICK_S
from procedures.matrix import DEFAULT_MATRIX, load_matrix
from procedures.montecarlo.cli import DEFAULT_RUNS
from procedures.montecarlo.dispersions import load_dispersions
from procedures.montecarlo.runner import run_job
from procedures.montecarlo.runs import plan_runs, select_tests

JOB_BUDGET_S = 300.0
"""The wall time the issue gives `make montecarlo`'s DEFAULT_RUNS runs on this machine (s)."""

BENCH_SCENARIO = "T3.8"
"""Short-sharp arcs near the origin: the shortest runs, so the bench measures the machinery, not driving."""


ROUNDS = 5
"""Rounds of the pair of jobs (1 worker, 2 workers), the jobs of a round in alternating order so a drift
falls on both. This VM's speed drifts by 10-25 % within minutes: one round's figure moved by up to 0.37
between rounds of one bench (2026-12-18), so a figure is given with the interval its rounds allow."""
EFFICIENCY_GOAL = 0.8
"""The issue's goal for the scaling efficiency (rate with 2 workers over twice the rate with 1)."""
T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262}
"""Student's t two-sided 95 % quantiles by degrees of freedom (any table of the t distribution)."""


def mean_ci95(values: list[float]) -> tuple[float, float, float] | None:
    """(mean, lower, upper): the mean of `values` with its 95 % Student t interval; None for fewer than
    two values (one round says nothing about the spread)."""
    n = len(values)
    if n < 2 or n - 1 not in T975:
        return None
    mean = statistics.fmean(values)
    half = T975[n - 1] * statistics.stdev(values) / math.sqrt(n)
    return mean, mean - half, mean + half


def bench_montecarlo(work: Path, *, quick: bool) -> dict[str, Any]:
    """Run the same job on 1 and on 2 local workers, ROUNDS times; rates, efficiency and overhead."""
    runs = 4 if quick else 24
    rounds = 1 if quick else ROUNDS
    tests = [t for t in select_tests(load_matrix(DEFAULT_MATRIX)) if t[0].scenario_id == BENCH_SCENARIO]
    specs = plan_runs(tests, load_dispersions(), runs, seed=1, plant="kinematic")
    load_before = os.getloadavg()[0]
    jobs: dict[int, list[Any]] = {1: [], 2: []}
    busy_s: dict[int, float] = {1: 0.0, 2: 0.0}
    elapsed_s: dict[int, float] = {1: 0.0, 2: 0.0}
    for r in range(rounds):
        for workers in ((1, 2) if r % 2 == 0 else (2, 1)):
            before, started = _machine_busy_s(), time.monotonic()
            jobs[workers].append(run_job(specs, cluster="local", workers=workers))
            elapsed_s[workers] += time.monotonic() - started
            busy_s[workers] += _machine_busy_s() - before
    tick = measure_tick_cpu(4 if quick else 12)
    one = [rec for job in jobs[1] for rec in job.records]
    two = [rec for job in jobs[2] for rec in job.records]
    wall_1, wall_2 = sum(job.wall_s for job in jobs[1]), sum(job.wall_s for job in jobs[2])
    inside_s = sum(float(r["wall_s"]) for r in one)
    cpus = os.cpu_count() or 1
    job_ticks = DEFAULT_RUNS * (tick["sim_s"] / tick["runs"]) / CONTROL_TICK_S
    budget_us = cpus * JOB_BUDGET_S / job_ticks * 1e6
    rate_1 = len(one) / wall_1 * 3600.0
    rate_2 = len(two) / wall_2 * 3600.0
    steady_1, steady_2 = _steady_run_wall_s(one), _steady_run_wall_s(two)
    by_round = [a.wall_s / (2.0 * b.wall_s) for a, b in zip(jobs[1], jobs[2], strict=True)]
    cpus_busy_1, cpus_busy_2 = busy_s[1] / elapsed_s[1], busy_s[2] / elapsed_s[2]
    interval = mean_ci95(by_round)
    return {
        "runs": runs,
        "rounds": rounds,
        "passed_1": sum(r["passed"] for r in jobs[1][0].records),
        "passed_2": sum(r["passed"] for r in jobs[2][0].records),
        "wall_1_s": wall_1 / rounds,
        "wall_2_s": wall_2 / rounds,
        "runs_per_hour_1": rate_1,
        "runs_per_hour_2": rate_2,
        "scaling_efficiency": rate_2 / (2.0 * rate_1),
        "scaling_efficiency_by_round": by_round,
        "scaling_efficiency_ci95": list(interval) if interval else None,
        "scaling_efficiency_met": interval[1] >= EFFICIENCY_GOAL if interval else None,
        "cpus_busy": [cpus_busy_1, cpus_busy_2],
        "efficiency_ceiling": min(1.0, cpus / (2.0 * cpus_busy_1)),
        "steady_run_wall_s": [steady_1, steady_2],
        "steady_scaling_efficiency": steady_1 / steady_2 if steady_1 and steady_2 else None,
        "dask_overhead_fraction": max(0.0, wall_1 - inside_s) / inside_s,
        "mean_run_wall_s": inside_s / len(one),
        "stacks_started": [sum(int(r.get("stacks_started") or 0) for r in job.records) for job in
                           (jobs[1][0], jobs[2][0])],
        "tick_runs": tick["runs"],
        "tick_cpu_us": tick["cpu_us_per_tick_total"],
        "tick_cpu_us_by_process": tick["cpu_us_per_tick"],
        "tick_budget_us": budget_us,
        "tick_over_budget": tick["cpu_us_per_tick_total"] / budget_us,
        "load_average": [load_before, os.getloadavg()[0]],
        "cpus": os.cpu_count(),
    }


def _machine_busy_s() -> float:
    """CPU seconds this machine has spent busy (every CPU, every process) since boot. Linux counts a
    guest's time in user and nice as well, so guest and guest_nice are not added again."""
    times = psutil.cpu_times()
    counted_twice = getattr(times, "guest", 0.0) + getattr(times, "guest_nice", 0.0)
    return sum(times) - times.idle - getattr(times, "iowait", 0.0) - counted_twice


def _steady_run_wall_s(records: list[dict[str, Any]]) -> float | None:
    """Mean wall of the runs that started no stack (s): a worker's pace once its stack is up."""
    walls = [float(r["wall_s"]) for r in records if not r.get("stacks_started")]
    return sum(walls) / len(walls) if walls else None


def table_rows(results: dict[str, Any]) -> list[tuple[str, str, str, str]]:
    """The section's rows for the bench table (figure, measured, limit, ratio)."""
    m = results.get("montecarlo")
    if not m:
        return []
    load = f"load {m['load_average'][0]:.1f}-{m['load_average'][1]:.1f} on {m['cpus']} CPUs"
    stacks = " / ".join(str(n) for n in m.get("stacks_started", []))
    steady = m.get("steady_scaling_efficiency")
    steady_walls = (" / ".join(f"{w:.2f} s" for w in m["steady_run_wall_s"]) + " per run, 1 / 2 workers"
                    if steady else "no run without a stack start")
    interval = m.get("scaling_efficiency_ci95")
    if interval:
        verdict = "met" if m.get("scaling_efficiency_met") else "not shown (its lower end is below)"
        spread = (f"; mean of rounds {interval[0]:.2f}, 95 % interval {interval[1]:.2f}-{interval[2]:.2f}: "
                  f"goal {verdict}")
    else:
        spread = "; one round: no interval, no verdict"
    rows = [
        (f"Monte Carlo runs per hour, 1 / 2 local Dask workers ({m['runs']} T3.8 runs, {stacks} stacks "
         f"a job, {m.get('rounds', 1)} rounds)",
         f"{m['runs_per_hour_1']:.0f} / {m['runs_per_hour_2']:.0f} ({load})",
         "2 x the 1-worker rate",
         f"{m['scaling_efficiency']:.3g} pooled (scaling efficiency, goal >= {EFFICIENCY_GOAL}; by round "
         f"{', '.join(f'{e:.2f}' for e in m.get('scaling_efficiency_by_round', []))}{spread})"),
    ]
    if "efficiency_ceiling" in m:
        (one, two), ceiling = m["cpus_busy"], m["efficiency_ceiling"]
        rows.append((
            "Monte Carlo: the ceiling this machine puts on the efficiency (CPUs busy during the jobs)",
            f"{one:.2f} of {m['cpus']} CPUs busy with 1 worker, {two:.2f} with 2",
            f"{m['cpus']} CPUs / (2 x the CPUs 1 worker keeps busy)",
            f"{ceiling:.3g} (the most 2 workers reach here, each run needing its CPU; measured "
            f"{m['scaling_efficiency']:.3g} = {m['scaling_efficiency'] / ceiling:.0%} of it)"))
    rows += [
        ("Monte Carlo: steady scaling efficiency (runs that started no stack)", steady_walls,
         "a run's wall alone", f"{steady:.3g}" if steady else "-"),
        ("Monte Carlo: Dask overhead per run (scheduling + result transfer)",
         f"{100 * m['dask_overhead_fraction']:.2f} % of {m['mean_run_wall_s']:.1f} s per run",
         "the run's own time", f"{m['dask_overhead_fraction']:.3g} (goal <= 0.02)"),
    ]
    if "tick_cpu_us" in m:
        parts = m["tick_cpu_us_by_process"]
        rows.append((
            f"Monte Carlo: CPU per control tick, one kept stack ({m['tick_runs']} runs of make montecarlo)",
            f"{m['tick_cpu_us'] / 1000:.2f} ms (gateway {parts.get('gateway', 0) / 1000:.2f}, emulator "
            f"{parts.get('emulator', 0) / 1000:.2f}, conductor {parts.get('conductor', 0) / 1000:.2f})",
            f"{m['tick_budget_us'] / 1000:.2f} ms: {DEFAULT_RUNS} runs in {JOB_BUDGET_S / 60:.0f} min on "
            f"{m['cpus']} CPUs, all busy",
            f"{m['tick_over_budget']:.3g} (goal <= 1; two stacks sharing 2 CPUs add ~30 %)"))
    return rows
