"""`vstb review LOG.mcap [--json] [--plot DIR] [--export-can FILE] [--export-tlog FILE.tlog]`: summarise
one run's log (see logs/review.py), or export its raw CAN frames for the CAN tools, or its raw MAVLink
frames as a .tlog for the MAVLink tools (logs/export.py)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from logs.errors import LogError
from logs.export import CAN_LOG_FORMATS, export_can, export_tlog
from logs.paths import check_out_dir, check_out_file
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
    parser.add_argument(
        "--export-can", metavar="FILE",
        help="instead of the summary, write the raw CAN frames (rx and tx, log times) to FILE: "
        f"{', '.join(f'{ext} {name}' for ext, name in CAN_LOG_FORMATS.items())}, chosen by the extension",
    )
    parser.add_argument(
        "--export-tlog", metavar="FILE",
        help="instead of the summary, write the raw MAVLink frames of the IMU link to FILE (.tlog: MAVProxy, "
        "QGroundControl, pymavlink's mavutil.mavlink_connection)",
    )
    parser.add_argument(
        "--foxglove", metavar="FILE", nargs="?", const="",
        help="instead of the summary, write the log's Foxglove view (testbed time, the scene, one channel "
        "per DBC message, the DBC and URDF attached) to FILE, default LOG.foxglove.mcap; LOG may be a folder "
        "(a campaign's logs/): one view beside each log in it; open them with docs/foxglove-layout.json",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if sum(x is not None for x in (args.export_can, args.export_tlog, args.foxglove)) > 1:
        print("vstb review: error: give one of --export-can, --export-tlog and --foxglove", file=sys.stderr)
        return 2
    try:  # an output path that cannot be written is refused before the log is read
        if args.plot is not None:
            check_out_dir(args.plot, "--plot")
        for option, value in (("--export-can", args.export_can), ("--export-tlog", args.export_tlog),
                              ("--foxglove", args.foxglove)):
            if value:
                check_out_file(value, option)
    except LogError as exc:
        print(f"vstb review: error: {exc}", file=sys.stderr)
        return 2
    if args.foxglove is not None:
        return _foxglove(args.log, args.foxglove or None)
    if args.export_can:
        return _export(args.log, args.export_can)
    if args.export_tlog:
        return _export_tlog(args.log, args.export_tlog)
    try:
        report = review(args.log, plot_dir=args.plot)
    except ReviewError as exc:
        print(f"vstb review: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(format_text(report))
        for path in report.get("plots", []):
            print(f"plot           {path}")
    return 0


def _export(log: str, out: str) -> int:
    try:
        result = export_can(log, out)
    except LogError as exc:
        print(f"vstb review: error: {exc}", file=sys.stderr)
        return 2
    note = " (the log was cut short: frames of its complete chunks)" if result.truncated else ""
    print(f"exported {result.frames} CAN frames (rx {result.rx}, tx {result.tx}) to {result.path} "
          f"as {result.format}{note}")
    return 0


def _export_tlog(log: str, out: str) -> int:
    try:
        result = export_tlog(log, out)
    except LogError as exc:
        print(f"vstb review: error: {exc}", file=sys.stderr)
        return 2
    notes = []
    if result.malformed:
        notes.append(f"{result.malformed} malformed records skipped")
    if result.truncated:
        notes.append("the log was cut short: frames of its complete chunks")
    note = f" ({'; '.join(notes)})" if notes else ""
    print(f"exported {result.frames} MAVLink frames to {result.path} as a tlog{note}")
    return 0


def _foxglove(log: str, out: str | None) -> int:
    """One log, or every raw log under a folder (a campaign's `logs/`): each view beside its log."""
    from logs.foxglove_offline import SUFFIX, derive_foxglove  # the SDK loads only for this

    folder = Path(log)
    if folder.is_dir():
        if out:
            print("vstb review: error: --foxglove takes no FILE for a folder: each view goes beside its log",
                  file=sys.stderr)
            return 2
        logs = sorted(p for p in folder.rglob("*.mcap") if not p.name.endswith(SUFFIX))
        if not logs:
            print(f"vstb review: error: no .mcap logs under {folder}", file=sys.stderr)
            return 2
    else:
        logs = [folder]
    status = 0
    for path in logs:
        try:
            result = derive_foxglove(path, out)
        except LogError as exc:
            print(f"vstb review: error: {exc}", file=sys.stderr)
            status = 2
            continue
        note = " (the log was cut short: from its complete chunks)" if result.truncated else ""
        print(f"wrote {result.path}: {sum(result.messages.values())} messages on {len(result.messages)} "
              f"topics, {result.undecodable} undecodable CAN frames left out, attachments "
              f"{', '.join(result.attachments)}, {result.seconds:.1f} s{note}")
    return status
