"""`vstb console` parses its options and fails plainly when no gateway listens."""

from __future__ import annotations

import pytest

from vstb.cli import build_parser, main
from wire.ports import free_port


def test_console_options_parse() -> None:
    args = build_parser().parse_args(["console", "--zenoh", "7501", "--client", "tc-1"])
    assert (args.zenoh, args.client) == (7501, "tc-1")
    assert args.func.__module__ == "console.cli"
    defaults = build_parser().parse_args(["console"])
    assert defaults.zenoh == 7447 and defaults.client is None


def test_console_without_a_gateway_exits_1_naming_the_endpoint(capsys: pytest.CaptureFixture[str]) -> None:
    port = free_port()
    assert main(["console", "--zenoh", str(port)]) == 1
    out = capsys.readouterr().out
    assert f"tcp/127.0.0.1:{port}" in out and "is the gateway running" in out
