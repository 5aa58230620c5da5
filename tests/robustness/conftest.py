"""A live Stack (gateway + emulator processes) with a conductor, recorders of what it publishes, and a
CAN tap in the Stack's namespace, for the robustness tests.

Waits here are bounded polls on what the stack reports (sim time from the truth stream, events);
they never assert on wall time: a slow machine only makes a test slower, never wrong.
"""

from __future__ import annotations

import contextlib
import json
import math
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import pytest

from gateway.stack import Stack
from procedures.client import GroundClient
from wire.keys import DEFAULT_KEYS as KEYS
from wire.netns import namespaces_supported
from wire.transport import open_bus
from wire.zenoh_config import open_session

CONDUCTOR = "robustness-conductor"
WAIT_WALL_S = 60.0
"""Upper bound (wall) on any single wait: only there so a dead stack fails instead of hanging."""


def need_namespaces() -> None:
    ok, reason = namespaces_supported()
    if not ok:
        pytest.skip(f"needs a private network namespace for the CAN transport: {reason}")


class CanTap:
    """A third bus on the Stack's transport: keeps every frame with its arrival (wall, time.time()),
    and injects frames of its own."""

    def __init__(self, spec: str) -> None:
        self.bus = open_bus(spec)
        self.frames: list[tuple[float, can.Message]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="robustness-can-tap", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(timeout=0.05)
            except can.CanError:
                continue
            if msg is not None:
                with self._lock:
                    self.frames.append((time.time(), msg))

    def snapshot(self) -> list[tuple[float, can.Message]]:
        with self._lock:
            return list(self.frames)

    def send(self, msg: can.Message) -> None:
        self.bus.send(msg)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.bus.shutdown()


class Live:
    """One running Stack with a conductor holding authority and everything it publishes recorded."""

    def __init__(self, stack: Stack) -> None:
        self.stack = stack
        self.lock = threading.Lock()
        self.truth: list[dict] = []
        self.events: list[dict] = []
        self.telemetry: list[dict] = []
        self.client = GroundClient(stack.zenoh_port, CONDUCTOR)
        self.client.on_truth(lambda m: self._keep(self.truth, m))
        self.client.on_event(lambda m: self._keep(self.events, m))
        self.client.on_telemetry(lambda m: self._keep(self.telemetry, m, keep=2000))
        self.raw = open_session(connect_port=stack.zenoh_port)
        self.tap = CanTap(stack.can_spec)
        reply = self.client.take_authority()
        assert reply.status == "granted", reply

    def _keep(self, into: list, message: dict, keep: int | None = None) -> None:
        with self.lock:
            into.append(message)
            if keep is not None and len(into) > 2 * keep:
                del into[:keep]

    # ---- reading -------------------------------------------------------------------------------

    def latest_truth(self) -> dict:
        assert self.wait(lambda: bool(self.truth)), "no truth from the emulator"
        with self.lock:
            return dict(self.truth[-1])

    def sim_time_s(self) -> float:
        return float(self.latest_truth()["time_s"])

    def events_since(self, index: int) -> list[dict]:
        with self.lock:
            return list(self.events[index:])

    def event_count(self) -> int:
        with self.lock:
            return len(self.events)

    def truth_between(self, t0_s: float, t1_s: float) -> list[dict]:
        with self.lock:
            return [t for t in self.truth if t0_s <= t["time_s"] <= t1_s]

    # ---- waiting (bounded, never asserted on) ------------------------------------------------------

    def wait(self, predicate: Callable[[], Any], timeout_s: float = WAIT_WALL_S) -> Any:
        deadline = time.monotonic() + timeout_s
        while True:
            value = predicate()
            if value or time.monotonic() > deadline:
                return value
            time.sleep(0.01)

    def wait_sim(self, duration_s: float) -> float:
        """Wait until `duration_s` of sim time has passed; the sim time reached."""
        target = self.sim_time_s() + duration_s
        assert self.wait(lambda: self.sim_time_s() >= target), f"sim time stuck before {target:.2f} s"
        return self.sim_time_s()

    def wait_event(self, since: int, kinds: tuple[str, ...], command_id: int | None = None) -> dict:
        """The first event of one of `kinds` (of command `command_id`, if given) after index `since`."""
        def find() -> dict | None:
            return next((e for e in self.events_since(since) if e.get("kind") in kinds
                         and (command_id is None or e.get("command_id") == command_id)), None)

        event = self.wait(find)
        assert event is not None, f"no {kinds} event; events since: {self.events_since(since)}"
        return event

    # ---- acting --------------------------------------------------------------------------------

    def query(self, key: str, payload: str | bytes, timeout_s: float = 10.0,
              client: str = CONDUCTOR) -> dict | None:
        """Send a raw query payload (as `client`, on keys that name their requester); the first
        reply as JSON, or None when no reply came."""
        if key in KEYS.client_keys:
            key = KEYS.for_client(key, client)
        for reply in self.raw.get(key, payload=payload, timeout=timeout_s):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_string())
        return None

    def drive(self, arc_length_m: float = 5.0, delta_heading_rad: float = 0.0) -> tuple[int, int]:
        """Start an ARC and wait until the rover moves; (event index before the command, command id)."""
        since = self.event_count()
        reply = self.client.command("ARC", {"arc_length_m": arc_length_m,
                                            "delta_heading_rad": delta_heading_rad})
        assert reply.accepted, reply
        start = self.latest_truth()

        def moved() -> bool:
            t = self.latest_truth()
            return math.hypot(t["x"] - start["x"], t["y"] - start["y"]) > 0.02

        assert self.wait(moved), f"the rover did not move after ARC; events: {self.events_since(since)}"
        assert reply.command_id is not None
        return since, reply.command_id

    def reset(self) -> None:
        answer = self.client.reset()
        assert answer.get("status") == "reset", answer

    def stopped_at(self, after_s: float, still_for_s: float = 0.5) -> float | None:
        """The first sim time >= after_s from which the truth pose stays still for `still_for_s`."""
        samples = self.truth_between(after_s, math.inf)
        for i, a in enumerate(samples):
            later = [b for b in samples[i:] if b["time_s"] <= a["time_s"] + still_for_s]
            if later[-1]["time_s"] < a["time_s"] + still_for_s - 1e-6:
                return None  # not enough truth yet
            if all(math.hypot(b["x"] - a["x"], b["y"] - a["y"]) < 1e-4 and
                   abs(b["heading"] - a["heading"]) < 1e-5 for b in later):
                return float(a["time_s"])
        return None

    def close(self) -> None:
        for closer in (self.tap.close, self.client.close, self.raw.close):
            with contextlib.suppress(Exception):  # closing what is already gone
                closer()


