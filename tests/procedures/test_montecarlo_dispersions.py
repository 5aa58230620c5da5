"""Dispersions as data: deterministic draws from (seed, run index), inside their bounds, with the file's
means and spreads; bad files named by file and field; the Wilson interval against published values;
the kinematic plant's calibration errors (the flight software never sees them)."""

from __future__ import annotations

import math
import statistics
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_model import geometry
from procedures.frames import RoverPoint
from procedures.montecarlo.dispersions import (
    DEFAULT_DISPERSIONS,
    FIELDS,
    DispersionError,
    load_dispersions,
    parse_dispersions,
)
from procedures.montecarlo.runs import goal_region
from procedures.montecarlo.stats import wilson_interval

DEFAULT = load_dispersions()
SEEDS = st.integers(min_value=0, max_value=2**32 - 1)
INDICES = st.integers(min_value=0, max_value=10**6)


@settings(max_examples=40, deadline=None)
@given(seed=SEEDS, index=INDICES)
def test_a_draw_is_a_pure_function_of_seed_and_index(seed: int, index: int) -> None:
    again = load_dispersions(DEFAULT_DISPERSIONS)
    assert DEFAULT.draw(seed, index) == again.draw(seed, index)
    # drawing other runs first, or another seed, changes nothing for this one
    DEFAULT.draw(seed, index + 1)
    DEFAULT.draw(seed + 1, index)
    assert DEFAULT.draw(seed, index) == again.draw(seed, index)


@settings(max_examples=15, deadline=None)
@given(seed=SEEDS)
def test_neighbouring_runs_draw_differently(seed: int) -> None:
    a, b = DEFAULT.draw(seed, 0), DEFAULT.draw(seed, 1)
    assert a.start_heading_rad != b.start_heading_rad
    assert a.steer_offset_rad != b.steer_offset_rad


@settings(max_examples=60, deadline=None)
@given(seed=SEEDS, index=INDICES)
def test_every_draw_stays_inside_the_file_bounds(seed: int, index: int) -> None:
    d = DEFAULT.draw(seed, index)
    assert d.terrain_kind in ("flat", "slope", "rocks", "sand", "marsyard")
    assert 2.0 <= d.slope_deg <= 15.0
    assert 0 <= d.terrain_seed <= 999999
    assert 0.0 <= d.slip <= 0.2 and 0.1 <= d.sand_slip <= 0.4
    assert abs(d.wheel_radius_error) <= 0.015
    assert len(d.steer_offset_rad) == len(geometry.STEERED)
    assert all(abs(v) <= 0.0105 for v in d.steer_offset_rad)
    assert all(abs(v) <= 1.455e-5 for v in d.gyro_bias_rad_s)
    assert 5.8e-5 <= d.gyro_noise_rad_s <= 3.0e-4
    assert -math.pi <= d.start_heading_rad <= math.pi
    assert all(abs(v) <= 0.05 for v in d.goal_jitter_m)
    assert 20.0 <= d.umbilical_length_m <= 30.0
    assert d.terrain == (f"slope:{d.slope_deg!r}" if d.terrain_kind == "slope" else d.terrain_kind)


def _sample(seed: int, section: str, field: str, n: int = 2000) -> list[float]:
    return [DEFAULT.sample_field(seed, i, section, field)[0] for i in range(n)]


@settings(max_examples=4, deadline=None)
@given(seed=SEEDS)
def test_means_and_spreads_match_the_file(seed: int) -> None:
    n = 2000
    for section, field in (("plant", "slip"), ("plant", "wheel_radius_error"), ("plant", "steer_offset_rad"),
                           ("start", "heading_rad"), ("goal", "jitter_m"), ("terrain", "seed")):
        law = DEFAULT.law(section, field)
        values = _sample(seed, section, field, n)
        mean, std = statistics.fmean(values), statistics.pstdev(values)
        # 5 standard errors: a wrong law (or a wrong truncation) misses by far more
        assert abs(mean - law.mean()) < 5 * law.std() / math.sqrt(n), (section, field)
        assert abs(std - law.std()) < 0.08 * law.std(), (section, field)
    # the truncated normal is narrower than its sigma: the moments are the truncated ones
    wheel = DEFAULT.law("plant", "wheel_radius_error")
    assert wheel.std() < wheel.params["sigma"]
    kinds = [DEFAULT.sample_field(seed, i, "terrain", "kind")[0] for i in range(n)]
    weights = {"flat": 0.2, "slope": 0.25, "sand": 0.2, "rocks": 0.15, "marsyard": 0.2}
    for kind, weight in weights.items():
        share = kinds.count(kind) / n
        assert abs(share - weight) < 5 * math.sqrt(weight * (1 - weight) / n), kind


