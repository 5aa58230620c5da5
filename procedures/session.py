"""One running stack for procedures: the conductor holding authority and the test buddies on their own
client, started the way every campaign and wear-study stack is started."""

from __future__ import annotations

import contextlib
from typing import Any

from gateway.stack import Stack
from procedures.api import Conductor, ProcedureFailure, TestBuddies
from procedures.client import GroundClient
from wire.zenoh_auth import AuthFile

GATEWAY_ARGS = ("--silence", "5", "--pace")
"""The gateway stops everything after this much wall-clock testbed silence. In lockstep a busy shared
CPU can stall the emulator past the 1 s default without anything being wrong; 5 s still catches a
dead emulator."""


def client_options(stack: Stack) -> dict[str, Any]:
    """GroundClient options for `stack`: its rig, and the first conductor of its --auth file."""
    options: dict[str, Any] = {}
    if stack.rig is not None:
        options["rig"] = stack.rig
    if stack.auth is not None:
        options["credential"] = AuthFile.load(stack.auth).first("conductor")
    return options


class StackSession:
    """A running stack with a conductor holding authority and the test buddies on their own client."""

    def __init__(self, stack: Stack, client_id: str) -> None:
        self.stack = stack
        self.log_path = str(stack.log_path)
        options = client_options(stack)
        if "credential" in options:  # signed in, the client id is the auth file's conductor
            client_id = options["credential"].user
        self.conductor = Conductor.connect(stack.zenoh_port, client_id=client_id, log_path=self.log_path,
                                           **options)
        # The buddies act for the conductor (moving the anchor, faults and obstacles need the
        # authority holder, wire.keys), on their own session: the same client id.
        self.buddy_client = GroundClient(stack.zenoh_port, client_id, **options)
        self.buddies = TestBuddies(self.buddy_client, log_path=self.log_path)
        self.cable_length_m = self._cable_length()

    def _cable_length(self) -> float:
        state = self.buddy_client.sim_control("state")
        umbilical = state.get("umbilical") or {}
        length = umbilical.get("length_m")
        if not isinstance(length, int | float):
            raise ProcedureFailure(
                "read the cable length",
                "umbilical.length_m in the emulator state",
                str(state)[:300],
                self.log_path,
            )
        return float(length)

    def alive(self) -> bool:
        return all(self.stack.alive().values())

    def close(self) -> float:
        """Close the clients and stop the stack; the sim time it reached."""
        sim_s = self.conductor.sim_time_s or 0.0
        for closer in (self.conductor.close, self.buddy_client.close):
            with contextlib.suppress(Exception):  # the stack may be dead already: stopping it matters
                closer()
        self.stack.stop()
        return sim_s
