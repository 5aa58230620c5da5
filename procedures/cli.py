"""`vstb campaign`, `vstb wear-study` and `vstb demo`: the test conductor's commands.

Exit status: 0 when every test passed (and the wear study ran), 1 when a test failed or the wear
study could not run, 2 for a bad matrix or argument, 130 / 143 after SIGINT / SIGTERM (every stack
stopped, a partial report marked `interrupted`: procedures.interrupt). A progress bar on a terminal,
plain lines otherwise (CI logs). `vstb clean` deletes the namespaces and Monte Carlo stack folders that
dead vstb processes left.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import TextIO

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.progress import Progress as RichProgress
from rich.table import Column

from gateway.stack import StackError
from logs.paths import check_out_dir
from procedures.campaign import run_campaign
from procedures.errors import ProcedureArgumentError, ProcedureError
from procedures.interrupt import STACK_DIR_PREFIX, run_interruptible, sweep_stale
from procedures.matrix import DEFAULT_MATRIX, MatrixError
from procedures.report import TABLE_TITLES, report_dict, summary_line
from procedures.results import CampaignResult, ProgressUpdate
from procedures.wear import DEFAULT_TERRAINS, WearStudyResult, percent_table, run_wear_study, wear_table
from wire.transport import SPEC_HELP
from wire.zenoh_auth import AuthFileError


class Progress:
    """Campaign progress: a rich.progress bar on a terminal, one line per finished test otherwise.

    On a terminal the bar fits its width and shows done/total, the failures, the elapsed time and
    the ETA, with each failure printed above it as it happens; `close()` ends the bar (the campaign
    calls it, also when it stops early). Not on a terminal (CI logs, a pipe) each finished test
    prints `[done/total] PASS|FAIL ID (sim S s)[: reason]`, flushed. `width` fixes the terminal width
    (columns), else rich reads it from the terminal.
    """

    def __init__(self, stream: TextIO | None = None, width: int | None = None) -> None:
        self.stream = stream if stream is not None else sys.stdout
        self.tty = self.stream.isatty()
        self.failed = 0
        self._bar: RichProgress | None = None
        self._task: TaskID | None = None
        self._width = width

    def _start(self, total: int) -> tuple[RichProgress, TaskID]:
        if self._bar is None or self._task is None:
            console = Console(file=self.stream, width=self._width, force_terminal=True)
            fixed = Column(no_wrap=True)  # counts and times never shrink; the bar and test id share the rest
            self._bar = RichProgress(
                TextColumn("[bold]campaign", table_column=fixed),
                BarColumn(bar_width=None, table_column=Column(ratio=1, min_width=10)),
                MofNCompleteColumn(table_column=fixed),
                TextColumn("{task.fields[failed]}", table_column=fixed),
                TimeElapsedColumn(table_column=fixed),
                TextColumn("ETA", table_column=fixed),
                TimeRemainingColumn(table_column=fixed),
                TextColumn("{task.fields[current]}", markup=False,
                           table_column=Column(ratio=1, no_wrap=True, overflow="ellipsis")),
                console=console,
                expand=True,
            )
            self._task = self._bar.add_task("campaign", total=total, failed="failed 0", current="")
            self._bar.start()
        return self._bar, self._task

    def __call__(self, update: ProgressUpdate) -> None:
        result = update.result
        if result is not None and not result.passed:
            self.failed += 1
        if self.tty:
            bar, task = self._start(update.total)
            state = "" if result is None else ("PASS " if result.passed else "FAIL ")
            bar.update(task, completed=update.done, total=update.total, failed=f"failed {self.failed}",
                       current=f"{state}{update.test_id}")
            if result is not None and not result.passed:
                bar.console.print(f"  FAIL {update.test_id}: {result.reason}", markup=False, highlight=False)
            if update.done == update.total and result is not None:
                self.close()
            return
        if result is not None:
            verdict = "PASS" if result.passed else "FAIL"
            text = f"[{update.done}/{update.total}] {verdict} {update.test_id} (sim {result.sim_s:.1f} s)"
            if not result.passed:
                text += f": {result.reason}"
            self.stream.write(text + "\n")
            self.stream.flush()

    def close(self) -> None:
        """End the bar on a terminal (it stays on screen as drawn last); nothing otherwise."""
        if self._bar is not None:
            self._bar.stop()
            self._bar = None
            self._task = None


def _campaign(args: argparse.Namespace, out_dir: Path) -> CampaignResult:
    progress = Progress()
    try:
        return run_campaign(
            matrix_path=args.matrix,
            out_dir=out_dir,
            plant=args.plant,
            jobs=args.jobs,
            seed=args.seed,
            progress=progress,
            only=args.only,
            can=getattr(args, "can", None),
            auth=getattr(args, "auth", None),
        )
    finally:
        progress.close()


def _folder_of(paths: list[str]) -> str:
    """The one folder that holds every path (its common parent), with a trailing '/'; 'none' for none."""
    if not paths:
        return "none"
    return os.path.join(os.path.commonpath([os.path.dirname(os.path.abspath(p)) for p in paths]), "")


SUMMARY_REASON_CHARS = 160
"""A failure's reason in the summary: its first line, cut to this many characters (report.md has it all)."""


def _first_line(reason: str) -> str:
    line = reason.strip().splitlines()[0] if reason.strip() else ""
    more = len(line) > SUMMARY_REASON_CHARS or line != reason.strip()
    return line[:SUMMARY_REASON_CHARS] + (" ... (report.md)" if more else "")


