"""One Monte Carlo run: a (test, draw) pair, on the stack its worker keeps, reset to the draw's state.

A run is plain data (`RunSpec`: the test case itself, its draw, the plant) so a Dask worker needs no
file of the client's; `execute_run` is what a worker calls. A worker process keeps one stack per plant
alive between runs (a nominal one: flat, seed 0; starting it costs seconds) and begins every run with
the emulator reset that carries the whole draw (`reset_request`: terrain, its seed and its turn for the
start heading, cable, gyro, and slip and calibration errors where the plant takes them): the run is the
same whatever ran before it on that stack, and the same as on a fresh stack (`reuse=False`, what
--replay does). It runs the test with the campaign's `TestRunner` on the goal moved by the draw's
jitter, and returns a JSON-able record with the verdict, the truth pose, the pointing and position
errors and the steer and wheel use. A failed run's part of the stack's MCAP, up to its verdict, comes
back in the record (`mcap` bytes, logslice.run_log) so the client can keep it. A stack that dies is
stopped and the next run starts a new one.

    specs = plan_runs(select_tests(matrix), dispersions, runs=200, seed=1, plant="kinematic")
    record = execute_run(specs[17])
"""

from __future__ import annotations

import atexit
import concurrent.futures
import contextlib
import dataclasses
import math
import multiprocessing.util
import os
import shutil
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gateway.stack import Stack, StackError
from procedures.campaign import TestRunner
from procedures.cases import TestCase
from procedures.errors import ProcedureArgumentError, ProcedureError
from procedures.frames import RoverPoint, pointing_error_rad
from procedures.interrupt import STACK_DIR_PREFIX
from procedures.matrix import Matrix
from procedures.montecarlo.dispersions import Dispersions, Draw
from procedures.montecarlo.logslice import LogTail, logged_since, run_log
from procedures.session import GATEWAY_ARGS, StackSession
from wire.priority import lower_thread_priority

GEOMETRY_EXPECTATIONS = frozenset(
    {"points", "at_goal", "on_waydisc", "outside_waydisc", "on_goal_line", "not_past_goal_line",
     "short_by_standoff"}
)
"""Expectations about where the rover ends relative to its goal: the runs Monte Carlo disperses."""
MC_COMMANDS = ("ARC_TO", "ARC_UNTIL_TO")
REGION_NEAR_M = 1.2
"""A goal closer than this (m, rover frame) is in Figure 12's near-origin region, whatever its bearing."""
REGIONS = ("front", "front_right", "right", "back_right", "back", "back_left", "left", "front_left")
"""Figure 12's eight directions, 45 deg sectors from +x (forward) toward +y (right)."""
TESTBED_FAILURES = ("the stack did not come up", "testbed silent", "imu_stale",
                    "expected the testbed clock to advance", "command authority lost",
                    "hold the clock before the reset")
"""Reasons that say the testbed failed, not the rover: a stack that did not start, the gateway's faults
when the emulator stops answering or its IMU packets stop coming (gateway.tick's reasons; procedures
meet the gateway only on zenoh, so the text is matched here), the conductor seeing no sim-time progress
for its wall-clock bound, or losing its authority (a keepalive missed: the pace goes with it, so the
gateway no longer holds the clock between runs) (procedures.api, session). With no fault injected
(Monte Carlo injects none) they come from a starved machine. Such a run is rerun once on a new stack,
then inconclusive."""
LOCKSTEP_WAIT_S = 4.0
"""Wall seconds the emulator waits for the gateway's tick, and the gateway for a tick's IMU packet (defaults
0.5 and 1 s). At load 40 here the defaults were missed now and then: the plant stepped on the old
setpoints, and a run's truth pose moved by 0.1 mm between repeats. A batch job wants the same run every
time; below the gateway's 5 s silence bound, a dead process is still caught."""
START_TIMEOUT_S = 180.0
"""A run's stack start bound: at load 45 on two cores the gateway's imports alone passed the default 60 s."""
AUTHORITY_TIMEOUT_S = 30.0
"""The gateway's authority timeout on a Monte Carlo stack (default 5 s). At load 30 here a conductor's
keepalive came later than 5 s: its authority, and the pace with it, expired mid-job and every later run
on that stack failed holding the clock. Nobody else commands a batch stack; a dead conductor is still
freed after 30 s."""
GROUND_NICE = 10
"""How much lower than its stack's a worker's conductor threads run (Linux nice: the zenoh threads and
subscriber callbacks of the run's session, its keepalive). A conductor only watches and answers at the
held ticks (there the gateway waits for it anyway); with two workers' stacks on two cores, a busy CPU
then runs a tick before a conductor's bookkeeping. docs/benchmarks.md, "Fifth round"."""


