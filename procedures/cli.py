"""`vstb campaign`, `vstb wear-study` and `vstb demo`: the test conductor's commands.

Exit status: 0 when every test passed (and the wear study ran), 1 when a test failed or the wear
study could not run, 2 for a bad matrix or argument. A progress bar on a terminal, plain lines
otherwise (CI logs).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TextIO

from gateway.stack import StackError
from procedures.campaign import run_campaign
from procedures.errors import ProcedureError
from procedures.matrix import DEFAULT_MATRIX, MatrixError
from procedures.report import report_dict, summary_line
from procedures.results import CampaignResult, ProgressUpdate
from procedures.wear import DEFAULT_TERRAINS, percent_table, run_wear_study, wear_table
from wire.zenoh_auth import AuthFileError

BAR_WIDTH = 30


class Progress:
    """Prints campaign progress: a redrawn bar on a TTY, one line per finished test otherwise."""

    def __init__(self, stream: TextIO | None = None) -> None:
        self.stream = stream if stream is not None else sys.stdout
        self.tty = self.stream.isatty()
        self.failed = 0

    def __call__(self, update: ProgressUpdate) -> None:
        result = update.result
        if result is not None and not result.passed:
            self.failed += 1
        if self.tty:
            filled = BAR_WIDTH * update.done // max(update.total, 1)
            bar = "#" * filled + "." * (BAR_WIDTH - filled)
            state = "running" if result is None else ("PASS" if result.passed else "FAIL")
            line = f"\r[{bar}] {update.done}/{update.total} failed {self.failed} {state} {update.test_id}"
            self.stream.write(line[:120].ljust(120))
            if result is not None and not result.passed:
                self.stream.write(f"\n  FAIL {update.test_id}: {result.reason}\n")
            if update.done == update.total and result is not None:
                self.stream.write("\n")
        elif result is not None:
            verdict = "PASS" if result.passed else "FAIL"
            text = f"[{update.done}/{update.total}] {verdict} {update.test_id} (sim {result.sim_s:.1f} s)"
            if not result.passed:
                text += f": {result.reason}"
            self.stream.write(text + "\n")
        self.stream.flush()


def _campaign(args: argparse.Namespace, out_dir: Path) -> CampaignResult:
    return run_campaign(
        matrix_path=args.matrix,
        out_dir=out_dir,
        plant=args.plant,
        jobs=args.jobs,
        seed=args.seed,
        progress=Progress(),
        only=args.only,
        can=getattr(args, "can", None),
        auth=getattr(args, "auth", None),
    )


def _print_campaign(result: CampaignResult) -> None:
    report = report_dict(result)
    print(summary_line(report))
    for kind, path in result.reports.items():
        print(f"  {kind}: {path}")
    print(f"  MCAP logs: {', '.join(result.logs) or 'none'}")


def run_campaign_command(args: argparse.Namespace) -> int:
    try:
        result = _campaign(args, Path(args.out))
    except (MatrixError, AuthFileError) as exc:
        print(f"vstb campaign: {exc}", file=sys.stderr)
        return 2
    _print_campaign(result)
    return 0 if result.passed else 1


def run_wear_command(args: argparse.Namespace) -> int:
    try:
        study = run_wear_study(
            out_dir=args.out,
            plant=args.plant,
            seed=args.seed,
            terrains=args.terrain,
            progress=print,
            jobs=args.jobs,
        )
    except (ProcedureError, StackError) as exc:
        print(f"vstb wear-study: {exc}", file=sys.stderr)
        return 1
    print(wear_table(study))
    print(percent_table(study))
    for kind, path in study.files.items():
        print(f"  {kind}: {path}")
    return 0


def run_demo(args: argparse.Namespace) -> int:
    """The whole default campaign, then the wear study; both summaries; non-zero if anything failed."""
    out = Path(args.out)
    args.matrix, args.only = None, None
    result = _campaign(args, out / "campaign")
    wear_ok = True
    try:
        study = run_wear_study(
            out_dir=out / "wear", plant=args.plant, seed=args.seed, progress=print, jobs=args.jobs
        )
    except (ProcedureError, StackError) as exc:
        print(f"vstb demo: wear study failed: {exc}", file=sys.stderr)
        wear_ok = False
    print()
    print("== V&V campaign ==")
    _print_campaign(result)
    for r in result.results:
        if not r.passed:
            print(f"  FAIL {r.test.test_id}: {r.reason}")
    if wear_ok:
        print()
        print("== Wear study (Tables 1 and 2) ==")
        print(wear_table(study))
        print(json.dumps({"wear": study.files}, indent=1))
    return 0 if result.passed and wear_ok else 1


def _common(parser: argparse.ArgumentParser, out_default: str) -> None:
    parser.add_argument("--out", default=out_default, help=f"output folder (default {out_default})")
    parser.add_argument(
        "--plant",
        choices=("physics", "kinematic"),
        default="physics",
        help="emulator plant (default physics)",
    )
    parser.add_argument("--seed", type=int, default=0, help="emulator seed (default 0)")


def _jobs(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"--jobs must be >= 1, got {value}")
    return value


def register(subparsers: argparse._SubParsersAction) -> None:
    campaign = subparsers.add_parser(
        "campaign",
        help="run the V&V test matrix (Tables 3 and 4) against the emulator",
        description="Start the emulator and the gateway, run every test of the matrix, and write "
        "report.json, report.md and junit.xml beside the MCAP logs.",
    )
    campaign.add_argument("--matrix", default=None, help=f"matrix TOML (default {DEFAULT_MATRIX})")
    _common(campaign, "out/campaign")
    campaign.add_argument("--jobs", type=_jobs, default=1, help="parallel workers, one stack each")
    campaign.add_argument(
        "--only",
        nargs="+",
        metavar="SCENARIO",
        help="scenario ids (T3.4) or single tests (T3.4/front) to run",
    )
    campaign.add_argument(
        "--can",
        metavar="SPEC",
        default=None,
        help="CAN bus spec for every stack, e.g. socketcan:can0 or socketcan:vcan0 "
        "(default: vcan0 if present, else a private namespace)",
    )
    campaign.add_argument(
        "--auth",
        metavar="FILE",
        default=None,
        help="USER:PASSWORD:ROLE lines: every stack's zenoh router requires sign-in and applies "
        "the roles (README 'Authentication'); the conductor signs in as the first conductor",
    )
    campaign.set_defaults(func=run_campaign_command)

    wear = subparsers.add_parser(
        "wear-study",
        help="the wear study of Tables 1 and 2 on the emulator",
        description="Run the precision approach and dogleg cases, measure wheel "
        "and steer rotation from the encoder frames in the logs.",
    )
    _common(wear, "out/wear")
    wear.add_argument("--jobs", type=_jobs, default=1, help="methods run at once, one stack each")
    wear.add_argument(
        "--terrain",
        nargs="+",
        default=list(DEFAULT_TERRAINS),
        metavar="TERRAIN",
        help="terrains to run Tables 1 and 2 on, each in turn: flat, sand, slope:DEG, marsyard, rocks "
        f"(default {' '.join(DEFAULT_TERRAINS)})",
    )
    wear.set_defaults(func=run_wear_command)

    demo = subparsers.add_parser("demo", help="the whole default campaign, then the wear study")
    _common(demo, "out/demo")
    demo.add_argument("--jobs", type=_jobs, default=2, help="parallel campaign workers (default 2)")
    demo.set_defaults(func=run_demo)
