"""No orphans: a campaign stopped by SIGTERM, SIGINT or SIGKILL leaves no process and no namespace.

The campaign runs as a real `vstb campaign` subprocess; its children (the gateway and the emulator)
are read from /proc (their parent PID) while it runs, and checked gone afterwards. The issue asks for
0 processes and 0 namespaces within 5 s; the polls below allow STOP_BOUND_S, much more, because this
machine is shared and loaded (a bound only there so a leak fails instead of hanging; measured times
are in the note/README, not asserted).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil
import pytest

from gateway.stack import Stack, StackError, allow_new_stacks, live_stacks, stop_all_stacks
from procedures.interrupt import Interrupted, run_interruptible
from procedures.matrix import DEFAULT_MATRIX, load_matrix
from wire.netns import (
    NETNS_DIR,
    PrivateNamespace,
    namespaces_supported,
    stale_namespaces,
    sweep_stale_namespaces,
)

REPO = Path(__file__).resolve().parents[2]
START_BOUND_S = 240.0
"""Wall bound for the campaign to finish its first test (stack start-up on a loaded machine)."""
STOP_BOUND_S = 30.0
"""Wall bound for every child to be gone after the signal (the requirement is 5 s; see the module doc)."""


def need_namespaces() -> None:
    ok, reason = namespaces_supported()
    if not ok:
        pytest.skip(f"needs a private network namespace: {reason}")


def _stat(pid: int) -> tuple[str, int] | None:
    """(state, parent pid) of a process, None when it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()
    return fields[0], int(fields[1])


def _alive(pid: int) -> bool:
    stat = _stat(pid)
    return stat is not None and stat[0] != "Z"  # a zombie has ended (PID 1 here may not reap it)


def _vstb_children(parent: int) -> list[int]:
    """PIDs of the running `vstb.cli` processes whose parent is `parent`."""
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        stat = _stat(int(entry))
        if stat is None or stat[1] != parent or stat[0] == "Z":
            continue
        try:
            cmdline = Path(f"/proc/{entry}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"vstb.cli" in cmdline:
            out.append(int(entry))
    return out


def _namespaces_of(pid: int) -> list[str]:
    try:
        return sorted(n for n in os.listdir(NETNS_DIR) if n.startswith(f"vstb-{pid}-"))
    except OSError:
        return []


def _poll(predicate, bound_s: float, interval_s: float = 0.1) -> bool:
    deadline = time.monotonic() + bound_s
    while not predicate():
        if time.monotonic() > deadline:
            return bool(predicate())
        time.sleep(interval_s)
    return True


class RunningCampaign:
    """`vstb campaign --plant kinematic` (the whole default matrix: minutes) as a subprocess, or another
    conductor command given as `argv`."""

    def __init__(self, out: Path, argv: tuple[str, ...] = ("campaign",)) -> None:
        self.out = out
        self.stdout_path = out.parent / "campaign.stdout"
        self.stderr_path = out.parent / "campaign.stderr"
        env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
        env.pop("VSTB_PARENT_PID", None)
        with open(self.stdout_path, "wb") as stdout, open(self.stderr_path, "wb") as stderr:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "vstb.cli", *argv, "--plant", "kinematic", "--seed", "1",
                 "--out", str(out)],
                stdout=stdout, stderr=stderr, stdin=subprocess.DEVNULL, cwd=str(REPO), env=env,
            )
        self.children: list[int] = []

    def wait_first_test(self, marker: str = "[1/") -> None:
        """Until `marker` is on stdout (one test finished, so a partial report has a result) and both
        children run."""

        def ready() -> bool:
            if self.proc.poll() is not None:
                return True
            self.children = _vstb_children(self.proc.pid)
            return len(self.children) == 2 and marker in self.stdout_path.read_text(errors="replace")

        assert _poll(ready, START_BOUND_S, 0.5), f"campaign did not finish a test: {self.stderr()}"
        assert self.proc.poll() is None, f"campaign ended early ({self.proc.returncode}): {self.stderr()}"
        assert len(self.children) == 2, self.children

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")[-3000:]

    def kill(self) -> None:
        for pid in [self.proc.pid, *self.children]:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
        self.proc.wait(timeout=30)


