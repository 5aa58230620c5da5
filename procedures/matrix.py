"""The V&V test matrix as data: load a TOML matrix, check it, and hand out typed scenarios and tests.

Schema (docs/procedures.md has the full description and an example):

    [matrix]     name, description, terrain (emulator terrain), cable_length_m (optional)
    [defaults]   tolerances used unless a test overrides them (see TOLERANCE_KEYS)
    [goals]      named goal locations, [x, y] m in the rover frame at the start of a test
    [[scenario]] id, table, number, title, verification, command, own_stack, tests: [[scenario.test]]
      [[scenario.test]] name, goal, args, setup, during, teardown, expect, tolerances, timeout_sim_s

A bad matrix is rejected with `MatrixError`, whose message names the scenario, the test and the
field, so a custom matrix can be fixed from the message alone.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from firmware_model.commands import COMMAND_SPECS
from procedures.actions import ACTIONS, Field
from procedures.cases import Action, TestCase
from procedures.errors import ProcedureError
from procedures.expectations import EXPECTATIONS
from procedures.frames import RoverPoint
from procedures.tomlfile import read_toml
from vstb_sim.errors import SimInputError
from vstb_sim.terrain import make_terrain

DEFAULT_MATRIX = Path(__file__).with_name("matrices") / "default.toml"

TOLERANCE_KEYS: dict[str, float] = {
    "position_tol_m": 0.10,
    "pointing_tol_rad": math.radians(3.0),
    "distance_tol_m": 0.10,
    "motion_tol_m": 0.02,
    "odometry_tol_frac": 0.05,
}
"""Tolerances and their built-in values: position on goal/waydisc/goal line/standoff, pointing at the
goal, distance driven against the commanded length, the translation that still counts as not moving,
and the odometry drift (fraction of the path) the truth-side checks allow on top."""

MATRIX_KEYS = {"name", "description", "terrain", "cable_length_m"}
SCENARIO_KEYS = {"id", "table", "number", "title", "verification", "command", "own_stack", "test"}
TEST_KEYS = {
    "name",
    "goal",
    "args",
    "setup",
    "during",
    "teardown",
    "expect",
    "tolerances",
    "timeout_sim_s",
    "command",
}


class MatrixError(ProcedureError, ValueError):
    """A matrix that cannot be run; the message names the file, scenario, test and field."""


@dataclass(frozen=True)
class Scenario:
    """One row of Table 3 or 4 (or of the section 6 procedures): its tests share a command and a purpose."""

    id: str
    table: int
    number: int
    title: str
    verification: str
    command: str
    own_stack: bool
    tests: tuple[TestCase, ...]


@dataclass(frozen=True)
class Matrix:
    """A loaded, checked matrix."""

    path: Path
    name: str
    description: str
    terrain: str
    cable_length_m: float | None
    goals: dict[str, RoverPoint]
    scenarios: tuple[Scenario, ...]
    defaults: dict[str, float] = field(default_factory=dict)

    def select(self, only: list[str] | None) -> Matrix:
        """The matrix restricted to scenarios whose id (e.g. `T3.4`) or `id/test name` is in `only`."""
        if not only:
            return self
        wanted = set(only)
        known = {s.id for s in self.scenarios} | {t.test_id for s in self.scenarios for t in s.tests}
        unknown = sorted(wanted - known)
        if unknown:
            raise MatrixError(
                f"{self.path}: --only {', '.join(unknown)}: no such scenario or test; "
                f"scenarios are {', '.join(s.id for s in self.scenarios)}"
            )
        picked = []
        for scenario in self.scenarios:
            if scenario.id in wanted:
                picked.append(scenario)
                continue
            tests = tuple(t for t in scenario.tests if t.test_id in wanted)
            if tests:
                picked.append(Scenario(**{**scenario.__dict__, "tests": tests}))
        return Matrix(
            self.path,
            self.name,
            self.description,
            self.terrain,
            self.cable_length_m,
            self.goals,
            tuple(picked),
            self.defaults,
        )

    @property
    def tests(self) -> list[TestCase]:
        return [t for s in self.scenarios for t in s.tests]


def _number(value: Any) -> bool:
    """A finite TOML number (int or float, not a boolean, not nan or inf)."""
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _where(path: Path, scenario: str | None = None, test: str | None = None) -> str:
    where = str(path)
    if scenario is not None:
        where += f": scenario {scenario}"
    if test is not None:
        where += f", test {test!r}"
    return where


def _point(value: Any, where: str, name: str) -> RoverPoint:
    """A rover-frame point from TOML `[x, y]` (every point of a matrix is in the rover frame)."""
    if (
        not isinstance(value, list)
        or len(value) != 2
        or not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in value)
    ):
        raise MatrixError(f"{where}: field {name}: expected [x, y] in metres, got {value!r}")
    return RoverPoint(float(value[0]), float(value[1]))


def _unknown(table: dict[str, Any], allowed: set[str], where: str, what: str) -> None:
    extra = sorted(set(table) - allowed)
    if extra:
        raise MatrixError(
            f"{where}: unknown {what} field {', '.join(extra)}; allowed: {', '.join(sorted(allowed))}"
        )


_SIGN_HOLDS: dict[str, Callable[[float], bool]] = {
    "": lambda value: True,
    ">= 0": lambda value: value >= 0,
    "> 0": lambda value: value > 0,
}
"""What each `Field.sign` of an action's number means."""