def testbed_failed(record: dict[str, Any]) -> bool:
    """True for a failed run whose reason is the testbed's, not the rover's (TESTBED_FAILURES)."""
    return not record["passed"] and any(text in (record["reason"] or "") for text in TESTBED_FAILURES)


PLANT_ONLY_FIELDS = ("slip", "sand_slip")
"""Draw fields only the kinematic plant takes: the physics plant's slip comes out of its contact (terrain
friction, sand resistance); a fixed slip fraction has no honest counterpart there (vstb sim refuses it)."""
LOG_FLUSH_WAIT_S = 0.6
"""The longest wall wait for a failed run's verdict in the live MCAP: the gateway's recorder puts a
verdict into the file at once (Recorder.flush_soon), and flushes at least every 0.25 s anyway."""
LOG_POLL_S = 0.002
"""How often the live MCAP is read while waiting for it (s)."""
VERDICT_TOPIC = "/verdicts"
"""Where the gateway logs a test's verdict: the last record of a run (everything the run logged was
queued to the recorder before it, and the recorder writes in order)."""
NOMINAL_TERRAIN = "flat"
"""The terrain a kept stack starts on; every run's reset brings its own."""


@dataclass
class KeptStack:
    """A stack of this worker process: its session, the tail of its MCAP, its folder, runs done on it."""

    session: StackSession
    tail: LogTail
    work_dir: Path
    plant: str
    runs: int = 0

    def stop(self) -> None:
        """Close the clients, stop the processes (the MCAP is closed), keep the folder until `remove`."""
        try:
            with contextlib.suppress(Exception):
                self.session.close()
        finally:  # a signal's exception out of the stop (raised once the stop is complete) too
            with _LIVE_LOCK:
                _LIVE_STACKS.discard(self.session.stack)

    def discard(self) -> None:
        """Stop it and remove its folder, whatever interrupts the stop."""
        try:
            self.stop()
        finally:
            self.remove()

    def remove(self) -> None:
        shutil.rmtree(self.work_dir, ignore_errors=True)


_LIVE_STACKS: set[Stack] = set()
_LIVE_LOCK = threading.Lock()
_KEPT: dict[str, KeptStack] = {}
"""This process's kept stack per plant (a Dask worker runs one task at a time; _RUN_LOCK for others)."""
_RUN_LOCK = threading.Lock()
STACKS_STARTED = [0]
"""Stacks this process started for runs (kept or fresh): what reuse saves, counted."""
_EPOCH = [0]
"""How many times stop_live_stacks ran in this process: a run that began before the last one was
abandoned (its job was interrupted, or its worker is closing) and may start no stack."""
_ABANDONED_JOBS: set[str] = set()
"""Jobs stop_live_stacks was called for: none of their runs may start a stack here, also one that
begins after it (a task Dask had queued on this worker before the cancel reached it)."""


@dataclass(frozen=True)
class _Ticket:
    """What a run was started under: the stop epoch, and its job's token ('' called directly)."""

    epoch: int
    job: str