def test_a_field_left_out_is_its_nominal_value() -> None:
    d = parse_dispersions({"plant": {"slip": 0.1}}, Path("mini.toml")).draw(3, 7)
    assert d.slip == 0.1 and d.terrain_kind == "flat" and d.umbilical_length_m == 30.0
    assert d.steer_offset_rad == (0.0,) * 4
    assert d.gyro_noise_rad_s == FIELDS[("imu", "gyro_noise_rad_s")].nominal


@pytest.mark.parametrize(
    ("text", "names"),
    [
        ("[plant]\nslip = { uniform = [0.0, 1.5] }\n", ["bad.toml", "plant.slip", "domain"]),
        ("[plant]\nslipp = 0.1\n", ["bad.toml", "plant.slipp", "unknown field"]),
        ("[weather]\nwind = 1\n", ["bad.toml", "[weather]"]),
        ("[terrain]\nkind = { choice = ['flat', 'moon'] }\n", ["bad.toml", "terrain.kind", "moon"]),
        ("[terrain]\nkind = { choice = ['flat', 'sand'], weights = [1] }\n", ["terrain.kind", "weights"]),
        ("[plant]\nwheel_radius_error = { normal = 0.0, sigma = 0.01 }\n",
         ["plant.wheel_radius_error", "bounds"]),
        ("[plant]\nwheel_radius_error = { normal = 0.05, sigma = 0.01, bounds = [-0.01, 0.01] }\n",
         ["wheel_radius_error", "mean"]),
        ("[imu]\ngyro_noise_rad_s = { uniform = [1e-4, 1e-5] }\n", ["imu.gyro_noise_rad_s", "low <= high"]),
        ("[terrain]\nseed = { uniform = [0, 10] }\n", ["terrain.seed", "integer"]),
        ("[terrain]\nseed = 3.5\n", ["bad.toml", "terrain.seed", "must be a whole number, got 3.5"]),
        ("[terrain]\nseed = { constant = 3.5 }\n", ["bad.toml", "terrain.seed", "whole number"]),
        ("[terrain]\nkind = { choice = ['flat', 'sand'], weights = [1e308, 1e308] }\n",
         ["bad.toml", "terrain.kind", "weights", "finite sum"]),
        ("[start]\nheading_rad = 'north'\n", ["start.heading_rad"]),
        ("[plant\nslip = 1\n", ["bad.toml", "not valid TOML"]),
    ],
)
def test_a_bad_file_names_the_file_and_the_field(tmp_path: Path, text: str, names: list[str]) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(DispersionError) as err:
        load_dispersions(path)
    for name in names:
        assert name in str(err.value)


def test_a_whole_constant_in_an_integer_field_is_that_integer() -> None:
    assert parse_dispersions({"terrain": {"seed": 3.0}}, Path("mini.toml")).draw(0, 0).terrain_seed == 3


def test_a_missing_file_is_named(tmp_path: Path) -> None:
    with pytest.raises(DispersionError, match="nope.toml: no such dispersions file"):
        load_dispersions(tmp_path / "nope.toml")


@pytest.mark.parametrize(
    ("passed", "runs", "lo", "hi"),
    [  # Newcombe (1998), Stat. Med. 17:857, Table I method 3; Wilson (1927)
        (0, 10, 0.0, 0.2775),
        (10, 10, 0.7225, 1.0),
        (50, 100, 0.4038, 0.5962),
        (81, 263, 0.2553, 0.3662),
        (15, 148, 0.0624, 0.1605),
    ],
)
def test_wilson_interval_matches_published_values(passed: int, runs: int, lo: float, hi: float) -> None:
    got = wilson_interval(passed, runs)
    assert got == pytest.approx((lo, hi), abs=1e-4)


