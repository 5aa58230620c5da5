"""The Monte Carlo job on Dask distributed: runs as tasks, results gathered once each, retries counted.

    job = run_job(specs, cluster="local", workers=2, progress=print)
    job.records   # one record per run, in run order, whatever died on the way
    job.retried   # attempts beyond the first (a worker died while running them)

`cluster="local"` starts a LocalCluster on 127.0.0.1 (one worker process per core unless `workers`,
one thread each, dashboard off, so nothing listens beyond loopback); `tcp://HOST:PORT` uses a running
`dask scheduler`. Each task is `run_task(spec)`, which logs a start event to the scheduler (the client
counts a run's starts: more than one is a retry after a worker died) and runs the spec on the stack that
worker process keeps (runs.execute_run: the emulator reset carries the whole draw, terrain included, so
no run needs a stack of its own and no grouping by terrain is needed). Dask re-runs the tasks of a dead
worker elsewhere (`distributed.scheduler.allowed-failures`, 3 by default); a run whose workers all died,
or that raised on its worker, is reported inconclusive with the reason: it says nothing about the flight
software, so it is listed but left out of the rates, like a run the testbed failed. Runs are submitted
in run order, so the runs done so far are a fair sample of the job (`runs.jsonl` while it runs).
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

from procedures.errors import ProcedureArgumentError, ProcedureError
from procedures.interrupt import Interrupted, as_interrupted, sweep_stale
from procedures.montecarlo.runs import RunSpec, close_kept_stacks, execute_run, stop_live_stacks

EVENT_TOPIC = "vstb-montecarlo-start"
"""Scheduler event topic: one event per run attempt, {"job", "run_id", "pid", "worker"}."""
WAIT_WORKERS_S = 120.0
CLUSTER_ADDRESS = re.compile(r"^tcp://[A-Za-z0-9.\-\[\]:]+:\d{1,5}$")


class ClusterError(ProcedureError, RuntimeError):
    """The Dask cluster could not be started or reached; the message says which and why."""


def run_task(spec: RunSpec, job: str = "", reuse: bool = True) -> dict[str, Any]:
    """What a Dask worker runs for one spec of job `job`: log the attempt, run it on the worker's kept
    stack (`reuse`) or on a fresh one (--replay)."""
    try:
        from distributed import get_worker

        worker = get_worker()
        worker.log_event(EVENT_TOPIC, {"job": job, "run_id": spec.run_id, "pid": os.getpid(),
                                       "worker": worker.address})
        where = worker.address
    except ValueError:  # not on a worker (called directly)
        where = f"pid {os.getpid()}"
    record = execute_run(spec, reuse=reuse, job=job)
    record["worker"] = where
    return record


@dataclass
class JobResult:
    """What came back: one record per run (run order), the retries, and wall time."""

    records: list[dict[str, Any]]
    retried: int
    attempts: dict[int, int] = field(default_factory=dict)
    wall_s: float = 0.0
    workers: int = 0
    cluster: str = "local"


class JobInterrupted(Interrupted):
    """SIGINT or SIGTERM stopped the job: `job` holds the runs that came back before it (every worker's
    stacks stopped, the runs still queued cancelled)."""

    def __init__(self, signum: int, job: JobResult) -> None:
        super().__init__(signum)
        self.job = job


ProgressFn = Callable[[dict[str, Any], int, int], None]
"""Called with (record, done, total) as each run comes back."""


LOCAL_CLUSTER_CONFIG = {"distributed.worker.profile.enabled": False,
                        "distributed.scheduler.worker-saturation": 1.0}
"""Dask config for the local cluster. The workers: no statistical profiler (it samples every thread of the
worker every 10 ms, ~5 % of a Monte Carlo worker's CPU, for a dashboard that is off). The scheduler: a
worker of one thread holds one run at a time (Dask's default 1.1 rounds up to two, one waiting behind the
one running), so the last runs go to whichever worker is free, not to one that queued them: with 24 runs
on two workers the default split them 11/13 every time and one worker idled ~1 s at the end of a 12 s job
(docs/benchmarks.md, "Sixth round"). A remote cluster takes them from its environment (README "Monte
Carlo"): DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED=False on a worker,
DASK_DISTRIBUTED__SCHEDULER__WORKER_SATURATION=1.0 on the scheduler."""


def check_cluster(cluster: str) -> str:
    """'local' or tcp://HOST:PORT; ProcedureArgumentError (bad input) otherwise."""
    if cluster == "local" or CLUSTER_ADDRESS.match(cluster):
        return cluster
    raise ProcedureArgumentError(f"--cluster {cluster!r}: expected 'local' or tcp://HOST:PORT")


def check_workers(workers: int | None) -> int | None:
    """None (a local cluster: one worker per core) or K >= 1; ProcedureArgumentError (bad input)
    otherwise: a LocalCluster of no workers never runs a task, so the job would wait forever."""
    if workers is None or workers >= 1:
        return workers
    raise ProcedureArgumentError(f"--workers {workers}: expected a number of worker processes >= 1")


def open_client(cluster: str, workers: int | None) -> tuple[Any, Any]:
    """(client, local cluster or None); ClusterError if it cannot start or be reached."""
    import dask
    from distributed import Client, LocalCluster

    check_cluster(cluster)
    check_workers(workers)
    try:
        if cluster == "local":
            with _children_ignore_sigint(), dask.config.set(LOCAL_CLUSTER_CONFIG):
                local = LocalCluster(
                    n_workers=workers or os.cpu_count() or 1,
                    threads_per_worker=1,
                    processes=True,
                    host="127.0.0.1",
                    dashboard_address=None,
                    worker_dashboard_address=None,
                )
            return Client(local), local
        return Client(cluster, timeout="30s"), None
    except (OSError, TimeoutError) as exc:
        raise ClusterError(f"--cluster {cluster}: cannot start or reach the Dask cluster: {exc}") from exc


@contextlib.contextmanager
def _children_ignore_sigint() -> Iterator[None]:
    """Worker processes started inside ignore SIGINT (an ignored signal stays ignored across exec, and
    Python keeps it so): a Ctrl-C reaches the whole process group, and the job's own handler, in this
    process, stops the workers' stacks and the cluster; a worker ending on its own KeyboardInterrupt
    would leave its stacks' namespaces and print a traceback."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _lost(spec: RunSpec, reason: str) -> dict[str, Any]:
    """The record of a run that did not complete on the cluster: inconclusive (no verdict), the reason."""
    return {
        "run_id": spec.run_id, "seed": spec.draw.seed, "test_id": spec.test.test_id,
        "scenario_id": spec.test.scenario_id, "plant": spec.plant, "terrain": spec.draw.terrain_kind,
        "region": None, "draw": spec.draw.as_dict(), "passed": False, "reason": reason,
        "truth_pose": None, "pointing_error_rad": None, "position_error_m": None, "steer_deg": None,
        "steer_cmd_deg": None, "steer_min_deg": None, "wheel_deg": None, "sim_s": 0.0, "wall_s": 0.0,
        "log": None, "mcap": None, "worker": None, "testbed_reruns": 0, "rerun_because": None,
        "inconclusive": True, "stacks_started": 0, "stack_died": False, "stack_run": 0,
    }


def run_job(
    specs: list[RunSpec],
    cluster: str = "local",
    workers: int | None = None,
    progress: ProgressFn | None = None,
    client: Any = None,
    wait_workers: int = 0,
) -> JobResult:
    """Run every spec as a Dask task; each run is reported exactly once (a lost one as inconclusive).

    `wait_workers`: first wait (at most WAIT_WORKERS_S) until that many workers have joined, so a
    cluster still coming up does not put every run on its first worker."""
    from distributed import as_completed

    own = client is None
    local = None
    stopped = False  # by a signal: the stacks were stopped already (close_kept_stacks would wait on a run)
    worker_pids: set[int] = set()  # the processes that ran this job's runs (their start events)
    token = uuid.uuid4().hex[:8]
    if own:
        client, local = open_client(cluster, workers)
    try:
        if wait_workers:
            try:
                client.wait_for_workers(wait_workers, timeout=WAIT_WORKERS_S)
            except TimeoutError as exc:
                raise ClusterError(
                    f"--cluster {cluster}: fewer than {wait_workers} workers joined "
                    f"within {WAIT_WORKERS_S:.0f} s"
                ) from exc
        ordered = sorted(specs, key=lambda s: s.run_id)
        wall_start = time.monotonic()
        futures = {
            client.submit(run_task, spec, token, key=f"vstb-mc-{token}-{spec.run_id}", pure=False): spec
            for spec in ordered
        }
        records: dict[int, dict[str, Any]] = {}
        try:
            for future in as_completed(list(futures)):
                spec = futures[future]
                try:
                    record = future.result()
                except Exception as exc:  # KilledWorker, or a bug on the worker: no verdict, say why
                    why = f"{type(exc).__name__}: {exc}"
                    record = _lost(spec, f"the run did not complete on the cluster: {why}")
                if spec.run_id in records:  # as_completed yields each future once; guard the invariant
                    continue
                records[spec.run_id] = record
                if progress is not None:
                    progress(record, len(records), len(specs))
        except (Interrupted, KeyboardInterrupt) as exc:
            interrupted = as_interrupted(exc)
            client.cancel(list(futures))
            # the workers' stacks, also the one a run is using (close_kept_stacks would wait for that run)
            stacks = 0
            with contextlib.suppress(Exception):  # and no run of this job starts a new one there
                stacks = sum(int(n or 0) for n in client.run(stop_live_stacks, token).values())
            done = [records[s.run_id] for s in ordered if s.run_id in records]
            workers = 0
            with contextlib.suppress(Exception):
                workers = len(client.scheduler_info().get("workers", {}))
            job = JobResult(records=done, retried=0, wall_s=time.monotonic() - wall_start, workers=workers,
                            cluster=cluster)
            stop = JobInterrupted(interrupted.signum, job)
            stop.stacks_stopped_elsewhere = stacks
            raise stop from None
        wall_s = time.monotonic() - wall_start
        attempts: dict[int, int] = {}
        for event in _job_events(client, token):
            if isinstance(event.get("run_id"), int):
                run_id = int(event["run_id"])
                if run_id in records:
                    attempts[run_id] = attempts.get(run_id, 0) + 1
        worker_pids = _worker_pids(client, token)
        retried = sum(max(0, n - 1) for n in attempts.values())
        n_workers = len(client.scheduler_info().get("workers", {}))
        return JobResult(
            records=[records[s.run_id] for s in sorted(specs, key=lambda s: s.run_id)],
            retried=retried,
            attempts=attempts,
            wall_s=wall_s,
            workers=n_workers,
            cluster=cluster,
        )
    except (Interrupted, KeyboardInterrupt):
        stopped = True
        raise
    finally:
        if not stopped:
            # the workers' kept stacks end with the job, not when a nanny kills a slow-closing worker
            with contextlib.suppress(Exception):
                client.run(close_kept_stacks)
        if own:
            client.close()
            if local is not None:
                local.close()
        if stopped and own:
            # a local worker ended by the signal itself (Ctrl-C reaches the whole process group) could not
            # delete its stacks' namespaces and folders; its pid is dead now, so they are stale
            sweep_stale()
        elif own and local is not None and worker_pids:
            # a local worker that died mid-job (SIGKILLed by its nanny, the OOM killer) left its stack's
            # namespace and folder, named by its pid: gone with the job, only for pids no longer running
            # (on a remote cluster the pids are other hosts')
            sweep_stale(worker_pids)


def _job_events(client: Any, token: str) -> list[dict[str, Any]]:
    """The start events of job `token`'s run attempts (run_task logs one each)."""
    return [event for _, event in client.get_events(EVENT_TOPIC)
            if isinstance(event, dict) and event.get("job") == token]


def _worker_pids(client: Any, token: str) -> set[int]:
    """The pids of the worker processes that began a run of job `token`."""
    return {int(e["pid"]) for e in _job_events(client, token)
            if isinstance(e.get("pid"), int) and not isinstance(e.get("pid"), bool)}