def _ticket(job: str) -> _Ticket:
    with _LIVE_LOCK:
        return _Ticket(_EPOCH[0], job)


def _abandoned(ticket: _Ticket) -> bool:
    """(_LIVE_LOCK held or not) True once the run's stacks were stopped under it: no new one for it."""
    return ticket.epoch != _EPOCH[0] or (bool(ticket.job) and ticket.job in _ABANDONED_JOBS)


class RunAbandoned(ProcedureError, RuntimeError):
    """The run's stacks were stopped under it (its job was interrupted): it starts no new one."""


ABANDONED_REASON = ("interrupted: this worker's stacks were stopped under the run (its job was "
                    "interrupted, or the worker is closing); not rerun")


def stop_live_stacks(job: str | None = None) -> int:
    """Stop every stack a run of this process still has, kept or in use (how many): a worker closing
    (its cluster shut down, the client interrupted) abandons the task's thread, and the stack's
    processes would outlive it. From then on a run already going (and every run of `job`) starts no
    new stack: it ends as interrupted, not rerun (on a remote cluster the worker, and a stack it kept,
    outlive the job)."""
    with _LIVE_LOCK:
        _EPOCH[0] += 1
        if job:
            _ABANDONED_JOBS.add(job)
        stacks = list(_LIVE_STACKS)
        _LIVE_STACKS.clear()
        kept = list(_KEPT.values())
        _KEPT.clear()
    for k in kept:  # its session first: it gives the authority back while the gateway still answers
        k.discard()
    for stack in stacks:
        with contextlib.suppress(Exception):
            stack.stop()
    return len(set(stacks) | {k.session.stack for k in kept})


def close_kept_stacks() -> int:
    """Stop this process's kept stacks (the next run starts a new one); how many there were."""
    with _RUN_LOCK:
        return sum(_drop_kept(plant) for plant in list(_KEPT))


def _drop_kept(plant: str) -> bool:
    """Stop and forget the kept stack for `plant`, if there is one."""
    with _LIVE_LOCK:
        kept = _KEPT.pop(plant, None)
    if kept is not None:
        kept.discard()
    return kept is not None


atexit.register(stop_live_stacks)
# A Dask worker is a multiprocessing child: it ends through multiprocessing's finalizers, not atexit.
multiprocessing.util.Finalize(None, stop_live_stacks, exitpriority=100)


@dataclass(frozen=True)
class RunSpec:
    """One run: which test, with which draw, on which plant."""

    run_id: int
    test: TestCase
    scenario_title: str
    draw: Draw
    plant: str


def select_tests(matrix: Matrix) -> list[tuple[TestCase, str]]:
    """The tests Monte Carlo runs: ARC_TO / ARC_UNTIL_TO tests of Tables 3 and 4 that complete and whose
    expectations are about geometry (no faults, no setup: a dispersed goal is what they judge), with
    their scenario titles."""
    picked = []
    for scenario in matrix.scenarios:
        if scenario.own_stack:
            continue
        for test in scenario.tests:
            if (
                scenario.table in (3, 4)
                and test.command in MC_COMMANDS
                and test.expect.get("outcome") == "completed"
                and GEOMETRY_EXPECTATIONS & set(test.expect)
                and test.goal_rover_m is not None
                and not (test.setup or test.during or test.teardown)
            ):
                picked.append((test, scenario.title))
    return picked


def plan_runs(
    tests: list[tuple[TestCase, str]], dispersions: Dispersions, runs: int, seed: int, plant: str
) -> list[RunSpec]:
    """Runs 0..runs-1: run i is test i mod len(tests) with draw (seed, i)."""
    if runs < 1:
        raise ProcedureArgumentError(f"--runs must be >= 1, got {runs}")
    if not tests:
        raise ProcedureArgumentError(
            "the matrix has no ARC_TO / ARC_UNTIL_TO test with geometric expectations"
        )
    return [run_spec(tests, dispersions, i, seed, plant) for i in range(runs)]


