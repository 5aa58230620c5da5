"""The conductor under pace: a wait sees every tick; it counts the ticks a stream skipped (the soak found
a conductor that had missed ~200 telemetry samples zenoh dropped under load, then sat 20 s at a held
tick whose telemetry never came; paced telemetry and truth are now published without drops), and a held
tick whose telemetry never comes fails the wait naming what is missing, never advances past it."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import pytest

from firmware_model.geometry import CONTROL_TICK_S
from procedures.api import Conductor, WallClockTimeout


class PacedTestbed:
    """A stand-in GroundClient over a paced testbed that holds after every tick it runs: `advance` runs
    one, then publishes its telemetry and the next (held) tick's truth unless told to drop them."""

    def __init__(self, tick_s: float = CONTROL_TICK_S) -> None:
        self.tick = 0
        self.tick_s = tick_s
        """Sim time a tick (s): the conductor's CONTROL_TICK_S unless a test says otherwise."""
        self.drop_telemetry: set[int] = set()
        self.drop_truth: set[int] = set()
        self.advances = 0
        self.advance_sizes: list[int] = []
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
        return {"tick": self.tick, "time_s": self.tick * self.tick_s, "held": True, "pace": True,
                "pose": {"x": 0.0, "y": 0.0, "heading": 0.0}}

    def truth(self) -> dict[str, Any]:
        held = self.tick + 1
        return {"tick": held, "time_s": held * self.tick_s, "x": 0.0, "y": 0.0, "heading": 0.0}

    def status(self) -> dict[str, Any]:
        return self.telemetry()

    def advance(self, ticks: int) -> dict[str, Any]:
        assert ticks >= 1
        self.advances += 1
        self.advance_sizes.append(ticks)
        for _ in range(ticks):
            self.tick += 1
            if self.tick not in self.drop_telemetry:
                self._callbacks["telemetry"](self.telemetry())
            if self.tick + 1 not in self.drop_truth:
                self._callbacks["truth"](self.truth())
        return {"status": "ok", "held": True, "tick": self.tick, "time_s": self.tick * self.tick_s}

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


@pytest.mark.parametrize("duration_s", [CONTROL_TICK_S, 0.5, 1.0, 1.0 + CONTROL_TICK_S / 2, 2.3])
def test_wait_sim_s_from_a_held_clock_releases_its_ticks_at_once_and_ends_where_one_at_a_time_does(
        duration_s: float) -> None:
    """Every tick but the last one or two in one advance: the same ticks run, the same sim time at the end."""
    one_at_a_time = PacedTestbed()
    tc = _conductor(one_at_a_time)
    start = tc.sim_time_s
    tc.wait_until("the same time, a tick at a time", lambda: tc.sim_time_s - start >= duration_s,
                  timeout_sim_s=duration_s + 5.0)
    assert set(one_at_a_time.advance_sizes) == {1}
    bulk = PacedTestbed()
    tc = _conductor(bulk)
    tc.wait_sim_s(duration_s)
    assert bulk.tick == one_at_a_time.tick == math.ceil(duration_s / CONTROL_TICK_S - 1e-9)
    assert sum(bulk.advance_sizes) == bulk.tick and all(size == 1 for size in bulk.advance_sizes[1:])
    assert bulk.advances <= 2, f"released a tick at a time after the first: {bulk.advance_sizes}"
    assert tc.lost == {"telemetry": 0, "truth": 0}


def test_wait_sim_s_on_a_clock_of_another_tick_length_goes_a_tick_at_a_time() -> None:
    """A testbed whose tick is not CONTROL_TICK_S long: the conductor cannot count its ticks ahead."""
    testbed = PacedTestbed(tick_s=CONTROL_TICK_S * 2)
    tc = _conductor(testbed)
    tc.wait_sim_s(1.0)
    assert testbed.advance_sizes == [1] * math.ceil(1.0 / (CONTROL_TICK_S * 2))


def test_a_wait_that_begins_on_a_held_clock_advances_without_watching_it_idle_first(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """After a reset or a command's end the clock is held: the wait asks at once instead of first watching
    for PACE_IDLE_WALL_S whether sim time moves (made endless here, so only asking at once can end it)."""
    monkeypatch.setattr("procedures.api.PACE_IDLE_WALL_S", 1e9)
    testbed = PacedTestbed()
    tc = _conductor(testbed)
    tc.stall_wall_s = 5.0
    assert tc.wait_until("tick 3", lambda: (tc.telemetry or {}).get("tick", 0) >= 3, timeout_sim_s=5.0)
    assert testbed.advance_sizes == [1, 1, 1]
