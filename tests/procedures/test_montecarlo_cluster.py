"""`vstb montecarlo` on Dask: two local workers give what the same runs give one after another, a replay
(a fresh stack) gives the same run bit for bit as a stack kept and reset between runs, a worker killed
mid-job loses no run and counts the retry, and a scheduler plus two workers in their own network
namespaces (joined by veth pairs) complete a job.

Runs are the kinematic plant's short T3.8 tests (short-sharp arcs near the origin), on the default
dispersions, so each run drives a metre or so. Every process and namespace started here is ended by
PID or name, also when a test fails. None of these tests is timed: waits are generous bounds only.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import psutil
import pytest
from mcap.reader import make_reader

from logs.review import read_log
from procedures.matrix import DEFAULT_MATRIX, load_matrix
from procedures.montecarlo import runs
from procedures.montecarlo.dispersions import load_dispersions
from procedures.montecarlo.runner import EVENT_TOPIC, open_client, run_job, run_task
from procedures.montecarlo.runs import (
    STACKS_STARTED,
    close_kept_stacks,
    plan_runs,
    select_tests,
    stack_dir_prefix,
)
from vstb.cli import main as vstb_main
from vstb_sim.cli import PLANTS
from wire.priority import MAX_NICE, thread_nice

pytestmark = [pytest.mark.netns]
SEED = 7
RUNS = 4
VSTB = str(Path(sys.executable).with_name("vstb"))
DASK = str(Path(sys.executable).with_name("dask"))
LOOPBACK = ("127.", "::1")


def _needs_root() -> None:
    if os.geteuid() != 0:
        pytest.skip("needs root for the private network namespaces")


def small_matrix(tmp_path: Path) -> Path:
    """The default matrix cut to its header and scenario T3.8 (four short arcs)."""
    text = DEFAULT_MATRIX.read_text()
    head, *blocks = text.split("\n[[scenario]]\n")
    keep = [b for b in blocks if b.startswith('id = "T3.8"')]
    assert len(keep) == 1
    path = tmp_path / "t38.toml"
    path.write_text(head + "\n[[scenario]]\n" + keep[0].split("\n# ----")[0] + "\n")
    return path


def _specs(matrix_path: Path) -> list:
    matrix = load_matrix(matrix_path)
    return plan_runs(select_tests(matrix), load_dispersions(), RUNS, SEED, "kinematic")


def _pose_and_verdict(record: dict) -> tuple:
    return record["run_id"], record["test_id"], record["passed"], record["reason"].split("; log:")[0], \
        record["truth_pose"]


def _descendants(pid: int) -> list[psutil.Process]:
    with contextlib.suppress(psutil.NoSuchProcess):
        return psutil.Process(pid).children(recursive=True)
    return []


def _end(processes: list[psutil.Process]) -> None:
    """End processes this test started (directly or through a killed worker), by PID."""
    for proc in processes:
        with contextlib.suppress(psutil.NoSuchProcess):
            proc.terminate()
    _, alive = psutil.wait_procs(processes, timeout=10)
    for proc in alive:
        with contextlib.suppress(psutil.NoSuchProcess):
            proc.kill()


def _delete_namespaces_of(pid: int) -> None:
    """Namespaces a killed worker's stacks left behind (wire.netns names them vstb-<pid>-<n>)."""
    listing = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    for line in listing.splitlines():
        name = line.split()[0] if line.split() else ""
        if name.startswith(f"vstb-{pid}-"):
            subprocess.run(["ip", "netns", "del", name], check=False)


@dataclasses.dataclass
class _Held:
    result: Any
    most: int
    samples: int


def _most_tasks_a_worker_holds(client: Any, run: Callable[[], Any]) -> _Held:
    """Call `run` (it computes on `client`) while sampling, on the scheduler, how many tasks each worker
    holds (running or waiting there): what `run` returned, the most any sample saw, how many samples."""
    most, samples, done = 0, 0, threading.Event()

    def sample() -> None:
        nonlocal most, samples
        while not done.wait(0.05):
            with contextlib.suppress(Exception):
                counts = client.run_on_scheduler(
                    lambda dask_scheduler: [len(ws.processing) for ws in dask_scheduler.workers.values()])
                most, samples = max([most, *counts]), samples + 1

    sampler = threading.Thread(target=sample)
    sampler.start()
    try:
        result = run()
    finally:
        done.set()
        sampler.join()
    return _Held(result, most, samples)


