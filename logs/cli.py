"""`vstb review LOG.mcap [--json] [--plot DIR]`: summarise one run's log (see logs/review.py)."""

from __future__ import annotations

import argparse
import json
import sys

from logs.review import ReviewError, format_text, review


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "review",
        help="summarise a run's MCAP log: commands, faults, wheel/steer rotation, frames, plots",
        description="Read an MCAP log (also one cut short by kill -9) and summarise the run.",
    )
    parser.add_argument("log", help="the run's .mcap file")
    parser.add_argument("--json", action="store_true", help="print the review as JSON")
    parser.add_argument("--plot", metavar="DIR", help="write tracks.png and heading_steer.png into DIR")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        report = review(args.log, plot_dir=args.plot)
    except ReviewError as exc:
        print(f"vstb review: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(format_text(report))
        for path in report.get("plots", []):
            print(f"plot           {path}")
    return 0
