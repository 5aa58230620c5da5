"""`vstb loopback` and `vstb vcan`: the summary, the clean-up, and plain errors."""

from __future__ import annotations

import argparse
import os

import pytest

from wire import cli
from wire.netns import namespaces_supported
from wire.transport import vcan0_present


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="vstb")
    cli.register(parser.add_subparsers(dest="command"))
    return parser.parse_args(argv)


def _own_namespaces() -> list[str]:
    prefix = f"vstb-{os.getpid()}-"
    return (
        [n for n in os.listdir("/run/netns") if n.startswith(prefix)] if os.path.isdir("/run/netns") else []
    )


def test_loopback_command_prints_summary_and_removes_its_namespace(
    capsys: pytest.CaptureFixture[str],
) -> None:
    ok, reason = namespaces_supported()
    if not ok and not vcan0_present():
        pytest.skip(f"no vcan0 and no namespaces: {reason}")
    before = _own_namespaces()
    args = _parse(["loopback", "--rate", "2000", "--seconds", "0.5"])
    assert args.can == "auto"
    status = args.func(args)
    out = capsys.readouterr().out
    assert status == 0, out
    assert "checks           all passed" in out
    assert "loss 0" in out and "p50" in out and "p99" in out
    assert ("socketcan:vcan0" in out) if vcan0_present() else ("udp_multicast:239.74.163.2@vstb-" in out)
    assert _own_namespaces() == before


def test_loopback_command_bad_spec_is_a_clear_error(capsys: pytest.CaptureFixture[str]) -> None:
    args = _parse(["loopback", "--can", "virtual:one-process"])
    assert args.func(args) == 2
    assert "needs two processes" in capsys.readouterr().err
    args = _parse(["loopback", "--can", "serial:/dev/ttyS0"])
    assert args.func(args) == 2
    assert "for python-can's 'serial' interface write can:serial:/dev/ttyS0" in capsys.readouterr().err


def test_vcan_command_explains_the_fallback(capsys: pytest.CaptureFixture[str]) -> None:
    has_can, _reason = cli.kernel_has_socketcan()
    if vcan0_present() or has_can:
        pytest.skip("this kernel has SocketCAN; the command would create vcan0")
    args = _parse(["vcan"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "this kernel has no SocketCAN (AF_CAN)" in out
    assert "udp_multicast" in out and "private network namespace" in out