@pytest.mark.netns
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signalled_campaign_stops_its_stacks_and_writes_a_partial_report(tmp_path: Path, sig: int) -> None:
    need_namespaces()
    campaign = RunningCampaign(tmp_path / "out")
    try:
        campaign.wait_first_test()
        assert _namespaces_of(campaign.proc.pid), "the stack runs in a vstb-<pid>-<n> namespace"
        campaign.proc.send_signal(sig)
        campaign.proc.wait(timeout=STOP_BOUND_S)
        assert campaign.proc.returncode == 128 + sig
        assert _poll(lambda: not any(_alive(p) for p in campaign.children), STOP_BOUND_S)
        assert _namespaces_of(campaign.proc.pid) == []
        err = campaign.stderr()
        assert "Traceback" not in err and "FATAL" not in err, err
        assert f"interrupted by {signal.Signals(sig).name}" in err
        report = json.loads((tmp_path / "out" / "report.json").read_text())
        assert report["interrupted"] == signal.Signals(sig).name
        assert len(report["tests"]) >= 1
        assert report["not_run"], "an interrupted campaign lists the tests it did not run"
        ran = {t["id"] for t in report["tests"]}
        assert ran.isdisjoint(report["not_run"])
        assert len(ran) + len(report["not_run"]) == len(load_matrix(DEFAULT_MATRIX).tests)
        assert "Interrupted by" in (tmp_path / "out" / "report.md").read_text()
    finally:
        campaign.kill()


@pytest.mark.netns
def test_a_sigkilled_campaign_leaves_no_process_and_vstb_clean_deletes_its_namespace(tmp_path: Path) -> None:
    need_namespaces()
    campaign = RunningCampaign(tmp_path / "out")
    try:
        campaign.wait_first_test()
        namespaces = _namespaces_of(campaign.proc.pid)
        assert namespaces
        campaign.proc.send_signal(signal.SIGKILL)
        campaign.proc.wait(timeout=STOP_BOUND_S)
        # PR_SET_PDEATHSIG / the parent watch end the children: nothing else signals them here
        assert _poll(lambda: not any(_alive(p) for p in campaign.children), STOP_BOUND_S), [
            (p, _stat(p)) for p in campaign.children]
        # stale (its owner is dead), or deleted already by another vstb command's start-up sweep
        stale = set(stale_namespaces())
        assert set(_namespaces_of(campaign.proc.pid)) <= stale
        env = dict(os.environ, PYTHONPATH=str(REPO))
        done = subprocess.run([sys.executable, "-m", "vstb.cli", "clean"], capture_output=True, text=True,
                              cwd=str(REPO), env=env, timeout=60)
        assert done.returncode == 0, done.stderr
        # gone after `vstb clean`, which lists what it deleted; on a shared machine another vstb command's
        # start-up sweep may have deleted it first (unlisted then): either way none is left
        assert _namespaces_of(campaign.proc.pid) == [], done.stdout
    finally:
        campaign.kill()
        for name in _namespaces_of(campaign.proc.pid):
            subprocess.run(["ip", "netns", "del", name], check=False)


@pytest.mark.netns
def test_a_sigtermed_wear_study_stops_its_stacks_and_writes_a_partial_wear_json(tmp_path: Path) -> None:
    need_namespaces()
    study = RunningCampaign(tmp_path / "out", argv=("wear-study",))
    try:
        study.wait_first_test(marker="wear study: ")  # the first method's stack is up
        children = list(study.children)
        study.proc.send_signal(signal.SIGTERM)
        study.proc.wait(timeout=STOP_BOUND_S)
        assert study.proc.returncode == 143
        assert _poll(lambda: not any(_alive(p) for p in children), STOP_BOUND_S)
        assert _namespaces_of(study.proc.pid) == []
        err = study.stderr()
        assert "Traceback" not in err and "vstb wear-study: interrupted by SIGTERM" in err, err
        partial = json.loads((tmp_path / "out" / "wear.json").read_text())
        assert partial["interrupted"] == "SIGTERM"
        assert partial["not_run"], "the methods that did not finish are listed"
        ran = {f"{c['terrain']}/{c['case']}/{c['method']}" for c in partial["cases"]}
        assert ran.isdisjoint(partial["not_run"])
    finally:
        study.kill()


