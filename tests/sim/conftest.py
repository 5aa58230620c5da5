"""Shared rig for the emulator tests: an in-process Emulator and a Commander on one virtual bus."""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import can
import pytest

from vstb_sim.emulator import Emulator, EmulatorConfig
from vstb_sim.faults import FaultSchedule
from vstb_sim.kinematic import KinematicPlant
from vstb_sim.standin.commander import Commander

_channels = itertools.count()


@dataclass
class FakeImuLink:
    """Collects what the emulator would put on the MAVLink link."""

    imu: list = field(default_factory=list)
    vo: list = field(default_factory=list)
    heartbeats: int = 0

    def send_heartbeat(self) -> None:
        self.heartbeats += 1

    def send_imu(self, sample, yaw_rad: float = 0.0) -> None:
        self.imu.append(sample)

    def send_vo_fix(self, fix) -> None:
        self.vo.append(fix)


class Rig:
    """Emulator + commander, ticked in one thread: begin_tick, commander answers, finish_tick."""

    def __init__(self, plant=None, faults=None, obstacles=None, config=None, crash=None) -> None:
        channel = f"vstb-sim-test-{next(_channels)}"
        self.emu_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.cmd_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.imu = FakeImuLink()
        kwargs = {} if crash is None else {"crash": crash}
        self.emu = Emulator(
            plant or KinematicPlant(),
            self.emu_bus,
            config=config or EmulatorConfig(),
            imu_link=self.imu,
            faults=faults or FaultSchedule(),
            obstacles=obstacles,
            **kwargs,
        )
        self.cmd = Commander(self.cmd_bus)

    def run(self, ticks: int) -> None:
        for _ in range(ticks):
            self.emu.begin_tick()
            self.cmd.poll()
            self.cmd.answer()
            # every answer is already queued on the virtual bus: no wall wait needed
            self.emu.finish_tick(wall_deadline=0.0 if self.cmd.silent else None)

    def close(self) -> None:
        self.emu.plant.close()
        self.emu_bus.shutdown()
        self.cmd_bus.shutdown()


@pytest.fixture
def make_rig():
    rigs: list[Rig] = []

    def factory(**kwargs) -> Rig:
        rig = Rig(**kwargs)
        rigs.append(rig)
        return rig

    yield factory
    for rig in rigs:
        rig.close()
