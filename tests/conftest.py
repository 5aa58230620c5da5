"""Fixtures shared by every test folder: a private network namespace and free loopback ports."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from wire.netns import NetnsError, PrivateNamespace, namespaces_supported
from wire.ports import free_port as _free_port


@pytest.fixture
def private_netns() -> Iterator[PrivateNamespace]:
    """A fresh loopback-only namespace (lo up, 224.0.0.0/4 on lo), deleted afterwards even on failure.

    Skips, printing the reason, where this machine cannot create namespaces (not root, no iproute2).
    """
    ok, reason = namespaces_supported()
    if not ok:
        print(f"private_netns: skipped: {reason}")
        pytest.skip(f"cannot create a network namespace: {reason}")
    namespace = PrivateNamespace()
    try:
        namespace.create()
    except NetnsError as exc:
        print(f"private_netns: skipped: {exc}")
        pytest.skip(str(exc))
    try:
        yield namespace
    finally:
        namespace.delete()


@pytest.fixture
def free_port() -> Callable[[], int]:
    """Call it for a port free on 127.0.0.1 for both TCP and UDP (a new one each call)."""
    return _free_port
