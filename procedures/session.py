"""One running stack for procedures: the conductor holding authority and the test buddies on their own
client, started the way every campaign and wear-study stack is started."""

from __future__ import annotations

import contextlib

from gateway.stack import Stack
from procedures.api import Conductor, ProcedureFailure, TestBuddies
from procedures.client import GroundClient

GATEWAY_ARGS = ("--silence", "5", "--pace")
"""The gateway stops everything after this much wall-clock testbed silence. In lockstep a busy shared
CPU can stall the emulator past the 1 s default without anything being wrong; 5 s still catches a
dead emulator."""


class StackSession:
    """A running stack with a conductor holding authority and the test buddies on their own client."""

    def __init__(self, stack: Stack, client_id: str) -> None:
        self.stack = stack
        self.log_path = str(stack.log_path)
        self.conductor = Conductor.connect(stack.zenoh_port, client_id=client_id, log_path=self.log_path)
        self.buddy_client = GroundClient(stack.zenoh_port, f"{client_id}-buddies")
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
