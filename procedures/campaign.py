"""The V&V campaign: run every test of a matrix against the emulator, end to end through the gateway.

Tests run one after another on one stack, as in the Mars Yard: before each leg the test buddies walk
the umbilical's anchor to the rover, and the conductor places the goal relative to the rover's
reported pose. A scenario marked `own_stack` (faults, obstacles) runs each test on a fresh stack so
what it breaks does not leak into the next test. With `jobs > 1` each worker has its own stacks and
takes whole scenarios from a shared queue.

    result = run_campaign("procedures/matrices/default.toml", "out/campaign", plant="kinematic", jobs=2)
    result.summary  # {"total": 73, "passed": 73, "failed": 0}
"""

from __future__ import annotations

import math
import queue
import threading
import time
from pathlib import Path
from typing import Any

from firmware_model.geometry import STEERED, TOP_SPEED_M_S, WHEEL_POSITION_M, wrap_angle
from gateway.stack import Stack, StackError
from logs.paths import check_out_dir
from procedures.actions import perform, walk_anchor
from procedures.api import ENDINGS, MotionAssertionError, ProcedureFailure
from procedures.cases import TestCase
from procedures.errors import ProcedureArgumentError, ProcedureError
from procedures.expectations import Check, Observation, SteerUse, evaluate
from procedures.frames import Pose, SitePoint, rover_to_site
from procedures.interrupt import Interrupted, as_interrupted, stop_stacks
from procedures.matrix import DEFAULT_MATRIX, Matrix, Scenario, load_matrix
from procedures.report import write_reports
from procedures.results import CampaignResult, ProgressCallback, ProgressUpdate, TestResult
from procedures.session import GATEWAY_ARGS, SIM_ARGS, StackSession
from wire.transport import BusSpecError, parse_spec
from wire.zenoh_auth import AuthFile

CORNER_RADIUS_M = max(math.hypot(*WHEEL_POSITION_M[wheel]) for wheel in STEERED)
"""The corner wheels' distance from the turn-in-place axis (m): the farthest wheels, so at top speed
they set the fastest turn in place."""
TURN_IN_PLACE_RATE_RAD_S = TOP_SPEED_M_S / CORNER_RADIUS_M
"""Yaw rate of a turn in place with the corner wheels at top speed."""
BUDGET_MARGIN_SIM_S = 120.0
"""Fixed part of a command's default sim-time budget: steering into the arc or turn configuration,
re-planning and stopping, with room to spare. The budget only has to catch a command that never ends,
so it errs long: a slow pass says more than a timeout."""
BUDGET_DRIVE_FACTOR = 3.0
"""A drive is budgeted three times its length at top speed: slip, steering stops and re-plans slow it."""
BUDGET_TURN_FACTOR = 1.5
"""ARC_TO with zero distance may turn in place up to half a turn; that turn is budgeted 1.5 times over."""
SETTLE_S = 1.0
"""Sim time to watch after a command ends (or is rejected) before the final pose is taken."""
LATCH_PROBE = ("ARC", {"arc_length_m": 0.5, "delta_heading_rad": 0.0})
"""The command a conductor tries while the panic latch is set (it must be rejected)."""
LOST_EVENT_S = 5.0
"""Sim seconds a command may be absent from telemetry before its missing ending event counts as lost."""
STEP_TIMEOUT_SIM_S = 30.0
"""Sim-time budget of a step that takes a few ticks: NAV_GOAL completing, the wheels stopping."""
IDLE_TIMEOUT_SIM_S = 60.0
"""Sim-time budget between legs for the rover to be idle (a command left running ends by then)."""


def timeout_sim_s(test: TestCase) -> float:
    """The sim-time budget for a test's command to end: the matrix's, or 3x the drive plus margins."""
    if test.timeout_sim_s is not None:
        return test.timeout_sim_s
    length = test.args.get("arc_length_m", 0.0)
    length = abs(float(length)) if isinstance(length, int | float) and not isinstance(length, bool) else 0.0
    half_turn_s = math.pi / TURN_IN_PLACE_RATE_RAD_S
    drive_s = length / TOP_SPEED_M_S
    return BUDGET_MARGIN_SIM_S + BUDGET_DRIVE_FACTOR * drive_s + BUDGET_TURN_FACTOR * half_turn_s


