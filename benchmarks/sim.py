"""Emulator speed, measured as ratios in one run (a benchmark, not a test).

Three layers of the same physics model, so the overhead of each is a ratio, not a guess:
- bare: pybullet stepping the rover with no Python work per step (`bare_step_rate_hz`);
- plant: PhysicsPlant.step (actuators, rate loop, umbilical, sand, truth read-out), no bus;
- emulator: the full lockstep tick on a virtual bus, answered by the in-process Commander
  (status frames, SYNC, commands, heartbeat, IMU model), for the physics and the kinematic plant.
Real-time factor (RTF) is sim seconds per wall second. `python -m benchmarks.sim [SIM_S]` prints JSON;
`python -m benchmarks.sim --steps` prints the physics sanity figures at 1/240, 1/120 and 1/80 s steps.
"""

from __future__ import annotations

import itertools
import json
import sys
import time
from typing import Any

import can

from firmware_model import geometry
from vstb_sim.emulator import Emulator, EmulatorConfig
from vstb_sim.kinematic import KinematicPlant, wheel_commands_for_arc
from vstb_sim.physics import PhysicsPlant
from vstb_sim.standin.commander import Commander
from vstb_sim.terrain import make_terrain

_channels = itertools.count()


def _make_plant(kind: str, terrain: str, seed: int):
    if kind == "physics":
        return PhysicsPlant(make_terrain(terrain, seed))
    if kind == "kinematic":
        return KinematicPlant(make_terrain(terrain, seed))
    raise ValueError(f"plant must be physics or kinematic, got {kind!r}")


def emulator_rtf(kind: str, sim_s: float = 20.0, terrain: str = "marsyard", seed: int = 0) -> dict[str, Any]:
    """Lockstep RTF of the whole emulator tick with an in-process commander driving an arc."""
    channel = f"vstb-sim-bench-{next(_channels)}"
    emu_bus = can.Bus(interface="virtual", channel=channel)
    cmd_bus = can.Bus(interface="virtual", channel=channel)
    plant = _make_plant(kind, terrain, seed)
    try:
        emu = Emulator(plant, emu_bus, config=EmulatorConfig(seed=seed))
        cmd = Commander(cmd_bus)
        cmd.drive_arc(geometry.TOP_SPEED_M_S, 0.2)
        ticks = round(sim_s / geometry.CONTROL_TICK_S)
        start = time.perf_counter()
        for _ in range(ticks):
            emu.begin_tick()
            cmd.poll()
            cmd.answer()
            emu.finish_tick()
        wall = time.perf_counter() - start
    finally:
        plant.close()
        emu_bus.shutdown()
        cmd_bus.shutdown()
    return {
        "plant": kind,
        "sim_s": ticks * geometry.CONTROL_TICK_S,
        "wall_s": round(wall, 3),
        "rtf": round(ticks * geometry.CONTROL_TICK_S / wall, 2),
        "frames_tx": emu.stats.frames_tx,
        "missed_ticks": emu.stats.missed_ticks,
    }


def plant_rtf(sim_s: float = 20.0, terrain: str = "marsyard", seed: int = 0) -> dict[str, Any]:
    """RTF of PhysicsPlant.step alone (no bus) and the bare pybullet rate of the same model."""
    plant = PhysicsPlant(make_terrain(terrain, seed))
    try:
        rates, steer = wheel_commands_for_arc(geometry.TOP_SPEED_M_S, 0.2)
        ticks = round(sim_s / geometry.CONTROL_TICK_S)
        start = time.perf_counter()
        for _ in range(ticks):
            plant.step(geometry.CONTROL_TICK_S, rates, steer)
        wall = time.perf_counter() - start
        bare_hz = plant.bare_step_rate_hz(steps=2000)
    finally:
        plant.close()
    return {
        "plant_rtf": round(ticks * geometry.CONTROL_TICK_S / wall, 2),
        "bare_step_hz": round(bare_hz, 1),
        "physics_step_s": plant.physics_step_s,
        "bare_rtf": round(bare_hz * plant.physics_step_s, 2),
    }


def physics_step_accuracy(step_s: float) -> dict[str, Any]:
    """The physics sanity figures at one pybullet step (how the default step was chosen)."""
    import math

    from vstb_sim.kinematic import wheel_commands_for_turn

    tick = geometry.CONTROL_TICK_S

    def drive(plant, seconds: float, rates, steer) -> None:
        for _ in range(round(seconds / tick)):
            plant.step(tick, rates, steer)

    out: dict[str, Any] = {"physics_step_s": step_s}
    plant = PhysicsPlant(physics_step_s=step_s)
    drive(plant, 24.0, *wheel_commands_for_arc(geometry.TOP_SPEED_M_S, 0.0))
    s = plant.state()
    out["straight_x_minus_odometry_m"] = round(s.x_m - s.wheel_angle_rad[1] * geometry.WHEEL_RADIUS_M, 4)
    plant.close()
    rates, steer = wheel_commands_for_arc(geometry.TOP_SPEED_M_S, 0.25)
    plant, kin = PhysicsPlant(physics_step_s=step_s), KinematicPlant()
    for p in (plant, kin):
        drive(p, 3.0, (0.0,) * 6, steer)
        drive(p, 30.0, rates, steer)
    a, b = plant.state(), kin.state()
    out["arc_vs_kinematic_m"] = round(math.hypot(a.x_m - b.x_m, a.y_m - b.y_m), 4)
    out["arc_vs_kinematic_deg"] = round(math.degrees(a.heading_rad - b.heading_rad), 2)
    plant.close()
    plant = PhysicsPlant(physics_step_s=step_s)
    drive(plant, 5.0, (0.0,) * 6, tuple(geometry.TURN_IN_PLACE_STEER_RAD[c] for c in geometry.STEERED))
    drive(plant, 20.0, *wheel_commands_for_turn(0.03))
    s = plant.state()
    out["turn_in_place_drift_m"] = round(math.hypot(s.x_m, s.y_m), 4)
    plant.close()
    plant = PhysicsPlant(make_terrain("marsyard"), physics_step_s=step_s)
    start = time.perf_counter()
    drive(plant, 20.0, *wheel_commands_for_arc(geometry.TOP_SPEED_M_S, 0.2))
    out["plant_rtf"] = round(20.0 / (time.perf_counter() - start), 2)
    plant.close()
    return out


def bench_all(sim_s: float = 20.0, terrain: str = "marsyard") -> dict[str, Any]:
    """Every figure of the module docstring, and the ratios between them."""
    layers = plant_rtf(sim_s, terrain)
    physics = emulator_rtf("physics", sim_s, terrain)
    kinematic = emulator_rtf("kinematic", sim_s, terrain)
    return {
        "terrain": terrain,
        **layers,
        "emulator_physics_rtf": physics["rtf"],
        "emulator_kinematic_rtf": kinematic["rtf"],
        "plant_over_bare": round(layers["plant_rtf"] / layers["bare_rtf"], 3),
        "emulator_over_plant": round(physics["rtf"] / layers["plant_rtf"], 3),
        "runs": [physics, kinematic],
    }


if __name__ == "__main__":
    if sys.argv[1:2] == ["--steps"]:
        print(json.dumps([physics_step_accuracy(s) for s in (1 / 240, 1 / 120, 1 / 80)], indent=2))
    else:
        seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 20.0
        print(json.dumps(bench_all(seconds), indent=2))