def open_live(run_dir: Path, **stack_kwargs: Any) -> Iterator[Live]:
    """Start a Stack (kinematic, flat, lockstep unless told) and a Live on it; always stop both."""
    need_namespaces()
    kwargs: dict[str, Any] = {"plant": "kinematic", "terrain": "flat", "run_dir": run_dir, **stack_kwargs}
    stack = Stack(**kwargs)
    stack.start()
    live = None
    try:
        live = Live(stack)
        yield live
    finally:
        if live is not None:
            live.close()
        stack.stop()


@pytest.fixture(scope="module")
def live(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Live]:
    """One Live Stack for the whole test module, made with the module's LIVE_STACK keyword arguments."""
    kwargs = dict(getattr(request.module, "LIVE_STACK", {}))
    yield from open_live(tmp_path_factory.mktemp(request.module.__name__.rsplit(".", 1)[-1]), **kwargs)


@pytest.fixture
def fresh_live(tmp_path: Path) -> Callable[..., Live]:
    """Start a Live Stack of one's own (Stack keyword arguments); stopped after the test."""
    made: list[Iterator[Live]] = []

    def make(**kwargs: Any) -> Live:
        gen = open_live(tmp_path / f"stack-{len(made)}", **kwargs)
        made.append(gen)
        return next(gen)

    yield make
    for gen in reversed(made):
        gen.close()


@pytest.fixture
def netns_ok() -> None:
    """Skip unless this machine can make the private namespace the CAN transport needs."""
    need_namespaces()
