"""Physics sanity of the pybullet plant (kept few and short: each is seconds of CPU on 2 cores)."""

from __future__ import annotations

import math

import pytest

from firmware_model import geometry
from vstb_sim.kinematic import KinematicPlant, wheel_commands_for_arc, wheel_commands_for_turn
from vstb_sim.physics import PhysicsPlant
from vstb_sim.terrain import make_terrain
from vstb_sim.umbilical import Umbilical
from vstb_sim.urdf import URDF_PATH, rover_urdf
from wire.codec import frame_id

pytestmark = pytest.mark.physics
TICK = geometry.CONTROL_TICK_S


@pytest.fixture
def plants():
    made = []

    def factory(cls=PhysicsPlant, *args, **kwargs):
        plant = cls(*args, **kwargs)
        made.append(plant)
        return plant

    yield factory
    for plant in made:
        plant.close()


def _drive(plant, seconds: float, rates, steer) -> None:
    for _ in range(round(seconds / TICK)):
        plant.step(TICK, rates, steer)


def test_urdf_file_is_generated_from_geometry():
    assert URDF_PATH.read_text() == rover_urdf(), "run `python -m vstb_sim.urdf` to regenerate rover.urdf"


def test_rover_stands_on_six_wheels_at_900_kg(plants):
    plant = plants()
    state = plant.state()
    assert all(state.wheel_contact)
    assert abs(state.z_m) < 0.005 and abs(state.pitch_rad) < 1e-3 and abs(state.roll_rad) < 1e-3
    c = plant._client
    mass = sum(c.getDynamicsInfo(plant._rover, link)[0] for link in range(-1, c.getNumJoints(plant._rover)))
    assert mass == pytest.approx(geometry.ROVER_MASS_KG)


def test_straight_1m_by_the_encoders_ends_within_2cm(make_rig):
    rig = make_rig(plant=PhysicsPlant())
    rig.cmd.drive_arc(geometry.TOP_SPEED_M_S, 0.0)
    travelled = 0.0
    for _ in range(400):
        rig.run(1)
        angles = [rig.cmd.status(f"DRIVE_STATUS_{w}")["ANGLE"] for w in geometry.WHEELS]
        travelled = sum(angles) / 6 * geometry.WHEEL_RADIUS_M
        if travelled >= 1.0:
            break
    rig.cmd.stop()
    rig.run(8)
    state = rig.emu.plant.state()
    assert travelled == pytest.approx(1.0, abs=0.01)
    assert state.x_m == pytest.approx(1.0, abs=0.02)
    assert abs(state.y_m) < 0.02
    assert abs(state.heading_rad) < math.radians(0.5)


def test_arc_matches_the_kinematic_answer(plants):
    rates, steer = wheel_commands_for_arc(geometry.TOP_SPEED_M_S, 0.25)
    hold = (0.0,) * 6
    results = []
    for cls in (PhysicsPlant, KinematicPlant):
        plant = plants(cls)
        _drive(plant, 3.0, hold, steer)  # steer first, then roll
        _drive(plant, 30.0, rates, steer)
        results.append(plant.state())
    phys, kin = results
    assert kin.heading_rad > math.radians(12)  # a real arc: ~0.3 rad
    assert math.hypot(phys.x_m - kin.x_m, phys.y_m - kin.y_m) < 0.05
    assert abs(phys.heading_rad - kin.heading_rad) < math.radians(2.0)


def test_turn_in_place_turns_about_the_rnav_origin(plants):
    plant = plants()
    corners = tuple(geometry.TURN_IN_PLACE_STEER_RAD[c] for c in geometry.STEERED)
    _drive(plant, 5.0, (0.0,) * 6, corners)
    rates, steer = wheel_commands_for_turn(0.03)
    _drive(plant, 20.0, rates, steer)
    state = plant.state()
    assert state.heading_rad > math.radians(25)
    assert math.hypot(state.x_m, state.y_m) < 0.02


