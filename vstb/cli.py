"""`vstb`: one command, a subcommand per job.

Each module listed in SUBCOMMANDS has `register(subparsers)`, which adds its parser and
sets `func(args) -> int`. Keeping the list here, in one place, means `vstb --help` shows
exactly what exists.
"""

from __future__ import annotations

import argparse
import importlib
import sys

SUBCOMMANDS: tuple[str, ...] = (
    "wire.cli",
    "vstb_sim.cli",
    "gateway.cli",
    "logs.cli",
    "procedures.cli",
    "procedures.console",
    "benchmarks.cli",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vstb",
        description="VSTB hardware-in-the-loop gateway, emulator and test-conductor tools.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module_name in SUBCOMMANDS:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name is None or not (module_name + ".").startswith(exc.name + "."):
                raise
            continue
        module.register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
