"""The `vstb` entry point: every subcommand is listed under the module that registers it."""

from __future__ import annotations

import argparse
import importlib

import pytest

from vstb import cli


@pytest.mark.parametrize("module_name", list(cli.SUBCOMMANDS))
def test_each_module_registers_exactly_the_subcommands_listed_for_it(module_name: str) -> None:
    parser = argparse.ArgumentParser()
    subparsers = parser.add_subparsers()
    importlib.import_module(module_name).register(subparsers)
    assert tuple(subparsers.choices) == cli.SUBCOMMANDS[module_name]


def test_a_subcommand_imports_only_its_own_module() -> None:
    assert cli._modules_for(["sim", "--plant", "kinematic"]) == ["vstb_sim.cli"]
    assert cli._modules_for(["--help"]) == list(cli.SUBCOMMANDS)


def test_no_subcommand_prints_help_and_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main([]) == 2
    assert "wear-study" in capsys.readouterr().out