def run_spec(tests: list[tuple[TestCase, str]], dispersions: Dispersions, run_id: int, seed: int,
             plant: str) -> RunSpec:
    """Run `run_id` alone (what --replay uses): the same test and draw as in the whole job."""
    if plant not in ("kinematic", "physics"):
        raise ProcedureArgumentError(f"--plant must be kinematic or physics, got {plant!r}")
    test, title = tests[run_id % len(tests)]
    return RunSpec(run_id, test, title, dispersions.draw(seed, run_id), plant)


def goal_region(goal: RoverPoint) -> str:
    """Figure 12's region of a rover-frame goal: near_origin, or one of the eight 45 deg directions."""
    if math.hypot(goal.x, goal.y) < REGION_NEAR_M:
        return "near_origin"
    sector = round(math.atan2(goal.y, goal.x) / (math.pi / 4)) % 8
    return REGIONS[sector]


def jittered(test: TestCase, draw: Draw) -> TestCase:
    """The test with its goal moved by the draw's jitter (rover frame)."""
    assert test.goal_rover_m is not None
    dx, dy = draw.goal_jitter_m
    goal = RoverPoint(test.goal_rover_m.x + dx, test.goal_rover_m.y + dy)
    return dataclasses.replace(test, goal_rover_m=goal)


def nominal_stack(plant: str, work_dir: Path) -> Stack:
    """The stack a worker keeps for `plant`: flat ground, seed 0, its own cable and gyro; every run's
    reset brings its draw. Lockstep waits as long as LOCKSTEP_WAIT_S."""
    return Stack(
        plant=plant,
        terrain=NOMINAL_TERRAIN,
        seed=0,
        sim_args=[f"--lockstep-timeout={LOCKSTEP_WAIT_S!r}"],
        gateway_args=[*GATEWAY_ARGS, f"--imu-wait={LOCKSTEP_WAIT_S!r}"],
        authority_timeout_s=AUTHORITY_TIMEOUT_S,
        run_dir=work_dir,
        log_dir=work_dir,
        start_timeout_s=START_TIMEOUT_S,
    )


def reset_request(spec: RunSpec) -> dict[str, Any]:
    """The emulator reset that begins this run (exact floats, JSON-able): the draw's terrain and seed
    (the sensors' seed too), the terrain turned by minus the start heading (the rover starts at heading
    0, facing the terrain as it would at that heading: the onboard estimate starts at 0 on every run, so
    the stack need not restart), the cable, the gyro, and the slip and calibration errors on the plants
    that take them (PLANT_ONLY_FIELDS)."""
    d = spec.draw
    plant: dict[str, Any] = {
        "terrain": d.terrain,
        "terrain_seed": d.terrain_seed,
        "terrain_rotation_rad": -d.start_heading_rad,
        "cable_length_m": d.umbilical_length_m,
        "gyro_bias_rad_s": list(d.gyro_bias_rad_s),
        "gyro_noise_rad_s": d.gyro_noise_rad_s,
        "slip": d.slip,
        "sand_slip": d.sand_slip,
        "wheel_radius_error": d.wheel_radius_error,
        "steer_offset_rad": list(d.steer_offset_rad),
    }
    if spec.plant != "kinematic":
        plant = {k: v for k, v in plant.items() if k not in PLANT_ONLY_FIELDS}
    return {"start": [0.0, 0.0, 0.0], "seed": d.terrain_seed, "plant": plant}


class StackStartError(ProcedureError, RuntimeError):
    """A run's stack did not come up twice; the message says why (a testbed failure, TESTBED_FAILURES)."""


