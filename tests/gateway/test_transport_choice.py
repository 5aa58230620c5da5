"""How `Stack` chooses its CAN transport: a requested namespace is what the caller asked for, so it wins
over a vcan0 that happens to exist (the SocketCAN VM has one, and runs this same suite)."""

from __future__ import annotations

import pytest

import wire.transport
from gateway.stack import Stack, StackError


def _chosen(monkeypatch: pytest.MonkeyPatch, vcan0: bool, **kwargs) -> Stack:
    monkeypatch.setattr(wire.transport, "vcan0_present", lambda *a, **k: vcan0)
    stack = Stack(start_sim=False, **kwargs)
    stack._choose_transport()  # choosing only: nothing is started, no namespace is made
    return stack


@pytest.mark.parametrize("vcan0", [True, False])
def test_a_requested_namespace_wins_over_vcan0(monkeypatch, tmp_path, vcan0: bool) -> None:
    stack = _chosen(monkeypatch, vcan0, netns="vstb-requested", run_dir=tmp_path)
    assert stack.netns == "vstb-requested"
    assert stack.can_spec == f"udp_multicast:{wire.transport.DEFAULT_GROUP}@vstb-requested"


def test_vcan0_is_used_when_no_namespace_is_requested(monkeypatch, tmp_path) -> None:
    stack = _chosen(monkeypatch, True, run_dir=tmp_path)
    assert stack.can_spec == "socketcan:vcan0" and stack.netns is None


def test_a_concrete_bus_spec_is_used_as_given_and_a_virtual_one_refused(monkeypatch, tmp_path) -> None:
    stack = _chosen(monkeypatch, True, can="udp_multicast:239.74.163.2@elsewhere", netns="ignored",
                    run_dir=tmp_path)
    assert stack.can_spec == "udp_multicast:239.74.163.2@elsewhere"
    with pytest.raises(StackError, match="virtual bus does not cross processes"):
        _chosen(monkeypatch, False, can="virtual:x", run_dir=tmp_path)
