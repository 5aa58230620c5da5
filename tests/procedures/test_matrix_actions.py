"""The matrix loader checks every field of a setup/during/teardown action at load, from `ACTIONS`.

A bad value (a string for seconds, nan, a negative radius, a number for a table, an outcome the
conductor does not know) is a MatrixError naming file, scenario, test and field, before any stack
starts; before, these loaded and each test failed at run time with a raw Python error, or (a
negative wait) passed.
"""

from __future__ import annotations

import contextlib
import copy
import io
import math
import tomllib
from pathlib import Path
from typing import Any

import pytest

from firmware_model.commands import COMMAND_SPECS
from procedures.actions import ACTIONS
from procedures.frames import RoverPoint
from procedures.matrix import DEFAULT_MATRIX, MatrixError, load_matrix, parse_matrix
from vstb.cli import main

RAW = tomllib.loads(DEFAULT_MATRIX.read_text())
WHERE = "custom.toml: scenario T3.3, test 'front-right'"

VALID: dict[str, dict[str, Any]] = {
    "command": {"command": "VO", "args": {"enable": True}, "outcome": "accepted"},
    "add_obstacle": {"at": [1.0, 0.0], "radius_m": 0.3},
    "inject_fault": {"fault": "drive_stall", "node": "LM", "duration_s": 2.0},
    "walk_umbilical": {"slack_m": 1.0, "to": [-2.0, 0.0], "behind_m": 1.0, "away_m": 1.0},
    "press_panic": {},
    "reset": {},
    "wait": {"duration_s": 1.0},
}
"""A good entry of each action, every field given; each case below breaks one field of it."""


def _with_setup(*entries: dict[str, Any]) -> dict[str, Any]:
    data = copy.deepcopy(RAW)
    test = next(s for s in data["scenario"] if s["id"] == "T3.3")["test"][0]
    test["setup"] = list(entries)
    return data


def _rejection(action: str, **fields: Any) -> str:
    entry = {"action": action, **VALID[action], **fields}
    with pytest.raises(MatrixError) as failure:
        parse_matrix(_with_setup(entry), Path("custom.toml"))
    return str(failure.value)


@pytest.mark.parametrize(
    ("action", "field", "value", "expected"),
    [
        ("wait", "duration_s", "x", "expected finite sim seconds > 0, got 'x'"),
        ("wait", "duration_s", math.nan, "expected finite sim seconds > 0, got nan"),
        ("wait", "duration_s", math.inf, "expected finite sim seconds > 0, got inf"),
        ("wait", "duration_s", -5, "expected finite sim seconds > 0, got -5"),
        ("wait", "duration_s", 0, "expected finite sim seconds > 0, got 0"),
        ("wait", "duration_s", True, "expected finite sim seconds > 0, got True"),
        ("add_obstacle", "radius_m", "big", "expected finite metres > 0, got 'big'"),
        ("add_obstacle", "radius_m", -1, "expected finite metres > 0, got -1"),
        ("add_obstacle", "at", "here", "expected [x, y] in metres, got 'here'"),
        ("inject_fault", "duration_s", "x", "expected finite sim seconds > 0, got 'x'"),
        ("inject_fault", "duration_s", -1.0, "expected finite sim seconds > 0, got -1.0"),
        ("inject_fault", "fault", 3, "expected a non-empty string, got 3"),
        ("inject_fault", "node", "", "expected a non-empty string, got ''"),
        ("walk_umbilical", "slack_m", "x", "expected finite metres >= 0, got 'x'"),
        ("walk_umbilical", "slack_m", -1.0, "expected finite metres >= 0, got -1.0"),
        ("walk_umbilical", "behind_m", math.nan, "expected finite metres >= 0, got nan"),
        ("walk_umbilical", "away_m", math.inf, "expected finite metres >= 0, got inf"),
        ("walk_umbilical", "to", [1.0, "y"], "expected [x, y] in metres, got [1.0, 'y']"),
        ("command", "args", 5, "expected a table, got 5"),
        ("command", "args", [1, 2], "expected a table, got [1, 2]"),
        ("command", "outcome", "maybe", "'maybe' is not 'accepted' or 'rejected'"),
        ("command", "outcome", 1, "expected a non-empty string, got 1"),
        ("command", "command", "FLY", f"'FLY' is not one of {', '.join(COMMAND_SPECS)}"),
    ],
)
def test_a_bad_action_field_is_a_matrix_error_naming_it(
    action: str, field: str, value: Any, expected: str
) -> None:
    message = _rejection(action, **{field: value})
    assert message.startswith(f"{WHERE}: field setup[0]: field {field}: "), message
    assert expected in message, f"expected the message to contain {expected!r}; seen {message!r}"