def _open_ground_session(stack: Stack, client_id: str) -> StackSession:
    """The stack's session, opened on a thread of its own at GROUND_NICE: the threads the session starts
    inherit that priority, while the calling thread, which starts the next stack (a process inherits its
    starter's priority, and only privilege gives it back), keeps its own."""
    opener = concurrent.futures.ThreadPoolExecutor(
        max_workers=1, thread_name_prefix="ground-session-open",
        initializer=lower_thread_priority, initargs=(GROUND_NICE,),
    )
    future = opener.submit(StackSession, stack, client_id=client_id)
    try:
        return future.result()
    except BaseException:
        # a signal's exception here leaves the opener running: the session it may still make is closed
        # once made (nobody else will hold it), so its zenoh session and keepalive do not outlive it
        future.add_done_callback(_close_unclaimed)
        raise
    finally:
        opener.shutdown(wait=False)


def _close_unclaimed(future: concurrent.futures.Future) -> None:
    """Close the clients of a session made for a caller that is gone (its stack is stopped apart)."""
    if not future.cancelled() and future.exception() is None:
        _close_clients(future.result())


def _close_clients(session: StackSession) -> None:
    for client in (session.conductor, session.buddy_client):
        with contextlib.suppress(Exception):
            client.close()


def stack_dir_prefix(plant: str, pid: int) -> str:
    """The name a stack folder of worker process `pid` begins with (in the temp folder): a worker killed
    (by its nanny, the OOM killer) cannot remove its own; the stale sweep at every command's start and
    `vstb clean` remove those whose pid is dead (procedures.interrupt.sweep_stale)."""
    return f"{STACK_DIR_PREFIX}{plant}-{pid}-"


def _start_stack(plant: str, run_id: int, ticket: _Ticket | None = None) -> KeptStack:
    """A new stack for `plant` in a folder of its own, with its session; tried twice. RunAbandoned
    once stop_live_stacks ran under the run (`ticket`): no new stack for it."""
    reason = ""
    for attempt in (1, 2):
        work_dir = Path(tempfile.mkdtemp(prefix=stack_dir_prefix(plant, os.getpid())))
        stack = nominal_stack(plant, work_dir)
        with _LIVE_LOCK:  # with the check: a stop_live_stacks either sees this stack or refused it
            if ticket is not None and _abandoned(ticket):
                shutil.rmtree(work_dir, ignore_errors=True)
                raise RunAbandoned(ABANDONED_REASON)
            _LIVE_STACKS.add(stack)
        STACKS_STARTED[0] += 1
        try:
            stack.start()
            session = _open_ground_session(stack, client_id=f"montecarlo-{plant}")
            assert stack.log_path is not None
            return KeptStack(session, LogTail(stack.log_path), work_dir, plant)
        except (StackError, ProcedureError, OSError) as exc:
            _discard_stack(stack, work_dir)
            reason = f"the stack did not come up (attempt {attempt}) for run {run_id}: {exc}"
        except BaseException:  # a signal's exception (Interrupted, KeyboardInterrupt): nothing is left
            _discard_stack(stack, work_dir)
            raise
    raise StackStartError(reason)


def _discard_stack(stack: Stack, work_dir: Path) -> None:
    """Stop a stack that did not become a kept one and remove its folder, whatever interrupts the stop."""
    try:
        stack.stop()
    finally:
        with _LIVE_LOCK:
            _LIVE_STACKS.discard(stack)
        shutil.rmtree(work_dir, ignore_errors=True)


def _wheel_deg(telemetry: dict[str, Any] | None) -> float | None:
    value = ((telemetry or {}).get("wear") or {}).get("wheel_deg")
    return float(value) if isinstance(value, int | float) else None


