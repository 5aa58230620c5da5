"""vstb/sim/control input checks: DBC ranges refused (never clamped), and reasons that stay short."""

from __future__ import annotations

import can
import pytest

from firmware_model.errors import QUOTE_MAX_CHARS
from vstb_sim.emulator import Emulator
from vstb_sim.kinematic import KinematicPlant
from wire.codec import limits


@pytest.fixture
def emulator():
    bus = can.Bus(interface="virtual", channel="vstb-sim-control-test")
    emu = Emulator(KinematicPlant(), bus)
    yield emu
    bus.shutdown()


@pytest.mark.parametrize("radius", [1e308, limits("HAZARD", "RADIUS")[1] + 0.001, 0.0, -1.0])
def test_an_obstacle_radius_outside_the_dbc_range_is_refused_with_the_range(emulator, radius):
    low, high = limits("HAZARD", "RADIUS")
    reply = emulator.control({"action": "add_obstacle", "x": 1.0, "y": 0.0, "radius": radius})
    assert reply["status"] == "rejected"
    assert f"({low:g}, {high:g}] m (HAZARD.RADIUS)" in reply["reason"]
    assert emulator.stats.control_rejected == 1
    emulator.begin_tick()
    emulator.finish_tick(wall_deadline=0.0)
    assert emulator.obstacles == []  # nothing was added, clamped or otherwise


def test_the_largest_radius_the_dbc_carries_is_accepted(emulator):
    high = limits("HAZARD", "RADIUS")[1]
    reply = emulator.control({"action": "add_obstacle", "x": 1.0, "y": 0.0, "radius": high})
    assert reply == {"status": "ok", "obstacle": [1.0, 0.0, high]}


@pytest.mark.parametrize("request_obj", [
    {"action": "x" * 50_000},
    {"action": "move_anchor", "x": "y" * 50_000, "y": 0.0},
    {"action": "inject_fault", "kind": "z" * 50_000},
    {"action": "inject_fault", "kind": "drive_stall", "node": "n" * 50_000},
])
def test_control_reasons_quote_at_most_80_characters(emulator, request_obj):
    reply = emulator.control(request_obj)
    assert reply["status"] == "rejected"
    assert "chars)" in reply["reason"] and len(reply["reason"]) < QUOTE_MAX_CHARS + 150
