"""The private network namespace that plays the part of a `vcan0` device.

A `PrivateNamespace` has only `lo` (up) and a route for 224.0.0.0/4 on `lo`, so python-can's
udp_multicast frames reach every socket in it and nothing outside it. A process stays in the
host namespace and opens only its CAN socket inside, by switching one thread with setns(2)
(`enter_netns`), creating the socket, and switching back; a socket keeps the namespace it was
created in.
"""

from __future__ import annotations

import contextlib
import ctypes
import itertools
import os
import shutil
import socket
import subprocess
import threading
from collections.abc import Collection, Iterator, Sequence

from wire.errors import WireError

NETNS_DIR = "/run/netns"
"""Where `ip netns add` mounts named namespaces."""

CLONE_NEWNET = 0x40000000
"""setns(2) nstype for a network namespace (linux/sched.h)."""

_counter = itertools.count(1)
_libc = ctypes.CDLL(None, use_errno=True)


class NetnsError(WireError, RuntimeError):
    """A namespace could not be created, entered or deleted; the message says what to do."""


def netns_path(name: str) -> str:
    """The bind-mount of namespace `name` that setns(2) opens."""
    return os.path.join(NETNS_DIR, name)


def netns_exists(name: str) -> bool:
    """True when `ip netns add NAME` made a namespace of that name."""
    return os.path.exists(netns_path(name))


def _setns(fd: int) -> None:
    if _libc.setns(fd, CLONE_NEWNET) != 0:
        err = ctypes.get_errno()
        raise NetnsError(
            f"setns(2) into a network namespace failed: {os.strerror(err)}; "
            "switching namespaces needs root (CAP_SYS_ADMIN)"
        )


@contextlib.contextmanager
def enter_netns(name: str) -> Iterator[None]:
    """Run the body with this thread (only) in network namespace `name`, then switch back.

    Sockets created in the body stay in `name` after the switch back. Other threads of the
    process are not affected.
    """
    path = netns_path(name)
    try:
        target_fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    except FileNotFoundError:
        raise NetnsError(
            f"network namespace {name!r} does not exist ({path} is missing); create it with "
            f"`ip netns add {name}` or use wire.netns.PrivateNamespace"
        ) from None
    except PermissionError:
        raise NetnsError(f"cannot open {path}: entering a network namespace needs root") from None
    own_path = f"/proc/self/task/{threading.get_native_id()}/ns/net"
    own_fd = os.open(own_path, os.O_RDONLY | os.O_CLOEXEC)
    try:
        _setns(target_fd)
        try:
            yield
        finally:
            _setns(own_fd)
    finally:
        os.close(target_fd)
        os.close(own_fd)


def thread_in_private_netns() -> bool:
    """True when the calling thread's network namespace has no interface but `lo`.

    That is what makes udp_multicast safe: its frames cannot leave through any real link.
    """
    names = [name for _index, name in socket.if_nameindex()]
    return names == ["lo"]


