"""A stand-in gateway's clock for the conductor tests: a tick published every few ms of wall time."""

from __future__ import annotations

import threading
from collections.abc import Callable


class Ticker:
    """Publishes a tick every few milliseconds of wall time from a thread; `pose_at(t)` gives the pose."""

    def __init__(
        self,
        gateway,
        pose_at: Callable[[float], tuple[float, float, float]] = lambda t: (0, 0, 0),
        tick_s: float = 0.125,
    ) -> None:
        self.gateway = gateway
        self.pose_at = pose_at
        self.tick_s = tick_s
        self.time_s = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(0.002):
            self.time_s += self.tick_s
            x, y, heading = self.pose_at(self.time_s)
            self.gateway.publish_tick(self.time_s, x, y, heading, wheel_deg=abs(x) * 100.0)

    def __enter__(self) -> Ticker:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
