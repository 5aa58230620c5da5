"""A reset that carries plant fields (Monte Carlo's draw) begins exactly the run a fresh emulator started
with the same command line would, refuses bad fields with a reason that names them and changes nothing
then, and a plain reset goes back to the emulator's own command line. A terrain turned by -h faces a
rover at heading 0 as the unturned one faces it at heading h."""

from __future__ import annotations

import argparse
import itertools
import math

import can
import pytest

from firmware_model import geometry
from firmware_model.interface import ImuSample
from vstb_sim.cli import PlantBuilder, SimArgError, build, register
from vstb_sim.emulator import SEED_RANGE, Emulator
from vstb_sim.kinematic import KinematicPlant
from vstb_sim.standin.commander import Commander
from vstb_sim.terrain import make_terrain
from wire.codec import Codec
from wire.imu_link import ImuReceiver, ImuSender

_channels = itertools.count()
FIELDS = {
    "terrain": "sand",
    "terrain_seed": 11,
    "terrain_rotation_rad": 0.7,
    "cable_length_m": 20.0,
    "slip": 0.05,
    "sand_slip": 0.25,
    "wheel_radius_error": 0.01,
    "steer_offset_rad": [0.004, -0.003, 0.002, 0.001],
    "gyro_bias_rad_s": [1e-5, -2e-5, 3e-6],
    "gyro_noise_rad_s": 1e-4,
}
SAME_AS_OPTIONS = ["--terrain", "sand", "--seed", "11", "--terrain-rotation", "0.7", "--cable-length", "20",
                   "--slip", "0.05", "--sand-slip", "0.25", "--wheel-radius-error", "0.01",
                   "--steer-offset", "0.004,-0.003,0.002,0.001", "--gyro-bias", "1e-05,-2e-05,3e-06",
                   "--gyro-noise", "0.0001"]


