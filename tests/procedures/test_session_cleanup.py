"""A StackSession that fails half-way closes what it opened: its callers (campaign._Worker._open,
montecarlo.runs._start_stack) only stop the stack and re-raise, so a conductor left open would keep its
zenoh session, its callback threads and its authority keepalive running after the stack is gone.

Against the FakeGateway (tests/procedures/conftest.py): it answers the emulator's `state` without an
umbilical, so reading the cable length fails after the conductor took authority, as on a stack whose
`state` query times out."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from types import SimpleNamespace

import pytest

from procedures import session as session_module
from procedures.api import ProcedureFailure
from procedures.client import GroundClient, GroundClientError
from procedures.session import StackSession
from tests.procedures.ticker import Ticker
from wire.keys import DEFAULT_KEYS as KEYS

CLIENT_ID = "conductor-session-cleanup"


@pytest.fixture
def made(monkeypatch) -> Iterator[list[GroundClient]]:
    """Every GroundClient made meanwhile (held here, so none goes unseen by being collected)."""
    clients: list[GroundClient] = []
    real_init = GroundClient.__init__

    def init(self, *args, **kwargs) -> None:
        real_init(self, *args, **kwargs)
        clients.append(self)

    monkeypatch.setattr(GroundClient, "__init__", init)
    yield clients
    for client in clients:  # what a failing test left open
        client.close()


@pytest.fixture
def fake_stack(fake_gateway) -> SimpleNamespace:
    return SimpleNamespace(zenoh_port=fake_gateway.port, log_path="/runs/x/gateway.mcap", rig=None, auth=None)


@pytest.mark.parametrize("fails", ["cable length", "buddy client"])
def test_a_session_that_fails_after_the_conductor_connected_closes_it(
        fails: str, fake_gateway, fake_stack, made, monkeypatch) -> None:
    if fails == "buddy client":
        def no_buddy(*_args, **_kwargs):
            raise GroundClientError("tcp/127.0.0.1: cannot open the buddies' session (simulated)")
        monkeypatch.setattr(session_module, "GroundClient", no_buddy)
    with Ticker(fake_gateway):
        with pytest.raises((ProcedureFailure, GroundClientError)):
            StackSession(fake_stack, client_id=CLIENT_ID)
        assert fake_gateway.count(KEYS.authority, client=CLIENT_ID, action="take") == 1  # it did connect
    assert [c.client_id for c in made] == [CLIENT_ID] * (2 if fails == "cable length" else 1)
    assert all(c._session.is_closed() for c in made), "every zenoh session it opened is closed"
    assert fake_gateway.holder is None, "the conductor gave its authority back"
    assert fake_gateway.count(KEYS.authority, client=CLIENT_ID, action="release") == 1
    threads = [t.name for t in threading.enumerate()]
    assert f"authority-keepalive-{CLIENT_ID}" not in threads, threads
