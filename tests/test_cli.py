"""The `vstb` entry point: every subcommand is listed under the module that registers it."""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata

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


def test_version_is_the_installed_packages(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exited:
        cli.main(["--version"])
    assert exited.value.code == 0
    assert capsys.readouterr().out.strip() == f"vstb {importlib.metadata.version('vstb')}"


def test_a_bad_option_is_usage_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exited:
        cli.main(["campaign", "--jobs", "0"])
    assert exited.value.code == 2
    assert "--jobs must be >= 1" in capsys.readouterr().err


def test_a_project_error_a_subcommand_lets_through_is_one_line_and_exit_1(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from procedures.errors import ProcedureError

    def refuse(**_kwargs):
        raise ProcedureError("the out folder is read-only")

    monkeypatch.setattr("procedures.cli.run_campaign", refuse)
    assert cli.main(["campaign", "--plant", "kinematic"]) == 1
    err = capsys.readouterr().err
    assert err == "vstb campaign: error: the out folder is read-only\n"