# ---- one test ---------------------------------------------------------------------------------------


class TestRunner:
    """Runs one TestCase on a StackSession and judges it against the matrix's predicates."""

    __test__ = False

    def __init__(self, session: StackSession) -> None:
        self.session = session
        self.tc = session.conductor

    # -- between legs ---------------------------------------------------------------------------------

    def prepare_leg(self) -> list[str]:
        """Between legs: let a command left running end, reset the testbed to its start state (the
        same whatever ran before: see StackSession.reset_testbed), walk the anchor to the rover."""
        tc = self.tc
        tc.await_idle(timeout_sim_s=IDLE_TIMEOUT_SIM_S)
        self.session.reset_testbed()
        walk_anchor(self.session, {}, tc.truth_pose())
        return []

    # -- the test -------------------------------------------------------------------------------------

    def run(self, test: TestCase, scenario_title: str) -> TestResult:
        tc = self.tc
        wall_start = time.monotonic()
        sim_start = 0.0  # the testbed reset starts every test's run at sim time 0
        notes: list[str] = []
        observation: Observation | None = None
        goal_site: SitePoint | None = None
        reason = ""
        checks: list[Check] = []
        try:
            notes += self.prepare_leg()
            counters = self.session.repeatability_counters()
            observation, goal_site = self._drive(test, notes)
            checks = evaluate(test, observation)
            failed = [c for c in checks if not c.passed]
            reason = "; ".join([str(c) for c in failed] + self._not_repeatable(counters))
            if reason:
                reason += f"; log: {self.session.log_path}"
        except ProcedureError as exc:
            reason = f"procedure step failed: {exc}"
        except Exception as exc:  # a bug or a dead stack must fail this test, not the campaign
            reason = f"procedure step failed: {type(exc).__name__}: {exc}; log: {self.session.log_path}"
        finally:
            for action in test.teardown:
                try:
                    perform(action, self.session, tc.truth_pose(), notes)
                except Exception as exc:  # noqa: BLE001 - teardown is best effort, recorded in the notes
                    notes.append(f"teardown {action.action} failed: {exc}")
        passed = bool(checks) and all(c.passed for c in checks) and not reason
        try:
            tc.settle()  # the end is read on the held tick, the same in every run of the seed
        except ProcedureError as exc:
            notes.append(f"end not settled: {exc}")
        result = TestResult(
            test=test,
            scenario_title=scenario_title,
            passed=passed,
            reason=reason,
            checks=checks,
            observation=observation,
            goal_site=goal_site,
            log=self.session.log_path,
            sim_s=(tc.sim_time_s or 0.0) - sim_start,
            wall_s=time.monotonic() - wall_start,
        )
        if observation is not None:
            observation.notes.extend(notes)
        try:
            tc.publish_verdict(
                {
                    "test": test.test_id,
                    "passed": passed,
                    "reason": reason,
                    "table": test.table,
                    "scenario": test.scenario,
                    "name": test.name,
                    "truth_pose": result.truth_pose,
                }
            )
        except Exception as exc:  # a verdict that cannot be published is still in report.json
            notes.append(f"verdict not published: {exc}")
        return result

    def _not_repeatable(self, before: dict[str, int]) -> list[str]:
        """Why this test's run cannot be the same as another run of its seed, if it cannot: a late
        IMU packet or a missed lockstep tick (the loaded machine's, not the rover's). Counted as a
        failure, so the soak sees it, rather than a pass that would not repeat."""
        after = self.session.repeatability_counters()
        slips = {k: after[k] - before[k] for k in before if after[k] > before[k]}
        return [f"not repeatable: {', '.join(f'{k} +{v}' for k, v in slips.items())} during the test "
                "(wall-clock waits ran out, or publications were lost, on a loaded machine)"] if slips else []

    def _await_ending(self, command_id: int, mark: int, budget_s: float) -> dict[str, Any]:
        """The command's ending event; fail early, saying so, when telemetry shows it over but no event came.

        A publication can be lost between the gateway and us under load; the gateway's MCAP still has
        it. Waiting out the whole budget would hide that, so a command absent from telemetry's active
        command and queue for LOST_EVENT_S of sim time ends the wait with a ProcedureFailure.
        """
        tc = self.tc
        gone_since: list[float] = []

        def ended_or_lost() -> dict[str, Any] | str | None:
            for event in tc.events[mark:]:
                if event.get("kind") in ENDINGS and event.get("command_id") == command_id:
                    return event
            telemetry = tc.telemetry or {}
            active = telemetry.get("active") or {}
            queued = {q.get("id") for q in telemetry.get("queue") or [] if isinstance(q, dict)}
            time_s = float(telemetry.get("time_s") or 0.0)
            if active.get("id") == command_id or command_id in queued:
                gone_since.clear()
            elif not gone_since:
                gone_since.append(time_s)
            elif time_s - gone_since[0] >= LOST_EVENT_S:
                return "lost"
            return None

        result = tc.wait_until(f"await the end of command {command_id}", ended_or_lost, budget_s)
        if isinstance(result, dict):
            return result
        raise ProcedureFailure(
            f"await the end of command {command_id}",
            "its completed/faulted/rejected event",
            f"no event, though telemetry shows no such active or queued command since sim "
            f"{gone_since[0]:.2f} s "
            "(the event was lost between the gateway and the conductor; the gateway's MCAP has it)",
            tc.log_path,
        )

    def _drive(self, test: TestCase, notes: list[str]) -> tuple[Observation, SitePoint | None]:
        """Place the goal, run the setup, send the command, follow it to its end and watch the rover
        settle; what was seen, and the NAV_GOAL sent (None without a goal)."""
        tc = self.tc
        start_truth, start_estimate = tc.synced_poses()
        start_odometer = _odometer(tc.telemetry)
        start_telemetry = tc.telemetry
        trace_start = len(tc.truth_trace)
        goal_site, goal_truth = self._place_goal(test, start_estimate, start_truth)
        for action in test.setup:
            perform(action, self.session, start_truth, notes)
        mark = tc.mark()
        if test.during:  # the clock holds mid-command too, so each step lands on a repeatable tick
            tc.hold_while_busy(True)
        try:
            reply = tc.send(test.command, test.args)
            if reply.accepted:
                assert reply.command_id is not None
                self._during(test, reply.command_id, mark, start_truth, notes)
        finally:
            if test.during:
                tc.hold_while_busy(False)
        ending: dict[str, Any] | None = None
        stop_latency: float | None = None
        latched_probe: str | None = None
        if reply.accepted:
            assert reply.command_id is not None
            ending = self._await_ending(reply.command_id, mark, timeout_sim_s(test))
            stop_latency = self._stop_latency(test, ending)
            latched_probe = self._probe_latch(test)
        no_motion_error = self._settle(test, moving=reply.accepted)
        end_truth, end_estimate = tc.synced_poses()
        trace = tc.truth_trace[trace_start:]
        path_m, max_translation, max_turn = _track_metrics(start_truth, trace)
        vo_fixes = sum(1 for e in tc.events[mark:] if e.get("kind") == "vo_fix")
        observation = Observation(
            reply_status=reply.status,
            reply_reason=reply.reason,
            ending=ending,
            start_truth=start_truth,
            end_truth=end_truth,
            start_estimate=start_estimate,
            end_estimate=end_estimate,
            goal_truth=goal_truth,
            goal_estimate=goal_site,
            path_m=path_m,
            max_translation_m=max_translation,
            max_turn_rad=max_turn,
            stop_latency_s=stop_latency,
            no_motion_error=no_motion_error,
            rejected_while_latched=latched_probe,
            vo_fixes=vo_fixes,
            odometer_m=(
                end_odometer - start_odometer
                if (end_odometer := _odometer(tc.telemetry)) is not None and start_odometer is not None
                else None
            ),
            steer=SteerUse.between(start_telemetry, tc.telemetry),
        )
        return observation, goal_site

    def _place_goal(
        self, test: TestCase, start_estimate: Pose, start_truth: Pose
    ) -> tuple[SitePoint | None, SitePoint | None]:
        """NAV_GOAL at the test's rover-frame goal placed on the onboard estimate, and the same goal
        placed on the truth: (NAV_GOAL sent, truth goal), both None for a test without a goal."""
        if test.goal_rover_m is None:
            return None, None
        goal_site = rover_to_site(test.goal_rover_m, start_estimate)
        goal_truth = rover_to_site(test.goal_rover_m, start_truth)
        reply = self.tc.send_and_assert("NAV_GOAL", {"x_m": goal_site.x, "y_m": goal_site.y})
        assert reply.command_id is not None
        self.tc.await_completion(reply.command_id, timeout_sim_s=STEP_TIMEOUT_SIM_S)
        return goal_site, goal_truth

    def _during(
        self, test: TestCase, command_id: int, mark: int, start_truth: Pose, notes: list[str]
    ) -> None:
        """Perform the `during` actions at their times (sim s after the command was accepted, on the
        clock held by `hold_while_busy`) unless the command ended first."""
        if not test.during:
            return
        tc = self.tc
        budget = timeout_sim_s(test)
        accepted = tc.await_event(kind="accepted", command_id=command_id, start=mark,
                                  timeout_sim_s=STEP_TIMEOUT_SIM_S)
        accepted_at = float(accepted.get("time_s") or 0.0)

        def ended() -> dict[str, Any] | None:
            for event in tc.events[mark:]:
                if event.get("kind") in ENDINGS and event.get("command_id") == command_id:
                    return event
            return None

        for action in sorted(test.during, key=lambda a: a.at_s or 0.0):
            due = accepted_at + (action.at_s or 0.0)
            tc.wait_until(
                f"wait for sim {due:.1f} s to {action.action}",
                lambda due=due: ended() or (tc.sim_time_s is not None and tc.sim_time_s >= due),
                budget,
            )
            if ended():
                notes.append(f"{action.action} at +{action.at_s} s not performed: the command had ended")
                break
            perform(action, self.session, start_truth, notes)

    def _stop_latency(self, test: TestCase, ending: dict[str, Any]) -> float | None:
        """Sim time from the ending (the interruption) to every wheel stopped, if the test asks for it."""
        if "stops_within_s" not in test.expect:
            return None
        interrupted_at = float(ending.get("time_s") or self.tc.sim_time_s or 0.0)
        stopped_at = self.tc.await_stopped(timeout_sim_s=STEP_TIMEOUT_SIM_S, since_s=interrupted_at)
        return max(0.0, stopped_at - interrupted_at)

    def _probe_latch(self, test: TestCase) -> str | None:
        """The reply to LATCH_PROBE ('status: reason' or 'accepted'), if the test asks for it."""
        if test.expect.get("rejected_while_latched") is None:
            return None
        probe = self.tc.send(*LATCH_PROBE)
        return f"{probe.status}: {probe.reason}" if not probe.accepted else "accepted"

    def _settle(self, test: TestCase, moving: bool) -> str | None:
        """After the command: the no-motion watch if the test asks for one (why it failed, or None), else
        wait for the wheels to stop (when the command was accepted) and SETTLE_S more."""
        tc = self.tc
        if "no_motion_s" in test.expect:
            try:
                tc.assert_no_motion(float(test.expect["no_motion_s"]), tol_m=test.tolerances["motion_tol_m"])
            except MotionAssertionError as exc:
                return exc.seen
            return None
        if moving:
            tc.await_stopped(timeout_sim_s=STEP_TIMEOUT_SIM_S)
        tc.wait_sim_s(SETTLE_S)
        return None


