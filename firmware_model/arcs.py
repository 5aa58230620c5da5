"""The arc math of ARC_TO (paper section 4) and ARC_UNTIL_TO (section 5), with the errata applied.

Rover frame RNAV: +x forward, +y right; heading from +x toward +y. An arc of signed length d (m) and heading
change theta (rad) has radius r = d/theta and centre (0, r); at fraction k it is at heading phi = k*theta and
    x = k*d*sinc(phi),  y = k*d*cosc(phi)        (sinc(a) = sin(a)/a, cosc(a) = (1 - cos a)/a)
which is exact and smooth as theta -> 0. The front points along u(phi) = (cos phi, sin phi); for a backward
arc (d < 0) the rear, along -u(phi), is what must point at the goal. For a goal g and pose p(phi):
    G = cross(u, g - p) = y_g cos phi - x_g sin phi + k*d*cosc(phi)   (zero: goal on the heading line)
    H =   dot(u, g - p) = x_g cos phi + y_g sin phi - k*d*sinc(phi)   (> 0: ahead of the front, < 0: behind)
Pointing means G = 0 with sign(H) = sign(d); the closest approach is H = 0 (the goal abeam). The
derivations are in docs/firmware_model.md.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from firmware_model import geometry
from firmware_model.errors import FirmwareError

SMALL_THETA_RAD = 1e-3
"""Below this |heading change| (rad) ARC_UNTIL_TO brackets and bisects instead of using the closed forms."""
ROOT_TOLERANCE = 1e-10
"""Largest residual (relative to the problem's size in m) a closed-form root may keep after polishing."""
POINTING_EPS_RAD = 1e-12
"""A start pointing error below this (rad) counts as already pointing even with a zero deadband."""
DISC_EPS = 1e-9
"""A start this close (relative, m) to the waydisc counts as inside it: no motion."""
SINC_SERIES_RAD = 1e-4
"""Below this |angle| (rad) sinc uses its Taylor series, exact to rounding where sin(a)/a cancels."""
ARC_TO_SCAN_STEP_RAD = math.pi / 64.0
"""ARC_TO scans the heading change outward from 0 in steps of this (rad) for roots of eq. (4)."""


class ArcArgumentError(FirmwareError, ValueError):
    """Invalid input to the arc math; the message names the argument and the limit."""


@dataclass(frozen=True)
class ArcToPlan:
    """The arc ARC_TO chose."""

    delta_heading: float
    """Heading change (rad) of the chosen arc (or of the turn in place when arc_length is 0)."""
    arc_length: float
    """Signed arc length (m), |arc_length| <= the commanded |arc_length|."""
    meets_waydisc: bool
    """True when the arc ends on the waydisc while pointing at the goal."""
    points_at_goal: bool = True
    """True when the front (d > 0) or rear (d < 0) points at the goal at the end (turn in place: front)."""
    reason: str = "pointing"
    """"waydisc", "pointing", "turn_in_place", "inside_waydisc" or "no_solution"."""


@dataclass(frozen=True)
class ArcStop:
    """Where ARC_UNTIL_TO (or ARC_UNTIL) stops along the commanded arc."""

    fraction: float
    """Fraction of the commanded arc to drive, in [0, 1]."""
    reason: str
    """"pointing", "waydisc", "closest_approach", "goal_line", "complete" (ran the whole arc), or a no-motion
    reason: "zero_distance", "inside_waydisc", "already_pointing", "moving_away", "goal_line_crossed"."""


def sinc(a: float) -> float:
    """sin(a)/a, 1 at 0."""
    if abs(a) < SINC_SERIES_RAD:
        a2 = a * a
        return 1.0 - a2 / 6.0 + a2 * a2 / 120.0
    return math.sin(a) / a


def cosc(a: float) -> float:
    """(1 - cos a)/a, 0 at 0, computed as sin(a/2) * sinc(a/2) so it stays exact near 0."""
    return math.sin(a / 2.0) * sinc(a / 2.0)


def arc_pose(arc_length: float, delta_heading: float, fraction: float = 1.0) -> tuple[float, float, float]:
    """Pose (x m, y m, heading rad) after `fraction` of the arc, in the frame of the arc's start."""
    s = fraction * arc_length
    phi = fraction * delta_heading
    return s * sinc(phi), s * cosc(phi), phi


def _finite(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ArcArgumentError(f"{name} must be a finite number, got {value!r}")
    return float(value)


def _check_goal(goal: tuple[float, float], name: str = "goal") -> tuple[float, float]:
    if isinstance(goal, str | bytes) or not hasattr(goal, "__len__") or len(goal) != 2:
        raise ArcArgumentError(f"{name} must be (x, y) in m, got {goal!r}")
    return _finite(f"{name} x", goal[0]), _finite(f"{name} y", goal[1])


def _check_length(arc_length: float) -> float:
    d = _finite("arc_length", arc_length)
    if abs(d) > geometry.MAX_ARC_LENGTH_M:
        raise ArcArgumentError(f"arc_length={d:g} m beyond the command limit {geometry.MAX_ARC_LENGTH_M:g} m")
    return d


def _check_waydisc(waydisc: float) -> float:
    w = _finite("waydisc", waydisc)
    if w < 0.0:
        raise ArcArgumentError(f"waydisc={w:g} m must not be negative")
    if w > geometry.MAX_DISC_M:
        raise ArcArgumentError(f"waydisc={w:g} m beyond the limit {geometry.MAX_DISC_M:g} m")
    return w


def pointing_terms(goal: tuple[float, float], arc_length: float, phi: float,
                   fraction: float) -> tuple[float, float]:
    """(G, H) of the module docstring: cross and dot of the heading with the pose-to-goal vector (m)."""
    xg, yg = goal
    s = fraction * arc_length
    c, si = math.cos(phi), math.sin(phi)
    return yg * c - xg * si + s * cosc(phi), xg * c + yg * si - s * sinc(phi)


# ---------------------------------------------------------------- ARC_TO


def _arc_to_pointing(xg: float, yg: float, d: float) -> float | None:
    """Smallest-|theta| heading change (rad) whose arc of length d ends pointing (front or rear) at the goal.

    No closed form exists (paper eq. 4): scan theta outward from 0 in ARC_TO_SCAN_STEP_RAD for sign changes of
    G(theta) = y_g cos t - x_g sin t + d cosc(t), bisect each bracket, keep roots with sign(H) = sign(d).
    """
    sign = 1.0 if d > 0 else -1.0

    def g_of(t: float) -> float:
        return yg * math.cos(t) - xg * math.sin(t) + d * cosc(t)

    def ok(t: float) -> bool:
        return sign * (xg * math.cos(t) + yg * math.sin(t) - d * sinc(t)) > 0.0

    if g_of(0.0) == 0.0 and ok(0.0):
        return 0.0
    step = ARC_TO_SCAN_STEP_RAD
    n_steps = int(math.ceil(geometry.MAX_DELTA_HEADING_RAD / step))
    prev = {1.0: (0.0, g_of(0.0)), -1.0: (0.0, g_of(0.0))}
    for i in range(1, n_steps + 1):
        found: list[float] = []
        for direction in (1.0, -1.0):
            t0, g0 = prev[direction]
            t1 = direction * min(i * step, geometry.MAX_DELTA_HEADING_RAD)
            g1 = g_of(t1)
            prev[direction] = (t1, g1)
            if g1 == 0.0:
                if ok(t1):
                    found.append(t1)
            elif g0 != 0.0 and (g0 > 0.0) != (g1 > 0.0):
                root = _bisect(g_of, t0, t1, g0)
                if ok(root):
                    found.append(root)
        if found:
            return min(found, key=abs)
    return None


def arc_to(goal: tuple[float, float], arc_length: float, waydisc: float) -> ArcToPlan:
    """ARC_TO: the arc toward a goal (rover frame, m) of signed length <= |arc_length| (m).

    First the arc that meets the waydisc w (m) while pointing: front (d > 0) theta = 2 atan2(y_g, x_g + w),
    rear (d < 0) theta = 2 atan2(-y_g, w - x_g), with d from the chord. If that d is within the commanded
    length it is the answer; otherwise (the paper's "less" must read "greater") d is the commanded length and
    theta is the smallest-|theta| root of eq. (4). Inside the waydisc: no motion. Zero length: turn in place
    to face the goal with the front.
    """
    xg, yg = _check_goal(goal)
    d_cmd = _check_length(arc_length)
    w = _check_waydisc(waydisc)
    if math.hypot(xg, yg) <= w:
        return ArcToPlan(0.0, 0.0, False, False, "inside_waydisc")
    if d_cmd == 0.0:
        return ArcToPlan(math.atan2(yg, xg), 0.0, False, True, "turn_in_place")
    sign = 1.0 if d_cmd > 0 else -1.0
    theta = 2.0 * math.atan2(yg, xg + w) if sign > 0 else 2.0 * math.atan2(-yg, w - xg)
    # Final position: w short of the goal along the front (or behind along the rear).
    xf = xg - sign * w * math.cos(theta)
    yf = yg - sign * w * math.sin(theta)
    half = 0.5 * theta
    chord_sinc = sinc(half)
    d_way = math.inf if abs(chord_sinc) < 1e-12 else (xf * math.cos(half) + yf * math.sin(half)) / chord_sinc
    if sign * d_way > 0.0 and abs(d_way) <= abs(d_cmd):
        return ArcToPlan(theta, d_way, True, True, "waydisc")
    root = _arc_to_pointing(xg, yg, d_cmd)
    if root is None:
        return ArcToPlan(0.0, d_cmd, False, False, "no_solution")
    return ArcToPlan(root, d_cmd, False, True, "pointing")


# ---------------------------------------------------------------- ARC_UNTIL_TO


def _fractions(phi0: float, theta: float) -> list[float]:
    """Fractions k in (0, 1] with k*theta = phi0 + 2*pi*n for some integer n."""
    lo, hi = (0.0, theta) if theta > 0 else (theta, 0.0)
    n_lo = math.floor((lo - phi0) / geometry.TWO_PI) - 1
    n_hi = math.ceil((hi - phi0) / geometry.TWO_PI) + 1
    out = []
    for n in range(n_lo, n_hi + 1):
        k = (phi0 + geometry.TWO_PI * n) / theta
        if 0.0 < k <= 1.0 + 1e-12:
            out.append(min(k, 1.0))
    return out


def _polish(f: Callable[[float], float], df: Callable[[float], float], phi: float,
            tolerance: float) -> float | None:
    """Guarded Newton steps on f(phi) = 0 to recover precision lost in arccos/arcsin near +-1.

    Returns None when the residual stays above tolerance: a spurious root from rounding (e.g. an arc that
    only grazes the waydisc), not a real crossing.
    """
    best, f_best = phi, abs(f(phi))
    for _ in range(6):
        slope = df(best)
        if slope == 0.0 or f_best == 0.0:
            break
        trial = best - f(best) / slope
        f_trial = abs(f(trial))
        if not f_trial < f_best:
            break
        best, f_best = trial, f_trial
    return best if f_best <= tolerance else None


def _bisect(f: Callable[[float], float], a: float, b: float, fa: float) -> float:
    """Root of f in [a, b] where f(a) = fa and f(b) have opposite signs (to machine precision)."""
    for _ in range(200):
        m = 0.5 * (a + b)
        if m in (a, b):
            break
        fm = f(m)
        if fm == 0.0:
            return m
        if (fm > 0.0) == (fa > 0.0):
            a, fa = m, fm
        else:
            b = m
    return 0.5 * (a + b)


def _scanned_stops(xg: float, yg: float, d: float, theta: float, w: float,
                   n: tuple[float, float] | None, pointing: bool, samples: int = 64) -> dict[str, float]:
    """Stop fractions for a nearly straight arc (|theta| < SMALL_THETA_RAD) by bracketing and bisection.

    The closed forms divide by theta (r = d/theta) and lose precision as theta -> 0; in the sinc/cosc form
    every condition is a smooth, nearly polynomial function of k on [0, 1] with at most a few roots, so a
    64-point scan brackets them all.
    """
    sign = 1.0 if d > 0 else -1.0
    goal = (xg, yg)

    def g_of(k: float) -> float:
        return pointing_terms(goal, d, k * theta, k)[0]

    def h_of(k: float) -> float:
        return pointing_terms(goal, d, k * theta, k)[1]

    def disc_of(k: float) -> float:
        x, y, _ = arc_pose(d, theta, k)
        return math.hypot(x - xg, y - yg) - w

    def line_of(k: float) -> float:
        assert n is not None
        x, y, _ = arc_pose(d, theta, k)
        return (x - xg) * n[0] + (y - yg) * n[1]

    tests: dict[str, tuple[Callable[[float], float], Callable[[float], bool] | None]] = {
        "waydisc": (disc_of, None), "closest_approach": (h_of, None)}
    if pointing:
        tests["pointing"] = (g_of, lambda k: sign * h_of(k) > 0.0)
    if n is not None:
        tests["goal_line"] = (line_of, None)
    out: dict[str, float] = {}
    for reason, (f, accept) in tests.items():
        k0, f0 = 0.0, f(0.0)
        for i in range(1, samples + 1):
            k1 = i / samples
            f1 = f(k1)
            root = None
            if f1 == 0.0:
                root = k1
            elif f0 != 0.0 and (f0 > 0.0) != (f1 > 0.0):
                root = _bisect(f, k0, k1, f0)
            if root is not None and root > 0.0 and (accept is None or accept(root)):
                out[reason] = root
                break
            k0, f0 = k1, f1
    closest = out.get("closest_approach")
    if closest is not None and out.get("waydisc", math.inf) > closest and disc_of(closest) < 0.0:
        # A waydisc the path only clips (a chord shorter than one scan step) is entered before the closest
        # approach, which lies inside it: bracket its edge between the scan point before and the closest one.
        k_before = math.floor(closest * samples) / samples
        if disc_of(k_before) > 0.0:
            out["waydisc"] = _bisect(disc_of, k_before, closest, disc_of(k_before))
    return out


def _arc_stops(xg: float, yg: float, d: float, theta: float, w: float, n: tuple[float, float] | None,
               pointing: bool) -> dict[str, float]:
    """Smallest stop fraction per condition along a curved arc (closed forms, errata applied, polished)."""
    r = d / theta
    sign = 1.0 if d > 0 else -1.0
    out: dict[str, float] = {}
    tol = ROOT_TOLERANCE * max(1.0, abs(d), math.hypot(xg, yg))

    def put(reason: str, ks: list[float]) -> None:
        if ks:
            out[reason] = min(min(ks), out.get(reason, math.inf))

    a = math.hypot(xg, r - yg)
    psi = math.atan2(xg, r - yg)
    if pointing and a > 0.0 and abs(r / a) <= 1.0:
        # Eq. (6): (r - y_g) cos phi + x_g sin phi = r.
        def g_f(p: float) -> float:
            return yg * math.cos(p) - xg * math.sin(p) + r * p * cosc(p)

        def g_d(p: float) -> float:
            return -yg * math.sin(p) - xg * math.cos(p) + r * math.sin(p)

        base = math.acos(r / a)
        ks = []
        for phi0 in (psi - base, psi + base):
            for k in _fractions(phi0, theta):
                phi = _polish(g_f, g_d, k * theta, tol)
                if phi is None:
                    continue
                k = phi / theta
                _, h = pointing_terms((xg, yg), d, phi, k)
                if 0.0 < k <= 1.0 and sign * h > 0.0:
                    ks.append(k)
        put("pointing", ks)
    if a > 0.0:
        # Eq. (8) corrected: cos(phi - psi) = (2 r (r - y_g) + |g|^2 - w^2) / (2 r A).
        c = (2.0 * r * (r - yg) + xg * xg + yg * yg - w * w) / (2.0 * r * a)
        if abs(c) <= 1.0:
            def w_f(p: float) -> float:
                return math.hypot(r * math.sin(p) - xg, r * p * cosc(p) - yg) - w

            def w_d(p: float) -> float:
                dx, dy = r * math.sin(p) - xg, r * p * cosc(p) - yg
                return r * (dx * math.cos(p) + dy * math.sin(p)) / max(math.hypot(dx, dy), 1e-300)

            base = math.acos(c)
            ks = []
            for phi0 in (psi - base, psi + base):
                for k in _fractions(phi0, theta):
                    phi = _polish(w_f, w_d, k * theta, tol)
                    if phi is not None and 0.0 < phi / theta <= 1.0:
                        ks.append(phi / theta)
            put("waydisc", ks)
        # Eq. (9) corrected: the closest point lies on the ray from the centre (0, r) through the goal.
        put("closest_approach", _fractions(psi if r > 0 else psi + math.pi, theta))
    if n is not None:
        # (p - g) . n = 0:  sin(phi - beta) = g.n / r - n_y  with beta = atan2(n_y, n_x).
        q = (xg * n[0] + yg * n[1]) / r - n[1]
        if abs(q) <= 1.0:
            beta = math.atan2(n[1], n[0])

            def l_f(p: float) -> float:
                return n[0] * (r * math.sin(p) - xg) + n[1] * (r * p * cosc(p) - yg)

            def l_d(p: float) -> float:
                return r * (n[0] * math.cos(p) + n[1] * math.sin(p))

            ks = []
            for phi0 in (beta + math.asin(q), beta + math.pi - math.asin(q)):
                for k in _fractions(phi0, theta):
                    phi = _polish(l_f, l_d, k * theta, tol)
                    if phi is not None and 0.0 < phi / theta <= 1.0:
                        ks.append(phi / theta)
            put("goal_line", ks)
    return out


_PRIORITY = ("pointing", "waydisc", "goal_line", "closest_approach")


def arc_until_to(goal: tuple[float, float], arc_length: float, delta_heading: float, waydisc: float,
                 goal_line: bool = True, deadband: float = 0.0, *,
                 goal_line_origin: tuple[float, float] = (0.0, 0.0), pointing: bool = True) -> ArcStop:
    """ARC_UNTIL_TO: the smallest fraction of the commanded arc that meets a stopping condition.

    goal (rover frame, m); arc_length (signed m); delta_heading (rad); waydisc (m); deadband (rad) applies to
    the no-motion check "already pointing". The goal line passes through the goal, normal to the direction
    from goal_line_origin (rover frame; default the rover itself) to the goal. The closest approach always
    applies (the rover never drives away from the goal). pointing=False gives the legacy ARC_UNTIL: waydisc
    and goal line, and the closest approach only when there is no goal line (the line is its "would pass the
    goal" test).
    """
    xg, yg = _check_goal(goal)
    d = _check_length(arc_length)
    theta = _finite("delta_heading", delta_heading)
    if abs(theta) > geometry.MAX_DELTA_HEADING_RAD:
        raise ArcArgumentError(
            f"delta_heading={theta:g} rad beyond the command limit {geometry.MAX_DELTA_HEADING_RAD:g} rad")
    w = _check_waydisc(waydisc)
    band = _finite("deadband", deadband)
    if not 0.0 <= band <= geometry.MAX_DEADBAND_RAD:
        raise ArcArgumentError(f"deadband={band:g} rad outside [0, {geometry.MAX_DEADBAND_RAD:g}]")
    ox, oy = _check_goal(goal_line_origin, "goal_line_origin")
    if d == 0.0:
        return ArcStop(0.0, "zero_distance")
    if math.hypot(xg, yg) <= w + DISC_EPS * max(1.0, w):
        return ArcStop(0.0, "inside_waydisc")
    normal = None
    if goal_line:
        length = math.hypot(xg - ox, yg - oy)
        if length > 0.0:
            normal = ((xg - ox) / length, (yg - oy) / length)
            if -(xg * normal[0] + yg * normal[1]) >= 0.0:
                return ArcStop(0.0, "goal_line_crossed")
    sign = 1.0 if d > 0 else -1.0
    if pointing:
        facing = 0.0 if sign > 0 else math.pi
        if abs(geometry.wrap_angle(math.atan2(yg, xg) - facing)) <= max(band, POINTING_EPS_RAD):
            return ArcStop(0.0, "already_pointing")
    closest = pointing or normal is None  # legacy ARC_UNTIL with a goal line stops on the line instead
    if closest and sign * xg <= POINTING_EPS_RAD * math.hypot(xg, yg):
        return ArcStop(0.0, "moving_away")  # includes a goal abeam (distance would not decrease)
    if abs(theta) < SMALL_THETA_RAD:
        stops = _scanned_stops(xg, yg, d, theta, w, normal, pointing)
    else:
        stops = _arc_stops(xg, yg, d, theta, w, normal, pointing)
    if not closest:
        stops.pop("closest_approach", None)
    if not stops:
        return ArcStop(1.0, "complete")
    best = min(stops.values())
    reason = next(r for r in _PRIORITY if stops.get(r) == best)
    return ArcStop(best, reason)
