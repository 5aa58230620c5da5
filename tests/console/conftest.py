"""Fixtures for the console tests: a fake GroundClient, telemetry objects, and reading the headless screen.

`FakeLink` answers queries the way DESIGN.md says the gateway does (command validation is delegated to
`firmware_model.commands.parse_command`, so a rejection carries the real model's reason) and delivers
telemetry and events from a background thread, as zenoh does. `until` waits on the app's own progress
(a bounded number of UI pauses), never on a wall-clock deadline.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import pytest
from textual.app import App
from textual.pilot import Pilot

from firmware_model.commands import CommandRejected, parse_command
from procedures.client import AuthorityLostError


@dataclass(frozen=True)
class Reply:
    status: str
    command_id: int | None = None
    reason: str = ""
    holder: str | None = None


class FakeLink:
    """Records every request; `feed_from_thread` plays telemetry/events on a non-UI thread."""

    def __init__(self, client_id: str = "console-test") -> None:
        self.client_id = client_id
        self.commands: list[tuple[str, dict[str, Any]]] = []
        self.panics: list[str] = []
        self.resets = 0
        self.authority: list[str] = []
        self.holder: str | None = None
        self.next_id = 1
        self._telemetry_cbs: list[Callable[[dict[str, Any]], None]] = []
        self._event_cbs: list[Callable[[dict[str, Any]], None]] = []
        self.latest: dict[str, Any] = {}
        self.closed = False
        self.authority_lost: str | None = None
        self._lost_cbs: list[Callable[[str], None]] = []

    def take_authority(self) -> Reply:
        self.authority.append("take")
        self.holder = self.client_id
        return Reply("granted", holder=self.client_id)

    def release_authority(self) -> Reply:
        self.authority.append("release")
        self.holder = None
        return Reply("released")

    def command(self, name: str, args: dict[str, Any] | None = None) -> Reply:
        self.commands.append((name, dict(args or {})))
        if self.holder != self.client_id:
            return Reply("rejected", reason="no command authority")
        try:
            parse_command(name, dict(args or {}))
        except CommandRejected as exc:
            return Reply("rejected", reason=exc.reason)
        command_id = self.next_id
        self.next_id += 1
        return Reply("accepted", command_id=command_id)

    def panic(self, source: str = "") -> dict[str, Any]:
        self.panics.append(source)
        return {"status": "latched", "time_s": 12.5}

    def reset(self) -> dict[str, Any]:
        self.resets += 1
        return {"status": "reset"}

    def status(self) -> dict[str, Any]:
        return dict(self.latest)

    def on_telemetry(self, callback: Callable[[dict[str, Any]], None]) -> None:
        self._telemetry_cbs.append(callback)

    def on_event(self, callback: Callable[[dict[str, Any]], None]) -> None:
        self._event_cbs.append(callback)

    def on_truth(self, callback: Callable[[dict[str, Any]], None]) -> None:
        """The emulator's truth (procedures.api.Conductor subscribes to it); the fake has none."""

    def on_authority_lost(self, callback: Callable[[str], None]) -> None:
        self._lost_cbs.append(callback)

    def revoke_authority(self, reason: str) -> None:
        if self.authority_lost is None:
            self.authority_lost = reason
            for callback in list(self._lost_cbs):
                callback(reason)

    def check_authority(self) -> None:
        if self.authority_lost is not None:
            raise AuthorityLostError(f"{self.client_id}: command authority lost: {self.authority_lost}")

    def close(self) -> None:
        self.closed = True

    def feed_from_thread(self, telemetry: list[dict[str, Any]], events: list[dict[str, Any]] = ()) -> None:
        """Deliver every telemetry object, then every event, from one background thread; wait for it."""

        def play() -> None:
            for item in telemetry:
                self.latest = item
                for callback in self._telemetry_cbs:
                    callback(item)
            for event in events:
                for callback in self._event_cbs:
                    callback(event)

        thread = threading.Thread(target=play, name="fake-zenoh")
        thread.start()
        thread.join()


def telemetry(**overrides: Any) -> dict[str, Any]:
    """One telemetry object shaped as DESIGN.md's vstb/telemetry, with fields overridden."""
    base: dict[str, Any] = {
        "time_s": 10.0,
        "tick": 80,
        "pose": {"x": 1.0, "y": 0.5, "heading": 0.3},
        "goal": {"x": 4.0, "y": 2.0},
        "drive": [0.1, 0.11, 0.12, 0.13, 0.14, 0.15],
        "steer": [0.2, -0.2, 0.1, -0.1],
        "wear": {"wheel_deg": 720.0, "steer_deg": 90.0},
        "umbilical": {"paid_out_m": 5.0, "length_m": 20.0, "tension_n": 3.0, "taut": False},
        "mode": {"guarded": True, "vo": False},
        "faults": [],
        "estop": False,
        "active": {
            "command_id": 3,
            "command": "ARC_TO",
            "args": {"arc_length_m": 3.0, "waydisc_m": 0.5},
            "progress": 0.4,
        },
        "queue": [{"command_id": 4, "command": "ARC_UNTIL_TO"}],
    }
    base.update(overrides)
    return base


SETTLE_STEPS = 200
"""How many UI pauses `until` allows before it reports the condition as never met."""


def screen_text(app: App) -> str:
    """The visible screen (the top screen, modal included) as plain text, one line per row."""
    strips = app.screen._compositor.render_strips()
    return "\n".join(strip.text for strip in strips)


async def until(
    pilot: Pilot,
    condition: Callable[[], bool],
    what: str,
    steps: int = SETTLE_STEPS,
    wall_s: float | None = None,
) -> None:
    """Let the app run until `condition()` holds; if it never does, fail naming `what`, showing the screen.

    Bounded by `steps` UI pauses and, if given, `wall_s` of wall time: a safety net so a broken run
    fails before pytest's timeout on a loaded machine, not a speed requirement.
    """
    deadline = None if wall_s is None else time.monotonic() + wall_s
    for _ in range(steps):
        if condition():
            return
        if deadline is not None and time.monotonic() > deadline:
            break
        await pilot.pause(0.05)
    raise AssertionError(f"never saw {what}; the screen shows:\n{screen_text(pilot.app)}")


class Screen:
    """`screen.text(app)` and `await screen.until(pilot, condition, what)` for the tests."""

    text = staticmethod(screen_text)
    until = staticmethod(until)


@pytest.fixture
def link() -> FakeLink:
    return FakeLink()


@pytest.fixture
def tick() -> Callable[..., dict[str, Any]]:
    """`tick(**overrides)`: one telemetry object."""
    return telemetry


@pytest.fixture
def screen() -> type[Screen]:
    return Screen