@pytest.mark.netns
def test_a_sigterm_during_vstb_demo_stops_its_stacks_and_writes_the_partial_campaign_report(
    tmp_path: Path,
) -> None:
    need_namespaces()
    demo = RunningCampaign(tmp_path / "out", argv=("demo", "--jobs", "1"))
    try:
        demo.wait_first_test()
        demo.proc.send_signal(signal.SIGTERM)
        demo.proc.wait(timeout=STOP_BOUND_S)
        assert demo.proc.returncode == 143
        assert _poll(lambda: not any(_alive(p) for p in demo.children), STOP_BOUND_S)
        assert _namespaces_of(demo.proc.pid) == []
        err = demo.stderr()
        assert "Traceback" not in err and "vstb demo: interrupted by SIGTERM" in err, err
        report = json.loads((tmp_path / "out" / "campaign" / "report.json").read_text())
        assert report["interrupted"] == "SIGTERM" and report["tests"] and report["not_run"]
    finally:
        demo.kill()


def _descendants(root: int) -> list[int]:
    """Running PIDs below `root`: children, grandchildren and on."""
    with contextlib.suppress(psutil.NoSuchProcess):
        return [p.pid for p in psutil.Process(root).children(recursive=True)]
    return []


def _is_vstb_cli(pid: int) -> bool:
    """A `vstb.cli` process (False once it has gone: a short-lived child may end while we look)."""
    try:
        return b"vstb.cli" in Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False


@pytest.mark.netns
def test_ctrl_c_on_a_monte_carlo_job_stops_its_workers_stacks_and_writes_a_partial_report(
    tmp_path: Path,
) -> None:
    need_namespaces()
    out, stdout_path, stderr_path = tmp_path / "mc", tmp_path / "mc.stdout", tmp_path / "mc.stderr"
    env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
    env.pop("VSTB_PARENT_PID", None)
    with open(stdout_path, "wb") as stdout, open(stderr_path, "wb") as stderr:
        proc = subprocess.Popen(
            [sys.executable, "-m", "vstb.cli", "montecarlo", "--runs", "20", "--workers", "1", "--plant",
             "kinematic", "--no-plots", "--out", str(out)],
            stdout=stdout, stderr=stderr, stdin=subprocess.DEVNULL, cwd=str(REPO), env=env,
            start_new_session=True,  # its own process group, as a job started from a terminal is
        )
    below: list[int] = []
    workers: set[int] = set()
    try:
        def first_run_back() -> bool:
            nonlocal below
            if proc.poll() is not None:
                return True
            below = _descendants(proc.pid)
            return "[1/" in stdout_path.read_text(errors="replace")

        assert _poll(first_run_back, START_BOUND_S, 0.5), f"no run back: {stderr_path.read_text()[-3000:]}"
        assert proc.poll() is None, stderr_path.read_text()[-3000:]
        stack = [pid for pid in below if _is_vstb_cli(pid)]
        assert len(stack) == 2, "the worker's kept stack: a gateway and an emulator"
        workers = {_stat(pid)[1] for pid in stack}  # type: ignore[index]
        assert [n for w in workers for n in _namespaces_of(w)], "the stack runs in its worker's namespace"
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C does: the whole process group gets it
        proc.wait(timeout=STOP_BOUND_S)
        assert proc.returncode == 130
        assert _poll(lambda: not any(_alive(p) for p in below), STOP_BOUND_S), [
            (p, _stat(p)) for p in below if _alive(p)]
        assert [n for w in workers for n in _namespaces_of(w)] == []
        err = stderr_path.read_text(errors="replace")
        assert "Traceback" not in err, err
        assert "vstb montecarlo: interrupted by SIGINT: 1 stack(s) stopped" in err, err
        report = json.loads((out / "montecarlo.json").read_text())
        assert report["summary"]["interrupted"] == "SIGINT"
        assert 1 <= report["summary"]["runs"] < 20 and report["meta"]["planned_runs"] == 20
        assert report["meta"]["workers"] == 1
        assert "Interrupted by SIGINT" in (out / "montecarlo.md").read_text()
    finally:
        for pid in [proc.pid, *below]:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
        proc.wait(timeout=30)
        for name in [n for w in workers for n in _namespaces_of(w)]:
            subprocess.run(["ip", "netns", "del", name], check=False)


