"""What a Monte Carlo run or job leaves behind when it is cut short: nothing.

- an interrupted --replay (a signal's exception in the run, or while its stack's session opens) stops its
  stack, deletes its namespace and removes its stack folder;
- a run whose stacks `stop_live_stacks` stopped under it (an interrupted job on a remote cluster, whose
  worker lives on) starts no new stack: it ends as interrupted, not rerun, and nothing is kept;
- the stack folder of a SIGKILLed worker (`vstb-mc-stack-<plant>-<pid>-*`) is removed by `vstb clean`, by
  the sweep every command runs at its start, and by the job that lost the worker, once the pid is dead;
  a folder whose pid is alive is never touched.

Stacks here are real (kinematic plant, their own namespaces); the runs themselves are stand-ins, so each
test is one or two stack starts. Every process, namespace and folder made here is removed by pid, name or
path, also when a test fails. Nothing is timed: waits are generous bounds only.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import pytest

from gateway import stack as gateway_stack
from gateway.stack import wait_for
from procedures import cli as procedures_cli
from procedures.interrupt import Interrupted, stale_stack_dirs, sweep_at_start, sweep_stale
from procedures.matrix import DEFAULT_MATRIX, load_matrix
from procedures.montecarlo import runner, runs
from procedures.montecarlo.dispersions import load_dispersions
from procedures.montecarlo.runs import (
    ABANDONED_REASON,
    STACKS_STARTED,
    close_kept_stacks,
    execute_run,
    run_spec,
    select_tests,
    stack_dir_prefix,
    stop_live_stacks,
)
from wire.netns import NETNS_DIR, PrivateNamespace

PLANT = "kinematic"
BOUND_S = 120.0  # a bound on a wait, never a timing


def _needs_root() -> None:
    if os.geteuid() != 0:
        pytest.skip("needs root for the private network namespaces")


def _spec():
    return run_spec(select_tests(load_matrix(DEFAULT_MATRIX)), load_dispersions(), 0, 0, PLANT)


def _our_stack_dirs() -> set[Path]:
    return set(Path(tempfile.gettempdir()).glob(stack_dir_prefix(PLANT, os.getpid()) + "*"))


def _namespaces_of(pid: int) -> list[str]:
    with contextlib.suppress(OSError):
        return sorted(n for n in os.listdir(NETNS_DIR) if n.startswith(f"vstb-{pid}-"))
    return []


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False


def _dead_pid() -> int:
    """The pid of a process this test started and reaped (no process has it now)."""
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


@pytest.fixture(autouse=True)
def _nothing_kept() -> Iterator[None]:
    """Each test begins and ends with no stack kept by this process, and removes what it leaves."""
    close_kept_stacks()
    before = _our_stack_dirs()
    yield
    close_kept_stacks()
    for path in _our_stack_dirs() - before:
        shutil.rmtree(path, ignore_errors=True)


class _Result(SimpleNamespace):
    """What TestRunner.run hands back, as far as execute_run reads it."""

    def __init__(self, passed: bool, reason: str = "") -> None:
        super().__init__(passed=passed, reason=reason, truth_pose=None, sim_s=0.0, observation=None,
                         steer=None, log=None)


class _Seen:
    """What a stand-in run saw of its stack: pids, namespace, folder."""

    def __init__(self) -> None:
        self.pids: list[int] = []
        self.netns: list[str] = []
        self.dirs: list[Path] = []

    def take(self, stack) -> None:
        self.pids += list(stack.pids.values())
        self.netns.append(stack.netns)
        self.dirs.append(Path(stack.run_dir))

    def assert_gone(self) -> None:
        assert self.pids and self.netns and self.dirs, "the stand-in saw a started stack"
        assert not [p for p in self.pids if _alive(p)], "the stack's processes ended"
        assert not [n for n in self.netns if os.path.exists(os.path.join(NETNS_DIR, n))], self.netns
        assert not [d for d in self.dirs if d.exists()], self.dirs
        assert not runs._LIVE_STACKS and not runs._KEPT
        assert not [s for s in gateway_stack.live_stacks() if Path(s.run_dir) in self.dirs]


# ---- L4: an interrupted --replay -------------------------------------------------------------------


@pytest.mark.netns
@pytest.mark.parametrize("where", ["during the run", "while the session opens"])
def test_an_interrupted_replay_leaves_no_stack_namespace_or_folder(where: str, monkeypatch) -> None:
    """The signal's exception (procedures.interrupt raises Interrupted in the main thread) where a
    `vstb montecarlo --replay` spends its time: in the run, or opening the fresh stack's session."""
    _needs_root()
    seen = _Seen()

    class InterruptedRunner:
        def __init__(self, session) -> None:
            self.session = session

        def run(self, _test, _title):
            seen.take(self.session.stack)
            raise Interrupted(signal.SIGINT)

    def interrupted_open(stack, client_id):
        seen.take(stack)
        raise Interrupted(signal.SIGINT)

    if where == "during the run":
        monkeypatch.setattr(runs, "TestRunner", InterruptedRunner)
    else:
        monkeypatch.setattr(runs, "_open_ground_session", interrupted_open)
    with pytest.raises(Interrupted):
        execute_run(_spec(), reuse=False)  # what --replay runs (runner.run_task, reuse=False)
    seen.assert_gone()


