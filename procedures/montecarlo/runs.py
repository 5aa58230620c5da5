"""One Monte Carlo run: a (test, draw) pair, on a stack of its own started from the draw's state.

A run is plain data (`RunSpec`: the test case itself, its draw, the plant) so a Dask worker needs no
file of the client's; `execute_run` is what a worker calls. It starts a fresh stack on the draw's
terrain, seed, start heading, cable, gyro and (kinematic plant) calibration errors, runs the test with
the campaign's `TestRunner` on the goal moved by the draw's jitter, and returns a JSON-able record
with the verdict, the truth pose, the pointing and position errors and the steer and wheel use. The
MCAP of a failed run comes back in the record (`mcap` bytes) so the client can keep it.

    specs = plan_runs(select_tests(matrix), dispersions, runs=200, seed=1, plant="kinematic")
    record = execute_run(specs[17], Path("/tmp/run-17"))
"""

from __future__ import annotations

import atexit
import contextlib
import dataclasses
import math
import multiprocessing.util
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
from procedures.matrix import Matrix
from procedures.montecarlo.dispersions import Dispersions, Draw
from procedures.session import GATEWAY_ARGS, StackSession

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
TESTBED_FAILURES = ("the stack did not come up", "testbed silent", "imu_stale")
"""Reasons that say the testbed failed, not the rover: a stack that did not start, and the gateway's
faults when the emulator stops answering or its IMU packets stop coming (gateway.tick's reasons;
procedures meet the gateway only on zenoh, so the text is matched here). With no fault injected (Monte
Carlo injects none) they come from a starved machine. Such a run is rerun once, then inconclusive."""
LOCKSTEP_WAIT_S = 4.0
"""Wall seconds the emulator waits for the gateway's tick, and the gateway for a tick's IMU packet (defaults
0.5 and 1 s). At load 40 here the defaults were missed now and then: the plant stepped on the old
setpoints, and a run's truth pose moved by 0.1 mm between repeats. A batch job wants the same run every
time; below the gateway's 5 s silence bound, a dead process is still caught."""
START_TIMEOUT_S = 180.0
"""A run's stack start bound: at load 45 on two cores the gateway's imports alone passed the default 60 s."""


def testbed_failed(record: dict[str, Any]) -> bool:
    """True for a failed run whose reason is the testbed's, not the rover's (TESTBED_FAILURES)."""
    return not record["passed"] and any(text in (record["reason"] or "") for text in TESTBED_FAILURES)
PLANT_ONLY_FIELDS = ("slip", "sand_slip", "wheel_radius_error", "steer_offset_rad")
"""Draw fields the kinematic plant takes; the physics plant slips by itself and has no calibration errors."""


_LIVE_STACKS: set[Stack] = set()
_LIVE_LOCK = threading.Lock()


def stop_live_stacks() -> None:
    """Stop every stack a run of this process still has: a worker closing (its cluster shut down, the
    client interrupted) abandons the task's thread, and the stack's processes would outlive it."""
    with _LIVE_LOCK:
        stacks = list(_LIVE_STACKS)
        _LIVE_STACKS.clear()
    for stack in stacks:
        with contextlib.suppress(Exception):
            stack.stop()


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


def stack_for(spec: RunSpec, run_dir: Path) -> Stack:
    """The stack of a run, started from its draw's state (exact floats, so a replay is the same run)."""
    d = spec.draw
    sim_args = [
        f"--lockstep-timeout={LOCKSTEP_WAIT_S!r}",
        "--gyro-bias=" + ",".join(repr(v) for v in d.gyro_bias_rad_s),
        f"--gyro-noise={d.gyro_noise_rad_s!r}",
    ]
    if spec.plant == "kinematic":
        sim_args += [
            f"--slip={d.slip!r}",
            f"--sand-slip={d.sand_slip!r}",
            f"--wheel-radius-error={d.wheel_radius_error!r}",
            "--steer-offset=" + ",".join(repr(v) for v in d.steer_offset_rad),
        ]
    return Stack(
        plant=spec.plant,
        terrain=d.terrain,
        seed=d.terrain_seed,
        start_pose=(0.0, 0.0, d.start_heading_rad),
        cable_length_m=d.umbilical_length_m,
        sim_args=sim_args,
        gateway_args=[*GATEWAY_ARGS, f"--imu-wait={LOCKSTEP_WAIT_S!r}"],
        run_dir=run_dir,
        log_dir=run_dir,
        start_timeout_s=START_TIMEOUT_S,
    )


