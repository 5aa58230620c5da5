"""Panel texts and the track plot as pure functions of telemetry shaped like the gateway's."""

from __future__ import annotations

import math
from typing import Any

from console import panels
from console.app import FeedBuffer
from console.plot import GOAL_GLYPH, WAYDISC_GLYPH, render_track, rover_glyph


def test_model_shaped_telemetry_is_read(tick: Any) -> None:
    # firmware_model.executive.telemetry(): goal as [x, y], active/queue with "id".
    telemetry = tick(
        goal=[2.0, -1.0],
        active={
            "id": 7,
            "command": "ARC_UNTIL_TO",
            "args": {"arc_length_m": 2.0, "waydisc_m": 0.25},
            "progress": 0.75,
        },
        queue=[{"id": 8, "command": "NAV_GOAL", "args": {"x_m": 1.0, "y_m": 2.0}}],
    )
    assert "goal x 2.000 m  y -1.000 m" in panels.pose_panel(telemetry)
    assert panels.waydisc_of(telemetry) == 0.25
    text = panels.active_panel(telemetry)
    assert "#7 ARC_UNTIL_TO arc_length_m=2 waydisc_m=0.25" in text
    assert "75 %" in text
    assert "#8 NAV_GOAL x_m=1 y_m=2" in text


def test_missing_fields_show_dashes_not_errors() -> None:
    assert "x - m  y - m" in panels.pose_panel({})
    assert "LF        -   RF        -" in panels.actuator_panel({"drive": None, "steer": "junk"})
    assert "no umbilical report" in panels.umbilical_panel({})
    assert "active  idle" in panels.active_panel({"active": None})
    assert "wheel - deg" in panels.wear_panel({"wear": {"wheel_deg": float("nan")}})


def test_actuators_by_name_or_as_dicts() -> None:
    text = panels.actuator_panel(
        {
            "drive": {"LF": 0.5, "LM": 0.25, "LR": 0.125, "RF": -0.5, "RM": -0.25, "RR": -0.125},
            "steer": [
                {"angle_rad": math.radians(10)},
                {"angle_rad": math.radians(-20)},
                {"angle_rad": math.radians(30)},
                {"angle_rad": math.radians(-40)},
            ],
        }
    )
    assert "LF  +0.5000   RF  -0.5000" in text
    assert "LR    -20.0   RR    -40.0" in text


def test_umbilical_states_by_fraction_and_taut_flag() -> None:
    def state(out: float, taut: bool = False) -> str:
        return panels.umbilical_state({"umbilical": {"paid_out_m": out, "length_m": 10.0, "taut": taut}})[0]

    assert state(8.0) == "ok"
    assert state(8.5) == "warn"
    assert state(9.5) == "critical"
    assert state(3.0, taut=True) == "critical"


def test_faults_and_events_read_as_text() -> None:
    assert panels.fault_names({"faults": ["stall LF", "umbilical taut"]}) == ["stall LF", "umbilical taut"]
    assert panels.fault_names({"faults": 0x04}) == ["fault bits 0x04"]
    line = panels.event_line(
        {
            "kind": "faulted",
            "time_s": 3.25,
            "command_id": 2,
            "command": "ARC",
            "reason": "panic stop",
            "detail": {},
        }
    )
    assert "3.25 s" in line and "faulted" in line and "#2 ARC" in line and "panic stop" in line


def test_plot_puts_north_up_east_right_with_goal_waydisc_and_rover() -> None:
    lines, frame = render_track(
        [(0.0, 0.0), (0.5, 0.0), (1.0, 0.0)], (1.0, 0.0, 0.0), (3.0, 2.0), 0.5, 40, 15
    )
    assert len(lines) == 15 and all(len(line) == 40 for line in lines)
    goal_row, goal_col = frame.cell(3.0, 2.0)
    rover_row, rover_col = frame.cell(1.0, 0.0)
    assert lines[goal_row][goal_col] == GOAL_GLYPH
    assert lines[rover_row][rover_col] == "^"
    assert goal_row < rover_row and goal_col > rover_col  # north is up, east is right
    assert sum(line.count(WAYDISC_GLYPH) for line in lines) >= 8
    assert lines[frame.cell(0.0, 0.0)[0]][frame.cell(0.0, 0.0)[1]] == "."


def test_rover_glyph_follows_heading() -> None:
    assert [rover_glyph(math.radians(d)) for d in (0, 90, 180, -90)] == ["^", ">", "v", "<"]


def test_feed_remembers_the_waydisc_for_its_goal_after_the_command_ends(tick: Any) -> None:
    feed = FeedBuffer()
    feed.push_telemetry(tick())  # ARC_TO with waydisc_m 0.5 active, goal (4, 2)
    feed.push_telemetry(tick(active=None))
    assert feed.snapshot().waydisc_m == 0.5
    feed.push_telemetry(tick(active=None, goal=[1.0, 1.0]))
    assert feed.snapshot().waydisc_m is None


def test_feed_keeps_every_event_between_snapshots(tick: Any) -> None:
    feed = FeedBuffer()
    for k in range(5):
        feed.push_event({"kind": "accepted", "command_id": k})
    assert [e["command_id"] for e in feed.snapshot().events] == [0, 1, 2, 3, 4]
    assert feed.snapshot().events == []