# ---- S1: a run whose stacks were stopped under it -------------------------------------------------


@pytest.mark.netns
def test_a_run_whose_stack_stop_live_stacks_stopped_is_interrupted_and_starts_no_new_stack(
        monkeypatch) -> None:
    """An interrupted job calls stop_live_stacks on every worker while a run is on its stack; on a remote
    cluster the worker lives on. The run sees its stack die: it must not rerun on a new stack (which
    would be kept, outliving the job)."""
    _needs_root()
    seen = _Seen()
    running, calls = threading.Event(), []

    class WaitsForItsStackToDie:
        def __init__(self, session) -> None:
            self.session = session

        def run(self, _test, _title):
            calls.append(self.session.stack)
            if len(calls) > 1:  # a rerun (the old behaviour): its stack is the leak
                seen.take(self.session.stack)
                return _Result(True)
            seen.take(self.session.stack)
            running.set()
            assert wait_for(lambda: not self.session.alive(), BOUND_S)
            return _Result(False, "testbed silent: the gateway stopped the rover")

    monkeypatch.setattr(runs, "TestRunner", WaitsForItsStackToDie)
    started = STACKS_STARTED[0]
    records: list[dict] = []
    worker = threading.Thread(target=lambda: records.append(execute_run(_spec(), reuse=True, job="s1")))
    worker.start()
    try:
        assert running.wait(BOUND_S), "the run began on its stack"
        assert stop_live_stacks() == 1  # what client.run(stop_live_stacks, ...) does on the worker
    finally:
        worker.join(BOUND_S)
    assert not worker.is_alive() and records
    record = records[0]
    assert len(calls) == 1 and STACKS_STARTED[0] - started == 1, "no new stack for the abandoned run"
    assert record["reason"].startswith(ABANDONED_REASON), record["reason"]
    assert record["inconclusive"] and not record["passed"] and record["testbed_reruns"] == 0
    seen.assert_gone()


def test_a_run_of_a_job_whose_stacks_were_stopped_starts_no_stack(monkeypatch) -> None:
    """A task of the interrupted job that begins after stop_live_stacks (Dask had it queued on the worker
    before the cancel got there) starts nothing."""
    def no_stack(*_args, **_kwargs):
        raise AssertionError("a stack was started for a run of a stopped job")

    monkeypatch.setattr(runs, "nominal_stack", no_stack)
    stop_live_stacks("stopped-job")
    started = STACKS_STARTED[0]
    record = execute_run(_spec(), reuse=True, job="stopped-job")
    assert STACKS_STARTED[0] == started and record["stacks_started"] == 0
    assert record["reason"] == ABANDONED_REASON and record["inconclusive"] and record["testbed_reruns"] == 0


# ---- L5: a SIGKILLed worker's stack folder ------------------------------------------------------


@contextlib.contextmanager
def _stack_dirs_of(*pids: int) -> Iterator[dict[int, Path]]:
    """A stack folder named by each pid, as a worker makes them; removed afterwards if still there."""
    made = {pid: Path(tempfile.mkdtemp(prefix=stack_dir_prefix(PLANT, pid))) for pid in pids}
    for path in made.values():
        (path / "gateway-x.mcap").write_bytes(b"\x89MCAP0\r\n")
    try:
        yield made
    finally:
        for path in made.values():
            shutil.rmtree(path, ignore_errors=True)


