"""The matrix's predicates, evaluated on what one test observed.

Every check compares the emulator's ground truth (what the rover really did) with the goal placed
the same way relative to the truth pose at the start of the test as NAV_GOAL was placed relative to
the onboard estimate. The tolerances come from the matrix. Each predicate gives a `Check` that says
what was expected and what was seen, so a failed test's reason reads on its own.

`EXPECTATIONS` is the one registry of predicates: for each key a test may put in `expect`, the value
type the matrix must give, the value's constraints, what the test must have for it (a goal, a
numeric arc length) and the function that judges it. The matrix loader checks `expect` tables
against it and `evaluate` runs it; a new predicate is one entry.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from firmware_model.geometry import STEERED, wrap_angle
from procedures.cases import TestCase
from procedures.frames import Pose, SitePoint, pointing_error_rad


@dataclass(frozen=True)
class SteerUse:
    """The steering one test spent, from the model's wear counters in telemetry (deg, 4 corners)."""

    measured_deg: float | None
    """From the steer encoders (telemetry wear.steer_deg, counted through the backlash)."""
    commanded_deg: float | None
    """From the model's steer commands (telemetry wear.steer_cmd_deg)."""
    start_steer_rad: tuple[float, ...] | None
    """The corners' measured angles (rad, geometry.STEERED order) when the test began, None if silent."""

    @classmethod
    def between(cls, start: dict[str, Any] | None, end: dict[str, Any] | None) -> SteerUse:
        """What the counters moved between two telemetry objects, and the corners at the first."""

        def counter(telemetry: dict[str, Any] | None, key: str) -> float | None:
            value = ((telemetry or {}).get("wear") or {}).get(key)
            return float(value) if isinstance(value, int | float) else None

        def moved(key: str) -> float | None:
            a, b = counter(start, key), counter(end, key)
            return None if a is None or b is None else b - a

        by_name = {c.get("name"): c.get("angle_rad") for c in (start or {}).get("steer") or []
                   if isinstance(c, dict)}
        angles = [by_name.get(corner) for corner in STEERED]
        start_steer = (tuple(float(a) for a in angles)
                       if all(isinstance(a, int | float) for a in angles) else None)
        return cls(moved("steer_deg"), moved("steer_cmd_deg"), start_steer)

    def as_dict(self) -> dict[str, Any]:
        return {"measured_deg": self.measured_deg, "commanded_deg": self.commanded_deg,
                "start_steer_rad": None if self.start_steer_rad is None else list(self.start_steer_rad)}


@dataclass
class Observation:
    """What the conductor saw during one test (site frame, m, rad, sim s)."""

    reply_status: str
    """The gateway's immediate answer: accepted or rejected."""
    reply_reason: str
    ending: dict[str, Any] | None
    """The event that ended the command (completed, faulted, rejected), None when rejected at once."""
    start_truth: Pose
    end_truth: Pose
    start_estimate: Pose
    end_estimate: Pose
    goal_truth: SitePoint | None
    """The goal placed relative to the truth start pose, as NAV_GOAL was relative to the estimate."""
    goal_estimate: SitePoint | None
    """The NAV_GOAL sent (site frame, from the onboard estimate)."""
    path_m: float
    """Length of the truth track during the test."""
    max_translation_m: float
    """Largest distance of the truth pose from its start during the test."""
    max_turn_rad: float
    stop_latency_s: float | None = None
    """Sim time from the interruption (panic, fault) to every wheel stopped."""
    no_motion_error: str | None = None
    """Why the no-motion watch failed, None when it held (or was not asked for)."""
    rejected_while_latched: str | None = None
    """The reply to a command sent while the panic latch was set: 'rejected: reason' or 'accepted'."""
    vo_fixes: int = 0
    odometer_m: float | None = None
    """Distance driven by the onboard odometry (telemetry `odometer_m`), None where telemetry has none."""
    steer: SteerUse | None = None
    """The steering the test spent, None where telemetry has no wear counters."""
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        goal_dist = (
            math.hypot(self.end_truth.x - self.goal_truth.x, self.end_truth.y - self.goal_truth.y)
            if self.goal_truth is not None
            else None
        )
        estimate, goal = self.end_estimate, self.goal_estimate
        goal_dist_estimate = (
            math.dist((estimate.x, estimate.y), (goal.x, goal.y)) if goal is not None else None
        )
        return {
            "reply": {"status": self.reply_status, "reason": self.reply_reason},
            "ending": self.ending,
            "start_truth": self.start_truth.as_dict(),
            "truth_pose": self.end_truth.as_dict(),
            "start_estimate": self.start_estimate.as_dict(),
            "estimate_pose": self.end_estimate.as_dict(),
            "goal_truth": self.goal_truth.as_list() if self.goal_truth else None,
            "goal_site": self.goal_estimate.as_list() if self.goal_estimate else None,
            "distance_to_goal_m": goal_dist,
            "distance_to_goal_estimate_m": goal_dist_estimate,
            "pointing_error_estimate_rad": (
                {e: pointing_error_rad(self.end_estimate, self.goal_estimate, e) for e in ("front", "rear")}
                if self.goal_estimate is not None
                else None
            ),
            "path_m": self.path_m,
            "odometer_m": self.odometer_m,
            "steer": None if self.steer is None else self.steer.as_dict(),
            "max_translation_m": self.max_translation_m,
            "max_turn_rad": self.max_turn_rad,
            "stop_latency_s": self.stop_latency_s,
            "no_motion_error": self.no_motion_error,
            "rejected_while_latched": self.rejected_while_latched,
            "vo_fixes": self.vo_fixes,
            "notes": self.notes,
        }


