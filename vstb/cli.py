"""`vstb`: one command, a subcommand per job.

Each module listed in SUBCOMMANDS has `register(subparsers)`, which adds its parser and
sets `func(args) -> int`. Keeping the list here, in one place, means `vstb --help` shows
exactly what exists. A process started for one subcommand (the emulator, the gateway)
imports only that subcommand's module, so it does not pay for the console's or the
benchmarks' imports at start-up.

Exit status, for every subcommand: 0 ok, 1 a failure (a test failed, the machine refused
something), 2 a usage error (a bad option or argument). A project error (VstbError) that a
subcommand lets through is printed as one line, `vstb COMMAND: error: ...`, and exits 1.
`vstb --version` prints the installed package's version.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import sys

from firmware_model.errors import VstbError
from vstb.lifeline import bind_to_parent

SUBCOMMANDS: dict[str, tuple[str, ...]] = {
    "wire.cli": ("loopback", "vcan"),
    "vstb_sim.cli": ("sim",),
    "gateway.cli": ("gateway",),
    "logs.cli": ("review",),
    "logs.foxglove_live": ("foxglove",),
    "procedures.cli": ("campaign", "wear-study", "demo", "clean"),
    "procedures.montecarlo.cli": ("montecarlo",),
    "console.cli": ("console",),
    "benchmarks.cli": ("bench",),
}


def _modules_for(argv: list[str]) -> list[str]:
    """The subcommand modules to import: the one that owns argv's command, else all (for help)."""
    first = next((arg for arg in argv if not arg.startswith("-")), None)
    owners = [module for module, names in SUBCOMMANDS.items() if first in names]
    return owners or list(SUBCOMMANDS)


def package_version() -> str:
    """The installed `vstb` distribution's version (pyproject.toml), or why there is none."""
    try:
        return importlib.metadata.version("vstb")
    except importlib.metadata.PackageNotFoundError:
        return "(not installed: run `make .venv/.installed-stamp`)"


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vstb",
        description="VSTB hardware-in-the-loop gateway, emulator and test-conductor tools.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {package_version()}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module_name in _modules_for(argv or []):
        importlib.import_module(module_name).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    bind_to_parent()  # a process a Stack started ends with that Stack's process (no orphans)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except VstbError as exc:  # a failure the subcommand did not report itself: one line, not a traceback
        print(f"vstb {args.command}: error: {exc}", file=sys.stderr, flush=True)
        return 1


if __name__ == "__main__":
    sys.exit(main())
