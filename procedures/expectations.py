"""The matrix's predicates, evaluated on what one test observed.

Every check compares the emulator's ground truth (what the rover really did) with the goal placed
the same way relative to the truth pose at the start of the test as NAV_GOAL was placed relative to
the onboard estimate. The tolerances come from the matrix. Each predicate gives a `Check` that says
what was expected and what was seen, so a failed test's reason reads on its own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from firmware_model.geometry import wrap_angle
from procedures.frames import Pose, SitePoint, pointing_error_rad
from procedures.matrix import TestCase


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


GEOMETRIC = (
    "points",
    "at_goal",
    "on_waydisc",
    "outside_waydisc",
    "on_goal_line",
    "not_past_goal_line",
    "short_by_standoff",
)
"""Predicates on where the rover ended relative to the goal: judged on the onboard estimate (what the
flight software knew, against the NAV_GOAL it was given) and on the truth (what the rover did)."""


@dataclass(frozen=True)
class _View:
    """One frame of judgement: the estimate against NAV_GOAL, or the truth against the goal placed on it."""

    label: str
    start: Pose
    end: Pose
    goal: SitePoint
    position_tol_m: float
    pointing_tol_rad: float


def _views(test: TestCase, obs: Observation) -> list[_View]:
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


def _geometric(key: str, want: Any, view: _View, waydisc: float, standoff: float) -> Check:
    end, goal, ptol = view.end, view.goal, view.position_tol_m
    dist = math.dist((end.x, end.y), (goal.x, goal.y))
    name = (f"points_{want}" if key == "points" else key) + view.label
    if key == "points":
        # Pointing is what lets the next command drive straight onto the goal: within the angle, or (for
        # a goal close by, e.g. on a waydisc) with the goal within position_tol_m of the rover's axis.
        error = pointing_error_rad(end, goal, want)
        lateral = dist * math.sin(abs(error)) if abs(error) < math.pi / 2 else dist
        return Check(
            name,
            abs(error) <= view.pointing_tol_rad or lateral <= ptol,
            f"the {want} pointing at the goal within {_deg(view.pointing_tol_rad)} "
            f"or with the goal within {ptol:.3f} m of its axis",
            f"pointing error {_deg(error)}, goal {lateral:.3f} m off the axis, at {end}",
        )
    if key == "at_goal":
        return Check(
            name,
            (dist <= ptol) == want,
            f"on the goal within {ptol:.3f} m" if want else "off the goal",
            f"{dist:.3f} m from the goal",
        )
    if key == "on_waydisc":
        return Check(
            name,
            (abs(dist - waydisc) <= ptol) == want,
            f"{waydisc:.2f} m from the goal within {ptol:.3f} m",
            f"{dist:.3f} m from the goal",
        )
    if key == "outside_waydisc":
        return Check(
            name,
            (dist > waydisc + ptol) == want,
            f"stopped outside the {waydisc:.2f} m waydisc",
            f"{dist:.3f} m from the goal",
        )
    if key in ("on_goal_line", "not_past_goal_line"):
        ux, uy = goal.x - view.start.x, goal.y - view.start.y
        norm = math.hypot(ux, uy) or 1.0
        past = ((end.x - goal.x) * ux + (end.y - goal.y) * uy) / norm
        if key == "on_goal_line":
            return Check(
                name,
                (abs(past) <= ptol) == want,
                f"on the goal line within {ptol:.3f} m",
                f"{past:+.3f} m past the goal line",
            )
        return Check(
            name, (past <= ptol) == want, "not past the goal line", f"{past:+.3f} m past the goal line"
        )
    if key == "short_by_standoff":
        return Check(
            name,
            (abs(dist - standoff) <= ptol) == want,
            f"stopped {standoff:.2f} m short of the goal within {ptol:.3f} m",
            f"{dist:.3f} m from the goal",
        )
    raise KeyError(key)


def _number_arg(args: dict[str, Any], name: str) -> float:
    value = args.get(name, 0.0)
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else 0.0


def evaluate(test: TestCase, obs: Observation) -> list[Check]:
    """Every predicate of `test.expect` on `obs`, in the matrix's order."""
    tol = test.tolerances
    checks: list[Check] = []
    waydisc, standoff = _number_arg(test.args, "waydisc_m"), _number_arg(test.args, "standoff_m")
    end = obs.end_truth
    translation = math.hypot(end.x - obs.start_truth.x, end.y - obs.start_truth.y)
    turn = wrap_angle(end.heading - obs.start_truth.heading)
    moved = obs.max_translation_m > tol["motion_tol_m"] or obs.max_turn_rad > tol["pointing_tol_rad"] / 3.0
    motion_seen = (
        f"moved up to {obs.max_translation_m:.3f} m and turned up to {math.degrees(obs.max_turn_rad):.2f} deg"
    )
    driven_m = obs.path_m
    odometer = f", {abs(obs.odometer_m):.3f} m by odometry" if obs.odometer_m is not None else ""
    driven_seen = f"drove {driven_m:.3f} m of truth track{odometer}"

    for key, want in test.expect.items():
        if key in GEOMETRIC:
            checks.extend(_geometric(key, want, view, waydisc, standoff) for view in _views(test, obs))
        elif key == "outcome":
            kind = _ending_kind(obs)
            if want == "refused":
                ok = kind in ("rejected", "faulted") and not moved
                seen = f"{kind} ({_reason_text(obs)}), {motion_seen}"
            else:
                ok = kind == want
                seen = f"{kind} ({_reason_text(obs)})"
            checks.append(Check("outcome", ok, str(want), seen))
        elif key == "reason_contains":
            options = [want] if isinstance(want, str) else list(want)
            text = _reason_text(obs)
            ok = any(o.lower() in text.lower() for o in options)
            checks.append(
                Check(key, ok, f"a reason containing {' or '.join(map(repr, options))}", repr(text))
            )
        elif key == "end_reason":
            text = str((obs.ending or {}).get("reason") or "") if _ending_kind(obs) == "completed" else ""
            checks.append(
                Check(
                    key,
                    want.lower() in text.lower(),
                    f"completed with reason {want!r}",
                    f"{_ending_kind(obs)} with reason {_reason_text(obs)!r}",
                )
            )
        elif key == "moved":
            checks.append(Check(key, moved == want, "motion" if want else "no motion", motion_seen))
        elif key == "turned_in_place":
            ok = (translation <= tol["position_tol_m"] and abs(turn) > tol["pointing_tol_rad"]) == want
            expected = (
                f"a turn with the centre within {tol['position_tol_m']} m" if want else "no turn in place"
            )
            checks.append(Check(key, ok, expected, f"turned {_deg(turn)}, centre moved {translation:.3f} m"))
        elif key in ("less_distance", "full_distance"):
            commanded = abs(float(test.args["arc_length_m"]))  # the loader checked it is a number
            if key == "less_distance":
                ok = (driven_m < commanded - tol["distance_tol_m"]) == want
                expected = f"less than the commanded {commanded:.2f} m by more than {tol['distance_tol_m']} m"
            else:
                # truth, so the odometry-drift allowance applies: slip shortens the track the wheels drove
                allowed = tol["distance_tol_m"] + tol["odometry_tol_frac"] * commanded
                ok = (abs(driven_m - commanded) <= allowed) == want
                expected = f"the commanded {commanded:.2f} m within {allowed:.2f} m"
            checks.append(Check(key, ok, expected, driven_seen))
        elif key == "stops_within_s":
            latency = obs.stop_latency_s
            ok = latency is not None and latency <= float(want)
            seen = "never stopped" if latency is None else f"stopped {latency:.3f} s after the interruption"
            checks.append(Check(key, ok, f"every wheel stopped within {float(want):.2f} s", seen))
        elif key == "no_motion_s":
            checks.append(
                Check(
                    key,
                    obs.no_motion_error is None,
                    f"no motion for {float(want):.1f} s",
                    obs.no_motion_error or "no motion",
                )
            )
        elif key == "rejected_while_latched":
            text = obs.rejected_while_latched or "not tried"
            checks.append(
                Check(key, text.startswith("rejected") == want, "a command during the latch rejected", text)
            )
        elif key == "vo_fixes":
            checks.append(
                Check(
                    key,
                    (obs.vo_fixes > 0) == want,
                    "VO fixes applied" if want else "no VO fixes",
                    f"{obs.vo_fixes} vo_fix events",
                )
            )
        elif key == "estimate_matches_truth_m":
            error = math.hypot(obs.end_estimate.x - end.x, obs.end_estimate.y - end.y)
            checks.append(
                Check(
                    key,
                    error <= float(want),
                    f"estimate within {float(want):.3f} m of truth",
                    f"estimate {obs.end_estimate} vs truth {end}: {error:.3f} m",
                )
            )
        else:  # the loader only lets known keys through
            raise KeyError(f"no evaluator for expect.{key}")
    return checks