@dataclass(frozen=True)
class Check:
    """One predicate's verdict: its name, pass/fail, and what was expected against what was seen."""

    predicate: str
    passed: bool
    expected: str
    seen: str

    def as_dict(self) -> dict[str, Any]:
        return {
            "predicate": self.predicate,
            "passed": self.passed,
            "expected": self.expected,
            "seen": self.seen,
        }

    def __str__(self) -> str:
        return f"{self.predicate}: expected {self.expected}; seen {self.seen}"


def _deg(angle: float) -> str:
    return f"{math.degrees(angle):+.2f} deg"


def _reason_text(obs: Observation) -> str:
    if obs.reply_status == "rejected":
        return obs.reply_reason
    return str((obs.ending or {}).get("reason") or "")


def _ending_kind(obs: Observation) -> str:
    if obs.reply_status == "rejected":
        return "rejected"
    return str((obs.ending or {}).get("kind") or "none")


def _number_arg(args: dict[str, Any], name: str) -> float:
    value = args.get(name, 0.0)
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else 0.0


@dataclass(frozen=True)
class _View:
    """One frame of judgement: the estimate against NAV_GOAL, or the truth against the goal placed on it."""

    label: str
    start: Pose
    end: Pose
    goal: SitePoint
    position_tol_m: float
    pointing_tol_rad: float

    @property
    def distance_m(self) -> float:
        """From where the rover ended to the goal."""
        return math.dist((self.end.x, self.end.y), (self.goal.x, self.goal.y))

    @property
    def past_goal_line_m(self) -> float:
        """Signed distance past the line through the goal, normal to the start-to-goal direction."""
        end, goal = self.end, self.goal
        ux, uy = goal.x - self.start.x, goal.y - self.start.y
        norm = math.hypot(ux, uy) or 1.0
        return ((end.x - goal.x) * ux + (end.y - goal.y) * uy) / norm


class Judgement:
    """One test's observation, with what several predicates share worked out once (truth, m, rad)."""

    def __init__(self, test: TestCase, obs: Observation) -> None:
        tol = test.tolerances
        self.test = test
        self.obs = obs
        self.tol = tol
        self.waydisc_m = _number_arg(test.args, "waydisc_m")
        self.standoff_m = _number_arg(test.args, "standoff_m")
        end = obs.end_truth
        self.translation_m = math.hypot(end.x - obs.start_truth.x, end.y - obs.start_truth.y)
        self.turn_rad = wrap_angle(end.heading - obs.start_truth.heading)
        self.moved = (
            obs.max_translation_m > tol["motion_tol_m"] or obs.max_turn_rad > tol["pointing_tol_rad"] / 3.0
        )
        self.motion_seen = (
            f"moved up to {obs.max_translation_m:.3f} m and turned up to "
            f"{math.degrees(obs.max_turn_rad):.2f} deg"
        )
        odometer = f", {abs(obs.odometer_m):.3f} m by odometry" if obs.odometer_m is not None else ""
        self.driven_seen = f"drove {obs.path_m:.3f} m of truth track{odometer}"
        self.views = _views(test, obs)