def _odometer(telemetry: dict[str, Any] | None) -> float | None:
    """The onboard odometer (m of wheel travel along the path) from telemetry, if it carries one."""
    value = (telemetry or {}).get("odometer_m")
    return float(value) if isinstance(value, int | float) else None


def _track_metrics(start: Pose, trace: list[tuple[float, float, float, float]]) -> tuple[float, float, float]:
    """Path length, largest distance from the start and largest heading change along a truth track."""
    path = 0.0
    max_translation = 0.0
    max_turn = 0.0
    previous = (start.x, start.y)
    for _, x, y, heading in trace:
        path += math.hypot(x - previous[0], y - previous[1])
        previous = (x, y)
        max_translation = max(max_translation, math.hypot(x - start.x, y - start.y))
        max_turn = max(max_turn, abs(wrap_angle(heading - start.heading)))
    return path, max_translation, max_turn


# ---- the campaign -----------------------------------------------------------------------------------


def _failed(test: TestCase, title: str, reason: str, log: str) -> TestResult:
    return TestResult(
        test=test,
        scenario_title=title,
        passed=False,
        reason=reason,
        checks=[],
        observation=None,
        goal_site=None,
        log=log,
        sim_s=0.0,
        wall_s=0.0,
    )


class _Worker:
    """One worker: its stacks, one after another, and the scenarios it takes from the queue."""

    def __init__(self, index: int, campaign: _Campaign) -> None:
        self.index = index
        self.campaign = campaign
        self.shared: StackSession | None = None
        self.stacks_started = 0

    def _open(self) -> StackSession:
        c = self.campaign
        self.stacks_started += 1
        name = f"w{self.index}-s{self.stacks_started:02d}"
        stack = Stack(
            plant=c.plant,
            terrain=c.matrix.terrain,
            seed=c.seed,
            run_dir=c.out_dir / "runs" / name,
            log_dir=c.out_dir / "logs",
            gateway_args=GATEWAY_ARGS,
            sim_args=SIM_ARGS,
            can=c.can,
            auth=c.auth,
        )
        stack.start()
        try:
            session = StackSession(stack, client_id=f"conductor-{name}")
        except BaseException:
            stack.stop()
            raise
        c.add_log(session.log_path)
        return session

    def _close(self, session: StackSession | None) -> None:
        if session is not None:
            session.close()  # its sim time is counted per test: each test's run starts at 0

    def run(self) -> None:
        try:
            while True:
                try:
                    scenario = self.campaign.scenarios.get_nowait()
                except queue.Empty:
                    return
                self._run_scenario(scenario)
                if self.campaign.stopping.is_set():
                    return
        finally:
            self._close(self.shared)
            self.shared = None

    def _session_for(self, scenario: Scenario) -> StackSession:
        """A fresh stack for an own_stack scenario, else the worker's shared one (restarted if it died).

        A stack that fails to come up (a StackError, or no telemetry) is retried once: that is the
        testbed failing to boot, not the rover failing a test; the second failure is reported.
        """
        try:
            return self._open_session_for(scenario)
        except (StackError, ProcedureError, OSError):
            return self._open_session_for(scenario)

    def _open_session_for(self, scenario: Scenario) -> StackSession:
        if scenario.own_stack:
            return self._open()
        if self.shared is not None and not self.shared.alive():
            self._close(self.shared)
            self.shared = None
        if self.shared is None:
            self.shared = self._open()
        return self.shared

    def _run_scenario(self, scenario: Scenario) -> None:
        for test in scenario.tests:
            if self.campaign.stopping.is_set():
                return
            self.campaign.started(test)
            session: StackSession | None = None
            try:
                session = self._session_for(scenario)
                result = TestRunner(session).run(test, scenario.title)
            except (StackError, ProcedureError, OSError) as exc:
                log = session.log_path if session is not None else "no stack"
                result = _failed(test, scenario.title, f"could not run the test: {exc}", log)
                if session is not None and session is self.shared:
                    self._close(self.shared)
                    self.shared = None
            finally:
                if scenario.own_stack:
                    self._close(session)
            self.campaign.add_sim_s(result.sim_s)
            self.campaign.finished(result)