@pytest.mark.parametrize(
    ("action", "field"),
    [(action, field) for action, spec in ACTIONS.items() for field in spec.fields],
)
def test_every_declared_action_field_is_checked(action: str, field: str) -> None:
    """A TOML boolean is no number, point, name or table: every field of the registry refuses it."""
    message = _rejection(action, **{field: True})
    assert message.startswith(f"{WHERE}: field setup[0]: field {field}: expected "), message


def test_during_and_teardown_actions_are_checked_as_setup_ones() -> None:
    data = _with_setup()
    test = next(s for s in data["scenario"] if s["id"] == "T3.3")["test"][0]
    test["during"] = [{"at_s": 5.0, "action": "wait", "duration_s": -5}]
    with pytest.raises(MatrixError, match=r"field during\[0\]: field duration_s: expected finite sim"):
        parse_matrix(data, Path("custom.toml"))
    del test["during"]
    test["teardown"] = [{"action": "walk_umbilical", "slack_m": "x"}]
    with pytest.raises(MatrixError, match=r"field teardown\[0\]: field slack_m: expected finite metres"):
        parse_matrix(data, Path("custom.toml"))


def test_good_action_fields_load_as_their_performers_take_them() -> None:
    entries = [{"action": action, **fields} for action, fields in VALID.items()]
    entries += [
        {"action": "wait", "duration_s": 2},
        {"action": "walk_umbilical", "slack_m": 0},
        {"action": "command", "command": "ARC_TO", "args": {}, "outcome": "rejected"},
    ]
    matrix = parse_matrix(_with_setup(*entries), Path("custom.toml"))
    setup = next(t for t in matrix.tests if t.test_id == "T3.3/front-right").setup
    assert [a.action for a in setup] == [e["action"] for e in entries]
    assert setup[1].params == {"at": RoverPoint(1.0, 0.0), "radius_m": 0.3}
    wait = setup[len(VALID)].params["duration_s"]
    assert wait == 2.0 and isinstance(wait, float)
    assert setup[len(VALID) + 1].params == {"slack_m": 0.0}


def test_the_default_matrix_still_loads() -> None:
    matrix = load_matrix()
    actions = [a for t in matrix.tests for a in (*t.setup, *t.during, *t.teardown)]
    assert len(matrix.tests) == 73 and {a.action for a in actions} == set(ACTIONS) - {"wait"}


def test_vstb_campaign_exits_2_naming_the_action_field(tmp_path: Path) -> None:
    path = tmp_path / "m.toml"
    path.write_text(
        '[[scenario]]\nid = "X1"\ntable = 3\nnumber = 1\ntitle = "a wait"\ncommand = "ARC_TO"\n'
        '  [[scenario.test]]\n  name = "w"\n  goal = [3.0, 0.0]\n  args = { arc_length_m = 3.0 }\n'
        '  setup = [ { action = "wait", duration_s = "x" } ]\n  expect = { outcome = "completed" }\n'
    )
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main(
            ["campaign", "--matrix", str(path), "--out", str(tmp_path / "out"), "--plant", "kinematic"]
        )
    assert code == 2
    expected = f"{path}: scenario X1, test 'w': field setup[0]: field duration_s: expected finite sim seconds"
    assert f"{expected} > 0, got 'x'" in err.getvalue(), err.getvalue()
    assert "Traceback" not in err.getvalue()
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").rglob("*.mcap"))
