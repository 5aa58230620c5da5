"""Every number option of every `vstb` command refuses inf and nan, naming the option, exit 2 (issue 16:
`vstb sim` took inf for five options; `--duration inf` crashed later, a NaN passed every `<= 0` check)."""

from __future__ import annotations

import argparse

import pytest

from firmware_model.errors import finite_number
from vstb import cli

REQUIRED = {
    "sim": ["--imu", "udp:127.0.0.1:9"],
    "gateway": ["--imu", "udp:127.0.0.1:9", "--log", "unused-log-dir"],
    "bench": ["--json", "unused.json", "--markdown", "unused.md"],
    "foxglove": ["--zenoh", "9"],
}
"""The options a command needs before it looks at another one (argparse checks types first anyway)."""
CHECKED_AFTER_PARSING = {
    ("montecarlo", "--required-rate"): "expected a rate in [0, 1]",
}
"""Float options that keep a plain float and refuse what is not in their range right after parsing (inf
and nan are not); each is run below."""


def _number_options() -> list[tuple[str, str, object]]:
    """(command, option, type) of every option of every subcommand whose type is a float."""
    parser = cli.build_parser([])
    commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return [(name, action.option_strings[0], action.type)
            for name, sub in commands.choices.items()
            for action in sub._actions
            if action.option_strings and action.type in (float, finite_number)]


NUMBER_OPTIONS = _number_options()


def test_no_number_option_takes_a_plain_float() -> None:
    plain = [(name, option) for name, option, kind in NUMBER_OPTIONS
             if kind is float and (name, option) not in CHECKED_AFTER_PARSING]
    assert plain == [], "use firmware_model.errors.finite_number as the type of these options"
    assert sum(kind is finite_number for _, _, kind in NUMBER_OPTIONS) >= 17  # sim 12, gateway 3, loopback 2


@pytest.mark.parametrize(("command", "option"),
                         [(name, option) for name, option, kind in NUMBER_OPTIONS if kind is finite_number])
@pytest.mark.parametrize("value", ["inf", "-inf", "nan", "NaN", "1e999"])
def test_a_non_finite_number_exits_2_naming_the_option(capsys, command, option, value) -> None:
    with pytest.raises(SystemExit) as exited:
        cli.main([command, *REQUIRED.get(command, []), f"{option}={value}"])  # "-inf" reads as an option
    assert exited.value.code == 2
    assert f"argument {option}: must be a finite number, got '{value}'" in capsys.readouterr().err


@pytest.mark.parametrize(("command", "option"), list(CHECKED_AFTER_PARSING))
@pytest.mark.parametrize("value", ["inf", "nan"])
def test_a_float_option_checked_after_parsing_refuses_inf_and_nan(capsys, command, option, value) -> None:
    assert cli.main([command, *REQUIRED.get(command, []), option, value]) == 2
    assert CHECKED_AFTER_PARSING[(command, option)] in capsys.readouterr().err


def test_finite_number_takes_every_finite_spelling_and_says_what_a_word_is() -> None:
    assert [finite_number(t) for t in ("0", "-1.5", "1e3", " 2 ")] == [0.0, -1.5, 1000.0, 2.0]
    with pytest.raises(argparse.ArgumentTypeError, match="expected a number, got 'fast'"):
        finite_number("fast")
