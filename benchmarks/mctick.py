"""CPU per control tick of a Monte Carlo run, per process of its stack (a benchmark).

`make montecarlo` is CPU-bound on this machine: two workers on two cores, each with a stack of three
busy processes (gateway, emulator, the worker's conductor). Its wall time is therefore about
(runs x ticks per run x CPU per tick) / cores, and the CPU per tick is the figure to cut. This runs
the first RUNS runs of `make montecarlo`'s plan (default dispersions, seed 0, kinematic plant) one
after another on one kept stack in this process, as a Dask worker does, then reads each process's CPU
(user + system, from /proc, start-up included) and divides by the ticks run (sim time / control tick).

    python -m benchmarks.mctick [RUNS]      # JSON on stdout; needs root (the stack's namespace)
"""

from __future__ import annotations

import argparse
import json
import os
import time
from typing import Any

import psutil

from firmware_model.geometry import CONTROL_TICK_S
from procedures.matrix import DEFAULT_MATRIX, load_matrix
from procedures.montecarlo.dispersions import load_dispersions
from procedures.montecarlo.runs import close_kept_stacks, execute_run, plan_runs, select_tests


def _role(process: psutil.Process) -> str:
    cmdline = process.cmdline()
    if "gateway" in cmdline:
        return "gateway"
    if "sim" in cmdline:
        return "emulator"
    return process.name()


def measure(runs: int, seed: int = 0) -> dict[str, Any]:
    """Run `runs` runs on one kept stack; CPU per tick of each process, wall, sim and verdicts."""
    specs = plan_runs(select_tests(load_matrix(DEFAULT_MATRIX)), load_dispersions(), runs, seed=seed,
                      plant="kinematic")
    me = psutil.Process()
    load_before = os.getloadavg()[0]
    cpu_before = me.cpu_times()
    wall_start = time.monotonic()
    records = [execute_run(spec) for spec in specs]
    wall_s = time.monotonic() - wall_start
    cpu_s: dict[str, float] = {}
    for child in me.children(recursive=True):
        try:
            times = child.cpu_times()
            cpu_s[_role(child)] = cpu_s.get(_role(child), 0.0) + times.user + times.system
        except psutil.Error:  # ended meanwhile: its CPU is not counted
            continue
    cpu_after = me.cpu_times()
    cpu_s["conductor"] = (cpu_after.user - cpu_before.user) + (cpu_after.system - cpu_before.system)
    close_kept_stacks()
    sim_s = sum(float(r["sim_s"]) for r in records)
    ticks = round(sim_s / CONTROL_TICK_S)
    return {
        "runs": runs,
        "passed": sum(bool(r["passed"]) for r in records),
        "stacks_started": sum(int(r["stacks_started"]) for r in records),
        "wall_s": round(wall_s, 2),
        "sim_s": round(sim_s, 3),
        "real_time_factor": round(sim_s / wall_s, 2),
        "ticks": ticks,
        "cpu_s": {k: round(v, 2) for k, v in sorted(cpu_s.items())},
        "cpu_us_per_tick": {k: round(v / ticks * 1e6) for k, v in sorted(cpu_s.items())},
        "cpu_us_per_tick_total": round(sum(cpu_s.values()) / ticks * 1e6),
        "load_average": [round(load_before, 2), round(os.getloadavg()[0], 2)],
        "cpus": os.cpu_count(),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.mctick", description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="?", type=int, default=12, metavar="RUNS",
                        help="runs of make montecarlo's plan (default 12)")
    args = parser.parse_args(argv)
    if args.runs < 1:
        parser.error(f"RUNS must be at least 1, got {args.runs}")
    print(json.dumps(measure(args.runs), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