def _views(test: TestCase, obs: Observation) -> list[_View]:
    """The estimate against NAV_GOAL, then the truth against the goal placed on the truth start pose."""
    tol = test.tolerances
    views = []
    if obs.goal_estimate is not None:
        views.append(
            _View(
                "",
                obs.start_estimate,
                obs.end_estimate,
                obs.goal_estimate,
                tol["position_tol_m"],
                tol["pointing_tol_rad"],
            )
        )
    if obs.goal_truth is not None:
        # The estimate drifts from truth by wheel odometry error (slip, no VO): allow a fraction of the
        # path on top, in position and as the angle that offset subtends from the goal.
        drift = tol["odometry_tol_frac"] * obs.path_m
        dist = math.dist((obs.end_truth.x, obs.end_truth.y), (obs.goal_truth.x, obs.goal_truth.y))
        views.append(
            _View(
                " (truth)",
                obs.start_truth,
                obs.end_truth,
                obs.goal_truth,
                tol["position_tol_m"] + drift,
                tol["pointing_tol_rad"] + math.atan2(drift, max(dist, 0.5)),
            )
        )
    return views


# ---- where the rover ended relative to the goal: one check per view ---------------------------------

GoalPredicate = Callable[[_View, Any, Judgement], Check]


def _points(view: _View, want: Any, j: Judgement) -> Check:
    # Pointing is what lets the next command drive straight onto the goal: within the angle, or (for
    # a goal close by, e.g. on a waydisc) with the goal within position_tol_m of the rover's axis.
    dist, ptol = view.distance_m, view.position_tol_m
    error = pointing_error_rad(view.end, view.goal, want)
    lateral = dist * math.sin(abs(error)) if abs(error) < math.pi / 2 else dist
    return Check(
        f"points_{want}{view.label}",
        abs(error) <= view.pointing_tol_rad or lateral <= ptol,
        f"the {want} pointing at the goal within {_deg(view.pointing_tol_rad)} "
        f"or with the goal within {ptol:.3f} m of its axis",
        f"pointing error {_deg(error)}, goal {lateral:.3f} m off the axis, at {view.end}",
    )


def _at_goal(view: _View, want: Any, j: Judgement) -> Check:
    dist, ptol = view.distance_m, view.position_tol_m
    return Check(
        "at_goal" + view.label,
        (dist <= ptol) == want,
        f"on the goal within {ptol:.3f} m" if want else "off the goal",
        f"{dist:.3f} m from the goal",
    )


def _on_waydisc(view: _View, want: Any, j: Judgement) -> Check:
    dist, ptol, waydisc = view.distance_m, view.position_tol_m, j.waydisc_m
    return Check(
        "on_waydisc" + view.label,
        (abs(dist - waydisc) <= ptol) == want,
        f"{waydisc:.2f} m from the goal within {ptol:.3f} m",
        f"{dist:.3f} m from the goal",
    )


def _outside_waydisc(view: _View, want: Any, j: Judgement) -> Check:
    dist, waydisc = view.distance_m, j.waydisc_m
    return Check(
        "outside_waydisc" + view.label,
        (dist > waydisc + view.position_tol_m) == want,
        f"stopped outside the {waydisc:.2f} m waydisc",
        f"{dist:.3f} m from the goal",
    )


def _on_goal_line(view: _View, want: Any, j: Judgement) -> Check:
    past, ptol = view.past_goal_line_m, view.position_tol_m
    return Check(
        "on_goal_line" + view.label,
        (abs(past) <= ptol) == want,
        f"on the goal line within {ptol:.3f} m",
        f"{past:+.3f} m past the goal line",
    )


def _not_past_goal_line(view: _View, want: Any, j: Judgement) -> Check:
    past = view.past_goal_line_m
    return Check(
        "not_past_goal_line" + view.label,
        (past <= view.position_tol_m) == want,
        "not past the goal line",
        f"{past:+.3f} m past the goal line",
    )


