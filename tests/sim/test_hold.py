"""Paced lockstep, emulator side: GATEWAY_HEARTBEAT(STATE=4) holds the tick; a dead gateway still
lets the drives stop on their deadman."""

from __future__ import annotations

import threading

import pytest

from firmware_model import geometry
from vstb_sim.emulator import GATEWAY_HOLD, EmulatorConfig
from vstb_sim.nodes import FAULT_DEADMAN

LOCKSTEP_TIMEOUT_S = 2.0
HOLD_PERIOD_S = 0.25
HOLDS = 20
"""20 holds 0.25 s apart: 5 s of wall, 2.5 times the lockstep timeout. Each gap leaves 1.75 s of slack
before the timeout (it was 0.45 s with 0.05 s holds and a 0.5 s timeout, which a loaded machine's stall
of the holding thread could exceed and turn into a miss)."""


def _hold(rig, tick: int) -> None:
    rig.cmd_bus.send(rig.cmd.codec.encode("GATEWAY_HEARTBEAT", {"TICK": tick, "STATE": GATEWAY_HOLD,
                                                                 "COUNTER": 0}))


def test_hold_heartbeats_keep_the_emulator_waiting_for_the_tick_past_its_timeout(make_rig):
    rig = make_rig(config=EmulatorConfig(lockstep_timeout_s=LOCKSTEP_TIMEOUT_S))
    rig.cmd.drive_arc(geometry.TOP_SPEED_M_S, 0.0)
    rig.run(4)
    x_before = rig.emu.plant.state().x_m
    rig.emu.begin_tick()
    rig.cmd.poll()
    held_at = rig.emu.tick
    stepped_while_held: list[int] = []

    def gateway() -> None:  # holds tick `held_at`, then ends it with its commands
        stop = threading.Event()
        for _ in range(HOLDS):
            _hold(rig, held_at)
            stepped_while_held.append(rig.emu.tick)
            stop.wait(HOLD_PERIOD_S)
        rig.cmd.answer()

    thread = threading.Thread(target=gateway)
    thread.start()
    answered = rig.emu.finish_tick()
    thread.join()
    assert answered is True and rig.emu.stats.missed_ticks == 0
    assert rig.emu.stats.hold_heartbeats == HOLDS
    assert set(stepped_while_held) == {held_at}  # the plant did not step while the gateway held
    assert rig.emu.tick == held_at + 1 and rig.emu.plant.state().x_m > x_before


def test_a_gateway_that_dies_while_holding_is_a_miss_and_the_drives_stop_on_their_deadman(make_rig):
    rig = make_rig(config=EmulatorConfig(lockstep_timeout_s=0.1))
    rig.cmd.drive_arc(geometry.TOP_SPEED_M_S, 0.0)
    rig.run(16)
    assert rig.cmd.status("DRIVE_STATUS_RM")["RATE"] > 0.16
    rig.emu.begin_tick()
    rig.cmd.poll()
    for _ in range(3):  # a few holds, then the gateway is gone
        _hold(rig, rig.emu.tick)
    assert rig.emu.finish_tick() is False
    assert rig.emu.stats.hold_heartbeats == 3 and rig.emu.stats.missed_ticks == 1
    rig.cmd.silent = True
    rig.run(8)
    status = rig.cmd.status("DRIVE_STATUS_RM")
    assert status["FAULT"] & FAULT_DEADMAN and status["RATE"] == pytest.approx(0.0)
