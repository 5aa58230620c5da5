"""`vstb`: one command, a subcommand per job.

Each module listed in SUBCOMMANDS has `register(subparsers)`, which adds its parser and
sets `func(args) -> int`. Keeping the list here, in one place, means `vstb --help` shows
exactly what exists. A process started for one subcommand (the emulator, the gateway)
imports only that subcommand's module, so it does not pay for the console's or the
benchmarks' imports at start-up.
"""

from __future__ import annotations

import argparse
import importlib
import sys

SUBCOMMANDS: dict[str, tuple[str, ...]] = {
    "wire.cli": ("loopback", "vcan"),
    "vstb_sim.cli": ("sim",),
    "gateway.cli": ("gateway",),
    "logs.cli": ("review",),
    "procedures.cli": ("campaign", "wear-study", "demo"),
    "procedures.montecarlo.cli": ("montecarlo",),
    "console.cli": ("console",),
    "benchmarks.cli": ("bench",),
}


def _modules_for(argv: list[str]) -> list[str]:
    """The subcommand modules to import: the one that owns argv's command, else all (for help)."""
    first = next((arg for arg in argv if not arg.startswith("-")), None)
    owners = [module for module, names in SUBCOMMANDS.items() if first in names]
    return owners or list(SUBCOMMANDS)


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vstb",
        description="VSTB hardware-in-the-loop gateway, emulator and test-conductor tools.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module_name in _modules_for(argv or []):
        importlib.import_module(module_name).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
