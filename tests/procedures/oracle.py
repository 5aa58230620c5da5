"""An independent reading of ARC_TO and ARC_UNTIL_TO, to check the test matrix against the definitions.

The matrix states its expectations as data; this module lets a test confirm that each stated
expectation follows from the commands' definitions (paper sections 4-5, and the policies of
docs/firmware_model.md where the paper is silent) for the matrix's goals and arguments. It is
deliberately brute force (dense sampling along the ideal arc, then bisection) and shares no code
with `firmware_model.arcs`, so the two cannot agree by construction. It lives under tests/: the
campaign never uses it to judge a run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

SAMPLES = 4000


def _wrap(angle: float) -> float:
    return math.remainder(angle, 2.0 * math.pi)


def arc_point(arc_length_m: float, delta_heading_rad: float) -> tuple[float, float]:
    """End of an ideal arc from the RNAV origin (x forward, y right), exact as the heading change -> 0.

    The lateral offset is r (1 - cos theta) written as 2 r sin^2(theta/2): the plain form cancels to a few
    digits for a nearly straight arc (theta ~ 1e-7 rad leaves 1 - cos theta ~ 1e-14).
    """
    d, theta = arc_length_m, delta_heading_rad
    if abs(theta) < 1e-9:
        return (d * (1.0 - theta * theta / 6.0), d * theta / 2.0)
    r = d / theta
    return (r * math.sin(theta), 2.0 * r * math.sin(0.5 * theta) ** 2)


def _pointing_error(goal: tuple[float, float], x: float, y: float, heading: float, rear: bool) -> float:
    bearing = math.atan2(goal[1] - y, goal[0] - x)
    return _wrap(bearing - heading - (math.pi if rear else 0.0))


def _bisect(f, lo: float, hi: float, iterations: int = 80) -> float:
    f_lo = f(lo)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        f_mid = f(mid)
        if (f_mid < 0.0) == (f_lo < 0.0):
            lo, f_lo = mid, f_mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


@dataclass(frozen=True)
class ArcToOutcome:
    """What ARC_TO must do: move or not, heading change, signed length driven, ends on the waydisc or not."""

    moves: bool
    delta_heading_rad: float
    arc_length_m: float
    meets_waydisc: bool
    turn_in_place: bool = False


def arc_to(goal: tuple[float, float], arc_length_m: float, waydisc_m: float) -> ArcToOutcome:
    """ARC_TO by its definition: end pointing (front for d > 0, rear for d < 0) at the goal, or meet the
    waydisc while pointing if that takes no more than |d|; smallest |heading change| among solutions.

    Policies: from inside the waydisc, no motion; zero distance turns in place to face the goal.
    """
    distance = math.hypot(*goal)
    if distance <= waydisc_m:
        return ArcToOutcome(False, 0.0, 0.0, False)
    if arc_length_m == 0.0:
        return ArcToOutcome(True, math.atan2(goal[1], goal[0]), 0.0, False, turn_in_place=True)
    rear = arc_length_m < 0.0
    sign = -1.0 if rear else 1.0

    # Meeting the waydisc while pointing: the end point is w short of the goal along the pointing ray, and
    # a circular arc from the origin ends at heading theta with its chord at theta / 2 (+pi backwards).
    def end_on_disc(theta: float) -> tuple[float, float]:
        along = -waydisc_m * sign
        return (goal[0] + along * math.cos(theta), goal[1] + along * math.sin(theta))

    def disc_residual(theta: float) -> float:
        x, y = end_on_disc(theta)
        return _wrap(math.atan2(y, x) - theta / 2.0 - (math.pi if rear else 0.0))

    best_disc: tuple[float, float] | None = None
    for theta in _roots(disc_residual, -2.0 * math.pi, 2.0 * math.pi):
        x, y = end_on_disc(theta)
        chord = math.hypot(x, y)
        length = chord * (1.0 if abs(theta) < 1e-9 else (theta / 2.0) / math.sin(theta / 2.0))
        if length < 0:
            continue
        if best_disc is None or abs(theta) < abs(best_disc[0]):
            best_disc = (theta, sign * length)
    if best_disc is not None and abs(best_disc[1]) <= abs(arc_length_m) + 1e-9:
        return ArcToOutcome(True, best_disc[0], best_disc[1], True)

    def pointing_residual(theta: float) -> float:
        x, y = arc_point(arc_length_m, theta)
        return _pointing_error(goal, x, y, theta, rear)

    roots = _roots(pointing_residual, -2.0 * math.pi, 2.0 * math.pi)
    if not roots:
        return ArcToOutcome(False, 0.0, 0.0, False)
    theta = min(roots, key=abs)
    return ArcToOutcome(True, theta, arc_length_m, False)


def _roots(f, lo: float, hi: float, samples: int = SAMPLES) -> list[float]:
    """Sign changes of a wrapped-angle residual that are true zeros (not the +-pi wrap jump)."""
    roots = []
    step = (hi - lo) / samples
    prev_x, prev_f = lo, f(lo)
    for i in range(1, samples + 1):
        x = lo + i * step
        fx = f(x)
        if prev_f == 0.0:
            roots.append(prev_x)
        elif (prev_f < 0.0) != (fx < 0.0) and abs(prev_f - fx) < math.pi:
            root = _bisect(f, prev_x, x)
            if abs(f(root)) < 1e-6:
                roots.append(root)
        prev_x, prev_f = x, fx
    return roots


NO_MOTION = ("zero_distance", "inside_waydisc", "already_pointing", "moving_away")
"""The ARC_UNTIL_TO outcomes where the policies keep the rover still."""


@dataclass(frozen=True)
class ArcUntilToOutcome:
    """What ARC_UNTIL_TO must do: the fraction of the arc driven and which condition ended it."""

    fraction: float
    reason: str

    @property
    def moves(self) -> bool:
        """The policies let the rover move. A closest approach inside the first sample moves it by less
        than a sample, and its fraction (sample-resolved) reads 0."""
        return self.reason not in NO_MOTION


def arc_until_to(
    goal: tuple[float, float],
    arc_length_m: float,
    delta_heading_rad: float,
    waydisc_m: float = 0.0,
    goal_line: bool = True,
    standoff_m: float = 0.0,
    deadband_rad: float = 0.0,
) -> ArcUntilToOutcome:
    """ARC_UNTIL_TO by its definition: the given arc, stopped at the first of pointing at the goal (front
    for d > 0, rear for d < 0), touching the waydisc or the standoff, crossing the goal line (through the
    goal, normal to the start-to-goal direction), or the closest approach.

    Policies: no motion for zero distance, when pointing within the deadband, when inside the
    standoff or waydisc, or when the arc would immediately take the rover away from the goal.
    """
    rear = arc_length_m < 0.0
    distance = math.hypot(*goal)
    stop_radius = max(waydisc_m, standoff_m)
    if arc_length_m == 0.0:
        return ArcUntilToOutcome(0.0, "zero_distance")
    if distance <= stop_radius:
        return ArcUntilToOutcome(0.0, "inside_waydisc")
    if abs(_pointing_error(goal, 0.0, 0.0, 0.0, rear)) <= deadband_rad:
        return ArcUntilToOutcome(0.0, "already_pointing")

    def state(k: float) -> tuple[float, float, float]:
        x, y = arc_point(k * arc_length_m, k * delta_heading_rad)
        return x, y, k * delta_heading_rad

    def dist(k: float) -> float:
        x, y, _ = state(k)
        return math.hypot(goal[0] - x, goal[1] - y)

    first_step = 1e-6
    if dist(first_step) > distance:
        return ArcUntilToOutcome(0.0, "moving_away")
    ux, uy = goal[0] / distance, goal[1] / distance

    def past_line(k: float) -> float:
        x, y, _ = state(k)
        return (x - goal[0]) * ux + (y - goal[1]) * uy

    def pointing(k: float) -> float:
        x, y, heading = state(k)
        return _pointing_error(goal, x, y, heading, rear)

    prev_k = 0.0
    prev_point = pointing(0.0)
    prev_dist = distance
    for i in range(1, SAMPLES + 1):
        k = i / SAMPLES
        point = pointing(k)
        if (prev_point < 0.0) != (point < 0.0) and abs(prev_point - point) < math.pi:
            return ArcUntilToOutcome(_bisect(pointing, prev_k, k), "pointing")
        d = dist(k)
        if d <= stop_radius:
            return ArcUntilToOutcome(_bisect(lambda kk: dist(kk) - stop_radius, prev_k, k), "waydisc")
        if goal_line and past_line(k) >= 0.0:
            return ArcUntilToOutcome(_bisect(past_line, prev_k, k), "goal_line")
        if d > prev_dist:
            return ArcUntilToOutcome(prev_k, "closest_approach")
        prev_k, prev_point, prev_dist = k, point, d
    return ArcUntilToOutcome(1.0, "complete")