def _ip(args: Sequence[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=False)


def namespaces_supported() -> tuple[bool, str]:
    """Whether this process can create a namespace here, and the reason when it cannot."""
    if shutil.which("ip") is None:
        return False, "the `ip` command (iproute2) is not installed"
    if os.geteuid() != 0:
        return False, "creating a network namespace needs root (run as root, or use --can virtual:NAME)"
    return True, ""


NAME_PREFIX = "vstb-"
"""A PrivateNamespace is named `vstb-<pid of the process that made it>-<n>`."""


def pid_alive(pid: int) -> bool:
    """False only when no process has this pid: a live one, even someone else's or a reused pid, counts
    as alive, so what it made is never taken for stale."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # PermissionError: alive, someone else's
        return True
    except (OverflowError, ValueError):  # not a pid at all: nothing to take for dead
        return True
    return True


def stale_namespaces(pids: Collection[int] | None = None) -> list[str]:
    """Names of `vstb-<pid>-<n>` namespaces whose pid is no longer running (their maker died); of those
    `pids` only, if given."""
    try:
        names = sorted(os.listdir(NETNS_DIR))
    except OSError:  # no namespace was ever made here
        return []
    stale = []
    for name in names:
        pid_text, _, n_text = name.removeprefix(NAME_PREFIX).partition("-")
        ours = name.startswith(NAME_PREFIX) and pid_text.isdigit() and n_text.isdigit()
        if not ours or (pids is not None and int(pid_text) not in pids):
            continue
        if int(pid_text) != os.getpid() and not pid_alive(int(pid_text)):
            stale.append(name)
    return stale


def sweep_stale_namespaces(pids: Collection[int] | None = None) -> tuple[list[str], list[str]]:
    """Delete every stale `vstb-<pid>-<n>` namespace (of `pids` only, if given); (deleted, failed with
    the reason)."""
    deleted, failed = [], []
    for name in stale_namespaces(pids):
        result = _ip(["netns", "del", name])
        if result.returncode == 0:
            deleted.append(name)
        else:
            failed.append(f"{name}: {result.stderr.strip() or result.returncode}")
    return deleted, failed


class PrivateNamespace:
    """A loopback-only network namespace `vstb-<pid>-<n>` that is always deleted on exit.

    `with PrivateNamespace() as ns:` creates it with `lo` up and 224.0.0.0/4 routed on `lo`;
    leaving the block deletes it (also on an exception).
    """

    def __init__(self, name: str | None = None) -> None:
        self.name = name or f"{NAME_PREFIX}{os.getpid()}-{next(_counter)}"
        self.created = False

    def create(self) -> PrivateNamespace:
        """Create the namespace; raises NetnsError saying what went wrong and what to do."""
        ok, reason = namespaces_supported()
        if not ok:
            raise NetnsError(f"cannot create network namespace {self.name!r}: {reason}")
        if netns_exists(self.name):
            raise NetnsError(
                f"network namespace {self.name!r} already exists; delete it with "
                f"`ip netns del {self.name}` or choose another name"
            )
        steps = [
            ["netns", "add", self.name],
            ["-n", self.name, "link", "set", "lo", "up"],
            ["-n", self.name, "route", "add", "224.0.0.0/4", "dev", "lo"],
        ]
        self.created = True  # a delete is owed from here on, also when a signal interrupts the add
        try:
            for step in steps:
                result = _ip(step)
                if result.returncode != 0:
                    if step[0] == "netns":
                        self.created = False  # the add failed: there is nothing of ours to delete
                    raise NetnsError(
                        f"cannot create network namespace {self.name!r}: `ip {' '.join(step)}` failed: "
                        f"{result.stderr.strip() or result.returncode}; this needs root and a kernel "
                        "with network namespaces (CONFIG_NET_NS)"
                    )
        except BaseException:
            self.delete()
            raise
        return self

    def delete(self) -> None:
        """Delete the namespace if this object created it (idempotent)."""
        if self.created:
            _ip(["netns", "del", self.name])
            self.created = False

    def run(self, cmd: Sequence[str], timeout_s: float = 10.0) -> subprocess.CompletedProcess[str]:
        """Run `cmd` inside the namespace (`ip netns exec`) and return its completed process."""
        return subprocess.run(
            ["ip", "netns", "exec", self.name, *cmd],
            capture_output=True,
            text=True,
            check=False,
            timeout=timeout_s,
        )

    def popen(self, cmd: Sequence[str], **kwargs: object) -> subprocess.Popen:
        """Start `cmd` wholly inside the namespace; the caller owns (and must end) the process."""
        return subprocess.Popen(["ip", "netns", "exec", self.name, *cmd], **kwargs)  # type: ignore[call-overload]

    def __enter__(self) -> PrivateNamespace:
        return self.create()

    def __exit__(self, *exc_info: object) -> None:
        self.delete()