def execute_run(spec: RunSpec, reuse: bool = True, job: str = "") -> dict[str, Any]:
    """Run one (test, draw) pair on this process's kept stack (`reuse`) or on a fresh one that is stopped
    after it; its record (never raises for a failed run). `job`: the job's token (runner.run_task).

    A run whose stack died under it, or that failed for a testbed reason (a stack that did not come up,
    the gateway stopping the rover because the emulator fell silent or its IMU went stale: a starved
    machine, TESTBED_FAILURES) is run once more, on a new stack; `testbed_reruns` and `rerun_because` say
    so. A second testbed failure makes the run
    `inconclusive`: it says nothing about the flight software, and the rates leave it out (the report
    lists it, with its replay command). A run whose stacks stop_live_stacks stopped (an interrupted job)
    is not rerun and starts no stack: inconclusive, its reason says it was interrupted.
    """
    ticket = _ticket(job)
    wall_start = time.monotonic()
    with _RUN_LOCK:
        record = _execute_once(spec, reuse, ticket)
        record["testbed_reruns"], record["rerun_because"] = 0, None
        if _abandoned(ticket):
            _mark_abandoned(record)
        elif testbed_failed(record) or record["stack_died"]:
            first = record["reason"] if not record["stack_died"] else f"the stack died: {record['reason']}"
            stacks = record["stacks_started"]
            _drop_kept(spec.plant)  # a testbed that failed once is not trusted with the rerun
            record = _execute_once(spec, reuse, ticket)
            record["testbed_reruns"], record["rerun_because"] = 1, first
            record["stacks_started"] += stacks
            if _abandoned(ticket):
                _mark_abandoned(record)
    record["inconclusive"] = testbed_failed(record) or record["stack_died"] or _abandoned(ticket)
    record["wall_s"] = time.monotonic() - wall_start
    return record


def _mark_abandoned(record: dict[str, Any]) -> None:
    """The record of a run whose stacks were stopped under it: interrupted, whatever it saw then."""
    seen = record["reason"]
    if not seen.startswith(ABANDONED_REASON):
        record["reason"] = ABANDONED_REASON + (f" (it saw: {seen})" if seen else "")
    record["passed"] = False


def _execute_once(spec: RunSpec, reuse: bool, ticket: _Ticket) -> dict[str, Any]:
    """One attempt at a run (execute_run's body)."""
    wall_start = time.monotonic()
    test = jittered(spec.test, spec.draw)
    record: dict[str, Any] = {
        "run_id": spec.run_id,
        "seed": spec.draw.seed,
        "test_id": test.test_id,
        "scenario_id": test.scenario_id,
        "plant": spec.plant,
        "terrain": spec.draw.terrain_kind,
        "region": goal_region(spec.test.goal_rover_m) if spec.test.goal_rover_m else None,
        "draw": spec.draw.as_dict(),
        "draw_fields_applied": draw_fields_used(spec.plant),
        "goal_rover": test.goal_rover_m.as_list() if test.goal_rover_m else None,
        "passed": False,
        "reason": "",
        "truth_pose": None,
        "pointing_error_rad": None,
        "position_error_m": None,
        "steer_deg": None,
        "steer_cmd_deg": None,
        "steer_min_deg": None,
        "wheel_deg": None,
        "sim_s": 0.0,
        "wall_s": 0.0,
        "log": None,
        "mcap": None,
        "stacks_started": 0,
        "stack_died": False,
        "stack_run": 0,
    }
    if _abandoned(ticket):  # its job was interrupted before it began here
        record["reason"] = ABANDONED_REASON
        return record
    kept = _KEPT.get(spec.plant) if reuse else None
    try:
        if kept is None:
            try:
                kept = _start_stack(spec.plant, spec.run_id, ticket)
            except (StackStartError, RunAbandoned) as exc:
                record["reason"] = str(exc)
                record["wall_s"] = time.monotonic() - wall_start
                return record
            record["stacks_started"] = 1
            with _LIVE_LOCK:
                abandoned = _abandoned(ticket)  # stopped while it started: a stack nobody would stop
                if reuse and not abandoned:
                    _KEPT[spec.plant] = kept
            if abandoned:
                kept.discard()
                record["reason"] = ABANDONED_REASON
                return record
        return _run_on(kept, spec, test, record, reuse, wall_start)
    except BaseException:
        # interrupted (a signal's exception: a --replay's Ctrl-C) or a bug: a stack no longer kept has
        # nobody else to stop it and remove its folder
        with _LIVE_LOCK:
            orphan = kept is not None and _KEPT.get(spec.plant) is not kept
        if orphan:
            kept.discard()
        raise


