"""The matrix loader's rejections, and the default matrix checked against the commands' definitions.

The second part re-derives each ARC_TO / ARC_UNTIL_TO expectation of the default matrix from
tests/procedures/oracle.py (an independent brute-force reading of paper sections 4-5 and the
policies of docs/firmware_model.md), so a matrix entry that does not follow from the definitions
fails here, before any run.
"""

from __future__ import annotations

import contextlib
import copy
import io
import math
import tomllib
from pathlib import Path

import pytest

from firmware_model import kinematics
from firmware_model.errors import VstbError
from procedures.actions import ACTIONS
from procedures.cases import TestCase
from procedures.errors import ProcedureError
from procedures.expectations import EXPECTATIONS
from procedures.frames import RoverPoint
from procedures.matrix import DEFAULT_MATRIX, MatrixError, load_matrix, parse_matrix
from tests.procedures import oracle
from vstb.cli import main

DEFAULT = load_matrix()
RAW = tomllib.loads(DEFAULT_MATRIX.read_text())


def test_default_matrix_covers_tables_3_and_4_and_section_6() -> None:
    by_table: dict[int, list[int]] = {}
    for scenario in DEFAULT.scenarios:
        by_table.setdefault(scenario.table, []).append(scenario.number)
    assert by_table[3] == list(range(1, 13)), f"Table 3 needs scenarios 1-12, matrix has {by_table[3]}"
    assert by_table[4] == list(range(1, 14)), f"Table 4 needs scenarios 1-13, matrix has {by_table[4]}"
    assert sorted(by_table[6]) == [1, 2], f"section 6 needs panic and umbilical, matrix has {by_table[6]}"
    assert {s.command for s in DEFAULT.scenarios if s.table == 3} == {"ARC_TO"}
    assert {s.command for s in DEFAULT.scenarios if s.table == 4} == {"ARC_UNTIL_TO"}
    assert set(DEFAULT.goals) == {
        "front",
        "front_right",
        "right",
        "back_right",
        "back",
        "back_left",
        "left",
        "front_left",
        "near_origin",
    }


def _broken(mutate) -> str:
    data = copy.deepcopy(RAW)
    mutate(data)
    with pytest.raises(MatrixError) as failure:
        parse_matrix(data, Path("custom.toml"))
    return str(failure.value)


def _test_of(data, sid: str, index: int = 0) -> dict:
    return next(s for s in data["scenario"] if s["id"] == sid)["test"][index]


@pytest.mark.parametrize(
    ("mutate", "expected"),
    [
        (
            lambda d: _test_of(d, "T3.3").update(goal="upstairs"),
            "scenario T3.3, test 'front-right': field goal: 'upstairs' is not in [goals]",
        ),
        (
            lambda d: _test_of(d, "T3.4")["expect"].update(outcome="succeeded"),
            "scenario T3.4, test 'front': field expect.outcome: 'succeeded' is not one of",
        ),
        (
            lambda d: _test_of(d, "T3.4")["expect"].update(points_at="front"),
            "scenario T3.4, test 'front': unknown expect field points_at",
        ),
        (
            lambda d: _test_of(d, "T3.4")["expect"].update(moved="yes"),
            "scenario T3.4, test 'front': field expect.moved: expected true or false, got 'yes'",
        ),
        (
            lambda d: _test_of(d, "T4.4")["expect"].update(points="side"),
            "scenario T4.4, test 'front-right': field expect.points: 'side' is not 'front' or 'rear'",
        ),
        (
            lambda d: _test_of(d, "T4.4").update(goal=[1.0]),
            "scenario T4.4, test 'front-right': field goal: expected [x, y] in metres, got [1.0]",
        ),
        (
            lambda d: _test_of(d, "T3.1")["during"][0].pop("at_s"),
            "scenario T3.1, test 'drive stall mid-arc': field during[0]: field at_s: expected sim seconds",
        ),
        (
            lambda d: _test_of(d, "T3.1")["during"][0].update(action="teleport"),
            "scenario T3.1, test 'drive stall mid-arc': field during[0]: unknown action 'teleport'",
        ),
        (
            lambda d: _test_of(d, "T3.12", 1)["setup"][1].pop("radius_m"),
            "field setup[1]: action add_obstacle needs field radius_m",
        ),
        (
            lambda d: _test_of(d, "T3.12", 1)["setup"][0].update(command="FLY"),
            "field setup[0]: field command: 'FLY' is not one of ARC, ARC_UNTIL,",
        ),
        (
            lambda d: _test_of(d, "T3.3").update(tolerances={"position_tol_m": -1}),
            "field tolerances.position_tol_m: expected a finite number > 0, got -1",
        ),
        (
            lambda d: _test_of(d, "T3.3").update(tolerances={"position_tol_m": math.inf}),
            "field tolerances.position_tol_m: expected a finite number > 0, got inf",
        ),
        (
            lambda d: d["defaults"].update(position_tol_m=math.inf),
            "[defaults]: field tolerances.position_tol_m: expected a finite number > 0, got inf",
        ),
        (  # nan passed `value <= 0` and the campaign then waited 3021 s of sim for a 50 s test
            lambda d: _test_of(d, "T3.1")["expect"].update(no_motion_s=math.nan),
            "scenario T3.1, test 'drive stall mid-arc': field expect.no_motion_s: expected a finite number",
        ),
        (
            lambda d: _test_of(d, "T3.1")["during"][0].update(at_s=math.nan),
            "field during[0]: field at_s: expected sim seconds >= 0 after acceptance, got nan",
        ),
        (
            lambda d: _test_of(d, "T3.3").update(timeout_sim_s=math.inf),
            "field timeout_sim_s: expected finite sim seconds > 0, got inf",
        ),
        (
            lambda d: d["matrix"].update(cable_length_m=math.nan),
            "[matrix] field cable_length_m: expected finite metres > 0, got nan",
        ),
        (  # "no" is a non-empty string: it was read as true
            lambda d: next(s for s in d["scenario"] if s["id"] == "T3.1").update(own_stack="no"),
            "scenario T3.1: field own_stack: expected a TOML boolean (true or false), got 'no'",
        ),
        (
            lambda d: d["matrix"].update(terrain="lava"),
            "[matrix] field terrain: unknown terrain 'lava': choose one of flat, slope, rocks, sand, "
            "marsyard",
        ),
        (
            lambda d: d["matrix"].update(terrain="slope:90"),
            "[matrix] field terrain: slope angle must be in (0, 20] deg, got 90",
        ),
        (
            lambda d: _test_of(d, "T3.3").pop("expect"),
            "scenario T3.3, test 'front-right': field expect: expected a table of predicates",
        ),
        (
            lambda d: next(s for s in d["scenario"] if s["id"] == "T4.2").update(id="T4.1"),
            "scenario T4.1: field id: duplicate scenario id",
        ),
        (
            lambda d: next(s for s in d["scenario"] if s["id"] == "T4.2").update(table="four"),
            "scenario T4.2: field table: expected a number, got 'four'",
        ),
        (
            lambda d: next(s for s in d["scenario"] if s["id"] == "T4.2").update(command="ARC_AWAY"),
            "scenario T4.2: field command: 'ARC_AWAY' is not one of",
        ),
        (lambda d: d["matrix"].update(terrain=3), "[matrix] field terrain: expected a terrain name, got 3"),
        (lambda d: d.update(extras={}), "unknown top-level field extras"),
    ],
)
def test_loader_rejects_a_bad_matrix_naming_scenario_and_field(mutate, expected) -> None:
    message = _broken(mutate)
    assert message.startswith("custom.toml"), message
    assert expected in message, f"expected the message to contain {expected!r}; seen {message!r}"


