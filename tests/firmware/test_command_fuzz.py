"""Command fuzz generated from COMMAND_SPECS: valid commands, valid edge cases, and invalid ones made by
perturbing exactly one argument of a valid command (type, range, NaN, inf, missing, extra, nested dict).

Every valid command must parse to exactly the values given; every invalid one must be refused with a
CommandRejected whose reason names the perturbed argument. The steerability of an arc is judged here
by elementary geometry (each corner's wheel direction about the turn centre), written apart from
firmware_model.kinematics, so a wrong steer model there is not mirrored in the expectation.
"""

from __future__ import annotations

import math
from typing import Any

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from firmware_model import geometry
from firmware_model.commands import COMMAND_SPECS, ArgSpec, CommandRejected, command_args, parse_command

ARC_COMMANDS = ("ARC", "ARC_UNTIL", "ARC_UNTIL_TO")
"""The commands whose arc_length_m / delta_heading_rad pair must be steerable."""
STEER_MARGIN_RAD = math.radians(0.5)
"""Generated arcs stay this far from the steer limit, on either side: the boundary itself is rounding."""


def corner_steer_rad(curvature_per_m: float) -> float:
    """Largest |steer| of the steered corners for an arc of this curvature (1/m), from first principles.

    The turn centre is at (0, 1/k) in the body frame (x forward, y right); a wheel at (x, y) rolls
    perpendicular to its radius from the centre, direction (1 - k y, k x) per unit forward speed. A wheel
    can also drive backward, so only the line matters: the steer is atan(|k x| / |1 - k y|), in [0, pi/2].
    """
    worst = 0.0
    for corner in geometry.STEERED:
        x_m, y_m = geometry.WHEEL_POSITION_M[corner]
        worst = max(worst, math.atan2(abs(curvature_per_m * x_m), abs(1.0 - curvature_per_m * y_m)))
    return worst


def steerable(arc_length_m: float, delta_heading_rad: float) -> bool | None:
    """True / False for an arc clearly inside / outside the steer limit; None within the margin."""
    if arc_length_m == 0.0:
        return True
    steer = corner_steer_rad(delta_heading_rad / arc_length_m)
    if steer <= geometry.STEER_LIMIT_RAD - STEER_MARGIN_RAD:
        return True
    if steer >= geometry.STEER_LIMIT_RAD + STEER_MARGIN_RAD:
        return False
    return None


# ---------------------------------------------------------------- valid values from the specs


def valid_value(spec: ArgSpec, edge: bool) -> st.SearchStrategy[Any]:
    """Values the spec allows; `edge` draws the limits, zero, signed zero and integers."""
    if spec.type == "bool":
        return st.booleans()
    lo, hi = spec.minimum, spec.maximum
    assert lo is not None and hi is not None, spec  # every number in the specs is bounded
    if edge:
        edges = [lo, hi, float(math.ceil(lo)), float(math.floor(hi))]
        edges += [v for v in (0.0, -0.0, 0, 1, -1, math.nextafter(hi, lo), math.nextafter(lo, hi))
                  if lo <= v <= hi]
        number: st.SearchStrategy[Any] = st.sampled_from(edges)
    else:
        number = st.one_of(st.floats(lo, hi, allow_nan=False, allow_infinity=False),
                           st.integers(math.ceil(lo), math.floor(hi)))
    if spec.type == "point":
        return st.one_of(st.lists(number, min_size=2, max_size=2), st.tuples(number, number))
    return number


@st.composite
def valid_commands(draw: st.DrawFn, edge: bool = False, names: tuple[str, ...] = tuple(COMMAND_SPECS)
                   ) -> tuple[str, dict[str, Any]]:
    """A command name and arguments parse_command must accept: every required argument, some optional."""
    name = draw(st.sampled_from(names))
    args: dict[str, Any] = {}
    for spec in COMMAND_SPECS[name].args:
        if spec.required or draw(st.booleans()):
            args[spec.name] = draw(valid_value(spec, edge))
    if name in ARC_COMMANDS:
        length, turn = args["arc_length_m"], args["delta_heading_rad"]
        assume(steerable(length, turn) is True)
        assume(not (name == "ARC" and length == 0 and turn != 0))  # ARC needs TURN for a turn in place
    if name == "TURN_TO":
        assume(args.get("heading_rad") is None or args.get("goal") is None)  # one of them at most
    return name, args


