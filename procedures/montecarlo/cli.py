"""`vstb montecarlo`: the ARC_TO / ARC_UNTIL_TO tests under dispersions, on Dask; reports with intervals.

Exit status: 0 every scenario with a required rate meets it (or none has one), 1 one falls short (its
Wilson lower bound is below the rate; with --replay: the run failed), 2 bad input (a dispersions file,
matrix or argument that cannot be used, or a cluster that cannot be reached).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from pathlib import Path
from typing import Any, TextIO

from logs.paths import check_out_dir
from procedures.errors import ProcedureArgumentError, ProcedureError
from procedures.interrupt import run_interruptible
from procedures.matrix import DEFAULT_MATRIX, Matrix, MatrixError, parse_matrix
from procedures.montecarlo.dispersions import DEFAULT_DISPERSIONS, load_dispersions
from procedures.montecarlo.report import build_report, short, write_reports
from procedures.montecarlo.runner import (
    ClusterError,
    JobInterrupted,
    check_cluster,
    check_workers,
    run_job,
    run_task,
)
from procedures.montecarlo.runs import plan_runs, run_spec, select_tests
from procedures.tomlfile import read_toml

BAR_WIDTH = 30
DEFAULT_RUNS = 200


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "montecarlo",
        help="Monte Carlo V&V of ARC_TO / ARC_UNTIL_TO across terrain and dispersions, on Dask",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--matrix", default=str(DEFAULT_MATRIX), metavar="M.toml",
                   help="tests (its ARC_TO / ARC_UNTIL_TO geometry tests); optional required_rate keys")
    p.add_argument("--dispersions", default=str(DEFAULT_DISPERSIONS), metavar="D.toml")
    p.add_argument("--runs", type=int, default=DEFAULT_RUNS, metavar="N")
    p.add_argument("--out", default="out/montecarlo", metavar="DIR")
    p.add_argument("--plant", choices=("kinematic", "physics"), default="kinematic")
    p.add_argument("--seed", type=int, default=0, metavar="S")
    p.add_argument("--cluster", default="local", metavar="local|tcp://HOST:PORT")
    p.add_argument("--workers", type=int, default=None, metavar="K",
                   help="local cluster: worker processes, K >= 1 (default one per core)")
    p.add_argument("--wait-workers", type=int, default=0, metavar="K",
                   help="a remote cluster: wait until K workers have joined before submitting")
    p.add_argument("--required-rate", type=float, default=None, metavar="R",
                   help="every scenario's required pass rate, 0..1 (overrides the matrix)")
    p.add_argument("--replay", type=int, default=None, metavar="RUN_ID", help="rerun that one run here")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.set_defaults(func=run)


def load_matrix_with_rates(path: str | Path) -> tuple[Matrix, float | None, dict[str, float]]:
    """The matrix, its [matrix] required_rate and each scenario's (keys the campaign's schema lacks)."""
    path = Path(path)
    data = read_toml(path, "matrix file", MatrixError)

    def rate(value: Any, where: str) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float) or not 0.0 <= value <= 1.0:
            raise MatrixError(
                f"{path}: {where} field required_rate: expected a rate in [0, 1], got {value!r}"
            )
        return float(value)

    # Take the rates out (parse_matrix refuses keys it does not know) touching only tables of the shape
    # the schema has; anything else is left for parse_matrix, the campaign's own check, to name.
    header = data.get("matrix")
    raw_default = header.pop("required_rate", None) if isinstance(header, dict) else None
    scenarios = data.get("scenario")
    raw_rates = [(raw.get("id"), raw.pop("required_rate")) for raw in scenarios
                 if isinstance(raw, dict) and "required_rate" in raw] if isinstance(scenarios, list) else []
    matrix = parse_matrix(data, path)
    default = rate(raw_default, "[matrix]") if raw_default is not None else None
    per_scenario = {str(sid): rate(value, f"scenario {sid}:") for sid, value in raw_rates}
    return matrix, default, per_scenario


class Progress:
    """Runs done, pass rate so far and the time left; a failed run prints a line at once."""

    def __init__(self, total: int, stream: TextIO | None = None) -> None:
        self.stream = stream if stream is not None else sys.stdout
        self.tty = self.stream.isatty()
        self.total = total
        self.passed = 0
        self.inconclusive = 0
        self.start = time.monotonic()

    def __call__(self, record: dict[str, Any], done: int, total: int) -> None:
        self.passed += bool(record["passed"])
        self.inconclusive += bool(record.get("inconclusive"))
        elapsed = time.monotonic() - self.start
        left_s = elapsed / done * (total - done) if done else 0.0
        eta = f"{int(left_s // 60)}m{int(left_s % 60):02d}s"
        judged = done - self.inconclusive
        rate = f"{100 * self.passed / judged:.1f} %" if judged else "-"
        state = f"{done}/{total} pass {rate} ETA {eta}"
        if not record["passed"]:
            head = "\n" if self.tty else ""
            verdict = "INCONCLUSIVE (the testbed failed)" if record.get("inconclusive") else "FAIL"
            self.stream.write(
                f"{head}{verdict} run {record['run_id']} {record['test_id']} "
                f"on {record['draw'].get('terrain')}: "
                f"{record['reason']}\n  replay: {record.get('replay', '')}\n"
            )
        if self.tty:
            bar = "#" * (BAR_WIDTH * done // max(total, 1))
            self.stream.write(f"\r[{bar.ljust(BAR_WIDTH, '.')}] {state}".ljust(100))
            if done == total:
                self.stream.write("\n")
        else:
            verdict = "PASS" if record["passed"] else (
                "INCONCLUSIVE" if record.get("inconclusive") else "FAIL")
            self.stream.write(f"[{state}] {verdict} run {record['run_id']} {record['test_id']}\n")
        self.stream.flush()


def replay_command(args: argparse.Namespace, run_id: int) -> str:
    """The exact command that reruns one run alone (same matrix, dispersions, seed, plant)."""
    out = Path(args.out).resolve() / f"replay-{run_id}"
    parts = ["vstb", "montecarlo", "--matrix", str(Path(args.matrix).resolve()),
             "--dispersions", str(Path(args.dispersions).resolve()), "--runs", str(args.runs),
             "--plant", args.plant, "--seed", str(args.seed), "--out", str(out), "--replay", str(run_id)]
    return shlex.join(parts)


LOG_NOT_BROUGHT_BACK = "not brought back (its worker's stack log is gone)"


def _keep_log(record: dict[str, Any], out_dir: Path) -> None:
    """A failed run's MCAP (brought back from its worker) into out_dir/logs; the record, and the `log:`
    its reason ends with (the worker's stack log, in a temporary folder gone with the stack, perhaps on
    another host), point at it."""
    data = record.pop("mcap", None)
    stack_log = record.get("log")
    if data:
        logs = out_dir / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        path = logs / f"run-{record['run_id']:05d}.mcap"
        path.write_bytes(data)
        record["log"] = str(path)
    else:
        record["log"] = None  # its worker's temporary folder is gone; a pass keeps no log
    if stack_log and record.get("reason"):
        record["reason"] = record["reason"].replace(f"log: {stack_log}",
                                                    f"log: {record['log'] or LOG_NOT_BROUGHT_BACK}")


def run(args: argparse.Namespace) -> int:
    """`vstb montecarlo`; SIGINT/SIGTERM stop every stack of the job and write a partial report marked
    `interrupted` (procedures.interrupt)."""
    return run_interruptible("montecarlo", lambda: _montecarlo(args))


def _montecarlo(args: argparse.Namespace) -> int:
    try:
        if args.required_rate is not None and not 0.0 <= args.required_rate <= 1.0:
            raise MatrixError(f"--required-rate {args.required_rate}: expected a rate in [0, 1]")
        if args.seed < 0:
            raise MatrixError(f"--seed {args.seed}: expected >= 0")
        check_cluster(args.cluster)
        check_workers(args.workers)
        if args.wait_workers < 0:
            raise ProcedureArgumentError(
                f"--wait-workers {args.wait_workers}: expected a number of workers >= 0")
        check_out_dir(args.out, "--out", ProcedureArgumentError)
        matrix, matrix_rate, scenario_rates = load_matrix_with_rates(args.matrix)
        dispersions = load_dispersions(args.dispersions)
        tests = select_tests(matrix)
        if args.replay is not None and not 0 <= args.replay < args.runs:
            raise MatrixError(f"--replay {args.replay}: no such run (runs are 0..{args.runs - 1})")
        specs = ([run_spec(tests, dispersions, args.replay, args.seed, args.plant)] if args.replay is not None
                 else plan_runs(tests, dispersions, args.runs, args.seed, args.plant))
    except (ProcedureError, ValueError) as exc:
        print(f"vstb montecarlo: error: {exc}", file=sys.stderr)
        return 2
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)

    def required(scenario_id: str) -> float | None:
        if args.required_rate is not None:
            return args.required_rate
        return scenario_rates.get(scenario_id, matrix_rate)

    meta = {
        "matrix": str(Path(args.matrix).resolve()), "dispersions": str(Path(args.dispersions).resolve()),
        "dispersions_name": dispersions.name, "plant": args.plant, "seed": args.seed,
        "cluster": "replay" if args.replay is not None else args.cluster,
        "load_average": list(os.getloadavg()),
    }
    progress = Progress(len(specs))
    partial = out_dir / "runs.jsonl"
    partial.write_text("")

    def on_record(record: dict[str, Any], done: int, total: int) -> None:
        record["replay"] = replay_command(args, record["run_id"])
        _keep_log(record, out_dir)
        with partial.open("a") as out:  # what is done so far, should the job be stopped
            out.write(json.dumps(record) + "\n")
        progress(record, done, total)

    if args.replay is not None:
        wall_start = time.monotonic()
        record = run_task(specs[0], reuse=False)  # a replay is the run alone, on a fresh stack
        on_record(record, 1, 1)
        retried, wall_s, meta["workers"] = 0, time.monotonic() - wall_start, 0
        records = [record]
    else:
        try:
            job = run_job(specs, cluster=args.cluster, workers=args.workers, progress=on_record,
                          wait_workers=args.wait_workers)
        except ClusterError as exc:
            print(f"vstb montecarlo: error: {exc}", file=sys.stderr)
            return 2
        except JobInterrupted as stop:
            meta["interrupted"] = stop.signal_name
            meta["planned_runs"] = len(specs)
            meta["workers"] = stop.job.workers
            partial_report = build_report(
                stop.job.records, retried=0, wall_s=stop.job.wall_s,
                required={s.id: required(s.id) for s in matrix.scenarios}, meta=meta,
            )
            stop.report = str(write_reports(partial_report, out_dir, plots=False)["json"])
            raise
        records, retried, wall_s, meta["workers"] = job.records, job.retried, job.wall_s, job.workers
    report = build_report(
        records, retried=retried, wall_s=wall_s, required={s.id: required(s.id) for s in matrix.scenarios},
        meta=meta,
    )
    paths = write_reports(report, out_dir, plots=not args.no_plots)
    s = report["summary"]
    if args.replay is not None:
        r = records[0]
        verdict = "PASS" if r["passed"] else "INCONCLUSIVE (the testbed failed)" if r.get("inconclusive") \
            else "FAIL"
        print(f"run {r['run_id']} {r['test_id']} on {r['draw']['terrain']}: {verdict} "
              f"truth pose {r['truth_pose']}" + (f": {r['reason']}" if not r["passed"] else ""))
        print(f"wrote {paths['json']}")
        return 0 if r["passed"] else 1
    print(f"{s['runs']} runs, {s['passed']} passed, {s['failed']} failed, "
          f"{s['inconclusive']} inconclusive, {s['retried']} retried, {s['stacks_started']} stacks started, "
          f"wall {s['wall_s']:.1f} s (load average {' '.join(f'{v:.2f}' for v in meta['load_average'])} "
          f"at the start, {' '.join(f'{v:.2f}' for v in os.getloadavg())} at the end)")
    for row in report["by_terrain"]:
        lo, hi = row["ci95"]
        print(f"  {row['id']:<10} {row['passed']:>4}/{row['runs']:<4} {100 * (row['rate'] or 0):5.1f} % "
              f"(95 % {100 * lo:.1f}-{100 * hi:.1f} %)")
    for row in report["by_scenario"]:
        if row["meets"] is False:
            print(f"  SHORT {row['id']}: lower bound {100 * row['ci95'][0]:.1f} % < required "
                  f"{100 * row['required_rate']:.1f} %")
    print(f"wrote {paths['markdown']}, {paths['json']}, {paths['junit']}")
    return 1 if short(report) else 0
