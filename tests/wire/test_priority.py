"""wire.priority: a thread lowers its own priority, not its caller's, and what it starts inherits it."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from wire.priority import MAX_NICE, lower_thread_priority, thread_nice


def _in_thread(target):
    box: dict = {}

    def run() -> None:
        box["result"] = target()

    thread = threading.Thread(target=run)
    thread.start()
    thread.join()
    return box["result"]


def test_a_thread_lowers_its_own_priority_and_a_thread_it_starts_inherits_it() -> None:
    own = thread_nice()
    assert own is not None

    def lower_then_start() -> tuple:
        now = lower_thread_priority(3)
        return now, thread_nice(), _in_thread(thread_nice)

    assert _in_thread(lower_then_start) == (min(MAX_NICE, own + 3),) * 3
    assert thread_nice() == own  # the caller keeps its priority


def test_the_nice_value_stops_at_its_maximum() -> None:
    assert _in_thread(lambda: (lower_thread_priority(MAX_NICE + 5), thread_nice())) == (MAX_NICE, MAX_NICE)


def test_raising_a_priority_is_refused_with_the_reason() -> None:
    with pytest.raises(ValueError, match=r"by=-1.*only lowering"):
        lower_thread_priority(-1)


def test_a_thread_that_is_gone_has_no_nice_value() -> None:
    thread = threading.Thread(target=lambda: None)
    thread.start()
    thread.join()  # Python's part is done; the OS thread may still be exiting for a moment after it
    task = Path(f"/proc/self/task/{thread.native_id}")
    deadline = time.monotonic() + 10.0  # a bound, not a timing: the kernel reaps it within microseconds
    while task.exists() and time.monotonic() < deadline:
        time.sleep(0.001)
    assert thread_nice(thread.native_id) is None


def test_the_id_of_another_process_has_no_nice_value_here() -> None:
    """A thread id names a thread of this process only: another process's id (as an ended thread's id
    may become) has no answer, where getpriority() would give that process's value."""
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        assert thread_nice(other.pid) is None
    finally:
        other.kill()
        other.wait()