@contextlib.contextmanager
def _live_child() -> Iterator[int]:
    """A process this test started, alive until the block ends (then ended by its pid)."""
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
    try:
        yield child.pid
    finally:
        child.kill()
        child.wait()


@pytest.mark.parametrize("sweeper", ["vstb clean", "the sweep at a command's start"])
def test_the_stale_sweep_removes_a_dead_workers_stack_folder_and_never_a_live_ones(
        sweeper: str, capsys) -> None:
    dead = _dead_pid()
    with _live_child() as live, _stack_dirs_of(dead, live, os.getpid()) as dirs:
        assert dirs[dead] in stale_stack_dirs()
        if sweeper == "vstb clean":
            assert procedures_cli.run_clean(argparse.Namespace()) == 0
            out = capsys.readouterr().out
            assert "stale stack folder(s)" in out
        else:
            sweep_at_start("montecarlo")
        assert not dirs[dead].exists(), "the dead worker's folder is removed"
        assert dirs[live].exists() and dirs[os.getpid()].exists(), "a folder whose pid is alive stays"


def test_a_sweep_for_some_pids_leaves_other_dead_pids_alone() -> None:
    dead, other = _dead_pid(), _dead_pid()
    with _stack_dirs_of(dead, other) as dirs:
        assert stale_stack_dirs({dead}) == [dirs[dead]]
        assert dirs[other] in stale_stack_dirs()


@pytest.mark.netns
def test_a_job_that_lost_a_local_worker_removes_its_namespace_and_folder(tmp_path: Path,
                                                                        monkeypatch) -> None:
    """A worker SIGKILLed mid-run (its nanny, the OOM killer) leaves its stack's namespace and folder,
    named by its pid; the job's run is retried on the restarted worker, and the job, once done, removes
    what the dead pid left."""
    _needs_root()
    marker = tmp_path / "killed-pid"

    def task(spec, job="", reuse=True):  # pickled by value: the worker runs this, not run_task
        from distributed import get_worker

        get_worker().log_event(runner.EVENT_TOPIC, {"job": job, "run_id": spec.run_id, "pid": os.getpid(),
                                                    "worker": get_worker().address})
        if not marker.exists():  # the first attempt: leave what a worker killed mid-run leaves, die
            marker.write_text(str(os.getpid()))
            tempfile.mkdtemp(prefix=runs.stack_dir_prefix(spec.plant, os.getpid()))
            PrivateNamespace().create()
            os.kill(os.getpid(), signal.SIGKILL)
        return {**runner._lost(spec, ""), "passed": True, "inconclusive": False, "reason": ""}

    monkeypatch.setattr(runner, "run_task", task)
    killed = None
    try:
        job = runner.run_job([_spec()], cluster="local", workers=1)
        killed = int(marker.read_text())
        assert job.records[0]["passed"] and job.retried == 1
        assert _namespaces_of(killed) == [], "the dead worker's namespace is deleted"
        assert not list(Path(tempfile.gettempdir()).glob(stack_dir_prefix(PLANT, killed) + "*")), \
            "the dead worker's stack folder is removed"
    finally:
        if killed is None and marker.exists():
            killed = int(marker.read_text())
        if killed is not None:
            for name in _namespaces_of(killed):
                subprocess.run(["ip", "netns", "del", name], check=False)
            for path in Path(tempfile.gettempdir()).glob(stack_dir_prefix(PLANT, killed) + "*"):
                shutil.rmtree(path, ignore_errors=True)


@pytest.mark.netns
def test_sweep_stale_for_pids_deletes_only_their_namespaces() -> None:
    _needs_root()
    dead, other = _dead_pid(), _dead_pid()
    spaces = [PrivateNamespace(f"vstb-{dead}-1"), PrivateNamespace(f"vstb-{other}-1")]
    try:
        for ns in spaces:
            ns.create()
        deleted, _removed, failed = sweep_stale({dead})
        # (another vstb command's start-up sweep on a shared machine may have deleted it first)
        assert set(deleted) <= {f"vstb-{dead}-1"} and not failed
        assert _namespaces_of(dead) == []
    finally:
        for ns in spaces:
            ns.delete()
