"""The console's top-down plot of the track, the navigation goal and its waydisc.

A pure function from positions to lines of text, so it can be tested without a terminal.
Site frame (DESIGN.md): x north, y east. The plot puts north up and east right, keeps one
scale on both axes (a character cell is about twice as tall as it is wide, so a column is
half a row's worth of metres) and grows its extent to fit everything it must show.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

ROVER_GLYPHS: tuple[str, ...] = ("^", "/", ">", "\\", "v", "/", "<", "\\")
"""Rover marker by heading octant, starting north (heading 0) and turning toward east."""

TRACK_GLYPH = "."
GOAL_GLYPH = "X"
WAYDISC_GLYPH = "o"
ANCHOR_GLYPH = "A"

MIN_HALF_SPAN_M = 1.0
"""The plot never zooms in closer than +-1 m around its centre, so a parked rover is not a blur."""


@dataclass(frozen=True)
class PlotFrame:
    """How plot cells map to site metres: the centre and the metres per row (a column is half)."""

    centre_x_m: float
    centre_y_m: float
    m_per_row: float
    width: int
    height: int

    def cell(self, x_m: float, y_m: float) -> tuple[int, int] | None:
        """(row, column) of a site point, or None when it falls outside the plot."""
        m_per_col = self.m_per_row / 2.0
        row = round((self.height - 1) / 2.0 - (x_m - self.centre_x_m) / self.m_per_row)
        col = round((self.width - 1) / 2.0 + (y_m - self.centre_y_m) / m_per_col)
        if 0 <= row < self.height and 0 <= col < self.width:
            return row, col
        return None


def fit_frame(points: Sequence[tuple[float, float]], width: int, height: int) -> PlotFrame:
    """The smallest frame with one scale on both axes that holds every (x, y) point in metres."""
    xs = [p[0] for p in points] or [0.0]
    ys = [p[1] for p in points] or [0.0]
    centre_x = (max(xs) + min(xs)) / 2.0
    centre_y = (max(ys) + min(ys)) / 2.0
    half_x = max((max(xs) - min(xs)) / 2.0, MIN_HALF_SPAN_M) * 1.1
    half_y = max((max(ys) - min(ys)) / 2.0, MIN_HALF_SPAN_M) * 1.1
    rows_half = max((height - 1) / 2.0, 1.0)
    cols_half = max((width - 1) / 2.0, 1.0)
    m_per_row = max(half_x / rows_half, 2.0 * half_y / cols_half)
    return PlotFrame(centre_x, centre_y, m_per_row, width, height)


def rover_glyph(heading_rad: float) -> str:
    """The arrow that points along the rover's heading (0 = north, pi/2 = east)."""
    octant = round(heading_rad / (math.pi / 4.0)) % 8
    return ROVER_GLYPHS[octant]


def render_track(
    track: Sequence[tuple[float, float]],
    pose: tuple[float, float, float] | None,
    goal: tuple[float, float] | None,
    waydisc_m: float | None,
    width: int,
    height: int,
    anchor: tuple[float, float] | None = None,
) -> tuple[list[str], PlotFrame]:
    """Draw the plot as `height` lines of `width` characters, and return the frame it used.

    `track` is the onboard (x, y) history in metres, `pose` the current (x, y, heading rad),
    `goal` the navigation goal (x, y) and `waydisc_m` its radius, `anchor` the umbilical anchor.
    Later layers win a cell: track, waydisc, anchor, goal, rover.
    """
    must_show: list[tuple[float, float]] = list(track)
    if pose is not None:
        must_show.append((pose[0], pose[1]))
    if goal is not None:
        radius = waydisc_m or 0.0
        must_show += [(goal[0] - radius, goal[1] - radius), (goal[0] + radius, goal[1] + radius)]
    if anchor is not None:
        must_show.append(anchor)
    frame = fit_frame(must_show, width, height)
    grid = [[" "] * width for _ in range(height)]

    def put(x_m: float, y_m: float, glyph: str) -> None:
        cell = frame.cell(x_m, y_m)
        if cell is not None:
            grid[cell[0]][cell[1]] = glyph

    for x_m, y_m in track:
        put(x_m, y_m, TRACK_GLYPH)
    if goal is not None and waydisc_m:
        steps = max(24, int(2.0 * math.pi * waydisc_m / (frame.m_per_row / 2.0)))
        for i in range(steps):
            angle = 2.0 * math.pi * i / steps
            put(goal[0] + waydisc_m * math.cos(angle), goal[1] + waydisc_m * math.sin(angle), WAYDISC_GLYPH)
    if anchor is not None:
        put(anchor[0], anchor[1], ANCHOR_GLYPH)
    if goal is not None:
        put(goal[0], goal[1], GOAL_GLYPH)
    if pose is not None:
        put(pose[0], pose[1], rover_glyph(pose[2]))
    return ["".join(row) for row in grid], frame
