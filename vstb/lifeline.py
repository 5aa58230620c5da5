"""A child of `gateway.stack.Stack` ends when the process that started it ends: no orphans.

`bind_to_parent()` runs first thing in `vstb <command>` when PARENT_PID_ENV is set (Stack sets it):

- PR_SET_PDEATHSIG(SIGTERM): the kernel sends SIGTERM when the thread that forked us ends. Stack forks
  from one spawner thread that lives as long as its process, so that is the parent process's end,
  including SIGKILL.
- A watch thread as well, because pdeathsig follows a thread and is easy to lose (a launcher that
  forks from a short-lived thread, a wrapper in between): when our parent PID changes, the parent is
  gone; we send ourselves SIGTERM (the gateway and the emulator stop cleanly on it: stop setpoints,
  the MCAP closed), and if we are still alive GRACE_S later, we exit at once.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time

from gateway.stack import PARENT_PID_ENV

PR_SET_PDEATHSIG = 1
"""prctl(2) option (linux/prctl.h)."""
WATCH_INTERVAL_S = 0.25
"""How often the watch thread looks at the parent PID."""
GRACE_S = 5.0
"""Wall seconds a child has to stop cleanly after its parent died, before it exits at once."""
ORPHAN_EXIT_CODE = 3
"""Exit status when the grace ran out (the parent is gone: no one reads it, but it names the cause)."""


def _set_pdeathsig(sig: int) -> bool:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return int(libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0)) == 0
    except (OSError, AttributeError):  # not Linux: the watch thread alone does it
        return False


def _orphaned() -> None:
    """The parent is gone: stop as on SIGTERM, and for certain after GRACE_S."""
    print(f"vstb: parent process gone: stopping (pid {os.getpid()})", file=sys.stderr, flush=True)
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(GRACE_S)
    os.write(2, b"vstb: did not stop within the grace after the parent died: exiting now\n")
    os._exit(ORPHAN_EXIT_CODE)


def _watch(parent_pid: int) -> None:
    while os.getppid() == parent_pid:
        time.sleep(WATCH_INTERVAL_S)
    _orphaned()


def bind_to_parent(environ: dict[str, str] | None = None) -> int | None:
    """If PARENT_PID_ENV names our parent, tie our life to it (see the module doc); the parent PID,
    or None when the variable is absent or not a PID (then nothing is done)."""
    text = (os.environ if environ is None else environ).get(PARENT_PID_ENV, "")
    if not text.isdigit():
        return None
    parent_pid = int(text)
    _set_pdeathsig(signal.SIGTERM)
    watcher = threading.Thread(target=_watch, args=(parent_pid,), name="vstb-parent-watch", daemon=True)
    watcher.start()  # also covers a parent that died before prctl ran: the PIDs already differ
    return parent_pid