def sim_args(*extra: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    return parser.parse_args(["sim", "--imu", "udp:127.0.0.1:9", "--plant", "kinematic", *extra])


class Rig:
    """An emulator built as `vstb sim` builds it, with a commander on one virtual bus, in one thread."""

    def __init__(self, args: argparse.Namespace) -> None:
        channel = f"vstb-reset-plant-{next(_channels)}"
        self.emu_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.cmd_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        plant, config, faults, obstacles, _ = build(args)
        self.truth: list[dict] = []
        self.emu = Emulator(plant, self.emu_bus, config=config, faults=faults, obstacles=obstacles,
                            truth_sink=self.truth.append, plant_factory=PlantBuilder(args))
        self.emu.tx_log = []
        self.cmd = Commander(self.cmd_bus)

    def run(self, ticks: int) -> None:
        for _ in range(ticks):
            self.emu.begin_tick()
            self.cmd.poll()
            self.cmd.answer()
            self.emu.finish_tick()

    def drive(self, ticks: int) -> tuple[list[dict], list[tuple[str, dict]]]:
        """An arc through the sand patch ahead for `ticks` ticks; the truth and the frames sent meanwhile,
        decoded, but SYNC's IMU_COUNT: it counts IMU samples since the emulator started, across resets
        (the gateway takes it relative to what it received)."""
        truth, frames = len(self.truth), len(self.emu.tx_log or [])
        self.cmd.drive_arc(geometry.TOP_SPEED_M_S, 0.1)
        self.run(ticks)
        codec, sent = Codec(), []
        for msg in (self.emu.tx_log or [])[frames:]:
            decoded = codec.decode(msg)
            assert decoded is not None
            signals = {k: v for k, v in decoded.signals.items() if (decoded.name, k) != ("SYNC", "IMU_COUNT")}
            sent.append((decoded.name, signals))
        return self.truth[truth:], sent

    def close(self) -> None:
        self.emu.plant.close()
        self.emu_bus.shutdown()
        self.cmd_bus.shutdown()


@pytest.fixture
def rigs():
    made: list[Rig] = []

    def make(*extra: str) -> Rig:
        made.append(Rig(sim_args(*extra)))
        return made[-1]

    yield make
    for rig in made:
        rig.close()


def test_a_reset_with_plant_fields_is_the_run_of_a_fresh_emulator_with_those_options(rigs) -> None:
    nominal = rigs()  # flat, seed 0, 30 m cable, default gyro, no slip
    nominal.drive(30)  # leave a run behind it
    reply = nominal.emu.control({"action": "reset", "seed": 11, "plant": FIELDS})
    assert reply["status"] == "ok" and reply["plant"] == FIELDS, reply
    fresh = rigs(*SAME_AS_OPTIONS)
    assert fresh.emu.control({"action": "reset"})["status"] == "ok"  # seed 11 from --seed
    reused_run, reused_frames = nominal.drive(160)
    fresh_run, fresh_frames = fresh.drive(160)
    assert reused_run == fresh_run  # bit for bit: truth, tick, sim time
    assert reused_frames == fresh_frames  # every status frame, SYNC and heartbeat
    assert nominal.emu.plant.terrain == fresh.emu.plant.terrain and nominal.emu.plant.slip == 0.05
    assert nominal.emu.config.imu == fresh.emu.config.imu
    assert nominal.emu.control({"action": "state"})["cable_length_m"] == 20.0
    wheels_in_sand = [s for t in reused_run for s in t["wheel_slip"] if s > 0.2]
    assert wheels_in_sand  # the turned sand patch was driven into: the draw's terrain is the one in use


def test_a_plain_reset_goes_back_to_the_command_line_state(rigs) -> None:
    rig = rigs("--obstacle", "3,1,0.4")
    start_imu = rig.emu.config.imu
    reply = rig.emu.control({"action": "reset", "plant": {"terrain": "rocks", "terrain_seed": 3}})
    assert reply["status"] == "ok", reply
    rig.run(1)
    hazards = [(r.x_m, r.y_m, r.radius_m) for r in make_terrain("rocks", seed=3).hazard_rocks()]
    assert rig.emu.obstacles == [*hazards, (3.0, 1.0, 0.4)]  # the reset's terrain brings its hazards
    assert rig.emu.control({"action": "reset"})["status"] == "ok"
    rig.run(1)
    assert rig.emu.plant.terrain.name == "marsyard" and rig.emu.obstacles == [(3.0, 1.0, 0.4)]
    assert rig.emu.config.imu == start_imu and rig.emu.plant.umbilical.length_m == 30.0


@pytest.mark.parametrize(("plant", "why"), [
    ("flat", "'plant' must be an object"),
    ({"mud": 1}, "unknown plant field 'mud'"),
    ({"slip": "lots"}, "'slip' must be a finite number"),
    ({"slip": float("inf")}, "'slip' must be a finite number"),
    ({"slip": True}, "'slip' must be a finite number"),
    ({"slip": 1.5}, "slip must be in [0, 1)"),
    ({"terrain": 3}, "'terrain' must be a text"),
    ({"terrain": "mud"}, "unknown terrain 'mud'"),
    ({"terrain": "slope:45"}, "slope angle must be in"),
    ({"terrain_seed": -1}, "'terrain_seed' must be an integer"),
    ({"steer_offset_rad": [0.1, 0.2]}, "'steer_offset_rad' must be a list of 4 numbers"),
    ({"steer_offset_rad": [0.9, 0.0, 0.0, 0.0]}, "steer_offset_rad must be 4 angles"),
    ({"wheel_radius_error": 0.7}, "wheel_radius_error must be within"),
    ({"gyro_noise_rad_s": -1.0}, "reset: plant gyro_noise_rad_s: --gyro-noise must be a number in [0, "),
    ({"cable_length_m": 0.0}, "cable"),
    ({"terrain_rotation_rad": float("nan")}, "'terrain_rotation_rad' must be a finite number"),
])
def test_a_reset_with_a_bad_plant_field_is_refused_naming_it_and_changes_nothing(rigs, plant, why) -> None:
    rig = rigs()
    rig.run(3)
    before = rig.emu.plant
    reply = rig.emu.control({"action": "reset", "plant": plant})
    assert reply["status"] == "rejected" and why in reply["reason"], reply
    rig.run(1)
    assert rig.emu.plant is before and rig.emu.tick == 4 and rig.emu.resets == 0


def test_a_turned_terrain_faces_a_rover_at_heading_0_as_the_unturned_one_at_heading_h() -> None:
    for name, seed in (("slope:12.5", 0), ("marsyard", 4), ("sand", 2), ("rocks", 9)):
        terrain = make_terrain(name, seed=seed)
        assert terrain.rotated(0.0) is terrain
        for h in (0.3, -2.0, math.pi):
            turned = terrain.rotated(-h)
            c, s = math.cos(-h), math.sin(-h)
            for x, y in ((1.0, 0.5), (-3.0, 2.0), (4.0, 0.0), (10.0, -7.0)):
                here = (c * x - s * y, s * x + c * y)
                assert turned.elevation_m(*here) == pytest.approx(terrain.elevation_m(x, y), abs=1e-9)
                assert turned.in_sand(*here) == terrain.in_sand(x, y)
            at_h = KinematicPlant(terrain, start=(0.0, 0.0, h)).state()
            at_0 = KinematicPlant(turned, start=(0.0, 0.0, 0.0)).state()
            assert (at_0.roll_rad, at_0.pitch_rad, at_0.z_m) == pytest.approx(
                (at_h.roll_rad, at_h.pitch_rad, at_h.z_m), abs=1e-9)
    slope = make_terrain("slope:10")
    assert KinematicPlant(slope.rotated(-math.pi), start=(0.0, 0.0, 0.0)).state().pitch_rad == pytest.approx(
        -math.radians(10.0), abs=1e-9)  # facing downhill


@pytest.fixture
def imu_link(free_port):
    """A real MAVLink IMU link on loopback (it packs float32, as the gateway's link does)."""
    port = free_port()
    with ImuReceiver(port) as receiver, ImuSender(port) as sender:
        yield sender, receiver


def _samples(receiver: ImuReceiver) -> list[ImuSample]:
    return [s for s in receiver.poll() if isinstance(s, ImuSample)]


@pytest.mark.parametrize(("plant", "why"), [
    ({"gyro_noise_rad_s": 1e300},
     "reset: plant gyro_noise_rad_s: --gyro-noise must be a number in [0, 17.4533] rad/s"),
    ({"gyro_noise_rad_s": 17.5}, "--gyro-noise must be a number in [0, 17.4533] rad/s"),
    ({"gyro_bias_rad_s": [1e300, 0.0, 0.0]},
     "reset: plant gyro_bias_rad_s: --gyro-bias must be numbers in [-17.4533, 17.4533] rad/s"),
    ({"gyro_bias_rad_s": [0.0, -18.0, 0.0]}, "--gyro-bias must be numbers in [-17.4533, 17.4533] rad/s"),
])
def test_a_gyro_error_beyond_the_imus_full_scale_is_refused_and_the_imu_goes_on(rigs, imu_link, plant, why):
    """A 1e300 rad/s gyro noise or bias was answered ok, then the emulator died packing the first IMU
    sample (OverflowError: float too large to pack with f format). The bound is the gyro's full scale."""
    sender, receiver = imu_link
    rig = rigs()
    rig.emu.imu_link = sender
    rig.run(2)
    reply = rig.emu.control({"action": "reset", "plant": plant})
    assert reply["status"] == "rejected" and why in reply["reason"], reply
    rig.run(3)
    assert rig.emu.tick == 5 and rig.emu.resets == 0
    assert len(_samples(receiver)) == 5  # one a tick, before and after the refusal
    assert rig.emu.stats.imu_errors == 0


def test_a_gyro_error_at_full_scale_is_taken_and_its_samples_fit_the_link(rigs, imu_link) -> None:
    sender, receiver = imu_link
    rig = rigs()
    rig.emu.imu_link = sender
    full = geometry.IMU_GYRO_RANGE_RAD_S
    reply = rig.emu.control({"action": "reset", "plant": {"gyro_bias_rad_s": [0.0, 0.0, -full],
                                                          "gyro_noise_rad_s": full}})
    assert reply["status"] == "ok", reply
    rig.run(4)
    assert rig.emu.resets == 1 and rig.emu.config.imu.gyro_noise_rad_s == full
    assert len(_samples(receiver)) + receiver.stats.implausible == 4  # sent, every one (some beyond scale)


def test_an_imu_sample_that_does_not_fit_mavlink_is_dropped_and_counted_not_fatal(rigs, imu_link) -> None:
    """The last guard (e.g. a physics blow-up): the sample is not sent, SYNC's IMU_COUNT does not count it,
    and the next one goes out."""
    sender, receiver = imu_link
    rig = rigs()
    rig.emu.imu_link = sender
    real = rig.emu._imu.sample
    blown = [True]

    def sample(state):
        good = real(state)
        if blown and blown.pop():
            return ImuSample(good.time_s, (1e300, 0.0, 0.0), good.accel_m_s2, good.roll_rad, good.pitch_rad)
        return good

    rig.emu._imu.sample = sample  # type: ignore[method-assign]
    rig.run(3)
    assert rig.emu.tick == 3 and rig.emu.stats.imu_errors == 1 and rig.emu.stats.imu_sent == 2
    assert [s.time_s for s in _samples(receiver)] == [0.125, 0.25]


def test_an_anchor_behind_a_queued_reset_is_checked_against_the_reset_start(rigs) -> None:
    """A move_anchor after a reset applies to the reset's rover: the cable must reach it there."""
    rig = rigs()
    rig.run(2)
    assert rig.emu.control({"action": "move_anchor", "x": -25.0, "y": 0.0})["status"] == "ok"  # 25 m
    assert rig.emu.control({"action": "reset", "start": [10.0, 0.0, 0.0]})["status"] == "ok"
    reply = rig.emu.control({"action": "move_anchor", "x": -25.0, "y": 0.0})  # 35 m from (10, 0)
    assert reply["status"] == "rejected", reply
    assert "from the rover at (10.000, 0.000) m: the anchor must be within the 30 m cable" in reply["reason"]
    rig.run(2)
    assert rig.emu.resets == 1 and rig.emu.tick == 2  # ticks 0 and 1 of the new run
    assert (rig.emu.plant.state().x_m, rig.emu.plant.state().y_m) == (10.0, 0.0)
    assert rig.emu.plant.umbilical.anchor_x_m == 0.0  # the first move went to the run the reset ended


@pytest.mark.parametrize("seed", [-1, SEED_RANGE.stop])
def test_the_command_line_and_a_reset_refuse_the_same_seeds(rigs, seed) -> None:
    """One range for --seed, a reset's seed and its terrain_seed (--seed -1 was taken, a reset's refused)."""
    with pytest.raises(SimArgError, match=rf"--seed {seed}: must be an integer in 0\.\.4294967295"):
        build(sim_args("--seed", str(seed)))
    rig = rigs()
    for reply in (rig.emu.control({"action": "reset", "seed": seed}),
                  rig.emu.control({"action": "reset", "plant": {"terrain_seed": seed}})):
        assert reply["status"] == "rejected", reply
        assert "must be an integer in 0..4294967295" in reply["reason"], reply
    assert build(sim_args("--seed", str(SEED_RANGE.stop - 1)))[1].seed == SEED_RANGE.stop - 1
    assert rig.emu.control({"action": "reset", "seed": SEED_RANGE.stop - 1})["status"] == "ok"