def _action_field(value: Any, spec: Field, here: str, name: str) -> Any:
    """One action field checked against its declaration in ACTIONS, as its performer takes it."""
    if spec.kind == "point":
        return _point(value, here, name)
    if spec.kind == "number":
        if not _number(value) or not _SIGN_HOLDS[spec.sign](value):
            wanted = f"finite {spec.unit}" if spec.unit else "a finite number"
            sign = f" {spec.sign}" if spec.sign else ""
            raise MatrixError(f"{here}: field {name}: expected {wanted}{sign}, got {value!r}")
        return float(value)
    if spec.kind == "table":
        if not isinstance(value, dict):
            raise MatrixError(f"{here}: field {name}: expected a table, got {value!r}")
        return dict(value)
    if not isinstance(value, str) or not value:
        raise MatrixError(f"{here}: field {name}: expected a non-empty string, got {value!r}")
    if spec.choices and value not in spec.choices:
        raise MatrixError(f"{here}: field {name}: {value!r} is not {_choices_text(spec.choices)}")
    return value


def _actions(raw: Any, where: str, name: str, timed: bool) -> tuple[Action, ...]:
    if raw is None:
        return ()
    if not isinstance(raw, list):
        raise MatrixError(f"{where}: field {name}: expected a list of actions, got {raw!r}")
    out = []
    for i, entry in enumerate(raw):
        here = f"{where}: field {name}[{i}]"
        if not isinstance(entry, dict) or not isinstance(entry.get("action"), str):
            raise MatrixError(f"{here}: expected a table with an 'action' string, got {entry!r}")
        kind = entry["action"]
        if kind not in ACTIONS:
            raise MatrixError(f"{here}: unknown action {kind!r}; known: {', '.join(ACTIONS)}")
        fields = ACTIONS[kind].fields
        given = {k: v for k, v in entry.items() if k not in ("action", "at_s")}
        missing = sorted(key for key, spec in fields.items() if spec.required and key not in given)
        if missing:
            raise MatrixError(f"{here}: action {kind} needs field {', '.join(missing)}")
        _unknown(given, set(fields), here, f"action {kind}")
        params = {key: _action_field(value, fields[key], here, key) for key, value in given.items()}
        at_s = entry.get("at_s")
        if timed:
            if not _number(at_s) or at_s < 0:
                raise MatrixError(
                    f"{here}: field at_s: expected sim seconds >= 0 after acceptance, got {at_s!r}"
                )
            at_s = float(at_s)
        elif at_s is not None:
            raise MatrixError(f"{here}: field at_s: only 'during' actions are timed")
        out.append(Action(kind, params, at_s))
    return tuple(out)


def _expect(raw: Any, where: str) -> dict[str, Any]:
    if not isinstance(raw, dict) or not raw:
        raise MatrixError(f"{where}: field expect: expected a table of predicates, got {raw!r}")
    _unknown(raw, set(EXPECTATIONS), where, "expect")
    for key, value in raw.items():
        kind = EXPECTATIONS[key].kind
        if not isinstance(value, kind) or (kind is not bool and isinstance(value, bool)):
            raise MatrixError(f"{where}: field expect.{key}: expected {_type_name(kind)}, got {value!r}")
        if isinstance(value, float) and not math.isfinite(value):  # nan would never end a wait
            raise MatrixError(f"{where}: field expect.{key}: expected a finite number, got {value!r}")
    for key, spec in EXPECTATIONS.items():
        field_name = f"{where}: field expect.{key}"
        if key not in raw:
            if spec.required:
                raise MatrixError(f"{field_name}: required ({_choices_text(spec.choices)})")
            continue
        value = raw[key]
        if spec.choices and value not in spec.choices:
            raise MatrixError(f"{field_name}: {value!r} is not {_choices_text(spec.choices)}")
        items = spec.items
        if items is not None and isinstance(value, list) and not all(isinstance(v, items) for v in value):
            raise MatrixError(f"{field_name}: expected every item to be {_type_name(items)}, got {value!r}")
        if spec.positive and value <= 0:
            raise MatrixError(f"{field_name}: must be > 0, got {value!r}")
    return dict(raw)


