"""Run a command beside `vstb bench`'s busy-loop load: `python -m benchmarks.loaded [-n N] -- CMD ...`.

The suite claims to hold on a starved CPU (no timed tests, wall-clock waits generous). This checks it: N
CPU-bound processes (benchmarks.gateway.busy_load, the same load as the gateway's busy-loop figure) run for
as long as the command does, and are ended by their own PIDs when it exits, also on failure or Ctrl-C.
`make test-loaded` runs the whole suite this way. The exit status is the command's.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

from benchmarks.gateway import busy_load

LONGEST_S = 4 * 3600.0
"""The busy loops stop by themselves after this (wall s) even if this process is killed with -9."""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.loaded", description=__doc__.splitlines()[0])
    parser.add_argument("-n", "--processes", type=int, default=2, help="busy-loop processes (default 2)")
    parser.add_argument("command", nargs=argparse.REMAINDER, help="the command, after --")
    args = parser.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        parser.error("no command given (put it after --)")
    if args.processes < 0:
        parser.error(f"--processes must be >= 0, got {args.processes}")
    with busy_load(args.processes, LONGEST_S) as pids:
        print(f"benchmarks.loaded: {len(pids)} busy loops beside `{' '.join(command)}` "
              f"(PIDs {', '.join(map(str, pids))}; load average {os.getloadavg()[0]:.2f})", flush=True)
        code = subprocess.call(command)
        print(f"benchmarks.loaded: done, exit {code}, load average {os.getloadavg()[0]:.2f}", flush=True)
    return code


if __name__ == "__main__":
    sys.exit(main())
