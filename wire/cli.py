"""`vstb loopback` (the two-process CAN + IMU exchange and its summary) and `vstb vcan`."""

from __future__ import annotations

import argparse
import contextlib
import errno
import signal
import socket
import subprocess
import sys

from firmware_model.errors import finite_number
from wire.codec import DbcError
from wire.imu_link import ImuLinkError
from wire.loopback import LoopbackError, check_offer, run_loopback
from wire.netns import NetnsError, PrivateNamespace, namespaces_supported
from wire.transport import NETNS_ENV, SPEC_HELP, BusSpecError, resolve_spec, vcan0_present

NO_SOCKETCAN = "this kernel has no SocketCAN (AF_CAN)"
FALLBACK = (
    "the VSTB uses python-can udp_multicast (IPv4 group 239.74.163.2) inside a private network "
    "namespace instead (--can auto); without root, virtual:NAME within one process"
)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `loopback` and `vcan` to the `vstb` command."""
    loopback = subparsers.add_parser(
        "loopback",
        help="run the CAN + IMU loopback exchange against a stand-in VSTB node and print its summary",
        description="Two processes: this one as the gateway side, a stand-in VSTB node answering each "
        "tick's DRIVE_CMD/STEER_CMD with status frames, SYNC and a MAVLink IMU packet. Prints frames "
        "each way, loss, latency p50/p99 and the transport; exit 1 if any check failed.",
    )
    loopback.add_argument(
        "--can", default="auto", metavar="SPEC",
        help=f"{SPEC_HELP} (default auto: vcan0, else a private namespace)",
    )
    loopback.add_argument(
        "--rate", type=finite_number, default=8000.0, help="offered frames/s, both ways (default 8000)"
    )
    loopback.add_argument(
        "--seconds", type=finite_number, default=2.0, help="how long to offer that rate (s, default 2)"
    )
    loopback.set_defaults(func=run_loopback_command)

    vcan = subparsers.add_parser(
        "vcan",
        help="create vcan0 where the kernel has SocketCAN, else say which transport is used instead",
    )
    vcan.set_defaults(func=run_vcan_command)


class _Stopped(BaseException):  # noqa: N818 - like KeyboardInterrupt: an ending, not an error
    """SIGINT or SIGTERM during `vstb loopback`: unwinds the exchange so its namespace and stand-in go."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def _raise_stopped(signum: int, _frame: object) -> None:
    raise _Stopped(signum)


def run_loopback_command(args: argparse.Namespace) -> int:
    """`vstb loopback`: make a private namespace when `auto` needs one, run, print, clean up (also on
    SIGINT/SIGTERM: exit 130/143)."""
    previous = {signum: signal.signal(signum, _raise_stopped) for signum in (signal.SIGINT, signal.SIGTERM)}
    try:
        return _run_loopback(args)
    except _Stopped as stopped:
        name = signal.Signals(stopped.signum).name
        print(f"vstb loopback: stopped by {name}; the stand-in and the namespace are gone", file=sys.stderr)
        return 128 + stopped.signum
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def _run_loopback(args: argparse.Namespace) -> int:
    try:
        check_offer(args.rate, args.seconds)  # before any namespace is made
        with contextlib.ExitStack() as stack:
            netns = None
            if args.can == "auto" and not vcan0_present() and resolve_spec("auto").startswith("virtual:"):
                ok, reason = namespaces_supported()
                if not ok:
                    raise LoopbackError(
                        f"--can auto found no vcan0 and cannot make a private namespace ({reason}); "
                        f"run as root, create vcan0 (`make vcan`), or set {NETNS_ENV} to an existing "
                        "namespace"
                    )
                netns = stack.enter_context(PrivateNamespace()).name
            summary = run_loopback(args.can, rate_fps=args.rate, seconds=args.seconds, netns=netns)
    except (BusSpecError, LoopbackError, NetnsError, ImuLinkError, DbcError) as exc:
        print(f"vstb loopback: error: {exc}", file=sys.stderr)
        return 2
    print(summary.text())
    return 0 if not summary.problems else 1


def kernel_has_socketcan() -> tuple[bool, str]:
    """Whether an AF_CAN socket can be made here, and the OS's reason when not."""
    family = getattr(socket, "AF_CAN", None)
    if family is None:
        return False, "Python was built without AF_CAN"
    try:
        sock = socket.socket(family, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        if exc.errno in (errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT):
            return False, exc.strerror or str(exc)
        return False, str(exc)
    sock.close()
    return True, ""


def run_vcan_command(_args: argparse.Namespace) -> int:
    """`vstb vcan`: create and raise vcan0 where possible; otherwise explain, exit 0 either way
    unless the kernel has SocketCAN but the device could not be made."""
    if vcan0_present():
        print("vcan0 exists: --can auto uses socketcan:vcan0")
        return 0
    ok, reason = kernel_has_socketcan()
    if not ok:
        print(f"{NO_SOCKETCAN}: {reason}; {FALLBACK}.")
        return 0
    for cmd in (["ip", "link", "add", "dev", "vcan0", "type", "vcan"], ["ip", "link", "set", "up", "vcan0"]):
        result = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if result.returncode != 0:
            message = result.stderr.strip() or f"exit {result.returncode}"
            if "Unknown device type" in message or "not supported" in message.lower():
                print(f"{NO_SOCKETCAN} vcan driver (`{' '.join(cmd)}`: {message}); {FALLBACK}.")
                return 0
            print(f"vstb vcan: `{' '.join(cmd)}` failed: {message}; run as root", file=sys.stderr)
            return 1
    print("created vcan0 and set it up: --can auto now uses socketcan:vcan0")
    return 0
