"""The conductor under pace: a wait sees every tick; it counts the ticks a stream skipped (the soak found
a conductor that had missed ~200 telemetry samples zenoh dropped under load, then sat 20 s at a held
tick whose telemetry never came; paced telemetry and truth are now published without drops), and a held
tick whose telemetry never comes fails the wait naming what is missing, never advances past it."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest

from firmware_model.geometry import CONTROL_TICK_S
from procedures.api import Conductor, WallClockTimeout


class PacedTestbed:
    """A stand-in GroundClient over a paced testbed that holds after every tick it runs: `advance` runs
    one, then publishes its telemetry and the next (held) tick's truth unless told to drop them."""

    def __init__(self) -> None:
        self.tick = 0
        self.drop_telemetry: set[int] = set()
        self.drop_truth: set[int] = set()
        self.advances = 0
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
        return {"tick": self.tick, "time_s": self.tick * CONTROL_TICK_S, "held": True,
                "pose": {"x": 0.0, "y": 0.0, "heading": 0.0}}

    def truth(self) -> dict[str, Any]:
        held = self.tick + 1
        return {"tick": held, "time_s": held * CONTROL_TICK_S, "x": 0.0, "y": 0.0, "heading": 0.0}

    def status(self) -> dict[str, Any]:
        return self.telemetry()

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


def test_a_skipped_tick_is_counted_as_lost_and_a_reset_is_not() -> None:
    testbed = PacedTestbed()
    tc = _conductor(testbed)
    for tick in (1, 2, 5, 6, 0, 1, 2):  # 3 and 4 lost; then the testbed reset to tick 0
        tc._on_telemetry({"tick": tick, "time_s": tick * CONTROL_TICK_S})
    for tick in (2, 3, 4, 9):
        tc._on_truth({"tick": tick, "time_s": tick * CONTROL_TICK_S, "x": 0.0, "y": 0.0, "heading": 0.0})
    assert tc.lost == {"telemetry": 2, "truth": 4}


def test_a_held_tick_whose_telemetry_never_comes_fails_the_wait_and_is_not_advanced_past() -> None:
    """Tick 4's telemetry (the last before the hold) never comes: advancing anyway would let the wait
    judge a run it did not see, so it fails, naming the tick, after its wall-clock bound."""
    testbed = PacedTestbed()
    testbed.drop_telemetry = {4}
    tc = _conductor(testbed)
    tc.stall_wall_s = 2.0
    with pytest.raises(WallClockTimeout) as failure:
        tc.wait_until("tick 6", lambda: (tc.telemetry or {}).get("tick", 0) >= 6, timeout_sim_s=5.0)
    assert testbed.advances == 4, "advanced past the tick whose telemetry never came"
    assert "tick 6" in str(failure.value)