def _short_by_standoff(view: _View, want: Any, j: Judgement) -> Check:
    dist, ptol, standoff = view.distance_m, view.position_tol_m, j.standoff_m
    return Check(
        "short_by_standoff" + view.label,
        (abs(dist - standoff) <= ptol) == want,
        f"stopped {standoff:.2f} m short of the goal within {ptol:.3f} m",
        f"{dist:.3f} m from the goal",
    )


def _on_each_view(predicate: GoalPredicate) -> Callable[[Judgement, Any], list[Check]]:
    """A goal predicate judged on the onboard estimate (what the flight software knew, against the
    NAV_GOAL it was given) and on the truth (what the rover did)."""

    def judge(j: Judgement, want: Any) -> list[Check]:
        return [predicate(view, want, j) for view in j.views]

    return judge


# ---- the command's ending, motion, distance, stop, latch, VO ----------------------------------------


def _outcome(j: Judgement, want: Any) -> list[Check]:
    kind = _ending_kind(j.obs)
    if want == "refused":
        ok = kind in ("rejected", "faulted") and not j.moved
        seen = f"{kind} ({_reason_text(j.obs)}), {j.motion_seen}"
    else:
        ok = kind == want
        seen = f"{kind} ({_reason_text(j.obs)})"
    return [Check("outcome", ok, str(want), seen)]


def _reason_contains(j: Judgement, want: Any) -> list[Check]:
    options = [want] if isinstance(want, str) else list(want)
    text = _reason_text(j.obs)
    ok = any(o.lower() in text.lower() for o in options)
    return [
        Check("reason_contains", ok, f"a reason containing {' or '.join(map(repr, options))}", repr(text))
    ]


def _end_reason(j: Judgement, want: Any) -> list[Check]:
    obs = j.obs
    text = str((obs.ending or {}).get("reason") or "") if _ending_kind(obs) == "completed" else ""
    return [
        Check(
            "end_reason",
            want.lower() in text.lower(),
            f"completed with reason {want!r}",
            f"{_ending_kind(obs)} with reason {_reason_text(obs)!r}",
        )
    ]


def _moved(j: Judgement, want: Any) -> list[Check]:
    return [Check("moved", j.moved == want, "motion" if want else "no motion", j.motion_seen)]


def _turned_in_place(j: Judgement, want: Any) -> list[Check]:
    tol = j.tol
    ok = (j.translation_m <= tol["position_tol_m"] and abs(j.turn_rad) > tol["pointing_tol_rad"]) == want
    expected = f"a turn with the centre within {tol['position_tol_m']} m" if want else "no turn in place"
    seen = f"turned {_deg(j.turn_rad)}, centre moved {j.translation_m:.3f} m"
    return [Check("turned_in_place", ok, expected, seen)]


def _commanded_m(j: Judgement) -> float:
    return abs(float(j.test.args["arc_length_m"]))  # the loader checked it is a number


def _less_distance(j: Judgement, want: Any) -> list[Check]:
    commanded, tol = _commanded_m(j), j.tol["distance_tol_m"]
    ok = (j.obs.path_m < commanded - tol) == want
    expected = (f"less than the commanded {commanded:.2f} m by more than {tol} m" if want
                else f"no less than the commanded {commanded:.2f} m, within {tol} m")
    return [Check("less_distance", ok, expected, j.driven_seen)]


def _full_distance(j: Judgement, want: Any) -> list[Check]:
    commanded = _commanded_m(j)
    # truth, so the odometry-drift allowance applies: slip shortens the track the wheels drove
    allowed = j.tol["distance_tol_m"] + j.tol["odometry_tol_frac"] * commanded
    ok = (abs(j.obs.path_m - commanded) <= allowed) == want
    expected = f"the commanded {commanded:.2f} m within {allowed:.2f} m"
    return [Check("full_distance", ok, expected, j.driven_seen)]


def _stops_within_s(j: Judgement, want: Any) -> list[Check]:
    latency = j.obs.stop_latency_s
    ok = latency is not None and latency <= float(want)
    seen = "never stopped" if latency is None else f"stopped {latency:.3f} s after the interruption"
    return [Check("stops_within_s", ok, f"every wheel stopped within {float(want):.2f} s", seen)]


def _no_motion_s(j: Judgement, want: Any) -> list[Check]:
    error = j.obs.no_motion_error
    return [Check("no_motion_s", error is None, f"no motion for {float(want):.1f} s", error or "no motion")]