@pytest.mark.parametrize(
    ("make", "expected"),
    [
        (
            lambda p: p.write_bytes(b'[matrix]\nname = "caf\xe9"\n'),
            "not a UTF-8 text file (byte 20: invalid continuation byte)",
        ),
        (lambda p: p.mkdir(), "is a directory, not a matrix file"),
    ],
    ids=["latin-1", "directory"],
)
def test_loader_refuses_an_unreadable_matrix_file_with_a_matrix_error(tmp_path: Path, make, expected) -> None:
    path = tmp_path / "custom.toml"
    make(path)
    with pytest.raises(MatrixError) as failure:
        load_matrix(path)
    assert str(failure.value) == f"{path}: {expected}"


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        (None, "is a directory, not a matrix file"),
        (b"\xff\xfe", "not a UTF-8 text file"),
        (b'[matrix]\nterrain = "lava"\n', "unknown terrain 'lava': choose one of flat, slope"),
    ],
    ids=["directory", "non-utf8", "lava"],
)
def test_vstb_campaign_exits_2_with_a_message_for_an_unusable_matrix(
    tmp_path: Path, content, expected
) -> None:
    path = tmp_path / "m.toml"
    if content is None:
        path.mkdir()
    else:
        path.write_bytes(content)
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main(
            ["campaign", "--matrix", str(path), "--out", str(tmp_path / "out"), "--plant", "kinematic"]
        )
    assert code == 2
    assert expected in err.getvalue() and "Traceback" not in err.getvalue()


