"""A stand-in for the gateway's zenoh side, for testing the client and the procedure API alone.

It listens (router mode, from wire.zenoh_config) on a loopback port, answers the DESIGN.md
queryables from a small script of rules, and publishes telemetry/truth/events on demand. It
has no mobility logic: tests tell it exactly what to publish, so each test states the testbed
behaviour it relies on.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from wire.keys import DEFAULT_KEYS as KEYS
from wire.zenoh_config import open_session


class FakeGateway:
    """Queryables for vstb/cmd, authority, panic, reset, status, sim/control; publishers for the rest."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.session = open_session(listen_port=port)
        self.requests: dict[str, list[dict[str, Any]]] = {}
        self.verdicts: list[dict[str, Any]] = []
        self.holder: str | None = None
        self.next_command_id = 1
        self.reject_commands: dict[str, str] = {}
        self.latest_telemetry: dict[str, Any] = {}
        self.grant_timeout_s: float | None = None  # the authority timeout a grant announces, if set
        self._closed = False
        self._lock = threading.Lock()
        self._entities = [
            self.session.declare_queryable(KEYS.any_client(key) if key in KEYS.client_keys else key,
                                           self._handler(key, answer))
            for key, answer in (
                (KEYS.cmd, self._answer_cmd),
                (KEYS.authority, self._answer_authority),
                (KEYS.panic, lambda r: {"status": "latched", "time_s": 1.0}),
                (KEYS.reset, self._answer_reset),
                (KEYS.status, lambda r: dict(self.latest_telemetry)),
                (KEYS.sim_control, lambda r: {"status": "ok", "action": r.get("action")}),
            )
        ]
        self._entities.append(self.session.declare_subscriber(KEYS.verdict, self._on_verdict))

    def _handler(self, key: str, answer: Callable[[dict[str, Any]], dict[str, Any]]) -> Callable[[Any], None]:
        def handle(query: Any) -> None:
            request = json.loads(query.payload.to_string()) if query.payload is not None else {}
            with self._lock:
                self.requests.setdefault(key, []).append(request)
                reply = answer(request)
            query.reply(query.key_expr, json.dumps(reply))

        return handle

    def _answer_cmd(self, request: dict[str, Any]) -> dict[str, Any]:
        if request.get("client") != self.holder:
            return {"status": "rejected", "reason": "no command authority"}
        reason = self.reject_commands.get(request.get("command", ""))
        if reason:
            return {"status": "rejected", "reason": reason}
        command_id = self.next_command_id
        self.next_command_id += 1
        return {"status": "accepted", "command_id": command_id}

    def _answer_authority(self, request: dict[str, Any]) -> dict[str, Any]:
        client, action = request.get("client"), request.get("action")
        if action == "take":
            if self.holder in (None, client):
                self.holder = client
                grant = {"status": "granted", "holder": client}
                return grant if self.grant_timeout_s is None else {**grant, "timeout_s": self.grant_timeout_s}
            return {"status": "refused", "holder": self.holder, "reason": f"held by {self.holder}"}
        if action == "release" and self.holder == client:
            self.holder = None
            return {"status": "released", "holder": None}
        if action == "keepalive" and self.holder == client:
            return {"status": "ok", "holder": client}
        return {"status": "refused", "holder": self.holder, "reason": "not the holder"}

    def _answer_reset(self, request: dict[str, Any]) -> dict[str, Any]:
        if request.get("client") != self.holder:
            return {"status": "rejected", "reason": "no command authority"}
        return {"status": "reset"}

    def _on_verdict(self, sample: Any) -> None:
        with self._lock:
            self.verdicts.append(json.loads(sample.payload.to_string()))

    def count(self, key: str, **match: Any) -> int:
        """How many requests on `key` carried every given field value."""
        with self._lock:
            return sum(all(r.get(k) == v for k, v in match.items()) for r in self.requests.get(key, []))

    def publish_tick(
        self, time_s: float, x: float = 0.0, y: float = 0.0, heading: float = 0.0, wheel_deg: float = 0.0
    ) -> None:
        """One tick of telemetry and truth with the same pose (a slip-free testbed)."""
        telemetry = {
            "time_s": time_s,
            "tick": round(time_s / 0.125),
            "pose": {"x": x, "y": y, "heading": heading},
            "drive": [0.0] * 6,
            "steer": [0.0] * 4,
            "wear": {"wheel_deg": wheel_deg, "steer_deg": 0.0},
            "active": None,
            "queue": [],
            "faults": [],
            "estop": False,
        }
        self.latest_telemetry = telemetry
        self.session.put(KEYS.telemetry, json.dumps(telemetry))
        self.session.put(
            KEYS.truth,
            json.dumps({"time_s": time_s, "tick": telemetry["tick"], "x": x, "y": y, "heading": heading}),
        )

    def publish_event(
        self, kind: str, time_s: float, command_id: int | None = None, reason: str = ""
    ) -> None:
        self.session.put(
            KEYS.events,
            json.dumps(
                {
                    "kind": kind,
                    "time_s": time_s,
                    "command_id": command_id,
                    "command": "ARC_TO",
                    "reason": reason,
                    "detail": {},
                }
            ),
        )

    def close(self) -> None:
        """Undeclare everything and close the session (a dead gateway); safe to call twice."""
        if self._closed:
            return
        self._closed = True
        for entity in self._entities:
            entity.undeclare()
        self.session.close()


@pytest.fixture
def fake_gateway(free_port: Callable[[], int]) -> Iterator[FakeGateway]:
    """A FakeGateway on a free loopback port, closed afterwards."""
    gateway = FakeGateway(free_port())
    try:
        yield gateway
    finally:
        gateway.close()
