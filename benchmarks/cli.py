"""`vstb bench`: measure the testbed and write the figures as JSON (machines) and Markdown (people).

    vstb bench --json out/bench.json --markdown out/bench.md          # everything (two whole campaigns)
    vstb bench --json out/bench.json --markdown out/bench.md --quick  # a small subset, a fast look

Each figure comes with its limit measured (or stated) in the same run; docs/benchmarks.md says what
each one means.
"""

from __future__ import annotations

import argparse
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "bench",
        help="measure campaign speed, gateway load, panic latency, arc math and MCAP writing",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--json", required=True, metavar="FILE", help="where to write the figures as JSON")
    p.add_argument("--markdown", required=True, metavar="FILE", help="where to write the Markdown table")
    p.add_argument("--quick", action="store_true",
                   help="a small subset: a few campaign tests, shorter loads, fewer samples")
    p.add_argument("--only", action="append", default=[], metavar="SECTION",
                   help="run only this section (campaign, gateway, montecarlo, ...); repeatable;"
                        " an unknown name prints the list (benchmarks.run.SECTIONS)")
    p.add_argument("--work-dir", default=None, metavar="DIR",
                   help="where runs and logs go (default: a folder next to the JSON file)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from benchmarks.run import SECTIONS, BenchError, run_benchmarks

    unknown = sorted(set(args.only) - set(SECTIONS))
    if unknown:
        print(f"vstb bench: error: --only {', '.join(unknown)}: unknown section; sections are "
              f"{', '.join(SECTIONS)}", file=sys.stderr)
        return 2
    try:
        run_benchmarks(args.json, args.markdown, quick=args.quick, only=args.only or None,
                       work_dir=args.work_dir)
    except BenchError as exc:
        print(f"vstb bench: error: {exc}", file=sys.stderr)
        return 1
    return 0
