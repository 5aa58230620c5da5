"""Thread priority: bookkeeping threads yield a busy CPU to the control tick.

On Linux a thread's nice value is its own (setpriority on its thread id) and a thread or process
inherits its creator's. Raising a nice value needs no privilege; lowering it back does, so a thread
that lowers its priority keeps it, and so does everything it starts.
"""

from __future__ import annotations

import os
import threading

MAX_NICE = 19


def thread_nice(native_id: int | None = None) -> int | None:
    """The nice value of a thread of this process (default: the calling thread); None where the OS
    does not say (not Linux, or the thread is gone). Read from /proc/self/task, not getpriority(): a
    thread id that ended may already name another process, which getpriority() would answer for."""
    tid = threading.get_native_id() if native_id is None else native_id
    try:
        with open(f"/proc/self/task/{tid}/stat", encoding="ascii") as stat:
            return int(stat.read().rsplit(")", 1)[1].split()[16])
    except (OSError, IndexError, ValueError):
        return None


def lower_thread_priority(by: int) -> int | None:
    """Raise the calling thread's nice value by `by` (capped at MAX_NICE); the nice value now, or None
    where the OS does not allow it (the thread then runs as before)."""
    if by < 0:
        raise ValueError(f"lower_thread_priority(by={by}): only lowering needs no privilege; give by >= 0")
    tid = threading.get_native_id()
    try:
        nice = min(MAX_NICE, os.getpriority(os.PRIO_PROCESS, tid) + by)
        os.setpriority(os.PRIO_PROCESS, tid, nice)
    except (OSError, AttributeError):
        return None
    return nice
