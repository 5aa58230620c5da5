"""The conductor under pace when publications are lost: it counts the ticks a stream skipped, and a held
tick whose telemetry or truth never came is fetched by query instead of stalling the wait (the soak found
a wait stuck 20 s at a held tick whose telemetry zenoh had dropped under load)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from firmware_model.geometry import CONTROL_TICK_S
from procedures.api import Conductor


class PacedTestbed:
    """A stand-in GroundClient over a paced testbed that holds after every tick it runs: `advance` runs
    one, then publishes its telemetry and the next (held) tick's truth unless told to drop them."""

    def __init__(self) -> None:
        self.tick = 0
        self.drop_telemetry: set[int] = set()
        self.drop_truth: set[int] = set()
        self.advances = 0
        self.state_queries = 0
        """Emulator state queries: only the conductor's fetch of a missing truth makes them."""
        self._callbacks: dict[str, Callable[[dict[str, Any]], None]] = {}

    # the GroundClient surface the Conductor uses
    def on_event(self, cb: Callable) -> None:
        self._callbacks["event"] = cb

    def on_telemetry(self, cb: Callable) -> None:
        self._callbacks["telemetry"] = cb

    def on_truth(self, cb: Callable) -> None:
        self._callbacks["truth"] = cb

    def on_authority_lost(self, cb: Callable) -> None:
        self._callbacks["lost"] = cb

    def check_authority(self) -> None:
        return None

    def telemetry(self) -> dict[str, Any]:
        return {"tick": self.tick, "time_s": self.tick * CONTROL_TICK_S, "held": True}

    def truth(self) -> dict[str, Any]:
        held = self.tick + 1
        return {"tick": held, "time_s": held * CONTROL_TICK_S, "x": 0.0, "y": 0.0, "heading": 0.0}

    def status(self) -> dict[str, Any]:
        return self.telemetry()

    def sim_control(self, action: str, **_: Any) -> dict[str, Any]:
        assert action == "state"
        self.state_queries += 1
        return {"status": "ok", "truth": self.truth()}

    def advance(self, ticks: int) -> dict[str, Any]:
        assert ticks == 1
        self.advances += 1
        self.tick += 1
        if self.tick not in self.drop_telemetry:
            self._callbacks["telemetry"](self.telemetry())
        if self.tick + 1 not in self.drop_truth:
            self._callbacks["truth"](self.truth())
        return {"status": "ok", "held": True, "tick": self.tick, "time_s": self.tick * CONTROL_TICK_S}

    def start(self) -> None:
        """The first telemetry and held truth, as a conductor that just took authority sees them."""
        self._callbacks["telemetry"](self.telemetry())
        self._callbacks["truth"](self.truth())


def _conductor(testbed: PacedTestbed) -> Conductor:
    tc = Conductor(testbed)  # type: ignore[arg-type]
    tc.paced = True
    testbed.start()
    return tc


def _telemetry_tick(tc: Conductor) -> Callable[[], int | None]:
    return lambda: (tc.telemetry or {}).get("tick")


def test_a_wait_under_pace_sees_every_tick_and_counts_nothing_lost() -> None:
    testbed = PacedTestbed()
    tc = _conductor(testbed)
    seen: list[int] = []

    def tenth() -> bool:
        seen.append(tc.telemetry["tick"])
        return tc.telemetry["tick"] >= 10

    assert tc.wait_until("tick 10", tenth, timeout_sim_s=5.0)
    assert sorted(set(seen)) == list(range(11))
    assert tc.lost == {"telemetry": 0, "truth": 0}
    assert testbed.state_queries == 0


def test_a_skipped_tick_is_counted_as_lost_and_a_reset_is_not() -> None:
    testbed = PacedTestbed()
    tc = _conductor(testbed)
    for tick in (1, 2, 5, 6, 0, 1, 2):  # 3 and 4 lost; then the testbed reset to tick 0
        tc._on_telemetry({"tick": tick, "time_s": tick * CONTROL_TICK_S})
    for tick in (2, 3, 4, 9):
        tc._on_truth({"tick": tick, "time_s": tick * CONTROL_TICK_S, "x": 0.0, "y": 0.0, "heading": 0.0})
    assert tc.lost == {"telemetry": 2, "truth": 4}


def test_under_pace_every_dropped_publication_is_fetched_and_none_lost() -> None:
    testbed = PacedTestbed()
    testbed.drop_telemetry = {3}
    testbed.drop_truth = {6}
    tc = _conductor(testbed)
    tc.stall_wall_s = 60.0
    seen: list[int] = []

    def eighth() -> bool:
        seen.append(tc.telemetry["tick"])
        return tc.telemetry["tick"] >= 8

    assert tc.wait_until("tick 8", eighth, timeout_sim_s=5.0)
    assert sorted(set(seen)) == list(range(9)), "the condition saw every tick"
    assert testbed.state_queries == 2 and tc.lost == {"telemetry": 0, "truth": 0}


def test_a_held_tick_whose_telemetry_never_came_is_fetched_not_waited_out() -> None:
    """Tick 4's telemetry (the last before the hold) is dropped: without the fetch the wait could not
    advance again and would stall until its 20 s safety net."""
    testbed = PacedTestbed()
    testbed.drop_telemetry = {4}
    testbed.drop_truth = {5}
    tc = _conductor(testbed)
    tc.stall_wall_s = 60.0
    assert tc.wait_until("tick 6", lambda: (tc.telemetry or {}).get("tick", 0) >= 6, timeout_sim_s=5.0)
    assert testbed.state_queries == 1
    assert tc.lost == {"telemetry": 0, "truth": 0}  # the fetch brought the very ticks that were missing
    assert testbed.advances == 6
