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


def _tick(emulator: Emulator, ticks: int = 1) -> None:
    for _ in range(ticks):
        emulator.begin_tick()
        emulator.finish_tick(wall_deadline=0.0)


@pytest.mark.parametrize(("x", "y"), [(1e200, 0.0), (1e308, 0.0), (0.0, -1e308), (1e6, 0.0), (30.001, 0.0)])
def test_an_anchor_the_cable_cannot_reach_from_the_rover_is_refused_and_the_run_goes_on(emulator, x, y):
    """The buddies cannot carry the anchor beyond the cable: 1e200 m once killed the emulator at the next
    tick (OverflowError in the terrain), 1e6 m made the rover jump 1e6 m in one tick."""
    _tick(emulator, 2)
    before = emulator.plant.state()
    reply = emulator.control({"action": "move_anchor", "x": x, "y": y})
    assert reply["status"] == "rejected"
    assert "move_anchor: 'x', 'y'" in reply["reason"] and "within the 30 m cable" in reply["reason"], reply
    _tick(emulator, 3)  # still ticking: nothing was queued
    assert emulator.tick == 5
    after = emulator.plant.state()
    assert (after.x_m, after.y_m) == (before.x_m, before.y_m)
    assert (emulator.plant.umbilical.anchor_x_m, emulator.plant.umbilical.anchor_y_m) == (0.0, 0.0)


def test_an_anchor_the_cable_just_reaches_is_walked_there(emulator):
    reply = emulator.control({"action": "move_anchor", "x": 0.0, "y": -30.0})
    assert reply["status"] == "ok", reply
    _tick(emulator)
    assert (emulator.plant.umbilical.anchor_x_m, emulator.plant.umbilical.anchor_y_m) == (0.0, -30.0)
    assert (emulator.plant.state().x_m, emulator.plant.state().y_m) == (0.0, 0.0)  # no pull


@pytest.mark.parametrize(("x", "y", "field"),
                         [(1e308, 0.0, "'x'"), (0.0, -1e308, "'y'"), (1000.5, 0.0, "'x'")])
def test_an_obstacle_outside_the_site_is_refused_naming_the_field(emulator, x, y, field):
    reply = emulator.control({"action": "add_obstacle", "x": x, "y": y, "radius": 0.5})
    assert reply["status"] == "rejected"
    assert f"add_obstacle: {field} must be within +-1000 m (the site" in reply["reason"], reply
    _tick(emulator, 2)
    assert emulator.tick == 2 and emulator.obstacles == []


@pytest.mark.parametrize(("times", "field"), [
    ({"at_s": 1e308}, "'at_s'"),
    ({"at_s": 5e6}, "'at_s'"),
    ({"at_s": 1.0, "duration_s": 1e308}, "'duration_s'"),
])
def test_a_fault_beyond_the_sim_time_the_testbed_carries_is_refused_naming_the_field(emulator, times, field):
    reply = emulator.control({"action": "inject_fault", "kind": "crash", **times})
    assert reply["status"] == "rejected"
    assert f"fault crash: {field} must be at most 4.29497e+06 s (the sim time SYNC.SIM_TIME_MS" in (
        reply["reason"])
    _tick(emulator, 2)
    assert emulator.tick == 2 and emulator.faults.faults == []