def _as_parsed(value: Any) -> Any:
    return [float(v) for v in value] if isinstance(value, list | tuple) else value


def _check_accepted(name: str, args: dict[str, Any]) -> None:
    try:
        cmd = parse_command(name, args)
    except CommandRejected as exc:
        pytest.fail(f"valid {name} {args} rejected: {exc.reason}")
    assert cmd.name == name
    out = command_args(cmd)
    for spec in COMMAND_SPECS[name].args:
        expected = _as_parsed(args[spec.name]) if spec.name in args else spec.default
        assert out[spec.name] == expected, (name, spec.name, args)
        if spec.type == "float" and spec.name in args:
            assert type(out[spec.name]) is float  # an int given is carried as a float


@settings(max_examples=600, deadline=None)
@given(command=valid_commands())
def test_every_valid_command_is_accepted_with_exactly_its_values(command) -> None:
    _check_accepted(*command)


@settings(max_examples=300, deadline=None)
@given(command=valid_commands(edge=True))
def test_every_valid_edge_command_is_accepted(command) -> None:
    _check_accepted(*command)


# ---------------------------------------------------------------- one argument perturbed

JUNK_TYPES: list[Any] = ["1.0", "", [], [1.0], {"value": 1.0}, b"\x00"]
NON_FINITE = [math.nan, math.inf, -math.inf]


def bad_values(spec: ArgSpec) -> st.SearchStrategy[Any]:
    """Values the spec must refuse: wrong type, non-finite, beyond a limit, nested dicts."""
    if spec.type == "bool":
        return st.sampled_from([0, 1, 1.0, "true", "false", "yes",
                                [True], {"enable": True}, math.nan])
    lo, hi = spec.minimum, spec.maximum
    assert lo is not None and hi is not None
    beyond = st.one_of(
        st.floats(min_value=hi, exclude_min=True, allow_infinity=False, allow_nan=False),
        st.floats(max_value=lo, exclude_max=True, allow_infinity=False, allow_nan=False),
        st.sampled_from([math.nextafter(hi, math.inf), math.nextafter(lo, -math.inf), 10**400, -(10**400)]))
    scalar_bad = st.one_of(beyond, st.sampled_from(NON_FINITE), st.sampled_from([True, False]))
    if spec.type == "point":
        good = valid_value(spec, edge=False)
        return st.one_of(
            st.sampled_from(["1,2", 3.0, [1.0], [1.0, 2.0, 3.0], {"a": 1, "b": 2}, {"x": 1.0, "y": 2.0},
                             {0: 1.0, 1: 2.0}, [[1.0, 2.0], 3.0], [{"x": 1.0}, 2.0]]),
            st.tuples(scalar_bad, good).map(lambda t: [t[0], 0.0]),
            st.tuples(good, scalar_bad).map(lambda t: [0.0, t[1]]),
            st.dictionaries(st.text(max_size=3), st.floats(), min_size=1, max_size=3))
    return st.one_of(scalar_bad, st.sampled_from(JUNK_TYPES),
                     st.dictionaries(st.text(max_size=3), st.floats(), min_size=1, max_size=3))