def _delete_stack_dirs_of(pid: int) -> list[Path]:
    """Stack folders a killed worker left behind (runs.stack_dir_prefix names them); the ones removed."""
    left = [p for plant in PLANTS
            for p in Path(tempfile.gettempdir()).glob(stack_dir_prefix(plant, pid) + "*")]
    for path in left:
        shutil.rmtree(path, ignore_errors=True)
    return left


@pytest.fixture(autouse=True)
def _no_kept_stack() -> Iterator[None]:
    """Each test begins and ends without a stack kept by this process."""
    close_kept_stacks()
    yield
    close_kept_stacks()


def test_two_local_workers_equal_sequential_runs_and_replay_is_exact(tmp_path: Path) -> None:
    _needs_root()
    matrix_path = small_matrix(tmp_path)
    specs = _specs(matrix_path)
    assert [s.test.scenario_id for s in specs] == ["T3.8"] * RUNS
    started = STACKS_STARTED[0]
    sequential = [run_task(spec) for spec in specs]
    # one stack, kept and reset to each run's draw (terrain, seed, cable, gyro, slip, calibration)
    assert STACKS_STARTED[0] - started == 1
    assert [r["stack_run"] for r in sequential] == [1, 2, 3, 4]
    assert [r["stacks_started"] for r in sequential] == [1, 0, 0, 0]
    assert len({r["draw"]["terrain_seed"] for r in sequential}) == RUNS
    # the conductor's threads yield to the stack: its keepalive runs GROUND_NICE lower, the gateway's and
    # emulator's processes (and this thread, which starts them) at the priority they had
    kept = runs._KEPT["kinematic"]
    own = thread_nice()
    assert own is not None
    keepalive = kept.session.conductor.client._keepalive_thread
    assert keepalive is not None and keepalive.is_alive()
    assert thread_nice(keepalive.native_id) == min(MAX_NICE, own + runs.GROUND_NICE)
    stack = kept.session.stack
    assert [os.getpriority(os.PRIO_PROCESS, p.proc.pid) for p in (stack.gateway, stack.sim)] == [own, own]

    client, cluster = open_client("local", 2)
    try:
        # nothing of the cluster listens beyond loopback: the scheduler (here) and both workers' processes
        worker_pids = list(client.run(os.getpid).values())
        assert len(worker_pids) == 2
        pids = {os.getpid(), *worker_pids}
        for pid in list(pids):
            parents = psutil.Process(pid).parents()
            pids |= {p.pid for p in parents if p.pid > 1 and p.name().startswith("python")}
        for pid in pids:
            for conn in psutil.Process(pid).net_connections(kind="inet"):
                if conn.status == psutil.CONN_LISTEN or not conn.raddr:
                    assert conn.laddr.ip.startswith(LOOPBACK), (pid, conn)
        # the workers run without Dask's statistical profiler (it samples their threads every 10 ms)
        profiling = client.run(lambda dask_worker: "profile" in dask_worker.periodic_callbacks)
        assert list(profiling.values()) == [False, False]
        # a worker holds one task at a time (of a job with more than two a worker: Dask queues those on
        # the scheduler), so the last go to whichever worker is free, none waits behind another's run
        held = _most_tasks_a_worker_holds(
            client, lambda: client.gather(client.map(time.sleep, [0.2] * 8, pure=False)))
        assert held.most == 1 and held.samples > 2, held
        job = run_job(specs, client=client)
    finally:
        client.close()
        cluster.close()
    assert job.retried == 0 and len(job.records) == RUNS
    assert [_pose_and_verdict(r) for r in job.records] == [_pose_and_verdict(r) for r in sequential]
    assert len({r["worker"] for r in job.records}) == 2  # both workers ran runs

    # --replay RUN_ID with the same other arguments: the same verdict and truth pose, bit for bit
    out = tmp_path / "replay"
    status = vstb_main(["montecarlo", "--matrix", str(matrix_path), "--runs", str(RUNS), "--seed", str(SEED),
                        "--plant", "kinematic", "--out", str(out), "--replay", "2", "--no-plots"])
    replayed = json.loads((out / "montecarlo.json").read_text())["runs"]
    assert len(replayed) == 1
    assert status == (0 if job.records[2]["passed"] else 1)
    # the replay ran on a fresh stack; the sequential run 2 was the third run of a kept one
    assert replayed[0]["stacks_started"] == 1 and replayed[0]["stack_run"] == 1
    assert _pose_and_verdict(replayed[0]) == _pose_and_verdict(job.records[2])
    assert _pose_and_verdict(replayed[0]) == _pose_and_verdict(sequential[2])