def _rejected_while_latched(j: Judgement, want: Any) -> list[Check]:
    text = j.obs.rejected_while_latched or "not tried"
    return [
        Check(
            "rejected_while_latched",
            text.startswith("rejected") == want,
            "a command during the latch rejected",
            text,
        )
    ]


def _vo_fixes(j: Judgement, want: Any) -> list[Check]:
    fixes = j.obs.vo_fixes
    return [
        Check(
            "vo_fixes",
            (fixes > 0) == want,
            "VO fixes applied" if want else "no VO fixes",
            f"{fixes} vo_fix events",
        )
    ]


def _estimate_matches_truth_m(j: Judgement, want: Any) -> list[Check]:
    estimate, truth = j.obs.end_estimate, j.obs.end_truth
    error = math.hypot(estimate.x - truth.x, estimate.y - truth.y)
    return [
        Check(
            "estimate_matches_truth_m",
            error <= float(want),
            f"estimate within {float(want):.3f} m of truth",
            f"estimate {estimate} vs truth {truth}: {error:.3f} m",
        )
    ]


# ---- the registry -----------------------------------------------------------------------------------

OUTCOMES = ("completed", "faulted", "rejected", "refused")
"""`refused`: rejected at once, or accepted and then faulted before any motion (GUARDED, umbilical)."""

NUMBER = (int, float)


@dataclass(frozen=True)
class Expectation:
    """One key a test may put in `expect`: what the matrix must give for it, and how it is judged."""

    kind: type | tuple[type, ...]
    """The TOML value's type (bool is never taken for a number)."""
    judge: Callable[[Judgement, Any], list[Check]]
    """The checks the expected value gives on one test's observation."""
    required: bool = False
    choices: tuple[str, ...] = ()
    """The only values allowed; empty for any value of `kind`."""
    items: type | None = None
    """For a list value: the type of every item."""
    positive: bool = False
    """A number that must be > 0."""
    needs_goal: bool = False
    """Judged against the test's goal, so the test must have one."""
    needs_arc_length: bool = False
    """Compared with the commanded distance, so `args.arc_length_m` must be a number."""


EXPECTATIONS: dict[str, Expectation] = {
    "outcome": Expectation(str, _outcome, required=True, choices=OUTCOMES),
    "reason_contains": Expectation((str, list), _reason_contains, items=str),
    "end_reason": Expectation(str, _end_reason),
    "moved": Expectation(bool, _moved),
    "turned_in_place": Expectation(bool, _turned_in_place),
    "points": Expectation(str, _on_each_view(_points), choices=("front", "rear"), needs_goal=True),
    "at_goal": Expectation(bool, _on_each_view(_at_goal), needs_goal=True),
    "on_waydisc": Expectation(bool, _on_each_view(_on_waydisc), needs_goal=True),
    "outside_waydisc": Expectation(bool, _on_each_view(_outside_waydisc), needs_goal=True),
    "on_goal_line": Expectation(bool, _on_each_view(_on_goal_line), needs_goal=True),
    "not_past_goal_line": Expectation(bool, _on_each_view(_not_past_goal_line), needs_goal=True),
    "short_by_standoff": Expectation(bool, _on_each_view(_short_by_standoff), needs_goal=True),
    "less_distance": Expectation(bool, _less_distance, needs_arc_length=True),
    "full_distance": Expectation(bool, _full_distance, needs_arc_length=True),
    "stops_within_s": Expectation(NUMBER, _stops_within_s, positive=True),
    "no_motion_s": Expectation(NUMBER, _no_motion_s, positive=True),
    "rejected_while_latched": Expectation(bool, _rejected_while_latched),
    "vo_fixes": Expectation(bool, _vo_fixes),
    "estimate_matches_truth_m": Expectation(NUMBER, _estimate_matches_truth_m, positive=True),
}
"""Every predicate a test may expect, in the order docs/procedures.md lists them."""


def evaluate(test: TestCase, obs: Observation) -> list[Check]:
    """Every predicate of `test.expect` on `obs`, in the matrix's order."""
    judgement = Judgement(test, obs)
    return [check for key, want in test.expect.items() for check in EXPECTATIONS[key].judge(judgement, want)]