def _choices_text(choices: tuple[str, ...]) -> str:
    if len(choices) == 2:
        return " or ".join(map(repr, choices))
    return "one of " + ", ".join(choices)


def _type_name(kind: type | tuple[type, ...]) -> str:
    kinds = kind if isinstance(kind, tuple) else (kind,)
    names = {
        "str": "a string",
        "bool": "true or false",
        "int": "a number",
        "float": "a number",
        "list": "a list",
    }
    return " or ".join(dict.fromkeys(names[k.__name__] for k in kinds))


def _tolerances(raw: Any, where: str, base: dict[str, float]) -> dict[str, float]:
    if raw is None:
        return dict(base)
    if not isinstance(raw, dict):
        raise MatrixError(f"{where}: field tolerances: expected a table, got {raw!r}")
    _unknown(raw, set(TOLERANCE_KEYS), where, "tolerances")
    out = dict(base)
    for key, value in raw.items():
        if not _number(value) or not value > 0:
            raise MatrixError(f"{where}: field tolerances.{key}: expected a finite number > 0, got {value!r}")
        out[key] = float(value)
    return out


def _test(
    raw: Any,
    scenario: dict[str, Any],
    sid: str,
    goals: dict[str, RoverPoint],
    defaults: dict[str, float],
    path: Path,
) -> TestCase:
    if not isinstance(raw, dict):
        raise MatrixError(f"{_where(path, sid)}: each [[scenario.test]] must be a table, got {raw!r}")
    name = raw.get("name")
    if not isinstance(name, str) or not name:
        raise MatrixError(f"{_where(path, sid)}: a test has no field name (a non-empty string)")
    where = _where(path, sid, name)
    _unknown(raw, TEST_KEYS, where, "test")
    command = raw.get("command", scenario["command"])
    if command not in COMMAND_SPECS:
        raise MatrixError(f"{where}: field command: {command!r} is not one of {', '.join(COMMAND_SPECS)}")
    args = raw.get("args", {})
    if not isinstance(args, dict):
        raise MatrixError(f"{where}: field args: expected a table of command arguments, got {args!r}")
    goal = raw.get("goal")
    goal_name: str | None = None
    goal_xy: RoverPoint | None = None
    if isinstance(goal, str):
        if goal not in goals:
            raise MatrixError(f"{where}: field goal: {goal!r} is not in [goals] ({', '.join(goals)})")
        goal_name, goal_xy = goal, goals[goal]
    elif goal is not None:
        goal_xy = _point(goal, where, "goal")
    timeout = raw.get("timeout_sim_s")
    if timeout is not None and (not _number(timeout) or timeout <= 0):
        raise MatrixError(f"{where}: field timeout_sim_s: expected finite sim seconds > 0, got {timeout!r}")
    expect = _expect(raw.get("expect"), where)
    length = args.get("arc_length_m")
    numeric_length = isinstance(length, int | float) and not isinstance(length, bool)
    for key in expect:
        spec = EXPECTATIONS[key]
        if spec.needs_goal and goal_xy is None:
            raise MatrixError(f"{where}: field expect.{key}: needs a goal")
        if spec.needs_arc_length and not numeric_length:
            raise MatrixError(f"{where}: field expect.{key}: needs a numeric args.arc_length_m")
    return TestCase(
        scenario_id=sid,
        table=int(scenario["table"]),
        scenario=int(scenario["number"]),
        name=name,
        command=command,
        args=dict(args),
        goal_name=goal_name,
        goal_rover_m=goal_xy,
        setup=_actions(raw.get("setup"), where, "setup", timed=False),
        during=_actions(raw.get("during"), where, "during", timed=True),
        teardown=_actions(raw.get("teardown"), where, "teardown", timed=False),
        expect=expect,
        tolerances=_tolerances(raw.get("tolerances"), where, defaults),
        timeout_sim_s=float(timeout) if timeout is not None else None,
    )