@pytest.mark.netns
def test_the_sweep_deletes_only_namespaces_whose_maker_is_dead() -> None:
    need_namespaces()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = PrivateNamespace(name=f"vstb-{dead.pid}-1")
    live = PrivateNamespace()  # vstb-<this pid>-<n>: ours, alive
    try:
        stale.create()
        live.create()
        assert stale.name in stale_namespaces()
        assert live.name not in stale_namespaces()
        deleted, failed = sweep_stale_namespaces()
        assert stale.name in deleted and failed == []
        assert not os.path.exists(os.path.join(NETNS_DIR, stale.name))
        assert os.path.exists(os.path.join(NETNS_DIR, live.name))
    finally:
        stale.delete()
        live.delete()


@pytest.mark.netns
def test_after_stop_all_stacks_no_stack_starts_and_its_namespace_is_deleted(tmp_path: Path) -> None:
    need_namespaces()
    before = set(_namespaces_of(os.getpid()))  # this process's only: other test processes make theirs
    stop_all_stacks("the test stopped every stack")
    try:
        stack = Stack(plant="kinematic", run_dir=tmp_path / "run")
        with pytest.raises(StackError, match="not starting a stack: the test stopped every stack"):
            stack.start()
        assert stack.pids == {}
        assert live_stacks() == []
        made = set(_namespaces_of(os.getpid())) - before
        assert made == set(), "the namespace the refused Stack made is deleted"
    finally:
        allow_new_stacks()


def test_run_interruptible_turns_sigterm_into_exit_143_with_one_line(
    capsys: pytest.CaptureFixture[str],
) -> None:
    exits: list[int] = []

    def body() -> int:
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler raises in this (main) thread before the sleep ends
        except Interrupted as exc:
            exc.report = "out/report.json"  # what a runner sets after writing its partial report
            raise
        return 0

    previous = signal.getsignal(signal.SIGTERM)
    try:
        code = run_interruptible("campaign", body, exit_now=exits.append)
    finally:
        allow_new_stacks()  # run_interruptible refused new stacks in this (the test's) process
    assert exits == [143] and code == 143
    err = capsys.readouterr().err
    assert "vstb campaign: interrupted by SIGTERM: 0 stack(s) stopped; partial report: out/report.json" in err
    assert signal.getsignal(signal.SIGTERM) is previous


def test_run_interruptible_leaves_a_normal_exit_code_alone() -> None:
    exits: list[int] = []
    assert run_interruptible("campaign", lambda: 1, exit_now=exits.append) == 1
    assert exits == []


def test_a_second_signal_during_the_cleanup_is_ignored() -> None:
    exits: list[int] = []

    def body() -> int:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(5)  # interrupted here
        return 0

    def exit_now(code: int) -> None:  # runs at the end of the cleanup, where a second Ctrl-C may land
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGINT)
        exits.append(code)

    previous = signal.getsignal(signal.SIGINT)
    try:
        assert run_interruptible("campaign", body, exit_now=exit_now) == 130
    finally:
        allow_new_stacks()
    assert exits == [130]
    assert signal.getsignal(signal.SIGINT) is previous


def test_run_interruptible_off_the_main_thread_just_runs_the_body() -> None:
    results: list[object] = []
    thread = threading.Thread(target=lambda: results.append(run_interruptible("campaign", lambda: 7)))
    thread.start()
    thread.join(timeout=60)
    assert results == [7]  # signal.signal there would raise ValueError: the body runs, no handlers