def test_a_failed_run_on_a_kept_stack_brings_back_its_own_log_up_to_its_verdict(tmp_path: Path) -> None:
    _needs_root()
    first, second = _specs(small_matrix(tmp_path))[:2]
    before = run_task(first)  # whatever its verdict, it leaves its log in the stack's MCAP
    strict = dataclasses.replace(second.test, tolerances={k: 1e-9 for k in second.test.tolerances})
    failed = run_task(dataclasses.replace(second, test=strict))
    assert failed["stack_run"] == 2 and failed["stacks_started"] == 0  # the kept stack, its second run
    assert not failed["passed"] and "expected" in failed["reason"], failed["reason"]
    path = tmp_path / "run.mcap"
    path.write_bytes(failed["mcap"])
    log = read_log(path)
    # the run's own verdict, its last message, is in; the verdict of the run before it is not
    assert before["test_id"] != failed["test_id"]
    assert [(v["test"], v["passed"]) for v in log.verdicts] == [(failed["test_id"], False)], log.verdicts
    assert any(e["kind"] == "accepted" for e in log.events), log.events[:5]
    assert (before["mcap"] is None) == before["passed"]  # a log comes back for a failed run only
    with path.open("rb") as f:  # mcap's own reader (as Foxglove's) reads the summary-less file front to back
        topics = Counter(channel.topic for _, channel, _ in make_reader(f).iter_messages())
    assert topics["/verdicts"] == 1 and topics["/can/rx"] > 100 and topics["/telemetry"] > 10, topics


def test_a_worker_killed_mid_job_loses_no_run_and_its_retry_is_counted(tmp_path: Path) -> None:
    _needs_root()
    specs = _specs(small_matrix(tmp_path))
    client, cluster = open_client("local", 2)
    orphans: list[psutil.Process] = []
    killed: dict[str, int] = {}
    try:
        def kill_first_started() -> None:
            deadline = time.monotonic() + 600  # a bound, not a timing: the first run starts long before
            while time.monotonic() < deadline:
                events = [e for _, e in client.get_events(EVENT_TOPIC)]
                if events:
                    pid, run_id = events[0]["pid"], events[0]["run_id"]
                    # the kill lands mid-run: once the run's stack processes are there (its folder is
                    # made before they start), not after a fixed wait a quick job may finish within
                    while not (stack := _descendants(pid)) and time.monotonic() < deadline:
                        time.sleep(0.01)
                    orphans.extend(stack)
                    os.kill(pid, signal.SIGKILL)
                    killed.update(pid=pid, run_id=run_id)
                    return
                time.sleep(0.05)

        killer = threading.Thread(target=kill_first_started)
        killer.start()
        job = run_job(specs, client=client)
        killer.join()
    finally:
        client.close()
        cluster.close()
        _end(orphans)
        if "pid" in killed:
            _delete_namespaces_of(killed["pid"])
            left = _delete_stack_dirs_of(killed["pid"])
    assert "pid" in killed
    # the killed worker's stack folder, named by its pid: removed here, or already by another vstb
    # command's start-up sweep (procedures.interrupt.sweep_stale: its pid is dead); either way none is left
    assert not any(p.exists() for p in left), "the killed worker's stack folder, named by its pid"
    assert not list(Path(tempfile.gettempdir()).glob(stack_dir_prefix("kinematic", killed["pid"]) + "*"))
    assert sorted(r["run_id"] for r in job.records) == list(range(RUNS))  # every run exactly once
    assert job.attempts[killed["run_id"]] >= 2 and job.retried >= 1
    rerun = next(r for r in job.records if r["run_id"] == killed["run_id"])
    assert rerun["truth_pose"] is not None and rerun["worker"] is not None  # it ran to its end elsewhere


def test_a_run_that_raises_on_its_worker_is_inconclusive_with_the_reason(monkeypatch) -> None:
    """Not a verdict on the flight software (a log-tail bug once failed a run this way): listed, left
    out of the rates, the exception named; the other runs unaffected."""
    from procedures.montecarlo import runner
    from procedures.montecarlo.report import build_report

    specs = _specs(DEFAULT_MATRIX)[:2]
    broken = specs[1].run_id

    def task(spec, job="", reuse=True):  # pickled by value: the worker runs this, not run_task
        if spec.run_id == broken:
            raise OverflowError("cannot fit 'int' into an index-sized integer")
        return {**runner._lost(spec, ""), "passed": True, "inconclusive": False, "reason": ""}

    monkeypatch.setattr(runner, "run_task", task)
    job = run_job(specs, cluster="local", workers=1)
    by_id = {r["run_id"]: r for r in job.records}
    assert by_id[broken]["inconclusive"] and not by_id[broken]["passed"]
    assert by_id[broken]["reason"] == ("the run did not complete on the cluster: OverflowError: "
                                       "cannot fit 'int' into an index-sized integer")
    report = build_report(job.records, retried=job.retried, wall_s=job.wall_s, required={}, meta={})
    assert report["summary"]["failed"] == 0 and report["summary"]["inconclusive"] == 1
    assert report["summary"]["passed"] == 1