class _Campaign:
    """Shared state of the workers: the scenario queue, results, logs, progress (all under one lock)."""

    def __init__(
        self, matrix: Matrix, out_dir: Path, plant: str, seed: int, progress: ProgressCallback | None,
        can: str | None = None, auth: str | None = None,
    ):
        self.matrix, self.out_dir, self.plant, self.seed = matrix, out_dir, plant, seed
        self.progress = progress
        self.can = can
        self.auth = auth
        self.scenarios: queue.Queue[Scenario] = queue.Queue()
        for scenario in matrix.scenarios:
            self.scenarios.put(scenario)
        self.total = len(matrix.tests)
        self.results: list[TestResult] = []
        self.logs: list[str] = []
        self.sim_s = 0.0
        self._lock = threading.Lock()
        self.stopping = threading.Event()  # interrupted: take no scenario, keep no result from now on

    def stop_taking(self) -> list[TestResult]:
        """Interrupted: no worker takes another test, later results (the fallout of stopping the stacks)
        are not kept; the results finished until now."""
        with self._lock:
            self.stopping.set()
            kept = list(self.results)
        while True:
            try:
                self.scenarios.get_nowait()
            except queue.Empty:
                return kept

    def add_log(self, path: str) -> None:
        with self._lock:
            self.logs.append(path)

    def add_sim_s(self, sim_s: float) -> None:
        with self._lock:
            self.sim_s += sim_s

    def started(self, test: TestCase) -> None:
        with self._lock:
            done = len(self.results)
        if self.progress is not None:
            self.progress(ProgressUpdate(done, self.total, test.test_id))

    def finished(self, result: TestResult) -> None:
        with self._lock:
            if self.stopping.is_set():
                return
            self.results.append(result)
            done = len(self.results)
        if self.progress is not None:
            self.progress(ProgressUpdate(done, self.total, result.test.test_id, result))


