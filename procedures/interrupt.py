"""SIGINT and SIGTERM for the conductor's long commands (campaign, wear-study, demo, and any later
one): stop every stack, delete the namespaces, write what was done as a partial report marked
`interrupted`, exit 130 (SIGINT) or 143 (SIGTERM) with one line and no traceback.

    def run_campaign_command(args):
        return run_interruptible("campaign", lambda: body(args))

Inside the body a signal raises `Interrupted` in the main thread (where Python runs handlers); the
runner that owns the results (run_campaign, run_wear_study) catches it, calls `stop_stacks()`, writes
its partial report, sets `Interrupted.report`, and re-raises. `run_interruptible` then prints the line
and ends the process with os._exit: the campaign's worker threads may still be inside zenoh's native
code, and an ordinary interpreter exit with such threads aborts ("FATAL: exception not rethrown",
status 134) — so once everything is stopped and written, nothing else is left to run.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import sys
import tempfile
import threading
from collections.abc import Callable, Collection, Iterator
from pathlib import Path

from gateway.stack import stop_all_stacks
from wire.netns import pid_alive, sweep_stale_namespaces

HANDLED = (signal.SIGINT, signal.SIGTERM)


class Interrupted(BaseException):  # noqa: N818 - like KeyboardInterrupt: an ending, not an error
    """A SIGINT or SIGTERM arrived; `report` is the partial report's path once one was written.

    A BaseException, as KeyboardInterrupt is, so that no `except Exception` in a test step takes it
    for a failed test and carries on.
    """

    def __init__(self, signum: int) -> None:
        self.signum = int(signum)
        self.report: str | None = None
        self.stacks_stopped_elsewhere = 0
        """Stacks stopped for this command in other processes (a Monte Carlo job's Dask workers)."""
        super().__init__(f"interrupted by {self.signal_name}")

    @property
    def signal_name(self) -> str:
        return signal.Signals(self.signum).name

    @property
    def exit_code(self) -> int:
        """128 + the signal number, as a shell reports a process a signal ended: 130, 143."""
        return 128 + self.signum


def as_interrupted(exc: BaseException) -> Interrupted:
    """An Interrupted for `exc` (a KeyboardInterrupt is a SIGINT)."""
    return exc if isinstance(exc, Interrupted) else Interrupted(signal.SIGINT)


@contextlib.contextmanager
def interruptible() -> Iterator[None]:
    """SIGINT/SIGTERM raise Interrupted in the main thread while the body runs. The first signal also
    ignores any further one, and that stays so after the body (the cleanup it starts must run to its
    end; `restore_signals` puts the old handlers back). Without a signal the old handlers come back."""
    if threading.current_thread() is not threading.main_thread():
        yield  # Python runs signal handlers in the main thread only; there they can be set
        return
    fired: list[int] = []

    def handler(signum: int, _frame: object) -> None:
        for sig in HANDLED:
            signal.signal(sig, signal.SIG_IGN)
        fired.append(signum)
        raise Interrupted(signum)

    previous = {sig: signal.signal(sig, handler) for sig in HANDLED}
    try:
        yield
    finally:
        if not fired:
            restore_signals(previous)


def restore_signals(previous: dict[int, object]) -> None:
    """Put back the handlers `previous` maps each signal to."""
    for sig, old in previous.items():
        signal.signal(sig, old)  # type: ignore[arg-type]


def stop_stacks(why: Interrupted) -> int:
    """Stop every stack this process started (and refuse new ones); how many were running."""
    return stop_all_stacks(f"vstb was {why}")


STACK_DIR_PREFIX = "vstb-mc-stack-"
"""A Monte Carlo worker's stack folder, in the temp folder, is `vstb-mc-stack-<plant>-<pid>-<random>`
(procedures.montecarlo.runs.stack_dir_prefix): the pid of the worker process that made it."""
_STACK_DIR = re.compile(rf"^{re.escape(STACK_DIR_PREFIX)}[a-z]+-(\d+)-[A-Za-z0-9_]+$")


def stale_stack_dirs(pids: Collection[int] | None = None) -> list[Path]:
    """The Monte Carlo stack folders whose worker is dead (of `pids` only, if given): a worker SIGKILLed
    by its nanny or the OOM killer could not remove its own. A folder whose pid is alive is never stale."""
    try:
        entries = sorted(Path(tempfile.gettempdir()).iterdir())
    except OSError:
        return []
    stale = []
    for path in entries:
        match = _STACK_DIR.match(path.name)
        if match is None or path.is_symlink() or not path.is_dir():
            continue
        pid = int(match.group(1))
        if pid != os.getpid() and (pids is None or pid in pids) and not pid_alive(pid):
            stale.append(path)
    return stale


def sweep_stale_stack_dirs(pids: Collection[int] | None = None) -> tuple[list[str], list[str]]:
    """Remove the stale stack folders (of `pids` only, if given); (removed, failed with the reason)."""
    removed, failed = [], []
    for path in stale_stack_dirs(pids):
        shutil.rmtree(path, ignore_errors=True)
        if path.exists():
            failed.append(f"{path}: still there after removing it")
        else:
            removed.append(str(path))
    return removed, failed


def sweep_stale(pids: Collection[int] | None = None) -> tuple[list[str], list[str], list[str]]:
    """Delete what dead vstb processes left behind (of `pids` only, if given: a job's dead workers):
    their `vstb-<pid>-<n>` namespaces and their Monte Carlo stack folders; (namespaces deleted,
    folders removed, failures with the reason). Only a pid that is no longer running counts."""
    deleted, failed = sweep_stale_namespaces(pids)
    removed, dir_failed = sweep_stale_stack_dirs(pids)
    failures = [f"namespace {line}" for line in failed] + [f"stack folder {line}" for line in dir_failed]
    return deleted, removed, failures


def sweep_at_start(command: str) -> None:
    """Delete the namespaces and Monte Carlo stack folders that dead vstb processes left behind (a
    SIGKILLed campaign or worker). Quietly: which ones there are depends on what else ran on the
    machine, and the command's own output must not (`vstb clean` lists them); only one that could not
    be deleted is named, on stderr."""
    _deleted, _removed, failed = sweep_stale()
    for line in failed:
        print(f"vstb {command}: could not delete stale {line}", file=sys.stderr)


def run_interruptible(
    command: str, body: Callable[[], int], exit_now: Callable[[int], None] = os._exit
) -> int:
    """Sweep stale namespaces and stack folders, run `body`; on SIGINT/SIGTERM stop every stack, print one
    line naming the signal and the partial report, and end the process with 130/143 (see the module doc)."""
    sweep_at_start(command)
    previous = {sig: signal.getsignal(sig) for sig in HANDLED}
    if threading.current_thread() is not threading.main_thread():
        return body()  # no handlers off the main thread: the caller's own signal handling applies
    try:
        with interruptible():
            return body()
    except (Interrupted, KeyboardInterrupt) as exc:
        for sig in HANDLED:  # a KeyboardInterrupt came without our handler: ignore further ones too
            signal.signal(sig, signal.SIG_IGN)
        interrupted = as_interrupted(exc)
        stopped = stop_stacks(interrupted)  # a second time is harmless: the runner may not have got there
        stopped += interrupted.stacks_stopped_elsewhere
        report = f"partial report: {interrupted.report}" if interrupted.report else "no report was written"
        print(f"vstb {command}: {interrupted}: {stopped} stack(s) stopped; {report}", file=sys.stderr)
        sys.stdout.flush()
        sys.stderr.flush()
        exit_now(interrupted.exit_code)
        restore_signals(previous)  # exit_now returned (a test): this process goes on
        return interrupted.exit_code
