"""`vstb console [--zenoh PORT] [--client ID] [--rig NAME] [--auth FILE] [--campaign-out DIR]`: connect and
run the console."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from console.app import ConsoleApp
from console.commands import load_command_specs
from console.jobs import ConductorFactory
from procedures.api import Conductor
from procedures.campaign import run_campaign
from procedures.client import GroundClient
from wire.keys import DEFAULT_RIG
from wire.zenoh_auth import AuthFile, AuthFileError


def default_client_id() -> str:
    return f"console-{os.getpid()}"


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `vstb console [--zenoh PORT] [--client ID]`."""
    parser = subparsers.add_parser(
        "console",
        help="the test conductor's live console (F1 = panic stop)",
        description="Live console on a running gateway: telemetry, events, commands, authority, "
        "panic (F1), reset (F5, asks first), and the campaign.",
    )
    parser.add_argument(
        "--zenoh",
        type=int,
        default=7447,
        metavar="PORT",
        help="the gateway's zenoh port on 127.0.0.1 (default 7447)",
    )
    parser.add_argument(
        "--client", default=None, metavar="ID", help="client id for command authority (default console-PID)"
    )
    parser.add_argument("--rig", default=DEFAULT_RIG, metavar="NAME",
                        help=f"the rig's name in the zenoh keys (default {DEFAULT_RIG})")
    parser.add_argument("--auth", default=None, metavar="FILE",
                        help="the gateway's --auth file: sign in as --client (default: its first conductor)")
    parser.add_argument(
        "--campaign-out",
        type=Path,
        default=Path("runs") / "console-campaign",
        metavar="DIR",
        help="where a campaign started from the console writes its report",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace, exit_now: Callable[[int], None] = os._exit) -> int:
    """Connect to the gateway and run the console until the operator quits.

    Quitting while a job ran prints what stopping it did. A stopped job whose thread did not end in time
    may be inside zenoh's native code, where an ordinary interpreter exit aborts (status 134, as
    procedures.interrupt explains): then the process ends with `exit_now` (os._exit) once the link is
    closed."""
    options: dict[str, Any] = {"rig": args.rig}
    try:
        if args.auth is not None:
            auth = AuthFile.load(args.auth)
            options["credential"] = auth.user(args.client) if args.client else auth.first("conductor")
            args.client = options["credential"].user
    except AuthFileError as exc:
        print(f"vstb console: {exc}")
        return 2
    client_id = args.client or default_client_id()
    try:
        link = GroundClient(args.zenoh, client_id, **options)
    except Exception as exc:  # whatever zenoh raises, the operator gets one plain line and exit 1
        print(f"vstb console: cannot open a zenoh session to tcp/127.0.0.1:{args.zenoh}: {exc}")
        return 1
    try:
        app = ConsoleApp(
            link,
            load_command_specs(),
            endpoint=f"tcp/127.0.0.1:{args.zenoh}",
            campaign_runner=run_campaign,
            campaign_out=args.campaign_out,
            conductor_factory=conductor_factory(args.zenoh, client_id, **options),
        )
        app.run()
    finally:
        link.close()
    for note in app.quit_notes:
        print(f"vstb console: quit while a job ran: {note}", file=sys.stderr)
    if app.job_left_running():
        sys.stdout.flush()
        sys.stderr.flush()
        exit_now(0)
    return 0


def conductor_factory(zenoh_port: int, client_id: str, **client_options: Any) -> ConductorFactory:
    """Conductors for procedures run from the console: their own session, the console's client id
    (so they command with the console's authority, and do not take or release it themselves)."""

    def make() -> Conductor:
        return Conductor.connect(zenoh_port, client_id=client_id, take_authority=False, **client_options)

    return make