def run_campaign(
    matrix_path: str | Path | None = None,
    out_dir: str | Path = "out/campaign",
    plant: str = "physics",
    jobs: int = 1,
    seed: int = 0,
    progress: ProgressCallback | None = None,
    only: list[str] | None = None,
    can: str | None = None,
    auth: str | None = None,
) -> CampaignResult:
    """Run a matrix (default: the paper's Tables 3 and 4 plus section 6) and write its reports.

    Starts its own stacks (`jobs` workers, each with its own; `can` a bus spec such as
    "socketcan:can0" for all of them, default the Stack's choice), writes `out_dir/report.json`,
    `report.md` and `junit.xml` next to the MCAP logs in `out_dir/logs`, and returns the result.
    MatrixError for a bad matrix or `only`, ProcedureArgumentError for an `out_dir` that is a file or a
    `can` spec that does not parse, before any stack starts; test failures are in the result, never raised.
    `auth` (an --auth file, wire.zenoh_auth) makes every stack's zenoh router require sign-in; the
    conductor signs in as the file's first conductor.
    On SIGINT/SIGTERM (procedures.interrupt) or KeyboardInterrupt: every stack is stopped, the tests
    finished until then are written as a report marked `interrupted`, and Interrupted is raised with
    `report` set to report.json.
    """
    if jobs < 1:
        raise ProcedureArgumentError(f"jobs must be >= 1, got {jobs}")
    matrix = load_matrix(matrix_path or DEFAULT_MATRIX).select(only)
    out = check_out_dir(out_dir, "--out", ProcedureArgumentError)
    if can is not None and can != "auto":  # the wire's own parser, before any stack starts
        try:
            parse_spec(can)
        except BusSpecError as exc:
            raise ProcedureArgumentError(f"--can {can}: {exc}") from None
    if auth is not None:
        AuthFile.load(auth)  # a bad file is a usage error before any stack starts
    out.mkdir(parents=True, exist_ok=True)
    campaign = _Campaign(matrix, out, plant, seed, progress, can=can, auth=auth)
    wall_start = time.monotonic()
    workers = [_Worker(i + 1, campaign) for i in range(min(jobs, len(matrix.scenarios)) or 1)]
    # daemon: after an interrupt a worker may still be in a wait on its stopped stack; it must not hold
    # the process open (its results are no longer kept)
    threads = [threading.Thread(target=w.run, name=f"campaign-worker-{w.index}", daemon=True)
               for w in workers]
    try:
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
    except (Interrupted, KeyboardInterrupt) as exc:
        interrupted = as_interrupted(exc)
        done = campaign.stop_taking()
        stop_stacks(interrupted)
        result = _campaign_result(campaign, jobs, done, wall_start, interrupted=interrupted.signal_name)
        interrupted.report = result.reports["json"]
        raise interrupted from None
    return _campaign_result(campaign, jobs, campaign.results, wall_start)


def _campaign_result(
    campaign: _Campaign,
    jobs: int,
    results: list[TestResult],
    wall_start: float,
    interrupted: str | None = None,
) -> CampaignResult:
    """The CampaignResult in matrix order, with its reports written."""
    order = {t.test_id: i for i, t in enumerate(campaign.matrix.tests)}
    result = CampaignResult(
        matrix=campaign.matrix,
        plant=campaign.plant,
        seed=campaign.seed,
        jobs=jobs,
        out_dir=campaign.out_dir,
        results=sorted(results, key=lambda r: order[r.test.test_id]),
        logs=list(campaign.logs),
        wall_s=time.monotonic() - wall_start,
        sim_s=campaign.sim_s,
        interrupted=interrupted,
    )
    result.reports = write_reports(result)
    return result
