"""The physics plant's calibration errors, measured: a wheel-radius error drives that much farther on the
same encoder counts, a steer offset turns the rover while the encoders say straight; slip stays refused
there, saying why (tests/procedures/test_montecarlo_dispersions.py). (Three short drives: each is seconds
of CPU on 2 cores.)"""

from __future__ import annotations

import argparse

import pytest

from firmware_model import geometry
from vstb_sim import cli as sim_cli
from vstb_sim.errors import SimInputError
from vstb_sim.kinematic import wheel_commands_for_arc
from vstb_sim.physics import PhysicsPlant
from vstb_sim.terrain import make_terrain

pytestmark = pytest.mark.physics
TICK = geometry.CONTROL_TICK_S
DRIVE_S = 16.0
"""About 0.65 m at top speed."""


def _drive_straight(**calibration) -> tuple[float, float, float, tuple[float, ...], tuple[float, ...]]:
    """(x, y, heading, encoder wheel angles, encoder steer angles) after steering straight, then rolling."""
    plant = PhysicsPlant(make_terrain("flat"), **calibration)
    try:
        rates, steer = wheel_commands_for_arc(geometry.TOP_SPEED_M_S, 0.0)
        for _ in range(round(2.0 / TICK)):
            plant.step(TICK, (0.0,) * 6, steer)
        for _ in range(round(DRIVE_S / TICK)):
            state = plant.step(TICK, rates, steer)
        return state.x_m, state.y_m, state.heading_rad, state.wheel_angle_rad, state.steer_angle_rad
    finally:
        plant.close()


def test_calibration_errors_move_the_physics_rover_and_not_its_encoders() -> None:
    x0, y0, h0, wheels0, _ = _drive_straight()
    x1, _, _, wheels1, _ = _drive_straight(wheel_radius_error=0.03)
    # the same encoder counts (the rate loop holds the encoder rate), 3 % more ground
    assert sum(wheels1) / sum(wheels0) == pytest.approx(1.0, abs=0.005)
    assert x1 / x0 == pytest.approx(1.03, abs=0.006)
    # LF, LR, RF, RR: front corners toe right, rear ones left, 0.05 rad: an arc to the right
    offsets = (0.05, -0.05, 0.05, -0.05)
    _, y2, h2, _, steer2 = _drive_straight(steer_offset_rad=offsets)
    assert abs(h0) < 0.005 and abs(y0) < 0.01
    assert h2 > 0.02 and y2 > y0  # turned right (heading grows toward +y)
    # while the encoders say straight: what they read is the joints' tracking error under the scrub
    assert all(abs(a) < 0.1 * 0.05 for a in steer2)


def test_the_physics_plant_refuses_absurd_calibration_errors() -> None:
    with pytest.raises(SimInputError, match="PhysicsPlant wheel_radius_error"):
        PhysicsPlant(wheel_radius_error=0.9)
    with pytest.raises(SimInputError, match="PhysicsPlant steer_offset_rad"):
        PhysicsPlant(steer_offset_rad=(0.0, 0.0, 0.0))


def _args(*extra: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    sim_cli.register(parser.add_subparsers())
    return parser.parse_args(["sim", "--imu", "udp:127.0.0.1:9", "--plant", "physics", "--terrain", "flat",
                              *extra])


def test_vstb_sim_and_a_reset_give_the_physics_plant_its_calibration_errors() -> None:
    plant, *_ = sim_cli.build(_args("--wheel-radius-error", "0.01", "--steer-offset=0.001,-0.002,0.003,0"))
    try:
        assert plant._wheel_scale == 1.01 and plant._steer_offset == (0.001, -0.002, 0.003, 0.0)
    finally:
        plant.close()
    builder = sim_cli.PlantBuilder(_args())
    plant, _, _ = builder.run_start((0.0, 0.0, 0.0), 0, {"wheel_radius_error": -0.01,
                                                         "steer_offset_rad": [0.0, 0.0, 0.0, 0.002]})
    try:
        assert plant._wheel_scale == 0.99 and plant._steer_offset == (0.0, 0.0, 0.0, 0.002)
    finally:
        plant.close()
    with pytest.raises(sim_cli.SimArgError, match="no honest counterpart"):  # slip: the reset says why too
        builder.run_start((0.0, 0.0, 0.0), 0, {"slip": 0.1})