# ---- multi-host: a scheduler and two workers, each in its own namespace -------------------------------


@contextlib.contextmanager
def three_hosts() -> Iterator[tuple[str, list[tuple[str, str]]]]:
    """Namespaces sched, w1, w2 on 10.231.0.0/24: a bridge in sched, a veth pair to each worker."""
    tag = f"mc{os.getpid() % 100000}"
    sched, workers = f"{tag}-s", [(f"{tag}-w1", "10.231.0.2"), (f"{tag}-w2", "10.231.0.3")]
    made: list[str] = []

    def ip(*args: str) -> None:
        subprocess.run(["ip", *args], check=True, capture_output=True)

    try:
        for ns in (sched, *(w for w, _ in workers)):
            ip("netns", "add", ns)
            made.append(ns)
            ip("-n", ns, "link", "set", "lo", "up")
            ip("-n", ns, "route", "add", "224.0.0.0/4", "dev", "lo")
        ip("-n", sched, "link", "add", "br0", "type", "bridge")
        ip("-n", sched, "addr", "add", "10.231.0.1/24", "dev", "br0")
        ip("-n", sched, "link", "set", "br0", "up")
        for i, (ns, address) in enumerate(workers, start=1):
            ip("-n", ns, "link", "add", "eth0", "type", "veth", "peer", "name", f"p{i}", "netns", sched)
            ip("-n", sched, "link", "set", f"p{i}", "master", "br0", "up")
            ip("-n", ns, "addr", "add", f"{address}/24", "dev", "eth0")
            ip("-n", ns, "link", "set", "eth0", "up")
        yield sched, workers
    finally:
        for ns in made:  # deleting a namespace deletes its veth ends and the bridge
            subprocess.run(["ip", "netns", "del", ns], check=False)


def test_scheduler_and_two_workers_in_their_own_namespaces_complete_a_job(tmp_path: Path) -> None:
    _needs_root()
    matrix_path = small_matrix(tmp_path)
    started: list[subprocess.Popen] = []
    logs = tmp_path / "logs"
    logs.mkdir()
    port = 8786

    def start(ns: str, name: str, argv: list[str]) -> subprocess.Popen:
        with open(logs / f"{name}.out", "wb") as out:  # the child keeps its own descriptor
            proc = subprocess.Popen(["ip", "netns", "exec", ns, *argv], stdin=subprocess.DEVNULL,
                                    stdout=out, stderr=subprocess.STDOUT)
        started.append(proc)
        return proc

    with three_hosts() as (sched, workers):
        try:
            start(sched, "scheduler", [DASK, "scheduler", "--host", "10.231.0.1", "--port", str(port),
                                       "--no-dashboard"])
            for ns, address in workers:
                start(ns, ns, [DASK, "worker", f"tcp://10.231.0.1:{port}", "--host", address,
                               "--nworkers", "1", "--nthreads", "1", "--no-nanny", "--no-dashboard",
                               "--death-timeout", "120"])
            out = tmp_path / "out"
            client = subprocess.run(
                ["ip", "netns", "exec", sched, VSTB, "montecarlo", "--matrix", str(matrix_path), "--runs",
                 str(RUNS), "--seed", str(SEED), "--cluster", f"tcp://10.231.0.1:{port}", "--out", str(out),
                 "--no-plots", "--wait-workers", "2"],
                capture_output=True, text=True, timeout=1200, stdin=subprocess.DEVNULL,
            )
            assert client.returncode in (0, 1), client.stderr[-3000:]
            report = json.loads((out / "montecarlo.json").read_text())
        finally:
            procs = [psutil.Process(p.pid) for p in started if p.poll() is None]
            _end([c for p in procs for c in _descendants(p.pid)] + procs)
    assert report["summary"]["runs"] == RUNS
    assert sorted(r["run_id"] for r in report["runs"]) == list(range(RUNS))
    hosts = {r["worker"].split("//")[1].split(":")[0] for r in report["runs"]}
    assert hosts == {"10.231.0.2", "10.231.0.3"}  # both hosts ran runs, and the results merged
    assert all(r["truth_pose"] is not None for r in report["runs"])
