"""Fixtures: the gateway's tick against a scripted testbed on an in-process virtual bus."""

from __future__ import annotations

import itertools
import json
import socket
from dataclasses import dataclass

import can
import pytest

from firmware_model.executive import MobilityModel
from firmware_model.interface import Sensors
from gateway.tick import Gateway, GatewayConfig
from logs.recorder import Recorder
from vstb_sim.standin.testbed import ScriptedTestbed
from wire.imu_link import ImuReceiver

_channels = itertools.count()


class SensorLog(MobilityModel):
    """The real model, keeping every Sensors snapshot it was given (to check what the gateway built)."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: list[Sensors] = []

    def tick(self, sensors: Sensors):
        self.seen.append(sensors)
        return super().tick(sensors)


class Events:
    """Collects what the gateway publishes."""

    def __init__(self) -> None:
        self.events: list[dict] = []
        self.telemetry: list[dict] = []

    def publish_event(self, event: dict) -> None:
        self.events.append(event)

    def publish_telemetry(self, telemetry: dict, payload: bytes) -> None:
        decoded = json.loads(payload)  # the tick's telemetry, encoded once (NaN-safe: compare the keys)
        assert set(decoded) == set(telemetry) and decoded["tick"] == telemetry["tick"], "payload is not it"
        self.telemetry.append(telemetry)


@dataclass
class Rig:
    gateway: Gateway
    testbed: ScriptedTestbed
    model: SensorLog
    published: Events
    recorder: Recorder


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def make_rig(tmp_path):
    made: list[tuple] = []

    def make(silent: tuple[str, ...] = (), start_angle_rad: float = 0.0, lose_imu_at: tuple[int, ...] = (),
             **config) -> Rig:
        channel = f"gw-test-{next(_channels)}"
        gw_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        tb_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        port = free_udp_port()
        imu = ImuReceiver(port, keep_raw=True)
        model = SensorLog()
        published = Events()
        recorder = Recorder(tmp_path / f"{channel}.mcap")
        gateway = Gateway(gw_bus, imu, model, recorder=recorder, publisher=published,
                          config=GatewayConfig(**config))
        testbed = ScriptedTestbed(tb_bus, port, silent=silent, start_angle_rad=start_angle_rad,
                                  lose_imu_at=lose_imu_at)
        made.append((gateway, testbed, recorder, imu, gw_bus, tb_bus))
        gateway.start()
        return Rig(gateway, testbed, model, published, recorder)

    yield make
    for gateway, testbed, recorder, imu, gw_bus, tb_bus in made:
        gateway.stop(send_stop=False)
        testbed.close()
        recorder.close()
        imu.close()
        gw_bus.shutdown()
        tb_bus.shutdown()
