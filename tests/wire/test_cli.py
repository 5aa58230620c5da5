"""`vstb loopback` and `vstb vcan`: the summary, the clean-up, and plain errors."""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from wire import cli
from wire.netns import namespaces_supported
from wire.transport import vcan0_present

REPO = Path(__file__).resolve().parents[2]


def wait_for(condition, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.05)
    return bool(condition())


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


@pytest.mark.parametrize(("argv", "message"), [
    (["--rate", "1e12", "--seconds", "0.1"], "rate 1e+12 frames/s: must be above 0 and at most 9009"),
    (["--rate", "0"], "rate 0 frames/s"),
    (["--seconds", "1e9"], "seconds 1e+09: must be above 0 and at most 3600"),
    (["--seconds", "-1"], "seconds -1"),
])
def test_an_offer_no_bus_carries_is_refused_before_anything_starts(argv, message, capsys) -> None:
    before = _own_namespaces()
    assert cli.run_loopback_command(_parse(["loopback", *argv])) == 2
    assert f"vstb loopback: error: {message}" in capsys.readouterr().err
    assert _own_namespaces() == before


def _standins(pid: int) -> list[psutil.Process]:
    """The stand-in VSTB node processes `vstb loopback` (pid) started."""
    found = []
    for child in psutil.Process(pid).children(recursive=True):
        with contextlib.suppress(psutil.Error):
            if "wire.standin" in child.cmdline():
                found.append(child)
    return found


def _alive(process: psutil.Process) -> bool:
    try:
        return process.status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def test_sigterm_mid_exchange_removes_the_namespace_and_the_stand_in(tmp_path) -> None:
    ok, reason = namespaces_supported()
    if not ok or vcan0_present():
        pytest.skip(f"needs --can auto to make a private namespace: {reason or 'vcan0 exists'}")
    process = subprocess.Popen(
        [sys.executable, "-m", "vstb.cli", "loopback", "--rate", "100", "--seconds", "600"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    prefix = f"vstb-{process.pid}-"
    mine = lambda: [n for n in os.listdir("/run/netns") if n.startswith(prefix)] if os.path.isdir(  # noqa: E731
        "/run/netns") else []
    standins: list[psutil.Process] = []
    try:
        assert wait_for(lambda: bool(_standins(process.pid)), 60.0)  # mid-exchange: the stand-in runs
        standins = _standins(process.pid)
        assert mine()
        process.send_signal(signal.SIGTERM)
        _, err = process.communicate(timeout=30.0)
        assert process.returncode == 143, err
        assert "stopped by SIGTERM" in err
        assert mine() == []
        assert wait_for(lambda: not any(_alive(p) for p in standins), 10.0)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
        for child in standins:
            with contextlib.suppress(psutil.Error):
                child.kill()
        for name in mine():
            subprocess.run(["ip", "netns", "del", name], check=False)


def test_vcan_command_explains_the_fallback(capsys: pytest.CaptureFixture[str]) -> None:
    has_can, _reason = cli.kernel_has_socketcan()
    if vcan0_present() or has_can:
        pytest.skip("this kernel has SocketCAN; the command would create vcan0")
    args = _parse(["vcan"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "this kernel has no SocketCAN (AF_CAN)" in out
    assert "udp_multicast" in out and "private network namespace" in out