def parse_matrix(data: dict[str, Any], path: Path) -> Matrix:
    """Check a matrix already read from TOML and build it; MatrixError names what is wrong."""
    _unknown(data, {"matrix", "defaults", "goals", "scenario"}, str(path), "top-level")
    header = data.get("matrix", {})
    if not isinstance(header, dict):
        raise MatrixError(f"{path}: [matrix] must be a table")
    _unknown(header, MATRIX_KEYS, f"{path}: [matrix]", "matrix")
    terrain = header.get("terrain", "flat")
    if not isinstance(terrain, str) or not terrain:
        raise MatrixError(f"{path}: [matrix] field terrain: expected a terrain name, got {terrain!r}")
    try:
        make_terrain(terrain)  # the emulator's own check: its names and the slope's range
    except SimInputError as exc:
        raise MatrixError(f"{path}: [matrix] field terrain: {exc}") from None
    cable = header.get("cable_length_m")
    if cable is not None and (not _number(cable) or cable <= 0):
        raise MatrixError(f"{path}: [matrix] field cable_length_m: expected finite metres > 0, got {cable!r}")
    defaults = _tolerances(data.get("defaults"), f"{path}: [defaults]", TOLERANCE_KEYS)
    goals_raw = data.get("goals", {})
    if not isinstance(goals_raw, dict):
        raise MatrixError(f"{path}: [goals] must be a table of name = [x, y]")
    goals = {name: _point(value, f"{path}: [goals]", name) for name, value in goals_raw.items()}
    scenarios_raw = data.get("scenario")
    if not isinstance(scenarios_raw, list) or not scenarios_raw:
        raise MatrixError(f"{path}: no [[scenario]] entries")
    scenarios: list[Scenario] = []
    seen_ids: set[str] = set()
    for index, raw in enumerate(scenarios_raw):
        sid = raw.get("id") if isinstance(raw, dict) else None
        if not isinstance(sid, str) or not sid:
            raise MatrixError(f"{path}: scenario #{index + 1} has no field id (a string such as 'T3.1')")
        where = _where(path, sid)
        if sid in seen_ids:
            raise MatrixError(f"{where}: field id: duplicate scenario id")
        seen_ids.add(sid)
        _unknown(raw, SCENARIO_KEYS, where, "scenario")
        own_stack = raw.get("own_stack", False)
        if not isinstance(own_stack, bool):  # "no" is a non-empty string: bool("no") would be True
            raise MatrixError(f"{where}: field own_stack: expected a TOML boolean (true or false), "
                              f"got {own_stack!r}")
        for key, kind in (("table", int), ("number", int), ("title", str), ("command", str)):
            if not isinstance(raw.get(key), kind) or isinstance(raw.get(key), bool):
                raise MatrixError(f"{where}: field {key}: expected {_type_name(kind)}, got {raw.get(key)!r}")
        if raw["command"] not in COMMAND_SPECS:
            raise MatrixError(
                f"{where}: field command: {raw['command']!r} is not one of {', '.join(COMMAND_SPECS)}"
            )
        tests_raw = raw.get("test")
        if not isinstance(tests_raw, list) or not tests_raw:
            raise MatrixError(f"{where}: field test: a scenario needs at least one [[scenario.test]]")
        tests = tuple(_test(t, raw, sid, goals, defaults, path) for t in tests_raw)
        names = [t.name for t in tests]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise MatrixError(f"{where}: duplicate test name {', '.join(duplicates)}")
        scenarios.append(
            Scenario(
                id=sid,
                table=raw["table"],
                number=raw["number"],
                title=raw["title"],
                verification=str(raw.get("verification", "")),
                command=raw["command"],
                own_stack=own_stack,
                tests=tests,
            )
        )
    return Matrix(
        path=path,
        name=str(header.get("name", path.stem)),
        description=str(header.get("description", "")),
        terrain=terrain,
        cable_length_m=float(cable) if cable is not None else None,
        goals=goals,
        scenarios=tuple(scenarios),
        defaults=defaults,
    )


def load_matrix(path: str | Path = DEFAULT_MATRIX) -> Matrix:
    """Read and check a TOML matrix file; MatrixError names the file, scenario, test and field."""
    path = Path(path)
    data = read_toml(path, "matrix file", MatrixError)
    return parse_matrix(data, path)