def _run_on(kept: KeptStack, spec: RunSpec, test: TestCase, record: dict[str, Any], reuse: bool,
            wall_start: float) -> dict[str, Any]:
    """The run on `kept` (stopped after it unless `reuse` and it is well); its record filled in."""
    session = kept.session
    session.reset_request = reset_request(spec)
    kept.tail.skip()  # what earlier runs logged is not this run's
    start_ns = time.time_ns()
    kept.runs += 1
    record["stack_run"] = kept.runs
    try:
        wheel_start = _wheel_deg(session.conductor.telemetry)
        result = TestRunner(session).run(test, spec.scenario_title)
        wheel_end = _wheel_deg(session.conductor.telemetry)
    finally:
        # a dead stack is not kept, nor one whose conductor lost its authority (and the pace with it):
        # the next run starts a new one
        died = not session.alive() or session.conductor.authority_lost is not None
        if died or not reuse:
            with _LIVE_LOCK:
                if _KEPT.get(spec.plant) is kept:
                    del _KEPT[spec.plant]
            kept.stop()
    record["stack_died"] = died
    record["passed"] = result.passed
    record["reason"] = result.reason
    record["truth_pose"] = result.truth_pose
    record["sim_s"] = result.sim_s
    obs = result.observation
    if obs is not None and obs.goal_truth is not None:
        end = test.expect.get("points")
        if end not in ("front", "rear"):
            end = "rear" if float(test.args.get("arc_length_m", 1.0)) < 0 else "front"
        record["pointing_error_rad"] = pointing_error_rad(obs.end_truth, obs.goal_truth, end)
        record["position_error_m"] = math.hypot(obs.end_truth.x - obs.goal_truth.x,
                                                obs.end_truth.y - obs.goal_truth.y)
    steer = result.steer or {}
    record["steer_deg"] = steer.get("measured_deg")
    record["steer_cmd_deg"] = steer.get("commanded_deg")
    record["steer_min_deg"] = steer.get("minimum_deg")
    if wheel_start is not None and wheel_end is not None:
        record["wheel_deg"] = wheel_end - wheel_start
    record["log"] = result.log
    if not result.passed:
        with contextlib.suppress(Exception):  # a log that cannot be read must not lose the verdict
            live = reuse and not died
            records = _records_until_verdict(kept.tail, start_ns) if live else kept.tail.take()
            record["mcap"] = run_log(records, kept.tail, since_ns=start_ns)
    if died or not reuse:
        kept.remove()
    record["wall_s"] = time.monotonic() - wall_start
    return record


def _records_until_verdict(tail: LogTail, start_ns: int) -> bytes:
    """The live log's new records, taken until the run's verdict (logged at or after `start_ns`) is among
    them, and so every record of the run; at most LOG_FLUSH_WAIT_S of wall (a verdict that never came)."""
    parts = [tail.take()]
    deadline = time.monotonic() + LOG_FLUSH_WAIT_S
    # the verdicts channel is in the log from its first verdict on (the recorder writes a channel when it
    # is first used), so look it up again after every read
    while not logged_since(parts[-1], tail.channel_ids(VERDICT_TOPIC), start_ns) and \
            time.monotonic() < deadline:
        time.sleep(LOG_POLL_S)
        parts.append(tail.take())
    return b"".join(parts)


def draw_fields_used(plant: str) -> list[str]:
    """The draw's fields that reach the emulator on this plant (for the report)."""
    fields = [f.name for f in dataclasses.fields(Draw) if f.name not in ("seed", "run_index")]
    return [f for f in fields if plant == "kinematic" or f not in PLANT_ONLY_FIELDS]