def test_wilson_interval_of_nothing_is_everything_and_bad_counts_are_refused() -> None:
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match="passed <= runs"):
        wilson_interval(11, 10)


@pytest.mark.parametrize(
    ("goal", "region"),
    [((3.0, 1.5), "front_right"), ((0.5, 3.0), "right"), ((-3.0, -1.5), "back_left"), ((-2.5, 0.0), "back"),
     ((0.8, 0.3), "near_origin"), ((0.5, -3.0), "left"), ((3.0, -1.5), "front_left")],
)
def test_goal_regions_are_figure_12s(goal: tuple[float, float], region: str) -> None:
    assert goal_region(RoverPoint(*goal)) == region


# ---- the plant's calibration errors ---------------------------------------------------------------


def _drive_straight(**kwargs: object) -> tuple[float, float, float, tuple[float, ...]]:
    from vstb_sim.kinematic import KinematicPlant, wheel_commands_for_arc

    plant = KinematicPlant(**kwargs)  # type: ignore[arg-type]
    rates, steer = wheel_commands_for_arc(0.04, 0.0)
    state = None
    for _ in range(400):
        state = plant.step(0.125, rates, steer)
    assert state is not None
    return state.x_m, state.y_m, state.heading_rad, state.steer_angle_rad


def test_wheel_radius_error_scales_the_distance_and_not_the_encoders() -> None:
    x0, _, _, _ = _drive_straight()
    x1, _, _, steer = _drive_straight(wheel_radius_error=0.01)
    assert x1 / x0 == pytest.approx(1.01, rel=1e-6)


def test_steer_offset_turns_the_track_while_the_encoders_read_the_command() -> None:
    _, y0, h0, _ = _drive_straight()
    offsets = (0.01, 0.01, 0.01, 0.01)  # all four corners toe right: the rover crabs right
    _, y1, h1, steer = _drive_straight(steer_offset_rad=offsets)
    assert y0 == pytest.approx(0.0, abs=1e-9) and y1 > 0.01
    assert all(abs(a) < 1e-6 for a in steer)  # the encoders still say straight


def test_the_plant_refuses_absurd_calibration_errors() -> None:
    from vstb_sim.errors import SimInputError
    from vstb_sim.kinematic import KinematicPlant

    with pytest.raises(SimInputError, match="wheel_radius_error"):
        KinematicPlant(wheel_radius_error=0.9)
    with pytest.raises(SimInputError, match="steer_offset_rad"):
        KinematicPlant(steer_offset_rad=(0.0, 0.0, 0.0))


def _sim_args(*extra: str):
    import argparse

    from vstb_sim import cli as sim_cli

    parser = argparse.ArgumentParser()
    sim_cli.register(parser.add_subparsers())
    return sim_cli, parser.parse_args(["sim", "--can", "virtual:mc", "--imu", "udp:127.0.0.1:9", *extra])


def test_vstb_sim_gives_the_kinematic_plant_its_calibration_errors() -> None:
    sim_cli, args = _sim_args("--plant", "kinematic", "--terrain", "flat", "--wheel-radius-error", "0.01",
                              "--steer-offset=0.001,-0.002,0.003,-0.004")
    plant, *_ = sim_cli.build(args)
    assert plant.wheel_radius_m == pytest.approx(geometry.WHEEL_RADIUS_M * 1.01)
    by_wheel = dict(zip(geometry.WHEELS, plant._steer_offset, strict=True))
    assert [by_wheel[c] for c in geometry.STEERED] == [0.001, -0.002, 0.003, -0.004]


@pytest.mark.parametrize("extra", [["--slip", "0.1"], ["--sand-slip", "0.2"]])
def test_vstb_sim_refuses_a_slip_fraction_on_the_physics_plant_saying_why(extra: list[str]) -> None:
    sim_cli, args = _sim_args("--plant", "physics", "--terrain", "flat", *extra)
    with pytest.raises(sim_cli.SimArgError, match="no honest counterpart"):
        sim_cli.build(args)