def test_loader_names_the_file_for_bad_toml(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[matrix\nname = 1\n")
    with pytest.raises(MatrixError, match=r"bad\.toml: not valid TOML"):
        load_matrix(path)


def test_select_by_scenario_and_by_test() -> None:
    assert [s.id for s in DEFAULT.select(["T3.4", "T4.12"]).scenarios] == ["T3.4", "T4.12"]
    one = DEFAULT.select(["T3.3/left"])
    assert [t.test_id for t in one.tests] == ["T3.3/left"]
    with pytest.raises(MatrixError, match="--only T9.9: no such scenario or test"):
        DEFAULT.select(["T9.9"])


# ---- the default matrix against the definitions ------------------------------------------------

ARGUMENT_DEFAULTS = {"waydisc_m": 0.0, "goal_line": True, "standoff_m": 0.0, "deadband_rad": 0.0}


def _motion_tests() -> list[TestCase]:
    return [
        t
        for t in DEFAULT.tests
        if t.command in ("ARC_TO", "ARC_UNTIL_TO") and t.expect["outcome"] == "completed" and not t.during
    ]


@pytest.mark.parametrize("test", _motion_tests(), ids=lambda t: t.test_id)
def test_expectations_follow_from_the_definitions(test: TestCase) -> None:
    args = {**ARGUMENT_DEFAULTS, **test.args}
    goal = test.goal_rover_m
    assert goal is not None
    length = float(args["arc_length_m"])
    tol = test.tolerances["distance_tol_m"]
    expect = test.expect
    derived: dict[str, object] = {}
    if test.command == "ARC_TO":
        plan = oracle.arc_to((goal.x, goal.y), length, float(args["waydisc_m"]))
        driven = abs(plan.arc_length_m)
        derived["moved"] = plan.moves
        derived["turned_in_place"] = plan.turn_in_place
        derived["points"] = ("rear" if length < 0 else "front") if plan.moves else None
        derived["on_waydisc"] = plan.meets_waydisc and args["waydisc_m"] > 0
        derived["at_goal"] = plan.meets_waydisc and args["waydisc_m"] == 0
        derived["outside_waydisc"] = not plan.meets_waydisc
        heading, arc = plan.delta_heading_rad, plan.arc_length_m
    else:
        stop = oracle.arc_until_to(
            (goal.x, goal.y),
            length,
            float(args["delta_heading_rad"]),
            float(args["waydisc_m"]),
            bool(args["goal_line"]),
            float(args["standoff_m"]),
            float(args["deadband_rad"]),
        )
        driven = abs(stop.fraction * length)
        derived["moved"] = stop.moves
        derived["end_reason"] = stop.reason
        derived["points"] = ("rear" if length < 0 else "front") if stop.reason == "pointing" else None
        derived["on_waydisc"] = stop.reason == "waydisc" and args["waydisc_m"] >= args["standoff_m"]
        derived["short_by_standoff"] = stop.reason == "waydisc" and args["standoff_m"] > args["waydisc_m"]
        derived["on_goal_line"] = stop.reason == "goal_line"
        heading, arc = stop.fraction * float(args["delta_heading_rad"]), stop.fraction * length
    derived["less_distance"] = driven < abs(length) - tol
    derived["full_distance"] = abs(driven - abs(length)) <= 1e-6
    for key, value in expect.items():
        if key in ("outcome", "reason_contains", "vo_fixes", "estimate_matches_truth_m"):
            continue
        assert key in derived, f"{test.test_id}: no definition-derived value for expect.{key}"
        assert derived[key] == value, (
            f"{test.test_id}: matrix expects {key}={value!r}, the definitions give {derived[key]!r} "
            f"(goal {goal}, args {args})"
        )
    if arc != 0.0:
        assert kinematics.curvature_feasible(heading / arc), (
            f"{test.test_id}: the defined arc (d={arc:.3f} m, "
            f"heading change {math.degrees(heading):.1f} deg) "
            "cannot be steered, so the test would exercise a refusal instead"
        )


def test_matrix_errors_are_procedure_errors_and_value_errors(tmp_path: Path) -> None:
    with pytest.raises(MatrixError) as failure:
        load_matrix(tmp_path / "missing.toml")
    assert isinstance(failure.value, ProcedureError) and isinstance(failure.value, VstbError)
    assert isinstance(failure.value, ValueError), "callers that caught ValueError still do"


def test_every_point_of_the_matrix_enters_as_a_rover_point() -> None:
    assert DEFAULT.goals["front_right"] == RoverPoint(3.0, 1.5)
    assert all(isinstance(goal, RoverPoint) for goal in DEFAULT.goals.values())
    assert all(isinstance(t.goal_rover_m, RoverPoint) for t in DEFAULT.tests if t.goal_rover_m is not None)
    points = [
        action.params[key]
        for t in DEFAULT.tests
        for action in (*t.setup, *t.during, *t.teardown)
        for key in ("at", "to")
        if key in action.params
    ]
    assert points and all(isinstance(point, RoverPoint) for point in points), points


def test_the_schema_reads_the_predicate_and_action_registries() -> None:
    message = _broken(lambda d: _test_of(d, "T3.4")["expect"].update(points_at="front"))
    assert message.endswith(f"allowed: {', '.join(sorted(EXPECTATIONS))}"), message
    message = _broken(lambda d: _test_of(d, "T3.1")["during"][0].update(action="teleport"))
    assert message.endswith(f"known: {', '.join(ACTIONS)}"), message
    message = _broken(lambda d: _test_of(d, "T3.4")["expect"].update(reason_contains=["a", 3]))
    assert "field expect.reason_contains: expected every item to be a string, got ['a', 3]" in message
    message = _broken(lambda d: _test_of(d, "T3.4")["expect"].update(no_motion_s=0))
    assert "field expect.no_motion_s: must be > 0, got 0" in message
    message = _broken(lambda d: _test_of(d, "T3.4")["expect"].pop("outcome"))
    assert "field expect.outcome: required (one of completed, faulted, rejected, refused)" in message
    message = _broken(lambda d: _test_of(d, "T3.4").pop("goal"))
    assert "test 'front': field expect." in message and ": needs a goal" in message, message