@st.composite
def invalid_commands(draw: st.DrawFn) -> tuple[str, dict[str, Any], str]:
    """A valid command with one argument perturbed; the words naming it the reason must contain."""
    name, args = draw(valid_commands())
    specs = COMMAND_SPECS[name].args
    kind = draw(st.sampled_from(["value", "value", "value", "missing", "extra"]))
    if kind == "extra":
        extra = draw(st.sampled_from(["bogus", "x", "ARC_LENGTH_M", "goal_x", "tolerance", "arc_length"]))
        assume(extra not in {s.name for s in specs})
        args[extra] = draw(st.one_of(st.floats(), st.booleans(), st.none()))
        return name, args, f"{name}: unknown argument {extra};"
    if kind == "missing":
        required = [s for s in specs if s.required]
        assume(required)
        spec = draw(st.sampled_from(required))
        if draw(st.booleans()):
            del args[spec.name]
        else:
            args[spec.name] = None  # null means "not given", which a required argument cannot be
        return name, args, f"{name}: missing argument {spec.name} ("
    spec = draw(st.sampled_from(specs))
    bad = draw(bad_values(spec))
    assume(not (bad is None and not spec.required))  # null for an optional one is its default
    args[spec.name] = bad
    return name, args, f"{name} {spec.name}"  # "GO_TO goal: ...", "ARC arc_length_m=60 m: ..."


@settings(max_examples=1200, deadline=None)
@given(command=invalid_commands())
def test_every_invalid_command_is_rejected_with_a_reason_naming_the_argument(command) -> None:
    name, args, naming = command
    with pytest.raises(CommandRejected) as err:
        parse_command(name, args)
    assert err.value.reason.startswith(naming), (name, args, err.value.reason)
    assert err.value.reason == str(err.value)


@st.composite
def unsteerable_arcs(draw: st.DrawFn) -> tuple[str, dict[str, Any]]:
    """An arc command whose curvature needs a corner beyond the steer limit, every argument in range."""
    name, args = draw(valid_commands(names=ARC_COMMANDS))
    length = draw(st.floats(0.05, 12.0)) * draw(st.sampled_from([1.0, -1.0]))  # |turn| within 4 pi
    corner_y = draw(st.sampled_from([geometry.WHEEL_POSITION_M[c][1] for c in geometry.STEERED]))
    curvature = draw(st.floats(0.92, 1.1)) / corner_y  # turn centre near a corner's line: it folds past 85
    turn = curvature * length
    assume(abs(turn) <= geometry.MAX_DELTA_HEADING_RAD and steerable(length, turn) is False)
    args.update(arc_length_m=length, delta_heading_rad=turn)
    return name, args


@settings(max_examples=200, deadline=None)
@given(command=unsteerable_arcs())
def test_an_arc_beyond_the_steer_limit_is_rejected_naming_its_turn(command) -> None:
    name, args = command
    with pytest.raises(CommandRejected) as err:
        parse_command(name, args)
    assert "delta_heading_rad" in err.value.reason and "beyond the" in err.value.reason, err.value.reason


# ---------------------------------------------------------------- regressions the fuzz found


@pytest.mark.parametrize("goal", [{"a": 1, "b": 2}, {0: 1.0, 1: 2.0}, {"x": 1.0, "y": 2.0}])
def test_go_to_with_a_dict_goal_is_rejected_naming_goal(goal) -> None:
    """Was a KeyError: a two-key dict has len 2, and goal[0] looked the key 0 up."""
    with pytest.raises(CommandRejected) as err:
        parse_command("GO_TO", {"goal": goal})
    assert "GO_TO goal: expected [x, y]" in err.value.reason


def test_turn_to_with_a_dict_goal_is_rejected_naming_goal() -> None:
    with pytest.raises(CommandRejected, match="TURN_TO goal: expected"):
        parse_command("TURN_TO", {"goal": {"a": 1, "b": 2}})


def test_the_independent_steer_judgement_agrees_with_the_paper_turn_in_place_limit() -> None:
    """Sanity of the test's own geometry: a straight arc needs no steer, the turn centre on a corner's line
    needs 90 deg, and a turn about the body origin (k -> inf) needs the turn-in-place angles."""
    assert corner_steer_rad(0.0) == 0.0
    corner_y = geometry.WHEEL_POSITION_M["RF"][1]
    assert corner_steer_rad(1.0 / corner_y) == pytest.approx(math.pi / 2)
    in_place = max(abs(a) for a in geometry.TURN_IN_PLACE_STEER_RAD.values())
    assert corner_steer_rad(1e9) == pytest.approx(in_place, abs=math.radians(0.1))