def campaign_summary(result: CampaignResult) -> str:
    """A few readable lines: the counts (all and per table), each failure, where the reports and logs are."""
    report = report_dict(result)
    lines = [summary_line(report)]
    tables = report["summary"]["by_table"]
    lines.append("  " + ", ".join(f"{TABLE_TITLES.get(int(t), f'Table {t}')} {row['passed']}/{row['total']}"
                                  for t, row in sorted(tables.items(), key=lambda kv: int(kv[0]))))
    for r in result.results:
        if not r.passed:
            lines.append(f"  FAIL {r.test.test_id}: {_first_line(r.reason)}")
    if result.reports:
        names = ", ".join(Path(path).name for path in result.reports.values())
        lines.append(f"  reports: {_folder_of(list(result.reports.values()))} ({names})")
    lines.append(f"  logs:    {_folder_of(result.logs)} ({len(result.logs)} MCAP)")
    return "\n".join(lines)


def wear_summary(study: WearStudyResult) -> str:
    """The wear table (Tables 1 and 2) and the folder of the study's files and logs."""
    files = list(study.files.values())
    names = ", ".join(Path(path).name for path in files)
    folder = _folder_of(files)
    return f"{wear_table(study)}\n  reports: {folder} ({names})\n  logs:    {folder}logs/"


def run_campaign_command(args: argparse.Namespace) -> int:
    return run_interruptible("campaign", lambda: _campaign_command(args))


def _campaign_command(args: argparse.Namespace) -> int:
    try:
        result = _campaign(args, Path(args.out))
    except (MatrixError, ProcedureArgumentError, AuthFileError) as exc:
        print(f"vstb campaign: error: {exc}", file=sys.stderr)
        return 2
    print(campaign_summary(result))
    return 0 if result.passed else 1


def run_wear_command(args: argparse.Namespace) -> int:
    return run_interruptible("wear-study", lambda: _wear_command(args))


def _wear_command(args: argparse.Namespace) -> int:
    try:
        study = run_wear_study(
            out_dir=args.out,
            plant=args.plant,
            seed=args.seed,
            terrains=args.terrain,
            progress=print,
            jobs=args.jobs,
            auth=args.auth,
        )
    except (ProcedureArgumentError, AuthFileError) as exc:
        print(f"vstb wear-study: error: {exc}", file=sys.stderr)
        return 2
    except (ProcedureError, StackError) as exc:
        print(f"vstb wear-study: error: {exc}", file=sys.stderr)
        return 1
    print(wear_table(study))
    print(percent_table(study))
    for kind, path in study.files.items():
        print(f"  {kind}: {path}")
    return 0


def run_demo(args: argparse.Namespace) -> int:
    """The whole default campaign, then the wear study; both summaries; non-zero if anything failed."""
    return run_interruptible("demo", lambda: _demo(args))


def _demo(args: argparse.Namespace) -> int:
    out = Path(args.out)
    args.matrix, args.only = None, None
    try:
        # the wear study's folder too: it starts only after the whole campaign
        check_out_dir(out / "wear", "--out", ProcedureArgumentError)
        result = _campaign(args, out / "campaign")
    except (ProcedureArgumentError, AuthFileError) as exc:
        print(f"vstb demo: error: {exc}", file=sys.stderr)
        return 2
    wear_ok = True
    try:
        study = run_wear_study(
            out_dir=out / "wear", plant=args.plant, seed=args.seed, progress=print, jobs=args.jobs,
            auth=args.auth,
        )
    except (ProcedureError, StackError) as exc:
        print(f"vstb demo: wear study failed: {exc}", file=sys.stderr)
        wear_ok = False
    print()
    print("== V&V campaign ==")
    print(campaign_summary(result))
    if wear_ok:
        print()
        print("== Wear study (Tables 1 and 2) ==")
        print(wear_summary(study))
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


def _auth(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--auth",
        metavar="FILE",
        default=None,
        help="USER:PASSWORD:ROLE lines: every stack's zenoh router requires sign-in and applies "
        "the roles (README 'Authentication'); the conductor signs in as the first conductor",
    )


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
        help=f"the {SPEC_HELP}, for every stack the campaign starts "
        "(default: vcan0 if present, else a private namespace)",
    )
    _auth(campaign)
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
    _auth(wear)
    wear.set_defaults(func=run_wear_command)

    demo = subparsers.add_parser("demo", help="the whole default campaign, then the wear study")
    _common(demo, "out/demo")
    demo.add_argument("--jobs", type=_jobs, default=2, help="parallel campaign workers (default 2)")
    _auth(demo)
    demo.set_defaults(func=run_demo)

    clean = subparsers.add_parser(
        "clean",
        help="delete the vstb-<pid>-* network namespaces and Monte Carlo stack folders that dead vstb "
        "processes left behind",
        description="A campaign or Monte Carlo worker killed with SIGKILL cannot delete its namespace or "
        "its stack folder; this deletes every vstb-<pid>-<n> namespace and every "
        f"$TMPDIR/{STACK_DIR_PREFIX}<plant>-<pid>-* folder whose pid is no longer running (the campaign, "
        "wear-study, demo and montecarlo commands do the same when they start).",
    )
    clean.set_defaults(func=run_clean)


def run_clean(_args: argparse.Namespace) -> int:
    """`vstb clean`: 0 when everything stale was deleted (or there was nothing), 1 otherwise."""
    deleted, removed, failed = sweep_stale()
    names = f": {' '.join(deleted)}" if deleted else ""
    print(f"vstb clean: deleted {len(deleted)} stale namespace(s){names}")
    folders = f": {' '.join(removed)}" if removed else ""
    print(f"vstb clean: removed {len(removed)} stale stack folder(s){folders}")
    for line in failed:
        print(f"vstb clean: could not delete {line}", file=sys.stderr)
    return 1 if failed else 0