def test_sand_produces_measurable_slip_and_flat_does_not(plants):
    rates, steer = wheel_commands_for_arc(geometry.TOP_SPEED_M_S, 0.0)
    slips = {}
    for name in ("flat", "sand"):
        plant = plants(
            PhysicsPlant, make_terrain(name, seed=0), start=(3.0, 0.0, 0.0)
        )  # sand patch at (4, 0)
        start_angle = plant.state().wheel_angle_rad[1]
        _drive(plant, 12.0, rates, steer)
        state = plant.state()
        wheel_travel = (state.wheel_angle_rad[1] - start_angle) * geometry.WHEEL_RADIUS_M
        slips[name] = 1.0 - (state.x_m - 3.0) / wheel_travel
        assert wheel_travel > 0.45
    assert abs(slips["flat"]) < 0.01
    assert slips["sand"] > 0.1


def test_differential_keeps_six_wheels_on_the_ground_over_a_rock(plants):
    plant = plants(PhysicsPlant, extra_rocks=((1.7, -1.1, 0.3, 0.15),))  # under the left wheels
    c = plant._client
    joint = {c.getJointInfo(plant._rover, i)[1].decode(): i for i in range(c.getNumJoints(plant._rover))}
    rates, steer = wheel_commands_for_arc(geometry.TOP_SPEED_M_S, 0.0)
    lifted = []
    for _ in range(round(12.0 / TICK)):
        state = plant.step(TICK, rates, steer)
        assert all(state.wheel_contact), f"a wheel left the ground at x={state.x_m:.3f}"
        left = c.getJointState(plant._rover, joint["rocker_L"])[0]
        right = c.getJointState(plant._rover, joint["rocker_R"])[0]
        assert left == pytest.approx(-right, abs=1e-3)  # the differential: rockers turn opposite
        lifted.append((abs(left), state.pitch_rad, state.roll_rad))
    rocker, pitch, roll = max(lifted)
    assert rocker > math.radians(2.0)  # the left front wheel did climb the rock
    assert pitch == pytest.approx(rocker, rel=0.1)  # body pitches at the mean of the two rockers
    assert roll > math.radians(1.0)  # left side up


def test_umbilical_pulls_back_at_the_limit(plants):
    plant = plants(PhysicsPlant, umbilical=Umbilical(length_m=0.3))
    rates, steer = wheel_commands_for_arc(geometry.TOP_SPEED_M_S, 0.0)
    _drive(plant, 14.0, rates, steer)
    state = plant.state()
    assert state.umbilical.taut
    assert state.umbilical.tension_n > 500.0
    assert state.x_m < 0.35  # 0.58 m of wheel travel, held near the 0.3 m limit


def test_physics_status_stream_is_deterministic(make_rig):
    streams = []
    for _ in range(2):
        rig = make_rig(plant=PhysicsPlant(make_terrain("marsyard", seed=3)))
        rig.emu.tx_log = []
        rig.cmd.drive_arc(geometry.TOP_SPEED_M_S, 0.3)
        rig.run(32)
        streams.append([(m.arbitration_id, bytes(m.data)) for m in rig.emu.tx_log])
    assert len(streams[0]) > 32 * 13
    assert streams[0] == streams[1]
    angles = [f for f in streams[0] if f[0] == frame_id("DRIVE_STATUS_LF")]  # it changes as the wheel turns
    assert angles[-1] != angles[0]


def test_parked_rover_stays_put_after_a_tight_arc_and_on_a_slope(plants):
    rates, steer = wheel_commands_for_arc(geometry.TOP_SPEED_M_S, 0.6)
    plant = plants()
    _drive(plant, 8.0, rates, steer)
    _drive(plant, 1.0, (0.0,) * 6, steer)  # decelerate and brake
    before = plant.state()
    _drive(plant, 20.0, (0.0,) * 6, steer)
    after = plant.state()
    assert math.hypot(after.x_m - before.x_m, after.y_m - before.y_m) < 0.002
    assert abs(after.heading_rad - before.heading_rad) < 0.002
    # the parking brake lets go when the wheels drive again
    _drive(plant, 4.0, rates, steer)
    assert math.hypot(plant.state().x_m - after.x_m, plant.state().y_m - after.y_m) > 0.05
    slope = plants(PhysicsPlant, make_terrain("slope:20", seed=0))
    start = slope.state()
    _drive(slope, 10.0, (0.0,) * 6, (0.0,) * 4)
    assert abs(slope.state().x_m - start.x_m) < 0.002