def _wheel_deg(telemetry: dict[str, Any] | None) -> float | None:
    value = ((telemetry or {}).get("wear") or {}).get("wheel_deg")
    return float(value) if isinstance(value, int | float) else None


def execute_run(spec: RunSpec, run_dir: Path) -> dict[str, Any]:
    """Run one (test, draw) pair on a fresh stack in `run_dir`; its record (never raises for a failed run).

    A stack that does not come up is retried once (the testbed failing to boot, not the rover failing);
    a second failure is the run's verdict, with the reason. Likewise a run whose gateway stopped the
    rover because the emulator fell silent or its IMU went stale (a starved machine: lockstep makes the
    rerun the same run) is run once more; `testbed_reruns` and `rerun_because` say so. A second testbed
    failure makes the run `inconclusive`: it says nothing about the flight software, and the rates leave
    it out (the report lists it, with its replay command).
    """
    wall_start = time.monotonic()
    record = _execute_once(spec, run_dir / "attempt-1")
    record["testbed_reruns"], record["rerun_because"] = 0, None
    if testbed_failed(record):
        first = record["reason"]
        record = _execute_once(spec, run_dir / "attempt-2")
        record["testbed_reruns"], record["rerun_because"] = 1, first
    record["inconclusive"] = testbed_failed(record)
    record["wall_s"] = time.monotonic() - wall_start
    return record


def _execute_once(spec: RunSpec, run_dir: Path) -> dict[str, Any]:
    """One attempt at a run (execute_run's body)."""
    run_dir.mkdir(parents=True, exist_ok=True)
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
        "plant_errors_applied": spec.plant == "kinematic",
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
    }
    session: StackSession | None = None
    for attempt in (1, 2):
        stack = stack_for(spec, run_dir / f"stack-{attempt}")
        with _LIVE_LOCK:
            _LIVE_STACKS.add(stack)
        try:
            stack.start()
            session = StackSession(stack, client_id=f"montecarlo-{spec.run_id}")
            break
        except (StackError, ProcedureError, OSError) as exc:
            stack.stop()
            with _LIVE_LOCK:
                _LIVE_STACKS.discard(stack)
            record["reason"] = f"the stack did not come up (attempt {attempt}): {exc}"
    if session is None:
        record["wall_s"] = time.monotonic() - wall_start
        return record
    try:
        wheel_start = _wheel_deg(session.conductor.telemetry)
        result = TestRunner(session).run(test, spec.scenario_title)
        wheel_end = _wheel_deg(session.conductor.telemetry)
    finally:
        record["sim_s"] = session.close()
        with _LIVE_LOCK:
            _LIVE_STACKS.discard(session.stack)
    record["passed"] = result.passed
    record["reason"] = result.reason
    record["truth_pose"] = result.truth_pose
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
    if not result.passed and result.log and Path(result.log).is_file():
        record["mcap"] = Path(result.log).read_bytes()
    record["wall_s"] = time.monotonic() - wall_start
    return record


def draw_fields_used(plant: str) -> list[str]:
    """The draw's fields that reach the emulator on this plant (for the report)."""
    fields = [f.name for f in dataclasses.fields(Draw) if f.name not in ("seed", "run_index")]
    return [f for f in fields if plant == "kinematic" or f not in PLANT_ONLY_FIELDS]

